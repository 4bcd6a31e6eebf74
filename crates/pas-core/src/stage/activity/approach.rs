//! The shaped approach to a start point, shared by the activities that run something from a
//! point (track, wave, scan): per axis a rest-to-rest [`MovePlan`] within the stage's
//! [`MoveLimits`], passed through the axis's input [`Shaper`] as a move is
//! ([`super::moving`]), sampled from tick time. It is over once every axis's plan is done
//! and its shaper's last impulse has passed; the reference is then exactly the start point.
//!
//! [`Approach::step`] is the approach as an activity runs it, tick by tick, keeping its own
//! clock; the activity runs its own course once it answers `None`.
//!
//! Plain data (no heap), so an activity holding it can live inside the stage.

use super::Step;
use crate::setpoint::{MoveLimits, MovePlan};
use crate::shaper::Shaper;
use crate::types::{Axes, AXES};

/// A shaped approach from one point to another.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Approach {
    plans: Axes<MovePlan>,
    shapers: Axes<Shaper>,
    to_um: Axes<f64>,
    /// Time since the approach started, s ([`Approach::step`]'s clock).
    t_s: f64,
    /// [`Approach::step`] has reached the point.
    over: bool,
}

impl Approach {
    /// The approach from `from_um` (the reference now) to `to_um`, each axis planned within
    /// `limits` and shaped by `shapers`.
    pub fn new(
        from_um: Axes<f64>,
        to_um: Axes<f64>,
        limits: &Axes<MoveLimits>,
        shapers: &Axes<Shaper>,
    ) -> Approach {
        let mut plans = [MovePlan::hold(0.0); AXES];
        for axis in 0..AXES {
            plans[axis] = MovePlan::plan(from_um[axis], to_um[axis], &limits[axis]);
        }
        Approach {
            plans,
            shapers: *shapers,
            to_um,
            t_s: 0.0,
            over: false,
        }
    }

    /// Where it ends, µm.
    pub fn to_um(&self) -> Axes<f64> {
        self.to_um
    }

    /// Whether [`Approach::step`] is still running: false from the tick that reached the
    /// point on.
    pub fn running(&self) -> bool {
        !self.over
    }

    /// One tick of `dt_s` of the approach: the step following it (towards the end point,
    /// the reference's velocity with it), or `None` once it is over. The tick in which
    /// [`Approach::sample`] first answers `None` is still the approach's: it holds the end
    /// point, at rest; the tick after it is the activity's own.
    #[inline]
    pub fn step(&mut self, dt_s: f64) -> Option<Step> {
        if self.over {
            return None;
        }
        self.t_s += dt_s;
        let (reference, velocity) = match self.sample(self.t_s) {
            Some(rv) => rv,
            None => {
                self.over = true;
                (self.to_um, [0.0; AXES])
            }
        };
        let mut step = Step::follow(reference, self.to_um);
        step.velocity_um_per_s = velocity;
        Some(step)
    }

    /// Duration of the shaped approach of `axis`, s.
    pub fn duration_s(&self, axis: usize) -> f64 {
        self.plans[axis].duration_s() + self.shapers[axis].duration_s()
    }

    /// The reference (µm) and its velocity (µm/s) at `t_s` after the approach started, or
    /// `None` once every axis has arrived (at `t_s` ≥ the longest [`Approach::duration_s`]).
    #[inline]
    pub fn sample(&self, t_s: f64) -> Option<(Axes<f64>, Axes<f64>)> {
        let mut reference = [0.0; AXES];
        let mut velocity = [0.0; AXES];
        let mut done = true;
        for axis in 0..AXES {
            let plan = &self.plans[axis];
            if t_s >= self.duration_s(axis) {
                reference[axis] = plan.target_um();
            } else {
                (reference[axis], velocity[axis]) =
                    self.shapers[axis].shape(t_s, |t| plan.sample(t));
                done = false;
            }
        }
        (!done).then_some((reference, velocity))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::setpoint::ProfileConfig;
    use crate::shaper::{ShaperKind, DEFAULT_MODES};

    #[test]
    fn approaches_shaped_then_is_over_exactly_at_the_point() {
        // The derived (fast) profile: its plan is short beside the shaper, so an approach
        // that ended with the plan instead of the shaper's last impulse would jump.
        let limits = [ProfileConfig::derived().limits(6100.0, 1.25e-3); AXES];
        let shapers = [
            Shaper::new(ShaperKind::Zvd, DEFAULT_MODES[0]),
            Shaper::new(ShaperKind::Zvd, DEFAULT_MODES[1]),
        ];
        let a = Approach::new([3.0, 9.0], [12.0, 9.0], &limits, &shapers);
        assert_eq!(a.to_um(), [12.0, 9.0]);
        let end = a.duration_s(0);
        assert!(end > shapers[0].duration_s() && end > a.duration_s(1));
        let dt = 1e-4;
        let (mut t, mut last, mut ticks) = (0.0, 3.0, 0u32);
        while let Some((r, v)) = a.sample(t) {
            assert!(r[0] >= last - 1e-12 && r[0] <= 12.0 + 1e-12, "{r:?}");
            assert_eq!(r[1], 9.0, "the axis without a distance stays");
            assert!(v[0] >= -1e-9, "{v:?}");
            last = r[0];
            t += dt;
            ticks += 1;
            assert!(ticks < 100_000);
        }
        assert!(t >= end && t < end + dt * 1.5, "{t} {end}");
        assert!((last - 12.0).abs() < 1e-3, "no jump at the end: {last}");
        assert!(a.sample(end).is_none());
        // A point it is already at: over at once.
        let gentle = [MoveLimits::GENTLE; AXES];
        let still = Approach::new([5.0, 5.0], [5.0, 5.0], &gentle, &[Shaper::identity(); AXES]);
        assert!(still.sample(0.0).is_none());
    }

    #[test]
    fn step_follows_the_samples_then_holds_the_point_for_one_tick_then_is_over() {
        let limits = [MoveLimits::GENTLE; AXES];
        let shapers = [Shaper::identity(); AXES];
        let mut a = Approach::new([3.0, 4.0], [6.0, 2.0], &limits, &shapers);
        let sampled = a;
        let dt = 1e-4;
        let mut t = 0.0;
        for tick in 0..100_000u32 {
            assert!(a.running());
            t += dt;
            let step = a.step(dt).expect("running");
            assert_eq!(step.target_um, [6.0, 2.0]);
            match sampled.sample(t) {
                Some((r, v)) => {
                    assert_eq!((step.reference_um, step.velocity_um_per_s), (r, v));
                }
                None => {
                    assert_eq!(step.reference_um, [6.0, 2.0], "at the point");
                    assert_eq!(step.velocity_um_per_s, [0.0; AXES], "at rest");
                    assert!(!a.running() && a.step(dt).is_none() && a.step(dt).is_none());
                    assert!(tick > 10, "it took {tick} ticks");
                    return;
                }
            }
        }
        panic!("the approach never ended");
    }
}
