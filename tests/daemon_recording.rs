//! End-to-end tests of recording and shutdown with the real `pas-daemon` binary.
//!
//! - `sigterm_finishes_recording_and_exits_0` — a recording open during a move, SIGTERM:
//!   exit 0, the file has a summary (finished), samples evenly spaced at the loop period on
//!   `/pas/sample`, accepted commands on `/pas/event`; read with the `mcap` crate and with the
//!   Python `mcap` package (provisioned by `tests/common/python.rs`).
//! - `record_stop_returns_path_and_counts` — `record_stop` returns the full path inside the
//!   record directory and the number of samples; an existing name is not overwritten.
//! - `sigkill_leaves_a_file_readable_to_the_last_flush` — the periodic flush works, and the
//!   killed file is complete: the Rust reader and the Python package's default reader read
//!   every sample flushed before the kill.
//! - `a_recording_ended_by_a_write_error_is_announced` — a daemon whose files may not grow
//!   past 6 MB (a disk that fills): the recording ends by itself, the lease holder and a
//!   subscribed observer both get `recording_ended` with the path, the samples written and
//!   the error, `status` says the same, the file reads to its last flush, and a new recording
//!   can start.

mod common;

use common::Daemon;
use serde_json::{json, Value};
use std::path::Path;
use std::time::Duration;

/// Reads every message with the mcap crate: (samples, events, sample times in s).
fn read_mcap(path: &Path, tolerate_truncation: bool) -> (usize, Vec<Value>, Vec<f64>) {
    let bytes = std::fs::read(path).expect("recording exists");
    let mut times = Vec::new();
    let mut events = Vec::new();
    let mut samples = 0;
    for m in mcap::MessageStream::new(&bytes).expect("MCAP magic") {
        let m = match m {
            Ok(m) => m,
            Err(e) if tolerate_truncation => {
                eprintln!("stream ends: {e}");
                break;
            }
            Err(e) => panic!("bad MCAP: {e}"),
        };
        assert_eq!(m.channel.message_encoding, "json");
        let schema = m.channel.schema.as_ref().expect("schema");
        assert_eq!(schema.encoding, "jsonschema");
        let v: Value = serde_json::from_slice(&m.data).expect("JSON message");
        match m.channel.topic.as_str() {
            "/pas/sample" => {
                samples += 1;
                for k in [
                    "reference_um",
                    "position_um",
                    "duty",
                    "lffc",
                    "nn",
                    "p",
                    "i",
                ] {
                    assert_eq!(v[k].as_array().map(Vec::len), Some(2), "{k} in {v}");
                }
                assert!(v["mode"].is_string());
                times.push(v["t_s"].as_f64().unwrap());
                assert_eq!(m.log_time, (v["t_s"].as_f64().unwrap() * 1e9) as u64);
            }
            "/pas/event" => events.push(v),
            t => panic!("unexpected topic {t}"),
        }
    }
    (samples, events, times)
}

/// Waits (bounded) until `status` reports at least `n` samples written to the open
/// recording; returns the count seen.
fn samples_written_at_least(c: &mut common::Raw, n: u64) -> u64 {
    common::wait_until(&format!("{n} samples written"), || {
        let w = c.ok("status", json!({}))["recording"]["samples_written"]
            .as_u64()
            .expect("recording.samples_written");
        if w >= n {
            Ok(w)
        } else {
            Err(w)
        }
    })
}

