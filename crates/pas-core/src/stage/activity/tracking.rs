//! The track activity: a shaped move to the trajectory's start point, then the trajectory
//! itself; the errors over its measured window (after the ramp-in) end it in `TrackDone`.
//!
//! The approach is planned and shaped like a move ([`super::approach`]). The trajectory itself
//! is not shaped (it is smooth, with nothing near the mode, and a shaper's delay would show
//! as tracking error); its velocity goes with the reference so that the stage leads the
//! feedforward by the driver lag, which removes the lag's share of the tracking error.

use super::approach::Approach;
use super::{Ctx, Step};
use crate::setpoint::{ErrorStats, MoveLimits, Trajectory, TrajectoryRun};
use crate::shaper::Shaper;
use crate::stage::StageEvent;
use crate::types::{Axes, AXES};

/// A trajectory in progress.
#[derive(Debug, Clone, Copy)]
pub struct TrackActivity {
    run: TrajectoryRun,
    approach: Approach,
    /// Time since the trajectory started (after the approach), s.
    t_s: f64,
    stats: ErrorStats,
}

impl TrackActivity {
    /// `traj` from the reference `from_um` (it moves to the start point first, planned
    /// within `limits` and shaped by `shapers`), its rate ramped over `ramp_cycles` periods.
    pub fn new(
        traj: Trajectory,
        from_um: Axes<f64>,
        limits: &Axes<MoveLimits>,
        shapers: &Axes<Shaper>,
        ramp_cycles: f64,
    ) -> TrackActivity {
        let run = TrajectoryRun::new(traj, ramp_cycles);
        TrackActivity {
            run,
            approach: Approach::new(from_um, run.start_um(), limits, shapers),
            t_s: 0.0,
            stats: ErrorStats::default(),
        }
    }

    /// Where the trajectory starts, µm.
    pub fn start_um(&self) -> Axes<f64> {
        self.run.start_um()
    }

    /// The trajectory's timing.
    pub fn run(&self) -> &TrajectoryRun {
        &self.run
    }

    /// Time since the trajectory itself started (after the approach), s; `None` while
    /// approaching. After [`TrackActivity::advance`] it is that tick's time.
    pub fn trajectory_time_s(&self) -> Option<f64> {
        (!self.approach.running()).then_some(self.t_s)
    }

    /// One tick.
    pub fn advance(&mut self, ctx: &mut Ctx) -> Step {
        if let Some(step) = self.approach.step(ctx.dt_s) {
            return step;
        }
        self.t_s += ctx.dt_s;
        let (r, velocity) = self.run.reference_and_velocity(self.t_s);
        if self.run.measuring(self.t_s) {
            // The same pairing as a recorded Sample: this tick's reference and this tick's
            // measured position.
            let mut e = [0.0; AXES];
            for axis in 0..AXES {
                e[axis] = r[axis] - ctx.position_um[axis];
            }
            self.stats.add(e);
        }
        let mut step = Step::follow(r, r);
        step.velocity_um_per_s = velocity;
        if self.run.done(self.t_s) {
            step.end = Some(StageEvent::TrackDone {
                max_error_um: self.stats.max_um(),
                rms_error_um: self.stats.rms_um(),
            });
        }
        step
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::activity::testkit::{TestPlant, DT};

    #[test]
    fn approach_then_trajectory_then_track_done_with_the_errors() {
        let mut plant = TestPlant::at([3.0, 3.0]);
        let traj = Trajectory::Circle {
            radius_um: 4.0,
            freq_hz: 5.0,
            center_um: [9.0, 9.0],
            cycles: 1.0,
        };
        let limits = [MoveLimits::GENTLE; AXES];
        let mut t = TrackActivity::new(traj, [3.0, 3.0], &limits, &[Shaper::identity(); AXES], 1.0);
        let start = t.start_um();
        let mut ticks = 0;
        let mut end = None;
        let mut at_start = false;
        while end.is_none() && ticks < 100_000 {
            let step = plant.advance(|ctx| t.advance(ctx));
            ticks += 1;
            if t.approach.running() {
                assert_eq!(step.target_um, start);
            } else {
                at_start = true;
                assert_eq!(step.target_um, step.reference_um);
                let c = [9.0, 9.0];
                let r = ((step.reference_um[0] - c[0]).powi(2)
                    + (step.reference_um[1] - c[1]).powi(2))
                .sqrt();
                assert!(
                    r <= 4.0 + 1e-9,
                    "the reference stays on or inside the circle"
                );
            }
            end = step.end;
        }
        assert!(at_start);
        let Some(StageEvent::TrackDone {
            max_error_um,
            rms_error_um,
        }) = end
        else {
            panic!("no TrackDone: {end:?}");
        };
        // The plant lags 1 ms behind a 5 Hz, 4 µm circle: ~0.13 µm of error.
        for a in 0..AXES {
            assert!(
                max_error_um[a] > 0.05 && max_error_um[a] < 0.3,
                "{max_error_um:?}"
            );
            assert!(rms_error_um[a] > 0.0 && rms_error_um[a] <= max_error_um[a]);
        }
        // One cycle at 5 Hz plus the ramp-in and the approach.
        assert!((ticks as f64) * DT > 0.2, "{ticks}");
    }
}
