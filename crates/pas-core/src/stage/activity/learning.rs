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
//! [`LearnedCorrection`] is what the stage keeps when a learning ends (or is stopped): the
//! table and what it is valid for — the trajectory (shape, size, centre and frequency; not
//! the number of cycles) and the mode it was learned in.

use super::tracking::TrackActivity;
use super::{Ctx, Step};
use crate::ilc::{Correction, IlcConfig, Learner};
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
        LearnActivity {
            track,
            learner: Learner::new(cfg, start.correction, period_s, driver_lag_s, mode_hz),
            learning,
            mode: start.mode,
            periods_before: start.periods,
            periods_learned: 0,
            period: None,
            stats: ErrorStats::default(),
            observe_at: None,
        }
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
                    self.learner.end_period();
                    self.periods_learned += 1;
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
    /// `gain · 0.01` per period, reported once per measured period, and the correction is
    /// added to the duty (scaled by the ramps).
    #[test]
    fn each_period_reports_and_learns_the_feedback() {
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
