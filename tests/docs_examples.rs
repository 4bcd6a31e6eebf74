//! The examples of `README.md`, `docs/guide.md` and `docs/protocol.md`, run against a real
//! daemon so that the docs cannot drift from the program again.
//!
//! - `protocol_session_replays_as_documented` — protocol.md's example session: every `>`
//!   line is sent as it stands, every `<` line must match what the daemon answers (the same
//!   members, strings and error messages verbatim, a recording's path by its file name,
//!   numbers within 50 % or 0.2 of the real ones: "illustrative", not invented — an
//!   `elapsed_s` of 0.2 s for a move that takes 1 s fails). Its `json` blocks must be what
//!   the daemon sends: the hello as above, the status object with exactly the real members
//!   (recursively), each error message one the session really produced, each request one the
//!   protocol crate parses. Its `python` block runs with `python3` (standard library only).
//! - `guide_runs_as_written` — guide.md's `sh` blocks in order, line by line, as a user
//!   types them on the daemon the guide started; the few lines that cannot run in a test are
//!   in [`GUIDE_REWRITES`] (run changed) or [`PARSE_ONLY`] (checked by the CLI's own argument
//!   parser, not run), each with the reason; any other line the test does not know fails it.
//!   Its `text` blocks (`$ command`, the output, `echo $?` and the exit code) must print
//!   exactly what is shown.
//! - `no_example_writes_into_the_repository` — no command in the docs writes into `docs/`
//!   (the guide once told users to `experiment --out docs`, overwriting the committed
//!   results), and `pas-cli experiment`'s default output directory is not `docs`.
//! - `readme_journal_claims_hold` — the README's "journalctl shows the real-time settings
//!   obtained, faults, shutdown": the daemon's log (stderr, the journal under systemd) says
//!   each of them.
//! - `one_default_tolerance_everywhere` — the on-target tolerance a waiting move uses by
//!   default is stated once, as the daemon's settle window (two counts of the default
//!   stage's encoder): protocol.md and `pas-cli move --help` give that number, and the Python
//!   example leaves it to the daemon (pas-cli once defaulted to 0.1 against 0.122 there).
//! - `cli_save_file_refuses_untrained_weights` — `pas-cli save FILE` on an untrained daemon
//!   fails with `not_trained` like `pas-cli save`, and writes no file.

mod common;

