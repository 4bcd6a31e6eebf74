//! The wave generator against the real daemon (simulated stage): `wave` over the protocol
//! and from `pas-cli wave`.
//!
//! - `a_lissajous_wave_is_recorded_as_its_formula_on_one_clock` — x a 5 Hz sine of 3 µm, y a
//!   10 Hz sine of 2 µm, 2 cycles, recorded at every tick: the approach ends on the tick
//!   whose reference is the start point on both axes; from the next tick both axes leave it
//!   (the same tick), and over the measured window each axis's recorded reference is its
//!   formula at one common wave time (t − t₀ − ramp/2) within 1e-9 µm; the errors the wave
//!   reports are those of the recording over that window (max within 2 %, RMS within 5 %,
//!   both nonzero); `wave_done` is recorded.
//! - `a_square_and_a_triangle_are_recorded_as_their_formulas` — x a 5 Hz square of 2 µm with
//!   10 ms edges (not the default 20 ms), y a 5 Hz triangle of 1.5 µm, shaper off: over the measured window each
//!   axis's recorded reference is its formula (written here from the protocol's description:
//!   minimum-jerk edges centred on the period's start and middle, the triangle's peaks at ¼
//!   and ¾) within 1e-9 µm; a tenth of the ticks are on the square's edges, and the steepest
//!   recorded speed is a minimum-jerk edge's peak, 15/8 · 2A / rise_s, within 1 %.
//! - `a_table_uploaded_from_a_csv_file_runs_through_its_points` — `pas-cli wave --y table
//!   --table FILE.csv --rate 200 --cycles 2` (shaper off, so the recorded reference passes
//!   exactly through the points): at every point's tick the recorded y reference is the
//!   point (1e-9 µm), x holds; the CLI prints the errors.
//! - `a_continuous_wave_runs_until_a_stop_from_another_connection` — a waiting continuous
//!   wave; a second connection sees `waving` and sends `stop`: the first gets its result
//!   with `stopped: true` and its measured cycles, the stage is idle and holds.
//! - `a_waited_wave_is_stopped_when_its_wait_ends` — a continuous wave with `timeout_s` 0.5:
//!   at the end of the wait the daemon stops it and answers its errors with `stopped: true`;
//!   the stage is idle after (before, the answer was `internal` and the wave ran on).
//! - `refused_waves_change_nothing` — outside the soft limits (named), too fast (the peak,
//!   the limit and the frequency that passes), a table of 1025 points, a table with a string
//!   in it, a `NaN` in the request line, a malformed CSV from the CLI (the line named, exit
//!   2 before anything is sent), a table faster than the loop's 10 kHz (the limit named, by
//!   the daemon and by the CLI, exit 2 before anything is sent; such a table ran with points
//!   skipped): each refused with its code, and the status (activity,
//!   target, reference) the same after, no `wave_done`.

mod common;

use common::cli::cli;
use common::recording::{read_recording, Recording};
use common::{xy, Daemon};
use serde_json::{json, Value};
use std::f64::consts::PI;
use std::path::Path;
use std::time::Duration;

/// The first sample whose reference is exactly `start` on both axes: the approach's last
/// tick (its shaped plan reaches the point only as it ends), the wave's t = 0.
fn wave_start(rec: &Recording, start: [f64; 2]) -> usize {
    rec.reference_um
        .iter()
        .position(|r| *r == start)
        .expect("the reference reaches the start point")
}

/// What the stage's status says about motion, for before/after comparisons.
fn motion(c: &mut common::Raw) -> (Value, Value, Value) {
    let st = c.ok("status", json!({}));
    (
        st["activity"].clone(),
        st["target_um"].clone(),
        st["reference_um"].clone(),
    )
}

