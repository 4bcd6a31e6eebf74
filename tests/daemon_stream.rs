//! End-to-end tests of the live sample stream (`stream_start`, `samples`, `stream_stop`)
//! with the real `pas-daemon` binary.
//!
//! - `a_stream_sends_the_ticks_and_fields_asked_for` — decimation 10 and two fields: every
//!   sample's tick is a multiple of 10 at the loop time of that tick, batches follow each
//!   other without gaps, only the fields asked for come, and `stream_stop` counts what came.
//! - `a_reader_that_stops_reading_loses_batches_counted_and_nobody_waits` — a connection
//!   streams every tick at full rate and stops reading: the loop runs on (a second
//!   connection's `status` shows thousands of ticks more), another connection's stream at
//!   100 Hz loses nothing meanwhile, and when the stalled reader reads again every gap in
//!   its ticks is exactly the growth of its `dropped` count.
//! - `a_stream_runs_on_across_a_frozen_daemon` — the daemon frozen (SIGSTOP) for 200 ms
//!   mid-stream and thawed: the stream goes on past the freeze, batches never overlap, every
//!   gap is exactly the growth of `dropped`, each sample's time is its tick's, and the loop
//!   did not fault.

mod common;

use common::{Daemon, Raw};
use serde_json::{json, Value};
use std::time::{Duration, Instant};

/// Reads `samples` events until `enough` says stop (bounded by [`common::WAIT`]).
fn read_batches(raw: &mut Raw, mut enough: impl FnMut(&[Value]) -> bool) -> Vec<Value> {
    let deadline = Instant::now() + common::WAIT;
    let mut batches = Vec::new();
    while !enough(&batches) {
        assert!(Instant::now() < deadline, "{} batches only", batches.len());
        if let Some(v) = raw.next_event(Duration::from_millis(500)) {
            if v["event"] == "samples" {
                batches.push(v);
            }
        }
    }
    batches
}

fn ticks_of(b: &Value) -> (u64, u64, usize) {
    let first = b["first_tick"].as_u64().unwrap();
    let d = b["decimation"].as_u64().unwrap();
    (first, d, b["t_s"].as_array().unwrap().len())
}

/// Checks that consecutive batches account for every kept tick: a gap between two batches
/// is exactly the growth of `dropped`. Returns the samples in the batches.
fn check_accounting(batches: &[Value]) -> u64 {
    let mut samples = 0;
    let mut prev: Option<(u64, u64)> = None; // (next tick expected, dropped so far)
    for b in batches {
        let (first, d, n) = ticks_of(b);
        assert!(n > 0, "empty batch {b}");
        let dropped = b["dropped"].as_u64().unwrap();
        if let Some((next, was)) = prev {
            assert!(first >= next, "batches overlap: {first} < {next}");
            assert_eq!(
                dropped - was,
                (first - next) / d,
                "the gap before tick {first} (expected {next}) is not what `dropped` grew by"
            );
        }
        prev = Some((first + n as u64 * d, dropped));
        samples += n as u64;
    }
    samples
}

#[test]
fn a_stream_sends_the_ticks_and_fields_asked_for() {
    let d = Daemon::start(&[]);
    let mut raw = d.connect();
    let period_s = 1.0 / raw.hello["rate_hz"].as_f64().unwrap();
    let started = raw.ok(
        "stream_start",
        json!({"decimation": 10, "fields": ["position_um", "mode"]}),
    );
    assert_eq!(started["decimation"], 10);
    assert_eq!(started["fields"], json!(["position_um", "mode"]));
    assert!((started["rate_hz"].as_f64().unwrap() * 10.0 * period_s - 1.0).abs() < 1e-9);
    let batches = read_batches(&mut raw, |b| {
        b.iter()
            .map(|b| b["t_s"].as_array().unwrap().len())
            .sum::<usize>()
            >= 500
    });
    for b in &batches {
        let (first, d, n) = ticks_of(b);
        assert_eq!(d, 10);
        assert_eq!(first % 10, 0, "{b}");
        for (j, t) in b["t_s"].as_array().unwrap().iter().enumerate() {
            let tick = first + j as u64 * d;
            assert!(
                (t.as_f64().unwrap() - tick as f64 * period_s).abs() < 1e-6,
                "{b}"
            );
        }
        assert_eq!(b["position_um"].as_array().unwrap().len(), n);
        assert_eq!(b["mode"].as_array().unwrap().len(), n);
        assert_eq!(b["mode"][0], "pi-lffc", "{b}");
        assert!(
            b.get("duty").is_none() && b.get("reference_um").is_none(),
            "{b}"
        );
        assert_eq!(
            b["dropped"], 0,
            "an idle daemon and a reader that keeps up lose nothing"
        );
    }
    let read = check_accounting(&batches);
    let stopped = raw.ok("stream_stop", json!({}));
    assert!(stopped["delivered"].as_u64().unwrap() >= read, "{stopped}");
    assert_eq!(stopped["dropped"], 0);
    // No stream: zeros; strict parameters.
    assert_eq!(
        raw.ok("stream_stop", json!({})),
        json!({"delivered": 0, "dropped": 0})
    );
    raw.err("stream_start", json!({"decimation": 0}), "bad_request");
    raw.err("stream_start", json!({"fields": ["speed"]}), "bad_request");
    raw.err("stream_start", json!({"fields": []}), "bad_request");
}

