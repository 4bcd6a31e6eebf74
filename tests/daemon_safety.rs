//! End-to-end tests of the emergency paths with the real `pas-daemon` (and `pas-cli`) binaries
//! on loopback.
//!
//! - `stop_from_a_second_connection_ends_a_track` — a 30 s `track` waits on one connection;
//!   `stop` from an observer (no lease) is accepted and ends it: in the recording the
//!   reference freezes within 10 ms of loop time after the observer's last status before the
//!   request; the track's own response ends with "stopped".
//! - `stop_from_a_second_connection_ends_a_learning_track` — the same with a `learn` track.
//! - `servo_off_from_an_observer_ends_a_track` — the same with `servo off`.
//! - `the_holders_own_stop_is_read_while_its_track_waits` — `stop` on the connection whose
//!   `track` waits is read and acted on at once; both responses come, in request order.
//! - `a_killed_client_waiting_on_a_move_frees_the_lease` — `pas-cli move --wait` (a wait
//!   that can never settle) killed with SIGKILL: another connection gets the lease within 1 s.
//! - `a_dropped_holder_stops_its_track` — the connection of a waiting `track` is dropped: the
//!   lease is free and the stage idle within 1 s; with `server.stop_on_disconnect = false`
//!   the trajectory goes on.
//! - `ctrl_c_stops_cli_track_and_calibrate` — SIGINT on `pas-cli track` and on
//!   `pas-cli calibrate`: the stage goes idle, the CLI exits 130.
//! - `ctrl_c_on_cli_train_stops_the_training` — SIGINT on `pas-cli train`: it sends
//!   `train_stop`, reports the training ended `requested` and exits 0; the daemon is no
//!   longer training.
//! - `ctrl_c_on_cli_train_waits_the_grace_period_for_the_end` — against a fake daemon that
//!   confirms `train_stop` but never sends `train_done`: the CLI waits its grace period
//!   (10 s) for the end, then exits 1 saying the daemon did not confirm it.
//! - `cli_train_exits_1_when_the_stage_faults` — `--plant device` on a fake sysfs tree; once
//!   the daemon is training, a counter becomes unreadable (`encoder_read`): `pas-cli train`
//!   says the stage faulted during training and exits 1.
//! - `requests_read_before_a_shutdown_are_answered_shutting_down` — a `track` waits with a
//!   `status` and a `mode` queued behind it on the same connection; SIGTERM: the track ends
//!   with `shutting_down`, the queued requests are answered `shutting_down` in order, then
//!   the `shutdown` event comes and the daemon exits 0.
//! - `a_frozen_simulated_daemon_reports_the_stall_and_does_not_fault` — SIGSTOP for ~50 ms,
//!   SIGCONT: no fault (the simulator advances with the ticks), `status` reports the stall
//!   (count, longest ≥ 40 ms), and the daemon logs it.
//! - `a_daemon_frozen_mid_sweep_fits_its_model_and_does_not_fault` — SIGSTOP for ~50 ms about
//!   2 s into the hysteresis sweep of `calibrate` with `hysteresis`, SIGCONT: the sweep and
//!   the fit go on and answer with residuals within an undisturbed sweep's bounds, both
//!   models held, no fault, the freeze seen in `status`, and `pi-pim` engages.

mod common;