#[test]
fn a_lissajous_wave_is_recorded_as_its_formula_on_one_clock() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    let rec = c.ok("record_start", json!({"name": "lissajous.mcap"}));
    let path = rec["path"].as_str().unwrap().to_string();
    let r = c.ok(
        "wave",
        json!({
            "x": {"shape": "sine", "amplitude_um": 3.0, "frequency_hz": 5.0, "offset_um": 9.0},
            "y": {"shape": "sine", "amplitude_um": 2.0, "frequency_hz": 10.0, "offset_um": 8.0},
            "cycles": 2,
        }),
    );
    assert_eq!(r["stopped"], false, "{r}");
    assert!((r["cycles"].as_f64().unwrap() - 2.0).abs() < 1e-9, "{r}");
    c.ok("record_stop", json!({}));
    let rec = read_recording(Path::new(&path));
    let k0 = wave_start(&rec, [9.0, 8.0]);
    let t0 = rec.t_s[k0];
    // Both axes leave the start point on the same tick, the next one.
    let leaves = |axis: usize, at: f64| {
        rec.reference_um[k0..]
            .iter()
            .position(|r| r[axis] != at)
            .unwrap()
    };
    assert_eq!(leaves(0, 9.0), 1);
    assert_eq!(leaves(1, 8.0), 1);
    // The measured window: one period (0.2 s) of ramp, then 2 periods at full rate, where
    // wave time is t − t0 − ramp/2.
    let (ramp, window) = (0.2, 0.4);
    let (mut n, mut max_e, mut sum_sq) = (0usize, [0.0f64; 2], [0.0f64; 2]);
    for k in k0..rec.t_s.len() {
        let t = rec.t_s[k] - t0;
        if !(t >= ramp + 1e-7 && t < ramp + window - 1e-7) {
            continue;
        }
        let tau = t - ramp / 2.0;
        let want = [
            9.0 + 3.0 * (2.0 * PI * 5.0 * tau).sin(),
            8.0 + 2.0 * (2.0 * PI * 10.0 * tau).sin(),
        ];
        for a in 0..2 {
            let got = rec.reference_um[k][a];
            assert!(
                (got - want[a]).abs() < 1e-9,
                "axis {a} at t = {t}: {got} vs {}",
                want[a]
            );
            let e = got - rec.position_um[k][a];
            max_e[a] = max_e[a].max(e.abs());
            sum_sq[a] += e * e;
        }
        n += 1;
    }
    assert!(n > 3500, "{n} samples in the window");
    let reported_max = xy(&r["max_error_um"]);
    let reported_rms = xy(&r["rms_error_um"]);
    for a in 0..2 {
        let rms = (sum_sq[a] / n as f64).sqrt();
        assert!(reported_max[a] > 0.0 && reported_rms[a] > 0.0, "{r}");
        assert!(
            (reported_max[a] - max_e[a]).abs() <= 0.02 * max_e[a],
            "axis {a}: reported max {} vs recorded {}",
            reported_max[a],
            max_e[a]
        );
        assert!(
            (reported_rms[a] - rms).abs() <= 0.05 * rms,
            "axis {a}: reported rms {} vs recorded {rms}",
            reported_rms[a]
        );
    }
    let done: Vec<&Value> = rec
        .events
        .iter()
        .filter(|e| e["event"] == "wave_done")
        .collect();
    assert_eq!(done.len(), 1, "{:?}", rec.events);
    assert_eq!(done[0]["stopped"], false);
}

