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
//! | [`fig7`] | Fig. 7 | online training (the trainer of `pas_core::train`, as the daemon runs it) with two 2-input NNs and with one 4-input NN, SSE (eqs 18–19) over time |
//! | [`fig9_10`] | Figs. 9–10 | PTP moves over the workspace on both axes with `pi` and `pi-nn`, same gains |
//! | [`fig11_12`] | Figs. 11–12 | circle r = 7.5 µm at 2 Hz around the workspace centre with `pi`, `pi-lffc` and `pi-nn` |
//!
//! Choices where the paper is vague: the open-loop "PTP moves" of Figs. 4–5 ramp the duty at
//! [`OPEN_LOOP_RAMP_DUTY_PER_S`] (slow enough that the mode and the driver filter play no part;
//! creep adds a little during each hold) and stop at the first encoder reading at or beyond the
//! target. The trained compensator of Figs. 9–12 is the two-NN one from Fig. 7 (the paper's
//! choice), used on the same simulated stage right after its training.

use crate::figure::{self, Figure, Panel, Series};
use anyhow::{anyhow, bail, Context, Result};
use pas_core::compensator::NnVariant;
use pas_core::stage::{Command, Stage, StageConfig, StageEvent, Tick, Trajectory};
use pas_core::{Axes, Mode};
use pas_plant::sim::{SimConfig, SimPlant};
use pas_plant::Plant;
use std::fmt::Write as _;
use std::path::Path;

/// Control rate of the experiments, Hz (the daemon's default).
pub const RATE_HZ: f64 = 10_000.0;

/// Duty ramp rate of the open-loop moves of Figs. 4–5, duty per second.
pub const OPEN_LOOP_RAMP_DUTY_PER_S: f64 = 0.05;

/// One encoder count, µm (paper section 1).
pub const ENCODER_COUNT_UM: f64 = 0.061;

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

/// The simulated stage and its controller, stepped in simulated time.
pub struct Bench {
    stage: Stage,
    plant: SimPlant,
    dt_s: f64,
    ticks: u64,
    last: Axes<f64>,
}

impl Bench {
    /// A bench with the default (calibrated) simulator and `cfg`.
    pub fn new(cfg: &StageConfig, seed: u64) -> Bench {
        let dt_s = 1.0 / RATE_HZ;
        Bench {
            stage: Stage::new(cfg, seed),
            plant: SimPlant::new(&SimConfig::default(), dt_s, seed),
            dt_s,
            ticks: 0,
            last: [0.0; 2],
        }
    }

    /// Simulated time, s.
    pub fn t_s(&self) -> f64 {
        self.ticks as f64 * self.dt_s
    }

    /// The last measured position, µm.
    pub fn position_um(&self) -> Axes<f64> {
        self.last
    }

    /// The simulator's noise-free, unquantized position, µm.
    pub fn true_position_um(&self) -> Axes<f64> {
        self.plant.true_position_um()
    }

    /// The stage.
    pub fn stage(&self) -> &Stage {
        &self.stage
    }

    /// Applies a command; a refusal is an error naming its code.
    pub fn apply(&mut self, cmd: Command) -> Result<()> {
        let name = format!("{cmd:?}");
        self.stage
            .apply(cmd)
            .map_err(|e| anyhow!("stage refused {name}: {}: {e}", e.code()))
    }

    /// One control period: read the plant, tick the stage, write the plant.
    pub fn tick(&mut self) -> Tick {
        let measured = self.plant.read_positions().ok();
        if let Some(m) = measured {
            self.last = m;
        }
        let tick = self.stage.tick(measured, self.dt_s);
        // A write error would latch a fault in the daemon; the simulator does not fail.
        let _ = self.plant.write_duties(tick.duty);
        self.ticks += 1;
        tick
    }

    /// Runs `seconds` of ticks, calling `f` on each.
    pub fn run_for(&mut self, seconds: f64, mut f: impl FnMut(&Tick)) {
        let n = (seconds * RATE_HZ).round() as u64;
        for _ in 0..n {
            let t = self.tick();
            f(&t);
        }
    }

    /// Runs until `f` returns true or `max_s` passes; returns whether `f` did.
    pub fn run_until(&mut self, max_s: f64, mut f: impl FnMut(&Tick) -> bool) -> bool {
        let n = (max_s * RATE_HZ).round() as u64;
        for _ in 0..n {
            let t = self.tick();
            if f(&t) {
                return true;
            }
        }
        false
    }

    /// Measures the LFFC boundary pairs on the plant (the stage's `Calibrate`, paper
    /// section 2) and returns them.
    pub fn calibrate(&mut self) -> Result<Axes<pas_core::lffc::LffcConfig>> {
        self.apply(Command::Calibrate)?;
        let mut lffc = None;
        self.run_until(120.0, |t| {
            if let Some(StageEvent::CalibrationDone { lffc: l, .. }) = t.event {
                lffc = Some(l);
                true
            } else {
                false
            }
        });
        lffc.context("calibration did not finish within 120 s")
    }

