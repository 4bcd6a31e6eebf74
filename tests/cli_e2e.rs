//! End-to-end tests of `pas-cli` against the real `pas-daemon` binary (simulated stage) on
//! loopback ports.
//!
//! - `usage_errors_exit_2` — exit 2, nothing on stdout, no daemon needed: what the CLI
//!   checks (non-finite positions, duty outside [0, 1], a negative time) in one line on
//!   stderr; what the argument parser refuses (an unknown or misspelt command, a missing
//!   argument, an invalid value) in its whole message, naming what is wrong.
//! - `no_daemon_exits_3` — nobody listening: exit 3, one line.
//! - `session_status_move_record_plot` — `status --json` fields, `move --wait`, an
//!   out-of-range move (exit 1, one line), a wait that times out (exit 1), a recording made during a move, `plot` of it to
//!   PNG, and the recording read with the Python `mcap` package (provisioned by
//!   `tests/common/python.rs`), every message checked against its channel's JSON Schema.
//! - `token_file_authenticates` — a daemon with a token: no token or a wrong one exit 3, the
//!   right one works.
//! - `python_example_client_moves_the_stage` — `examples/python/pas_client.py` (standard
//!   library only) connects, moves with wait, and reports the settled position.
//! - `train_save_restart_track` — `train` on the live loop with SSE falling, `save w.json`,
//!   a daemon restarted with `--weights w.json` reports trained, and circle tracking in
//!   `pi-nn` beats `pi-lffc` (the NN adds to the LFFC) and `pi` by a margin.
//! - `calibrate_measures_the_simulators_boundary_pairs` — `calibrate` (JSON and human):
//!   applied, the simulated stage's documented boundary pairs to 0.01, small servo error.
//! - `watch_prints_counted_updates_and_stops_on_ctrl_c` — `watch --count 5` prints five JSON
//!   statuses with advancing loop time; without `--count` SIGINT ends it with exit 0.
//!
//! The daemon is started with the shared helpers of `tests/common` (free loopback port,
//! scratch directory, a config tolerant of a loaded test machine). The `pas-cli` binary is
//! found next to this test's own executable (`target/<profile>/`) and built once if needed,
//! because depending on the crate as a library does not build its binary.

mod common;

use common::cli::cli;
use common::Daemon;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Path of the `pas-cli` binary (next to this test's executable), built once if needed.
fn cli_path() -> &'static PathBuf {
    common::cli_bin_path()
}

/// A loopback address nobody listens on, reserved for as long as the returned socket lives:
/// the port is bound (without `SO_REUSEADDR`) but never listened on, so a connect is refused
/// and no parallel test can take the port meanwhile (a port bound, released and reused could
/// be).
fn refused_addr() -> (tokio::net::TcpSocket, std::net::SocketAddr) {
    let sock = tokio::net::TcpSocket::new_v4().expect("a TCP socket");
    sock.bind("127.0.0.1:0".parse().unwrap())
        .expect("bind 127.0.0.1:0");
    let addr = sock.local_addr().unwrap();
    (sock, addr)
}

const SHORT: Duration = Duration::from_secs(20);

#[test]
fn usage_errors_exit_2() {
    // What the CLI itself checks: one line.
    for args in [
        &["move", "NaN", "5"][..],
        &["move", "--axis", "x", "1", "2"],
        &["drive", "1.5", "0.5"],
        &["track", "circle", "--radius-um", "-1", "--freq-hz", "2"],
        &["train", "--seconds", "-5"],
    ] {
        let out = cli(Some("127.0.0.1:9"), args, SHORT);
        out.assert_one_line_error(2);
        assert!(out.stdout.is_empty(), "{args:?}: {}", out.stdout);
    }
    // What the argument parser refuses: its whole message, which names what is wrong (the
    // missing argument, the valid values, the command meant) and points to `--help`.
    for (args, names) in [
        (&["frobnicate"][..], "frobnicate"),
        (&["moev", "1", "2"], "'move'"),
        (&["move", "abc", "5"], "abc"),
        (&["mode", "pid"], "pi-lffc"),
        (&["servo"], "<STATE>"),
        (&["plot", "rec.mcap"], "--out"),
    ] {
        let out = cli(Some("127.0.0.1:9"), args, SHORT);
        assert_eq!(out.code, 2, "{args:?}: {}", out.stderr);
        assert!(out.stdout.is_empty(), "{args:?}: {}", out.stdout);
        assert!(
            out.stderr.starts_with("error: "),
            "{args:?}: {}",
            out.stderr
        );
        assert!(out.stderr.contains(names), "{args:?}: {}", out.stderr);
        assert!(out.stderr.contains("--help"), "{args:?}: {}", out.stderr);
    }
}

