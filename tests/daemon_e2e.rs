//! End-to-end tests of `pas-daemon`: the real binary, the simulated stage, raw NDJSON over
//! loopback (helpers in `tests/common/mod.rs`).
//!
//! - `hello_status_move_settle` — hello fields, the status object's required fields, a
//!   waiting move that settles within tolerance.
//! - `lease_and_busy` — the first mutating connection takes the lease, another gets `busy`
//!   naming it, closing the holder frees it; observers always work.
//! - `refusals_change_nothing` — out-of-range, misspelled, wrong-type and
//!   parameter-on-parameterless requests are refused and the stage does not move.
//! - `broken_lines_while_another_client_works` — non-JSON, non-UTF-8, oversized lines get
//!   `id: null` errors and the connection stays usable, while a second client moves.
//! - `auth_token` — with a token nothing but `auth` is read until it is right.
//! - `client_limit` — one client too many gets one `busy` line and is closed.
//! - `start_refusals` — non-loopback without token, a bad weights file: exit 2, clear text.
//! - `weights_round_trip_and_subscribe` — weights_get / weights_put / tampered document,
//!   save of untrained weights refused, subscribe gives status events at the asked rate.
//! - `client_library_against_daemon` — `pas_protocol::client::Client` against the daemon.
//! - `save_and_restart_with_weights` — a trained document put over the protocol is saved
//!   atomically into the state directory, and a daemon started with `--weights` on that
//!   file reports trained weights and accepts `pi-nn`.
//! - `systemd_notify` — with `$NOTIFY_SOCKET` and `$WATCHDOG_USEC` the daemon sends
//!   `READY=1`, then `WATCHDOG=1` while its loop ticks, and `STOPPING=1` at SIGTERM.
//! - `train_and_track_events` — `train` answers at once, refuses motion while it runs
//!   (`busy`), ends with a `train_done` event (budget, then `train_stop`); `track` with
//!   `wait: false` answers at once and a `track_done` event with the errors follows.

mod common;

use common::{xy, Daemon, Raw, WAIT};
use serde_json::{json, Value};
use std::time::{Duration, Instant};

#[test]
fn hello_status_move_settle() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    assert_eq!(c.hello["protocol_version"], 1);
    assert_eq!(c.hello["axes"], json!(["x", "y"]));
    assert_eq!(c.hello["rate_hz"], 10000.0);
    assert_eq!(c.hello["auth_required"], false);
    assert!(c.hello["workspace"]["min_um"].is_array());

    let st = c.ok("status", json!({}));
    for key in [
        "position_um",
        "reference_um",
        "duty",
        "mode",
        "servo",
        "fault",
        "loop",
    ] {
        assert!(st.get(key).is_some(), "status lacks {key}: {st}");
    }
    assert!(st["fault"].is_null());
    for key in ["rate_hz", "ticks", "missed_deadlines", "lateness_us"] {
        assert!(st["loop"].get(key).is_some(), "loop lacks {key}");
    }
    for key in ["p50", "p99", "p999", "max"] {
        assert!(
            st["loop"]["lateness_us"][key].is_number(),
            "lateness lacks {key}"
        );
    }
    assert_eq!(st["loop"]["rate_hz"], 10000.0);
    assert!(st["loop"]["ticks"].as_u64().unwrap() > 0);

    c.ok("servo", json!({"on": true}));
    let r = c.ok(
        "move",
        json!({"x_um": 10.0, "y_um": 6.0, "wait": true, "tolerance_um": 0.2, "timeout_s": 10}),
    );
    assert_eq!(r["settled"], true, "{r}");
    let p = xy(&r["position_um"]);
    assert!(
        (p[0] - 10.0).abs() <= 0.2 && (p[1] - 6.0).abs() <= 0.2,
        "{r}"
    );
    // The move's jerk-limited profile takes about 1 s of loop time, and the loop runs no
    // faster than real time (a lower bound on wall time holds on a loaded machine).
    assert!(r["elapsed_s"].as_f64().unwrap() >= 0.5, "{r}");
    let st = c.ok("status", json!({}));
    assert_eq!(xy(&st["reference_um"]), [10.0, 6.0]);
    assert_eq!(st["servo"], true);
    assert_eq!(st["lease_yours"], true);
    // One axis only: Y keeps its target.
    let r = c.ok("move", json!({"x_um": 8.0, "wait": true, "timeout_s": 10}));
    assert_eq!(r["settled"], true, "{r}");
    assert_eq!(xy(&r["target_um"]), [8.0, 6.0]);
}