    /// A fresh bench with the LFFC calibrated: the starting point of every closed-loop
    /// experiment (as in `examples/train_study.rs`).
    pub fn calibrated(cfg: &StageConfig, seed: u64) -> Result<Bench> {
        let mut b = Bench::new(cfg, seed);
        b.calibrate()?;
        Ok(b)
    }

    /// Moves (servo on in the current mode) and waits for `MoveSettled` (at most `max_s`).
    pub fn move_to(&mut self, target_um: Axes<f64>, max_s: f64) -> Result<()> {
        self.apply(Command::Move {
            target_um: [Some(target_um[0]), Some(target_um[1])],
        })?;
        if !self.run_until(max_s, |t| matches!(t.event, Some(StageEvent::MoveSettled))) {
            bail!("move to {target_um:?} did not settle within {max_s} s");
        }
        Ok(())
    }

    /// Ramps the duty of `axis` open loop at [`OPEN_LOOP_RAMP_DUTY_PER_S`] towards
    /// `target_um` until the encoder reaches it (or the duty saturates), then holds for
    /// `hold_s`. Records (duty, position) of that axis every tick into `trace`. Returns the
    /// duty at arrival.
    pub fn open_loop_to(
        &mut self,
        axis: usize,
        target_um: f64,
        hold_s: f64,
        trace: &mut Vec<(f64, f64)>,
    ) -> Result<f64> {
        let mut duty = self.stage.status().duty;
        let up = target_um > self.last[axis];
        let step = OPEN_LOOP_RAMP_DUTY_PER_S * self.dt_s * if up { 1.0 } else { -1.0 };
        let max_ticks = (2.0 / OPEN_LOOP_RAMP_DUTY_PER_S * RATE_HZ) as u64;
        let mut arrived = false;
        for _ in 0..max_ticks {
            let p = self.last[axis];
            if (up && p >= target_um) || (!up && p <= target_um) {
                arrived = true;
                break;
            }
            if (up && duty[axis] >= 1.0) || (!up && duty[axis] <= 0.0) {
                break;
            }
            duty[axis] = (duty[axis] + step).clamp(0.0, 1.0);
            self.apply(Command::Drive { duty })?;
            let t = self.tick();
            trace.push((t.sample.duty[axis], t.sample.position_um[axis]));
        }
        if !arrived && !(0.0..=1.0).contains(&duty[axis]) {
            bail!("open-loop ramp to {target_um} µm did not finish");
        }
        let at = duty[axis];
        let mut k = 0u64;
        self.run_for(hold_s, |t| {
            k += 1;
            if k.is_multiple_of(FIGURE_DECIMATION) {
                trace.push((t.sample.duty[axis], t.sample.position_um[axis]));
            }
        });
        Ok(at)
    }
}

/// Results of Fig. 4.
#[derive(Debug, Clone)]
pub struct Fig4 {
    /// (target µm, duty at arrival, position after the hold µm) per move.
    pub moves: Vec<(f64, f64, f64)>,
    /// (duty, position µm) along all moves, X axis.
    pub trace: Vec<(f64, f64)>,
}

/// Fig. 4: six open-loop PTP moves of X, 0→15→30→15→10→15 µm.
pub fn fig4(cfg: &StageConfig, seed: u64) -> Result<Fig4> {
    let mut b = Bench::new(cfg, seed);
    b.run_for(0.1, |_| {});
    let mut trace = Vec::new();
    let mut moves = Vec::new();
    for target in [15.0, 30.0, 15.0, 10.0, 15.0] {
        let duty = b.open_loop_to(0, target, 0.5, &mut trace)?;
        moves.push((target, duty, b.position_um()[0]));
    }
    // The sixth "move" of the paper's figure is the return to 0 µm.
    let duty = b.open_loop_to(0, 0.0, 0.5, &mut trace)?;
    moves.push((0.0, duty, b.position_um()[0]));
    Ok(Fig4 { moves, trace })
}

/// Results of Fig. 5.
#[derive(Debug, Clone)]
pub struct Fig5 {
    /// The calibrated LFFC boundary pairs of X.
    pub lffc: pas_core::lffc::LffcConfig,
    /// The calibrated LFFC duty for 10 µm, X axis.
    pub lffc_duty_10um: f64,
    /// The LFFC line (duty vs position) over the workspace.
    pub lffc_line: Vec<(f64, f64)>,
    /// Trajectory 1 (2 → 16 µm), (duty, position).
    pub traj1: Vec<(f64, f64)>,
    /// Trajectory 2 (16 → 2 µm), (duty, position).
    pub traj2: Vec<(f64, f64)>,
    /// Duty at which trajectory 1 / 2 reaches 10 µm.
    pub duty_at_10um: [f64; 2],
    /// Position where the LFFC duty for 10 µm lands on trajectory 1 / 2, µm.
    pub lffc_position_on_branch_um: [f64; 2],
    /// Position at the paper's LFFC duty for 10 µm ([`PAPER_LFFC_DUTY_10UM`]) on trajectory
    /// 1 / 2, µm.
    pub paper_duty_position_on_branch_um: [f64; 2],
    /// Position after applying the LFFC duty for 10 µm from 2 µm / from 16 µm and holding
    /// 1 s, µm.
    pub lffc_hold_position_um: [f64; 2],
}

