//! The learn-track activity: a trajectory ([`super::tracking`]) run with a per-phase duty
//! correction ([`crate::ilc`]) added to the controller's output, refined after every measured
//! period (learning) or applied as it is (a correction learned before).
//!
//! Each measured period ends in a [`StageEvent::LearnCycle`] with its max and RMS error per
//! axis; the trajectory ends in `TrackDone` as a plain track does (the errors over all the
//! measured periods). While the trajectory ramps in and out the correction is scaled by the
//! phase's rate relative to its full rate, so it fades in and out with the motion; only
//! full-rate periods are learned from. The feedback learned from is the previous tick's, at
//! the previous tick's phase: the output it judges.
//!
//! Track learning's own settings ([`IlcConfig`]: `track_gain`, `track_lead_s`, `zero_mean`,
//! `max_step_duty`, `guard`; why each, measured, in [`crate::ilc`]): the activity lowers the
//! gain when a period's RMS error grows (the guard), and in the tick a period ends it moves
//! the new table's change at that phase out of the PI's integral (`integral_shift_duty`),
//! so the duty does not step. The stage runs it with the notch on the servo output when
//! `learn.notch` is set, and switches the notch back off when it ends.
//!
//! [`LearnedCorrection`] is what the stage keeps when a learning ends (or is stopped): the
//! table and what it is valid for — the trajectory (shape, size, centre and frequency; not
//! the number of cycles) and the mode it was learned in.

use super::tracking::TrackActivity;
use super::{Ctx, Step};
use crate::ilc::{
    Correction, IlcConfig, Learner, GUARD_MARGIN_UM, GUARD_MIN_GAIN_SHARE, GUARD_SHARE,
    TRACK_LOOP_LEAD_S,
};
use crate::setpoint::{ErrorStats, MoveLimits, Trajectory};
use crate::shaper::Shaper;
use crate::stage::StageEvent;
use crate::types::{Axes, Mode, AXES};

/// A learned correction and what it is valid for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LearnedCorrection {
    /// The trajectory it was learned on, with `cycles` set to 1 ([`LearnedCorrection::key`]).
    pub trajectory: Trajectory,
    /// The mode it was learned in (the feedforward it corrects).
    pub mode: Mode,
    /// Measured periods learned in total.
    pub periods: u64,
    /// The table.
    pub correction: Correction,
}

impl LearnedCorrection {
    /// `traj` with its number of cycles set to 1: what a correction is valid for.
    pub fn key(traj: &Trajectory) -> Trajectory {
        let mut t = *traj;
        match &mut t {
            Trajectory::Circle { cycles, .. } | Trajectory::Sine { cycles, .. } => *cycles = 1.0,
        }
        t
    }

    /// Whether this correction serves `traj` in `mode`.
    pub fn serves(&self, traj: &Trajectory, mode: Mode) -> bool {
        self.mode == mode && self.trajectory == LearnedCorrection::key(traj)
    }
}

/// A trajectory with a learned correction in progress.
#[derive(Debug, Clone, Copy)]
pub struct LearnActivity {
    track: TrackActivity,
    learner: Learner,
    /// Refine the correction (`false`: apply it as it is).
    learning: bool,
    mode: Mode,
    /// Periods learned before this run.
    periods_before: u64,
    /// Periods learned in this run.
    periods_learned: u64,
    /// The measured period in progress and its errors.
    period: Option<u64>,
    stats: ErrorStats,
    /// Phase of the previous tick when it lay in a measured period: its feedback is learned.
    observe_at: Option<f64>,
    /// The growth guard is on ([`IlcConfig::guard`]); the lowest gain it may set.
    guard: bool,
    min_gain: f64,
    /// RMS error per axis of the last measured period (the guard's reference).
    last_rms_um: Option<Axes<f64>>,
}

