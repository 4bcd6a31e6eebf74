//! End-to-end tests of connections that cannot squat and authentication with a brake, with
//! the real `pas-daemon` binary on loopback.
//!
//! - `unauthenticated_connections_are_closed` — with a token, a connection silent past
//!   `server.auth_timeout_s` gets a `closing` event and is closed.
//! - `wrong_tokens_are_slowed_logged_and_close_the_connection` — three wrong tokens close the
//!   connection; each wrong answer to the address waits twice as long as the one before (at
//!   least 50 + 100 + 200 ms, then 400 ms on a new connection); every failure is on stderr.
//! - `nothing_but_auth_is_answered_before_auth` — an unknown command, a malformed line and a
//!   `status` before `auth` all get the same bare `unauthorized` (no command list, no id).
//! - `a_token_file_others_can_read_is_refused` — mode 0644: exit 2 naming `chmod 600`.
//! - `idle_connections_are_closed_but_subscribers_are_not` — a silent connection and a
//!   slowloris (bytes without a newline) are closed after `server.idle_timeout_s`; a
//!   subscribed observer stays.
//! - `a_connection_whose_training_runs_is_not_idle` — a `train` whose client only reads
//!   progress events keeps the connection open; once it is over the connection is closed a
//!   whole idle timeout after its `train_done`.
//! - `a_closed_connection_frees_its_slot_at_once` — with `max_clients = 1`, 200 connections
//!   one after the other (each closed before the next opens) all get the hello.
//! - `auth_without_a_token_configured_is_answered_and_never_counted` — no token: `auth` is
//!   answered `{"auth_required": false}` whatever its token, more often than
//!   `max_auth_failures`, nothing is logged and the connection is served.
//! - `a_wrong_token_after_the_right_one_changes_nothing` — once authenticated a connection
//!   stays so: later `auth`s are answered `{}` whatever their token, without a delay, a log
//!   line or a close.
//! - `empty_and_non_string_tokens_are_failures` — an empty token is a wrong token (its id,
//!   "wrong token", logged); a number or `null` as token is not an `auth` line (the bare
//!   answer); three of them close the connection.

mod common;

use common::{Daemon, Raw, TEST_CONFIG};
use serde_json::{json, Value};
use std::io::Write;
use std::os::unix::fs::PermissionsExt;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// A token file readable by its owner only.
fn token_file(dir: &tempfile::TempDir, token: &str) -> PathBuf {
    let p = dir.path().join("token");
    std::fs::write(&p, format!("{token}\n")).unwrap();
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
    p
}

/// Reads lines until the daemon closes the connection; the lines, or `None` if it was still
/// open after `timeout`.
fn lines_until_closed(c: &mut Raw, timeout: Duration) -> Option<Vec<Value>> {
    let deadline = Instant::now() + timeout;
    let mut lines = Vec::new();
    loop {
        let left = deadline.checked_duration_since(Instant::now())?;
        match c.try_read_json(left) {
            Some(v) => lines.push(v),
            None if Instant::now() < deadline => return Some(lines),
            None => return None,
        }
    }
}

fn closing_reason(lines: &[Value]) -> String {
    lines
        .iter()
        .find(|l| l["event"] == "closing")
        .and_then(|l| l["reason"].as_str())
        .unwrap_or_default()
        .to_string()
}

#[test]
fn unauthenticated_connections_are_closed() {
    let dir = tempfile::tempdir().unwrap();
    let token = token_file(&dir, "correct-horse");
    let config = format!("{TEST_CONFIG}[server]\nauth_timeout_s = 0.5\n");
    let d = Daemon::start_with_config(&config, &["--token-file", token.to_str().unwrap()]);
    let mut silent = d.connect();
    let lines = lines_until_closed(&mut silent, Duration::from_secs(10))
        .expect("an unauthenticated connection is closed");
    assert!(
        closing_reason(&lines).contains("not authenticated"),
        "{lines:?}"
    );
    // One that authenticates in time stays (past the auth timeout).
    let mut ok = d.connect();
    ok.ok("auth", json!({"token": "correct-horse"}));
    assert!(lines_until_closed(&mut ok, Duration::from_millis(1500)).is_none());
    assert!(
        ok.ok("status", json!({}))["loop"]["ticks"]
            .as_u64()
            .unwrap()
            > 0
    );
}

