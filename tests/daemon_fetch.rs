//! End-to-end tests of recordings over the protocol (`record_list`, `record_fetch`,
//! `record_delete`, `pas-cli record …`) with the real `pas-daemon` binary.
//!
//! The daemon's record directory is a scratch directory the tests never read while they
//! fetch: everything a test knows of a recording comes over the protocol, and the daemon's
//! own file is read only afterwards, to compare it byte for byte with what arrived.
//!
//! - `a_fetched_recording_is_the_daemons_file_byte_for_byte` — a recording made during a
//!   move is listed with its size, fetched whole (the client's chunk loop), in small chunks
//!   at arbitrary offsets and with `pas-cli record fetch -o`, all three identical to the
//!   daemon's file; it plots; `record delete` removes it and later fetches or deletes are
//!   `not_found`.
//! - `the_recording_being_written_cannot_be_fetched_or_deleted` — listed as `recording`,
//!   `busy` for fetch and delete until `record_stop`; delete needs the lease, fetch and list
//!   do not; names that are paths are refused.
//! - `a_fetch_stalled_then_killed_leaves_nothing_under_the_name_and_the_daemon_serves_on` —
//!   `pas-cli record fetch` whose temporary is a FIFO the test stops reading: the fetch
//!   stalls mid-file with its connection open; meanwhile another client fetches the whole
//!   file and moves the stage; SIGKILL leaves nothing under the output name; a later fetch
//!   replaces a leftover temporary and brings the whole file.
//! - `a_fetch_into_a_full_disk_fails_naming_the_file_and_leaves_nothing` — `pas-cli record
//!   fetch` with its file size limited (`RLIMIT_FSIZE`, a full disk for that process): exit
//!   1 with one line naming the temporary and "File too large" (not a connection error),
//!   nothing left in the directory; with room the same fetch works.
//! - `record_stop_fetch_brings_plain_and_compressed_recordings` — `pas-cli record stop
//!   --fetch` on a daemon writing zstd chunks (the default) and on one configured plain:
//!   both fetched files are the daemon's, their chunks compressed as configured, and `pas-cli
//!   plot` reads both with the same samples.

mod common;

use common::cli::{cli, cli_limited, spawn_logged};
use common::Daemon;
use pas_protocol::client::{Client, ClientOptions};
use pas_protocol::recordings::RecordFetchParams;
use pas_protocol::{MoveParams, RecordStartParams};
use serde_json::json;
use std::time::Duration;

const CLI_TIMEOUT: Duration = Duration::from_secs(60);

fn client(d: &Daemon) -> Client {
    Client::connect(d.addr, &ClientOptions::default()).expect("connect")
}

/// Records `ticks` samples (at least) during a move; returns the recording's file name.
fn record(c: &mut Client, name: &str, ticks: u64) -> String {
    c.servo(true).unwrap();
    let started = c
        .record_start(&RecordStartParams {
            name: name.into(),
            decimation: None,
        })
        .unwrap();
    c.move_to(&MoveParams::to([Some(8.0), Some(6.0)])).unwrap();
    common::wait_until("samples recorded", || {
        let n = c.status().unwrap().recording.samples_written;
        if n >= ticks {
            Ok(())
        } else {
            Err(n)
        }
    });
    let stopped = c.record_stop().unwrap();
    assert_eq!(stopped.path, started.path);
    std::path::Path::new(&stopped.path)
        .file_name()
        .unwrap()
        .to_str()
        .unwrap()
        .to_string()
}

/// The compression of each chunk of an MCAP file.
fn chunk_compressions(bytes: &[u8]) -> Vec<String> {
    mcap::read::LinearReader::new(bytes)
        .unwrap()
        .filter_map(|r| match r.unwrap() {
            mcap::records::Record::Chunk { header, .. } => Some(header.compression),
            _ => None,
        })
        .collect()
}