#[test]
fn lease_and_busy() {
    let d = Daemon::start(&[]);
    let mut a = d.connect();
    let mut b = d.connect();
    a.ok("servo", json!({"on": true}));
    let msg = b.err("move", json!({"x_um": 5.0}), "busy");
    assert!(msg.contains("lease"), "{msg}");
    // Observers are not affected.
    let st = b.ok("status", json!({}));
    assert_eq!(st["lease_held"], true);
    assert_eq!(st["lease_yours"], false);
    // The holder closes: the lease is free for the next mutating command.
    drop(a);
    let deadline = Instant::now() + WAIT;
    loop {
        let r = b.request("move", json!({"x_um": 5.0}));
        if r["ok"] == true {
            break;
        }
        assert_eq!(r["error"]["code"], "busy", "{r}");
        assert!(Instant::now() < deadline, "lease never released");
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(b.ok("status", json!({}))["lease_yours"], true);
}

#[test]
fn refusals_change_nothing() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    let r = c.ok(
        "move",
        json!({"x_um": 5.0, "y_um": 5.0, "wait": true, "timeout_s": 10}),
    );
    assert_eq!(r["settled"], true, "{r}");
    let before = c.ok("status", json!({}));

    c.err("move", json!({"x_um": 40.0}), "out_of_range");
    c.err("move", json!({"x_um": 6.0, "y_um": -3.0}), "out_of_range");
    let msg = c.err("move", json!({"x": 6.0}), "bad_request");
    assert!(msg.contains("x"), "{msg}");
    c.err("move", json!({"x_um": "6"}), "bad_request");
    c.err("move", json!({}), "bad_request");
    c.err("status", json!({"verbose": true}), "bad_request");
    c.err("drive", json!({"duty": [0.5, 1.5]}), "out_of_range");
    c.err("mode", json!({"mode": "fast"}), "bad_request");
    c.err("record_start", json!({"name": "../etc/x"}), "bad_request");
    c.err("fly", json!({}), "unknown_command");
    // Tracks beyond the encoder's speed or the workspace: refused with the numbers.
    let msg = c.err(
        "track",
        json!({"shape": "circle", "radius_um": 7.5, "frequency_hz": 100.0}),
        "out_of_range",
    );
    assert!(
        msg.contains("peaks at 4712 µm/s") && msg.contains("at most 64.7 Hz"),
        "{msg}"
    );
    let msg = c.err(
        "track",
        json!({"shape": "sine", "amplitude_um": 9.5, "frequency_hz": 1.0}),
        "out_of_range",
    );
    assert!(msg.contains("outside the workspace"), "{msg}");
    // A number too large for f64 is a parse error of the whole line: id null.
    c.send_raw(b"{\"id\":5,\"cmd\":\"move\",\"x_um\":1e999}\n");
    let r = c.read_response();
    assert_eq!(
        (r["id"].clone(), r["error"]["code"].clone()),
        (Value::Null, json!("bad_request"))
    );

    // 0.2 s of loop time after the refusals (a bounded wait on the loop's clock, not a
    // sleep: a loaded machine runs fewer ticks per wall second): nothing moved.
    let t0 = before["t_s"].as_f64().unwrap();
    let after = common::wait_until("0.2 s of loop time", || {
        let st = c.ok("status", json!({}));
        if st["t_s"].as_f64().unwrap() >= t0 + 0.2 {
            Ok(st)
        } else {
            Err(st["t_s"].clone())
        }
    });
    assert_eq!(after["reference_um"], before["reference_um"]);
    assert_eq!(after["target_um"], before["target_um"]);
    let (p0, p1) = (xy(&before["position_um"]), xy(&after["position_um"]));
    assert!(
        (p0[0] - p1[0]).abs() < 0.2 && (p0[1] - p1[1]).abs() < 0.2,
        "{p0:?} {p1:?}"
    );
    assert_eq!(after["servo"], true);
    assert!(after["fault"].is_null());
}