/// The first point of `trace` at which `key` crosses `level`, linearly interpolated, as the
/// other coordinate.
fn crossing(trace: &[(f64, f64)], level: f64, key_is_position: bool) -> Option<f64> {
    let k = |p: &(f64, f64)| if key_is_position { p.1 } else { p.0 };
    let o = |p: &(f64, f64)| if key_is_position { p.0 } else { p.1 };
    trace.windows(2).find_map(|w| {
        let (a, b) = (k(&w[0]) - level, k(&w[1]) - level);
        if a == 0.0 {
            Some(o(&w[0]))
        } else if a * b < 0.0 || b == 0.0 {
            let f = a / (a - b);
            Some(o(&w[0]) + f * (o(&w[1]) - o(&w[0])))
        } else {
            None
        }
    })
}

/// Fig. 5: the calibrated LFFC against the plant's branches 2 ↔ 16 µm (X).
pub fn fig5(cfg: &StageConfig, seed: u64) -> Result<Fig5> {
    let mut b = Bench::new(cfg, seed);
    let lffc = b.calibrate()?[0];
    let lffc_duty_10um = lffc.output(10.0);
    let ws = cfg.workspace;
    let lffc_line = (0..=50)
        .map(|k| {
            let x = ws.min_um[0] + (ws.max_um[0] - ws.min_um[0]) * k as f64 / 50.0;
            (lffc.output(x), x)
        })
        .collect();

    let mut scratch = Vec::new();
    b.open_loop_to(0, 16.0, 0.3, &mut scratch)?;
    b.open_loop_to(0, 2.0, 0.3, &mut scratch)?;
    let mut traj1 = Vec::new();
    b.open_loop_to(0, 16.0, 0.3, &mut traj1)?;
    let mut traj2 = Vec::new();
    b.open_loop_to(0, 2.0, 0.3, &mut traj2)?;
    let duty_at_10um = [
        crossing(&traj1, 10.0, true).context("trajectory 1 never reached 10 µm")?,
        crossing(&traj2, 10.0, true).context("trajectory 2 never reached 10 µm")?,
    ];
    let lffc_position_on_branch_um = [
        crossing(&traj1, lffc_duty_10um, false).unwrap_or(f64::NAN),
        crossing(&traj2, lffc_duty_10um, false).unwrap_or(f64::NAN),
    ];
    let paper_duty_position_on_branch_um = [
        crossing(&traj1, PAPER_LFFC_DUTY_10UM, false).unwrap_or(f64::NAN),
        crossing(&traj2, PAPER_LFFC_DUTY_10UM, false).unwrap_or(f64::NAN),
    ];

    // The LFFC duty for 10 µm applied from 2 µm (approached from above: the end of
    // trajectory 2) and from 16 µm (approached from below).
    let hold = |b: &mut Bench| -> Result<f64> {
        let mut duty = b.stage().status().duty;
        duty[0] = lffc_duty_10um;
        b.apply(Command::Drive { duty })?;
        b.run_for(1.0, |_| {});
        Ok(b.position_um()[0])
    };
    let from_below = hold(&mut b)?;
    b.open_loop_to(0, 16.0, 0.3, &mut scratch)?;
    let from_above = hold(&mut b)?;
    Ok(Fig5 {
        lffc,
        lffc_duty_10um,
        lffc_line,
        traj1,
        traj2,
        duty_at_10um,
        lffc_position_on_branch_um,
        paper_duty_position_on_branch_um,
        lffc_hold_position_um: [from_below, from_above],
    })
}

/// One training run of Fig. 7.
pub struct TrainRun {
    /// NN layout.
    pub variant: NnVariant,
    /// (elapsed s, SSE x, SSE y) per report.
    pub sse: Vec<(f64, f64, f64)>,
    /// Why the training stopped (debug name).
    pub reason: String,
    /// Measurements at the end.
    pub measurements: u64,
    /// Plant time the training ran, s.
    pub elapsed_s: f64,
    /// The bench after training (the trained stage, for Figs. 9–12).
    pub bench: Bench,
}

/// Trains the NN of a fresh bench with `variant` for `budget_s` of simulated time.
pub fn train(cfg: &StageConfig, variant: NnVariant, budget_s: f64, seed: u64) -> Result<TrainRun> {
    let mut cfg = cfg.clone();
    cfg.nn.variant = variant;
    let mut b = Bench::calibrated(&cfg, seed)?;
    b.apply(Command::StartTraining {
        axes: [true, true],
        budget_s,
    })?;
    let mut sse = Vec::new();
    let mut reason = None;
    let mut measurements = 0;
    let t0 = b.t_s();
    b.run_until(budget_s + 30.0, |t| match t.event {
        Some(StageEvent::TrainProgress(p)) => {
            sse.push((p.elapsed_s, p.sse[0], p.sse[1]));
            measurements = p.measurements;
            false
        }
        Some(StageEvent::TrainDone { reason: r, .. }) => {
            reason = Some(format!("{r:?}"));
            true
        }
        _ => false,
    });
    let reason = reason.context("training did not end within its budget + 30 s")?;
    let elapsed_s = b.t_s() - t0;
    Ok(TrainRun {
        elapsed_s,
        variant,
        sse,
        reason,
        measurements,
        bench: b,
    })
}