use common::{Daemon, Raw, TEST_CONFIG, WAIT};
use serde_json::Value;
use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The repository's root (this package's manifest directory).
fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn read_doc(name: &str) -> String {
    std::fs::read_to_string(repo().join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// A fenced code block: its language, the line of its opening fence (1-based), its text.
struct Block {
    lang: String,
    line: usize,
    text: String,
}

fn blocks(md: &str) -> Vec<Block> {
    let mut out = Vec::new();
    let mut open: Option<Block> = None;
    for (i, line) in md.lines().enumerate() {
        let fence = line.trim_start().strip_prefix("```");
        match (fence, open.take()) {
            (Some(_), Some(b)) => out.push(b),
            (Some(lang), None) => {
                open = Some(Block {
                    lang: lang.trim().to_string(),
                    line: i + 1,
                    text: String::new(),
                })
            }
            (None, Some(mut b)) => {
                b.text.push_str(line);
                b.text.push('\n');
                open = Some(b);
            }
            (None, None) => {}
        }
    }
    assert!(open.is_none(), "an unclosed code fence");
    out
}

/// "Illustrative" numbers: within 50 % of the real value, or 0.2 of it (positions in µm).
fn close(doc: f64, real: f64) -> bool {
    (doc - real).abs() <= 0.2_f64.max(0.5 * real.abs())
}

/// Differences between a documented value and the real one (see the module docs); with
/// `partial` the documented object may name only some members (a line ending in `...}`).
fn compare(doc: &Value, real: &Value, at: &str, partial: bool, errs: &mut Vec<String>) {
    match (doc, real) {
        (Value::Object(d), Value::Object(r)) => {
            let dk: BTreeSet<_> = d.keys().collect();
            let rk: BTreeSet<_> = r.keys().collect();
            if !partial && dk != rk || partial && !dk.is_subset(&rk) {
                errs.push(format!("{at}: members {dk:?} documented, {rk:?} sent"));
            }
            for (k, v) in d {
                let Some(rv) = r.get(k) else { continue };
                if k == "path" {
                    let name = |v: &Value| {
                        v.as_str()
                            .map(|s| Path::new(s).file_name().map(|n| n.to_owned()))
                    };
                    if name(v) != name(rv) {
                        errs.push(format!("{at}.path: {v} documented, {rv} sent"));
                    }
                    continue;
                }
                compare(v, rv, &format!("{at}.{k}"), false, errs);
            }
        }
        (Value::Array(d), Value::Array(r)) if d.len() == r.len() => {
            for (i, (dv, rv)) in d.iter().zip(r).enumerate() {
                compare(dv, rv, &format!("{at}[{i}]"), false, errs);
            }
        }
        (Value::Number(d), Value::Number(r)) => {
            let (d, r) = (d.as_f64().unwrap(), r.as_f64().unwrap());
            if !close(d, r) {
                errs.push(format!("{at}: {d} documented, {r} sent"));
            }
        }
        (d, r) if d == r => {}
        (d, r) => errs.push(format!("{at}: {d} documented, {r} sent")),
    }
}

/// The same members recursively and the same JSON types (a documented `null` matches any
/// value of a nullable member; arrays by their first elements).
fn same_shape(doc: &Value, real: &Value, at: &str, errs: &mut Vec<String>) {
    match (doc, real) {
        (Value::Object(d), Value::Object(r)) => {
            let dk: BTreeSet<_> = d.keys().collect();
            let rk: BTreeSet<_> = r.keys().collect();
            if dk != rk {
                errs.push(format!("{at}: members {dk:?} documented, {rk:?} sent"));
            }
            for (k, v) in d {
                if let Some(rv) = r.get(k) {
                    same_shape(v, rv, &format!("{at}.{k}"), errs);
                }
            }
        }
        (Value::Array(d), Value::Array(r)) => {
            if let (Some(dv), Some(rv)) = (d.first(), r.first()) {
                same_shape(dv, rv, &format!("{at}[0]"), errs);
            }
        }
        (Value::Null, _) | (_, Value::Null) => {}
        (Value::Number(_), Value::Number(_))
        | (Value::String(_), Value::String(_))
        | (Value::Bool(_), Value::Bool(_)) => {}
        (d, r) => errs.push(format!("{at}: {d} documented, {r} sent")),
    }
}

/// Reads lines until a response, or until the event `name` when given; other events are
/// skipped. Bounded by `timeout`.
fn read_until(raw: &mut Raw, event: Option<&str>, timeout: Duration) -> Value {
    let deadline = Instant::now() + timeout;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let v = raw
            .try_read_json(left)
            .unwrap_or_else(|| panic!("nothing matching {event:?} within {timeout:?}"));
        match (event, v.get("event").and_then(Value::as_str)) {
            (Some(want), Some(got)) if want == got => return v,
            (None, None) => return v,
            (Some(want), None) => panic!("a response {v} while waiting for event {want}"),
            _ => {}
        }
    }
}

/// The state a short exchange of protocol.md is shown in: (its first `>` line, the requests
/// sent before it, each answered `ok`).
const EXCHANGE_SETUP: &[(&str, &[&str])] = &[(
    r#"> {"id":5,"cmd":"move","y_um":20.0,"relative":true}"#,
    &[
        r#"{"id":1,"cmd":"servo","on":true}"#,
        r#"{"id":2,"cmd":"move","y_um":5.5,"wait":true}"#,
    ],
)];

#[test]
fn protocol_session_replays_as_documented() {
    let doc = read_doc("docs/protocol.md");
    let all = blocks(&doc);
    let mut errs = Vec::new();
    // Every error message the daemon really sent, by code.
    let mut messages: HashMap<String, Vec<String>> = HashMap::new();
    let mut hello = Value::Null;
    let mut replayed = 0;
    // The example session (it opens with the hello) and the shorter exchanges beside a
    // command's description, each on a fresh daemon in the state its prose describes.
    let mut session_daemon = None;
    for b in all.iter().filter(|b| b.lang == "text") {
        let Some(first) = b.text.lines().next() else {
            continue;
        };
        if !(first.starts_with("< {") || first.starts_with("> ")) {
            continue;
        }
        let d = Daemon::start(&[]);
        let mut raw = Raw::connect(d.addr);
        if first.starts_with("> ") {
            // No hello shown: read it, then bring the stage where the prose says.
            raw.read_json();
            let setup = EXCHANGE_SETUP
                .iter()
                .find(|(f, _)| *f == first)
                .map_or(&[][..], |(_, s)| s);
            for line in setup {
                raw.send_raw(format!("{line}\n").as_bytes());
                let r = read_until(&mut raw, None, WAIT);
                assert_eq!(r["ok"], true, "setup {line} of {first}: {r}");
            }
        }
        let mut sent = String::from("(connect)");
        for line in b.text.lines() {
            if let Some(req) = line.strip_prefix("> ") {
                raw.send_raw(format!("{req}\n").as_bytes());
                sent = req.to_string();
            } else if let Some(want) = line.strip_prefix("< ") {
                let partial = want.ends_with(",...}");
                let want_json = if partial {
                    format!("{}}}", want.trim_end_matches(",...}"))
                } else {
                    want.to_string()
                };
                let want: Value = serde_json::from_str(&want_json)
                    .unwrap_or_else(|e| panic!("protocol.md line {want}: {e}"));
                let event = want.get("event").and_then(Value::as_str);
                let got = read_until(&mut raw, event, WAIT);
                if got.get("protocol").is_some() {
                    hello = got.clone();
                }
                if let Some(e) = got.get("error") {
                    messages
                        .entry(e["code"].as_str().unwrap_or_default().to_string())
                        .or_default()
                        .push(e["message"].as_str().unwrap_or_default().to_string());
                }
                let at = format!("block at line {}, answer to {sent}", b.line);
                compare(&want, &got, &at, partial, &mut errs);
            }
        }
        replayed += 1;
        if first.starts_with("< {") {
            session_daemon = Some((d, raw));
        }
    }
    assert!(
        replayed >= 2,
        "only {replayed} exchanges found in protocol.md"
    );
    let (d, raw) = session_daemon.expect("protocol.md has an example session with the hello");
    assert!(hello.is_object(), "the session shows the hello");
    let status = {
        let mut c = d.connect();
        c.ok("status", serde_json::json!({}))
    };

    // The `json` blocks.
    let mut checked = 0;
    for b in all.iter().filter(|b| b.lang == "json") {
        let text = b.text.replace("{...}", "{}");
        for v in serde_json::Deserializer::from_str(&text).into_iter::<Value>() {
            let v = v.unwrap_or_else(|e| panic!("protocol.md json block at line {}: {e}", b.line));
            let at = format!("protocol.md json block at line {}", b.line);
            checked += 1;
            if v.get("protocol").is_some() {
                compare(&v, &hello, &at, false, &mut errs);
            } else if v.get("loop").is_some() {
                same_shape(&v, &status, &format!("{at} (status)"), &mut errs);
            } else if let Some(cmd) = v.get("cmd") {
                let line = serde_json::to_vec(&v).unwrap();
                if let Err(e) = pas_protocol::Request::parse(&line) {
                    errs.push(format!("{at}: {cmd} does not parse: {:?}", e.response()));
                }
            } else if let Some(e) = v.get("error") {
                let (code, msg) = (e["code"].as_str().unwrap(), e["message"].as_str().unwrap());
                assert!(
                    pas_protocol::ErrorCode::from_wire(code).is_some(),
                    "{at}: {code}"
                );
                // An elided message ("...") only names its code.
                let real = messages.get(code).cloned().unwrap_or_default();
                if !msg.contains("...") && !real.iter().any(|m| m == msg) {
                    errs.push(format!(
                        "{at}: {code} message {msg:?}; the daemon sends {real:?}"
                    ));
                }
            } else {
                assert!(v.get("ok").is_some(), "{at}: what is {v}?");
            }
        }
    }
    assert!(checked >= 5, "only {checked} json values found");
    assert!(
        errs.is_empty(),
        "protocol.md and the daemon differ:\n{}",
        errs.join("\n")
    );

    // The `python` block, standard library only, on a daemon of its own (the session's
    // connection holds this one's lease).
    drop(raw);
    let d = Daemon::start(&[]);
    let py = all
        .iter()
        .find(|b| b.lang == "python")
        .expect("a python block");
    let code = py.text.replace("7700", &d.addr.port().to_string());
    match Command::new("python3")
        .arg("-c")
        .arg(&code)
        .stdin(Stdio::null())
        .output()
    {
        Ok(out) => {
            let stdout = String::from_utf8_lossy(&out.stdout);
            assert!(
                out.status.success(),
                "protocol.md's python: {}",
                String::from_utf8_lossy(&out.stderr)
            );
            let lines: Vec<&str> = stdout.lines().collect();
            assert_eq!(lines.len(), 2, "{stdout}");
            assert!(lines.iter().all(|l| l.contains("'ok': True")), "{stdout}");
        }
        Err(e) => skip_or_fail(&format!("protocol.md's python block: no python3 ({e})")),
    }
}

/// Without the program a check needs: a visible skip, a failure under CI.
fn skip_or_fail(what: &str) {
    assert!(!common::python::under_ci(), "CI is set: {what}");
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "SKIPPED {what}");
}

