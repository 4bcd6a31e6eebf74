//! End-to-end tests of how `pas-cli` reports failures: the real binary against the real
//! `pas-daemon` on loopback (or against sockets that misbehave on purpose).
//!
//! - `json_failures_are_one_object_on_stdout` — with `--json` every failure (a usage error
//!   clap or the CLI finds, a refusal, no daemon) prints `{"ok": false, "error": {code,
//!   message, exit}}` on stdout as well as its line on stderr; an address without a port is a
//!   usage error (exit 2), not "cannot connect".
//! - `connect_timeouts_and_silent_peers_say_what_happened` — a listener whose backlog is full
//!   (the SYN goes unanswered: what an unreachable host looks like) reports a timeout; a peer
//!   that accepts but never sends the hello says so.
//! - `a_fault_during_a_track_is_a_fault_with_the_way_back` — the device backend on a fake
//!   sysfs tree, a counter made unreadable while `track` runs: the CLI says the stage faulted
//!   during the trajectory (not "refused"), exits 1, names `pas-cli reset`; a move after it is
//!   refused with the same recovery; the daemon logged the fault and the lease changes.
//! - `saves_into_a_broken_state_dir_fail_naming_the_file_and_change_nothing` — `pas-cli save`
//!   and `param save` when the state directory has become a file: exit 1, one line, `io`,
//!   naming what was not saved and the file; the weights and the parameter stay in use; with
//!   the directory back both saves work.
//! - `untrained_weights_are_not_saved_to_a_file` — `save FILE` on an untrained daemon exits 1
//!   with `not_trained`, as `save` does, and writes nothing.
//! - `a_tolerance_below_one_count_is_refused_and_nothing_moves`.
//! - `plot_into_a_missing_directory_is_one_clear_line`.
//! - `plain_status_shows_activity_lease_and_real_time_settings`.

mod common;

use common::cli::{cli, spawn_logged, CliOut};
use common::{fake_device_tree, Daemon, TEST_CONFIG};
use serde_json::{json, Value};
use std::io::Read;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::time::{Duration, Instant};

const SHORT: Duration = Duration::from_secs(20);

fn at(addr: &str, args: &[&str]) -> CliOut {
    cli(Some(addr), args, SHORT)
}

/// The one JSON object on stdout of a failed `--json` run, with its code and exit checked.
fn error_object(out: &CliOut, code: &str, exit: i32) -> Value {
    assert_eq!(
        out.code, exit,
        "stdout {} stderr {}",
        out.stdout, out.stderr
    );
    let v = out.json();
    assert_eq!(v["ok"], false, "{v}");
    assert_eq!(v["error"]["code"], code, "{v}");
    assert_eq!(v["error"]["exit"], exit, "{v}");
    assert!(
        !v["error"]["message"]
            .as_str()
            .unwrap_or_default()
            .is_empty(),
        "{v}"
    );
    v
}

#[test]
fn json_failures_are_one_object_on_stdout() {
    // No port: a usage error before any connection, whatever is listening.
    let out = cli(None, &["--json", "--addr", "127.0.0.1", "status"], SHORT);
    let v = error_object(&out, "usage", 2);
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("has no port"),
        "{v}"
    );
    assert!(out.stderr.contains("HOST:PORT"), "{}", out.stderr);
    // clap's own refusal and the CLI's own check.
    error_object(&cli(None, &["--json", "servo"], SHORT), "usage", 2);
    error_object(
        &cli(Some("127.0.0.1:9"), &["--json", "move", "NaN", "5"], SHORT),
        "usage",
        2,
    );
    // Without --json stdout stays empty.
    let plain = cli(None, &["--addr", "127.0.0.1", "status"], SHORT);
    assert_eq!(plain.code, 2, "{}", plain.stderr);
    assert!(plain.stdout.is_empty(), "{}", plain.stdout);

    let d = Daemon::start(&[]);
    let addr = d.addr.to_string();
    assert_eq!(at(&addr, &["servo", "on"]).code, 0);
    let out = at(&addr, &["--json", "move", "40", "5"]);
    out.assert_one_line_error(1);
    let v = error_object(&out, "out_of_range", 1);
    assert_eq!(
        v["error"]["message"].as_str().unwrap(),
        out.stderr.trim_end().trim_start_matches("pas-cli: "),
        "the same message on both"
    );
    drop(d);
    let out = cli(Some(&addr), &["--json", "status"], SHORT);
    error_object(&out, "connect", 3);
}

