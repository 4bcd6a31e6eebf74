//! Referencing against the real daemon (simulated stage started with an encoder offset),
//! over the protocol and from `pas-cli`.
//!
//! - `an_offset_stage_refuses_absolute_commands_until_referenced` — with `[plant.sim.x.encoder]
//!   offset_um` and `[plant.sim.y.encoder] offset_um` set, `status.referenced` is `[false, false]`;
//!   an absolute `move`, a `track` and a `train` are refused `bad_request` naming the
//!   reference command, a relative move is accepted; `reference` (both axes, a short creep
//!   wait) answers with `shift_um` minus the offsets (within 3 counts: the test's 0.5 s wait
//!   leaves some creep) and `referenced: [true, true]`, the `reference_done` event reaches the
//!   lease holder, and an absolute move is then accepted and settles on target.
//! - `cli_reference_one_axis` — `pas-cli --json reference --axis y` references Y only on a
//!   daemon whose Y alone has an offset; `status` then shows both referenced.

mod common;

use common::cli::cli;
use common::{xy, Daemon, TEST_CONFIG};
use serde_json::json;
use std::time::Duration;

const OFFSET_UM: [f64; 2] = [250.3, -77.7];
const COUNT_UM: f64 = 0.061;

fn config(offset_x: f64, offset_y: f64) -> String {
    format!(
        "{TEST_CONFIG}
[plant.sim.x.encoder]
offset_um = {offset_x}
[plant.sim.y.encoder]
offset_um = {offset_y}
[stage.reference]
creep_wait_s = 0.5
"
    )
}

#[test]
fn an_offset_stage_refuses_absolute_commands_until_referenced() {
    let d = Daemon::start_with_config(&config(OFFSET_UM[0], OFFSET_UM[1]), &[]);
    let mut c = d.connect();
    let st = c.ok("status", json!({}));
    assert_eq!(st["referenced"], json!([false, false]), "{st}");
    let p = xy(&st["position_um"]);
    assert!((p[0] - OFFSET_UM[0]).abs() < 20.0, "reads the offset: {st}");
    c.ok("servo", json!({"on": true}));
    for (cmd, params) in [
        ("move", json!({"x_um": 5.0})),
        (
            "track",
            json!({"shape": "circle", "radius_um": 2.0, "frequency_hz": 1.0}),
        ),
        ("train", json!({"budget_s": 1.0})),
    ] {
        let msg = c.err(cmd, params, "bad_request");
        assert!(msg.contains("not referenced"), "{cmd}: {msg}");
    }
    c.ok("move", json!({"x_um": 1.0, "relative": true, "wait": true}));

    let r = c.ok("reference", json!({"timeout_s": 30}));
    assert_eq!(r["axes"], json!([true, true]), "{r}");
    assert_eq!(r["referenced"], json!([true, true]), "{r}");
    let shift = xy(&r["shift_um"]);
    for a in 0..2 {
        assert!(
            (shift[a] + OFFSET_UM[a]).abs() <= 3.0 * COUNT_UM,
            "axis {a}: shift {shift:?} vs offset {OFFSET_UM:?}"
        );
    }
    // The event reaches the lease holder (it may come before the response or after).
    if !c.events.iter().any(|e| e["event"] == "reference_done") {
        common::wait_until("the reference_done event", || {
            match c.next_event(Duration::from_millis(200)) {
                Some(e) if e["event"] == "reference_done" => Ok(()),
                other => Err(other),
            }
        });
    }
    let st = c.ok("status", json!({}));
    assert_eq!(st["referenced"], json!([true, true]), "{st}");
    assert_eq!(st["activity"], "idle", "{st}");
    let m = c.ok(
        "move",
        json!({"x_um": 9.0, "y_um": 7.0, "wait": true, "timeout_s": 10}),
    );
    assert_eq!(m["settled"], true, "{m}");
}

#[test]
fn cli_reference_one_axis() {
    let d = Daemon::start_with_config(&config(0.0, 31.7), &[]);
    let addr = d.addr.to_string();
    let run = |args: &[&str]| cli(Some(&addr), args, Duration::from_secs(40));
    let st = run(&["--json", "status"]).json();
    assert_eq!(st["referenced"], json!([true, false]), "{st}");
    assert_eq!(run(&["servo", "on"]).code, 0);
    let out = run(&["--json", "reference", "--axis", "y", "--timeout-s", "30"]);
    assert_eq!(out.code, 0, "{}", out.stderr);
    let r = out.json();
    assert_eq!(r["axes"], json!([false, true]), "{r}");
    assert_eq!(xy(&r["shift_um"])[0], 0.0, "{r}");
    assert!(
        (xy(&r["shift_um"])[1] + 31.7).abs() <= 3.0 * COUNT_UM,
        "{r}"
    );
    let st = run(&["--json", "status"]).json();
    assert_eq!(st["referenced"], json!([true, true]), "{st}");
    let out = run(&["move", "9", "9", "--wait"]);
    assert_eq!(out.code, 0, "{}", out.stderr);
}