#[test]
fn a_table_uploaded_from_a_csv_file_runs_through_its_points() {
    let d = Daemon::start(&[]);
    let addr = d.addr.to_string();
    let points = [8.0, 9.0, 10.0, 9.5, 8.5, 7.5];
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("y.csv");
    let text: String = points.iter().map(|p| format!("{p}\n")).collect();
    std::fs::write(&csv, format!("# y points, µm\ny_um\n{text}")).unwrap();
    let path = {
        let mut c = d.connect();
        c.ok("servo", json!({"on": true}));
        // Unshaped, the reference passes exactly through the points.
        c.ok("param_set", json!({"name": "shaper.kind", "value": "off"}));
        let x0 = xy(&c.ok("status", json!({}))["reference_um"])[0];
        let rec = c.ok("record_start", json!({"name": "table.mcap"}));
        (rec["path"].as_str().unwrap().to_string(), x0)
        // The connection closes here and gives up the lease for the CLI.
    };
    let (path, x0) = path;
    let mut c = d.connect();
    common::wait_until("the lease released", || {
        let st = c.ok("status", json!({}));
        if st["lease_held"] == false {
            Ok(())
        } else {
            Err(st["lease_held"].clone())
        }
    });
    let out = cli(
        Some(&addr),
        &[
            "wave",
            "--y",
            "table",
            "--table",
            csv.to_str().unwrap(),
            "--rate",
            "200",
            "--cycles",
            "2",
        ],
        Duration::from_secs(60),
    );
    assert_eq!(out.code, 0, "{} {}", out.stdout, out.stderr);
    assert!(
        out.stdout
            .starts_with("wave done after 2.00 cycles: error max ["),
        "{}",
        out.stdout
    );
    c.ok("record_stop", json!({}));
    let rec = read_recording(Path::new(&path));
    let k0 = wave_start(&rec, [x0, 8.0]);
    let t0 = rec.t_s[k0];
    // A period of 6 points at 200 /s is 30 ms; one of ramp, then two at full rate, where
    // wave time is t − t0 − 15 ms: point j at t − t0 = 15 ms + j · 5 ms.
    let mut hits = 0;
    for k in k0..rec.t_s.len() {
        let t = rec.t_s[k] - t0;
        assert_eq!(rec.reference_um[k][0], x0, "x holds");
        if !(t > 0.03 - 1e-7 && t < 0.09 - 1e-7) {
            continue;
        }
        let j = ((t - 0.015) / 0.005).round();
        if ((t - 0.015) - j * 0.005).abs() < 1e-7 {
            let want = points[(j as usize) % points.len()];
            let got = rec.reference_um[k][1];
            assert!(
                (got - want).abs() < 1e-9,
                "point {j} at {t}: {got} vs {want}"
            );
            hits += 1;
        }
    }
    assert_eq!(hits, 12, "every point of both cycles");
}

#[test]
fn a_continuous_wave_runs_until_a_stop_from_another_connection() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    // At the wave's first point (the triangle starts at its offset, the workspace's centre),
    // so the approach is over at once and the loop time below is the wave's.
    let centre = 0.5 * (0.5 + 18.0);
    c.ok(
        "move",
        json!({"x_um": centre, "wait": true, "timeout_s": 20}),
    );
    c.send(&json!({
        "id": 7,
        "cmd": "wave",
        "x": {"shape": "triangle", "amplitude_um": 2.0, "frequency_hz": 20.0},
        "continuous": true,
    }));
    let mut other = d.connect();
    common::wait_until("the wave running", || {
        let st = other.ok("status", json!({}));
        if st["activity"] == "waving" {
            Ok(())
        } else {
            Err(st["activity"].clone())
        }
    });
    // Let it run some periods (bounded: loop time, not wall time).
    let t0 = other.ok("status", json!({}))["t_s"].as_f64().unwrap();
    common::wait_until("0.3 s of loop time", || {
        let t = other.ok("status", json!({}))["t_s"].as_f64().unwrap();
        if t > t0 + 0.3 {
            Ok(())
        } else {
            Err(t)
        }
    });
    other.ok("stop", json!({}));
    let r = c.read_response();
    assert_eq!(r["id"], 7, "{r}");
    let res = &r["result"];
    assert_eq!(res["stopped"], true, "{r}");
    // 0.3 s of loop time at least: the ramp in (one 50 ms period), then 5 periods or more.
    assert!(res["cycles"].as_f64().unwrap() >= 4.0, "{r}");
    assert!(xy(&res["rms_error_um"])[0] > 0.0, "{r}");
    let st = c.ok("status", json!({}));
    assert_eq!(st["activity"], "idle", "{st}");
    assert_eq!(
        st["target_um"], st["reference_um"],
        "holds where it stopped"
    );
}

#[test]
fn a_waited_wave_is_stopped_when_its_wait_ends() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    let r = c.ok(
        "wave",
        json!({
            "x": {"shape": "sine", "amplitude_um": 2.0, "frequency_hz": 20.0},
            "continuous": true,
            "timeout_s": 0.5,
        }),
    );
    assert_eq!(r["stopped"], true, "{r}");
    let st = c.ok("status", json!({}));
    assert_eq!(
        st["activity"], "idle",
        "the wave does not outlive its wait: {st}"
    );
}

