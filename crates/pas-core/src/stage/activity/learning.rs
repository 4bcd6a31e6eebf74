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
//! `max_step_duty`, `guard`; why each, measured, in [`crate::ilc`]): the table is updated bin
//! by bin behind the observation ([`Learner::per_bin`]), the activity lowers the gain when a
//! period's RMS error grows (the guard), and in the tick a period ends it moves the table's
//! mean, taken out of every bin, into the PI's integral (`integral_shift_duty`), so the duty
//! does not change; the last learned period's waiting bins are updated as it ends
//! ([`Learner::flush`]). The stage runs it with the notch on the servo output when
//! `learn.notch` is set; at its end the notch goes back off unless `x.notch.enabled` or the
//! mode's damping below `notch.below_damping` (default 0.03) keeps it on.
//!
//! # The integral's hand-over
//! The correction's mean stays with the PI's integral (`zero_mean`), and the integral the
//! motion settles at is not the one the stage held at rest before it: in `pi-pim` on the
//! default simulated stage, at the centre after a 20 Hz sine's ramp-out the integral held
//! −0.016 duty, over the learned periods +0.002. The PI needs tens of milliseconds on the flat
//! part of the hysteresis to move that far, and at 20 Hz the ramp-in (one period) lasts 50 ms:
//! applied unchanged, a correction learned over 50 periods (last periods 0.43–0.49 µm max)
//! gave 0.75 µm in its first measured period (`examples/ilc_study.rs` with `ILC_APPLY`).
//! So the learned correction keeps the integral's mean over its last learned period
//! ([`LearnedCorrection::integral_duty`]), and a run that starts from one moves the integral
//! to it along the ramp-in, in step with the rate's share (as the correction fades in),
//! adding nothing once the rate is full: the duty changes smoothly, and the first measured
//! period starts where the learned ones did (0.49 µm). Each tick moves the share's step of
//! what is still missing, not of the distance at the start: the PI integrates on its own
//! along the ramp too, and in `experiment`'s comparison (`examples/ilc_compare.rs`, seed 1)
//! the integral otherwise began the first applied period 0.002 duty above the learned one,
//! which on the steep branch (200 µm per unit duty) was the count that took that period to
//! 0.55 µm (the rest 0.43–0.50); with it 0.49 µm, seeds 1–5 all within 0.497 µm.
//! The integral is kept with the stage's correction only, not saved with the weights: a
//! correction loaded on another stage starts with the integral as it is.
//!
//! [`LearnedCorrection`] is what the stage keeps when a learning ends (or is stopped): the
//! table and what it is valid for — the trajectory (shape, size, centre and frequency; not
//! the number of cycles) and the mode it was learned in.

use super::tracking::TrackActivity;
use super::{Ctx, Step};
use crate::ilc::{
    Correction, IlcConfig, Learner, GUARD_DRIFT_SHARE, GUARD_MARGIN_UM, GUARD_MIN_GAIN_SHARE,
    GUARD_SHARE, TRACK_LOOP_LEAD_S,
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
    /// The PI's integral per axis over the last learned period (its mean), duty: where the
    /// ramp-in of a run with this correction carries the integral (`None`: not known —
    /// nothing learned yet, or loaded from a weights file). It is not saved with the weights:
    /// it fits the hysteresis memory the session's repetitions left, and on a freshly
    /// started daemon (`tests/cli_learn.rs`, `pi-lffc`, 3 µm at 20 Hz) a loaded correction
    /// carried there kept y at 0.85–0.9 µm over 8 periods where without it the error
    /// settled within five.
    pub integral_duty: Option<Axes<f64>>,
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
    /// Lowest RMS error per axis of the measured periods learned so far (the guard's
    /// reference for a slow drift).
    best_rms_um: Option<Axes<f64>>,
    /// The PI's integral summed over the measured period in progress, and its ticks.
    integral_sum: Axes<f64>,
    integral_ticks: u32,
    /// The integral over the last learned period (the start's until one is learned).
    integral_duty: Option<Axes<f64>>,
    /// The ramp-in's hand-over of the integral (`None`: none to do, or done).
    hand_over: Option<HandOver>,
}

/// The integral carried to the learned motion's (`to`) along the ramp-in, in proportion to
/// the rate's share: each tick moves the share's step of what is still missing, so that
/// what the PI integrates on its own along the ramp is taken up too and the integral is at
/// `to` when the ramp ends.
#[derive(Debug, Clone, Copy)]
struct HandOver {
    to: Axes<f64>,
    /// The share moved so far, 0..=1.
    share: f64,
}

