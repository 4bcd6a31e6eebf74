//! The move activity: a shaped, rest-to-rest move of both axes to a target, ending with
//! `MoveSettled` once every axis has stayed on target for `settle_hold_s`.
//!
//! A `Move` during a move re-plans from the current reference (the profile is rest-to-rest;
//! the velocity jumps to 0 there).

use super::{Ctx, Step};
use crate::setpoint::{MovePlan, ProfileConfig};
use crate::stage::StageEvent;
use crate::types::{Axes, AXES};

/// A shaped move in progress.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MoveActivity {
    profiles: Axes<MovePlan>,
    target_um: Axes<f64>,
    t_s: f64,
    settled_s: f64,
}

impl MoveActivity {
    /// A move from `from_um` (the reference now) to `target_um` (`None`: the axis stays).
    pub fn new(
        from_um: Axes<f64>,
        target_um: Axes<Option<f64>>,
        cfg: &ProfileConfig,
    ) -> MoveActivity {
        let mut profiles = [MovePlan::hold(0.0); AXES];
        let mut target = from_um;
        for axis in 0..AXES {
            let to = target_um[axis].unwrap_or(from_um[axis]);
            profiles[axis] = MovePlan::plan(from_um[axis], to, cfg);
            target[axis] = to;
        }
        MoveActivity {
            profiles,
            target_um: target,
            t_s: 0.0,
            settled_s: 0.0,
        }
    }

    /// The final target, µm.
    pub fn target_um(&self) -> Axes<f64> {
        self.target_um
    }

    /// Whether the profile of `axis` is done.
    pub fn at_rest(&self, axis: usize) -> bool {
        self.profiles[axis].done(self.t_s)
    }

    /// One tick.
    pub fn advance(&mut self, ctx: &mut Ctx) -> Step {
        self.t_s += ctx.dt_s;
        let mut reference = [0.0; AXES];
        let mut done = true;
        for axis in 0..AXES {
            reference[axis] = self.profiles[axis].sample(self.t_s).0;
            done &= self.profiles[axis].done(self.t_s);
        }
        let mut step = Step::follow(reference, self.target_um);
        if done {
            let on_target = (0..AXES).all(|a| {
                (self.target_um[a] - ctx.position_um[a]).abs() <= ctx.on_target_tolerance_um
            });
            if on_target {
                self.settled_s += ctx.dt_s;
            } else {
                self.settled_s = 0.0;
            }
            if self.settled_s >= ctx.cfg.settle_hold_s {
                step.end = Some(StageEvent::MoveSettled);
            }
        }
        step
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::activity::testkit::{TestPlant, DT};

    #[test]
    fn the_reference_follows_the_profile_and_the_move_ends_settled() {
        let mut plant = TestPlant::at([5.0, 5.0]);
        let cfg = plant.cfg.clone();
        let mut m = MoveActivity::new([5.0, 5.0], [Some(12.0), None], &cfg.profile);
        assert_eq!(m.target_um(), [12.0, 5.0]);
        let mut end = None;
        let mut last = 5.0;
        for tick in 0..20_000 {
            let step = plant.advance(|ctx| m.advance(ctx));
            assert_eq!(step.target_um, [12.0, 5.0]);
            assert_eq!(step.modes, None);
            assert_eq!(step.reference_um[1], 5.0, "the axis without a target stays");
            assert!(
                step.reference_um[0] >= last - 1e-12,
                "monotone towards the target"
            );
            last = step.reference_um[0];
            if step.end.is_some() {
                end = Some((tick, step.end));
                break;
            }
        }
        let (tick, ev) = end.expect("the move ended");
        assert_eq!(ev, Some(StageEvent::MoveSettled));
        assert!(m.at_rest(0) && m.at_rest(1));
        // Not before the profile's end plus the hold time.
        let min_ticks = ((m.profiles[0].duration_s() + cfg.settle_hold_s) / DT) as usize;
        assert!(tick + 2 >= min_ticks, "{tick} < {min_ticks}");
    }

    #[test]
    fn a_move_off_target_does_not_settle() {
        let mut plant = TestPlant::at([5.0, 5.0]);
        let cfg = plant.cfg.clone();
        let mut m = MoveActivity::new([5.0, 5.0], [Some(8.0), Some(8.0)], &cfg.profile);
        // The plant cannot reach 8 µm on Y.
        plant.limit_um = [f64::INFINITY, 7.0];
        for _ in 0..20_000 {
            let step = plant.advance(|ctx| m.advance(ctx));
            assert_eq!(step.end, None);
        }
        assert!(m.at_rest(1));
    }
}