/// The Python reader reads `samples` samples and at least one event from `path`.
fn python_check(path: &Path, samples: usize) {
    let Some(python) = common::python::mcap_python("the Python mcap reader check") else {
        return;
    };
    let script = r#"
import json, sys
from mcap.reader import make_reader
with open(sys.argv[1], "rb") as f:
    r = make_reader(f)
    summary = r.get_summary()
    assert summary is not None, "no summary"
    counts = {}
    for schema, channel, message in r.iter_messages():
        assert schema.encoding == "jsonschema", schema.encoding
        json.loads(schema.data)
        json.loads(message.data)
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
    print(json.dumps(counts))
"#;
    let out = python
        .command()
        .args(["-c", script])
        .arg(path)
        .output()
        .expect("python3");
    assert!(
        out.status.success(),
        "python mcap reader failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let counts: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(counts["/pas/sample"], samples, "{counts}");
    assert!(counts["/pas/event"].as_u64().unwrap() >= 1, "{counts}");
}

#[test]
fn sigterm_finishes_recording_and_exits_0() {
    let mut d = Daemon::start(&[]);
    let mut c = d.connect();
    let path = c.ok("record_start", json!({"name": "shutdown-test"}))["path"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(
        Path::new(&path),
        d.dir.path().join("rec").join("shutdown-test.mcap")
    );
    c.ok("servo", json!({"on": true}));
    c.ok("move", json!({"x_um": 9.0, "y_um": 4.0}));
    // At least 2000 samples (0.2 s of loop time) written before the signal.
    let before = samples_written_at_least(&mut c, 2000);
    let status = d.stop_with(libc::SIGTERM);
    assert_eq!(status.code(), Some(0), "stderr:\n{}", d.stderr());
    // The connection got a shutdown event, then end of stream.
    let mut saw_shutdown = false;
    for _ in 0..1000 {
        match c.next_event(Duration::from_secs(5)) {
            Some(v) => saw_shutdown |= v["event"] == "shutdown",
            None => break,
        }
    }
    assert!(saw_shutdown);

    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .expect("readable summary")
        .expect("the recording was finished (has a summary)");
    assert!(summary.stats.is_some());
    let (samples, events, times) = read_mcap(Path::new(&path), false);
    assert!(
        samples as u64 >= before,
        "the finished file has {samples} samples, {before} were written before SIGTERM"
    );
    for w in times.windows(2) {
        assert!(
            ((w[1] - w[0]) - 1e-4).abs() < 1e-9,
            "uneven sample spacing {w:?}"
        );
    }
    let cmds: Vec<&str> = events
        .iter()
        .filter(|e| e["event"] == "command")
        .map(|e| e["cmd"].as_str().unwrap())
        .collect();
    assert!(
        cmds.contains(&"servo") && cmds.contains(&"move"),
        "{events:?}"
    );
    assert!(d.stderr().contains("SIGTERM"));
    python_check(Path::new(&path), samples);
}

#[test]
fn record_stop_returns_path_and_counts() {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    c.err("record_stop", json!({}), "bad_request");
    c.ok("record_start", json!({"name": "a.mcap", "decimation": 10}));
    c.err("record_start", json!({"name": "b"}), "busy");
    samples_written_at_least(&mut c, 100);
    let r = c.ok("record_stop", json!({}));
    let path = r["path"].as_str().unwrap();
    assert_eq!(Path::new(path), d.dir.path().join("rec").join("a.mcap"));
    let written = r["samples_written"].as_u64().unwrap();
    assert_eq!(r["dropped_samples"], 0, "{r}");
    assert!(written >= 100, "{r}");
    let (samples, _, times) = read_mcap(Path::new(path), false);
    assert_eq!(samples as u64, written);
    for w in times.windows(2) {
        assert!(((w[1] - w[0]) - 1e-3).abs() < 1e-9, "decimation 10: {w:?}");
    }
    // The same name again: refused, the file is kept.
    let msg = c.err("record_start", json!({"name": "a"}), "io");
    assert!(msg.contains("exists"), "{msg}");
    assert_eq!(read_mcap(Path::new(path), false).0, samples);
}

#[test]
fn sigkill_leaves_a_file_readable_to_the_last_flush() {
    let mut d = Daemon::start(&[]);
    let mut c = d.connect();
    // 10 samples per second of loop time: far too few to fill an MCAP chunk (768 KiB) in the
    // test's time, so they become readable only by the recorder's periodic flush (every
    // 0.5 s, wall clock).
    let path = c.ok(
        "record_start",
        json!({"name": "killed", "decimation": 1000}),
    )["path"]
        .as_str()
        .unwrap()
        .to_string();
    samples_written_at_least(&mut c, 10);
    let readable = common::wait_until("10 samples readable from the open recording", || {
        let n = read_mcap(Path::new(&path), true).0;
        if n >= 10 {
            Ok(n)
        } else {
            Err(n)
        }
    });
    let st = d.stop_with(libc::SIGKILL);
    assert!(st.code().is_none());
    // A complete file (each flush is written whole with a provisional end): read strictly.
    let (samples, _, _) = read_mcap(Path::new(&path), false);
    assert!(
        samples >= readable,
        "only {samples} samples readable after a kill, {readable} before it"
    );
    // The standard Python reader, used the default way, reads them all (it needs a footer
    // and raised on the unfinished chunk a killed writer used to leave).
    let Some(python) = common::python::mcap_python("the Python reader of a killed recording")
    else {
        return;
    };
    let out = python
        .command()
        .args([
            "-c",
            "import sys\nfrom mcap.reader import make_reader\n\
             with open(sys.argv[1], 'rb') as f:\n\
             \x20   print(sum(c.topic == '/pas/sample' for _, c, _ in make_reader(f).iter_messages()))",
        ])
        .arg(&path)
        .output()
        .expect("python3");
    assert!(
        out.status.success(),
        "the Python reader failed on the killed recording: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let py: usize = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
    assert_eq!(
        py, samples,
        "Python read {py} samples, the Rust reader {samples}"
    );
}

#[test]
fn a_recording_ended_by_a_write_error_is_announced() {
    let d = Daemon::start_with_file_size_limit(6 << 20);
    let mut holder = d.connect();
    let mut observer = d.connect();
    observer.ok("subscribe", json!({"rate_hz": 1.0}));
    let r = holder.ok("record_start", json!({"name": "big.mcap"}));
    let path = r["path"].as_str().expect("path").to_string();
    // Uncompressed samples flushed every 0.5 s: 6 MB holds one or two flushes.
    let ended = |c: &mut common::Raw, who: &str| -> Value {
        let deadline = std::time::Instant::now() + Duration::from_secs(60);
        loop {
            assert!(
                std::time::Instant::now() < deadline,
                "{who}: no recording_ended"
            );
            if let Some(e) = c.next_event(Duration::from_secs(1)) {
                if e["event"] == "recording_ended" {
                    return e;
                }
            }
        }
    };
    let to_holder = ended(&mut holder, "lease holder");
    let to_observer = ended(&mut observer, "observer");
    assert_eq!(to_holder, to_observer);
    assert_eq!(to_holder["path"], path.as_str(), "{to_holder}");
    let written = to_holder["samples_written"]
        .as_u64()
        .expect("samples_written");
    assert!(written > 0, "{to_holder}");
    let error = to_holder["error"].as_str().expect("error");
    assert!(error.to_lowercase().contains("too large"), "{error}");
    let st = holder.ok("status", json!({}));
    assert_eq!(st["recording"]["error"], error, "{st}");
    // The file holds what was flushed before the error.
    let (samples, _, _) = read_mcap(Path::new(&path), false);
    assert!(
        samples > 0 && samples as u64 <= written,
        "{samples} of {written}"
    );
    holder.ok("record_start", json!({"name": "next.mcap"}));
}