#[test]
fn a_fetched_recording_is_the_daemons_file_byte_for_byte() {
    let d = Daemon::start(&[]);
    let mut c = client(&d);
    let name = record(&mut c, "fetch-me", 5000);
    assert_eq!(name, "fetch-me.mcap");

    let list = c.record_list().unwrap();
    assert_eq!(list.recordings.len(), 1, "{list:?}");
    let info = &list.recordings[0];
    assert_eq!(info.name, name);
    assert!(!info.recording);
    // Several chunks: the fetch below is a loop, not one answer.
    assert!(info.size_bytes > 3 * 32 * 1024, "{info:?}");

    // Whole, through the client's chunk loop (by the name without `.mcap`, as started).
    let mut whole = Vec::new();
    let n = c.record_fetch_to("fetch-me", &mut whole).unwrap();
    assert_eq!(n, info.size_bytes);
    assert_eq!(whole.len() as u64, info.size_bytes);

    // In small chunks at offsets that are not multiples of anything.
    let mut pieces = Vec::new();
    let mut offset = 0u64;
    for k in 0.. {
        assert!(k < 100_000, "the chunks never reached the end");
        let chunk = c
            .record_fetch(&RecordFetchParams {
                name: name.clone(),
                offset,
                max_bytes: Some(7777),
            })
            .unwrap();
        assert_eq!(chunk.offset, offset);
        assert_eq!(chunk.size_bytes, info.size_bytes);
        let data = chunk.data().unwrap();
        assert!(data.len() <= 7777);
        offset += data.len() as u64;
        pieces.extend_from_slice(&data);
        if chunk.eof {
            break;
        }
        assert!(!data.is_empty(), "a chunk before the end is empty");
    }
    assert_eq!(pieces, whole);
    // Past the end: empty, at the end.
    let past = c
        .record_fetch(&RecordFetchParams {
            name: name.clone(),
            offset: info.size_bytes + 10,
            max_bytes: None,
        })
        .unwrap();
    assert!(past.eof && past.data().unwrap().is_empty(), "{past:?}");

    // With the CLI.
    let out_dir = tempfile::tempdir().unwrap();
    let out = out_dir.path().join("local.mcap");
    let addr = d.addr.to_string();
    let r = cli(
        Some(&addr),
        &[
            "--json",
            "record",
            "fetch",
            "fetch-me",
            "-o",
            out.to_str().unwrap(),
        ],
        CLI_TIMEOUT,
    );
    assert_eq!(r.code, 0, "{} {}", r.stdout, r.stderr);
    assert_eq!(r.json()["size_bytes"], info.size_bytes);
    let via_cli = std::fs::read(&out).unwrap();
    // An existing output is not overwritten without --force.
    let again = cli(
        Some(&addr),
        &["record", "fetch", "fetch-me", "-o", out.to_str().unwrap()],
        CLI_TIMEOUT,
    );
    again.assert_one_line_error(2);
    assert!(again.stderr.contains("--force"), "{}", again.stderr);

    // Only now the daemon's own file.
    let on_daemon = std::fs::read(d.dir.path().join("rec").join(&name)).unwrap();
    assert_eq!(
        whole, on_daemon,
        "the fetched bytes differ from the daemon's file"
    );
    assert_eq!(
        via_cli, on_daemon,
        "pas-cli's file differs from the daemon's"
    );
    let rows = pas_cli::plot::samples_from_bytes(&whole).unwrap();
    assert!(rows.len() >= 5000, "{} samples", rows.len());

    // Delete, with the CLI (the lease: this test's connection, which holds it, closes first);
    // then it is gone.
    drop(c);
    let del = cli(
        Some(&addr),
        &["--json", "record", "delete", "fetch-me"],
        CLI_TIMEOUT,
    );
    assert_eq!(del.code, 0, "{} {}", del.stdout, del.stderr);
    assert_eq!(del.json()["name"], name.as_str());
    assert!(!d.dir.path().join("rec").join(&name).exists());
    assert!(client(&d).record_list().unwrap().recordings.is_empty());
    let mut raw = d.connect();
    raw.err("record_fetch", json!({"name": name}), "not_found");
    raw.err("record_delete", json!({"name": name}), "not_found");
    let missing = cli(
        Some(&addr),
        &[
            "record",
            "fetch",
            "fetch-me",
            "-o",
            out_dir.path().join("x").to_str().unwrap(),
        ],
        CLI_TIMEOUT,
    );
    missing.assert_one_line_error(1);
    assert!(
        !out_dir.path().join("x").exists(),
        "a failed fetch left a file"
    );
    assert!(
        !out_dir.path().join(".x.part").exists(),
        "a failed fetch left its part file"
    );
}