#[test]
fn no_daemon_exits_3() {
    let (_reserved, addr) = refused_addr();
    let out = cli(Some(&addr.to_string()), &["status"], SHORT);
    out.assert_one_line_error(3);
    assert!(out.stderr.contains("cannot connect"), "{}", out.stderr);
}

/// The Python check of a recording: every message of every channel decodes as JSON and
/// satisfies its channel's JSON Schema (type, required, properties, items, enum, min/max
/// items, anyOf/oneOf, local `$ref`s — what the recorder's schemas use).
const PY_CHECK_MCAP: &str = r##"
import json, sys
from mcap.reader import make_reader

TYPES = {"object": dict, "array": list, "string": str, "boolean": bool,
         "null": type(None), "integer": int, "number": (int, float)}

def resolve(root, s):
    while "$ref" in s:
        ref = s["$ref"]
        assert ref.startswith("#/"), ref
        node = root
        for part in ref[2:].split("/"):
            node = node[part]
        s = node
    return s

def check(root, s, v, where):
    s = resolve(root, s)
    if s is True or s == {}:
        return
    for key in ("anyOf", "oneOf"):
        if key in s:
            errs = []
            for alt in s[key]:
                try:
                    check(root, alt, v, where)
                    break
                except AssertionError as e:
                    errs.append(str(e))
            else:
                raise AssertionError(f"{where}: no {key} branch matches: {errs}")
    t = s.get("type")
    if t is not None:
        ts = t if isinstance(t, list) else [t]
        ok = any(isinstance(v, TYPES[x]) and not (x in ("integer", "number") and isinstance(v, bool))
                 for x in ts)
        assert ok, f"{where}: {v!r} is not {ts}"
    if "enum" in s:
        assert v in s["enum"], f"{where}: {v!r} not in {s['enum']}"
    if isinstance(v, dict):
        for r in s.get("required", []):
            assert r in v, f"{where}: missing {r}"
        props = s.get("properties", {})
        for k, sub in props.items():
            if k in v:
                check(root, sub, v[k], f"{where}.{k}")
        if s.get("additionalProperties") is False:
            extra = set(v) - set(props)
            assert not extra, f"{where}: unexpected {extra}"
    if isinstance(v, list):
        if "minItems" in s:
            assert len(v) >= s["minItems"], f"{where}: too few items"
        if "maxItems" in s:
            assert len(v) <= s["maxItems"], f"{where}: too many items"
        if isinstance(s.get("items"), dict):
            for i, x in enumerate(v):
                check(root, s["items"], x, f"{where}[{i}]")

counts = {}
with open(sys.argv[1], "rb") as f:
    for schema, channel, message in make_reader(f).iter_messages():
        assert channel.message_encoding == "json", channel.message_encoding
        assert schema is not None and schema.encoding == "jsonschema", channel.topic
        root = json.loads(schema.data)
        value = json.loads(message.data)
        check(root, root, value, channel.topic)
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
print(json.dumps(counts))
"##;

