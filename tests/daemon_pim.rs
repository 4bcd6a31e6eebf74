//! Mode `pi-pim` (PI plus the inverse of the identified hysteresis model) against the real
//! daemon (simulated stage), driven only through `pas-cli`, with one hysteresis sweep (about
//! 6 s of loop time) for the whole file.
//!
//! - `pi_pim_from_the_sweep_to_a_fresh_daemon` — in order:
//!   1. before any model, `mode pi-pim` exits 1 `not_trained` with one line naming
//!      `pas-cli calibrate --hysteresis`, and the status (mode, activity, `hysteresis_model`)
//!      is what it was;
//!   2. `calibrate --hysteresis --json` fits both axes: a residual per axis (RMS > 0, max ≥
//!      RMS, RMS under 0.5 µm, max under 3 µm), the samples it fitted, both models held; status
//!      `hysteresis_model` is `[true, true]`;
//!   3. the paper's circle (r = 7.5 µm, 2 Hz, 2 periods) in `pi`, then in `pi-pim`: the
//!      max error per axis in `pi-pim` is at most 45 % of `pi`'s (the goal, −55 %;
//!      measured 0.6 vs 4.1 µm, and with the inverse switched off `pi-pim` is `pi`);
//!   4. `save FILE` writes a file with a model of both axes (an untrained NN and nothing
//!      learned: the model alone is worth a file);
//!   5. a fresh daemon refuses the file with a hysteresis weight made negative (checksum
//!      recomputed: "not invertible", naming the axis) and with a changed number (checksum
//!      mismatch), each one line, exit 1, and nothing changes (`hysteresis_model` false,
//!      `mode pi-pim` still refused);
//!   6. `load FILE` brings the model back without a sweep (the CLI says so): `mode pi-pim`
//!      is accepted and the circle's error is that of the daemon that swept (≤ 45 % of `pi`
//!      there); a corrupt file loaded now changes nothing (model held, mode `pi-pim`).

mod common;

use common::cli::{cli, CliOut};
use common::{xy, Daemon};
use pas_core::weights::WeightsFile;
use serde_json::Value;
use std::path::Path;
use std::time::Duration;

/// Time limit of a short command.
const SHORT: Duration = Duration::from_secs(20);
/// Time limit of the sweep and fit (the daemon's own limit is 60 s) and of a circle.
const LONG: Duration = Duration::from_secs(90);
/// Largest ratio of `pi-pim`'s to `pi`'s max circle error per axis (the goal: ≤ −55 %).
const PIM_OVER_PI: f64 = 0.45;

fn at(addr: &str, args: &[&str]) -> CliOut {
    cli(Some(addr), args, SHORT)
}

fn ok(addr: &str, args: &[&str]) -> CliOut {
    let out = at(addr, args);
    assert_eq!(out.code, 0, "{args:?}: {} {}", out.stdout, out.stderr);
    out
}

fn status(addr: &str) -> Value {
    ok(addr, &["--json", "status"]).json()
}

