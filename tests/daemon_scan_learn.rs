//! Learning scans (`scan` with `learn: N`) and the feedforward modes' bound on a scan's speed,
//! against the real daemon (simulated stage), over the protocol and from `pas-cli`.
//!
//! - `a_learning_scan_learns_frame_by_frame_and_continues_from_what_it_kept` — six frames
//!   of a serpentine raster in `pi`, recorded: the answer has a row per frame in order, its
//!   lines and errors are the last frame's, the correction's peak grows and the RMS error
//!   along x falls by more than 30 % from the first frame to the last; the recording has
//!   a `scan_frame` per frame with the answer's figures, each after its frame's six
//!   `scan_line`s; a second learning scan of one frame continues from the kept correction
//!   (its error stays near the last frame's, 20 % or more below the first's), while a plain scan of
//!   the same raster, which applies none, is back at the first frame's error.
//! - `learning_refusals_change_nothing` — 0 and 101 frames, frames that together last more
//!   than 600 s (the most that fit named), a mode without the PI: each refused with its code
//!   and the stage stays idle where it was.
//! - `a_mode_with_a_feedforward_refuses_a_scan_too_fast_for_it` — the experiment's 15 µm
//!   raster at 50 lines/s is refused in `pi-lffc` (`out_of_range`, the mode's limit and the
//!   highest line rate that passes in it named), the stage idle where it was; the rate named
//!   is accepted (and stopped at once); in `pi` the 50 lines/s scan is accepted.
//! - `cli_scan_learn_prints_the_frames_then_the_last_frames_lines` — `pas-cli scan --learn 3`
//!   prints a row per frame, then the last frame's lines; `--learn 0` exits 2 before
//!   connecting.
//! - `a_stop_from_a_second_connection_ends_a_learning_scan_with_its_frames_so_far` — an
//!   observer's `stop` (no lease) in the third frame of a twenty-frame learning scan waiting
//!   on the lease holder's connection: the scan answers `stopped: true` with a row per frame
//!   over (the `scan_frame` events' figures, in order) and the frame in progress's lines (a
//!   row per `scan_line` after the last frame, fewer than six); the stage is idle, holds its
//!   reference and settles there; the next command (a move with `wait`) runs.
//! - `the_mode_cannot_change_while_a_scan_runs` — a 50 lines/s scan accepted in `pi` (no
//!   feedforward to bound it), plain and learning: a `mode pi-lffc` during it is refused
//!   `busy` and the mode stays `pi` (a switch would bypass the feedforward modes' speed
//!   bound, which is checked when a scan starts).
//! - `a_vanished_holder_ends_its_learning_scan_and_the_correction_learned_stays` — the lease
//!   holder of a twenty-frame learning scan closes its connection in the fourth frame: the
//!   scan stops (`server.stop_on_disconnect`), the lease is free, the servo on, no fault, the
//!   stage holds; the next client's one-frame learning scan continues from the three frames'
//!   correction (its x error under 90 % of the first frame's and of a plain scan's).

mod common;

use common::cli::cli;
use common::{xy, Daemon};
use serde_json::{json, Value};
use std::path::Path;
use std::time::Duration;

/// Every `/pas/event` message of a recording.
fn recorded_events(path: &Path) -> Vec<Value> {
    let bytes = std::fs::read(path).expect("recording exists");
    let mut events = Vec::new();
    for m in mcap::MessageStream::new(&bytes).expect("MCAP magic") {
        let m = m.expect("a whole recording");
        if m.channel.topic == "/pas/event" {
            events.push(serde_json::from_slice(&m.data).expect("JSON message"));
        }
    }
    events
}

/// The `scan_frame` events of a learning scan seen so far, and the `scan_line`s after the
/// last of them (the frame in progress).
#[derive(Default)]
struct FrameEvents {
    frames: Vec<Value>,
    lines_after: Vec<Value>,
}