#[test]
fn session_status_move_record_plot() {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start(&[]);
    let addr_s = d.addr.to_string();
    let addr = Some(addr_s.as_str());

    // status --json: the interface's field names.
    let out = cli(addr, &["--json", "status"], SHORT);
    assert_eq!(out.code, 0, "{}", out.stderr);
    let s = out.json();
    for key in ["position_um", "reference_um", "duty"] {
        assert_eq!(s[key].as_array().map(Vec::len), Some(2), "{key}: {s}");
    }
    assert!(s["mode"].is_string() && s["servo"].is_boolean(), "{s}");
    assert!(s["fault"].is_null() || s["fault"].is_string(), "{s}");
    let l = &s["loop"];
    assert_eq!(l["rate_hz"], 10_000.0, "{s}");
    assert!(l["ticks"].as_u64().is_some() && l["missed_deadlines"].as_u64().is_some());
    for p in ["p50", "p99", "p999", "max"] {
        assert!(l["lateness_us"][p].as_f64().is_some(), "{p}: {s}");
    }
    // Human status: short.
    let out = cli(addr, &["status"], SHORT);
    assert_eq!(out.code, 0);
    assert!(out.stdout.lines().count() <= 6, "{}", out.stdout);

    // No implicit servo: with the servo off a move is refused, saying how to switch it on,
    // and the CLI does not switch it on by itself.
    let out = cli(addr, &["move", "8", "8"], SHORT);
    out.assert_one_line_error(1);
    assert!(out.stderr.contains("pas-cli servo on"), "{}", out.stderr);
    let out = cli(addr, &["--json", "status"], SHORT);
    assert_eq!(out.json()["servo"], false, "the move switched the servo on");

    // Out of range: refused by the daemon, one line, exit 1, nothing moved.
    let out = cli(addr, &["servo", "on"], SHORT);
    assert_eq!(out.code, 0, "{}", out.stderr);
    let out = cli(addr, &["move", "40", "5"], SHORT);
    out.assert_one_line_error(1);
    assert!(out.stderr.contains("out_of_range"), "{}", out.stderr);

    // Record a move, then plot it.
    let out = cli(addr, &["--json", "record", "start", "--name", "e2e"], SHORT);
    assert_eq!(out.code, 0, "{}", out.stderr);
    let out = cli(
        addr,
        &["--json", "move", "10", "6", "--wait", "--timeout-s", "5"],
        SHORT,
    );
    assert_eq!(out.code, 0, "{} {}", out.stdout, out.stderr);
    let m = out.json();
    assert_eq!(m["settled"], true, "{m}");
    // The jerk-limited profile of this move takes about 1 s of loop time, and the loop runs
    // no faster than real time (a lower bound on wall time holds on a loaded machine).
    assert!(m["elapsed_s"].as_f64().unwrap() >= 0.5, "{m}");
    // The daemon's settle time, in loop time, beside the wall-clock elapsed time.
    let settle_s = m["settle_s"].as_f64().expect("settle_s");
    assert!(settle_s > 0.0 && settle_s < 5.0, "{m}");
    let pos = m["position_um"].as_array().unwrap();
    assert!((pos[0].as_f64().unwrap() - 10.0).abs() < 0.2, "{m}");
    assert!((pos[1].as_f64().unwrap() - 6.0).abs() < 0.2, "{m}");
    // A wait that cannot be met: the result is still printed, the exit code says failure.
    let out = cli(
        addr,
        &[
            "--json",
            "move",
            "11",
            "6",
            "--wait",
            "--tolerance-um",
            "0.07",
            "--timeout-s",
            "0.05",
        ],
        SHORT,
    );
    out.assert_one_line_error(1);
    // With --json the failure is one object on stdout: the error and the result so far.
    let j = out.json();
    assert_eq!(j["ok"], false, "{j}");
    assert_eq!(j["error"]["code"], "not_settled", "{j}");
    assert_eq!(j["result"]["settled"], false, "{j}");

    let out = cli(addr, &["--json", "record", "stop"], SHORT);
    assert_eq!(out.code, 0, "{}", out.stderr);
    let rec = PathBuf::from(out.json()["path"].as_str().unwrap());
    let written = out.json()["samples_written"].as_u64().unwrap();
    // A waiting move that settled (about 1 s of loop time at 10 kHz) was recorded.
    assert!(written > 5_000, "{}", out.stdout);
    assert!(
        rec.starts_with(d.dir.path().join("rec")),
        "{}",
        rec.display()
    );

    let png = dir.path().join("e2e.png");
    let out = cli(
        None,
        &["plot", rec.to_str().unwrap(), "-o", png.to_str().unwrap()],
        SHORT,
    );
    assert_eq!(out.code, 0, "{}", out.stderr);
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    assert!(bytes.len() > 10_000);

    // A standard reader opens it and every message matches its schema.
    let Some(python) = common::python::mcap_python("the recording's Python schema check") else {
        return;
    };
    let py = python
        .command()
        .arg("-c")
        .arg(PY_CHECK_MCAP)
        .arg(&rec)
        .output()
        .expect("python3");
    assert!(
        py.status.success(),
        "python mcap check failed: {}",
        String::from_utf8_lossy(&py.stderr)
    );
    let counts: serde_json::Value = serde_json::from_slice(&py.stdout).unwrap();
    assert_eq!(counts["/pas/sample"], written, "{counts}");
}