/// Lines of the guide's `sh` blocks the test runs changed: (what the guide says, what runs,
/// why).
const GUIDE_REWRITES: &[(&str, &str, &str)] = &[
    (
        "train --seconds 60",
        "train --seconds 3",
        "a minute of training is too long for a test; three seconds train all the same",
    ),
    (
        "watch --rate-hz 5",
        "watch --rate-hz 5 --count 3",
        "watch runs until Ctrl-C",
    ),
    (
        "/tmp/pas/rec/",
        "{record_dir}/",
        "the test's daemon records into its own scratch directory",
    ),
];

/// `pas-cli` lines of the guide checked by the CLI's argument parser only: (what the line
/// starts with, why it does not run).
const PARSE_ONLY: &[(&str, &str)] = &[
    ("pas-cli identify", "10-20 s of measuring per axis"),
    (
        "pas-cli reference",
        "about 32 s (30 s at the actuator's stop for creep); tests/daemon_reference.rs runs it",
    ),
    (
        "pas-cli experiment",
        "minutes of simulated experiments, and it writes results",
    ),
];

/// Programs of the guide's `sh` lines the test does not run, and why.
const NOT_RUN: &[(&str, &str)] = &[
    ("cargo", "this test runs on the built binaries"),
    ("export", "the test runs the built binaries by path"),
    ("mkdir", "the test's daemon has its own scratch directories"),
    (
        "pas-daemon",
        "the test starts the daemon (same flags, its own directories)",
    ),
    (
        "pip",
        "the Python package is installed and tested by .ci/run (pytest)",
    ),
    ("python3 -m venv", "as pip"),
    (". ", "as pip"),
    (
        "python3 docs/examples/stage_tour.py",
        "run by the Python package's tests (test_docs_example.py)",
    ),
];

