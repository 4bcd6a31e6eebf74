//! Relative moves against the real daemon (simulated stage), over the protocol and from
//! `pas-cli`.
//!
//! - `relative_moves_add_to_the_target_over_the_protocol` — `move {relative: true}` from a
//!   settled absolute target ends on target + displacement (result, `status`, measured
//!   position within the on-target window); two unwaited relative moves sent back to back add
//!   up (each is relative to the target the previous one set, not to where the stage is); an
//!   axis not named keeps its target; a displacement that leaves the workspace is refused
//!   `out_of_range` with the absolute target and the workspace in the message, and nothing
//!   moves.
//! - `cli_move_relative` — `pas-cli move --relative DX DY --wait --json` and
//!   `--axis y --relative` report the absolute targets; a refused one exits 1 with one line
//!   naming the absolute target.

mod common;

use common::cli::cli;
use common::{xy, Daemon};
use serde_json::json;
use std::time::Duration;

/// Two counts of the simulator's 0.061 µm encoder: the default on-target window.
const WINDOW_UM: f64 = 0.122;

fn close(a: [f64; 2], b: [f64; 2], tol: f64) -> bool {
    (a[0] - b[0]).abs() <= tol && (a[1] - b[1]).abs() <= tol
}

#[test]
fn relative_moves_add_to_the_target_over_the_protocol() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    let r = c.ok(
        "move",
        json!({"x_um": 6.0, "y_um": 7.0, "wait": true, "timeout_s": 10}),
    );
    assert_eq!(r["settled"], true, "{r}");

    let r = c.ok(
        "move",
        json!({"x_um": 2.5, "y_um": -1.5, "relative": true, "wait": true, "timeout_s": 10}),
    );
    assert_eq!(r["settled"], true, "{r}");
    assert_eq!(xy(&r["target_um"]), [8.5, 5.5], "{r}");
    assert!(close(xy(&r["position_um"]), [8.5, 5.5], WINDOW_UM), "{r}");

    // Back to back, without waiting: the second is relative to the first's target.
    let a = c.ok("move", json!({"x_um": 1.0, "relative": true}));
    let b = c.ok("move", json!({"x_um": 1.0, "relative": true}));
    assert_eq!(xy(&a["target_um"]), [9.5, 5.5], "{a}");
    assert_eq!(xy(&b["target_um"]), [10.5, 5.5], "{b}");
    let st = c.ok("status", json!({}));
    assert_eq!(xy(&st["target_um"]), [10.5, 5.5], "{st}");
    common::wait_until("on target after the relative moves", || {
        let st = c.ok("status", json!({}));
        let on = st["on_target"] == json!([true, true]);
        if on && close(xy(&st["position_um"]), [10.5, 5.5], WINDOW_UM) {
            Ok(())
        } else {
            Err(st)
        }
    });

    // 5.5 + 20 leaves the default workspace [0.5, 18]: refused with the numbers.
    let msg = c.err(
        "move",
        json!({"y_um": 20.0, "relative": true}),
        "out_of_range",
    );
    assert!(
        msg.contains("y target 25.5 µm") && msg.contains("[0.5, 18]"),
        "{msg}"
    );
    let st = c.ok("status", json!({}));
    assert_eq!(xy(&st["target_um"]), [10.5, 5.5], "nothing moved: {st}");
    assert_eq!(st["activity"], "idle", "{st}");
}

#[test]
fn cli_move_relative() {
    let d = Daemon::start(&[]);
    let addr = d.addr.to_string();
    let run = |args: &[&str]| cli(Some(&addr), args, Duration::from_secs(20));
    assert_eq!(run(&["servo", "on"]).code, 0);
    let out = run(&["--json", "move", "8", "8", "--wait"]);
    assert_eq!(out.code, 0, "{}", out.stderr);

    let out = run(&["--json", "move", "--relative", "-2", "3", "--wait"]);
    assert_eq!(out.code, 0, "{}", out.stderr);
    let r = out.json();
    assert_eq!(r["settled"], true, "{r}");
    assert_eq!(xy(&r["target_um"]), [6.0, 11.0], "{r}");

    let out = run(&["move", "--axis", "y", "--relative", "1.5"]);
    assert_eq!(out.code, 0, "{}", out.stderr);
    assert!(
        out.stdout.contains("moving to [-, 12.5] µm"),
        "{}",
        out.stdout
    );

    let out = run(&["move", "--relative", "-10", "0"]);
    out.assert_one_line_error(1);
    assert!(out.stderr.contains("x target -4 µm"), "{}", out.stderr);
}