#[test]
fn token_file_authenticates() {
    let dir = tempfile::tempdir().unwrap();
    let token = dir.path().join("token");
    std::fs::write(&token, "s3cret-token\n").unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&token, std::fs::Permissions::from_mode(0o600)).unwrap();
    let wrong = dir.path().join("wrong");
    std::fs::write(&wrong, "nope\n").unwrap();
    let d = Daemon::start(&["--token-file", token.to_str().unwrap()]);
    let addr_s = d.addr.to_string();
    let addr = Some(addr_s.as_str());
    cli(addr, &["status"], SHORT).assert_one_line_error(3);
    cli(
        addr,
        &["--token-file", wrong.to_str().unwrap(), "status"],
        SHORT,
    )
    .assert_one_line_error(3);
    let out = cli(
        addr,
        &["--json", "--token-file", token.to_str().unwrap(), "status"],
        SHORT,
    );
    assert_eq!(out.code, 0, "{}", out.stderr);
    assert!(out.json()["loop"].is_object());
}

#[test]
fn python_example_client_moves_the_stage() {
    let d = Daemon::start(&[]);
    let out = Command::new("python3")
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/examples/python/pas_client.py"
        ))
        .args(["--addr", &d.addr.to_string(), "--x-um", "7", "--y-um", "11"])
        .stdin(Stdio::null())
        .output()
        .expect("python3");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout} {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let result: serde_json::Value = stdout
        .lines()
        .find_map(|l| serde_json::from_str(l).ok())
        .expect("the move result as a JSON line");
    assert_eq!(result["settled"], true, "{result}");
    let p = common::xy(&result["position_um"]);
    assert!(
        (p[0] - 7.0).abs() < 0.2 && (p[1] - 11.0).abs() < 0.2,
        "{result}"
    );
}

/// The SSE values (x, y) of the progress lines `train` writes on stderr.
fn sse_reports(stderr: &str) -> Vec<(f64, f64)> {
    stderr
        .split(['\n', '\r'])
        .filter_map(|l| {
            let rest = &l[l.find("SSE x ")? + 6..];
            let mut it = rest.split_whitespace();
            let x: f64 = it.next()?.parse().ok()?;
            let _unit = it.next()?;
            let _y = it.next()?;
            let y: f64 = it.next()?.parse().ok()?;
            Some((x, y))
        })
        .collect()
}

#[test]
fn train_save_restart_track() {
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("w.json");
    {
        let d = Daemon::start(&[]);
        let addr_s = d.addr.to_string();
        let addr = Some(addr_s.as_str());
        assert_eq!(cli(addr, &["servo", "on"], SHORT).code, 0);
        // 12 s of loop time (about 340 measurements per second); the time limit only guards
        // against a hang: the loop skips the ticks a loaded machine makes it miss, so loop
        // time may run well behind wall time.
        let out = cli(
            addr,
            &["--json", "train", "--seconds", "12"],
            Duration::from_secs(300),
        );
        assert_eq!(out.code, 0, "{}", out.stderr);
        let t = out.json();
        assert_eq!(t["sse"].as_array().map(Vec::len), Some(2), "{t}");
        assert_eq!(t["reason"], "budget", "{t}");
        let measurements = t["measurements"].as_u64().unwrap();
        assert!(measurements >= 12 * 200, "{t}");
        let reports = sse_reports(&out.stderr);
        assert!(reports.len() >= 4, "progress reports: {}", out.stderr);
        let sum = |r: &[(f64, f64)]| r.iter().map(|(x, y)| x + y).sum::<f64>() / r.len() as f64;
        let early = sum(&reports[..2]);
        let late = sum(&reports[reports.len() - 2..]);
        assert!(late < early, "SSE did not fall: {reports:?}");

        let out = cli(addr, &["save", weights.to_str().unwrap()], SHORT);
        assert_eq!(out.code, 0, "{}", out.stderr);
        let doc: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&weights).unwrap()).unwrap();
        assert_eq!(doc["trained"], true, "{doc}");
        drop(d);
    }

    let d = Daemon::start(&["--weights", weights.to_str().unwrap()]);
    let addr_s = d.addr.to_string();
    let addr = Some(addr_s.as_str());
    let s = cli(addr, &["--json", "status"], SHORT).json();
    assert_eq!(s["trained"], true, "{s}");

    let mut errors = Vec::new();
    for mode in ["pi", "pi-lffc", "pi-nn"] {
        let out = cli(addr, &["mode", mode], SHORT);
        assert_eq!(out.code, 0, "mode {mode}: {}", out.stderr);
        assert_eq!(cli(addr, &["servo", "on"], SHORT).code, 0);
        let out = cli(
            addr,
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
            Duration::from_secs(60),
        );
        assert_eq!(out.code, 0, "track in {mode}: {}", out.stderr);
        let r = out.json();
        errors.push((
            common::xy(&r["max_error_um"]),
            common::xy(&r["rms_error_um"]),
        ));
    }
    // The trained NN adds to what the LFFC alone does (after 12 s about 2.0 / 1.9 µm max and
    // 0.8 / 0.7 µm RMS for pi-nn; 2.4 / 2.5 and 1.2 / 1.2 for pi-lffc; 4.1 and 2.3 for pi):
    // an NN that learnt nothing leaves pi-nn at pi-lffc's error.
    let [(pi_max, _), (lffc_max, lffc_rms), (nn_max, nn_rms)] = errors[..] else {
        unreachable!()
    };
    for axis in 0..2 {
        assert!(
            lffc_max[axis] < pi_max[axis] && nn_max[axis] < 0.75 * pi_max[axis],
            "max errors: pi {pi_max:?}, pi-lffc {lffc_max:?}, pi-nn {nn_max:?}"
        );
        assert!(
            nn_rms[axis] < 0.8 * lffc_rms[axis],
            "RMS errors: pi-lffc {lffc_rms:?}, pi-nn {nn_rms:?}"
        );
    }
}