/// One command line run like a shell would (no quoting in the docs' examples).
struct Run {
    code: i32,
    output: String,
}

fn run_line(program: &Path, args: &[String], addr: &str, cwd: &Path, timeout: Duration) -> Run {
    let out = cwd.join(".out");
    let mut child = Command::new(program)
        .args(args)
        .env("PAS_ADDR", addr)
        .current_dir(cwd)
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&out).unwrap())
        .stderr(std::fs::File::options().append(true).open(&out).unwrap())
        .spawn()
        .unwrap_or_else(|e| panic!("{}: {e}", program.display()));
    let deadline = Instant::now() + timeout;
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{args:?} did not finish within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    let output = std::fs::read_to_string(&out).unwrap_or_default();
    let _ = std::fs::remove_file(&out);
    Run {
        code: status.code().unwrap_or(-1),
        output,
    }
}

/// The words of a `pas-cli` line after the program name.
fn cli_args(line: &str) -> Vec<String> {
    line.split_whitespace().skip(1).map(String::from).collect()
}

/// Checks `line` with the CLI's own parser and validation (nothing is sent).
fn parses(line: &str) -> Result<(), String> {
    use clap::Parser;
    let cli = pas_cli::args::Cli::try_parse_from(line.split_whitespace())
        .map_err(|e| e.render().to_string())?;
    pas_cli::action::validate(cli)
        .map(|_| ())
        .map_err(|e| e.to_string())
}

/// The `$ command` / output / `echo $?` examples of a `text` block: (command, expected
/// output lines, expected exit code if shown).
fn transcripts(text: &str) -> Vec<(String, Vec<String>, Option<i32>)> {
    let mut out: Vec<(String, Vec<String>, Option<i32>)> = Vec::new();
    let mut lines = text.lines().peekable();
    while let Some(line) = lines.next() {
        if line == "$ echo $?" {
            let code = lines.next().and_then(|l| l.trim().parse().ok());
            out.last_mut().expect("echo $? after a command").2 = code;
        } else if let Some(cmd) = line.strip_prefix("$ ") {
            out.push((cmd.to_string(), Vec::new(), None));
        } else if let Some(last) = out.last_mut() {
            last.1.push(line.to_string());
        }
    }
    out
}