impl HandOver {
    /// This tick's shift of the integral per axis, moving the share to `share` (clamped
    /// to 0..=1; it never moves back); `integral` is the integral now.
    fn shift(&mut self, share: f64, integral: Axes<f64>) -> Axes<f64> {
        let share = share.clamp(self.share, 1.0);
        let d = share - self.share;
        let left = 1.0 - self.share;
        self.share = share;
        if left <= 0.0 {
            return [0.0; AXES];
        }
        [0, 1].map(|a| (self.to[a] - integral[a]) * d / left)
    }

    fn done(&self) -> bool {
        self.share >= 1.0
    }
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
            .tuned(cfg.track_gain, cfg.zero_mean, cfg.max_step_duty)
            .per_bin(),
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
            best_rms_um: None,
            integral_sum: [0.0; AXES],
            integral_ticks: 0,
            integral_duty: start.integral_duty,
            // Without a ramp-in there is nothing to carry the integral along: the run starts
            // from the integral as it is (a hand-over in one tick would step the duty).
            hand_over: start
                .integral_duty
                .filter(|_| ramp_cycles > 0.0)
                .map(|to| HandOver { to, share: 0.0 }),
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
            // Whole periods only: a learning stopped mid-period keeps the table of its last
            // period's end (bin by bin the table in use holds half a period's updates).
            correction: *self.learner.period_correction(),
            integral_duty: self.integral_duty,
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
        if let Some(h) = &mut self.hand_over {
            // Full from the first measured period on (the ramp's last tick may fall short).
            let share = if period.is_some() { 1.0 } else { scale };
            let shift = h.shift(share, ctx.integral_duty);
            for axis in 0..AXES {
                step.integral_shift_duty[axis] += shift[axis];
            }
            if h.done() {
                self.hand_over = None;
            }
        }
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
                    if let (true, Some(prev), Some(best)) =
                        (self.guard, self.last_rms_um, self.best_rms_um)
                    {
                        let grew = (0..AXES).any(|a| {
                            rms[a] > prev[a] * (1.0 + GUARD_SHARE) + GUARD_MARGIN_UM
                                || rms[a] > best[a] * (1.0 + GUARD_DRIFT_SHARE) + GUARD_MARGIN_UM
                        });
                        if grew {
                            let g = (0.5 * self.learner.gain()).max(self.min_gain);
                            self.learner.set_gain(g);
                            // A drift counts from here on (the lowered gain gets its chance).
                            self.best_rms_um = Some(rms);
                        }
                    }
                    self.last_rms_um = Some(rms);
                    let best = self.best_rms_um.get_or_insert(rms);
                    for a in 0..AXES {
                        best[a] = best[a].min(rms[a]);
                    }
                    if self.integral_ticks > 0 {
                        let n = f64::from(self.integral_ticks);
                        self.integral_duty = Some(self.integral_sum.map(|v| v / n));
                    }
                    if period.is_none() {
                        // The last learned period: the bins waiting for their window's end.
                        self.learner.flush();
                    }
                    self.learner.end_period();
                    self.periods_learned += 1;
                    // The table's mean left every bin alike: the integral takes it over in
                    // this tick.
                    for axis in 0..AXES {
                        let new = self.learner.output(axis, theta, rate, scale);
                        step.integral_shift_duty[axis] += step.excitation_duty[axis] - new;
                        step.excitation_duty[axis] = new;
                    }
                }
            }
            self.stats = ErrorStats::default();
            self.integral_sum = [0.0; AXES];
            self.integral_ticks = 0;
            self.period = period;
        }
        if period.is_some() {
            let mut e = [0.0; AXES];
            for axis in 0..AXES {
                e[axis] = step.reference_um[axis] - ctx.position_um[axis];
            }
            self.stats.add(e);
            for axis in 0..AXES {
                self.integral_sum[axis] += ctx.integral_duty[axis];
            }
            self.integral_ticks += 1;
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

    /// A learning of `traj` from zero, started at its start point [5, 9] µm, one ramp
    /// cycle, gentle limits, no shaping, a 600 Hz mode.
    fn learning(traj: Trajectory, cfg: &IlcConfig) -> LearnActivity {
        LearnActivity::new(
            traj,
            [5.0, 9.0],
            &[MoveLimits::GENTLE; AXES],
            &[Shaper::identity(); AXES],
            1.0,
            cfg,
            &zero(&traj),
            true,
            [0.0; AXES],
            [600.0; AXES],
        )
    }

    fn zero(traj: &Trajectory) -> LearnedCorrection {
        LearnedCorrection {
            trajectory: LearnedCorrection::key(traj),
            mode: Mode::PiLffc,
            periods: 0,
            correction: Correction::zero(bins_for(1.0 / traj.freq_hz(), DT)),
            integral_duty: None,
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
    /// `gain · 0.01` per period (the mean kept; no filter, whose window mixes the bins of
    /// the learning's first and last period where the two meet), reported once per measured
    /// period, and the correction is added to the duty (scaled by the ramps).
    #[test]
    fn each_period_reports_and_learns_the_feedback() {
        let traj = circle(4.0);
        let mut plant = TestPlant::at([5.0, 9.0]);
        let cfg = IlcConfig {
            track_gain: 0.5,
            zero_mean: false,
            filter_s: Some(0.0),
            ..IlcConfig::default()
        };
        let mut a = learning(traj, &cfg);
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
        // The first period is learned at its end, reported before: 0; then bin by bin, as
        // each period goes: 0.010, 0.015, 0.020 (x), twice on y.
        for (k, (_, peak)) in cycles.iter().enumerate() {
            let expect = if k == 0 { 0.0 } else { 0.005 * (k + 1) as f64 };
            assert!((peak[0] - expect).abs() < 1e-9, "{cycles:?}");
            assert!((peak[1] - 2.0 * expect).abs() < 1e-9, "{cycles:?}");
        }
        let learned = a.learned();
        assert_eq!(learned.periods, 4);
        assert!((learned.correction.peak(0) - 0.02).abs() < 1e-9);
        assert!((max_excitation - 0.02).abs() < 1e-6, "{max_excitation}");
    }

    /// A learning stopped mid-period keeps the table of its last whole period: bin by bin,
    /// the table in use then holds the updates of the bins already passed (here half a
    /// period's: 0.005 duty more on x than the bins ahead), a seam a run applying it would
    /// meet every period.
    #[test]
    fn a_learning_stopped_mid_period_keeps_its_last_whole_period() {
        let traj = circle(10.0);
        let mut plant = TestPlant::at([5.0, 9.0]);
        let cfg = IlcConfig {
            track_gain: 0.5,
            zero_mean: false,
            filter_s: Some(0.0),
            ..IlcConfig::default()
        };
        let mut a = learning(traj, &cfg);
        let period_ticks = (0.2 / DT).round() as usize;
        let mut at_third = None;
        let mut after = 0;
        for _ in 0..200_000 {
            let step = plant.advance(|ctx| {
                ctx.feedback_duty = [0.01, -0.02];
                a.advance(ctx)
            });
            if let Some(StageEvent::LearnCycle { cycle: 3, .. }) = step.event {
                at_third = Some(a.learned());
            }
            assert!(step.end.is_none(), "the trajectory ended");
            if at_third.is_some() {
                after += 1;
                if after == period_ticks / 2 {
                    break;
                }
            }
        }
        let at_third = at_third.expect("three periods");
        assert_eq!(at_third.periods, 3);
        // Mid-period the table in use has moved on some bins, the kept one has not.
        let in_use = a.learner.correction().values(0);
        let moved = in_use
            .iter()
            .zip(at_third.correction.values(0))
            .filter(|(u, k)| (*u - *k).abs() > 1e-6)
            .count();
        assert!(
            moved > in_use.len() / 4,
            "{moved} of {} bins moved",
            in_use.len()
        );
        let kept = a.learned();
        assert_eq!(kept.periods, 3);
        // Without a filter only the period's last bin is updated after its end (when the
        // next period leaves its first bin), and taken into the kept table.
        for axis in 0..AXES {
            let differ = kept
                .correction
                .values(axis)
                .iter()
                .zip(at_third.correction.values(axis))
                .filter(|(k, t)| k != t)
                .count();
            assert!(
                differ <= 1,
                "axis {axis}: {differ} bins differ from period 3's end"
            );
        }
    }

    /// A feedback that varies with the phase (here x: `0.01 · cos θ` of the reference's
    /// angle about the centre, y: a constant 0.02) is learned with the default settings: y's
    /// constant part is left to the PI's integral (zero mean). The first period is learned
    /// whole at its end, its change at that phase moved out of the integral in the same tick
    /// (no step); from then on bin by bin, and a period's end takes only the table's mean
    /// out of every bin alike into the integral (with the whole table replaced at each end,
    /// its change at that phase went there: 0.005–0.01 duty on x). The duty moves by the
    /// table's own slope per tick (0.01 · 2π over 2000 ticks: 3e-5), and by at most one
    /// period's change of a bin (γ · 0.01 here) where the learning started: there a bin
    /// with one period's change more meets one without it (here every period's change is
    /// the same; in a learning that converges it goes to zero).
    #[test]
    fn the_mean_stays_with_the_integral_and_a_period_end_does_not_step_the_duty() {
        let traj = circle(4.0);
        let mut plant = TestPlant::at([5.0, 9.0]);
        let cfg = IlcConfig::default();
        let mut a = learning(traj, &cfg);
        let mut ends = 0;
        let mut prev = [0.0; AXES];
        let (mut max_y, mut largest_shift) = (0.0f64, 0.0f64);
        let mut largest_step = 0.0f64;
        for _ in 0..200_000 {
            let step = plant.advance(|ctx| {
                let theta = (ctx.reference_um[1] - 9.0).atan2(ctx.reference_um[0] - 9.0);
                ctx.feedback_duty = [0.01 * theta.cos(), 0.02];
                a.advance(ctx)
            });
            max_y = max_y.max(step.excitation_duty[1].abs());
            if matches!(step.event, Some(StageEvent::LearnCycle { .. })) {
                ends += 1;
                if ends > 1 {
                    for axis in 0..AXES {
                        largest_shift = largest_shift.max(step.integral_shift_duty[axis].abs());
                    }
                }
            } else {
                assert_eq!(step.integral_shift_duty, [0.0; AXES]);
            }
            // What the duty changes by in one tick, the integral's shift included.
            let jump = (0..AXES)
                .map(|k| (step.excitation_duty[k] - prev[k] + step.integral_shift_duty[k]).abs())
                .fold(0.0f64, f64::max);
            largest_step = largest_step.max(jump);
            prev = step.excitation_duty;
            if step.end.is_some() {
                break;
            }
        }
        assert_eq!(ends, 4);
        assert!(
            largest_step <= 0.005 + 1e-9,
            "the duty stepped by {largest_step}"
        );
        assert!(largest_shift < 1e-4, "{largest_shift}");
        assert!(max_y < 1e-9, "the constant was learned: {max_y}");
        assert!(a.learned().correction.peak(0) > 0.005);
    }

    /// A correction with a learned integral: along the ramp-in the integral is carried from
    /// its value at the trajectory's start to the learned one, in small steps (the rate's
    /// share per tick), and is there at the first measured tick, what the PI integrated on
    /// its own along the ramp included (carried by the share alone it was not: 0.002 duty
    /// above); nothing is shifted during the approach or after the ramp-in.
    #[test]
    fn the_ramp_in_carries_the_integral_to_the_learned_one() {
        let traj = circle(3.0);
        let mut start = zero(&traj);
        start.integral_duty = Some([0.002, -0.03]);
        // The approach starts away from the trajectory's start point.
        let mut plant = TestPlant::at([6.0, 9.0]);
        let mut a = LearnActivity::new(
            traj,
            [6.0, 9.0],
            &[MoveLimits::GENTLE; AXES],
            &[Shaper::identity(); AXES],
            1.0,
            &IlcConfig::default(),
            &start,
            false,
            [0.0; AXES],
            [600.0; AXES],
        );
        // The PI's integral as the stage keeps it: the activity's shifts move it, and along
        // the ramp-in the PI's own integration (1e-6 duty per tick, 0.002 over the ramp:
        // what it added in the comparison's 20 Hz sine).
        let mut integral = [-0.016, 0.01];
        let (mut approach_ticks, mut ramp_ticks, mut measured) = (0, 0, 0);
        let mut largest_shift = 0.0f64;
        for _ in 0..200_000 {
            let step = plant.advance(|ctx| {
                ctx.integral_duty = integral;
                a.advance(ctx)
            });
            for axis in 0..AXES {
                integral[axis] += step.integral_shift_duty[axis];
                largest_shift = largest_shift.max(step.integral_shift_duty[axis].abs());
            }
            match a.track.trajectory_time_s() {
                None => {
                    approach_ticks += 1;
                    assert_eq!(step.integral_shift_duty, [0.0; AXES], "in the approach");
                }
                Some(t) if a.track.run().period_at(t).is_none() && measured == 0 => {
                    ramp_ticks += 1;
                    for i in &mut integral {
                        *i += 1e-6;
                    }
                }
                Some(_) => {
                    measured += 1;
                    // Within the PI's own integration over the ramp's last tick.
                    for axis in 0..AXES {
                        assert!(
                            (integral[axis] - start.integral_duty.unwrap()[axis]).abs() < 1.5e-6,
                            "tick {measured} of the measured periods: {integral:?}"
                        );
                    }
                }
            }
            if step.end.is_some() {
                break;
            }
        }
        assert!(approach_ticks > 100 && ramp_ticks > 1000 && measured > 1000);
        // 0.04 duty over a 0.2 s ramp: no step.
        assert!(largest_shift < 1e-4, "{largest_shift}");
        assert_eq!(a.learned().integral_duty, start.integral_duty);
    }

    /// Without a ramp-in (`track_ramp_cycles` 0) the integral is not handed over: it would
    /// step in one tick.
    #[test]
    fn without_a_ramp_in_the_integral_is_not_handed_over() {
        let traj = circle(3.0);
        let mut start = zero(&traj);
        start.integral_duty = Some([0.002, -0.03]);
        let mut plant = TestPlant::at([6.0, 9.0]);
        let mut a = LearnActivity::new(
            traj,
            [6.0, 9.0],
            &[MoveLimits::GENTLE; AXES],
            &[Shaper::identity(); AXES],
            0.0,
            &IlcConfig::default(),
            &start,
            false,
            [0.0; AXES],
            [600.0; AXES],
        );
        let integral = [-0.016, 0.01];
        let mut trajectory_ticks = 0;
        for _ in 0..200_000 {
            let step = plant.advance(|ctx| {
                ctx.integral_duty = integral;
                a.advance(ctx)
            });
            assert_eq!(step.integral_shift_duty, [0.0; AXES]);
            if a.track.trajectory_time_s().is_some() {
                trajectory_ticks += 1;
            }
            if step.end.is_some() {
                break;
            }
        }
        assert!(trajectory_ticks > 1000, "{trajectory_ticks}");
    }

    /// Learning keeps the integral's mean over the last learned period.
    #[test]
    fn learning_keeps_the_integral_over_the_last_period() {
        let traj = circle(2.0);
        let mut plant = TestPlant::at([5.0, 9.0]);
        let mut a = learning(traj, &IlcConfig::default());
        let mut cycles = 0;
        for _ in 0..200_000 {
            let step = plant.advance(|ctx| {
                // 0.01 in the first period, then 0.004 ± 0.002 on x; y -0.02 throughout.
                let x = if cycles == 0 {
                    0.01
                } else {
                    0.004 + 0.002 * (ctx.reference_um[0] - 9.0) / 4.0
                };
                ctx.integral_duty = [x, -0.02];
                a.advance(ctx)
            });
            if matches!(step.event, Some(StageEvent::LearnCycle { .. })) {
                cycles += 1;
            }
            if step.end.is_some() {
                break;
            }
        }
        assert_eq!(cycles, 2);
        let i = a.learned().integral_duty.expect("an integral learned");
        assert!((i[0] - 0.004).abs() < 1e-4, "{i:?}");
        assert!((i[1] + 0.02).abs() < 1e-12, "{i:?}");
    }

    /// The growth guard catches a slow drift: an error growing 5 % per period (never the
    /// 10 % + 0.03 µm of one period over the last) halves the gain once it is 25 % + 0.03 µm
    /// above the run's lowest; a steady error leaves the gain alone.
    #[test]
    fn the_guard_halves_the_gain_on_a_slow_drift() {
        let run = |growth: f64| {
            let traj = circle(12.0);
            let mut plant = TestPlant::at([5.0, 9.0]);
            let mut a = learning(traj, &IlcConfig::default());
            let mut cycles = 0;
            let mut gains = Vec::new();
            for _ in 0..400_000 {
                let step = plant.advance(|ctx| {
                    // The position behind the reference by 0.2 µm, growing per period.
                    let off = 0.2 * growth.powi(cycles);
                    ctx.position_um = [0, 1].map(|k| ctx.reference_um[k] - off);
                    a.advance(ctx)
                });
                if matches!(step.event, Some(StageEvent::LearnCycle { .. })) {
                    cycles += 1;
                    gains.push(a.gain());
                }
                if step.end.is_some() {
                    break;
                }
            }
            assert_eq!(cycles, 12);
            gains
        };
        let steady = run(1.0);
        assert!(steady.iter().all(|&g| g == 1.0), "{steady:?}");
        let drift = run(1.05);
        // 0.2 · 1.05^k exceeds 0.2 · 1.25 + 0.03 from the period k = 7 on; then counted
        // afresh from there.
        assert_eq!(drift[..7], [1.0; 7], "{drift:?}");
        assert!(drift[11] < 1.0, "{drift:?}");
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