/// The workspace centre, µm.
pub fn centre(cfg: &StageConfig) -> Axes<f64> {
    let ws = cfg.workspace;
    [
        0.5 * (ws.min_um[0] + ws.max_um[0]),
        0.5 * (ws.min_um[1] + ws.max_um[1]),
    ]
}

/// PTP targets of Figs. 9–10 (X, Y), each held [`PTP_HOLD_S`]: steps up and down, large and
/// small, across the workspace.
pub const PTP_TARGETS_UM: [Axes<f64>; 6] = [
    [5.0, 12.0],
    [10.0, 4.0],
    [15.0, 9.0],
    [3.0, 16.0],
    [12.0, 6.0],
    [8.0, 10.0],
];
/// Hold time of each PTP target, s (longer than the default move profile takes for 12 µm).
pub const PTP_HOLD_S: f64 = 1.5;

/// PTP responses in one mode.
#[derive(Debug, Clone)]
pub struct PtpRun {
    /// Mode.
    pub mode: Mode,
    /// (t s, reference, position) per axis, decimated.
    pub trace: [Vec<(f64, f64, f64)>; 2],
    /// Largest overshoot per axis over all steps, µm (beyond the target in the direction of
    /// the move; 0 if none).
    pub max_overshoot_um: Axes<f64>,
    /// Longest time to get and stay within two encoder counts of the target, per axis, s,
    /// counted from the command.
    pub max_settle_s: Axes<f64>,
    /// Longest time the shaped reference took to reach the target, per axis, s.
    pub max_profile_s: Axes<f64>,
    /// Longest time from the reference reaching the target to staying within two encoder
    /// counts, per axis, s (0 if the position was already there).
    pub max_settle_after_profile_s: Axes<f64>,
}

/// Runs the PTP sequence in `mode` on `b`.
pub fn ptp(b: &mut Bench, mode: Mode) -> Result<PtpRun> {
    b.apply(Command::SetMode(mode))?;
    b.apply(Command::Servo(true))?;
    b.move_to([9.0, 9.0], 5.0)?;
    b.run_for(0.3, |_| {});
    let mut trace = [Vec::new(), Vec::new()];
    let mut max_overshoot_um = [0.0f64; 2];
    let mut max_settle_s = [0.0f64; 2];
    let mut max_profile_s = [0.0f64; 2];
    let mut max_settle_after_profile_s = [0.0f64; 2];
    let t0 = b.t_s();
    let mut from = b.position_um();
    for target in PTP_TARGETS_UM {
        b.apply(Command::Move {
            target_um: [Some(target[0]), Some(target[1])],
        })?;
        let step_t0 = b.t_s();
        let mut last_outside = [step_t0; 2];
        let mut profile_done: Axes<Option<f64>> = [None; 2];
        let n = (PTP_HOLD_S * RATE_HZ).round() as u64;
        for k in 1..=n {
            let t = b.tick();
            let now = step_t0 + k as f64 / RATE_HZ;
            // Overshoot and settling on the simulator's true position: the encoder's
            // quantization and read noise would otherwise count as overshoot.
            let true_um = b.true_position_um();
            for axis in 0..2 {
                let p = true_um[axis];
                let dir = (target[axis] - from[axis]).signum();
                let over = (p - target[axis]) * dir;
                if over > max_overshoot_um[axis] {
                    max_overshoot_um[axis] = over;
                }
                if (p - target[axis]).abs() > 2.0 * ENCODER_COUNT_UM {
                    last_outside[axis] = now;
                }
                if profile_done[axis].is_none()
                    && (t.sample.reference_um[axis] - target[axis]).abs() < 1e-9
                {
                    profile_done[axis] = Some(now);
                }
                if k.is_multiple_of(FIGURE_DECIMATION) {
                    trace[axis].push((
                        now - t0,
                        t.sample.reference_um[axis],
                        t.sample.position_um[axis],
                    ));
                }
            }
        }
        for axis in 0..2 {
            max_settle_s[axis] = max_settle_s[axis].max(last_outside[axis] - step_t0);
            let done = profile_done[axis].unwrap_or(step_t0 + PTP_HOLD_S);
            max_profile_s[axis] = max_profile_s[axis].max(done - step_t0);
            max_settle_after_profile_s[axis] =
                max_settle_after_profile_s[axis].max((last_outside[axis] - done).max(0.0));
        }
        from = target;
    }
    Ok(PtpRun {
        mode,
        trace,
        max_overshoot_um,
        max_settle_s,
        max_profile_s,
        max_settle_after_profile_s,
    })
}

/// Circle tracking in one mode.
#[derive(Debug, Clone)]
pub struct CircleRun {
    /// Mode.
    pub mode: Mode,
    /// Plant time the NN was trained before this run, s (`None`: no NN in this mode).
    pub trained_s: Option<f64>,
    /// Max |error| per axis over the measured revolutions, µm (the stage's `TrackDone`).
    pub max_error_um: Axes<f64>,
    /// RMS error per axis, µm.
    pub rms_error_um: Axes<f64>,
    /// (t s, error x, error y), decimated, from the start of the track command.
    pub error: Vec<(f64, f64, f64)>,
}