#[test]
fn the_recording_being_written_cannot_be_fetched_or_deleted() {
    let d = Daemon::start(&[]);
    let mut holder = d.connect();
    let mut observer = d.connect();
    observer.ok("record_list", json!({}));
    assert_eq!(
        observer.ok("record_list", json!({}))["recordings"],
        json!([])
    );
    holder.ok("record_start", json!({"name": "open"}));
    let list = observer.ok("record_list", json!({}));
    assert_eq!(list["recordings"][0]["name"], "open.mcap", "{list}");
    assert_eq!(list["recordings"][0]["recording"], true, "{list}");
    let m = observer.err("record_fetch", json!({"name": "open"}), "busy");
    assert!(m.contains("record_stop"), "{m}");
    holder.err("record_delete", json!({"name": "open.mcap"}), "busy");
    // Deleting needs the lease; fetching and listing do not.
    holder.ok("record_stop", json!({}));
    observer.err("record_delete", json!({"name": "open"}), "busy");
    let chunk = observer.ok("record_fetch", json!({"name": "open", "max_bytes": 16}));
    assert_eq!(chunk["offset"], 0);
    assert_eq!(chunk["data_b64"].as_str().unwrap().len(), 24, "{chunk}");
    // Names, never paths; strict parameters.
    for bad in ["../open.mcap", "/etc/passwd", ".open.mcap", "a/b"] {
        observer.err("record_fetch", json!({"name": bad}), "bad_request");
        holder.err("record_delete", json!({"name": bad}), "bad_request");
    }
    observer.err(
        "record_fetch",
        json!({"name": "open", "max_bytes": 1_000_000}),
        "bad_request",
    );
    observer.err(
        "record_fetch",
        json!({"name": "open", "length": 3}),
        "bad_request",
    );
    let del = holder.ok("record_delete", json!({"name": "open"}));
    assert_eq!(del["name"], "open.mcap");
}

#[test]
fn record_stop_fetch_brings_plain_and_compressed_recordings() {
    let plain_config = format!(
        "{}\n[recorder]\ncompression = \"none\"\n",
        common::TEST_CONFIG
    );
    let mut rows = Vec::new();
    for (config, expect) in [
        (common::TEST_CONFIG.to_string(), "zstd"),
        (plain_config, ""),
    ] {
        let d = Daemon::start_with_config(&config, &[]);
        let addr = d.addr.to_string();
        let out_dir = tempfile::tempdir().unwrap();
        let out = out_dir.path().join("r.mcap");
        let r = cli(Some(&addr), &["servo", "on"], CLI_TIMEOUT);
        assert_eq!(r.code, 0, "{}", r.stderr);
        let r = cli(
            Some(&addr),
            &["record", "start", "--name", "r"],
            CLI_TIMEOUT,
        );
        assert_eq!(r.code, 0, "{}", r.stderr);
        let r = cli(Some(&addr), &["move", "9", "6", "--wait"], CLI_TIMEOUT);
        assert_eq!(r.code, 0, "{} {}", r.stdout, r.stderr);
        let r = cli(
            Some(&addr),
            &[
                "--json",
                "record",
                "stop",
                "--fetch",
                "-o",
                out.to_str().unwrap(),
            ],
            CLI_TIMEOUT,
        );
        assert_eq!(r.code, 0, "{} {}", r.stdout, r.stderr);
        let v = r.json();
        let samples = v["stopped"]["samples_written"].as_u64().unwrap();
        let fetched = std::fs::read(&out).unwrap();
        assert_eq!(v["fetched"]["size_bytes"], fetched.len() as u64);
        let on_daemon = std::fs::read(d.dir.path().join("rec").join("r.mcap")).unwrap();
        assert_eq!(fetched, on_daemon);
        let chunks = chunk_compressions(&fetched);
        assert!(
            !chunks.is_empty() && chunks.iter().all(|c| c == expect),
            "{chunks:?}"
        );
        let png = out_dir.path().join("r.png");
        let p = cli(
            None,
            &["plot", out.to_str().unwrap(), "-o", png.to_str().unwrap()],
            CLI_TIMEOUT,
        );
        assert_eq!(
            p.code, 0,
            "plot of a {expect:?} file: {} {}",
            p.stdout, p.stderr
        );
        assert!(std::fs::metadata(&png).unwrap().len() > 0);
        let read = pas_cli::plot::samples_from_bytes(&fetched).unwrap();
        assert_eq!(read.len() as u64, samples, "{expect:?}");
        rows.push(read.len());
    }
    assert!(rows.iter().all(|&n| n > 0), "{rows:?}");
}

/// The daemon's copy of recording `file`.
fn on_daemon(d: &Daemon, file: &str) -> Vec<u8> {
    std::fs::read(d.dir.path().join("rec").join(file)).unwrap()
}