use common::{cli_bin_path, Daemon, Raw, TEST_CONFIG};
use serde_json::{json, Value};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Polls `status` on `c` until `pred` holds; panics after `timeout`. Returns that status.
fn wait_status(c: &mut Raw, timeout: Duration, what: &str, pred: impl Fn(&Value) -> bool) -> Value {
    let deadline = Instant::now() + timeout;
    loop {
        let st = c.ok("status", json!({}));
        if pred(&st) {
            return st;
        }
        assert!(
            Instant::now() < deadline,
            "{what} not within {timeout:?}: {st}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// A 30 s circle on `c`, with `wait`, sent without reading its response; `learn`: with
/// iterative learning.
fn send_long_track(c: &mut Raw, id: i64, learn: bool) {
    c.send(&json!({
        "id": id, "cmd": "track", "shape": "circle", "radius_um": 5.0,
        "frequency_hz": 0.5, "cycles": 15, "wait": true, "learn": learn
    }));
}

fn is_tracking(st: &Value) -> bool {
    st["activity"] == "tracking"
}

/// The response with `id` on `c` (events skipped), within the helpers' bound.
fn response_to(c: &mut Raw, id: i64) -> Value {
    let r = c.read_response();
    assert_eq!(r["id"], id, "{r}");
    r
}

/// Loop time of the last recorded tick whose reference differs from the one before, and of
/// the last sample.
fn last_reference_change(path: &Path) -> (f64, f64) {
    let bytes = std::fs::read(path).expect("recording exists");
    let mut last_ref: Option<(f64, f64)> = None;
    let mut changed_at = f64::NAN;
    let mut last_t = f64::NAN;
    for m in mcap::MessageStream::new(&bytes).expect("MCAP magic") {
        let m = m.expect("a finished recording");
        if m.channel.topic != "/pas/sample" {
            continue;
        }
        let v: Value = serde_json::from_slice(&m.data).unwrap();
        let r = (
            v["reference_um"][0].as_f64().unwrap(),
            v["reference_um"][1].as_f64().unwrap(),
        );
        let t = v["t_s"].as_f64().unwrap();
        if last_ref.is_some_and(|p| p != r) {
            changed_at = t;
        }
        last_ref = Some(r);
        last_t = t;
    }
    (changed_at, last_t)
}

/// Starts a track (a learning one if `learn`) on a holder, then `cmd` from an observer;
/// checks the trajectory ended within 10 ms of loop time of the request.
fn emergency_from_observer_ends_track(cmd: &str, params: Value, learn: bool) {
    let d = Daemon::start(&[]);
    let mut holder = d.connect();
    let mut observer = d.connect();
    holder.ok("servo", json!({"on": true}));
    let rec = holder.ok("record_start", json!({"name": "stop"}));
    send_long_track(&mut holder, 7, learn);
    let st = wait_status(&mut observer, Duration::from_secs(10), "tracking", |s| {
        is_tracking(s) && s["t_s"].as_f64().unwrap() > 0.3
    });
    assert_eq!(st["lease_yours"], false);
    // Let the circle run a little, then stop it from the observer.
    wait_status(&mut observer, Duration::from_secs(10), "circling", |s| {
        s["t_s"].as_f64().unwrap() > st["t_s"].as_f64().unwrap() + 0.5
    });
    let before = observer.ok("status", json!({}));
    let t_request = before["t_s"].as_f64().unwrap();
    assert!(is_tracking(&before), "{before}");
    observer.ok(cmd, params);
    let after = observer.ok("status", json!({}));
    assert_eq!(after["activity"], "idle", "{after}");
    let r = response_to(&mut holder, 7);
    assert_eq!(r["ok"], false, "{r}");
    assert!(
        r["error"]["message"].as_str().unwrap().contains("stopped"),
        "{r}"
    );
    // Record a little of the stillness after the stop.
    wait_status(&mut observer, Duration::from_secs(10), "loop time", |s| {
        s["t_s"].as_f64().unwrap() > t_request + 0.05
    });
    holder.ok("record_stop", json!({}));
    let (changed_at, last_t) = last_reference_change(Path::new(rec["path"].as_str().unwrap()));
    let delay_s = changed_at - t_request;
    eprintln!(
        "{cmd}: reference frozen {:.2} ms of loop time after the request",
        delay_s * 1e3
    );
    assert!(delay_s < 0.010, "stopped {delay_s} s after the request");
    assert!(
        last_t > changed_at + 0.04,
        "the recording goes on after the stop: request {t_request}, last change {changed_at}, last sample {last_t}"
    );
}

#[test]
fn stop_from_a_second_connection_ends_a_track() {
    emergency_from_observer_ends_track("stop", json!({}), false);
}

#[test]
fn stop_from_a_second_connection_ends_a_learning_track() {
    emergency_from_observer_ends_track("stop", json!({}), true);
}

#[test]
fn servo_off_from_an_observer_ends_a_track() {
    emergency_from_observer_ends_track("servo", json!({"on": false}), false);
}

#[test]
fn the_holders_own_stop_is_read_while_its_track_waits() {
    let d = Daemon::start(&[]);
    let mut holder = d.connect();
    let mut observer = d.connect();
    holder.ok("servo", json!({"on": true}));
    send_long_track(&mut holder, 7, false);
    wait_status(
        &mut observer,
        Duration::from_secs(10),
        "tracking",
        is_tracking,
    );
    let start = Instant::now();
    holder.send(&json!({"id": 8, "cmd": "stop"}));
    let track = response_to(&mut holder, 7);
    assert_eq!(track["ok"], false, "{track}");
    let stop = response_to(&mut holder, 8);
    assert_eq!(stop["ok"], true, "{stop}");
    // The track had 30 s to go.
    assert!(
        start.elapsed() < Duration::from_secs(5),
        "{:?}",
        start.elapsed()
    );
    assert_eq!(observer.ok("status", json!({}))["activity"], "idle");
}

fn spawn_cli(addr: &str, args: &[&str]) -> Child {
    Command::new(cli_bin_path())
        .arg("--addr")
        .arg(addr)
        .args(args)
        .env_remove("PAS_ADDR")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawning pas-cli")
}

/// Waits (bounded) for `child` to exit; its exit code.
fn wait_exit(child: &mut Child, timeout: Duration) -> Option<i32> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return st.code();
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("pas-cli did not exit within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Switches the servo on from a short-lived connection and waits until its lease is free.
fn servo_on_and_leave(d: &Daemon, observer: &mut Raw) {
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    drop(c);
    wait_status(observer, Duration::from_secs(5), "lease free", |s| {
        s["lease_held"] == false
    });
}

#[test]
fn a_killed_client_waiting_on_a_move_frees_the_lease() {
    // An hour's settle time: this wait never settles while the test runs.
    let config = format!(
        "{TEST_CONFIG}[[stage.settle]]\ntime_s = 3600.0\n[[stage.settle]]\ntime_s = 3600.0\n"
    );
    let d = Daemon::start_with_config(&config, &[]);
    let mut observer = d.connect();
    servo_on_and_leave(&d, &mut observer);
    let addr = d.addr.to_string();
    let mut child = spawn_cli(
        &addr,
        &["move", "12", "12", "--wait", "--timeout-s", "3600"],
    );
    wait_status(&mut observer, Duration::from_secs(10), "lease taken", |s| {
        s["lease_held"] == true && s["target_um"][0] == 12.0
    });
    child.kill().unwrap();
    let _ = child.wait();
    let killed = Instant::now();
    let mut next = d.connect();
    loop {
        let r = next.request("move", json!({"x_um": 6.0}));
        if r["ok"] == true {
            break;
        }
        assert_eq!(r["error"]["code"], "busy", "{r}");
        assert!(
            killed.elapsed() < Duration::from_secs(1),
            "lease still held {:?} after the kill",
            killed.elapsed()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    eprintln!("lease free {:?} after SIGKILL", killed.elapsed());
}

fn dropped_holder(config: &str) -> Value {
    let d = Daemon::start_with_config(config, &[]);
    let mut holder = d.connect();
    let mut observer = d.connect();
    holder.ok("servo", json!({"on": true}));
    send_long_track(&mut holder, 7, false);
    wait_status(
        &mut observer,
        Duration::from_secs(10),
        "tracking",
        is_tracking,
    );
    drop(holder);
    let dropped = Instant::now();
    let st = wait_status(&mut observer, Duration::from_secs(5), "lease free", |s| {
        s["lease_held"] == false
    });
    assert!(
        dropped.elapsed() < Duration::from_secs(1),
        "{:?}",
        dropped.elapsed()
    );
    st
}

#[test]
fn a_dropped_holder_stops_its_track() {
    let st = dropped_holder(TEST_CONFIG);
    assert_eq!(st["activity"], "idle", "{st}");
    // Negative control: configured not to stop, the trajectory goes on.
    let config = format!("{TEST_CONFIG}[server]\nstop_on_disconnect = false\n");
    let st = dropped_holder(&config);
    assert_eq!(st["activity"], "tracking", "{st}");
}

#[test]
fn ctrl_c_stops_cli_track_and_calibrate() {
    // Long calibration legs so that the calibration is surely running at the Ctrl-C.
    let config = format!("{TEST_CONFIG}[stage.calibrate]\nsettle_s = 20.0\n");
    let d = Daemon::start_with_config(&config, &[]);
    let mut observer = d.connect();
    let addr = d.addr.to_string();
    for (args, activity) in [
        (
            &[
                "track",
                "circle",
                "--radius-um",
                "5",
                "--freq-hz",
                "0.5",
                "--cycles",
                "15",
            ][..],
            "tracking",
        ),
        (&["calibrate"][..], "calibrating"),
    ] {
        servo_on_and_leave(&d, &mut observer);
        let mut child = spawn_cli(&addr, args);
        wait_status(&mut observer, Duration::from_secs(10), activity, |s| {
            s["activity"] == activity
        });
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
        let code = wait_exit(&mut child, Duration::from_secs(10));
        assert_eq!(code, Some(130), "{args:?}");
        let st = observer.ok("status", json!({}));
        assert_eq!(st["activity"], "idle", "{args:?}: {st}");
    }
}

#[test]
fn a_frozen_simulated_daemon_reports_the_stall_and_does_not_fault() {
    // The default stall policy, not the tests' tolerant one.
    let d = Daemon::start_with_config("[rt]\nmlockall = false\n", &[]);
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    wait_status(&mut c, Duration::from_secs(10), "ticking", |s| {
        s["loop"]["ticks"].as_u64().unwrap() > 1000
    });
    let pid = d.pid() as i32;
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_millis(50));
    // SAFETY: as above.
    unsafe { libc::kill(pid, libc::SIGCONT) };
    let st = wait_status(&mut c, Duration::from_secs(10), "a stall", |s| {
        s["loop"]["stalls"].as_u64().unwrap_or(0) >= 1
    });
    assert_eq!(st["fault"], Value::Null, "{st}");
    assert!(
        st["loop"]["longest_stall_ms"].as_f64().unwrap() >= 40.0,
        "{st}"
    );
    assert_eq!(st["loop"]["stall_fault_ms"], Value::Null, "{st}");
    assert!(
        st["loop"]["missed_deadlines"].as_u64().unwrap() >= 400,
        "{st}"
    );
    let deadline = Instant::now() + Duration::from_secs(10);
    while !d.stderr().contains("stalled the control loop") {
        assert!(
            Instant::now() < deadline,
            "no stall in the log: {}",
            d.stderr()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // Still serving and controlling.
    c.ok("move", json!({"x_um": 6.0, "wait": true, "timeout_s": 5}));
}

#[test]
fn requests_read_before_a_shutdown_are_answered_shutting_down() {
    let mut d = Daemon::start(&[]);
    let mut holder = d.connect();
    let mut observer = d.connect();
    holder.ok("servo", json!({"on": true}));
    // One write: the track and the two requests queued behind it are read together.
    let mut lines = Vec::new();
    for v in [
        json!({"id": 1, "cmd": "track", "shape": "circle", "radius_um": 5.0,
               "frequency_hz": 0.5, "cycles": 15, "wait": true}),
        json!({"id": 2, "cmd": "status"}),
        json!({"id": 3, "cmd": "mode", "mode": "pi"}),
    ] {
        lines.extend(serde_json::to_vec(&v).unwrap());
        lines.push(b'\n');
    }
    holder.send_raw(&lines);
    wait_status(
        &mut observer,
        Duration::from_secs(10),
        "tracking",
        is_tracking,
    );
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(d.pid() as i32, libc::SIGTERM) };
    let mut answers = Vec::new();
    let mut shutdown_event = false;
    let deadline = Instant::now() + Duration::from_secs(10);
    while Instant::now() < deadline && !shutdown_event {
        let Some(v) = holder.try_read_json(Duration::from_secs(1)) else {
            continue;
        };
        if v.get("ok").is_some() {
            answers.push(v);
        } else if v["event"] == "shutdown" {
            shutdown_event = true;
        }
    }
    let ids: Vec<&Value> = answers.iter().map(|a| &a["id"]).collect();
    assert_eq!(ids, [&json!(1), &json!(2), &json!(3)], "{answers:?}");
    for a in &answers {
        assert_eq!(a["ok"], false, "{a}");
        assert_eq!(a["error"]["code"], "shutting_down", "{a}");
    }
    assert!(shutdown_event, "no shutdown event: {answers:?}");
    assert_eq!(d.stop_with(libc::SIGTERM).code(), Some(0));
}

fn read(dir: &Path, name: &str) -> String {
    std::fs::read_to_string(dir.join(name)).unwrap_or_default()
}

/// Waits (bounded) until `pas-cli train` logged to `dir` has printed a progress line: it has
/// its `train` response and waits for events (a Ctrl-C during the read of a response ends it
/// with a connection error instead).
fn wait_for_progress_line(dir: &Path, timeout: Duration) {
    let deadline = Instant::now() + timeout;
    while !read(dir, "err").contains(" measurements)") {
        assert!(
            Instant::now() < deadline,
            "no progress line within {timeout:?}: {}",
            read(dir, "err")
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn ctrl_c_on_cli_train_stops_the_training() {
    let d = Daemon::start(&[]);
    let mut observer = d.connect();
    servo_on_and_leave(&d, &mut observer);
    let dir = tempfile::tempdir().unwrap();
    let mut child = common::cli::spawn_logged(
        &d.addr.to_string(),
        &["--json", "train", "--seconds", "3600"],
        dir.path(),
    );
    wait_status(&mut observer, Duration::from_secs(10), "training", |s| {
        s["training"] == true
    });
    // The Ctrl-C must come while the CLI waits for events, not while it reads the response
    // to `train`: wait (bounded) for its first progress line (500 measurements).
    wait_for_progress_line(dir.path(), Duration::from_secs(60));
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let code = wait_exit(&mut child, Duration::from_secs(20));
    let (out, err) = (read(dir.path(), "out"), read(dir.path(), "err"));
    assert_eq!(code, Some(0), "stdout {out}; stderr {err}");
    assert!(err.contains("stopping the training"), "{err}");
    let summary: Value = serde_json::from_str(out.trim()).expect("one JSON summary");
    assert_eq!(summary["reason"], "requested", "{summary}");
    let st = observer.ok("status", json!({}));
    assert_eq!(st["training"], false, "{st}");
    assert_eq!(st["activity"], "idle", "{st}");
}

#[test]
fn cli_train_exits_1_when_the_stage_faults() {
    use std::os::unix::fs::FileExt;
    // The device backend on a fake sysfs tree: the fault is injected when the test chooses,
    // once the daemon is training, by making a counter unreadable.
    let tree = common::fake_device_tree();
    let config = format!(
        "{TEST_CONFIG}[plant]\nbackend = \"device\"\n[plant.device]\nroot = {:?}\n{}",
        tree.path(),
        common::ABSOLUTE_DEVICE_AXES
    );
    let d = Daemon::start_with_config(&config, &[]);
    let mut observer = d.connect();
    servo_on_and_leave(&d, &mut observer);
    assert_eq!(observer.ok("status", json!({}))["fault"], Value::Null);
    let dir = tempfile::tempdir().unwrap();
    let mut child = common::cli::spawn_logged(
        &d.addr.to_string(),
        &["train", "--seconds", "3600"],
        dir.path(),
    );
    wait_status(&mut observer, Duration::from_secs(20), "training", |s| {
        s["training"] == true
    });
    // Rewritten in place (same length), as the kernel presents a new value behind the same
    // open file: the next read fails to parse.
    std::fs::OpenOptions::new()
        .write(true)
        .open(
            tree.path()
                .join("sys/bus/counter/devices/counter0/count1/count"),
        )
        .unwrap()
        .write_all_at(b"xyz", 0)
        .unwrap();
    let code = wait_exit(&mut child, Duration::from_secs(20));
    let err = read(dir.path(), "err");
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("the stage faulted during training: encoder_read"),
        "{err}"
    );
    let st = observer.ok("status", json!({}));
    assert_eq!(st["fault"], "encoder_read", "{st}");
    assert_eq!(st["training"], false, "{st}");
}

/// A fake daemon on loopback for one connection: the hello, then `train` and `train_stop`
/// answered as the real one does, one `train_progress` after the `train`, and no other event
/// (so no `train_done`). Each command read is sent on the channel.
fn fake_daemon_without_train_done() -> (std::net::SocketAddr, std::sync::mpsc::Receiver<String>) {
    use std::io::{BufRead, BufReader, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        listener.set_nonblocking(true).unwrap();
        let deadline = Instant::now() + Duration::from_secs(60);
        let mut stream = loop {
            match listener.accept() {
                Ok((s, _)) => break s,
                Err(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(5)),
                Err(e) => panic!("no client: {e}"),
            }
        };
        stream.set_nonblocking(false).unwrap();
        stream
            .set_read_timeout(Some(Duration::from_secs(60)))
            .unwrap();
        let hello = json!({"protocol": "pas", "protocol_version": 1, "daemon_version": "0.1.0",
            "axes": ["x", "y"], "workspace": {"min_um": [0.5, 0.5], "max_um": [18.0, 18.0]},
            "rate_hz": 10000.0, "auth_required": false});
        writeln!(stream, "{hello}").unwrap();
        let mut reader = BufReader::new(stream.try_clone().unwrap());
        for _ in 0..100 {
            let mut line = String::new();
            if reader.read_line(&mut line).unwrap_or(0) == 0 {
                return;
            }
            let req: Value = serde_json::from_str(&line).unwrap();
            let cmd = req["cmd"].as_str().unwrap_or_default().to_string();
            let reply = match cmd.as_str() {
                "train" => json!({"id": req["id"], "ok": true,
                    "result": {"started": true, "budget_s": 3600.0, "fresh_layout": false}}),
                "train_stop" => json!({"id": req["id"], "ok": true, "result": {"stopped": true}}),
                _ => json!({"id": req["id"], "ok": false,
                    "error": {"code": "bad_request", "message": "not in this fake"}}),
            };
            writeln!(stream, "{reply}").unwrap();
            if cmd == "train" {
                // One progress event: the CLI prints it once it waits in its event loop.
                let progress = json!({"event": "train_progress", "t_s": 0.5,
                    "sse": [0.5, 0.25], "measurements": 7, "elapsed_s": 0.5});
                writeln!(stream, "{progress}").unwrap();
            }
            let _ = tx.send(cmd);
        }
    });
    (addr, rx)
}

#[test]
fn ctrl_c_on_cli_train_waits_the_grace_period_for_the_end() {
    /// `TRAIN_STOP_GRACE` of pas-cli.
    const GRACE: Duration = Duration::from_secs(10);
    let (addr, commands) = fake_daemon_without_train_done();
    let dir = tempfile::tempdir().unwrap();
    let mut child = common::cli::spawn_logged(
        &addr.to_string(),
        &["train", "--seconds", "3600"],
        dir.path(),
    );
    let first = commands.recv_timeout(Duration::from_secs(20));
    assert_eq!(first.as_deref(), Ok("train"));
    // The Ctrl-C must come while the CLI waits for events, not while it reads the response
    // to `train`: wait (bounded) for its progress line.
    wait_for_progress_line(dir.path(), Duration::from_secs(20));
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let interrupted = Instant::now();
    let next = commands.recv_timeout(Duration::from_secs(20));
    assert_eq!(
        next.as_deref(),
        Ok("train_stop"),
        "{}",
        read(dir.path(), "err")
    );
    let code = wait_exit(&mut child, GRACE + Duration::from_secs(20));
    let waited = interrupted.elapsed();
    let err = read(dir.path(), "err");
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("the daemon did not confirm the end of the training"),
        "{err}"
    );
    assert!(
        waited >= GRACE,
        "gave up after {waited:?}, before the grace period"
    );
}

#[test]
fn a_daemon_frozen_mid_sweep_fits_its_model_and_does_not_fault() {
    // The default stall policy, not the tests' tolerant one.
    let d = Daemon::start_with_config("[rt]\nmlockall = false\n", &[]);
    let mut holder = d.connect();
    let mut observer = d.connect();
    holder.ok("servo", json!({"on": true}));
    holder.send(&json!({"id": 5, "cmd": "calibrate", "hysteresis": true}));
    // About 2 s of loop time into the ~6 s sweep.
    let start = wait_status(&mut observer, Duration::from_secs(10), "sweeping", |s| {
        s["activity"] == "calibrating"
    });
    let t0 = start["t_s"].as_f64().unwrap();
    wait_status(&mut observer, Duration::from_secs(10), "mid-sweep", |s| {
        s["activity"] == "calibrating" && s["t_s"].as_f64().unwrap() > t0 + 2.0
    });
    let pid = d.pid() as i32;
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_millis(50));
    // SAFETY: as above.
    unsafe { libc::kill(pid, libc::SIGCONT) };

    let r = response_to(&mut holder, 5);
    assert_eq!(r["ok"], true, "the sweep and fit went on: {r}");
    let res = &r["result"];
    assert_eq!(res["held"], json!([true, true]), "{r}");
    for axis in 0..2 {
        // The same bounds as an undisturbed sweep's (tests/daemon_pim.rs).
        let fit = &res["hysteresis"][axis];
        let (rms, max) = (
            fit["rms_um"].as_f64().unwrap(),
            fit["max_um"].as_f64().unwrap(),
        );
        assert!(rms > 0.0 && rms < 0.5 && max < 3.0, "axis {axis}: {fit}");
    }
    let st = observer.ok("status", json!({}));
    assert_eq!(st["fault"], Value::Null, "{st}");
    assert_eq!(st["hysteresis_model"], json!([true, true]), "{st}");
    assert!(
        st["loop"]["longest_stall_ms"].as_f64().unwrap() >= 40.0,
        "the freeze was seen: {st}"
    );
    // The model serves: pi-pim engages.
    holder.ok("mode", json!({"mode": "pi-pim"}));
}