#[test]
fn refused_waves_change_nothing() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    c.ok(
        "move",
        json!({"x_um": 9.0, "y_um": 9.0, "wait": true, "timeout_s": 20}),
    );
    c.ok("param_set", json!({"name": "x.soft.max_um", "value": 12.0}));
    let before = motion(&mut c);
    let sine = |a: f64, f: f64| json!({"shape": "sine", "amplitude_um": a, "frequency_hz": f, "offset_um": 9.0});
    let m = c.err("wave", json!({"x": sine(5.0, 2.0)}), "out_of_range");
    assert_eq!(
        m,
        "x: the wave spans [4.000, 14.000] µm, outside the soft limits [0.5, 12] µm \
         (x.soft.min_um, x.soft.max_um); nothing moved"
    );
    let m = c.err("wave", json!({"y": sine(5.0, 200.0)}), "out_of_range");
    assert!(
        m.starts_with(
            "y: a sine of amplitude 5 µm at 200 Hz peaks at 6283 µm/s; waves are limited to \
             3050 µm/s (half the encoder's maximum speed, 6100 µm/s): at most 97 Hz"
        ),
        "{m}"
    );
    let long: Vec<f64> = (0..1025).map(|k| 9.0 + (k % 3) as f64 * 0.1).collect();
    let m = c.err(
        "wave",
        json!({"x": {"shape": "table", "points_um": long, "rate_hz": 1000}}),
        "bad_request",
    );
    assert_eq!(
        m,
        "x: a table has 2 to 1024 points; this one has 1025; nothing moved"
    );
    let m = c.err(
        "wave",
        json!({"x": {"shape": "table", "points_um": [9.0, "ten"], "rate_hz": 100}}),
        "bad_request",
    );
    assert!(m.contains("bad parameters for `wave`"), "{m}");
    c.send_raw(
        br#"{"id": 31, "cmd": "wave", "x": {"shape": "sine", "amplitude_um": NaN, "frequency_hz": 2}}
"#,
    );
    let r = c.read_response();
    assert_eq!(r["error"]["code"], "bad_request", "{r}");
    // A malformed table file: the CLI names the line and sends nothing.
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("bad.csv");
    std::fs::write(&csv, "9.0\n9.5\nten\n").unwrap();
    let out = cli(
        Some(&d.addr.to_string()),
        &[
            "wave",
            "--x",
            "table",
            "--table",
            csv.to_str().unwrap(),
            "--rate",
            "100",
        ],
        Duration::from_secs(20),
    );
    out.assert_one_line_error(2);
    assert!(out.stderr.contains("line 3"), "{}", out.stderr);
    // A table faster than the 10 kHz loop: the daemon and the CLI name the limit.
    let fast = json!({"y": {"shape": "table", "points_um": [8.0, 9.0, 10.0], "rate_hz": 10001}});
    let m = c.err("wave", fast, "out_of_range");
    assert_eq!(
        m,
        "y: a table at 10001 points/s is faster than the control loop (10000 ticks/s), which \
         takes one point per tick at most (the others would be skipped): at most 10000 \
         points/s; nothing moved"
    );
    std::fs::write(&csv, "8.0\n9.0\n10.0\n").unwrap();
    let args = [
        "wave",
        "--x",
        "table",
        "--table",
        csv.to_str().unwrap(),
        "--rate",
        "20000",
    ];
    let out = cli(Some(&d.addr.to_string()), &args, Duration::from_secs(20));
    out.assert_one_line_error(2);
    assert!(
        out.stderr.contains(
            "--rate: x: a table at 20000 points/s is faster than the control loop (10000 ticks/s)"
        ) && out.stderr.contains("at most 10000 points/s"),
        "{}",
        out.stderr
    );
    assert_eq!(motion(&mut c), before, "nothing changed");
    let events: Vec<Value> = std::iter::from_fn(|| c.next_event(Duration::from_millis(50)))
        .take(1000)
        .collect();
    assert!(
        events.iter().all(|e| e["event"] != "wave_done"),
        "{events:?}"
    );
}

