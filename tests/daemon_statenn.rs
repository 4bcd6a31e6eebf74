//! The `state` NN variant (issue 11, item 2) against the real daemon (simulated stage),
//! driven only through `pas-cli`:
//!
//! - `state_nn_from_the_sweep_to_a_fresh_daemon` — in order:
//!   1. the paper's circle (r = 7.5 µm, 2 Hz, 2 periods) in `pi-lffc`: the baseline;
//!   2. `calibrate --hysteresis` (the sweep, about 6 s of loop time), then
//!      `train --variant state --seconds 5`: the CLI says the fresh `state` nets were first
//!      fitted to the model's inverse (the daemon's answer carries the fit's RMS);
//!   3. the circle in `pi-nn`: its max error per axis is at most [`STATE_OVER_LFFC`] of
//!      `pi-lffc`'s (the goal is ≤ 0.7; measured about 0.25; with the play inputs
//!      zeroed in the compensator it fails, see the report of the commit);
//!   4. `save FILE`: a version 5 document of the variant `state`;
//!   5. a fresh daemon refuses the file with a changed weight (checksum mismatch) and the
//!      file relabelled version 4 (checksum recomputed), one line each, exit 1, and stays
//!      untrained; `load FILE` brings the nets back and the `pi-nn` circle is as good again.

mod common;

use common::cli::{cli, CliOut};
use common::{xy, Daemon};
use pas_core::weights::WeightsFile;
use serde_json::Value;
use std::time::Duration;

/// Time limit of a short command.
const SHORT: Duration = Duration::from_secs(20);
/// Time limit of the sweep, of the training (its first fit included) and of a circle.
const LONG: Duration = Duration::from_secs(120);
/// Largest ratio of the `state` NN's to `pi-lffc`'s max circle error per axis.
const STATE_OVER_LFFC: f64 = 0.5;

fn at(addr: &str, args: &[&str]) -> CliOut {
    cli(Some(addr), args, SHORT)
}

fn ok(addr: &str, args: &[&str]) -> CliOut {
    let out = at(addr, args);
    assert_eq!(out.code, 0, "{args:?}: {} {}", out.stdout, out.stderr);
    out
}

/// The paper's circle for 2 periods in `mode`: its max error per axis, µm.
fn circle_max(addr: &str, mode: &str) -> [f64; 2] {
    ok(addr, &["mode", mode]);
    let out = cli(
        Some(addr),
        &[
            "--json",
            "track",
            "circle",
            "--radius-um",
            "7.5",
            "--freq-hz",
            "2",
            "--cycles",
            "2",
        ],
        LONG,
    );
    assert_eq!(out.code, 0, "track in {mode}: {}", out.stderr);
    xy(&out.json()["max_error_um"])
}

fn assert_beats(state: [f64; 2], lffc: [f64; 2], what: &str) {
    for axis in 0..2 {
        assert!(
            state[axis] <= STATE_OVER_LFFC * lffc[axis],
            "{what}, axis {axis}: state NN max {state:?} µm vs pi-lffc {lffc:?} µm"
        );
    }
}

#[test]
fn state_nn_from_the_sweep_to_a_fresh_daemon() {
    let d = Daemon::start(&[]);
    let addr = d.addr.to_string();
    ok(&addr, &["servo", "on"]);

    // 1. The baseline.
    let lffc = circle_max(&addr, "pi-lffc");

    // 2. The sweep, then the training with its first fit.
    let out = cli(Some(&addr), &["calibrate", "--hysteresis"], LONG);
    assert_eq!(out.code, 0, "calibrate --hysteresis: {}", out.stderr);
    let out = cli(
        Some(&addr),
        &["train", "--variant", "state", "--seconds", "5"],
        LONG,
    );
    assert_eq!(out.code, 0, "train: {} {}", out.stdout, out.stderr);
    assert!(
        out.stderr
            .contains("first fitted to the hysteresis model's inverse"),
        "{}",
        out.stderr
    );

    // 3. The circle with the state NN.
    let state = circle_max(&addr, "pi-nn");
    eprintln!("circle max error: pi-lffc {lffc:?} µm, state NN {state:?} µm");
    assert_beats(state, lffc, "after training");

    // 4. Saved.
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("state.json");
    ok(&addr, &["save", file.to_str().unwrap()]);
    let good = std::fs::read_to_string(&file).unwrap();
    let doc: Value = serde_json::from_str(&good).unwrap();
    assert_eq!(
        (doc["version"].as_u64(), doc["variant"].as_str()),
        (Some(5), Some("state"))
    );
    drop(d);

    // 5. A fresh daemon: corrupt files refused, the good one loaded.
    let d2 = Daemon::start(&[]);
    let addr2 = d2.addr.to_string();
    ok(&addr2, &["servo", "on"]);
    let mut changed: Value = serde_json::from_str(&good).unwrap();
    let w = changed["nets"][0]["output"][0][0].as_f64().unwrap();
    changed["nets"][0]["output"][0][0] = (w + 0.01).into();
    let mut old: WeightsFile = serde_json::from_str(&good).unwrap();
    old.version = 4;
    old.checksum = old.compute_checksum();
    for (name, text, says) in [
        (
            "changed.json",
            serde_json::to_string(&changed).unwrap(),
            "checksum mismatch",
        ),
        ("v4.json", old.to_json_string(), "version 5"),
    ] {
        let path = dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        let out = at(&addr2, &["load", path.to_str().unwrap()]);
        out.assert_one_line_error(1);
        assert!(out.stderr.contains(says), "{name}: {}", out.stderr);
    }
    let st = ok(&addr2, &["--json", "status"]).json();
    assert_eq!(
        st["trained"], false,
        "a refused file changed the weights: {st}"
    );
    ok(&addr2, &["load", file.to_str().unwrap()]);
    let loaded = circle_max(&addr2, "pi-nn");
    eprintln!("circle max error after load: {loaded:?} µm");
    assert_beats(loaded, lffc, "after load");
}