#[test]
fn broken_lines_while_another_client_works() {
    let d = Daemon::start(&[]);
    let addr = d.addr;
    let worker = std::thread::spawn(move || {
        let mut c = Raw::connect(addr);
        c.read_json();
        c.ok("servo", json!({"on": true}));
        let mut targets = 0;
        for x in [4.0, 7.0, 5.0] {
            let r = c.ok("move", json!({"x_um": x, "wait": true, "timeout_s": 10}));
            assert_eq!(r["settled"], true, "{r}");
            targets += 1;
        }
        targets
    });
    let mut c = d.connect();
    let expect_null_error = |c: &mut Raw, bytes: &[u8], code: &str| {
        c.send_raw(bytes);
        let r = c.read_response();
        assert!(r["id"].is_null(), "{r}");
        assert_eq!(r["ok"], false);
        assert_eq!(r["error"]["code"], code, "{r}");
    };
    expect_null_error(&mut c, b"not json at all\n", "bad_request");
    expect_null_error(&mut c, b"[1, 2, 3]\n", "bad_request");
    expect_null_error(&mut c, b"{\"cmd\":\"status\"}\n", "bad_request");
    expect_null_error(
        &mut c,
        b"{\"id\":1,\"cmd\":\"st\xff\xfeatus\"}\n",
        "bad_request",
    );
    let mut big = vec![b'{'; 70 * 1024];
    big.push(b'\n');
    expect_null_error(&mut c, &big, "too_large");
    // An oversized line sent in pieces, then a valid request right after it on the same
    // connection.
    let mut big = br#"{"id":2,"cmd":"status","pad":""#.to_vec();
    big.extend_from_slice(&[b'a'; 100 * 1024]);
    big.extend_from_slice(b"\"}\n");
    for chunk in big.chunks(7000) {
        c.send_raw(chunk);
    }
    let r = c.read_response();
    assert_eq!(r["error"]["code"], "too_large", "{r}");
    // Empty lines are ignored; the connection still works.
    c.send_raw(b"\n\r\n");
    let st = c.ok("status", json!({}));
    assert!(st["ticks"].is_null() && st["loop"]["ticks"].as_u64().unwrap() > 0);
    assert_eq!(worker.join().unwrap(), 3);
}

#[test]
fn auth_token() {
    let dir = tempfile::tempdir().unwrap();
    let token = dir.path().join("token");
    std::fs::write(&token, "correct-horse\n").unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&token, std::fs::Permissions::from_mode(0o600)).unwrap();
    let d = Daemon::start(&["--token-file", token.to_str().unwrap()]);
    let mut c = d.connect();
    assert_eq!(c.hello["auth_required"], true);
    // Before auth a request is not even read: a bare `unauthorized` without its id.
    c.send(&json!({"id": 1, "cmd": "status"}));
    let r = c.read_response();
    assert_eq!(
        (&r["id"], &r["error"]["code"]),
        (&Value::Null, &json!("unauthorized"))
    );
    c.err("auth", json!({"token": "wrong"}), "unauthorized");
    c.ok("auth", json!({"token": "correct-horse"}));
    assert!(c.ok("status", json!({}))["loop"]["ticks"].as_u64().unwrap() > 0);
    // Another connection is not authenticated by this one.
    let mut other = d.connect();
    other.send(&json!({"id": 1, "cmd": "status"}));
    assert_eq!(other.read_response()["error"]["code"], "unauthorized");
}

