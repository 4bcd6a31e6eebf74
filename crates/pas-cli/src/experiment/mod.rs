//! `experiment`: the paper's experiments, run in process on the simulated stage
//! ([`pas_plant::sim::SimPlant`]) driven by the daemon's own controller
//! ([`pas_core::stage::Stage`]) at 10 kHz in simulated time — no daemon, no clock, much faster
//! than real time — writing figures and a `results.md` that puts the paper's numbers beside
//! ours.
//!
//! | experiment | paper | what runs here |
//! | --- | --- | --- |
//! | [`fig4`] | Fig. 4 | six open-loop PTP moves of X, 0→15→30→15→10→15 µm: the duty is ramped slowly (quasi-static) until the encoder reaches the target |
//! | [`fig5`] | Fig. 5 | calibrated LFFC (eqs 1–2) against the plant: open-loop branches 2→16 µm (trajectory 1) and 16→2 µm (trajectory 2); the LFFC duty for 10 µm applied from 2 µm and from 16 µm |
//! | [`train`] | Fig. 7 | online training (the trainer of `pas_core::train`, as the daemon runs it) with two 2-input NNs and with one 4-input NN, SSE (eqs 18–19) over time |
//! | [`ptp`] | Figs. 9–10 | PTP moves over the workspace on both axes with `pi` and `pi-nn`, same gains |
//! | [`circle`] | Figs. 11–12 | circle r = 7.5 µm at 2 Hz around the workspace centre with `pi`, `pi-lffc`, `pi-pim` (after the stage's own hysteresis sweep and fit, [`pim`]) and `pi-nn` |
//! | [`scans`] | — | raster scans of 15 × 15 µm at 1, 10 and 50 lines/s in `pi`, `pi-lffc`, `pi-nn` and `pi-pim`, and learning scans (`scan --learn`) in `pi-nn` and `pi-pim`: max and RMS error along the lines |
//! | [`compare`] | — | `pi`, `pi-lffc`, `pi-nn`, the state NN, `pi-pim` and a learned correction on a circle at 2 Hz and sines at 2, 10 and 20 Hz (5 µm), on the default stage and on two other simulated plants |
//! | [`steps`](mod@steps) | — | steps of 1, 5, 10 and 15 µm up and down across the workspace in `pi`, `pi-lffc` and `pi-nn`, gentle and fast move profile, shaping off and on: settle time, overshoot, duty, faults |
//!
//! Choices where the paper is vague: the open-loop "PTP moves" of Figs. 4–5 ramp the duty at
//! [`OPEN_LOOP_RAMP_DUTY_PER_S`] (slow enough that the mode and the driver filter play no part;
//! creep adds a little during each hold) and stop at the first encoder reading at or beyond the
//! target. The trained compensator of Figs. 9–12 is the two-NN one from Fig. 7 (the paper's
//! choice), used on the same simulated stage right after its training.
//!
//! Layout: [`bench`](mod@bench) (the simulated stage behind pas-core's closed-loop runner), [`runs`] (one
//! function per experiment), [`steps`](mod@steps) (the step-response experiment, its table
//! and figure), [`report`] (figures and `results.md`).

pub mod bench;
pub mod compare;
pub mod pim;
pub mod report;
pub mod runs;
pub mod scans;
pub mod steps;

pub use bench::Bench;
pub use report::{results_markdown, write_figures};
pub use runs::*;

use anyhow::{Context, Result};
use pas_core::compensator::NnVariant;
use pas_core::stage::StageConfig;
use pas_core::Mode;
use std::path::Path;

/// Control rate of the experiments, Hz (the daemon's default).
pub const RATE_HZ: f64 = 10_000.0;

/// Duty ramp rate of the open-loop moves of Figs. 4–5, duty per second.
pub const OPEN_LOOP_RAMP_DUTY_PER_S: f64 = 0.05;

/// The paper's circle (Figs. 11–12): radius, µm.
pub const CIRCLE_RADIUS_UM: f64 = 7.5;
/// The paper's circle: frequency, Hz.
pub const CIRCLE_FREQ_HZ: f64 = 2.0;
/// Revolutions measured per circle run.
pub const CIRCLE_CYCLES: f64 = 3.0;

/// The paper's LFFC duty for a 10 µm reference (section 2, Fig. 5).
pub const PAPER_LFFC_DUTY_10UM: f64 = 0.59;

/// The paper's training time before it stopped by hand (section 3), s.
pub const PAPER_TRAIN_S: f64 = 60.0;

/// Keep every n-th sample in the time series kept for figures (10 kHz → 1 kHz).
const FIGURE_DECIMATION: u64 = 10;

/// Figure size, px.
const FIG_SIZE: (u32, u32) = (800, 500);