#[test]
fn a_reader_that_stops_reading_loses_batches_counted_and_nobody_waits() {
    let d = Daemon::start(&[]);
    let mut status = d.connect();
    status.ok("servo", json!({"on": true}));
    let mut fast = d.connect();
    fast.ok(
        "stream_start",
        json!({"decimation": 100, "fields": ["position_um"]}),
    );
    // The stalled reader: every tick, every field, and then it reads nothing.
    let mut slow = d.connect();
    slow.ok("stream_start", json!({}));
    let ticks = |s: &mut Raw| s.ok("status", json!({}))["loop"]["ticks"].as_u64().unwrap();
    let t0 = ticks(&mut status);
    // The loop runs on while the reader stalls (at full rate, 30 000 ticks fill any socket
    // buffer and the connection's queue many times over); the other stream keeps reading.
    let mut fast_batches = Vec::new();
    common::wait_until("30 000 ticks with a stalled stream reader", || {
        while let Some(v) = fast.next_event(Duration::from_millis(1)) {
            if v["event"] == "samples" {
                fast_batches.push(v);
            }
        }
        let t = ticks(&mut status);
        if t >= t0 + 30_000 {
            Ok(())
        } else {
            Err(t - t0)
        }
    });
    let fast_read = check_accounting(&fast_batches);
    assert!(fast_read > 100, "{fast_read} samples on the 100 Hz stream");
    let last = fast_batches.last().unwrap();
    assert_eq!(
        last["dropped"], 0,
        "a stalled reader made another connection's stream lose samples"
    );
    // The stalled reader reads again: what its socket and queue held, then newer batches
    // after a gap that `dropped` accounts for.
    let batches = read_batches(&mut slow, |b| {
        b.last().is_some_and(|l| l["dropped"].as_u64().unwrap() > 0) && b.len() > 1
    });
    check_accounting(&batches);
    let dropped = batches.last().unwrap()["dropped"].as_u64().unwrap();
    let stopped = slow.ok("stream_stop", json!({}));
    assert!(stopped["dropped"].as_u64().unwrap() >= dropped, "{stopped}");
    assert!(stopped["delivered"].as_u64().unwrap() > 0, "{stopped}");
    // Every field comes by default.
    for f in [
        "reference_um",
        "position_um",
        "duty",
        "lffc",
        "nn",
        "p",
        "i",
        "turning_um",
        "mode",
        "servo",
        "training",
        "fault",
    ] {
        assert!(batches[0].get(f).is_some(), "no {f} in {}", batches[0]);
    }
    fast.ok("stream_stop", json!({}));
}

#[test]
fn a_stream_runs_on_across_a_frozen_daemon() {
    let d = Daemon::start(&[]);
    let mut raw = d.connect();
    let mut observer = d.connect();
    let period_s = 1.0 / raw.hello["rate_hz"].as_f64().unwrap();
    raw.ok(
        "stream_start",
        json!({"decimation": 10, "fields": ["position_um"]}),
    );
    let count =
        |b: &[Value]| -> usize { b.iter().map(|b| b["t_s"].as_array().unwrap().len()).sum() };
    let mut batches = read_batches(&mut raw, |b| count(b) >= 100);
    let pid = d.pid() as i32;
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_millis(200));
    // SAFETY: as above.
    unsafe { libc::kill(pid, libc::SIGCONT) };
    let thawed = observer.ok("status", json!({}));
    let thawed_tick = thawed["loop"]["ticks"].as_u64().unwrap();
    let more = read_batches(&mut raw, |b| {
        b.last().is_some_and(|last| {
            let (first, d, n) = ticks_of(last);
            first + (n as u64) * d > thawed_tick + 1000
        })
    });
    batches.extend(more);
    check_accounting(&batches);
    for b in &batches {
        let (first, d, _) = ticks_of(b);
        for (j, t) in b["t_s"].as_array().unwrap().iter().enumerate() {
            let tick = first + j as u64 * d;
            assert!(
                (t.as_f64().unwrap() - tick as f64 * period_s).abs() < 1e-6,
                "{b}"
            );
        }
    }
    let st = observer.ok("status", json!({}));
    assert_eq!(st["fault"], Value::Null, "{st}");
    assert!(
        st["loop"]["stalls"].as_u64().unwrap() >= 1,
        "the freeze was seen: {st}"
    );
    raw.ok("stream_stop", json!({}));
}