#[test]
fn client_limit() {
    let d = Daemon::start(&["--max-clients", "1"]);
    let mut first = d.connect();
    let mut second = Raw::connect(d.addr);
    let line = second.read_json();
    assert_eq!(line["ok"], false, "{line}");
    assert_eq!(line["error"]["code"], "busy");
    assert!(
        second.try_read_json(Duration::from_secs(5)).is_none(),
        "not closed"
    );
    first.ok("status", json!({}));
}

#[test]
fn start_refusals() {
    let run = |args: &[&str]| {
        let out = std::process::Command::new(common::daemon_path())
            .args(args)
            .output()
            .expect("run pas-daemon");
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).to_string(),
        )
    };
    let (code, err) = run(&["--listen", "0.0.0.0:0"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("token"), "{err}");
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("w.json");
    std::fs::write(&w, "{\"format\": \"something else\"}").unwrap();
    let (code, err) = run(&["--listen", "127.0.0.1:0", "--weights", w.to_str().unwrap()]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("weights"), "{err}");
    // --print-config prints a complete TOML document and exits 0.
    let out = std::process::Command::new(common::daemon_path())
        .args(["--print-config", "--rate-hz", "5000"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    let v: toml_like::Doc = toml_like::parse(&text);
    assert_eq!(
        v.get("rate_hz").map(String::as_str),
        Some("5000.0"),
        "{text}"
    );
    assert!(text.contains("[stage"), "{text}");
    assert!(text.contains("[rt]"), "{text}");
}

/// A tiny reader of top-level `key = value` lines, enough to check `--print-config`
/// without a TOML dependency in the root package.
mod toml_like {
    pub type Doc = std::collections::HashMap<String, String>;
    pub fn parse(text: &str) -> Doc {
        text.lines()
            .take_while(|l| !l.starts_with('['))
            .filter_map(|l| l.split_once(" = "))
            .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
            .collect()
    }
}

#[test]
fn weights_round_trip_and_subscribe() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    let doc = c.ok("weights_get", json!({}));
    assert!(doc.get("checksum").is_some(), "{doc}");
    let r = c.ok("weights_put", json!({ "weights": doc.clone() }));
    assert_eq!(r["trained"], false);
    assert_eq!(r["learned"], false);
    // A tampered document is refused and the weights in use stay.
    let mut bad = doc.clone();
    bad["checksum"] = json!("fnv1a64:0000000000000000");
    let msg = c.err("weights_put", json!({ "weights": bad }), "bad_request");
    assert!(msg.contains("weights"), "{msg}");
    assert_eq!(c.ok("weights_get", json!({})), doc);
    c.err("save", json!({}), "not_trained");
    assert!(!d.dir.path().join("state").join("weights.json").exists());

    c.ok("subscribe", json!({"rate_hz": 20.0}));
    let start = Instant::now();
    let mut statuses = 0;
    while statuses < 5 && start.elapsed() < WAIT {
        if let Some(v) = c.next_event(Duration::from_secs(2)) {
            if v["event"] == "status" {
                assert!(v["position_um"].is_array(), "{v}");
                statuses += 1;
            }
        }
    }
    assert_eq!(statuses, 5);
    let took = start.elapsed();
    assert!(
        took >= Duration::from_millis(150),
        "5 events at 20 Hz came in {took:?}"
    );
    c.ok("unsubscribe", json!({}));
    c.events.clear();
    // After the response no more status events arrive (one already on its way when the
    // unsubscribe was answered is tolerated).
    let mut late = 0;
    while let Some(v) = c.try_read_json(Duration::from_millis(300)) {
        assert_eq!(v["event"], "status", "{v}");
        late += 1;
        assert!(late <= 1, "status events keep coming after unsubscribe");
    }
}

#[test]
fn client_library_against_daemon() {
    use pas_protocol::client::{Client, ClientError, ClientOptions};
    use pas_protocol::{Activity, ErrorCode, Event, Mode, MoveParams};
    let d = Daemon::start(&[]);
    let mut c = Client::connect(d.addr, &ClientOptions::default()).unwrap();
    assert_eq!(c.hello().axes, vec!["x", "y"]);
    let st = c.status().unwrap();
    assert_eq!(st.loop_.rate_hz, 10_000.0);
    assert_eq!(st.activity, Activity::Idle);
    assert_eq!(st.fault, None);
    assert!(c.servo(true).unwrap().servo);
    let err = c.move_to(&MoveParams::to([Some(99.0), None])).unwrap_err();
    assert_eq!(err.code(), Some(ErrorCode::OutOfRange));
    assert!(matches!(err, ClientError::Refused { .. }));
    let r = c
        .move_to(&MoveParams::to([Some(9.0), None]).waiting(0.122, 10.0))
        .unwrap();
    assert!(r.settled, "{r:?}");
    assert!((r.position_um[0] - 9.0).abs() <= 0.122, "{r:?}");
    // The recent window covers the time since start (under 10 s here): its ticks are the
    // ticks run in it, no more than since start.
    let st = c.status().unwrap();
    let recent = st.loop_.recent;
    assert!(
        recent.window_s > 0.0 && recent.window_s <= 10.0 + 1e-6,
        "{recent:?}"
    );
    assert!(
        recent.ticks > 0 && recent.ticks <= st.loop_.ticks,
        "{recent:?} vs {:?}",
        st.loop_
    );
    assert!(recent.missed_deadlines <= st.loop_.missed_deadlines);
    assert_eq!(c.set_mode(Mode::Pi).unwrap().mode, Mode::Pi);
    // The mode change comes back as a typed event (the lease holder gets stage events).
    let deadline = Instant::now() + WAIT;
    let mut changed = None;
    while changed.is_none() && Instant::now() < deadline {
        if let Some(Event::ModeChanged(m)) = c.next_event(Duration::from_millis(200)).unwrap() {
            changed = Some(m.mode);
        }
    }
    assert_eq!(changed, Some(Mode::Pi));
}

/// Reads lines until an event named `name` (bounded by [`WAIT`]).
fn wait_for_event(c: &mut Raw, name: &str) -> Value {
    let deadline = Instant::now() + WAIT;
    let mut seen = Vec::new();
    while Instant::now() < deadline {
        if let Some(v) = c.next_event(Duration::from_millis(500)) {
            if v["event"] == name {
                return v;
            }
            if seen.len() < 20 {
                seen.push(v);
            }
        }
    }
    panic!("no {name} event within {WAIT:?}; saw {seen:?}");
}

/// Regression (no implicit servo): `move`, `track`, `calibrate` and `train` used to switch the
/// servo on by themselves — after a fault and `reset` ("servo off") a `move` started moving at
/// once. With the servo off they are refused with a message that says how to switch it on.
#[test]
fn motion_is_refused_with_the_servo_off() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    for (cmd, params) in [
        ("move", json!({"x_um": 8.0, "y_um": 8.0})),
        (
            "track",
            json!({"shape": "circle", "radius_um": 2.0, "frequency_hz": 1.0, "wait": false}),
        ),
        ("calibrate", json!({"wait": false})),
        ("train", json!({"budget_s": 1.0})),
    ] {
        let msg = c.err(cmd, params, "bad_request");
        assert!(msg.contains("pas-cli servo on"), "{cmd}: {msg}");
        let st = c.ok("status", json!({}));
        assert_eq!(st["servo"], false, "{cmd} switched the servo on");
        assert_eq!(st["activity"], "idle", "{cmd}");
    }
    c.ok("servo", json!({"on": true}));
    c.ok("move", json!({"x_um": 8.0, "y_um": 8.0}));
}