/// Everything `experiment` measured.
pub struct Results {
    /// Fig. 4.
    pub fig4: Fig4,
    /// Fig. 5.
    pub fig5: Fig5,
    /// Fig. 7 (one NN, two NNs).
    pub train: Vec<TrainSummary>,
    /// Figs. 9–10.
    pub ptp: Vec<PtpRun>,
    /// Figs. 11–12.
    pub circle: Vec<CircleRun>,
    /// The sweep and fit of the `pi-pim` circle's hysteresis model.
    pub pim_fit: pim::PimFit,
    /// The step responses.
    pub steps: Vec<steps::StepRun>,
    /// The raster scans.
    pub scans: Vec<scans::ScanRun>,
    /// The comparison of the compensators, one table per plant (none when skipped).
    pub compare: Vec<compare::Table>,
    /// Training time of the NN the scans use in `pi-nn`, s.
    pub scans_trained_s: f64,
    /// Training time of the NN the step responses use in `pi-nn`, s.
    pub steps_trained_s: f64,
    /// Length of one encoder count of the bench's plant, µm (its
    /// [`PlantFacts::resolution_um`](pas_core::stage::PlantFacts::resolution_um)).
    pub resolution_um: f64,
    /// Training budget, s.
    pub train_s: f64,
    /// Seed.
    pub seed: u64,
}

/// Runs every experiment (the comparison on the plants of `compare`). `progress` gets one
/// line per finished step.
pub fn run_all(
    train_s: f64,
    seed: u64,
    compare: compare::Scope,
    mut progress: impl FnMut(&str),
) -> Result<Results> {
    let cfg = StageConfig::default();
    let fig4 = fig4(&cfg, seed).context("Fig. 4")?;
    progress("Fig. 4: open-loop PTP moves done");
    let fig5 = fig5(&cfg, seed).context("Fig. 5")?;
    progress("Fig. 5: LFFC vs plant done");
    let one = train(&cfg, NnVariant::One, train_s, seed).context("Fig. 7, one NN")?;
    progress(&format!(
        "Fig. 7: one NN trained ({}, {} measurements)",
        one.reason, one.measurements
    ));
    let two = train(&cfg, NnVariant::Two, train_s, seed).context("Fig. 7, two NNs")?;
    progress(&format!(
        "Fig. 7: two NNs trained ({}, {} measurements)",
        two.reason, two.measurements
    ));
    let summaries = vec![one.summary(), two.summary()];

    // Figs. 11–12 as in examples/train_study.rs: every run from a fresh, calibrated stage;
    // pi-nn right after its training (two NNs), after the paper's 60 s and after `train_s`.
    let mut circles = Vec::new();
    // The step responses' NN: trained for the paper's 60 s when the budget allows.
    let mut steps_nn = (two.bench.stage().compensator().clone(), two.elapsed_s);
    for mode in [Mode::Pi, Mode::PiLffc] {
        let mut b = Bench::calibrated(&cfg, seed)?;
        circles.push(circle(&mut b, &cfg, mode).with_context(|| format!("Figs. 11–12, {mode}"))?);
    }
    // pi-pim: its own calibrated stage, swept and fitted as `calibrate --hysteresis` does.
    let (c, pim_fit) = pim::circle_pim(&cfg, seed).context("Figs. 11–12, pi-pim")?;
    circles.push(c);
    if train_s > PAPER_TRAIN_S {
        let mut short =
            train(&cfg, NnVariant::Two, PAPER_TRAIN_S, seed).context("60 s training")?;
        let mut c =
            circle(&mut short.bench, &cfg, Mode::PiNn).context("Figs. 11–12, pi-nn 60 s")?;
        c.trained_s = Some(short.elapsed_s);
        circles.push(c);
        steps_nn = (short.bench.stage().compensator().clone(), short.elapsed_s);
    }
    let mut bench = two.bench;
    let mut c = circle(&mut bench, &cfg, Mode::PiNn).context("Figs. 11–12, pi-nn")?;
    c.trained_s = Some(two.elapsed_s);
    circles.push(c);
    progress("Figs. 11–12: circle tracking done");

    // Figs. 9–10 on the trained stage: the same gains with and without the NN.
    let mut ptp_runs = Vec::new();
    for mode in [Mode::Pi, Mode::PiNn] {
        ptp_runs.push(ptp(&mut bench, mode).with_context(|| format!("Figs. 9–10, {mode}"))?);
    }
    progress("Figs. 9–10: PTP responses done");
    let step_runs = steps::run(&cfg, seed, &steps_nn.0, &mut progress).context("steps")?;
    // The raster scans: pi-nn with the longest-trained NN (the one of Figs. 9–12).
    let scan_nn = bench.stage().compensator().clone();
    let scan_runs = scans::run(&cfg, seed, &scan_nn, &mut progress).context("scans")?;
    let plan = compare::Plan::new(compare, train_s);
    let compare = compare::run(&cfg, &plan, seed, &mut progress).context("comparison")?;
    Ok(Results {
        fig4,
        fig5,
        train: summaries,
        ptp: ptp_runs,
        circle: circles,
        pim_fit,
        steps: step_runs,
        scans: scan_runs,
        compare,
        scans_trained_s: two.elapsed_s,
        steps_trained_s: steps_nn.1,
        resolution_um: bench.resolution_um(),
        train_s,
        seed,
    })
}

