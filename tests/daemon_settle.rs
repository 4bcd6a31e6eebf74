//! The daemon's settle time of a waiting `move`, checked against its own recording.
//!
//! - `settle_s_is_the_recorded_entry_into_the_window_that_stayed` — two recorded moves, one
//!   with the default rule (two counts, 10 ms) and one with a configured wide window held for
//!   2 ms: the `move` result's `settle_s` and the `move_settled` event's per-axis `settle_s`
//!   equal what the recording shows (from the tick of the recorded `move` command to the tick
//!   after the last sample outside the window), and `move_settled` comes no sooner than the
//!   settle time after that entry.

mod common;

use common::recording::{read_recording, Recording};
use common::{xy, Daemon, TEST_CONFIG};
use serde_json::{json, Value};
use std::path::Path;

/// One tick of the default 10 kHz loop, s.
const TICK_S: f64 = 1e-4;

/// Per axis, the settle time the recording shows for a move applied in the tick at
/// `applied_s` to `target_um` and settled at `settled_s`: the entry, after the last sample
/// outside `window_um`, counted from the applying tick.
fn recorded_settle_s(
    rec: &Recording,
    applied_s: f64,
    settled_s: f64,
    target_um: [f64; 2],
    window_um: f64,
) -> [f64; 2] {
    let span: Vec<_> = rec
        .t_s
        .iter()
        .zip(&rec.position_um)
        .filter(|(t, _)| **t >= applied_s - TICK_S / 2.0 && **t <= settled_s + TICK_S / 2.0)
        .collect();
    assert!(
        (*span[0].0 - applied_s).abs() < TICK_S / 2.0,
        "the applying tick is recorded"
    );
    [0, 1].map(|a| {
        let last_outside = span
            .iter()
            .rposition(|(_, p)| (p[a] - target_um[a]).abs() > window_um);
        match last_outside {
            None => 0.0,
            Some(i) => *span[i + 1].0 - applied_s,
        }
    })
}

/// Records one waiting move from the daemon `d`, returning its result and the recording.
fn recorded_move(d: &Daemon, name: &str, target_um: [f64; 2]) -> (Value, Recording) {
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    c.ok("record_start", json!({ "name": name }));
    let r = c.ok(
        "move",
        json!({"x_um": target_um[0], "y_um": target_um[1], "wait": true, "timeout_s": 10}),
    );
    let stop = c.ok("record_stop", json!({}));
    let rec = read_recording(Path::new(stop["path"].as_str().expect("path")));
    (r, rec)
}

fn check(d: &Daemon, name: &str, target_um: [f64; 2], window_um: f64, time_s: f64) {
    let (r, rec) = recorded_move(d, name, target_um);
    assert_eq!(r["settled"], true, "{r}");
    let applied_s = rec
        .events
        .iter()
        .find(|e| e["event"] == "command" && e["cmd"] == "move")
        .and_then(|e| e["t_s"].as_f64())
        .expect("the move command is recorded");
    let settled = rec
        .events
        .iter()
        .find(|e| e["event"] == "move_settled")
        .expect("move_settled is recorded");
    let settled_s = settled["t_s"].as_f64().unwrap();
    let event_settle = xy(&settled["settle_s"]);
    let want = recorded_settle_s(&rec, applied_s, settled_s, target_um, window_um);
    for a in 0..2 {
        assert!(
            (event_settle[a] - want[a]).abs() < TICK_S / 2.0,
            "{name} axis {a}: event {event_settle:?}, recording {want:?}"
        );
        assert!(want[a] > 0.0, "{name}: axis {a} started outside its window");
    }
    let result = r["settle_s"].as_f64().expect("settle_s in the result");
    assert!(
        (result - want[0].max(want[1])).abs() < TICK_S / 2.0,
        "{name}: result {result}, recording {want:?}"
    );
    // Settled no sooner than the settle time after the last entry (later if the profile
    // was still under way).
    let held = settled_s - applied_s - want[0].max(want[1]);
    assert!(
        held >= time_s - TICK_S / 2.0,
        "{name}: held {held} s, rule {time_s} s"
    );
}

#[test]
fn settle_s_is_the_recorded_entry_into_the_window_that_stayed() {
    let d = Daemon::start(&[]);
    check(&d, "default", [10.0, 6.0], 0.122, 0.01);
    drop(d);
    let wide = format!(
        "{TEST_CONFIG}\n[[stage.settle]]\nwindow_um = 0.5\ntime_s = 0.002\n\
         [[stage.settle]]\nwindow_um = 0.5\ntime_s = 0.002\n"
    );
    let d = Daemon::start_with_config(&wide, &[]);
    check(&d, "wide", [12.0, 4.0], 0.5, 0.002);
}