#[test]
fn train_and_track_events() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    let r = c.ok("train", json!({"budget_s": 1.0, "axes": ["x"]}));
    assert_eq!(r["started"], true);
    assert_eq!(c.ok("status", json!({}))["training"], true);
    c.err("move", json!({"x_um": 5.0}), "busy");
    c.err("train", json!({"budget_s": 0.0}), "bad_request");
    let done = wait_for_event(&mut c, "train_done");
    assert_eq!(done["reason"], "budget", "{done}");
    assert_eq!(done["sse"].as_array().map(Vec::len), Some(2));
    assert_eq!(c.ok("status", json!({}))["training"], false);

    c.ok("train", json!({"budget_s": 600.0}));
    c.ok("train_stop", json!({}));
    let done = wait_for_event(&mut c, "train_done");
    assert_eq!(done["reason"], "requested", "{done}");

    let r = c.ok(
        "track",
        json!({"shape": "sine", "amplitude_um": 3.0, "frequency_hz": 4.0, "cycles": 2,
               "axes": ["x"], "center_um": [9.0, 9.0], "wait": false}),
    );
    assert_eq!(r["started"], true);
    assert_eq!(r["duration_s"], 0.5);
    let done = wait_for_event(&mut c, "track_done");
    let max = xy(&done["max_error_um"]);
    let rms = xy(&done["rms_error_um"]);
    // The PI follows a 3 µm, 4 Hz sine to about 1.6 µm max / 0.6 µm RMS; a stage that stays
    // at the centre has 3 µm max / 2.1 µm RMS. The untracked y axis holds its position.
    assert!(max[0] > 0.0 && max[0] < 2.25, "x max error: {done}");
    assert!(rms[0] > 0.0 && rms[0] < 1.2, "x RMS error: {done}");
    assert!(max[1] < 0.5, "y (not tracked) moved: {done}");
}