/// `experiment --out DIR`: runs everything, writes `DIR/figures/*.png` and `DIR/results.md`.
pub fn run(
    out: &Path,
    train_s: f64,
    seed: u64,
    compare: compare::Scope,
    quiet: bool,
) -> Result<Results> {
    let started = std::time::Instant::now();
    let r = run_all(train_s, seed, compare, |line| {
        if !quiet {
            eprintln!("[{:6.1} s] {line}", started.elapsed().as_secs_f64());
        }
    })?;
    write_figures(&r, &out.join("figures"))?;
    let md = results_markdown(&r, "figures");
    crate::commands::write_file_atomic(&out.join("results.md"), md.as_bytes())
        .with_context(|| format!("writing {}", out.join("results.md").display()))?;
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::report::{mean_sse, running_mean};
    use super::runs::crossing;
    use super::*;

    #[test]
    fn experiment_runs_end_to_end_and_writes_its_report() {
        let dir = tempfile::tempdir().unwrap();
        // The comparison has its own tests (compare.rs).
        let r = run(dir.path(), 10.0, 2, compare::Scope::Off, true).unwrap();
        // Fig. 4: the hysteresis — 15 µm from the top takes a lower duty than from below.
        let m = &r.fig4.moves;
        assert!(m[2].1 < m[0].1 - 0.1, "{m:?}");
        // Fig. 5: the two branches need different duties for 10 µm.
        assert!(r.fig5.duty_at_10um[0] > r.fig5.duty_at_10um[1] + 0.1);
        assert_eq!(r.train.len(), 2);
        assert!(r.train.iter().all(|t| !t.sse.is_empty()));
        // The LFFC alone removes a good part of the PI's circle error.
        let c = |mode| r.circle.iter().find(|c| c.mode == mode).unwrap();
        for axis in 0..2 {
            assert!(c(Mode::PiLffc).max_error_um[axis] < c(Mode::Pi).max_error_um[axis]);
        }
        // Training helps: 10 s of (simulated) training with this seed take the NN's circle
        // error well below the LFFC's alone (max -33% / -37%, RMS -56% / -47% at the time of
        // writing; an NN that learnt nothing adds nothing to the LFFC).
        let (lffc, nn) = (c(Mode::PiLffc), c(Mode::PiNn));
        assert_eq!(nn.trained_s.map(f64::round), Some(10.0), "{nn:?}");
        for axis in 0..2 {
            assert!(
                nn.max_error_um[axis] < 0.85 * lffc.max_error_um[axis],
                "axis {axis}: pi-nn max error {:?} vs pi-lffc {:?}",
                nn.max_error_um,
                lffc.max_error_um
            );
            assert!(
                nn.rms_error_um[axis] < 0.75 * lffc.rms_error_um[axis],
                "axis {axis}: pi-nn RMS error {:?} vs pi-lffc {:?}",
                nn.rms_error_um,
                lffc.rms_error_um
            );
        }
        // The circle's measured window (the XY figure's revolutions) is the one the stage
        // measured: the errors of the kept trace within it have the stage's RMS.
        for c in &r.circle {
            let (from, to) = c.measured_s;
            assert!(
                ((to - from) - CIRCLE_CYCLES / CIRCLE_FREQ_HZ).abs() < 1e-9,
                "{from} {to}"
            );
            let inside: Vec<_> = c.error.iter().filter(|e| e.0 >= from && e.0 < to).collect();
            for axis in 0..2 {
                let ms = inside.iter().map(|e| [e.1, e.2][axis].powi(2)).sum::<f64>()
                    / inside.len() as f64;
                let ratio = ms.sqrt() / c.rms_error_um[axis];
                assert!((ratio - 1.0).abs() < 0.05, "{}: {ratio}", c.mode);
            }
        }
        // The step responses: every mode with shaping off and on, every step in the table.
        assert_eq!(r.steps.len(), 3 * 2 * 3, "{:?}", r.steps.len());
        for run in &r.steps {
            // A step up that faults or does not settle (or whose start was not reached)
            // skips its step down.
            let skipped = run
                .steps
                .iter()
                .filter(|s| s.up && (s.faulted || s.axis.iter().any(|a| a.settle_s.is_none())))
                .count();
            assert_eq!(
                run.steps.len() + skipped,
                2 * steps::plan(&StageConfig::default()).len()
            );
        }
        assert_eq!(r.steps_trained_s.round(), 10.0);
        // The raster scans: 4 modes × 3 rates and 2 × 2 learning scans, each finished with a
        // row per line, faulted or refused.
        assert_eq!(r.scans.len(), 16);
        for s in &r.scans {
            if s.fault.is_none() && s.refused.is_none() {
                assert_eq!(s.lines.len(), scans::SCAN_LINES as usize, "{s:?}");
                assert!(s.rms_error_um[0] <= s.max_error_um[0]);
            }
        }
        let md = std::fs::read_to_string(dir.path().join("results.md")).unwrap();
        // The encoder count is the plant's: the report quotes it and judges by it.
        let count_um = pas_plant::sim::SimConfig::default().x.encoder.resolution_um;
        assert_eq!(r.resolution_um, count_um);
        assert!(md.contains(&format!("({count_um} µm counts)")), "{md}");
        let step_rows = md
            .lines()
            .filter(|l| l.contains(" | off | ") || l.contains(" | zvd | "))
            .count();
        assert_eq!(step_rows, 3 * 2 * 3 * steps::STEP_SIZES_UM.len(), "{md}");
        for section in [
            "Fig. 4",
            "Fig. 5",
            "Fig. 7",
            "Figs. 9–10",
            "Figs. 11–12",
            "Step responses",
            "Raster scans",
        ] {
            assert!(md.contains(&format!("## {section}")), "{section}");
        }
        for f in [
            "fig4_open_loop_ptp.png",
            "fig5_lffc_vs_plant.png",
            "fig7_sse.png",
            "fig9_ptp_x.png",
            "fig10_ptp_y.png",
            "fig11_circle_x.png",
            "fig12_circle_y.png",
            steps::FIGURE_FILE,
            steps::ERROR_FIGURE_FILE,
            report::CIRCLE_XY_FILE,
        ] {
            assert!(md.contains(f), "{f} not linked");
            assert!(dir.path().join("figures").join(f).is_file(), "{f}");
        }
        // Given a count smaller than every overshoot, the same runs are reported in it and
        // judged by it: no mode stays within one count.
        let mut r = r;
        let smallest_overshoot_um = r
            .ptp
            .iter()
            .flat_map(|p| p.max_overshoot_um)
            .fold(f64::INFINITY, f64::min);
        assert!(smallest_overshoot_um > 0.0, "{smallest_overshoot_um}");
        r.resolution_um = smallest_overshoot_um / 2.0;
        let md_small = results_markdown(&r, "figures");
        for quoted in [
            format!("the encoder ({} µm counts)", r.resolution_um),
            format!("two encoder counts ({} µm)", 2.0 * r.resolution_um),
            format!("within 1 count ({} µm)?", r.resolution_um),
        ] {
            assert!(md_small.contains(&quoted), "{quoted}");
        }
        assert_eq!(
            md_small.matches(" | no | ").count(),
            r.ptp.len(),
            "{md_small}"
        );
    }

    #[test]
    fn running_mean_and_mean_sse() {
        assert_eq!(
            running_mean(&[1.0, 3.0, 5.0, 7.0], 2),
            vec![1.0, 2.0, 4.0, 6.0]
        );
        assert_eq!(mean_sse(&[(0.0, 1.0, 2.0), (1.0, 3.0, 4.0)]), (2.0, 3.0));
    }

    #[test]
    fn crossing_interpolates() {
        let tr = [(0.0, 0.0), (1.0, 10.0), (2.0, 20.0)];
        assert_eq!(crossing(&tr, 5.0, true), Some(0.5));
        assert_eq!(crossing(&tr, 1.5, false), Some(15.0));
        assert_eq!(crossing(&tr, 30.0, true), None);
    }

    #[test]
    fn open_loop_ramp_reaches_its_target_and_shows_hysteresis() {
        let cfg = StageConfig::default();
        let mut b = Bench::new(&cfg, 3);
        b.run_for(0.05, |_| {});
        let mut tr = Vec::new();
        let up = b.open_loop_to(0, 12.0, 0.05, &mut tr).unwrap();
        assert!(b.position_um()[0] >= 11.5, "{:?}", b.position_um());
        b.open_loop_to(0, 16.0, 0.05, &mut tr).unwrap();
        let down = b.open_loop_to(0, 12.0, 0.05, &mut tr).unwrap();
        // The descending branch holds 12 µm at a lower duty than the ascending one.
        assert!(down < up - 0.05, "up {up}, down {down}");
        assert!(tr.iter().all(|(d, _)| (0.0..=1.0).contains(d)));
    }
}