impl FrameEvents {
    fn take(&mut self, e: Value) {
        match e["event"].as_str() {
            Some("scan_frame") => {
                self.frames.push(e);
                self.lines_after.clear();
            }
            Some("scan_line") => self.lines_after.push(e),
            _ => {}
        }
    }

    /// Takes every line `c` has ready (each read bounded by 10 ms); the scan still runs, so
    /// none of them is its answer.
    fn read_while_running(&mut self, c: &mut common::Raw) {
        while let Some(e) = c.try_read_json(Duration::from_millis(10)) {
            assert!(e.get("ok").is_none(), "the scan answered early: {e}");
            self.take(e);
        }
    }
}

fn raster(learn: Option<u32>) -> Value {
    let mut p = json!({"x_um": [3.0, 15.0], "y_um": [4.0, 14.0], "lines": 6,
                       "line_rate_hz": 10.0, "serpentine": true});
    if let Some(n) = learn {
        p["learn"] = json!(n);
    }
    p
}

#[test]
fn a_learning_scan_learns_frame_by_frame_and_continues_from_what_it_kept() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    // In pi: the uncalibrated LFFC of a fresh daemon may drive the stage past the encoder's
    // speed on the steep part of the hysteresis.
    c.ok("mode", json!({"mode": "pi"}));
    c.ok("record_start", json!({"name": "learn.mcap"}));
    let r = c.ok("scan", raster(Some(6)));
    let rec = c.ok("record_stop", json!({}));

    let frames = r["frames"].as_array().expect("frames");
    let numbers: Vec<u64> = frames
        .iter()
        .map(|f| f["frame"].as_u64().unwrap())
        .collect();
    assert_eq!(numbers, [1, 2, 3, 4, 5, 6], "{r}");
    let rms_x = |f: &Value| xy(&f["rms_error_um"])[0];
    let peak_x = |f: &Value| xy(&f["peak_correction_duty"])[0];
    let (first, last) = (&frames[0], &frames[5]);
    assert!(rms_x(last) < 0.7 * rms_x(first), "x learned: {r}");
    assert!(0.0 < peak_x(first) && peak_x(first) < peak_x(last), "{r}");
    let lines = r["lines"].as_array().expect("lines");
    let numbers: Vec<u64> = lines.iter().map(|l| l["line"].as_u64().unwrap()).collect();
    assert_eq!(numbers, [0, 1, 2, 3, 4, 5], "the last frame's lines: {r}");
    assert_eq!(r["rms_error_um"], last["rms_error_um"], "{r}");
    assert_eq!(r["max_error_um"], last["max_error_um"], "{r}");

    // The recording: per frame its six lines, then its scan_frame with the answer's row.
    let events = recorded_events(Path::new(rec["path"].as_str().unwrap()));
    let mut seen = Vec::new();
    let mut lines_in_frame = 0;
    for e in &events {
        match e["event"].as_str() {
            Some("scan_line") => lines_in_frame += 1,
            Some("scan_frame") => {
                assert_eq!(lines_in_frame, 6, "{e}");
                lines_in_frame = 0;
                let row = &frames[seen.len()];
                for key in ["frame", "max_error_um", "rms_error_um"] {
                    let (a, b) = (&e[key], &row[key]);
                    let close = match (a.as_array(), b.as_array()) {
                        (Some(a), Some(b)) => a
                            .iter()
                            .zip(b)
                            .all(|(a, b)| (a.as_f64().unwrap() - b.as_f64().unwrap()).abs() < 1e-4),
                        _ => a == b,
                    };
                    assert!(close, "{key}: recorded {e}, answered {row}");
                }
                seen.push(e["frame"].as_u64().unwrap());
            }
            _ => {}
        }
    }
    assert_eq!(seen, [1, 2, 3, 4, 5, 6], "{events:?}");

    // One more learning frame continues from the correction kept.
    let again = c.ok("scan", raster(Some(1)));
    let cont = &again["frames"][0];
    assert_eq!(cont["frame"], 1, "{again}");
    assert!(rms_x(cont) < 1.3 * rms_x(last), "continued: {again}");
    assert!(rms_x(cont) < 0.8 * rms_x(first), "continued: {again}");
    // A plain scan applies no correction: back at the first frame's error.
    let plain = c.ok("scan", raster(None));
    assert!(plain.get("frames").is_none(), "{plain}");
    let plain_x = xy(&plain["rms_error_um"])[0];
    assert!(plain_x > 0.85 * rms_x(first), "{plain} vs {first}");
    let st = c.ok("status", json!({}));
    assert_eq!(st["activity"], "idle", "{st}");
}