#[test]
fn wrong_tokens_are_slowed_logged_and_close_the_connection() {
    let dir = tempfile::tempdir().unwrap();
    let token = token_file(&dir, "correct-horse");
    let d = Daemon::start(&["--token-file", token.to_str().unwrap()]);
    let mut c = d.connect();
    let start = Instant::now();
    for i in 0..3 {
        c.send(&json!({"id": i, "cmd": "auth", "token": format!("guess-{i}")}));
    }
    let lines = lines_until_closed(&mut c, Duration::from_secs(10))
        .expect("closed after three wrong tokens");
    let took = start.elapsed();
    let refusals: Vec<&Value> = lines.iter().filter(|l| l["ok"] == false).collect();
    assert_eq!(refusals.len(), 3, "{lines:?}");
    assert!(refusals
        .iter()
        .all(|r| r["error"]["code"] == "unauthorized"));
    assert!(closing_reason(&lines).contains("failed"), "{lines:?}");
    assert!(
        took >= Duration::from_millis(350),
        "three wrong answers in {took:?}"
    );
    // The address is remembered: the next wrong token waits longer still.
    let mut again = d.connect();
    let start = Instant::now();
    again.err("auth", json!({"token": "guess-4"}), "unauthorized");
    assert!(
        start.elapsed() >= Duration::from_millis(400),
        "{:?}",
        start.elapsed()
    );
    // ... and the right one still works.
    again.ok("auth", json!({"token": "correct-horse"}));
    let log = d.stderr();
    assert_eq!(
        log.matches("wrong token from 127.0.0.1").count(),
        4,
        "{log}"
    );
}

#[test]
fn nothing_but_auth_is_answered_before_auth() {
    let dir = tempfile::tempdir().unwrap();
    let token = token_file(&dir, "correct-horse");
    let config = format!("{TEST_CONFIG}[server]\nmax_auth_failures = 10\n");
    let d = Daemon::start_with_config(&config, &["--token-file", token.to_str().unwrap()]);
    let mut c = d.connect();
    let mut answers = Vec::new();
    for line in [
        &br#"{"id":1,"cmd":"nonsense"}"#[..],
        br#"{"id":2,"cmd":"status"}"#,
        br#"{"id":3,"cmd":"move","x_um":5}"#,
        b"not json at all",
        br#"{"id":4,"cmd":"auth"}"#,
    ] {
        c.send_raw(line);
        c.send_raw(b"\n");
        answers.push(c.read_json());
    }
    for a in &answers {
        assert_eq!(a["ok"], false, "{a}");
        assert_eq!(a["id"], Value::Null, "{a}");
        assert_eq!(a["error"]["code"], "unauthorized", "{a}");
        assert_eq!(a["error"], answers[0]["error"], "all refusals alike");
        assert!(!a.to_string().contains("status"), "{a}");
    }
    c.ok("auth", json!({"token": "correct-horse"}));
    c.err("nonsense", json!({}), "unknown_command");
}

#[test]
fn a_token_file_others_can_read_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let token = token_file(&dir, "correct-horse");
    std::fs::set_permissions(&token, std::fs::Permissions::from_mode(0o644)).unwrap();
    let log = dir.path().join("stderr.log");
    let mut child = std::process::Command::new(common::daemon_path())
        .args(["--listen", "127.0.0.1:0", "--token-file"])
        .arg(&token)
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .expect("run pas-daemon");
    let deadline = Instant::now() + common::WAIT;
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break Some(st);
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    let err = std::fs::read_to_string(&log).unwrap_or_default();
    let status = status.unwrap_or_else(|| panic!("the daemon started: {err}"));
    assert_eq!(status.code(), Some(2), "{err}");
    assert!(err.contains("chmod 600"), "{err}");
}