#[test]
fn train_variant_switches_the_nn_layout() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    let layout = |c: &mut Raw| c.ok("weights_get", json!({}))["variant"].clone();
    assert_eq!(layout(&mut c), "two");
    c.err(
        "train",
        json!({"budget_s": 1.0, "variant": "three"}),
        "bad_request",
    );
    assert_eq!(layout(&mut c), "two", "a refused train changes nothing");
    // Refused by the stage (the servo is off) after the daemon prepared the other layout:
    // the weights in use stay.
    let before = c.ok("weights_get", json!({}));
    c.err(
        "train",
        json!({"budget_s": 1.0, "variant": "one"}),
        "bad_request",
    );
    assert_eq!(
        c.ok("weights_get", json!({})),
        before,
        "a train the stage refused changed the weights"
    );
    c.ok("servo", json!({"on": true}));
    let r = c.ok("train", json!({"budget_s": 0.2, "variant": "one"}));
    assert_eq!(r["fresh_layout"], true, "{r}");
    let done = wait_for_event(&mut c, "train_done");
    assert_eq!(done["reason"], "budget", "{done}");
    assert_eq!(layout(&mut c), "one");
    // The layout in use: trained further, not replaced.
    let r = c.ok("train", json!({"budget_s": 0.2, "variant": "one"}));
    assert_eq!(r["fresh_layout"], false, "{r}");
    wait_for_event(&mut c, "train_done");
}