impl LearnActivity {
    /// `traj` from `from_um` (approach and ramps as [`TrackActivity::new`]), starting from
    /// `start` (a zero correction, or one learned before for this trajectory), learning with
    /// `cfg` when `learning`. `driver_lag_s` and `mode_hz` per axis give the lead's and the
    /// filter's defaults.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        traj: Trajectory,
        from_um: Axes<f64>,
        limits: &Axes<MoveLimits>,
        shapers: &Axes<Shaper>,
        ramp_cycles: f64,
        cfg: &IlcConfig,
        start: &LearnedCorrection,
        learning: bool,
        driver_lag_s: Axes<f64>,
        mode_hz: Axes<f64>,
    ) -> LearnActivity {
        let track = TrackActivity::new(traj, from_um, limits, shapers, ramp_cycles);
        let period_s = 1.0 / traj.freq_hz();
        // Track learning's lead: its own setting, else the driver lag plus the loop's delay.
        let lead_cfg = IlcConfig {
            lead_s: cfg.track_lead_s,
            ..*cfg
        };
        let default_lead_s = driver_lag_s.map(|l| l + TRACK_LOOP_LEAD_S);
        LearnActivity {
            track,
            learner: Learner::new(
                &lead_cfg,
                start.correction,
                period_s,
                default_lead_s,
                mode_hz,
            )
            .tuned(cfg.track_gain, cfg.zero_mean, cfg.max_step_duty),
            learning,
            mode: start.mode,
            periods_before: start.periods,
            periods_learned: 0,
            period: None,
            stats: ErrorStats::default(),
            observe_at: None,
            guard: cfg.guard,
            min_gain: cfg.track_gain * GUARD_MIN_GAIN_SHARE,
            last_rms_um: None,
        }
    }

    /// The learning gain in use (lowered by the growth guard).
    pub fn gain(&self) -> f64 {
        self.learner.gain()
    }

    /// Where the trajectory starts, µm.
    pub fn start_um(&self) -> Axes<f64> {
        self.track.start_um()
    }

    /// Whether the correction is being refined.
    pub fn learning(&self) -> bool {
        self.learning
    }

    /// The correction as it stands, with what it is valid for.
    pub fn learned(&self) -> LearnedCorrection {
        LearnedCorrection {
            trajectory: LearnedCorrection::key(&self.track.run().trajectory()),
            mode: self.mode,
            periods: self.periods_before + self.periods_learned,
            correction: *self.learner.correction(),
        }
    }

    /// One tick.
    pub fn advance(&mut self, ctx: &mut Ctx) -> Step {
        if let Some(theta) = self.observe_at.take() {
            if self.learning {
                self.learner.observe(theta, ctx.feedback_duty);
            }
        }
        let mut step = self.track.advance(ctx);
        let Some(t) = self.track.trajectory_time_s() else {
            return step;
        };
        let run = *self.track.run();
        let theta = run.phase(t);
        let rate = run.phase_rate(t);
        let scale = rate / run.full_rate_rad_per_s();
        for axis in 0..AXES {
            step.excitation_duty[axis] = self.learner.output(axis, theta, rate, scale);
        }
        let period = run.period_at(t);
        if period != self.period {
            if let Some(k) = self.period {
                step.event = Some(StageEvent::LearnCycle {
                    cycle: k + 1,
                    max_error_um: self.stats.max_um(),
                    rms_error_um: self.stats.rms_um(),
                    peak_correction_duty: [
                        self.learner.correction().peak(0),
                        self.learner.correction().peak(1),
                    ],
                });
                if self.learning {
                    let rms = self.stats.rms_um();
                    if let (true, Some(prev)) = (self.guard, self.last_rms_um) {
                        let grew = (0..AXES)
                            .any(|a| rms[a] > prev[a] * (1.0 + GUARD_SHARE) + GUARD_MARGIN_UM);
                        if grew {
                            let g = (0.5 * self.learner.gain()).max(self.min_gain);
                            self.learner.set_gain(g);
                        }
                    }
                    self.last_rms_um = Some(rms);
                    self.learner.end_period();
                    self.periods_learned += 1;
                    // The new table takes over from this tick: what it adds at this phase
                    // the PI's integral held until now, so it leaves the integral.
                    for axis in 0..AXES {
                        let new = self.learner.output(axis, theta, rate, scale);
                        step.integral_shift_duty[axis] = step.excitation_duty[axis] - new;
                        step.excitation_duty[axis] = new;
                    }
                }
            }
            self.stats = ErrorStats::default();
            self.period = period;
        }
        if period.is_some() {
            let mut e = [0.0; AXES];
            for axis in 0..AXES {
                e[axis] = step.reference_um[axis] - ctx.position_um[axis];
            }
            self.stats.add(e);
            self.observe_at = Some(theta);
        }
        step
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ilc::bins_for;
    use crate::stage::activity::testkit::{TestPlant, DT};

    fn circle(cycles: f64) -> Trajectory {
        Trajectory::Circle {
            radius_um: 4.0,
            freq_hz: 5.0,
            center_um: [9.0, 9.0],
            cycles,
        }
    }

    fn zero(traj: &Trajectory) -> LearnedCorrection {
        LearnedCorrection {
            trajectory: LearnedCorrection::key(traj),
            mode: Mode::PiLffc,
            periods: 0,
            correction: Correction::zero(bins_for(1.0 / traj.freq_hz(), DT)),
        }
    }

    #[test]
    fn a_key_ignores_the_cycles_only() {
        let l = zero(&circle(3.0));
        assert!(l.serves(&circle(10.0), Mode::PiLffc));
        assert!(!l.serves(&circle(10.0), Mode::Pi));
        let mut other = circle(3.0);
        if let Trajectory::Circle { freq_hz, .. } = &mut other {
            *freq_hz = 5.5;
        }
        assert!(!l.serves(&other, Mode::PiLffc));
    }

    /// The test plant does not use the duty: a constant feedback of 0.01 duty is learned as
    /// `gain · 0.01` per period (the mean kept), reported once per measured period, and the
    /// correction is added to the duty (scaled by the ramps).
    #[test]
    fn each_period_reports_and_learns_the_feedback() {
        let traj = circle(4.0);
        let mut plant = TestPlant::at([5.0, 9.0]);
        let cfg = IlcConfig {
            track_gain: 0.5,
            zero_mean: false,
            ..IlcConfig::default()
        };
        let mut a = LearnActivity::new(
            traj,
            [5.0, 9.0],
            &[MoveLimits::GENTLE; AXES],
            &[Shaper::identity(); AXES],
            1.0,
            &cfg,
            &zero(&traj),
            true,
            [0.0; AXES],
            [600.0; AXES],
        );
        let mut cycles = Vec::new();
        let mut end = None;
        let mut max_excitation: f64 = 0.0;
        for _ in 0..200_000 {
            let step = plant.advance(|ctx| {
                ctx.feedback_duty = [0.01, -0.02];
                a.advance(ctx)
            });
            max_excitation = max_excitation.max(step.excitation_duty[0]);
            if let Some(StageEvent::LearnCycle {
                cycle,
                max_error_um,
                peak_correction_duty,
                ..
            }) = step.event
            {
                assert!(max_error_um[0] < 0.3, "{max_error_um:?}");
                cycles.push((cycle, peak_correction_duty));
            }
            if step.end.is_some() {
                end = step.end;
                break;
            }
        }
        assert!(matches!(end, Some(StageEvent::TrackDone { .. })), "{end:?}");
        assert_eq!(cycles.iter().map(|c| c.0).collect::<Vec<_>>(), [1, 2, 3, 4]);
        // Reported before each period's update: 0, then 0.005, 0.010, 0.015 (x), twice on y.
        for (k, (_, peak)) in cycles.iter().enumerate() {
            assert!((peak[0] - 0.005 * k as f64).abs() < 1e-9, "{cycles:?}");
            assert!((peak[1] - 0.010 * k as f64).abs() < 1e-9, "{cycles:?}");
        }
        let learned = a.learned();
        assert_eq!(learned.periods, 4);
        assert!((learned.correction.peak(0) - 0.02).abs() < 1e-9);
        assert!((max_excitation - 0.02).abs() < 1e-6, "{max_excitation}");
    }

    /// A feedback that varies with the phase (here x: `0.01 · cos θ` of the reference's
    /// angle about the centre, y: a constant 0.02) is learned with the default settings: y's constant part is
    /// left to the PI's integral (zero mean), and at every period end the duty does not step:
    /// what the new table adds at that phase leaves the integral in the same tick.
    #[test]
    fn the_mean_stays_with_the_integral_and_a_period_end_does_not_step_the_duty() {
        let traj = circle(4.0);
        let mut plant = TestPlant::at([5.0, 9.0]);
        let cfg = IlcConfig::default();
        let mut a = LearnActivity::new(
            traj,
            [5.0, 9.0],
            &[MoveLimits::GENTLE; AXES],
            &[Shaper::identity(); AXES],
            1.0,
            &cfg,
            &zero(&traj),
            true,
            [0.0; AXES],
            [600.0; AXES],
        );
        let (mut ends, mut shifted) = (0, 0);
        let mut prev = [0.0; AXES];
        let mut max_y: f64 = 0.0;
        for _ in 0..200_000 {
            let step = plant.advance(|ctx| {
                let theta = (ctx.reference_um[1] - 9.0).atan2(ctx.reference_um[0] - 9.0);
                ctx.feedback_duty = [0.01 * theta.cos(), 0.02];
                a.advance(ctx)
            });
            max_y = max_y.max(step.excitation_duty[1].abs());
            if matches!(step.event, Some(StageEvent::LearnCycle { .. })) {
                ends += 1;
                for axis in 0..AXES {
                    // The correction's step is taken out of the integral (what is left is
                    // the old table's change over one tick).
                    let jump = step.excitation_duty[axis] - prev[axis];
                    assert!(
                        (jump + step.integral_shift_duty[axis]).abs() < 1e-4,
                        "axis {axis}: {jump} vs {:?}",
                        step.integral_shift_duty
                    );
                }
                shifted += usize::from(step.integral_shift_duty[0].abs() > 5e-3);
            } else {
                assert_eq!(step.integral_shift_duty, [0.0; AXES]);
            }
            prev = step.excitation_duty;
            if step.end.is_some() {
                break;
            }
        }
        assert_eq!(ends, 4);
        assert!(shifted >= 3, "{shifted}");
        assert!(max_y < 1e-9, "the constant was learned: {max_y}");
        assert!(a.learned().correction.peak(0) > 0.005);
    }

    #[test]
    fn applying_only_does_not_change_the_correction() {
        let traj = circle(2.0);
        let mut start = zero(&traj);
        let v = [0.03; 1000];
        start.correction = Correction::from_values([&v, &v]).unwrap();
        let mut plant = TestPlant::at([5.0, 9.0]);
        let mut a = LearnActivity::new(
            traj,
            [5.0, 9.0],
            &[MoveLimits::GENTLE; AXES],
            &[Shaper::identity(); AXES],
            1.0,
            &IlcConfig::default(),
            &start,
            false,
            [0.0; AXES],
            [600.0; AXES],
        );
        let mut seen = 0.0f64;
        for _ in 0..200_000 {
            let step = plant.advance(|ctx| {
                ctx.feedback_duty = [0.01, 0.01];
                a.advance(ctx)
            });
            seen = seen.max(step.excitation_duty[1]);
            if step.end.is_some() {
                break;
            }
        }
        assert!((seen - 0.03).abs() < 1e-9, "{seen}");
        assert_eq!(a.learned().correction, start.correction);
        assert_eq!(a.learned().periods, 0);
    }
}