/// A loopback listener with a backlog of 0 whose one queue slot is taken: the kernel drops
/// further SYNs, so a connect to it times out (what an unreachable host looks like). Returns
/// the listening socket and the connection that fills the queue (keep both alive).
fn full_backlog_listener() -> (OwnedFd, std::net::TcpStream, std::net::SocketAddr) {
    // SAFETY: plain socket calls on a fresh descriptor, owned by the returned OwnedFd.
    let fd = unsafe {
        let fd = libc::socket(libc::AF_INET, libc::SOCK_STREAM, 0);
        assert!(fd >= 0, "socket");
        OwnedFd::from_raw_fd(fd)
    };
    let mut sa: libc::sockaddr_in = unsafe { std::mem::zeroed() };
    sa.sin_family = libc::AF_INET as libc::sa_family_t;
    sa.sin_addr.s_addr = u32::from(std::net::Ipv4Addr::LOCALHOST).to_be();
    let len = std::mem::size_of::<libc::sockaddr_in>() as libc::socklen_t;
    // SAFETY: `sa` is a valid sockaddr_in of `len` bytes; `fd` is a socket.
    unsafe {
        assert_eq!(
            libc::bind(
                fd.as_raw_fd(),
                (&sa as *const libc::sockaddr_in).cast(),
                len
            ),
            0
        );
        assert_eq!(libc::listen(fd.as_raw_fd(), 0), 0);
        let mut got = len;
        assert_eq!(
            libc::getsockname(
                fd.as_raw_fd(),
                (&mut sa as *mut libc::sockaddr_in).cast(),
                &mut got
            ),
            0
        );
    }
    let addr =
        std::net::SocketAddr::from((std::net::Ipv4Addr::LOCALHOST, u16::from_be(sa.sin_port)));
    let filler = std::net::TcpStream::connect_timeout(&addr, Duration::from_secs(2))
        .expect("the first connection fits the queue");
    (fd, filler, addr)
}

#[test]
fn connect_timeouts_and_silent_peers_say_what_happened() {
    let (_listener, _filler, addr) = full_backlog_listener();
    let t0 = Instant::now();
    let out = at(&addr.to_string(), &["status"]);
    out.assert_one_line_error(3);
    assert!(
        out.stderr.contains("timed out after 3 s"),
        "{} (after {:?})",
        out.stderr,
        t0.elapsed()
    );

    // Accepts, never speaks.
    let silent = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let silent_addr = silent.local_addr().unwrap();
    let holder = std::thread::spawn(move || {
        let (mut s, _) = silent.accept().unwrap();
        s.set_read_timeout(Some(Duration::from_secs(15))).unwrap();
        let mut buf = [0u8; 64];
        let _ = s.read(&mut buf); // until the CLI gives up and closes
    });
    let out = at(&silent_addr.to_string(), &["status"]);
    out.assert_one_line_error(3);
    assert!(
        out.stderr.contains("connected, but no hello within 3 s"),
        "{}",
        out.stderr
    );
    holder.join().unwrap();
}

fn status(d: &Daemon) -> Value {
    d.connect().ok("status", json!({}))
}

