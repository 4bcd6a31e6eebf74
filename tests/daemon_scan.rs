//! Raster scans against the real daemon (simulated stage), over the protocol and from
//! `pas-cli`.
//!
//! - `a_scan_is_recorded_with_one_line_start_per_line` — a serpentine scan of 6 lines,
//!   recorded: the answer has one row per line, in order, each max ≥ RMS, the overall max the
//!   lines' max; the recording's `/pas/event` has exactly one `scan_line_start` per line, in
//!   order, a line period apart, each at a tick where the reference is at that line's start
//!   (A for even lines, B for odd ones) and on its y; a `scan_line` per line with the
//!   answer's figures; one `scan_done`; and the `scan` command itself.
//! - `refusals_change_nothing` — a path outside the soft limits (the limits and what would
//!   fit named), outside the workspace with its overscan, too fast (the highest line rate
//!   named), 0 lines, a missing (`null`, what a NaN becomes in JSON) line rate: each refused
//!   with its code, and the stage stays idle where it was.
//! - `a_stop_from_a_second_connection_ends_a_scan_with_its_lines` — an observer's `stop` (no
//!   lease) after two lines of a six-line scan waiting on the lease holder's connection: the
//!   scan answers with `stopped: true` and exactly the rows of the `scan_line` events that
//!   came before the answer (their figures), the overall max theirs; `scan_done` (stopped,
//!   their count) came before the answer, early in loop time; the stage is idle and holds.
//!   (The scan answered `busy` without its lines.)
//! - `cli_scan_prints_the_table_and_json` — `pas-cli scan` prints a row per line and the
//!   overall row; `--json` the daemon's answer; a refused scan exits 1 with one line naming
//!   the limit; `--line-rate NaN` exits 2 before connecting.
//! - `every_scan_done_reaches_the_client_before_the_scans_answer_beside_a_busy_host` — 10
//!   short scans in a row while four threads keep the host's cores busy: each answer comes
//!   after its `scan_done`. (Under load the answer overtook the event pump's last events.)

mod common;

use common::cli::cli;
use common::recording::read_recording;
use common::{xy, Daemon};
use serde_json::{json, Value};
use std::path::Path;
use std::time::Duration;

/// Tick period of the daemon's default 10 kHz loop, s.
const TICK_S: f64 = 1e-4;

fn scan_params() -> Value {
    json!({"x_um": [3.0, 15.0], "y_um": [4.0, 14.0], "lines": 6, "line_rate_hz": 10.0,
           "serpentine": true})
}

