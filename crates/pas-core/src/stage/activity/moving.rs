//! The move activity: a shaped, rest-to-rest move of both axes to a target, ending with
//! `MoveSettled` once every axis's profile is done and its position has stayed inside its
//! settle window for its settle time (the stage's [`crate::stage::settle`] rule, the same
//! that `status.on_target` reports). The event carries each axis's settle time: from the
//! tick that applied the move to the tick the position entered the window and stayed.
//!
//! # The reference
//! Per axis, a jerk-limited [`MovePlan`] within the stage's [`MoveLimits`], passed through
//! the axis's input [`Shaper`]: `r_s(t) = Σ Aᵢ·r(t − tᵢ)`, sampled from the closed-form plan
//! at the delayed times (no history). The step also carries the shaped velocity
//! `Σ Aᵢ·ṙ(t − tᵢ)`, from which the stage leads the feedforward by the driver lag. The
//! reference is at rest once the plan is done and the shaper's last impulse has passed.
//!
//! A `Move` during a move re-plans from the current reference (the profile is rest-to-rest;
//! the velocity jumps to 0 there).

use super::{Ctx, Step};
use crate::setpoint::{MoveLimits, MovePlan};
use crate::shaper::Shaper;
use crate::stage::StageEvent;
use crate::types::{Axes, AXES};

/// A shaped move in progress.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MoveActivity {
    profiles: Axes<MovePlan>,
    shapers: Axes<Shaper>,
    target_um: Axes<f64>,
    t_s: f64,
}

impl MoveActivity {
    /// A move from `from_um` (the reference now) to `target_um` (`None`: the axis stays),
    /// each axis planned within `limits` and shaped by `shapers`.
    pub fn new(
        from_um: Axes<f64>,
        target_um: Axes<Option<f64>>,
        limits: &Axes<MoveLimits>,
        shapers: &Axes<Shaper>,
    ) -> MoveActivity {
        let mut profiles = [MovePlan::hold(0.0); AXES];
        let mut target = from_um;
        for axis in 0..AXES {
            let to = target_um[axis].unwrap_or(from_um[axis]);
            profiles[axis] = MovePlan::plan(from_um[axis], to, &limits[axis]);
            target[axis] = to;
        }
        MoveActivity {
            profiles,
            shapers: *shapers,
            target_um: target,
            t_s: 0.0,
        }
    }

    /// Duration of the shaped reference of `axis`, s.
    pub fn duration_s(&self, axis: usize) -> f64 {
        self.profiles[axis].duration_s() + self.shapers[axis].duration_s()
    }

    /// The final target, µm.
    pub fn target_um(&self) -> Axes<f64> {
        self.target_um
    }

    /// Whether the shaped reference of `axis` has come to rest.
    pub fn at_rest(&self, axis: usize) -> bool {
        self.t_s >= self.duration_s(axis)
    }