#[test]
fn a_fault_during_a_track_is_a_fault_with_the_way_back() {
    use std::os::unix::fs::FileExt;
    let tree = fake_device_tree();
    let config = format!(
        "{TEST_CONFIG}[plant]\nbackend = \"device\"\n[plant.device]\nroot = {:?}\n{}",
        tree.path(),
        common::ABSOLUTE_DEVICE_AXES
    );
    let d = Daemon::start_with_config(&config, &[]);
    let addr = d.addr.to_string();
    assert_eq!(at(&addr, &["servo", "on"]).code, 0);
    let dir = tempfile::tempdir().unwrap();
    let mut child = spawn_logged(
        &addr,
        &[
            "track",
            "circle",
            "--radius-um",
            "2",
            "--freq-hz",
            "1",
            "--cycles",
            "500",
        ],
        dir.path(),
    );
    common::wait_until("the trajectory runs", || {
        if let Some(code) = child.try_wait().unwrap() {
            let err = std::fs::read_to_string(dir.path().join("err")).unwrap_or_default();
            panic!("track ended before the fault ({code}): {err}");
        }
        let st = status(&d);
        if st["activity"] == "tracking" {
            Ok(())
        } else {
            Err(st)
        }
    });
    // The next read of counter 1 fails to parse (rewritten in place, as sysfs would).
    std::fs::OpenOptions::new()
        .write(true)
        .open(
            tree.path()
                .join("sys/bus/counter/devices/counter0/count1/count"),
        )
        .unwrap()
        .write_all_at(b"xyz", 0)
        .unwrap();
    let deadline = Instant::now() + SHORT;
    let code = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st.code();
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("track did not end after the fault");
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    let err = std::fs::read_to_string(dir.path().join("err")).unwrap();
    assert_eq!(code, Some(1), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(
        err.starts_with("pas-cli: the stage faulted during the trajectory: encoder_read;"),
        "{err}"
    );
    assert!(!err.contains("refused"), "{err}");
    assert!(err.contains("run `pas-cli reset`"), "{err}");

    // Now a refusal: in CLI words, with the same way back.
    let out = at(&addr, &["move", "5", "5"]);
    out.assert_one_line_error(1);
    assert!(out.stderr.contains("refused (fault)"), "{}", out.stderr);
    assert!(out.stderr.contains("run `pas-cli reset`"), "{}", out.stderr);
    assert!(!out.stderr.contains("send reset"), "{}", out.stderr);

    // The daemon's log says what happened, for journald.
    let log = d.stderr();
    assert!(log.contains("fault latched at t = "), "{log}");
    assert!(log.contains("encoder_read"), "{log}");
    assert!(log.contains("control lease taken by 127.0.0.1:"), "{log}");
    assert!(
        log.contains("control lease released by 127.0.0.1:"),
        "{log}"
    );
}

#[test]
fn saves_into_a_broken_state_dir_fail_naming_the_file_and_change_nothing() {
    let d = Daemon::start(&[]);
    let addr = d.addr.to_string();
    let weights = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/crates/pas-core/tests/data/weights-v2-two.json"
    );
    let out = at(&addr, &["--json", "load", weights]);
    assert_eq!(out.code, 0, "{}", out.stderr);
    assert_eq!(out.json()["trained"], true, "{}", out.stdout);
    assert_eq!(at(&addr, &["param", "set", "x.pi.kp", "0.005"]).code, 0);
    // The state directory is a file now (a disk remounted, a path clobbered): nothing can be
    // written into it.
    let state = d.dir.path().join("state");
    let _ = std::fs::remove_dir_all(&state);
    std::fs::write(&state, b"not a directory").unwrap();
    for (args, what, file) in [
        (&["save"][..], "weights not saved", "weights.json"),
        (
            &["param", "save"][..],
            "parameters not saved",
            "params.json",
        ),
    ] {
        let out = at(&addr, args);
        out.assert_one_line_error(1);
        assert!(
            out.stderr.contains("refused (io)")
                && out.stderr.contains(what)
                && out.stderr.contains(&format!("state/{file}")),
            "{args:?}: {}",
            out.stderr
        );
    }
    // Nothing else changed: the weights and the parameter are in use, the stage serves.
    let st = status(&d);
    assert_eq!(st["trained"], true, "{st}");
    let out = at(&addr, &["param", "get", "x.pi.kp"]);
    assert!(out.stdout.starts_with("x.pi.kp = 0.005 "), "{}", out.stdout);
    // With the directory back, both saves work.
    std::fs::remove_file(&state).unwrap();
    assert_eq!(at(&addr, &["save"]).code, 0);
    assert_eq!(at(&addr, &["param", "save"]).code, 0);
    assert!(state.join("weights.json").exists() && state.join("params.json").exists());
}

