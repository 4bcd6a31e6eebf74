//! End-to-end test of `pas-cli identify --apply` against the real `pas-daemon` binary
//! (simulated stage) on loopback, and of the daemon keeping the applied result across a
//! restart.
//!
//! `identify_apply_out_and_restart`: after `servo on` and a move to 9 µm, `identify --axis x
//! --apply --out DIR --json` finds X's 600 Hz, ζ 0.05 mode (within 3 % / 30 %), applies the
//! tempered PI and keeps it in the state directory (`identify.json`), writes the CSV (one line
//! per point, the model beside it) and the Bode PNG. The applied Kp is then in the loop: a
//! second identification (without `--apply`) measures its relay in parallel with that Kp.
//! A daemon restarted on the same state directory says it applied the kept result, and its
//! relay runs beside the same Kp; without `--apply` nothing is kept. An identification of an
//! axis too near the workspace's end is refused (exit 1) and keeps nothing.
//!
//! A shorter sweep than the default ([stage.identify] below) keeps the test to seconds of
//! loop time.

mod common;

use common::cli::CliOut;
use common::{Daemon, TEST_CONFIG};
use std::time::Duration;

/// Runs `pas-cli --addr addr args`, killed after `timeout` (a hang guard).
fn cli(addr: &str, args: &[&str], timeout: Duration) -> CliOut {
    common::cli::cli(Some(addr), args, timeout)
}

const SHORT: Duration = Duration::from_secs(30);
/// Hang guard of an identification (the loop may run behind wall time on a loaded machine).
const LONG: Duration = Duration::from_secs(400);

fn config() -> String {
    format!(
        "{TEST_CONFIG}[stage.identify]\ncoarse_points = 24\nfine_points = 12\nmax_windows = 10\nsettle_s = 0.1\n"
    )
}

/// `servo on` and a move to 9 µm on both axes.
fn ready(addr: &str) {
    assert_eq!(cli(addr, &["servo", "on"], SHORT).code, 0);
    let out = cli(addr, &["move", "9", "9", "--wait"], SHORT);
    assert_eq!(out.code, 0, "{}", out.stderr);
}

/// The relay's Kp in parallel of an identification of X (the PI gain in use).
fn kp_in_use(addr: &str) -> f64 {
    let out = cli(addr, &["--json", "identify", "--axis", "x"], LONG);
    assert_eq!(out.code, 0, "{}", out.stderr);
    let r = out.first_json();
    assert_eq!(r["applied"], false, "{r}");
    r["axes"][0]["relay"]["kp_in_loop"]
        .as_f64()
        .expect("a relay")
}

#[test]
fn identify_apply_out_and_restart() {
    let state = tempfile::tempdir().unwrap();
    let out_dir = tempfile::tempdir().unwrap();
    let kept = state.path().join("identify.json");
    let applied_kp;
    {
        let d = Daemon::start_with_state(&config(), &[], state.path());
        let addr = d.addr.to_string();
        ready(&addr);
        let default_kp = kp_in_use(&addr);
        assert!(!kept.exists(), "identify without --apply kept a file");

        let out_s = out_dir.path().to_str().unwrap();
        let out = cli(
            &addr,
            &[
                "--json", "identify", "--axis", "x", "--apply", "--out", out_s,
            ],
            LONG,
        );
        assert_eq!(out.code, 0, "{}\n{}", out.stdout, out.stderr);
        let r = out.first_json();
        assert_eq!(r["applied"], true, "{r}");
        assert_eq!(r["axes"].as_array().map(Vec::len), Some(1), "{r}");
        let x = &r["axes"][0];
        assert_eq!(x["axis"], "x");
        assert_eq!(x["problems"].as_array().map(Vec::len), Some(0), "{x}");
        let f = x["model"]["frequency_hz"]["value"].as_f64().unwrap();
        let z = x["model"]["damping_ratio"]["value"].as_f64().unwrap();
        assert!((f / 600.0 - 1.0).abs() <= 0.03, "fn {f}");
        assert!((z / 0.05 - 1.0).abs() <= 0.30, "zeta {z}");
        applied_kp = x["pi"]["kp_duty_per_um"].as_f64().unwrap();
        let doc: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&kept).unwrap()).unwrap();
        assert_eq!(
            doc["axes"][0]["pi"]["kp_duty_per_um"].as_f64(),
            Some(applied_kp)
        );
        assert!(doc["axes"][1].is_null(), "{doc}");

        // The files of --out: a CSV line per measured point, and the figure.
        let csv = std::fs::read_to_string(out_dir.path().join("identify_x.csv")).unwrap();
        let points = x["points"].as_array().unwrap().len();
        assert_eq!(csv.lines().count(), points + 1, "{csv}");
        assert!(csv.starts_with("frequency_hz,"), "{csv}");
        let png = std::fs::read(out_dir.path().join("identify_bode.png")).unwrap();
        assert!(png.starts_with(b"\x89PNG"), "not a PNG");

        // The applied gain is the one in the loop now.
        assert!(
            (applied_kp - default_kp).abs() > 1e-6 * default_kp,
            "{applied_kp} {default_kp}"
        );
        assert_eq!(kp_in_use(&addr), applied_kp);

        // Too near the workspace's end (0.5 µm): refused, nothing kept changes.
        let out = cli(&addr, &["move", "1", "9", "--wait"], SHORT);
        assert_eq!(out.code, 0, "{}", out.stderr);
        let before = std::fs::read_to_string(&kept).unwrap();
        let out = cli(&addr, &["identify", "--axis", "x", "--apply"], SHORT);
        assert_eq!(out.code, 1, "{}", out.stderr);
        assert!(out.stderr.contains("workspace"), "{}", out.stderr);
        assert_eq!(std::fs::read_to_string(&kept).unwrap(), before);
    }

    // A restart on the same state directory applies the kept result again.
    let d = Daemon::start_with_state(&config(), &[], state.path());
    let addr = d.addr.to_string();
    assert!(
        d.stderr().contains("applied the identification kept in"),
        "{}",
        d.stderr()
    );
    ready(&addr);
    assert_eq!(kp_in_use(&addr), applied_kp);
}