#[test]
fn a_scan_is_recorded_with_one_line_start_per_line() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    // In pi: the uncalibrated LFFC of a fresh daemon may drive the stage past the encoder's
    // speed on the steep part of the hysteresis.
    c.ok("mode", json!({"mode": "pi"}));
    c.ok("record_start", json!({"name": "scan.mcap"}));
    let r = c.ok("scan", scan_params());
    let rec = c.ok("record_stop", json!({}));

    let lines = r["lines"].as_array().expect("lines");
    assert_eq!(lines.len(), 6, "{r}");
    let mut max = [0.0f64; 2];
    for (k, l) in lines.iter().enumerate() {
        assert_eq!(l["line"], k, "{r}");
        let (m, rms) = (xy(&l["max_error_um"]), xy(&l["rms_error_um"]));
        for a in 0..2 {
            assert!(rms[a] >= 0.0 && rms[a] <= m[a], "line {k}: {l}");
            max[a] = max[a].max(m[a]);
        }
    }
    assert_eq!(xy(&r["max_error_um"]), max, "{r}");
    // 12 µm in 85 ms (a 0.1 s pass less its 15 % turnaround).
    let speed = r["line_speed_um_per_s"].as_f64().unwrap();
    assert!((speed - 12.0 / 0.085).abs() < 1e-6, "{r}");

    let rec = read_recording(Path::new(rec["path"].as_str().unwrap()));
    let events = &rec.events;
    let samples: Vec<(f64, [f64; 2])> = rec
        .t_s
        .iter()
        .copied()
        .zip(rec.reference_um.iter().copied())
        .collect();
    let named =
        |name: &str| -> Vec<&Value> { events.iter().filter(|e| e["event"] == name).collect() };
    let starts = named("scan_line_start");
    assert_eq!(starts.len(), 6, "{events:?}");
    let reference_at = |t: f64| {
        samples
            .iter()
            .find(|(ts, _)| (ts - t).abs() < TICK_S / 2.0)
            .map(|s| s.1)
            .unwrap_or_else(|| panic!("no sample at {t}"))
    };
    for (k, e) in starts.iter().enumerate() {
        assert_eq!(e["line"], k, "{e}");
        let t = e["t_s"].as_f64().unwrap();
        if k > 0 {
            let dt = t - starts[k - 1]["t_s"].as_f64().unwrap();
            assert!(
                (dt - 0.1).abs() <= 1.5 * TICK_S,
                "line {k} {dt} s after the last"
            );
        }
        // The mark is where the line starts: at A or B (one tick's travel), on its y.
        let r = reference_at(t);
        let a = if k % 2 == 0 { 3.0 } else { 15.0 };
        assert!((r[0] - a).abs() <= speed * TICK_S + 1e-9, "line {k}: {r:?}");
        assert!(
            (r[1] - (4.0 + 2.0 * k as f64)).abs() < 1e-9,
            "line {k}: {r:?}"
        );
    }
    let ends = named("scan_line");
    assert_eq!(ends.len(), 6);
    for (k, e) in ends.iter().enumerate() {
        assert_eq!(e["line"], k);
        let t = e["t_s"].as_f64().unwrap();
        assert!(t > starts[k]["t_s"].as_f64().unwrap());
        // The answer's rows are these events' figures (rounded to 0.1 nm).
        for a in 0..2 {
            let got = xy(&lines[k]["rms_error_um"])[a];
            assert!(
                (xy(&e["rms_error_um"])[a] - got).abs() <= 0.5e-4,
                "{e} vs {}",
                lines[k]
            );
        }
    }
    assert_eq!(named("scan_done").len(), 1);
    assert_eq!(named("scan_done")[0]["lines"], 6);
    assert!(events
        .iter()
        .any(|e| e["event"] == "command" && e["cmd"] == "scan"));
    assert_eq!(c.ok("status", json!({}))["activity"], "idle");
}

#[test]
fn refusals_change_nothing() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    let m = c.ok(
        "move",
        json!({"x_um": 8.0, "y_um": 9.0, "wait": true, "timeout_s": 10}),
    );
    assert_eq!(m["settled"], true, "{m}");
    let held = |c: &mut common::Raw| {
        let st = c.ok("status", json!({}));
        assert_eq!(st["activity"], "idle", "{st}");
        (xy(&st["target_um"]), xy(&st["reference_um"]))
    };
    let before = held(&mut c);

    c.ok("param_set", json!({"name": "x.soft.min_um", "value": 3.5}));
    let msg = c.err("scan", scan_params(), "out_of_range");
    assert!(msg.starts_with("the scan's path spans x ["), "{msg}");
    assert!(
        msg.contains("outside the soft limits [3.5, 18] µm (x.soft.min_um, x.soft.max_um)"),
        "{msg}"
    );
    // What it names fits: lines of 12 µm within [4.228, 17.272] µm.
    assert!(
        msg.ends_with("lines within [4.228, 17.272] µm fit with this overscan; nothing moved"),
        "{msg}"
    );
    assert_eq!(held(&mut c), before);
    c.ok("param_set", json!({"name": "x.soft.min_um", "value": 0.5}));

    // The lines fit the workspace, their overscan does not.
    let mut wide = scan_params();
    wide["x_um"] = json!([0.6, 17.9]);
    let msg = c.err("scan", wide, "out_of_range");
    assert!(msg.contains("outside the workspace [0.5, 18] µm"), "{msg}");
    assert!(msg.contains("of overscan at each end"), "{msg}");
    assert_eq!(held(&mut c), before);

    // 12 µm at 200 lines/s without serpentine: 12 / (0.85 · 2.5 ms) = 5647 µm/s.
    let mut fast = scan_params();
    fast["line_rate_hz"] = json!(200.0);
    fast["serpentine"] = json!(false);
    let msg = c.err("scan", fast, "out_of_range");
    assert!(
        msg.contains("x at up to 5647 µm/s along its lines"),
        "{msg}"
    );
    assert!(msg.contains("at most 108.0 lines/s at this size"), "{msg}");
    assert_eq!(held(&mut c), before);

    let mut none = scan_params();
    none["lines"] = json!(0);
    let msg = c.err("scan", none, "bad_request");
    assert!(msg.contains("lines"), "{msg}");
    let mut nan = scan_params();
    nan["line_rate_hz"] = Value::Null;
    c.err("scan", nan, "bad_request");
    assert_eq!(held(&mut c), before);
}