/// What the daemon's state must be for a `text` example that the guide shows out of its
/// sequence: (the command, the `pas-cli` commands run first on a fresh daemon).
const TEXT_SETUP: &[(&str, &[&str])] = &[
    ("pas-cli move 40 5", &["servo on"]),
    (
        "pas-cli wave --x sine --x-amplitude-um 5 --x-freq-hz 200",
        &["servo on"],
    ),
];

#[test]
fn guide_runs_as_written() {
    let guide = read_doc("docs/guide.md");
    let cli = common::cli_bin_path().clone();
    let d = Daemon::start(&[]);
    let addr = d.addr.to_string();
    let record_dir = d.dir.path().join("rec");
    let cwd = tempfile::tempdir().unwrap();
    let mut ran = 0;
    for b in blocks(&guide) {
        match b.lang.as_str() {
            "sh" => {
                for raw_line in b.text.lines() {
                    let line = raw_line.split("  #").next().unwrap().trim();
                    if line.is_empty() {
                        continue;
                    }
                    let at = format!("guide.md block at line {}: {line}", b.line);
                    if NOT_RUN.iter().any(|(p, _)| line.starts_with(p)) {
                        continue;
                    }
                    if PARSE_ONLY.iter().any(|(p, _)| line.starts_with(p)) {
                        parses(line).unwrap_or_else(|e| panic!("{at}: {e}"));
                        continue;
                    }
                    let mut line = line.to_string();
                    for (from, to, _) in GUIDE_REWRITES {
                        let to = to.replace("{record_dir}", &record_dir.display().to_string());
                        line = line.replace(from, &to);
                    }
                    let r = if line.starts_with("pas-cli ") {
                        run_line(&cli, &cli_args(&line), &addr, cwd.path(), WAIT * 3)
                    } else if let Some(rest) = line.strip_prefix("python3 examples/python/") {
                        let mut args: Vec<String> = line
                            .split_whitespace()
                            .skip(1)
                            .map(|w| w.replace("127.0.0.1:7700", &addr))
                            .collect();
                        args[0] = repo()
                            .join("examples/python")
                            .join(rest.split_whitespace().next().unwrap())
                            .display()
                            .to_string();
                        run_line(Path::new("python3"), &args, &addr, cwd.path(), WAIT)
                    } else {
                        panic!("{at}: a line this test does not know how to check");
                    };
                    assert_eq!(r.code, 0, "{at} (ran {line:?}):\n{}", r.output);
                    ran += 1;
                }
            }
            "text" => {
                for (cmd, want, code) in transcripts(&b.text) {
                    let at = format!("guide.md block at line {}: $ {cmd}", b.line);
                    assert!(cmd.starts_with("pas-cli "), "{at}: not a pas-cli example");
                    let fresh = Daemon::start(&[]);
                    let faddr = fresh.addr.to_string();
                    let setup = TEXT_SETUP
                        .iter()
                        .find(|(c, _)| *c == cmd)
                        .map_or(&[][..], |(_, s)| s);
                    for s in setup {
                        let r = run_line(
                            &cli,
                            &cli_args(&format!("pas-cli {s}")),
                            &faddr,
                            cwd.path(),
                            WAIT,
                        );
                        assert_eq!(r.code, 0, "{at}: setup {s}: {}", r.output);
                    }
                    let r = run_line(&cli, &cli_args(&cmd), &faddr, cwd.path(), WAIT);
                    let got: Vec<&str> = r.output.lines().collect();
                    assert_eq!(got, want, "{at}: the guide shows other output");
                    if let Some(c) = code {
                        assert_eq!(r.code, c, "{at}: exit code");
                    }
                    ran += 1;
                }
            }
            _ => {}
        }
    }
    assert!(ran >= 20, "only {ran} examples ran");
    // What the guide's commands left where it says.
    assert!(cwd.path().join("weights.json").is_file());
    assert!(cwd.path().join("circle.png").is_file());
    assert!(d.dir.path().join("state/weights.json").is_file());
}