    /// One tick.
    pub fn advance(&mut self, ctx: &mut Ctx) -> Step {
        self.t_s += ctx.dt_s;
        let mut reference = [0.0; AXES];
        let mut velocity = [0.0; AXES];
        let mut done = true;
        for axis in 0..AXES {
            let plan = &self.profiles[axis];
            (reference[axis], velocity[axis]) = if self.at_rest(axis) {
                (plan.target_um(), 0.0)
            } else {
                self.shapers[axis].shape(self.t_s, |t| plan.sample(t))
            };
            done &= self.at_rest(axis);
        }
        let mut step = Step::follow(reference, self.target_um);
        step.velocity_um_per_s = velocity;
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
    use crate::shaper::{ShaperKind, DEFAULT_MODES};
    use crate::stage::activity::testkit::{TestPlant, DT};
    use crate::stage::StageConfig;
    use crate::stage::{SettleClock, SettleRule};

    /// The default stage's limits and shapers.
    fn planning(cfg: &StageConfig) -> (Axes<MoveLimits>, Axes<Shaper>) {
        let l = |a: usize| {
            cfg.profile
                .limits(cfg.encoder_max_speed_um_per_s, cfg.shaping.driver_lag_s[a])
        };
        let s = |a: usize| Shaper::new(cfg.shaping.shaper, cfg.shaping.mode[a]);
        ([l(0), l(1)], [s(0), s(1)])
    }

    #[test]
    fn the_reference_follows_the_profile_and_the_move_ends_settled() {
        let mut plant = TestPlant::at([5.0, 5.0]);
        let cfg = plant.cfg.clone();
        let (limits, shapers) = planning(&cfg);
        let mut m = MoveActivity::new([5.0, 5.0], [Some(12.0), None], &limits, &shapers);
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
        let profile_ticks = (m.duration_s(0) / DT) as u64;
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
        let (limits, shapers) = planning(&cfg);
        let mut m = MoveActivity::new([5.0, 5.0], [Some(12.0), Some(12.0)], &limits, &shapers);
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
        let (limits, shapers) = planning(&cfg);
        let mut m = MoveActivity::new([5.0, 5.0], [Some(8.0), Some(8.0)], &limits, &shapers);
        // The plant cannot reach 8 µm on Y.
        plant.limit_um = [f64::INFINITY, 7.0];
        for _ in 0..20_000 {
            let step = plant.advance(|ctx| m.advance(ctx));
            assert_eq!(step.end, None);
        }
        assert!(m.at_rest(1));
    }

    #[test]
    fn the_reference_is_the_plan_through_the_shaper_with_its_velocity() {
        let cfg = StageConfig {
            profile: crate::setpoint::ProfileConfig::derived(),
            ..StageConfig::default()
        };
        let (limits, shapers) = planning(&cfg);
        assert_eq!(shapers[0], Shaper::new(ShaperKind::Zvd, DEFAULT_MODES[0]));
        let mut m = MoveActivity::new([3.0, 15.0], [Some(15.0), Some(4.0)], &limits, &shapers);
        let plan = [
            MovePlan::plan(3.0, 15.0, &limits[0]),
            MovePlan::plan(15.0, 4.0, &limits[1]),
        ];
        let mut plant = TestPlant::at([3.0, 15.0]);
        let mut last = [3.0, 15.0];
        let mut t = 0.0;
        let mut ticks = 0;
        while !(m.at_rest(0) && m.at_rest(1)) {
            let step = plant.advance(|ctx| m.advance(ctx));
            t += DT;
            ticks += 1;
            for a in 0..AXES {
                let mut expected = 0.0;
                for (amp, delay) in shapers[a].impulses() {
                    expected += amp * plan[a].sample(t - delay).0;
                }
                let r = step.reference_um[a];
                assert!(
                    (r - expected).abs() < 1e-9,
                    "axis {a} at {t}: {r} vs {expected}"
                );
                // The velocity is the reference's rate (within the change of acceleration
                // over a tick).
                let rate = (r - last[a]) / DT;
                let v = step.velocity_um_per_s[a];
                assert!(
                    (rate - v).abs() < 0.05 * limits[a].max_velocity_um_per_s,
                    "{rate} vs {v}"
                );
                last[a] = r;
            }
            assert!(ticks < 1000, "a 12 µm move takes under 0.1 s");
        }
        // The plan plus one damped period of the slower mode.
        let td = 1.0 / (DEFAULT_MODES[0].frequency_hz * (1.0f64 - 0.05 * 0.05).sqrt());
        assert!((m.duration_s(0) - plan[0].duration_s() - td).abs() < 1e-12);
        assert!((ticks as f64 * DT - m.duration_s(0).max(m.duration_s(1))).abs() < 2.0 * DT);
        let step = plant.advance(|ctx| m.advance(ctx));
        assert_eq!(step.reference_um, [15.0, 4.0]);
        assert_eq!(step.velocity_um_per_s, [0.0; AXES]);
    }
}
