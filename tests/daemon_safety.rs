//! End-to-end tests of the emergency paths with the real `pas-daemon` (and `pas-cli`) binaries
//! on loopback.
//!
//! - `stop_from_a_second_connection_ends_a_track` — a 30 s `track` waits on one connection;
//!   `stop` from an observer (no lease) is accepted and ends it: in the recording the
//!   reference freezes within 10 ms of loop time after the observer's last status before the
//!   request; the track's own response ends with "stopped".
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
//! - `a_frozen_simulated_daemon_reports_the_stall_and_does_not_fault` — SIGSTOP for ~50 ms,
//!   SIGCONT: no fault (the simulator advances with the ticks), `status` reports the stall
//!   (count, longest ≥ 40 ms), and the daemon logs it.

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

/// A 30 s circle on `c`, with `wait`, sent without reading its response.
fn send_long_track(c: &mut Raw, id: i64) {
    c.send(&json!({
        "id": id, "cmd": "track", "shape": "circle", "radius_um": 5.0,
        "frequency_hz": 0.5, "cycles": 15, "wait": true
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

/// Starts a track on a holder, then `cmd` from an observer; checks the trajectory ended
/// within 10 ms of loop time of the request.
fn emergency_from_observer_ends_track(cmd: &str, params: Value) {
    let d = Daemon::start(&[]);
    let mut holder = d.connect();
    let mut observer = d.connect();
    holder.ok("servo", json!({"on": true}));
    let rec = holder.ok("record_start", json!({"name": "stop"}));
    send_long_track(&mut holder, 7);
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
    emergency_from_observer_ends_track("stop", json!({}));
}

#[test]
fn servo_off_from_an_observer_ends_a_track() {
    emergency_from_observer_ends_track("servo", json!({"on": false}));
}

#[test]
fn the_holders_own_stop_is_read_while_its_track_waits() {
    let d = Daemon::start(&[]);
    let mut holder = d.connect();
    let mut observer = d.connect();
    holder.ok("servo", json!({"on": true}));
    send_long_track(&mut holder, 7);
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
    let d = Daemon::start(&[]);
    let mut observer = d.connect();
    servo_on_and_leave(&d, &mut observer);
    let addr = d.addr.to_string();
    // A tolerance finer than the encoder's count: this wait never settles.
    let mut child = spawn_cli(
        &addr,
        &[
            "move",
            "12",
            "12",
            "--wait",
            "--tolerance-um",
            "0.000001",
            "--timeout-s",
            "3600",
        ],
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
    send_long_track(&mut holder, 7);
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