/// The minimum-jerk transition from 0 to 1 (the square's edges): `10s³ − 15s⁴ + 6s⁵`.
fn min_jerk(s: f64) -> f64 {
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

/// `offset ± a`, edges of `rise_s` centred on u = 0 (rising) and u = ½ (falling).
fn square(tau: f64, a: f64, f: f64, rise_s: f64, offset: f64) -> f64 {
    let u = (f * tau).rem_euclid(1.0);
    let h = 0.5 * rise_s * f;
    let edge = |from: f64, to: f64, s: f64| offset + a * (from + (to - from) * min_jerk(s));
    if u < h {
        edge(-1.0, 1.0, (u + h) / (2.0 * h))
    } else if u < 0.5 - h {
        offset + a
    } else if u < 0.5 + h {
        edge(1.0, -1.0, (u - 0.5 + h) / (2.0 * h))
    } else if u < 1.0 - h {
        offset - a
    } else {
        edge(-1.0, 1.0, (u - 1.0 + h) / (2.0 * h))
    }
}

/// `offset + a·tri(u)`: up from the offset, the peak at u = ¼, the trough at ¾.
fn triangle(tau: f64, a: f64, f: f64, offset: f64) -> f64 {
    let u = (f * tau).rem_euclid(1.0);
    offset + a * (1.0 - (4.0 * u - 1.0).abs()).max(4.0 * u - 4.0)
}

#[test]
fn a_square_and_a_triangle_are_recorded_as_their_formulas() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    // Unshaped, the reference is the waveform itself.
    c.ok("param_set", json!({"name": "shaper.kind", "value": "off"}));
    let rec = c.ok("record_start", json!({"name": "shaped.mcap"}));
    let path = rec["path"].as_str().unwrap().to_string();
    // Edges of 10 ms, not the default tenth of the period.
    let (a, f, rise) = (2.0, 5.0, 0.01);
    let r = c.ok(
        "wave",
        json!({
            "x": {"shape": "square", "amplitude_um": a, "frequency_hz": f, "rise_s": rise,
                  "offset_um": 9.0},
            "y": {"shape": "triangle", "amplitude_um": 1.5, "frequency_hz": f, "offset_um": 8.0},
            "cycles": 2,
        }),
    );
    assert_eq!(r["stopped"], false, "{r}");
    c.ok("record_stop", json!({}));
    let rec = read_recording(Path::new(&path));
    // Both start at their offsets (a square's rising edge is centred on its start).
    let k0 = wave_start(&rec, [9.0, 8.0]);
    let t0 = rec.t_s[k0];
    // One period (0.2 s) of ramp, then the two measured periods at wave time t − t0 − ramp/2.
    let (ramp, window) = (0.2, 0.4);
    let (mut n, mut on_edges, mut highs) = (0usize, 0usize, 0usize);
    for k in k0..rec.t_s.len() {
        let t = rec.t_s[k] - t0;
        if !(t >= ramp + 1e-7 && t < ramp + window - 1e-7) {
            continue;
        }
        let tau = t - ramp / 2.0;
        let want = [square(tau, a, f, rise, 9.0), triangle(tau, 1.5, f, 8.0)];
        for (ax, (got, want)) in rec.reference_um[k].iter().zip(want).enumerate() {
            assert!(
                (got - want).abs() < 1e-9,
                "axis {ax} at t = {t}: {got} vs {want}"
            );
        }
        let x = want[0] - 9.0;
        if x.abs() < a - 1e-6 {
            on_edges += 1;
        } else if x > 0.0 {
            highs += 1;
        }
        n += 1;
    }
    // 10 kHz over 0.4 s: 4000 ticks; 2 periods × 2 edges of 10 ms on the edges (400), the
    // high level 2 × (100 − 10) ms (1800).
    assert!(n > 3900, "{n} samples in the window");
    assert!(
        (380..=420).contains(&on_edges),
        "{on_edges} ticks on the edges"
    );
    assert!((1780..=1820).contains(&highs), "{highs} ticks high");
    // The edges' steepest speed is a minimum-jerk edge's, 15/8 · 2A / rise_s.
    let dt = rec.t_s[k0 + 1] - rec.t_s[k0];
    let peak = (k0 + 1..rec.t_s.len() - 1)
        .filter(|&k| rec.t_s[k] - t0 >= ramp && rec.t_s[k] - t0 < ramp + window)
        .map(|k| (rec.reference_um[k + 1][0] - rec.reference_um[k - 1][0]).abs() / (2.0 * dt))
        .fold(0.0f64, f64::max);
    let want = 1.875 * 2.0 * a / rise;
    assert!((peak - want).abs() < 0.01 * want, "{peak} µm/s, not {want}");
}
