//! The shaped approach to a start point, shared by the activities that run something from a
//! point (track, wave, scan): per axis a rest-to-rest [`MovePlan`] within the stage's
//! [`MoveLimits`], passed through the axis's input [`Shaper`] as a move is
//! ([`super::moving`]), sampled from tick time. It is over once every axis's plan is done
//! and its shaper's last impulse has passed; the reference is then exactly the start point.
//!
//! Plain data (no heap), so an activity holding it can live inside the stage.

use crate::setpoint::{MoveLimits, MovePlan};
use crate::shaper::Shaper;
use crate::types::{Axes, AXES};

/// A shaped approach from one point to another.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Approach {
    plans: Axes<MovePlan>,
    shapers: Axes<Shaper>,
    to_um: Axes<f64>,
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
        }
    }

    /// Where it ends, µm.
    pub fn to_um(&self) -> Axes<f64> {
        self.to_um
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
}