/// The paper's circle in `mode` on `b`.
pub fn circle(b: &mut Bench, cfg: &StageConfig, mode: Mode) -> Result<CircleRun> {
    b.apply(Command::SetMode(mode))?;
    let c = centre(cfg);
    b.apply(Command::Track(Trajectory::Circle {
        radius_um: CIRCLE_RADIUS_UM,
        freq_hz: CIRCLE_FREQ_HZ,
        center_um: c,
        cycles: CIRCLE_CYCLES,
    }))?;
    let mut error = Vec::new();
    let mut done = None;
    let mut k = 0u64;
    let max_s = 2.0 * CIRCLE_CYCLES / CIRCLE_FREQ_HZ + 10.0;
    b.run_until(max_s, |t| {
        k += 1;
        if k.is_multiple_of(FIGURE_DECIMATION) {
            let e = [
                t.sample.reference_um[0] - t.sample.position_um[0],
                t.sample.reference_um[1] - t.sample.position_um[1],
            ];
            error.push((k as f64 / RATE_HZ, e[0], e[1]));
        }
        if let Some(StageEvent::TrackDone {
            max_error_um,
            rms_error_um,
        }) = t.event
        {
            done = Some((max_error_um, rms_error_um));
            true
        } else {
            false
        }
    });
    let (max_error_um, rms_error_um) =
        done.with_context(|| format!("circle in {mode} did not finish within {max_s} s"))?;
    Ok(CircleRun {
        mode,
        trained_s: None,
        max_error_um,
        rms_error_um,
        error,
    })
}

/// A training run of Fig. 7 without its bench.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    /// NN layout.
    pub variant: NnVariant,
    /// (elapsed s, SSE x, SSE y) per report.
    pub sse: Vec<(f64, f64, f64)>,
    /// Why the training stopped.
    pub reason: String,
    /// Measurements at the end.
    pub measurements: u64,
}

impl TrainRun {
    /// The run without its bench.
    pub fn summary(&self) -> TrainSummary {
        TrainSummary {
            variant: self.variant,
            sse: self.sse.clone(),
            reason: self.reason.clone(),
            measurements: self.measurements,
        }
    }
}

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
    /// Training budget, s.
    pub train_s: f64,
    /// Seed.
    pub seed: u64,
}

