//! The move activity: a shaped, rest-to-rest move of both axes to a target, ending with
//! `MoveSettled` once every axis's profile is done and its position has stayed inside its
//! settle window for its settle time (the stage's [`crate::stage::settle`] rule, the same
//! that `status.on_target` reports). The event carries each axis's settle time: from the
//! tick that applied the move to the tick the position entered the window and stayed.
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
            let mut settle_s = [0.0; AXES];
            let mut settled = true;
            for axis in 0..AXES {
                match ctx.settle[axis].settled(ctx.dt_s) {
                    Some(s) => settle_s[axis] = s.s,
                    None => settled = false,
                }
            }
            if settled {
                step.end = Some(StageEvent::MoveSettled { settle_s });
            }
        }
        step
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::activity::testkit::{TestPlant, DT};
    use crate::stage::{SettleClock, SettleRule};

    #[test]
    fn the_reference_follows_the_profile_and_the_move_ends_settled() {
        let mut plant = TestPlant::at([5.0, 5.0]);
        let cfg = plant.cfg.clone();
        let mut m = MoveActivity::new([5.0, 5.0], [Some(12.0), None], &cfg.profile);
        assert_eq!(m.target_um(), [12.0, 5.0]);
        // As the stage does when it starts the move.
        plant.target_um = m.target_um();
        let window_um = plant.settle[0].rule().window_um;
        let mut end = None;
        let mut last = 5.0;
        // The tick after which X was last outside its window (as the clock sees it: the
        // position before the tick's step).
        let mut last_outside = None;
        for tick in 0..20_000u64 {
            if (12.0 - plant.position_um[0]).abs() > window_um {
                last_outside = Some(tick);
            }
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
        let Some(StageEvent::MoveSettled { settle_s }) = ev else {
            panic!("{ev:?}");
        };
        assert!(m.at_rest(0) && m.at_rest(1));
        // The settle time is the entry into the window that stayed, counted from the
        // applying tick (tick 0); Y never left its window.
        let entry = last_outside.expect("X started outside") + 1;
        assert!(
            (settle_s[0] - entry as f64 * DT).abs() < 1e-9,
            "{settle_s:?} {entry}"
        );
        assert_eq!(settle_s[1], 0.0);
        // Not before the profile's end, nor before the settle time after the entry.
        let hold_ticks = (cfg.settle[0].time_s / DT).round() as u64;
        let profile_ticks = (m.profiles[0].duration_s() / DT) as u64;
        assert!(
            tick >= entry + hold_ticks,
            "{tick} < {entry} + {hold_ticks}"
        );
        assert!(tick + 1 >= profile_ticks, "{tick} < {profile_ticks}");
    }

    #[test]
    fn a_move_settles_by_each_axis_rule() {
        // Y's window is wide and held for no time: its settle time is where it first came
        // within 1 µm, long before X's.
        let mut plant = TestPlant::at([5.0, 5.0]);
        plant.settle[1] = SettleClock::new(SettleRule {
            window_um: 1.0,
            time_s: 0.0,
        });
        let cfg = plant.cfg.clone();
        let mut m = MoveActivity::new([5.0, 5.0], [Some(12.0), Some(12.0)], &cfg.profile);
        plant.target_um = m.target_um();
        let mut first_within_1um = None;
        for tick in 0..20_000u64 {
            if first_within_1um.is_none() && (12.0 - plant.position_um[1]).abs() <= 1.0 {
                first_within_1um = Some(tick);
            }
            let step = plant.advance(|ctx| m.advance(ctx));
            if let Some(StageEvent::MoveSettled { settle_s }) = step.end {
                let y = first_within_1um.expect("Y came within 1 µm") as f64 * DT;
                assert!((settle_s[1] - y).abs() < 1e-9, "{settle_s:?} vs {y}");
                assert!(settle_s[0] > settle_s[1] + 0.01, "{settle_s:?}");
                return;
            }
        }
        panic!("the move did not settle");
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
