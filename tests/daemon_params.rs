//! Runtime parameters against the real daemon (simulated stage): `param_list`, `param_get`,
//! `param_set`, `param_save` over the protocol and from `pas-cli`.
//!
//! - `gain_and_speed_sets_in_a_hold_step_no_duty` — the done-when of issue 13: recording a
//!   hold (encoder read noise off, so the error stays on one count for many ticks and a
//!   gain change that stepped the duty would show), six sets of `x.pi.kp`/`y.pi.kp` between
//!   0.004 and 0.012 duty/µm, two of `x.pi.ti_s` and one of `move.speed_um_s`, each made
//!   while the error was 0.02 µm or more; in the MCAP recording the duty step of every
//!   applying tick without a count change is at most one tick of the integral (Ki·e·dt,
//!   at most 5e-5 duty; a step of ΔKp·e would be ≥ 1.6e-4), at least three such ticks had
//!   that error (so the check can see a bump), the largest step of the whole hold is at
//!   most one count's worth of proportional action, and the recording's `/pas/event` holds
//!   a `param_changed {name, old, new}` for every set, with the loop time of its tick.
//! - `refused_sets_change_nothing_and_sets_need_the_lease` — out of range, `nan`, a boolean
//!   for a number, a shaper that does not exist: `bad_request` naming the range, and
//!   `param_list` is the same after; an unknown name is `not_found`; a second connection
//!   reads (`param_list`, `param_get`) but its `param_set` and `param_save` are `busy`
//!   (the lease); soft limits refuse a move outside them, naming them.
//! - `a_set_is_busy_while_an_activity_depends_on_it` — during a training, the PI gains and
//!   the learning rate are `busy` (naming training), the move speed is not.
//! - `saved_parameters_survive_a_restart_and_a_corrupt_file_stops_the_start` — set, save
//!   (`params.json` in the state directory, no temporary left, only the values set), restart
//!   on the same state directory with an edited config: the values set are back, the others
//!   follow the edited config, a second save keeps the file's values and adds the new set; a
//!   corrupt file makes the daemon exit 2 naming it.
//! - `cli_param_list_get_set_save` — the table (header, one row per parameter with value,
//!   unit, range and doc), `--json`, `get`, `set` printing old → new, a refused set exiting
//!   1 with one line, `save`.

mod common;

use common::cli::cli;
use common::recording::read_recording;
use common::{xy, Daemon, TEST_CONFIG};
use serde_json::{json, Value};
use std::path::Path;
use std::time::{Duration, Instant};

/// The test config without encoder read noise: in a hold the reading then stays on one
/// count for many ticks, so the error at a set is often a whole count, steadily.
fn quiet_config() -> String {
    format!(
        "{TEST_CONFIG}\n[plant.sim.x.encoder]\nnoise_counts_rms = 0.0\n\
         [plant.sim.y.encoder]\nnoise_counts_rms = 0.0\n"
    )
}

/// The simulator's encoder count, µm.
const COUNT_UM: f64 = 0.061;

/// An error at a set this large makes a gain step visible: ΔKp·e = 0.008 × 0.02 = 1.6e-4
/// duty, three times [`MAX_SET_STEP`]. (9 µm is not on a count, so in a hold without read
/// noise the error sits at −0.028 or +0.033 µm.)
const MIN_ERROR_UM: f64 = 0.02;

/// The largest duty step allowed at an applying tick: one tick of the integral, Ki·e·dt,
/// with the largest Ki used (0.012 / 0.002 = 6 duty/(µm·s)) and a count of error: 3.7e-5.
const MAX_SET_STEP: f64 = 5e-5;

/// Waits (bounded) until the loop time has advanced by `dt_s` from `status`'s.
fn let_ticks_pass(c: &mut common::Raw, dt_s: f64) {
    let t0 = c.ok("status", json!({}))["t_s"].as_f64().unwrap();
    common::wait_until("loop time advancing", || {
        let t = c.ok("status", json!({}))["t_s"].as_f64().unwrap();
        if t >= t0 + dt_s {
            Ok(())
        } else {
            Err(t)
        }
    });
}

