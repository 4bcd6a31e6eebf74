//! `pas-cli track ... --learn N` and `--learned` against the real `pas-daemon` (simulated
//! stage, real time) on loopback:
//! - `--learn 20` on a 20 Hz sine: twenty `learn_cycle` periods (as `--json` periods and as
//!   one stderr line each without it), the last period's max error well below the first's;
//! - `--learned` on the same sine applies the correction held: it tracks about as well as
//!   the last learned period;
//! - saved with `pas-cli save FILE`, the correction is in the file's `learned` section; a
//!   fresh daemon refuses `--learned` until `pas-cli load FILE`, then tracks with it about as
//!   well once its hysteresis memory has settled into the repetition (after five periods);
//! - `--learned` on another trajectory is refused (exit 1, one line naming the cause), and
//!   `--learn` in mode `lffc` (no PI to learn from) likewise.

mod common;

use common::cli::cli;
use common::Daemon;
use std::time::Duration;

const SHORT: Duration = Duration::from_secs(20);
const LONG: Duration = Duration::from_secs(120);

fn worst(v: &serde_json::Value) -> f64 {
    let a = v.as_array().expect("an [x, y] pair");
    a[0].as_f64().unwrap().max(a[1].as_f64().unwrap())
}

#[test]
fn learn_then_apply_then_refuse_another_trajectory() {
    let d = Daemon::start(&[]);
    let addr_s = d.addr.to_string();
    let addr = Some(addr_s.as_str());
    assert_eq!(cli(addr, &["servo", "on"], SHORT).code, 0);
    let sine = |extra: &[&str]| {
        let mut a = vec!["track", "sine", "--amplitude-um", "3", "--freq-hz", "20"];
        a.extend_from_slice(extra);
        a.into_iter().map(String::from).collect::<Vec<_>>()
    };
    let run = |args: Vec<String>, json: bool| {
        let mut all: Vec<&str> = Vec::new();
        if json {
            all.push("--json");
        }
        all.extend(args.iter().map(String::as_str));
        cli(addr, &all, LONG)
    };

    let out = run(sine(&["--learn", "20"]), true);
    assert_eq!(out.code, 0, "{}", out.stderr);
    let j = out.json();
    let periods = j["periods"].as_array().expect("periods");
    assert_eq!(periods.len(), 20, "{j}");
    for (k, p) in periods.iter().enumerate() {
        assert_eq!(p["cycle"].as_u64(), Some(k as u64 + 1), "{p}");
    }
    let first = worst(&periods[0]["max_error_um"]);
    let last = worst(&periods[19]["max_error_um"]);
    println!("learned: first period max {first:.3} µm, last {last:.3} µm");
    assert!(
        last < 0.6 * first,
        "learning did not help: {first:.3} -> {last:.3} µm"
    );

    let out = run(sine(&["--learned", "--cycles", "3"]), false);
    assert_eq!(out.code, 0, "{}", out.stderr);
    let lines: Vec<&str> = out
        .stderr
        .lines()
        .filter(|l| l.contains("period"))
        .collect();
    assert_eq!(lines.len(), 3, "{}", out.stderr);
    assert!(
        out.stdout.contains("applied over 3 periods"),
        "{}",
        out.stdout
    );
    let out = run(sine(&["--learned", "--cycles", "3"]), true);
    assert_eq!(out.code, 0, "{}", out.stderr);
    let j = out.json();
    for p in j["periods"].as_array().unwrap() {
        let m = worst(&p["max_error_um"]);
        assert!(
            m < 0.6 * first && m <= last + 0.3,
            "applied: {m:.3} µm, learned {last:.3} µm"
        );
    }

    // Saved with the weights, the correction serves another daemon of the same stage: a
    // fresh one refuses `--learned` (none held) until the file is loaded.
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("learned.json");
    let file_s = file.to_str().unwrap();
    let out = cli(addr, &["save", file_s], SHORT);
    assert_eq!(out.code, 0, "{}", out.stderr);
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
    assert_eq!(
        doc["learned"]["trajectory"]["freq_hz"], 20.0,
        "{}",
        doc["learned"]
    );
    assert!(doc["learned"]["periods"].as_u64().unwrap() >= 20);
    let d2 = Daemon::start(&[]);
    let addr2_s = d2.addr.to_string();
    let addr2 = Some(addr2_s.as_str());
    assert_eq!(cli(addr2, &["servo", "on"], SHORT).code, 0);
    let on_d2 = |extra: &[&str]| {
        let args = sine(extra);
        let mut all = vec!["--json"];
        all.extend(args.iter().map(String::as_str));
        cli(addr2, &all, LONG)
    };
    let out = on_d2(&["--learned", "--cycles", "3"]);
    assert_eq!(out.code, 1, "{}", out.stderr);
    assert!(
        out.stdout.contains("no learned correction"),
        "{}",
        out.stdout
    );
    let out = cli(addr2, &["--json", "load", file_s], SHORT);
    assert_eq!(out.code, 0, "{}", out.stderr);
    assert_eq!(out.json()["learned"], true, "{}", out.stdout);
    // A fresh stage's hysteresis memory is not yet the one the trajectory's repetition
    // leaves (measured: 4.5, 1.5, 1.0, 0.8 µm in the first periods, then 0.7–0.75 µm, where
    // the stage it was learned on gives 0.6–0.7 µm): judge the periods after five.
    let out = on_d2(&["--learned", "--cycles", "8"]);
    assert_eq!(out.code, 0, "{}", out.stderr);
    for p in &out.json()["periods"].as_array().unwrap()[5..] {
        let m = worst(&p["max_error_um"]);
        assert!(
            m < 0.6 * first && m <= last + 0.3,
            "loaded and applied: {m:.3} µm, learned {last:.3} µm"
        );
    }
    drop(d2);

    // Another frequency: refused, and nothing ran.
    let mut other = sine(&["--learned"]);
    other[5] = "10".into();
    let out = run(other, false);
    out.assert_one_line_error(1);
    assert!(out.stderr.contains("another trajectory"), "{}", out.stderr);

    assert_eq!(cli(addr, &["mode", "lffc"], SHORT).code, 0);
    let out = run(sine(&["--learn", "3"]), false);
    out.assert_one_line_error(1);
    assert!(
        out.stderr.contains("needs a mode with the PI"),
        "{}",
        out.stderr
    );
}
