//! Where a raster scan's error sits, line by line, on the simulated stage in simulated time:
//! the experiment's 15 × 15 µm raster (16 serpentine lines, `pas-cli experiment`'s
//! `scans::raster`) run frame after frame from a calibrated stage, with per line of every
//! frame the slow axis's error at fixed times after the line's useful part starts, its mean
//! and RMS over the line, and the PI's integral term at the line's start and end.
//!
//! Run: `cargo run --release --example scan_study -- [mode] [lines_per_s] [frames]`
//! (defaults: pi-nn, 10 lines/s, 3 frames). Settings by environment: `SCAN_TRAIN_S` (NN
//! training for pi-nn, default 300 s as in the experiment), `SCAN_SEED` (1), `SCAN_LEARN=1`
//! (one learning scan of `frames` frames instead of `frames` plain scans), `SCAN_NN_CACHE`
//! (a weights file: read if it exists, else written after training), `SCAN_PRE_RATE` (a
//! plain scan at this rate first, as the experiment's table runs 1 lines/s before 10),
//! `SCAN_LINES_DETAIL=0` (only the per-frame summary).

use pas::cli::experiment::{scans, train, Bench};
use pas::core::compensator::NnVariant;
use pas::core::stage::{Command, StageConfig, StageEvent};
use pas::core::weights::WeightsFile;
use pas::core::Mode;

const DT: f64 = 1e-4;

fn env<T: std::str::FromStr>(name: &str) -> Option<T> {
    std::env::var(name).ok().and_then(|v| v.parse().ok())
}

/// Per line: (time in the useful part s, e_x, e_y, i_y, duty_y, ff_y).
type Line = Vec<(f64, f64, f64, f64, f64, f64)>;

fn main() -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mode: Mode = args
        .first()
        .map(|s| s.parse().expect("a mode"))
        .unwrap_or(Mode::PiNn);
    let rate: f64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(10.0);
    let frames: u32 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(3);
    let seed = env("SCAN_SEED").unwrap_or(1u64);
    let learn = env::<u8>("SCAN_LEARN") == Some(1);
    let detail = env::<u8>("SCAN_LINES_DETAIL") != Some(0);
    let cfg = StageConfig::default();
    let mut b = Bench::calibrated(&cfg, seed)?;
    if mode.uses_nn() {
        let cache: Option<String> = env("SCAN_NN_CACHE");
        let comp = match cache
            .as_deref()
            .and_then(|p| std::fs::read_to_string(p).ok())
        {
            Some(text) => WeightsFile::parse(&text)?.into_compensator()?,
            None => {
                let train_s = env("SCAN_TRAIN_S").unwrap_or(300.0);
                let t = train(&cfg, NnVariant::Two, train_s, seed)?;
                let comp = t.bench.stage().compensator().clone();
                if let Some(p) = &cache {
                    let doc = WeightsFile::from_compensator(&comp, &cfg.workspace);
                    std::fs::write(p, doc.to_json_string())?;
                }
                comp
            }
        };
        b.load_weights(comp)?;
    }
    if mode.uses_pim() {
        pas::cli::experiment::pim::sweep_and_fit(&mut b)?;
    }
    if let Some(pre) = env::<f64>("SCAN_PRE_RATE") {
        let s = scans::scan(&mut b, &cfg, mode, pre)?;
        println!(
            "pre-scan at {pre} lines/s: RMS {:.3} / {:.3} µm",
            s.rms_error_um[0], s.rms_error_um[1]
        );
    }
    b.apply(Command::Servo(true))?;
    b.apply(Command::SetMode(mode))?;
    let r = scans::raster(&cfg, rate);
    let runs = if learn { 1 } else { frames };
    for run in 0..runs {
        let cmd = if learn {
            Command::LearnScan { raster: r, frames }
        } else {
            Command::Scan(r)
        };
        b.apply(cmd)?;
        let mut frame = if learn { 1 } else { run + 1 };
        let mut lines: Vec<Line> = Vec::new();
        let mut cur: Option<(u32, Line)> = None;
        let mut k_in_line = 0u64;
        let mut done = false;
        let max_s = f64::from(frames) * 40.0 + 20.0;
        b.run_until(max_s, |t| {
            let s = &t.sample;
            match t.event {
                Some(StageEvent::ScanLineStart { line }) => {
                    cur = Some((line, Vec::new()));
                    k_in_line = 0;
                }
                Some(StageEvent::ScanLine { .. }) => {
                    if let Some((_, l)) = cur.take() {
                        lines.push(l);
                    }
                }
                Some(StageEvent::Fault(f)) => panic!("fault {f}"),
                _ => {}
            }
            if let Some((_, l)) = cur.as_mut() {
                l.push((
                    k_in_line as f64 * DT,
                    s.reference_um[0] - s.position_um[0],
                    s.reference_um[1] - s.position_um[1],
                    s.i[1],
                    s.duty[1],
                    s.lffc[1] + s.nn[1],
                ));
                k_in_line += 1;
            }
            let frame_end = matches!(
                t.event,
                Some(StageEvent::ScanFrame { .. }) | Some(StageEvent::ScanDone { .. })
            );
            if frame_end && !lines.is_empty() {
                report(frame, &lines, detail);
                lines.clear();
                frame += 1;
            }
            if matches!(t.event, Some(StageEvent::ScanDone { .. })) {
                done = true;
            }
            done
        });
        if !lines.is_empty() {
            report(frame, &lines, detail);
        }
        assert!(done, "the scan did not end");
    }
    Ok(())
}

fn report(frame: u32, lines: &[Line], detail: bool) {
    let at =
        |l: &Line, t: f64| -> f64 { l.iter().find(|p| p.0 >= t - 1e-9).map_or(f64::NAN, |p| p.2) };
    let mut sq = [0.0f64; 2];
    let mut n = 0usize;
    for (k, l) in lines.iter().enumerate() {
        let m = l.len().max(1) as f64;
        let mean_y = l.iter().map(|p| p.2).sum::<f64>() / m;
        let rms_y = (l.iter().map(|p| p.2 * p.2).sum::<f64>() / m).sqrt();
        let rms_x = (l.iter().map(|p| p.1 * p.1).sum::<f64>() / m).sqrt();
        for p in l {
            sq[0] += p.1 * p.1;
            sq[1] += p.2 * p.2;
            n += 1;
        }
        if detail {
            let (first, last) = (l.first().unwrap(), l.last().unwrap());
            println!(
                "frame {frame} line {k:2}: e_y at 0/2/5/10/20/40/end ms {:+.3} {:+.3} {:+.3} {:+.3} {:+.3} {:+.3} {:+.3}, mean {:+.3} rms {:.3} | rms_x {:.3} | i_y {:+.5} -> {:+.5}, ff_y {:.4} -> {:.4}, duty_y {:.4}",
                first.2,
                at(l, 0.002),
                at(l, 0.005),
                at(l, 0.010),
                at(l, 0.020),
                at(l, 0.040),
                last.2,
                mean_y,
                rms_y,
                rms_x,
                first.3,
                last.3,
                first.5,
                last.5,
                last.4
            );
        }
    }
    let n = n.max(1) as f64;
    println!(
        "frame {frame}: RMS x / y over the lines {:.3} / {:.3} µm",
        (sq[0] / n).sqrt(),
        (sq[1] / n).sqrt()
    );
}