#[test]
fn save_and_restart_with_weights() {
    use pas_core::compensator::Compensator;
    use pas_core::stage::StageConfig;
    use pas_core::weights::WeightsFile;
    let cfg = StageConfig::default();
    let mut comp = Compensator::new(&cfg.nn, 3);
    comp.learn([0.3, 0.6], [0.2, 0.5], [0.1, -0.1], [true, true]);
    assert!(comp.is_trained());
    let doc = serde_json::to_value(WeightsFile::from_compensator(&comp, &cfg.workspace)).unwrap();

    let d = Daemon::start(&[]);
    let mut c = d.connect();
    c.err("mode", json!({"mode": "pi-nn"}), "not_trained");
    assert_eq!(
        c.ok("weights_put", json!({ "weights": doc }))["trained"],
        true
    );
    assert_eq!(c.ok("status", json!({}))["trained"], true);
    let path = c.ok("save", json!({}))["path"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(
        std::path::Path::new(&path),
        d.dir.path().join("state").join("weights.json")
    );
    let saved = WeightsFile::parse(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert_eq!(
        serde_json::to_value(&saved).unwrap(),
        c.ok("weights_get", json!({}))
    );
    c.ok("mode", json!({"mode": "pi-nn"}));

    let d2 = Daemon::start(&["--weights", &path]);
    let mut c2 = d2.connect();
    assert_eq!(c2.ok("status", json!({}))["trained"], true);
    c2.ok("mode", json!({"mode": "pi-nn"}));
}

#[test]
fn systemd_notify() {
    use std::os::unix::net::UnixDatagram;
    let sock_dir = tempfile::tempdir().unwrap();
    let path = sock_dir.path().join("notify");
    let sock = UnixDatagram::bind(&path).unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let mut d = Daemon::start_with_env(
        common::TEST_CONFIG,
        &[],
        &[
            ("NOTIFY_SOCKET", path.as_os_str()),
            ("WATCHDOG_USEC", std::ffi::OsStr::new("400000")),
        ],
    );
    let recv = || {
        let mut buf = [0u8; 256];
        let n = sock.recv(&mut buf).expect("a notification");
        String::from_utf8_lossy(&buf[..n]).to_string()
    };
    assert_eq!(recv(), "READY=1");
    // Every 200 ms while the loop ticks.
    assert_eq!(recv(), "WATCHDOG=1");
    assert_eq!(recv(), "WATCHDOG=1");
    assert_eq!(d.stop_with(libc::SIGTERM).code(), Some(0));
    let mut rest = Vec::new();
    sock.set_read_timeout(Some(Duration::from_millis(500)))
        .unwrap();
    for _ in 0..100 {
        let mut buf = [0u8; 256];
        match sock.recv(&mut buf) {
            Ok(n) => rest.push(String::from_utf8_lossy(&buf[..n]).to_string()),
            Err(_) => break,
        }
    }
    assert_eq!(
        rest.last().map(String::as_str),
        Some("STOPPING=1"),
        "{rest:?}"
    );
}

/// A burst of requests written at once — worker commands, answers the reader gives itself
/// (a malformed line, `auth`), an emergency `stop` and a `move` that waits — is answered once
/// each, in request order, with nothing lost.
#[test]
fn pipelined_requests_are_answered_in_order() {
    let d = Daemon::start(&[]);
    let mut c = Raw::connect(d.addr);
    let hello = c.read_json();
    assert!(hello.get("protocol").is_some(), "{hello}");
    let mut burst = Vec::new();
    let mut expect = Vec::new();
    for i in 0..40i64 {
        let line = match i % 8 {
            0 => json!({"id": i, "cmd": "status"}),
            1 => json!({"id": i, "cmd": "servo", "on": true}),
            2 => {
                json!({"id": i, "cmd": "mode", "mode": if i % 16 == 2 { "pi" } else { "pi-lffc" }})
            }
            3 => json!({"id": i, "cmd": "move", "target_um": [5.0 + (i % 5) as f64, 5.0],
                        "wait": true, "tolerance_um": 0.122, "timeout_s": 10.0}),
            4 => json!({"id": i, "cmd": "stop"}),
            5 => json!({"id": i, "cmd": "auth", "token": "x"}),
            6 => json!({"id": i, "cmd": "no_such_command"}),
            _ => json!({"id": i, "cmd": "status"}),
        };
        burst.extend_from_slice(serde_json::to_string(&line).unwrap().as_bytes());
        burst.push(b'\n');
        expect.push(i);
        if i == 20 {
            // A malformed line in the middle is answered in its place, without an id.
            burst.extend_from_slice(b"{not json\n");
            expect.push(-1);
        }
    }
    c.send_raw(&burst);
    let mut got = Vec::new();
    for _ in 0..expect.len() {
        let r = c.read_response();
        got.push(r["id"].as_i64().unwrap_or(-1));
    }
    assert_eq!(got, expect);
    // Nothing more is owed: the connection is still usable and answers the next request.
    c.send(&json!({"id": 99, "cmd": "status"}));
    assert_eq!(c.read_response()["id"], 99);
}