/// Runs every experiment. `progress` gets one line per finished step.
pub fn run_all(train_s: f64, seed: u64, mut progress: impl FnMut(&str)) -> Result<Results> {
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
    for mode in [Mode::Pi, Mode::PiLffc] {
        let mut b = Bench::calibrated(&cfg, seed)?;
        circles.push(circle(&mut b, &cfg, mode).with_context(|| format!("Figs. 11–12, {mode}"))?);
    }
    if train_s > PAPER_TRAIN_S {
        let mut short =
            train(&cfg, NnVariant::Two, PAPER_TRAIN_S, seed).context("60 s training")?;
        let mut c =
            circle(&mut short.bench, &cfg, Mode::PiNn).context("Figs. 11–12, pi-nn 60 s")?;
        c.trained_s = Some(short.elapsed_s);
        circles.push(c);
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
    Ok(Results {
        fig4,
        fig5,
        train: summaries,
        ptp: ptp_runs,
        circle: circles,
        train_s,
        seed,
    })
}

fn single(title: &str, x_label: &str, y_label: &str, series: Vec<Series>) -> Figure {
    Figure {
        title: String::new(),
        cols: 1,
        panels: vec![Panel {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            series,
        }],
    }
}

/// Reports averaged in the SSE plot and in the table's "early" / "late" columns: one report
/// (500 measurements, eqs 18–19) depends much on which five pairs it covered.
const SSE_SMOOTHING_REPORTS: usize = 10;

/// Trailing running mean over `window` values (shorter at the start).
fn running_mean(v: &[f64], window: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(v.len());
    let mut sum = 0.0;
    for (i, x) in v.iter().enumerate() {
        sum += x;
        if i >= window {
            sum -= v[i - window];
        }
        out.push(sum / (i + 1).min(window) as f64);
    }
    out
}

/// Mean of SSE x and y over `reports` (per axis).
fn mean_sse(reports: &[(f64, f64, f64)]) -> (f64, f64) {
    let n = reports.len().max(1) as f64;
    let (x, y) = reports
        .iter()
        .fold((0.0, 0.0), |(x, y), &(_, sx, sy)| (x + sx, y + sy));
    (x / n, y / n)
}

/// (duty, position) → (position, duty) for a duty-vs-displacement plot.
fn swap(v: &[(f64, f64)]) -> Vec<(f64, f64)> {
    v.iter().map(|&(d, p)| (p, d)).collect()
}

/// Draws every figure into `dir` and returns their file names.
pub fn write_figures(r: &Results, dir: &Path) -> Result<Vec<String>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut names = Vec::new();
    let mut draw = |name: &str, fig: Figure| -> Result<()> {
        figure::draw(&fig, &dir.join(name), FIG_SIZE)?;
        names.push(name.to_string());
        Ok(())
    };
    draw(
        "fig4_open_loop_ptp.png",
        single(
            "Fig. 4: six open-loop PTP moves, X (0→15→30→15→10→15→0 µm)",
            "displacement x [µm]",
            "PWM duty",
            vec![Series::new("", swap(&r.fig4.trace))],
        ),
    )?;
    draw(
        "fig5_lffc_vs_plant.png",
        single(
            "Fig. 5: LFFC (eq 1) vs the plant, X",
            "displacement x [µm]",
            "PWM duty",
            vec![
                Series::new("trajectory 1 (2→16 µm)", swap(&r.fig5.traj1)),
                Series::new("trajectory 2 (16→2 µm)", swap(&r.fig5.traj2)),
                Series::new("LFFC", swap(&r.fig5.lffc_line)),
            ],
        ),
    )?;
    let mut sse_series = Vec::new();
    for t in &r.train {
        let sse = &t.sse;
        let name = match t.variant {
            NnVariant::Two => "two NNs",
            NnVariant::One => "one NN",
        };
        for (axis, label) in ["x", "y"].iter().enumerate() {
            let values: Vec<f64> = sse.iter().map(|&(_, sx, sy)| [sx, sy][axis]).collect();
            let smooth = running_mean(&values, SSE_SMOOTHING_REPORTS);
            sse_series.push(Series::new(
                format!("{name}, SSE {label}"),
                sse.iter()
                    .zip(smooth)
                    .map(|(&(t, _, _), v)| (t, v.max(1e-12).log10()))
                    .collect(),
            ));
        }
    }
    draw(
        "fig7_sse.png",
        single(
            "Fig. 7: SSE during training (eqs 18–19; running mean of 10 reports)",
            "training time [s]",
            "log10(SSE / µm²)",
            sse_series,
        ),
    )?;
    for (axis, (fig, name)) in [("fig9_ptp_x.png", "X"), ("fig10_ptp_y.png", "Y")]
        .iter()
        .enumerate()
    {
        let mut series = Vec::new();
        if let Some(first) = r.ptp.first() {
            series.push(Series::new(
                "reference",
                first.trace[axis]
                    .iter()
                    .map(|&(t, rf, _)| (t, rf))
                    .collect(),
            ));
        }
        for run in &r.ptp {
            series.push(Series::new(
                run.mode.as_str(),
                run.trace[axis].iter().map(|&(t, _, p)| (t, p)).collect(),
            ));
        }
        draw(
            fig,
            single(
                &format!(
                    "Fig. {}: PTP responses, {name} (pi and pi-nn, same gains)",
                    9 + axis
                ),
                "t [s]",
                &format!("{} [µm]", name.to_lowercase()),
                series,
            ),
        )?;
    }
    for (axis, (fig, name)) in [("fig11_circle_x.png", "X"), ("fig12_circle_y.png", "Y")]
        .iter()
        .enumerate()
    {
        let series = r
            .circle
            .iter()
            .map(|c| {
                Series::new(
                    circle_label(c),
                    c.error
                        .iter()
                        .map(|&(t, ex, ey)| (t, [ex, ey][axis]))
                        .collect(),
                )
            })
            .collect();
        draw(
            fig,
            single(
                &format!(
                    "Fig. {}: circle r = 7.5 µm at 2 Hz, tracking error {name}",
                    11 + axis
                ),
                "t [s]",
                "reference − position [µm]",
                series,
            ),
        )?;
    }
    Ok(names)
}

fn circle_label(c: &CircleRun) -> String {
    match c.trained_s {
        Some(t) => format!("{} (trained {t:.0} s)", c.mode),
        None => c.mode.to_string(),
    }
}

fn pct(new: f64, base: f64) -> String {
    format!("{:+.0}%", 100.0 * (new - base) / base)
}