/// Polls (at most 3 s) until `axis`'s error |reference − position| is at least
/// [`MIN_ERROR_UM`]; whether it was.
fn wait_for_an_error(c: &mut common::Raw, axis: usize) -> bool {
    let deadline = Instant::now() + Duration::from_secs(3);
    while Instant::now() < deadline {
        let st = c.ok("status", json!({}));
        let e = xy(&st["reference_um"])[axis] - xy(&st["position_um"])[axis];
        if e.abs() >= MIN_ERROR_UM {
            return true;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    false
}

#[test]
fn gain_and_speed_sets_in_a_hold_step_no_duty() {
    let d = Daemon::start_with_config(&quiet_config(), &[]);
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    let r = c.ok(
        "move",
        json!({"x_um": 9.0, "y_um": 9.0, "wait": true, "timeout_s": 20}),
    );
    assert_eq!(r["settled"], true, "{r}");
    let rec = c.ok("record_start", json!({"name": "hold.mcap"}));
    let path = rec["path"].as_str().unwrap().to_string();
    let_ticks_pass(&mut c, 0.2);

    // (name, value, axis whose error is awaited first).
    let sets: [(&str, Value, usize); 9] = [
        ("x.pi.kp", json!(0.012), 0),
        ("y.pi.kp", json!(0.012), 1),
        ("x.pi.ti_s", json!(0.002), 0),
        ("x.pi.kp", json!(0.004), 0),
        ("y.pi.kp", json!(0.004), 1),
        ("x.pi.ti_s", json!(0.0038), 0),
        ("x.pi.kp", json!(0.012), 0),
        ("move.speed_um_s", json!(200.0), 0),
        ("x.pi.kp", json!(0.004), 0),
    ];
    let mut applied = Vec::new();
    for (name, value, axis) in &sets {
        wait_for_an_error(&mut c, *axis);
        let r = c.ok("param_set", json!({"name": name, "value": value}));
        assert_eq!(r["name"], *name, "{r}");
        assert_eq!(r["new"], *value, "{r}");
        applied.push((
            name.to_string(),
            r["t_s"].as_f64().unwrap(),
            r["old"].clone(),
        ));
        let_ticks_pass(&mut c, 0.05);
    }
    let_ticks_pass(&mut c, 0.1);
    c.ok("record_stop", json!({}));
    let rec = read_recording(Path::new(&path));
    assert!(rec.t_s.len() > 5000, "{} samples", rec.t_s.len());
    let st = c.ok("status", json!({}));
    assert_eq!(st["activity"], "idle", "a hold throughout: {st}");

    // Every set is an event with its tick's loop time, old and new.
    let changes: Vec<&Value> = rec
        .events
        .iter()
        .filter(|e| e["event"] == "param_changed")
        .collect();
    assert_eq!(changes.len(), sets.len(), "{changes:?}");
    for ((name, t_s, old), ((_, value, _), e)) in applied.iter().zip(sets.iter().zip(&changes)) {
        assert_eq!(e["name"], *name, "{e}");
        assert_eq!(e["old"], *old, "{e}");
        assert_eq!(e["new"], *value, "{e}");
        assert!(
            (e["t_s"].as_f64().unwrap() - t_s).abs() < 1e-9,
            "{e} vs {t_s}"
        );
    }

    // The whole hold: no step beyond one count's worth of the largest proportional gain.
    let mut largest: f64 = 0.0;
    for k in 1..rec.duty.len() {
        for a in 0..2 {
            largest = largest.max((rec.duty[k][a] - rec.duty[k - 1][a]).abs());
        }
    }
    assert!(
        largest <= 1.5 * 0.012 * COUNT_UM,
        "largest duty step {largest}"
    );

    // The step of each applying tick. The sample of the tick that applied a set is the
    // first one computed with the new value.
    let axis_of = |name: &str| usize::from(name.starts_with("y."));
    let mut with_error = 0;
    let mut largest_set_step: f64 = 0.0;
    for (name, t_s, _) in &applied {
        let k = rec
            .t_s
            .iter()
            .position(|t| (t - t_s).abs() < 1e-9)
            .unwrap_or_else(|| panic!("no sample at t = {t_s}"));
        let a = axis_of(name);
        let flipped = rec.position_um[k][a] != rec.position_um[k - 1][a];
        let error = rec.reference_um[k][a] - rec.position_um[k][a];
        let step = (rec.duty[k][a] - rec.duty[k - 1][a]).abs();
        eprintln!(
            "{name} at t = {t_s:.4}: error {error:+.3} µm, count change {flipped}, step {step:.2e}"
        );
        if flipped {
            // The reading moved by a count in this very tick: its own step is the PI's
            // answer to that, not the set's.
            continue;
        }
        if error.abs() >= MIN_ERROR_UM {
            with_error += 1;
        }
        largest_set_step = largest_set_step.max(step);
        assert!(
            step <= MAX_SET_STEP,
            "{name} at t = {t_s}: the duty stepped by {step} (error {error} µm)"
        );
    }
    assert!(
        with_error >= 3,
        "only {with_error} sets met a steady error: the check could not have seen a bump"
    );
    eprintln!("largest step at a set {largest_set_step:.2e}, in the whole hold {largest:.2e}");
    assert!(
        largest <= 1.5 * 0.012 * COUNT_UM,
        "largest duty step {largest}"
    );
}

#[test]
fn refused_sets_change_nothing_and_sets_need_the_lease() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    let before = c.ok("param_list", json!({}));
    let params = before["params"].as_array().unwrap();
    assert!(params.len() >= 25, "{before}");
    let kp = params.iter().find(|p| p["name"] == "x.pi.kp").unwrap();
    assert_eq!(kp["unit"], "duty/µm", "{kp}");
    assert_eq!(kp["range"], "[0, 0.1]", "{kp}");
    assert_eq!(kp["min"], 0.0, "{kp}");
    assert!(kp["doc"].as_str().unwrap().contains("proportional"), "{kp}");
    for (name, value, says) in [
        (
            "x.pi.kp",
            json!(0.5),
            "x.pi.kp = 0.5 refused: it takes [0, 0.1] duty/µm",
        ),
        (
            "x.pi.kp",
            json!("nan"),
            "x.pi.kp = NaN refused: it takes [0, 0.1]",
        ),
        ("x.pi.kp", json!(true), "x.pi.kp = true refused"),
        ("move.speed_um_s", json!(-1), "it takes (0, 3050] µm/s"),
        ("x.soft.max_um", json!(18.5), "it takes (0.5, 18] µm"),
        ("shaper.kind", json!("fast"), "it takes off | zv | zvd | ei"),
        ("x.notch.enabled", json!(2), "it takes false | true"),
    ] {
        let msg = c.err(
            "param_set",
            json!({"name": name, "value": value}),
            "bad_request",
        );
        assert!(msg.contains(says), "{name} = {value}: {msg}");
        assert!(msg.contains("nothing changed"), "{msg}");
    }
    let msg = c.err(
        "param_set",
        json!({"name": "x.pi.kd", "value": 1}),
        "not_found",
    );
    assert!(msg.contains("x.pi.kd"), "{msg}");
    c.err("param_get", json!({"name": "nope"}), "not_found");
    assert_eq!(c.ok("param_list", json!({})), before, "nothing changed");

    // The first set takes the lease; another connection reads but cannot set or save.
    let r = c.ok("param_set", json!({"name": "x.soft.max_um", "value": 12}));
    assert_eq!(
        (r["old"].clone(), r["new"].clone()),
        (json!(18.0), json!(12.0)),
        "{r}"
    );
    let mut other = d.connect();
    let got = other.ok("param_get", json!({"name": "x.soft.max_um"}));
    assert_eq!(got["value"], 12.0, "{got}");
    assert_eq!(got["range"], "(0.5, 18]", "{got}");
    assert_eq!(
        got["blocked_by"],
        json!(["moving", "tracking", "waving", "scanning"]),
        "{got}"
    );
    other.ok("param_list", json!({}));
    for (cmd, params) in [
        ("param_set", json!({"name": "x.pi.kp", "value": 0.005})),
        ("param_save", json!({})),
    ] {
        let msg = other.err(cmd, params, "busy");
        assert!(msg.contains("lease"), "{cmd}: {msg}");
    }
    let got = c.ok("param_get", json!({"name": "x.pi.kp"}));
    assert_eq!(got["value"], 0.004, "{got}");

    // The soft limit refuses a move beyond it, naming it; inside, the move runs.
    c.ok("servo", json!({"on": true}));
    let msg = c.err("move", json!({"x_um": 13.0}), "out_of_range");
    assert!(
        msg.contains("x target 13 µm is outside the soft limits [0.5, 12] µm"),
        "{msg}"
    );
    let r = c.ok("move", json!({"x_um": 11.0, "wait": true, "timeout_s": 20}));
    assert_eq!(r["settled"], true, "{r}");
    let msg = c.err(
        "move",
        json!({"x_um": 2.0, "relative": true}),
        "out_of_range",
    );
    assert!(
        msg.contains("x target 13 µm (11 +2 µm) is outside the soft limits [0.5, 12] µm"),
        "{msg}"
    );
}

#[test]
fn a_set_is_busy_while_an_activity_depends_on_it() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    let r = c.ok("train", json!({"budget_s": 60}));
    assert!(r.is_object(), "{r}");
    for name in [
        "x.pi.kp",
        "y.pi.ti_s",
        "nn.learning_rate",
        "x.notch.enabled",
    ] {
        let cur = c.ok("param_get", json!({"name": name}))["value"].clone();
        let msg = c.err("param_set", json!({"name": name, "value": cur}), "busy");
        assert!(
            msg.contains(name) && msg.contains("training"),
            "{name}: {msg}"
        );
    }
    let r = c.ok(
        "param_set",
        json!({"name": "move.speed_um_s", "value": 120}),
    );
    assert_eq!(r["new"], 120.0, "{r}");
    c.ok("train_stop", json!({}));
    common::wait_until("training ended", || {
        let st = c.ok("status", json!({}));
        if st["activity"] == "idle" {
            Ok(())
        } else {
            Err(st)
        }
    });
    let r = c.ok("param_set", json!({"name": "x.pi.kp", "value": 0.005}));
    assert_eq!(r["new"], 0.005, "{r}");
}

