//! The experiments, one function each, on a fresh or a trained [`Bench`]: Fig. 4 (open-loop
//! PTP moves), Fig. 5 (LFFC against the plant), Fig. 7 (training), Figs. 9–10 (PTP responses)
//! and Figs. 11–12 (circle tracking).

use super::*;
use pas_core::stage::{Command, StageEvent, Trajectory};
use pas_core::Axes;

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
pub(super) fn crossing(trace: &[(f64, f64)], level: f64, key_is_position: bool) -> Option<f64> {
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
    train_bench(Bench::calibrated(&cfg, seed)?, variant, budget_s)
}

/// Trains the NN of `b` (calibrated, its configuration's NN layout `variant`, its weights as
/// they are) for `budget_s` of simulated time.
pub fn train_bench(mut b: Bench, variant: NnVariant, budget_s: f64) -> Result<TrainRun> {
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
    let settle_band_um = 2.0 * b.resolution_um();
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
                if (p - target[axis]).abs() > settle_band_um {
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

/// A tracked trajectory in one mode (the paper's circle of Figs. 11–12, or another: [`track`]).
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
    /// (reference, position) in the XY plane, µm, at the times of `error`.
    pub path_um: Vec<(Axes<f64>, Axes<f64>)>,
    /// The measured revolutions (the window of `max_error_um`, between the trajectory's
    /// rate ramps), s on the clock of `error`.
    pub measured_s: (f64, f64),
}

/// The paper's circle in `mode` on `b`.
pub fn circle(b: &mut Bench, cfg: &StageConfig, mode: Mode) -> Result<CircleRun> {
    let c = centre(cfg);
    let traj = Trajectory::Circle {
        radius_um: CIRCLE_RADIUS_UM,
        freq_hz: CIRCLE_FREQ_HZ,
        center_um: c,
        cycles: CIRCLE_CYCLES,
    };
    track(b, cfg, mode, Command::Track(traj))
}

/// A trajectory in `mode` on `b`: `cmd` is a `Track` or a `LearnTrack`. Ends at its
/// `TrackDone` (the errors over its measured periods, every tick's reference − encoder
/// position); a fault ends it with an error naming the fault.
pub fn track(b: &mut Bench, cfg: &StageConfig, mode: Mode, cmd: Command) -> Result<CircleRun> {
    let traj = match cmd {
        Command::Track(t) | Command::LearnTrack { traj: t, .. } => t,
        _ => anyhow::bail!("not a trajectory: {cmd:?}"),
    };
    let (freq_hz, cycles) = (traj.freq_hz(), traj.cycles());
    b.apply(Command::SetMode(mode))?;
    b.apply(Command::Servo(true))?;
    b.apply(cmd)?;
    let mut error = Vec::new();
    let mut path_um = Vec::new();
    let mut done = None;
    let mut fault = None;
    let mut k = 0u64;
    let max_s = (2.0 * cycles + 2.0 * cfg.profile.track_ramp_cycles) / freq_hz + 10.0;
    b.run_until(max_s, |t| {
        k += 1;
        if k.is_multiple_of(FIGURE_DECIMATION) {
            let e = [
                t.sample.reference_um[0] - t.sample.position_um[0],
                t.sample.reference_um[1] - t.sample.position_um[1],
            ];
            error.push((k as f64 / RATE_HZ, e[0], e[1]));
            path_um.push((t.sample.reference_um, t.sample.position_um));
        }
        match t.event {
            Some(StageEvent::TrackDone {
                max_error_um,
                rms_error_um,
            }) => {
                done = Some((max_error_um, rms_error_um));
                true
            }
            Some(StageEvent::Fault(f)) => {
                fault = Some(f);
                true
            }
            _ => false,
        }
    });
    if let Some(f) = fault {
        anyhow::bail!("fault {f} in {mode} at {:.3} s", k as f64 / RATE_HZ);
    }
    let (max_error_um, rms_error_um) =
        done.with_context(|| format!("track in {mode} did not finish within {max_s} s"))?;
    // The track ends with its rate's ramp-down, one `track_ramp_cycles` after the measured
    // periods.
    let end_s = k as f64 / RATE_HZ - cfg.profile.track_ramp_cycles / freq_hz;
    let measured_s = (end_s - cycles / freq_hz, end_s);
    Ok(CircleRun {
        mode,
        trained_s: None,
        max_error_um,
        rms_error_um,
        error,
        path_um,
        measured_s,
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
