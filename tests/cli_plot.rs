//! `pas-cli plot` of recordings made by the real `pas-daemon` (simulated stage, real time) on
//! loopback, checked through what the plot says it drew (`--json` and its one line), not
//! through pixels:
//! - `a_circle_track_plots_with_its_xy_path_and_markers` — a recording of a mode change (the
//!   default `pi-lffc` to `pi`) and a circle track: seven panels with the XY path last,
//!   markers for the mode change, the track's start and its end (in this order, the track's
//!   revolution between the last two), the max/RMS error figures over the whole recording
//!   at least the track's own; the human line says the same;
//! - `a_one_axis_sine_has_no_xy_panel` — a sine of X with Y holding: six panels, no XY.

mod common;

use common::cli::cli;
use common::Daemon;
use std::path::Path;
use std::time::Duration;

const SHORT: Duration = Duration::from_secs(20);

fn ok(addr: &str, args: &[&str]) -> serde_json::Value {
    let mut all = vec!["--json"];
    all.extend_from_slice(args);
    let out = cli(Some(addr), &all, SHORT);
    assert_eq!(out.code, 0, "{args:?}: {} {}", out.stdout, out.stderr);
    out.first_json()
}

fn plot_json(rec: &Path, png: &Path) -> serde_json::Value {
    let out = cli(
        None,
        &[
            "--json",
            "plot",
            rec.to_str().unwrap(),
            "-o",
            png.to_str().unwrap(),
        ],
        SHORT,
    );
    assert_eq!(out.code, 0, "{} {}", out.stdout, out.stderr);
    let bytes = std::fs::read(png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    out.json()
}

fn pair(v: &serde_json::Value) -> [f64; 2] {
    [v[0].as_f64().unwrap(), v[1].as_f64().unwrap()]
}

#[test]
fn a_circle_track_plots_with_its_xy_path_and_markers() {
    let d = Daemon::start(&[]);
    let addr = d.addr.to_string();
    let dir = tempfile::tempdir().unwrap();
    ok(&addr, &["servo", "on"]);
    ok(&addr, &["move", "12", "12", "--wait"]);
    let rec = dir.path().join("circle.mcap");
    ok(&addr, &["record", "start", "--name", "circle"]);
    ok(&addr, &["mode", "pi"]);
    let track = ok(
        &addr,
        &[
            "track",
            "circle",
            "--radius-um",
            "5",
            "--freq-hz",
            "2",
            "--cycles",
            "1",
            "--center",
            "12",
            "12",
        ],
    );
    ok(
        &addr,
        &["record", "stop", "--fetch", "-o", rec.to_str().unwrap()],
    );

    let png = dir.path().join("circle.png");
    let j = plot_json(&rec, &png);
    let panels: Vec<&str> = j["panels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p.as_str().unwrap())
        .collect();
    assert_eq!(panels.len(), 7, "{j}");
    assert_eq!(panels[6], "XY path: reference and measured", "{j}");
    assert_eq!(j["xy"], true, "{j}");
    let markers = j["markers"].as_array().unwrap();
    let labels: Vec<&str> = markers
        .iter()
        .map(|m| m["label"].as_str().unwrap())
        .collect();
    assert_eq!(labels, ["mode pi", "track circle", "track done"], "{j}");
    let t: Vec<f64> = markers.iter().map(|m| m["t_s"].as_f64().unwrap()).collect();
    assert!(t.windows(2).all(|w| w[0] <= w[1]), "{t:?}");
    // The track takes its revolution (0.5 s at 2 Hz) and more between start and end.
    assert!(t[2] - t[1] >= 0.5, "{t:?}");
    // The whole recording's max error is at least the track's own (track_done's), and its
    // RMS is positive.
    let max = pair(&j["error"]["max_um"]);
    let rms = pair(&j["error"]["rms_um"]);
    let track_max = pair(&track["max_error_um"]);
    for a in 0..2 {
        assert!(max[a] >= track_max[a] - 1e-9, "{j} vs {track}");
        assert!(rms[a] > 0.0 && rms[a] <= max[a], "{j}");
    }
    assert_eq!(j["error"]["over"], "whole recording");

    // Without --json: one line naming what was drawn.
    let out = cli(
        None,
        &["plot", rec.to_str().unwrap(), "-o", png.to_str().unwrap()],
        SHORT,
    );
    assert_eq!(out.code, 0, "{}", out.stderr);
    let line = out.stdout.trim_end();
    assert_eq!(line.lines().count(), 1, "{line}");
    assert!(
        line.contains("7 panels with the XY path, 3 markers (mode pi @ "),
        "{line}"
    );
}

#[test]
fn a_one_axis_sine_has_no_xy_panel() {
    let d = Daemon::start(&[]);
    let addr = d.addr.to_string();
    let dir = tempfile::tempdir().unwrap();
    ok(&addr, &["servo", "on"]);
    ok(&addr, &["move", "12", "12", "--wait"]);
    let rec = dir.path().join("sine.mcap");
    ok(&addr, &["record", "start", "--name", "sine"]);
    ok(
        &addr,
        &[
            "track",
            "sine",
            "--amplitude-um",
            "3",
            "--freq-hz",
            "4",
            "--cycles",
            "2",
            "--axis",
            "x",
            "--center",
            "12",
            "12",
        ],
    );
    ok(
        &addr,
        &["record", "stop", "--fetch", "-o", rec.to_str().unwrap()],
    );
    let j = plot_json(&rec, &dir.path().join("sine.png"));
    assert_eq!(j["xy"], false, "{j}");
    assert_eq!(j["panels"].as_array().unwrap().len(), 6, "{j}");
    let labels: Vec<&str> = j["markers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["label"].as_str().unwrap())
        .collect();
    assert_eq!(labels, ["track sine", "track done"], "{j}");
}