#[test]
fn learning_refusals_change_nothing() {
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
    for n in [0, 101] {
        let msg = c.err("scan", raster(Some(n)), "bad_request");
        assert!(msg.contains("learn"), "{msg}");
        assert_eq!(held(&mut c), before);
    }
    // 6 lines at 0.5 lines/s: 12 s a frame, so 50 frames fit in 600 s and 51 do not.
    let mut slow = raster(Some(51));
    slow["line_rate_hz"] = json!(0.5);
    let msg = c.err("scan", slow, "bad_request");
    assert!(
        msg.contains("51 frames")
            && msg.contains("at most 600 s")
            && msg.contains("at most 50 frames"),
        "{msg}"
    );
    assert_eq!(held(&mut c), before);
    // The correction is learned from the PI's effort.
    c.ok("mode", json!({"mode": "lffc"}));
    let msg = c.err("scan", raster(Some(2)), "bad_request");
    assert!(msg.contains("needs a mode with the PI"), "{msg}");
    assert_eq!(held(&mut c), before);
}

#[test]
fn a_mode_with_a_feedforward_refuses_a_scan_too_fast_for_it() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    c.ok("mode", json!({"mode": "pi-lffc"}));
    let fast = |rate: f64, wait: bool| {
        json!({"x_um": [1.75, 16.75], "y_um": [1.75, 16.75], "lines": 16,
               "line_rate_hz": rate, "serpentine": true, "wait": wait})
    };
    let before = c.ok("status", json!({}));
    let msg = c.err("scan", fast(50.0, true), "out_of_range");
    assert!(
        msg.contains("x at 882 µm/s along its lines")
            && msg.contains("in mode pi-lffc scans are limited to 610 µm/s")
            && msg.contains("at most 34.5 lines/s at this size in pi-lffc"),
        "{msg}"
    );
    let st = c.ok("status", json!({}));
    assert_eq!(st["activity"], "idle", "{st}");
    assert_eq!(st["target_um"], before["target_um"], "{st}");
    // What it names passes.
    let started = c.ok("scan", fast(34.5, false));
    assert_eq!(started["started"], true, "{started}");
    c.ok("stop", json!({}));
    // The bound is the feedforward's: pi alone takes the fast scan.
    c.ok("mode", json!({"mode": "pi"}));
    let started = c.ok("scan", fast(50.0, false));
    assert_eq!(started["started"], true, "{started}");
    c.ok("stop", json!({}));
}