#[test]
fn calibrate_measures_the_simulators_boundary_pairs() {
    let d = Daemon::start(&[]);
    let addr_s = d.addr.to_string();
    let addr = Some(addr_s.as_str());
    assert_eq!(cli(addr, &["servo", "on"], SHORT).code, 0);
    let out = cli(addr, &["--json", "calibrate"], Duration::from_secs(120));
    assert_eq!(out.code, 0, "{}", out.stderr);
    let r = out.json();
    assert_eq!(r["applied"], true, "{r}");
    // The default simulated stage's pairs (documented in pas_core::lffc::DEFAULT_AXES):
    // X 0.317 / 0.792, Y 0.326 / 0.798 at 2 / 16 µm; a measurement, so not exactly those.
    let want = [(0.317, 0.792), (0.326, 0.798)];
    for (axis, (lo, hi)) in want.into_iter().enumerate() {
        let p = &r["lffc"][axis];
        assert_eq!(
            (p["b_min_um"].as_f64(), p["b_max_um"].as_f64()),
            (Some(2.0), Some(16.0))
        );
        let (dv_min, dv_max) = (p["dv_min"].as_f64().unwrap(), p["dv_max"].as_f64().unwrap());
        assert!(
            (dv_min - lo).abs() < 0.01 && (dv_max - hi).abs() < 0.01,
            "axis {axis}: {r}"
        );
        assert!(
            dv_min != lo || dv_max != hi,
            "axis {axis}: the defaults, not a measurement"
        );
        assert!(r["max_error_um"][axis].as_f64().unwrap() < 0.5, "{r}");
    }
    // Human output names both axes.
    let out = cli(addr, &["calibrate"], Duration::from_secs(120));
    assert_eq!(out.code, 0, "{}", out.stderr);
    assert!(
        out.stdout.contains("x: duty") && out.stdout.contains("y: duty"),
        "{}",
        out.stdout
    );
}

#[test]
fn watch_prints_counted_updates_and_stops_on_ctrl_c() {
    let d = Daemon::start(&[]);
    let addr_s = d.addr.to_string();
    let out = cli(
        Some(&addr_s),
        &["--json", "watch", "--rate-hz", "50", "--count", "5"],
        SHORT,
    );
    assert_eq!(out.code, 0, "{}", out.stderr);
    let t: Vec<f64> = out
        .stdout
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect("a JSON status per line");
            assert_eq!(v["position_um"].as_array().map(Vec::len), Some(2), "{v}");
            v["t_s"].as_f64().expect("t_s")
        })
        .collect();
    assert_eq!(t.len(), 5, "{}", out.stdout);
    assert!(
        t.windows(2).all(|w| w[1] > w[0]),
        "loop time must advance: {t:?}"
    );

    // Without --count: runs until SIGINT, then exits 0.
    let dir = tempfile::tempdir().unwrap();
    let so = dir.path().join("out");
    let mut child = Command::new(cli_path())
        .args(["--addr", &addr_s, "--json", "watch", "--rate-hz", "50"])
        .env_remove("PAS_ADDR")
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&so).unwrap())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawning pas-cli");
    let deadline = Instant::now() + SHORT;
    while std::fs::read_to_string(&so)
        .unwrap_or_default()
        .lines()
        .count()
        < 2
    {
        assert!(Instant::now() < deadline, "watch printed nothing");
        std::thread::sleep(Duration::from_millis(10));
    }
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("watch did not stop on SIGINT");
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    assert_eq!(status.code(), Some(0), "{status:?}");
}