/// What the refusals must leave as it was.
fn held(addr: &str) -> (Value, Value, Value) {
    let s = status(addr);
    (
        s["mode"].clone(),
        s["activity"].clone(),
        s["hysteresis_model"].clone(),
    )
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

/// `pas-cli mode pi-pim` refused for want of a model: one line naming the command to run.
fn assert_pim_refused(addr: &str) {
    let out = at(addr, &["mode", "pi-pim"]);
    out.assert_one_line_error(1);
    assert!(
        out.stderr.contains("refused (not_trained)")
            && out.stderr.contains("pas-cli calibrate --hysteresis"),
        "{}",
        out.stderr
    );
}

/// `weights` with one of x's hysteresis cell weights made negative and the checksum made to
/// match: a file that verifies, holding a model that cannot be inverted.
fn with_negative_weight(weights: &str) -> String {
    let mut f: WeightsFile = serde_json::from_str(weights).unwrap();
    let x = f.hysteresis.as_mut().unwrap().x.as_mut().unwrap();
    let k = x.weights.iter().position(|&w| w > 0.0).unwrap();
    x.weights[k] = -x.weights[k];
    f.checksum = f.compute_checksum();
    f.to_json_string()
}

/// `weights` with y's offset changed and the checksum left as it was.
fn with_changed_offset(weights: &str) -> String {
    let mut v: Value = serde_json::from_str(weights).unwrap();
    let o = v["hysteresis"]["y"]["offset_um"].as_f64().unwrap();
    v["hysteresis"]["y"]["offset_um"] = (o + 0.5).into();
    serde_json::to_string_pretty(&v).unwrap()
}

/// Both corrupt files refused with one line each, saying what is wrong.
fn assert_corrupt_files_refused(addr: &str, dir: &Path, good: &str) {
    for (name, text, says) in [
        (
            "negative.json",
            with_negative_weight(good),
            "hysteresis model x is not invertible",
        ),
        (
            "offset.json",
            with_changed_offset(good),
            "checksum mismatch",
        ),
    ] {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        let out = at(addr, &["load", path.to_str().unwrap()]);
        out.assert_one_line_error(1);
        assert!(out.stderr.contains(says), "{name}: {}", out.stderr);
    }
}

#[test]
fn pi_pim_from_the_sweep_to_a_fresh_daemon() {
    let d = Daemon::start(&[]);
    let addr = d.addr.to_string();
    ok(&addr, &["servo", "on"]);

    // 1. No model yet.
    let before = held(&addr);
    assert_eq!(before.2, serde_json::json!([false, false]));
    assert_pim_refused(&addr);
    assert_eq!(held(&addr), before, "a refused mode changed the status");

    // 2. The sweep and the fit.
    let out = cli(Some(&addr), &["--json", "calibrate", "--hysteresis"], LONG);
    assert_eq!(out.code, 0, "calibrate --hysteresis: {}", out.stderr);
    let r = out.json();
    assert_eq!(r["applied"], true, "{r}");
    assert_eq!(r["held"], serde_json::json!([true, true]), "{r}");
    assert!(r["sweep_samples"].as_u64().unwrap() >= 1000, "{r}");
    for axis in 0..2 {
        let fit = &r["hysteresis"][axis];
        let (rms, max) = (
            fit["rms_um"].as_f64().unwrap(),
            fit["max_um"].as_f64().unwrap(),
        );
        // About 0.17-0.28 µm RMS and 0.9-1.7 µm max from run to run; a model that did not
        // see the loop (a straight line through it) is off by several µm.
        assert!(
            rms > 0.0 && rms <= max && rms < 0.5 && max < 3.0,
            "axis {axis}: {fit}"
        );
        assert!(
            fit["samples"].as_u64().unwrap() >= 200,
            "axis {axis}: {fit}"
        );
    }
    assert_eq!(
        status(&addr)["hysteresis_model"],
        serde_json::json!([true, true])
    );

    // 3. The circle: pi, then pi-pim.
    let pi = circle_max(&addr, "pi");
    let pim = circle_max(&addr, "pi-pim");
    eprintln!("circle max error: pi {pi:?} µm, pi-pim {pim:?} µm");
    for axis in 0..2 {
        assert!(
            pim[axis] <= PIM_OVER_PI * pi[axis],
            "axis {axis}: pi-pim max {pim:?} µm vs pi {pi:?} µm"
        );
    }
    assert_eq!(status(&addr)["mode"], "pi-pim");

    // 4. Saved to a host file (the NN is untrained: the model alone is saved).
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("pim.json");
    ok(&addr, &["save", file.to_str().unwrap()]);
    let good = std::fs::read_to_string(&file).unwrap();
    let doc: Value = serde_json::from_str(&good).unwrap();
    assert_eq!(doc["trained"], false, "{doc}");
    assert!(
        doc["hysteresis"]["x"].is_object() && doc["hysteresis"]["y"].is_object(),
        "{doc}"
    );
    drop(d);

    // 5. A fresh daemon refuses corrupt files and stays without a model.
    let d2 = Daemon::start(&[]);
    let addr2 = d2.addr.to_string();
    ok(&addr2, &["servo", "on"]);
    let fresh = held(&addr2);
    assert_corrupt_files_refused(&addr2, dir.path(), &good);
    assert_eq!(held(&addr2), fresh, "a refused file changed the status");
    assert_pim_refused(&addr2);

    // 6. The saved file brings the model back without a sweep.
    let out = ok(&addr2, &["load", file.to_str().unwrap()]);
    assert!(
        out.stdout.contains("with a hysteresis model"),
        "{}",
        out.stdout
    );
    assert_eq!(
        status(&addr2)["hysteresis_model"],
        serde_json::json!([true, true])
    );
    let loaded = circle_max(&addr2, "pi-pim");
    eprintln!("circle max error in pi-pim after load: {loaded:?} µm");
    for axis in 0..2 {
        assert!(
            loaded[axis] <= PIM_OVER_PI * pi[axis],
            "axis {axis}: pi-pim after load max {loaded:?} µm vs pi {pi:?} µm"
        );
    }
    let using = held(&addr2);
    assert_eq!(using.0, "pi-pim");
    assert_corrupt_files_refused(&addr2, dir.path(), &good);
    assert_eq!(
        held(&addr2),
        using,
        "a refused file changed the model in use"
    );
}