#[test]
fn untrained_weights_are_not_saved_to_a_file() {
    let d = Daemon::start(&[]);
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("w.json");
    let out = at(&d.addr.to_string(), &["save", file.to_str().unwrap()]);
    out.assert_one_line_error(1);
    assert!(
        out.stderr.contains("refused (not_trained)"),
        "{}",
        out.stderr
    );
    assert!(out.stderr.contains("`pas-cli train`"), "{}", out.stderr);
    assert!(!file.exists(), "an untrained weights file was written");
    // The daemon-side save says the same.
    let out = at(&d.addr.to_string(), &["save"]);
    out.assert_one_line_error(1);
    assert!(
        out.stderr.contains("refused (not_trained)"),
        "{}",
        out.stderr
    );
    assert!(!out.stderr.contains("weights_put"), "{}", out.stderr);
}

#[test]
fn a_tolerance_below_one_count_is_refused_and_nothing_moves() {
    let d = Daemon::start(&[]);
    let addr = d.addr.to_string();
    assert_eq!(at(&addr, &["servo", "on"]).code, 0);
    let before = status(&d)["target_um"].clone();
    let out = at(
        &addr,
        &["move", "12", "12", "--wait", "--tolerance-um", "0.01"],
    );
    out.assert_one_line_error(1);
    assert!(
        out.stderr.contains("below one encoder count (0.061 µm)"),
        "{}",
        out.stderr
    );
    assert_eq!(status(&d)["target_um"], before, "the refused move moved");
    // One count is accepted.
    let out = at(
        &addr,
        &[
            "--json",
            "move",
            "12",
            "12",
            "--wait",
            "--tolerance-um",
            "0.061",
        ],
    );
    assert_eq!(out.code, 0, "{} {}", out.stdout, out.stderr);
}

#[test]
fn plot_into_a_missing_directory_is_one_clear_line() {
    let d = Daemon::start(&[]);
    let addr = d.addr.to_string();
    let out = at(&addr, &["--json", "record", "start", "--name", "p"]);
    assert_eq!(out.code, 0, "{}", out.stderr);
    common::wait_until("samples recorded", || {
        let st = status(&d);
        if st["recording"]["samples_written"].as_u64() > Some(100) {
            Ok(())
        } else {
            Err(st)
        }
    });
    let out = at(&addr, &["--json", "record", "stop"]);
    assert_eq!(out.code, 0, "{}", out.stderr);
    let rec = out.json()["path"].as_str().unwrap().to_string();
    let missing = d.dir.path().join("no/such/dir/x.png");
    let out = cli(
        None,
        &["plot", &rec, "-o", missing.to_str().unwrap()],
        SHORT,
    );
    out.assert_one_line_error(1);
    assert!(
        out.stderr
            .contains(&format!("cannot write {}", missing.display())),
        "{}",
        out.stderr
    );
    assert!(
        out.stderr.contains("No such file or directory"),
        "{}",
        out.stderr
    );
    assert!(!out.stderr.contains("Os {"), "{}", out.stderr);
}

#[test]
fn plain_status_shows_activity_lease_and_real_time_settings() {
    let d = Daemon::start(&[]);
    let addr = d.addr.to_string();
    let out = at(&addr, &["status"]);
    assert_eq!(out.code, 0, "{}", out.stderr);
    assert!(
        out.stdout.contains("activity idle  lease free"),
        "{}",
        out.stdout
    );
    assert!(out.stdout.contains("\nrt "), "{}", out.stdout);
    assert!(out.stdout.contains("mlockall no"), "{}", out.stdout);
    // Another connection takes the lease and keeps it.
    let mut holder = d.connect();
    holder.ok("servo", json!({"on": true}));
    let out = at(&addr, &["status"]);
    assert!(out.stdout.contains("lease 127.0.0.1:"), "{}", out.stdout);
    let j = at(&addr, &["--json", "status"]).json();
    assert!(
        j["lease_holder"]
            .as_str()
            .unwrap()
            .starts_with("127.0.0.1:"),
        "{j}"
    );
}