#[test]
fn cli_scan_learn_prints_the_frames_then_the_last_frames_lines() {
    let d = Daemon::start(&[]);
    let addr = d.addr.to_string();
    let t = Duration::from_secs(60);
    assert_eq!(cli(Some(&addr), &["servo", "on"], t).code, 0);
    assert_eq!(cli(Some(&addr), &["mode", "pi"], t).code, 0);
    let base = [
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
        "--learn",
    ];
    let mut args = base.to_vec();
    args.push("3");
    let out = cli(Some(&addr), &args, t);
    assert_eq!(out.code, 0, "{} {}", out.stdout, out.stderr);
    let text: Vec<&str> = out.stdout.lines().collect();
    let header = text
        .iter()
        .position(|l| l.trim_start().starts_with("frame"))
        .unwrap_or_else(|| panic!("{}", out.stdout));
    for k in 0..3 {
        let row: Vec<&str> = text[header + 1 + k].split_whitespace().collect();
        assert_eq!(row.len(), 7, "{}", out.stdout);
        assert_eq!(row[0], (k + 1).to_string(), "{}", out.stdout);
    }
    assert_eq!(text[header + 4], "the last frame:", "{}", out.stdout);
    let lines = text
        .iter()
        .position(|l| l.trim_start().starts_with("line"))
        .unwrap();
    assert!(lines > header + 4, "{}", out.stdout);
    for k in 0..4 {
        let row: Vec<&str> = text[lines + 1 + k].split_whitespace().collect();
        assert_eq!(row[0], k.to_string(), "{}", out.stdout);
    }
    assert!(
        text[lines + 5].trim_start().starts_with("all"),
        "{}",
        out.stdout
    );

    let mut zero = base.to_vec();
    zero.push("0");
    let out = cli(Some(&addr), &zero, t);
    assert_eq!(out.code, 2, "{} {}", out.stdout, out.stderr);
    assert!(
        out.stderr.contains("--learn takes 1 to 100 frames"),
        "{}",
        out.stderr
    );
}

#[test]
fn a_stop_from_a_second_connection_ends_a_learning_scan_with_its_frames_so_far() {
    let d = Daemon::start(&[]);
    let mut holder = d.connect();
    holder.ok("servo", json!({"on": true}));
    holder.ok("mode", json!({"mode": "pi"}));
    // Twenty frames of six lines at 10 lines/s: it runs for about 14 s unless stopped.
    let mut scan = raster(Some(20));
    scan["id"] = json!(91);
    scan["cmd"] = json!("scan");
    holder.send(&scan);
    // The lease holder sees the events: two frames, then a line of the third.
    let mut seen = FrameEvents::default();
    common::wait_until("two frames and a line of the third", || {
        seen.read_while_running(&mut holder);
        if seen.frames.len() >= 2 && !seen.lines_after.is_empty() {
            Ok(())
        } else {
            Err((seen.frames.len(), seen.lines_after.len()))
        }
    });
    let mut observer = d.connect();
    observer.ok("stop", json!({}));
    // Bounded by the read's own limit: a wait that outlived the stop fails here.
    let r = holder.read_response();
    assert_eq!(r["id"], 91);
    assert_eq!(r["ok"], true, "a stopped learning scan answers: {r}");
    let res = &r["result"];
    assert_eq!(res["stopped"], true, "{r}");
    while let Some(e) = holder.events.pop_front() {
        seen.take(e);
    }
    let FrameEvents {
        frames: frames_seen,
        lines_after,
    } = seen;
    // A row per frame over, in order, with the frame events' figures; the frame in progress
    // is the answer's lines, a row per scan_line after the last frame's.
    let rows = res["frames"].as_array().expect("frames");
    assert!((2..20).contains(&rows.len()), "{r}");
    assert_eq!(rows.len(), frames_seen.len(), "{r}");
    for (k, (row, e)) in rows.iter().zip(&frames_seen).enumerate() {
        assert_eq!(row["frame"], k + 1, "{r}");
        assert_eq!(e["frame"], k + 1);
        let (a, b) = (xy(&row["rms_error_um"]), xy(&e["rms_error_um"]));
        assert!(
            (0..2).all(|i| (a[i] - b[i]).abs() <= 1e-4),
            "{row} against {e}"
        );
    }
    let lines = res["lines"].as_array().expect("lines");
    assert_eq!(lines.len(), lines_after.len(), "{r}");
    assert!(lines.len() < 6, "stopped mid-frame: {r}");
    // Idle, holding where it stopped; the next command runs and moves the stage.
    let st = observer.ok("status", json!({}));
    assert_eq!(st["activity"], "idle", "{st}");
    assert_eq!(st["target_um"], st["reference_um"], "it holds: {st}");
    let held = xy(&st["reference_um"]);
    common::wait_until("the stage at its held reference", || {
        let st = observer.ok("status", json!({}));
        let (p, r) = (xy(&st["position_um"]), xy(&st["reference_um"]));
        if r == held && (0..2).all(|a| (p[a] - r[a]).abs() < 0.2) {
            Ok(())
        } else {
            Err(st)
        }
    });
    let m = holder.ok(
        "move",
        json!({"x_um": 9.0, "y_um": 9.0, "wait": true, "timeout_s": 10}),
    );
    assert_eq!(m["settled"], true, "{m}");
    let st = holder.ok("status", json!({}));
    assert_eq!(xy(&st["target_um"]), [9.0, 9.0], "{st}");
}