#[test]
fn saved_parameters_survive_a_restart_and_a_corrupt_file_stops_the_start() {
    let state = tempfile::tempdir().unwrap();
    let sets = [
        ("x.pi.kp", json!(0.006)),
        ("y.settle.window_um", json!(0.3)),
        ("x.soft.min_um", json!(2.0)),
        ("shaper.kind", json!("ei")),
        ("x.notch.enabled", json!(true)),
        ("move.speed_um_s", json!(150.0)),
    ];
    {
        let d = Daemon::start_with_state(TEST_CONFIG, &[], state.path());
        let mut c = d.connect();
        for (name, value) in &sets {
            c.ok("param_set", json!({"name": name, "value": value}));
        }
        let r = c.ok("param_save", json!({}));
        let path = r["path"].as_str().unwrap();
        assert_eq!(Path::new(path), state.path().join("params.json"), "{r}");
        assert_eq!(
            r["params"],
            sets.len(),
            "only the values set are saved: {r}"
        );
        let names: Vec<String> = std::fs::read_dir(state.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        assert_eq!(names, ["params.json"], "no temporary left");
        // A set after the save is not kept.
        c.ok("param_set", json!({"name": "y.pi.kp", "value": 0.007}));
    }
    // The config edited since the save: the values saved win, the others follow the config.
    let edited =
        format!("{TEST_CONFIG}[stage.soft_limits]\nmin_um = [1.0, 1.5]\nmax_um = [17.0, 16.5]\n");
    let d = Daemon::start_with_state(&edited, &[], state.path());
    let mut c = d.connect();
    for (name, value) in &sets {
        let got = c.ok("param_get", json!({"name": name}));
        assert_eq!(got["value"], *value, "{name}: {got}");
    }
    let got = c.ok("param_get", json!({"name": "y.pi.kp"}));
    assert_eq!(got["value"], 0.004, "{got}");
    for (name, value) in [("y.soft.min_um", 1.5), ("x.soft.max_um", 17.0)] {
        let got = c.ok("param_get", json!({"name": name}));
        assert_eq!(
            got["value"], value,
            "a value not set is the config's: {got}"
        );
    }
    // A save after this start keeps the file's values and adds the new set.
    c.ok("param_set", json!({"name": "y.pi.ti_s", "value": 0.01}));
    let r = c.ok("param_save", json!({}));
    assert_eq!(r["params"], sets.len() + 1, "{r}");
    drop(c);
    drop(d);

    std::fs::write(
        state.path().join("params.json"),
        "{\"version\": 1, \"params\": {",
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("pas.toml");
    std::fs::write(&cfg, TEST_CONFIG).unwrap();
    let mut child = std::process::Command::new(common::daemon_path())
        .args(["--listen", "127.0.0.1:0", "--config"])
        .arg(&cfg)
        .arg("--record-dir")
        .arg(dir.path().join("rec"))
        .arg("--state-dir")
        .arg(state.path())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let status = common::wait_until("the daemon refusing to start", || {
        match child.try_wait().unwrap() {
            Some(s) => Ok(s),
            None => Err("running"),
        }
    });
    let mut stderr = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert_eq!(status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("params.json") && stderr.contains("invalid"),
        "{stderr}"
    );
}

#[test]
fn cli_param_list_get_set_save() {
    let d = Daemon::start(&[]);
    let addr = d.addr.to_string();
    let run = |args: &[&str]| cli(Some(&addr), args, Duration::from_secs(20));
    let out = run(&["param", "list"]);
    assert_eq!(out.code, 0, "{}", out.stderr);
    let lines: Vec<&str> = out.stdout.lines().collect();
    let header: Vec<&str> = lines[0].split_whitespace().collect();
    assert_eq!(
        header,
        ["name", "value", "unit", "range", "doc"],
        "{}",
        out.stdout
    );
    assert_eq!(lines.len(), 32, "{}", out.stdout);
    let kp = lines
        .iter()
        .find(|l| l.starts_with("x.pi.kp "))
        .unwrap_or_else(|| panic!("{}", out.stdout));
    let cols: Vec<&str> = kp.split_whitespace().collect();
    assert_eq!(
        &cols[..5],
        ["x.pi.kp", "0.004", "duty/µm", "[0,", "0.1]"],
        "{kp}"
    );
    assert!(kp.contains("PI proportional gain"), "{kp}");
    // The columns line up: each row's value starts where the header's does.
    let at = lines[0].find("value").unwrap();
    for l in &lines[1..] {
        let value = l.split_whitespace().nth(1).unwrap();
        assert!(
            l.get(at..).is_some_and(|rest| rest.starts_with(value)),
            "{l:?}: the value is not under the header's\n{}",
            out.stdout
        );
    }

    let out = run(&["--json", "param", "list"]);
    assert_eq!(out.code, 0, "{}", out.stderr);
    assert_eq!(out.json()["params"].as_array().unwrap().len(), 31);

    let out = run(&["param", "set", "x.pi.kp", "0.005"]);
    assert_eq!(out.code, 0, "{}", out.stderr);
    assert_eq!(out.stdout.trim(), "x.pi.kp: 0.004 -> 0.005");
    let out = run(&["param", "set", "shaper.kind", "zv"]);
    assert_eq!(
        out.stdout.trim(),
        "shaper.kind: zvd -> zv",
        "{}",
        out.stderr
    );
    let out = run(&["param", "set", "x.notch.enabled", "true"]);
    assert_eq!(
        out.stdout.trim(),
        "x.notch.enabled: false -> true",
        "{}",
        out.stderr
    );
    let out = run(&["param", "set", "x.pi.kp", "nan"]);
    out.assert_one_line_error(1);
    assert!(out.stderr.contains("[0, 0.1]"), "{}", out.stderr);
    let out = run(&["param", "set", "x.pi.kp", "-0.1"]);
    out.assert_one_line_error(1);

    let out = run(&["param", "get", "x.pi.kp"]);
    assert_eq!(out.code, 0, "{}", out.stderr);
    assert!(
        out.stdout.starts_with("x.pi.kp = 0.005 duty/µm\n"),
        "{}",
        out.stdout
    );
    assert!(
        out.stdout
            .contains("refused while tracking, waving, scanning, training"),
        "{}",
        out.stdout
    );
    let out = run(&["--json", "param", "get", "move.derived"]);
    assert_eq!(out.json()["value"], false);

    let out = run(&["param", "save"]);
    assert_eq!(out.code, 0, "{}", out.stderr);
    assert!(
        out.stdout.starts_with("saved 3 parameters to "),
        "{}",
        out.stdout
    );
    let saved: Value = serde_json::from_str(
        &std::fs::read_to_string(d.dir.path().join("state/params.json")).unwrap(),
    )
    .unwrap();
    let names: Vec<&String> = saved["params"].as_object().unwrap().keys().collect();
    assert_eq!(
        names,
        ["shaper.kind", "x.notch.enabled", "x.pi.kp"],
        "the values set"
    );
    assert_eq!(saved["params"]["x.pi.kp"], 0.005, "{saved}");
    assert_eq!(saved["params"]["shaper.kind"], "zv", "{saved}");
}
