//! The train activity: runs the [`Trainer`] (section 3, see [`crate::train`]), which decides
//! the reference and, per axis, the phase — `Approach` servos with mode `pi`, `Step` applies
//! LFFC + NN open loop (mode `lffc-nn`, Fig. 6). SSE reports become `TrainProgress` events;
//! the end (budget, plateau) is `TrainDone`. Aborting (`Stop`, `StopTraining`, `Servo(false)`,
//! a fault) reports `TrainDone` with `requested` and holds the measured position (the axes may
//! have been running open loop).

use super::{Aborted, Ctx, Step};
use crate::stage::StageEvent;
use crate::train::{TrainConfig, TrainPhase, TrainStopReason, Trainer};
use crate::types::{Axes, Mode, Workspace, AXES};

/// A training in progress.
#[derive(Debug, Clone)]
pub struct TrainActivity {
    trainer: Trainer,
    last_sse: Axes<f64>,
}

impl TrainActivity {
    /// A training of the axes in `axes` for at most `budget_s` s of tick time.
    pub fn new(
        cfg: &TrainConfig,
        workspace: &Workspace,
        axes: Axes<bool>,
        budget_s: f64,
        seed: u64,
    ) -> TrainActivity {
        TrainActivity {
            trainer: Trainer::new(cfg, workspace, axes, budget_s, seed),
            last_sse: [0.0; AXES],
        }
    }

    /// The trainer.
    pub fn trainer(&self) -> &Trainer {
        &self.trainer
    }

    /// One tick.
    pub fn advance(&mut self, ctx: &mut Ctx) -> Step {
        self.trainer
            .observe_loop(ctx.position_um, ctx.duty, &ctx.lffc, ctx.dt_s);
        let t = self
            .trainer
            .tick(ctx.position_um, ctx.turning_n, ctx.comp, ctx.dt_s);
        let mut modes = [Mode::Pi; AXES];
        for axis in 0..AXES {
            modes[axis] = match t.phase[axis] {
                TrainPhase::Approach => Mode::Pi,
                TrainPhase::Step => Mode::LffcNn,
            };
        }
        let mut step = Step::follow(t.reference_um, t.reference_um);
        step.modes = Some(modes);
        if let Some(p) = t.progress {
            self.last_sse = p.sse;
            step.event = Some(StageEvent::TrainProgress(p));
        }
        if let Some(reason) = t.done {
            step.end = Some(StageEvent::TrainDone {
                reason,
                sse: self.last_sse,
            });
        }
        step
    }

    /// Ends the training now (the weights learned so far stay).
    pub fn abort(&self) -> Aborted {
        Aborted {
            event: Some(StageEvent::TrainDone {
                reason: TrainStopReason::Requested,
                sse: self.last_sse,
            }),
            hold_position: true,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::activity::testkit::TestPlant;

    #[test]
    fn phases_map_to_modes_progress_is_reported_and_the_budget_ends_it() {
        let mut plant = TestPlant::at([9.0, 9.0]);
        let cfg = TrainConfig {
            sse_window: 20,
            plateau_stop: false,
            ..TrainConfig::default()
        };
        let ws = plant.cfg.workspace;
        let mut t = TrainActivity::new(&cfg, &ws, [true, false], 2.0, 7);
        let mut saw = (false, false, 0);
        let mut end = None;
        for _ in 0..30_000 {
            let step = plant.advance(|ctx| t.advance(ctx));
            let modes = step.modes.expect("training sets the modes");
            assert_eq!(modes[1], Mode::Pi, "the untrained axis is servoed");
            saw.0 |= modes[0] == Mode::Pi;
            saw.1 |= modes[0] == Mode::LffcNn;
            if let Some(StageEvent::TrainProgress(_)) = step.event {
                saw.2 += 1;
            }
            if step.end.is_some() {
                end = step.end;
                break;
            }
        }
        assert!(saw.0 && saw.1, "both phases: {saw:?}");
        assert!(saw.2 > 0, "progress reported");
        assert!(matches!(
            end,
            Some(StageEvent::TrainDone {
                reason: TrainStopReason::Budget,
                ..
            })
        ));
        assert!(plant.comp.stats().updates[0] > 0, "BPG updates made");
        assert_eq!(plant.comp.stats().updates[1], 0);
    }

    #[test]
    fn abort_reports_requested_and_holds_the_position() {
        let ws = TestPlant::at([9.0; AXES]).cfg.workspace;
        let t = TrainActivity::new(&TrainConfig::default(), &ws, [true, true], 10.0, 1);
        let a = t.abort();
        assert!(a.hold_position);
        assert!(matches!(
            a.event,
            Some(StageEvent::TrainDone {
                reason: TrainStopReason::Requested,
                ..
            })
        ));
    }
}