#[test]
fn the_mode_cannot_change_while_a_scan_runs() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    c.ok("mode", json!({"mode": "pi"}));
    // 50 lines/s is accepted in pi, which has no feedforward to bound it; a switch to a mode
    // with one in the middle of the scan would bypass that bound.
    for learn in [None, Some(3)] {
        let mut p = json!({"x_um": [1.75, 16.75], "y_um": [1.75, 16.75], "lines": 16,
                           "line_rate_hz": 50.0, "serpentine": true, "wait": false});
        if let Some(n) = learn {
            p["learn"] = json!(n);
        }
        let started = c.ok("scan", p);
        assert_eq!(started["started"], true, "{started}");
        let msg = c.err("mode", json!({"mode": "pi-lffc"}), "busy");
        assert!(msg.contains("a scan is running"), "{msg}");
        let st = c.ok("status", json!({}));
        assert_eq!(st["mode"], "pi", "{st}");
        assert_eq!(st["activity"], "scanning", "{st}");
        c.ok("stop", json!({}));
    }
}

#[test]
fn a_vanished_holder_ends_its_learning_scan_and_the_correction_learned_stays() {
    let d = Daemon::start(&[]);
    let mut holder = d.connect();
    holder.ok("servo", json!({"on": true}));
    holder.ok("mode", json!({"mode": "pi"}));
    let mut scan = raster(Some(20));
    scan["id"] = json!(17);
    scan["cmd"] = json!("scan");
    holder.send(&scan);
    // Three frames learned, then the holder goes away in the fourth.
    let mut seen = FrameEvents::default();
    common::wait_until("three frames", || {
        seen.read_while_running(&mut holder);
        if seen.frames.len() >= 3 {
            Ok(())
        } else {
            Err(seen.frames.len())
        }
    });
    let first_x = xy(&seen.frames[0]["rms_error_um"])[0];
    drop(holder);

    // Stopped (server.stop_on_disconnect, the default), the lease free, nothing latched.
    let mut next = d.connect();
    let st = common::wait_until("the scan ended and the lease free", || {
        let st = next.ok("status", json!({}));
        if st["activity"] == "idle" && st["lease_held"] == false {
            Ok(st)
        } else {
            Err(st)
        }
    });
    assert_eq!(st["servo"], true, "{st}");
    assert!(st["fault"].is_null(), "{st}");
    assert_eq!(st["target_um"], st["reference_um"], "it holds: {st}");

    // The next client takes the lease and continues from the correction the three frames
    // learned: its first frame is already well below the first frame's error, where a plain
    // scan (no correction applied) is back at it.
    let again = next.ok("scan", raster(Some(1)));
    let cont_x = xy(&again["frames"][0]["rms_error_um"])[0];
    let plain = next.ok("scan", raster(None));
    let plain_x = xy(&plain["rms_error_um"])[0];
    eprintln!("x RMS: first frame {first_x} µm, continued {cont_x} µm, plain {plain_x} µm");
    assert!(
        cont_x < 0.9 * first_x && cont_x < 0.9 * plain_x,
        "continued {cont_x} µm, first frame {first_x} µm, plain {plain_x} µm: {again}"
    );
}