#[test]
fn a_fetch_stalled_then_killed_leaves_nothing_under_the_name_and_the_daemon_serves_on() {
    use std::io::Read;
    use std::os::unix::fs::OpenOptionsExt;
    let d = Daemon::start(&[]);
    let addr = d.addr.to_string();
    let mut c = client(&d);
    let name = record(&mut c, "big", 20_000);
    let size = std::fs::metadata(d.dir.path().join("rec").join(&name))
        .unwrap()
        .len();
    // More than the test reads, plus what the pipe holds (64 KiB), plus a chunk (32 KiB).
    const READ: usize = 64 * 1024;
    assert!(size > (READ + 3 * 64 * 1024) as u64, "{size} bytes");

    // The fetch's temporary is a FIFO the test reads: once the test stops reading, the
    // fetch stalls mid-file with its connection open, like a client frozen or on a stuck
    // disk, until it is killed.
    let out_dir = tempfile::tempdir().unwrap();
    let out = out_dir.path().join("big.mcap");
    let part = out_dir.path().join(".big.mcap.part");
    let c_part = std::ffi::CString::new(part.to_str().unwrap()).unwrap();
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c_part.as_ptr(), 0o600) }, 0);
    let mut fifo = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(&part)
        .unwrap();
    let logs = tempfile::tempdir().unwrap();
    let mut child = spawn_logged(
        &addr,
        &["record", "fetch", "big", "-o", out.to_str().unwrap()],
        logs.path(),
    );
    let mut got = Vec::new();
    let mut buf = vec![0u8; 8192];
    common::wait_until("the first chunks of the fetch", || {
        match fifo.read(&mut buf) {
            Ok(n) => got.extend_from_slice(&buf[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
            Err(e) => panic!("{e}"),
        }
        if got.len() >= READ {
            Ok(())
        } else {
            Err(got.len())
        }
    });
    let daemons = on_daemon(&d, &name);
    assert_eq!(got[..], daemons[..got.len()], "what arrived so far");
    // Stalled, not finished: the pipe is full and the rest has not come.
    assert!(child.try_wait().unwrap().is_none(), "the fetch stalls");

    // Meanwhile another client fetches the whole file and the stage answers.
    let mut whole = Vec::new();
    c.record_fetch_to("big", &mut whole).unwrap();
    assert_eq!(whole, daemons, "a stalled client holds nobody up");
    c.move_to(&MoveParams::to([Some(5.0), Some(5.0)])).unwrap();

    child.kill().unwrap();
    child.wait().unwrap();
    assert!(
        !out.exists(),
        "a killed fetch leaves nothing under the real name"
    );
    c.status().unwrap();

    // A killed fetch leaves its temporary (a regular file in real life): the next fetch
    // replaces it and brings the whole file.
    drop(fifo);
    std::fs::remove_file(&part).unwrap();
    std::fs::write(&part, b"the half of an earlier fetch").unwrap();
    let r = cli(
        Some(&addr),
        &["record", "fetch", "big", "-o", out.to_str().unwrap()],
        CLI_TIMEOUT,
    );
    assert_eq!(r.code, 0, "{} {}", r.stdout, r.stderr);
    assert_eq!(std::fs::read(&out).unwrap(), daemons);
    assert!(!part.exists(), "no temporary left");
}

#[test]
fn a_fetch_into_a_full_disk_fails_naming_the_file_and_leaves_nothing() {
    let d = Daemon::start(&[]);
    let addr = d.addr.to_string();
    let mut c = client(&d);
    let name = record(&mut c, "r", 5000);
    let daemons = on_daemon(&d, &name);
    let limit = 40_000u64;
    assert!(daemons.len() as u64 > 2 * limit, "{} bytes", daemons.len());
    let out_dir = tempfile::tempdir().unwrap();
    let out = out_dir.path().join("r.mcap");
    let args = ["record", "fetch", "r", "-o", out.to_str().unwrap()];

    // This host's disk fills after `limit` bytes.
    let r = cli_limited(Some(&addr), &args, CLI_TIMEOUT, Some(limit));
    r.assert_one_line_error(1);
    assert!(
        r.stderr.contains(".r.mcap.part") && r.stderr.contains("File too large"),
        "names the file and the cause: {}",
        r.stderr
    );
    assert!(
        !r.stderr.contains("connection"),
        "not the connection's fault: {}",
        r.stderr
    );
    let left: Vec<_> = std::fs::read_dir(out_dir.path()).unwrap().collect();
    assert!(left.is_empty(), "nothing left: {left:?}");

    // The daemon is unaffected: with room, the same fetch brings the whole file.
    c.status().unwrap();
    let r = cli(Some(&addr), &args, CLI_TIMEOUT);
    assert_eq!(r.code, 0, "{} {}", r.stdout, r.stderr);
    assert_eq!(std::fs::read(&out).unwrap(), daemons);
}