#[test]
fn a_stop_from_a_second_connection_ends_a_scan_with_its_lines() {
    let d = Daemon::start(&[]);
    let mut holder = d.connect();
    holder.ok("servo", json!({"on": true}));
    // Six lines at 2 lines/s: it runs for seconds unless stopped.
    holder.send(
        &json!({"id": 77, "cmd": "scan", "x_um": [3.0, 15.0], "y_um": [4.0, 14.0],
                        "lines": 6, "line_rate_hz": 2.0}),
    );
    // The lease holder sees the events: two lines measured, then the stop.
    let mut seen = Vec::new();
    let mut first_start = None;
    common::wait_until("two lines measured", || {
        while let Some(e) = holder.try_read_json(Duration::from_millis(10)) {
            assert!(e.get("ok").is_none(), "the scan answered early: {e}");
            if e["event"] == "scan_line_start" && first_start.is_none() {
                first_start = e["t_s"].as_f64();
            }
            if e["event"] == "scan_line" {
                seen.push(e);
            }
        }
        if seen.len() >= 2 {
            Ok(())
        } else {
            Err(seen.len())
        }
    });
    let mut observer = d.connect();
    observer.ok("stop", json!({}));
    // Bounded by the read's own limit: a wait that outlived the stop fails here.
    let r = holder.read_response();
    assert_eq!(r["id"], 77);
    assert_eq!(r["ok"], true, "a stopped scan answers with its lines: {r}");
    let res = &r["result"];
    assert_eq!(res["stopped"], true, "{r}");
    assert!(res.get("missing_lines").is_none(), "{r}");
    let mut done = Vec::new();
    while let Some(e) = holder.events.pop_front() {
        match e["event"].as_str() {
            Some("scan_line") => seen.push(e),
            Some("scan_done") => done.push(e),
            _ => {}
        }
    }
    let rows = res["lines"].as_array().unwrap();
    assert!(
        (2..6).contains(&rows.len()),
        "the lines measured before the stop: {r}"
    );
    assert_eq!(rows.len(), seen.len(), "a row per scan_line event: {r}");
    let mut max = [0.0f64; 2];
    for (k, (row, e)) in rows.iter().zip(&seen).enumerate() {
        assert_eq!(row["line"], k, "{r}");
        assert_eq!(e["line"], k);
        let (m, want) = (xy(&row["max_error_um"]), xy(&e["max_error_um"]));
        for (a, top) in max.iter_mut().enumerate() {
            assert!((m[a] - want[a]).abs() <= 1e-4, "row {k}: {row} against {e}");
            *top = top.max(want[a]);
        }
    }
    let overall = xy(&res["max_error_um"]);
    assert!((0..2).all(|a| (overall[a] - max[a]).abs() <= 1e-4), "{r}");
    assert_eq!(done.len(), 1, "one scan_done before the answer: {done:?}");
    assert_eq!(done[0]["stopped"], true);
    assert_eq!(done[0]["lines"], rows.len());
    // Ended early in loop time: the six lines last 3 s.
    let ran_s = done[0]["t_s"].as_f64().unwrap() - first_start.unwrap();
    assert!(
        ran_s < 0.9 * res["duration_s"].as_f64().unwrap(),
        "{ran_s} s: {r}"
    );
    let st = observer.ok("status", json!({}));
    assert_eq!(st["activity"], "idle", "{st}");
    assert_eq!(st["target_um"], st["reference_um"], "it holds: {st}");
}