#[test]
fn idle_connections_are_closed_but_subscribers_are_not() {
    let config = format!("{TEST_CONFIG}[server]\nidle_timeout_s = 0.5\n");
    let d = Daemon::start_with_config(&config, &[]);
    let mut observer = d.connect();
    observer.ok("subscribe", json!({"rate_hz": 20.0}));
    let mut silent = d.connect();
    let mut slow = d.connect();
    let start = Instant::now();
    // A slowloris: bytes, never a whole line.
    let mut closed_slow = false;
    while start.elapsed() < Duration::from_secs(10) {
        // Read first, then write: a byte written after the daemon closed its end draws a
        // reset, which discards the `closing` line still unread in our receive buffer.
        if let Some(lines) = lines_until_closed(&mut slow, Duration::from_millis(100)) {
            // Empty only when our last byte raced the close and the reset took the line.
            if !lines.is_empty() {
                assert!(closing_reason(&lines).contains("idle"), "{lines:?}");
            }
            closed_slow = true;
            break;
        }
        if slow.stream.write_all(b" ").is_err() {
            closed_slow = true;
            break;
        }
    }
    assert!(closed_slow, "the slowloris connection is still open");
    let lines = lines_until_closed(&mut silent, Duration::from_secs(10)).expect("silent closed");
    assert!(closing_reason(&lines).contains("idle"), "{lines:?}");
    // The subscriber has kept receiving status events all along and is still served.
    let mut events = 0;
    while let Some(v) = observer.next_event(Duration::from_millis(200)) {
        assert_ne!(v["event"], "closing", "{v}");
        events += 1;
        if events >= 5 {
            break;
        }
    }
    assert!(events >= 5);
    assert!(
        observer.ok("status", json!({}))["clients"]
            .as_u64()
            .unwrap()
            >= 1
    );
}

#[test]
fn a_closed_connection_frees_its_slot_at_once() {
    let d = Daemon::start(&["--max-clients", "1"]);
    let mut refused = 0;
    for _ in 0..200 {
        let mut c = Raw::connect(d.addr);
        let first = c.read_json();
        if first.get("protocol").is_none() {
            assert_eq!(first["error"]["code"], "busy", "{first}");
            refused += 1;
        }
    }
    assert_eq!(
        refused, 0,
        "{refused} of 200 connections refused with one slot free"
    );
}

/// A `train` is answered at once and runs for its budget while its client only reads
/// progress events: that connection is in use, not idle (a 300 s `pas-cli train` on the
/// default daemon was cut off at 300 s by the idle timeout).
#[test]
fn a_connection_whose_training_runs_is_not_idle() {
    let config = format!("{TEST_CONFIG}[server]\nidle_timeout_s = 0.5\n");
    let d = Daemon::start_with_config(&config, &[]);
    let mut c = d.connect();
    c.ok("servo", json!({"on": true}));
    c.ok("train", json!({"budget_s": 3.0}));
    let deadline = Instant::now() + common::WAIT;
    let mut done = false;
    while !done && Instant::now() < deadline {
        if let Some(v) = c.next_event(Duration::from_millis(200)) {
            assert_ne!(v["event"], "closing", "closed during training: {v}");
            done = v["event"] == "train_done";
        }
    }
    assert!(done, "no train_done within {:?}", common::WAIT);
    let ended = Instant::now();
    // Once the activity is over the connection is idle again and is closed, after a whole
    // idle timeout counted from the activity's end: not at the first idle check after it, which
    // could come at once and close the connection before its `train_done` was written.
    let lines = lines_until_closed(&mut c, Duration::from_secs(10)).expect("closed when idle");
    let idle_for = ended.elapsed();
    assert!(closing_reason(&lines).contains("idle"), "{lines:?}");
    assert!(
        idle_for >= Duration::from_millis(400),
        "closed {idle_for:?} after train_done, with idle_timeout_s = 0.5"
    );
}