/// The `results.md` text. `figures_rel` is the figures' directory relative to results.md.
pub fn results_markdown(r: &Results, figures_rel: &str) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Results: the paper's experiments on the simulated stage\n"
    );
    let _ = writeln!(
        s,
        "Generated by `pas-cli experiment --out <dir> --train-s {} --seed {}`: the daemon's \
         controller (`pas_core::stage::Stage`) drives the calibrated simulator \
         (`pas_plant::sim::SimPlant`) at {} kHz in simulated time, with the default \
         configuration (the same PI gains in `pi`, `pi-lffc` and `pi-nn`). Numbers are from \
         the encoder (0.061 µm counts) unless said otherwise. Re-run the command to \
         reproduce them; the run is deterministic for a given seed.\n",
        r.train_s,
        r.seed,
        RATE_HZ / 1000.0
    );

    let _ = writeln!(s, "## Fig. 4 — hysteresis of X in open loop\n");
    let _ = writeln!(
        s,
        "Six PTP moves 0→15→30→15→10→15→0 µm, each an open-loop duty ramp at {} duty/s \
         stopped at the first encoder reading at the target, then held 0.5 s.\n",
        OPEN_LOOP_RAMP_DUTY_PER_S
    );
    let _ = writeln!(
        s,
        "| move | target [µm] | duty at arrival (ours) | duty (paper) | position after 0.5 s hold [µm] |"
    );
    let _ = writeln!(s, "| --- | --- | --- | --- | --- |");
    let paper = ["0.79", "—", "0.55", "—", "0.65", "—"];
    let mut prev = 0.0;
    for (k, (target, duty, pos)) in r.fig4.moves.iter().enumerate() {
        let _ = writeln!(
            s,
            "| {} | {prev:.0} → {target:.0} | {duty:.3} | {} | {pos:.2} |",
            k + 1,
            paper[k]
        );
        prev = *target;
    }
    let _ = writeln!(s, "\n![Fig. 4]({figures_rel}/fig4_open_loop_ptp.png)\n");

    let f5 = &r.fig5;
    let _ = writeln!(s, "## Fig. 5 — the LFFC against the plant (X)\n");
    let _ = writeln!(
        s,
        "The LFFC boundary pairs were measured by the stage's own `calibrate` (the duty that \
         holds each boundary under PI): X duty {:.3} at {:.1} µm and {:.3} at {:.1} µm. \
         Trajectory 1 is the open-loop branch 2→16 µm, trajectory 2 16→2 µm.\n",
        f5.lffc.dv_min, f5.lffc.b_min_um, f5.lffc.dv_max, f5.lffc.b_max_um
    );
    let _ = writeln!(s, "| quantity | ours | paper |");
    let _ = writeln!(s, "| --- | --- | --- |");
    let _ = writeln!(
        s,
        "| LFFC duty for 10 µm | {:.3} | 0.59 |",
        f5.lffc_duty_10um
    );
    let _ = writeln!(
        s,
        "| duty that holds 10 µm, trajectory 1 / 2 | {:.3} / {:.3} | 0.75 / 0.48 |",
        f5.duty_at_10um[0], f5.duty_at_10um[1]
    );
    let _ = writeln!(
        s,
        "| position at the LFFC duty on trajectory 1 / 2 [µm] | {:.2} / {:.2} | 6.4 / 13.8 |",
        f5.lffc_position_on_branch_um[0], f5.lffc_position_on_branch_um[1]
    );
    let _ = writeln!(
        s,
        "| position at duty 0.59 (the paper's LFFC value) on trajectory 1 / 2 [µm] | {:.2} / {:.2} | 6.4 / 13.8 |",
        f5.paper_duty_position_on_branch_um[0], f5.paper_duty_position_on_branch_um[1]
    );
    let _ = writeln!(
        s,
        "| our LFFC duty for 10 µm applied from 2 µm / from 16 µm, after 1 s [µm] | {:.2} / {:.2} | 6.4 / 13.8 |",
        f5.lffc_hold_position_um[0], f5.lffc_hold_position_um[1]
    );
    let _ = writeln!(s, "\n![Fig. 5]({figures_rel}/fig5_lffc_vs_plant.png)\n");

    let _ = writeln!(s, "## Fig. 7 — SSE during training\n");
    let _ = writeln!(
        s,
        "Online training as the daemon runs it (`pas_core::train`, default `TrainConfig`), \
         budget {} s of plant time per layout, both axes at once. SSE per eqs (18)–(19): the \
         sum of squared errors over 500 measurements.\n",
        r.train_s
    );
    let _ = writeln!(
        s,
        "| layout | SSE x / y, first {k} reports [µm²] | SSE x / y, last {k} reports [µm²] | change x / y | measurements | stopped because |",
        k = SSE_SMOOTHING_REPORTS
    );
    let _ = writeln!(s, "| --- | --- | --- | --- | --- | --- |");
    let mut late_sum = Vec::new();
    for t in &r.train {
        let (variant, sse, reason, m) = (t.variant, &t.sse, &t.reason, t.measurements);
        let k = SSE_SMOOTHING_REPORTS.min(sse.len());
        let early = mean_sse(&sse[..k]);
        let late = mean_sse(&sse[sse.len() - k..]);
        late_sum.push((variant, late.0 + late.1));
        let _ = writeln!(
            s,
            "| {} | {:.4} / {:.4} | {:.4} / {:.4} | {} / {} | {m} | {reason} |",
            variant.as_str(),
            early.0,
            early.1,
            late.0,
            late.1,
            pct(late.0, early.0),
            pct(late.1, early.1)
        );
    }
    if let [(va, a), (vb, b)] = late_sum[..] {
        let best = if a <= b { va } else { vb };
        let _ = writeln!(
            s,
            "\nThe paper chose two NNs because their SSE was lower than the single 4-input \
             net's. Here the late SSE summed over both axes is lower with `{}` ({:.4} vs \
             {:.4} µm²).\n",
            best.as_str(),
            a.min(b),
            a.max(b)
        );
    }
    let _ = writeln!(s, "![Fig. 7]({figures_rel}/fig7_sse.png)\n");

    let _ = writeln!(s, "## Figs. 9–10 — PTP responses over the workspace\n");
    let _ = writeln!(
        s,
        "Both axes step together through {} targets, each held {PTP_HOLD_S} s, with the \
         jerk-limited move profile; `pi` and `pi-nn` use the same PI gains. Overshoot is \
         measured beyond the target in the direction of the move; settling is the time to \
         get and stay within two encoder counts (0.122 µm); both on the simulator's true \
         (noise-free, unquantized) position, since encoder noise is not overshoot. The paper: `pi` overshoots on \
         some steps, `pi-nn` does not on any.\n",
        PTP_TARGETS_UM.len()
    );
    let _ = writeln!(
        s,
        "| mode | max overshoot x / y [µm] | within 1 count (0.061 µm)? | longest settling from the command x / y [s] | longest reference profile x / y [s] | longest settling after the profile x / y [s] |"
    );
    let _ = writeln!(s, "| --- | --- | --- | --- | --- | --- |");
    for p in &r.ptp {
        let within = p.max_overshoot_um.iter().all(|o| *o <= ENCODER_COUNT_UM);
        let _ = writeln!(
            s,
            "| {} | {:.3} / {:.3} | {} | {:.3} / {:.3} | {:.3} / {:.3} | {:.3} / {:.3} |",
            p.mode,
            p.max_overshoot_um[0],
            p.max_overshoot_um[1],
            if within { "yes" } else { "no" },
            p.max_settle_s[0],
            p.max_settle_s[1],
            p.max_profile_s[0],
            p.max_profile_s[1],
            p.max_settle_after_profile_s[0],
            p.max_settle_after_profile_s[1]
        );
    }
    let within = |m: Mode| {
        r.ptp
            .iter()
            .find(|p| p.mode == m)
            .map(|p| p.max_overshoot_um.iter().all(|o| *o <= ENCODER_COUNT_UM))
    };
    if within(Mode::Pi) == Some(true) && within(Mode::PiNn) == Some(true) {
        let _ = writeln!(
            s,
            "\nWith the jerk-limited move profile neither mode overshoots beyond one count: \
             unlike the paper's PI, ours follows a shaped reference, so the NN's benefit shows \
             in tracking (below) rather than in the step responses."
        );
    }
    let _ = writeln!(
        s,
        "\n![Fig. 9]({figures_rel}/fig9_ptp_x.png)\n![Fig. 10]({figures_rel}/fig10_ptp_y.png)\n"
    );

    let _ = writeln!(s, "## Figs. 11–12 — circle tracking, r = 7.5 µm at 2 Hz\n");
    let _ = writeln!(
        s,
        "Centred in the workspace, {CIRCLE_CYCLES} measured revolutions (after the \
         trajectory's lead-in), errors = reference − encoder position. The paper reports a \
         20% lower maximum error with the NN than with PI alone.\n"
    );
    let _ = writeln!(
        s,
        "| mode | max error x [µm] | max error y [µm] | RMS x [µm] | RMS y [µm] | max vs pi x / y | RMS vs pi x / y |"
    );
    let _ = writeln!(s, "| --- | --- | --- | --- | --- | --- | --- |");
    let base = r.circle.iter().find(|c| c.mode == Mode::Pi);
    for c in &r.circle {
        let (mx, rx) = match base {
            Some(b) => (
                format!(
                    "{} / {}",
                    pct(c.max_error_um[0], b.max_error_um[0]),
                    pct(c.max_error_um[1], b.max_error_um[1])
                ),
                format!(
                    "{} / {}",
                    pct(c.rms_error_um[0], b.rms_error_um[0]),
                    pct(c.rms_error_um[1], b.rms_error_um[1])
                ),
            ),
            None => ("—".into(), "—".into()),
        };
        let _ = writeln!(
            s,
            "| {} | {:.3} | {:.3} | {:.3} | {:.3} | {mx} | {rx} |",
            circle_label(c),
            c.max_error_um[0],
            c.max_error_um[1],
            c.rms_error_um[0],
            c.rms_error_um[1]
        );
    }
    let _ = writeln!(
        s,
        "\n![Fig. 11]({figures_rel}/fig11_circle_x.png)\n![Fig. 12]({figures_rel}/fig12_circle_y.png)"
    );
    s
}

/// `experiment --out DIR`: runs everything, writes `DIR/figures/*.png` and `DIR/results.md`.
pub fn run(out: &Path, train_s: f64, seed: u64, quiet: bool) -> Result<Results> {
    let started = std::time::Instant::now();
    let r = run_all(train_s, seed, |line| {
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
    use super::*;

    #[test]
    fn experiment_runs_end_to_end_and_writes_its_report() {
        let dir = tempfile::tempdir().unwrap();
        let r = run(dir.path(), 10.0, 2, true).unwrap();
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
        let md = std::fs::read_to_string(dir.path().join("results.md")).unwrap();
        for section in ["Fig. 4", "Fig. 5", "Fig. 7", "Figs. 9–10", "Figs. 11–12"] {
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
        ] {
            assert!(md.contains(f), "{f} not linked");
            assert!(dir.path().join("figures").join(f).is_file(), "{f}");
        }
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