#[test]
fn cli_scan_prints_the_table_and_json() {
    let d = Daemon::start(&[]);
    let addr = d.addr.to_string();
    let t = Duration::from_secs(30);
    assert_eq!(cli(Some(&addr), &["servo", "on"], t).code, 0);
    assert_eq!(cli(Some(&addr), &["mode", "pi"], t).code, 0);
    let args = [
        "scan",
        "--x",
        "3",
        "15",
        "--y",
        "4",
        "14",
        "--lines",
        "4",
        "--line-rate",
        "10",
        "--serpentine",
    ];
    let out = cli(Some(&addr), &args, t);
    assert_eq!(out.code, 0, "{} {}", out.stdout, out.stderr);
    let text: Vec<&str> = out.stdout.lines().collect();
    assert!(
        text[0].starts_with("scan: 4 lines of 12.000 µm at 10 lines/s (serpentine), 141.2 µm/s"),
        "{}",
        out.stdout
    );
    let header = text
        .iter()
        .position(|l| l.trim_start().starts_with("line"))
        .unwrap();
    for k in 0..4 {
        let row: Vec<&str> = text[header + 1 + k].split_whitespace().collect();
        assert_eq!(row.len(), 5, "{}", out.stdout);
        assert_eq!(row[0], k.to_string());
        let max_x: f64 = row[1].parse().unwrap();
        let rms_x: f64 = row[3].parse().unwrap();
        assert!(rms_x <= max_x, "{}", out.stdout);
    }
    assert!(
        text[header + 5].trim_start().starts_with("all"),
        "{}",
        out.stdout
    );

    let mut json_args = vec!["--json"];
    json_args.extend_from_slice(&args);
    let j = cli(Some(&addr), &json_args, t).json();
    assert_eq!(j["lines"].as_array().map(Vec::len), Some(4), "{j}");

    let refused = cli(
        Some(&addr),
        &[
            "scan",
            "--x",
            "0.6",
            "17.9",
            "--y",
            "4",
            "14",
            "--lines",
            "4",
            "--line-rate",
            "20",
        ],
        t,
    );
    refused.assert_one_line_error(1);
    assert!(
        refused
            .stderr
            .contains("outside the workspace [0.5, 18] µm"),
        "{}",
        refused.stderr
    );

    let nan = cli(
        Some(&addr),
        &[
            "scan",
            "--x",
            "3",
            "15",
            "--y",
            "4",
            "14",
            "--lines",
            "4",
            "--line-rate",
            "NaN",
        ],
        t,
    );
    nan.assert_one_line_error(2);
    assert!(
        nan.stderr.contains("--line-rate must be a finite number"),
        "{}",
        nan.stderr
    );
}

/// Threads that keep every core busy until dropped (bounded by the test that holds them):
/// the host of a CPU-bound build, beside which the daemon's tasks run late.
struct Hogs {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl Hogs {
    fn start(n: usize) -> Hogs {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let threads = (0..n)
            .map(|_| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    let until = std::time::Instant::now() + Duration::from_secs(60);
                    let mut x = 1u64;
                    while !stop.load(std::sync::atomic::Ordering::Relaxed)
                        && std::time::Instant::now() < until
                    {
                        for _ in 0..10_000 {
                            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
                        }
                        std::hint::black_box(x);
                    }
                })
            })
            .collect();
        Hogs { stop, threads }
    }
}

impl Drop for Hogs {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

#[test]
fn every_scan_done_reaches_the_client_before_the_scans_answer_beside_a_busy_host() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    let _hogs = Hogs::start(4);
    // Short scans, one after the other: the answer follows the scan's end event on the
    // daemon's side; the client must see the two in that order every time.
    for k in 0..10 {
        let res = c.ok(
            "scan",
            json!({"x_um": [5.0, 8.0], "y_um": [5.0, 5.5], "lines": 2, "line_rate_hz": 20.0}),
        );
        assert_eq!(res["lines"].as_array().map(|l| l.len()), Some(2), "{res}");
        let done: Vec<Value> = c
            .events
            .drain(..)
            .filter(|e| e["event"] == "scan_done")
            .collect();
        assert_eq!(
            done.len(),
            1,
            "scan {k}: its scan_done came before its answer, once: {done:?}"
        );
    }
}