#[test]
fn auth_without_a_token_configured_is_answered_and_never_counted() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    assert_eq!(c.hello["auth_required"], false);
    // More than `max_auth_failures` (3): none is a failure.
    for token in ["", "anything", "correct-horse", "x", "y"] {
        let r = c.ok("auth", json!({ "token": token }));
        assert_eq!(r, json!({"auth_required": false}), "token {token:?}");
    }
    assert!(c.ok("status", json!({}))["loop"]["ticks"].as_u64().unwrap() > 0);
    c.ok("servo", json!({"on": true}));
    assert!(!d.stderr().contains("wrong token"), "{}", d.stderr());
}

#[test]
fn a_wrong_token_after_the_right_one_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let token = token_file(&dir, "correct-horse");
    let d = Daemon::start(&["--token-file", token.to_str().unwrap()]);
    let mut c = d.connect();
    c.ok("auth", json!({"token": "correct-horse"}));
    // Four wrong tokens (more than `max_auth_failures`) on the authenticated connection.
    for i in 0..4 {
        let r = c.ok("auth", json!({ "token": format!("guess-{i}") }));
        assert_eq!(r, json!({}), "{r}");
    }
    c.ok("auth", json!({"token": ""}));
    // Still authenticated and open: commands are served, the lease can be taken.
    assert_eq!(c.ok("servo", json!({"on": true}))["servo"], true);
    assert!(c.ok("status", json!({}))["loop"]["ticks"].as_u64().unwrap() > 0);
    assert!(!d.stderr().contains("wrong token"), "{}", d.stderr());
    // Nothing was counted against the address either: a new connection's wrong token is the
    // address's first failure.
    let mut other = d.connect();
    other.err("auth", json!({"token": "guess-5"}), "unauthorized");
    let log = d.stderr();
    assert!(
        log.contains("(failure 1 on this connection, 1 from this address"),
        "{log}"
    );
}

#[test]
fn empty_and_non_string_tokens_are_failures() {
    let dir = tempfile::tempdir().unwrap();
    let token = token_file(&dir, "correct-horse");
    let d = Daemon::start(&["--token-file", token.to_str().unwrap()]);
    let mut c = d.connect();
    // An empty token is a wrong token: answered with its id, logged.
    c.send(&json!({"id": 5, "cmd": "auth", "token": ""}));
    let r = c.read_json();
    assert_eq!(r["id"], 5, "{r}");
    assert_eq!(r["error"]["code"], "unauthorized", "{r}");
    assert_eq!(r["error"]["message"], "wrong token", "{r}");
    assert_eq!(d.stderr().matches("wrong token from").count(), 1);
    // A token that is not a string is no `auth` line: the bare answer, not logged as a
    // wrong token.
    for (id, tok) in [(6, json!(5)), (7, Value::Null)] {
        c.send(&json!({"id": id, "cmd": "auth", "token": tok}));
        let r = c.read_json();
        assert_eq!(r["ok"], false, "{r}");
        assert_eq!(r["id"], Value::Null, "{r}");
        assert_eq!(r["error"]["code"], "unauthorized", "{r}");
        assert!(
            r["error"]["message"]
                .as_str()
                .unwrap()
                .starts_with("authenticate first"),
            "{r}"
        );
    }
    // Each counted as a failure: the third closed the connection.
    let lines = lines_until_closed(&mut c, Duration::from_secs(10)).expect("closed");
    assert!(
        closing_reason(&lines).contains("3 failed authentications"),
        "{lines:?}"
    );
    assert_eq!(d.stderr().matches("wrong token from").count(), 1);
    // The right token still works on a new connection.
    let mut ok = d.connect();
    ok.ok("auth", json!({"token": "correct-horse"}));
}