#[test]
fn no_example_writes_into_the_repository() {
    for name in ["README.md", "docs/guide.md", "docs/protocol.md"] {
        for b in blocks(&read_doc(name)) {
            for line in b.text.lines() {
                let words: Vec<&str> = line.split_whitespace().collect();
                for w in words.windows(2) {
                    if matches!(w[0], "--out" | "-o") {
                        let target = w[1].trim_start_matches("./");
                        assert!(
                            !(target == "docs" || target.starts_with("docs/")),
                            "{name} block at line {}: `{line}` writes into the repository's docs",
                            b.line
                        );
                    }
                }
            }
        }
    }
    use clap::Parser;
    let cli = pas_cli::args::Cli::try_parse_from(["pas-cli", "experiment"]).unwrap();
    let (_, action) = pas_cli::action::validate(cli).unwrap();
    let pas_cli::action::Action::Experiment { out, .. } = action else {
        panic!("experiment parsed as {action:?}")
    };
    assert_ne!(
        out,
        PathBuf::from("docs"),
        "`pas-cli experiment` writes into docs/ by default"
    );
}

#[test]
fn readme_journal_claims_hold() {
    let readme = read_doc("README.md");
    let claim = readme
        .lines()
        .find(|l| l.starts_with("journalctl -u pas-daemon"))
        .expect("the README's journalctl line");
    assert!(
        claim.contains("real-time settings obtained, faults, shutdown"),
        "the README's claim changed: {claim}; update this test"
    );
    // A fault the test injects: the device backend on a fake sysfs tree, a counter made
    // unreadable.
    let tree = common::fake_device_tree();
    let config = format!(
        "{TEST_CONFIG}[plant]\nbackend = \"device\"\n[plant.device]\nroot = {:?}\n",
        tree.path()
    );
    let mut d = Daemon::start_with_config(&config, &[]);
    let mut c = d.connect();
    c.ok("servo", serde_json::json!({"on": true}));
    std::fs::write(
        tree.path()
            .join("sys/bus/counter/devices/counter0/count1/count"),
        "xyz\n",
    )
    .unwrap();
    let deadline = Instant::now() + WAIT;
    while c.ok("status", serde_json::json!({}))["fault"].is_null() {
        assert!(Instant::now() < deadline, "no fault within {WAIT:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
    let st = d.stop_with(libc::SIGTERM);
    assert!(st.success(), "{st:?}");
    let log = d.stderr();
    for (what, needle) in [
        ("the real-time settings", "real-time settings: SCHED_FIFO"),
        ("the fault", "fault latched"),
        ("the shutdown", "SIGTERM, stopping"),
    ] {
        assert!(log.contains(needle), "the log does not show {what}:\n{log}");
    }
}

#[test]
fn cli_save_file_refuses_untrained_weights() {
    let d = Daemon::start(&[]);
    let dir = tempfile::tempdir().unwrap();
    let cli = common::cli_bin_path();
    let r = run_line(
        cli,
        &cli_args("pas-cli save w.json"),
        &d.addr.to_string(),
        dir.path(),
        WAIT,
    );
    assert_eq!(r.code, 1, "{}", r.output);
    assert!(
        r.output.contains("not_trained") || r.output.contains("untrained"),
        "{}",
        r.output
    );
    assert!(
        !dir.path().join("w.json").exists(),
        "a file of untrained weights was written"
    );
    let r = run_line(
        cli,
        &cli_args("pas-cli save"),
        &d.addr.to_string(),
        dir.path(),
        WAIT,
    );
    assert_eq!(r.code, 1, "{}", r.output);
}

#[test]
fn one_default_tolerance_everywhere() {
    let window_um = 2.0 * pas_plant::sim::EncoderParams::default().resolution_um;
    let stated = format!("{window_um:.3} on the default stage");
    let protocol = read_doc("docs/protocol.md");
    let row = protocol
        .lines()
        .find(|l| l.starts_with("| `move` |"))
        .expect("protocol.md's move row");
    assert!(row.contains(&stated), "protocol.md: {row}");
    let dir = tempfile::tempdir().unwrap();
    let help = run_line(
        common::cli_bin_path(),
        &cli_args("pas-cli move --help"),
        "127.0.0.1:9",
        dir.path(),
        WAIT,
    );
    assert_eq!(help.code, 0, "{}", help.output);
    let flat = help.output.split_whitespace().collect::<Vec<_>>().join(" ");
    assert!(
        flat.contains(&stated),
        "pas-cli move --help: {}",
        help.output
    );
    let example = std::fs::read_to_string(repo().join("examples/python/pas_client.py")).unwrap();
    let line = example
        .lines()
        .find(|l| l.contains("\"--tolerance-um\""))
        .expect("the example's --tolerance-um");
    assert!(
        line.contains("default=None"),
        "the Python example sets its own default: {line}"
    );
}
