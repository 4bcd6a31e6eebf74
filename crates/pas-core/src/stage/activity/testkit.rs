//! A small test plant for the activities' unit tests: an ideal servo whose position follows
//! the activity's reference with a 1 ms lag (optionally clipped to a stroke), and whose duty
//! is the static inverse of `position = 30 µm · duty²`.

use super::{Ctx, Step};
use crate::compensator::Compensator;
use crate::stage::{SettleClock, StageConfig};
use crate::types::{Axes, AXES};

/// Tick period of the tests, s.
pub const DT: f64 = 1e-4;

/// Position resolution of the test plant, µm.
pub const RESOLUTION_UM: f64 = 0.061;

/// The test plant and the state the stage would hold around an activity.
pub struct TestPlant {
    pub cfg: StageConfig,
    pub position_um: Axes<f64>,
    pub reference_um: Axes<f64>,
    pub target_um: Axes<f64>,
    pub duty: Axes<f64>,
    pub comp: Compensator,
    /// Largest position per axis (a stroke that ends early).
    pub limit_um: Axes<f64>,
    /// The settle clocks, updated as the stage does (before the activity, against the
    /// previous tick's target).
    pub settle: Axes<SettleClock>,
    /// The hysteresis sweep's record.
    pub sweep: Box<crate::hysteresis::SweepRecord>,
}

impl TestPlant {
    /// At rest at `position_um`, reference there.
    pub fn at(position_um: Axes<f64>) -> TestPlant {
        let cfg = StageConfig::default();
        let settle = [0, 1].map(|a| SettleClock::new(cfg.settle[a].rule(RESOLUTION_UM)));
        let comp = Compensator::new(&cfg.nn, 1);
        let mut p = TestPlant {
            cfg,
            position_um,
            reference_um: position_um,
            target_um: position_um,
            duty: [0.0; AXES],
            comp,
            limit_um: [f64::INFINITY; AXES],
            settle,
            sweep: Box::default(),
        };
        p.update_duty();
        p
    }

    fn update_duty(&mut self) {
        for a in 0..AXES {
            self.duty[a] = (self.position_um[a].max(0.0) / 30.0).sqrt();
        }
    }

    /// One tick: builds the context, runs `f` (the activity's `advance`), then lets the plant
    /// follow the reference it returned.
    pub fn advance(&mut self, f: impl FnOnce(&mut Ctx) -> Step) -> Step {
        for a in 0..AXES {
            self.settle[a].update(self.target_um[a], self.position_um[a], DT);
        }
        let mut ctx = Ctx {
            cfg: &self.cfg,
            settle: self.settle,
            resolution_um: RESOLUTION_UM,
            dt_s: DT,
            position_um: self.position_um,
            reference_um: self.reference_um,
            target_um: self.target_um,
            turning_n: [0.5; AXES],
            duty: self.duty,
            feedback_duty: [0.0; AXES],
            integral_duty: [0.0; AXES],
            lffc: self.cfg.lffc,
            safe_duty: [0.5; AXES],
            comp: &mut self.comp,
            sweep: &mut self.sweep,
        };
        let step = f(&mut ctx);
        self.reference_um = step.reference_um;
        self.target_um = step.target_um;
        if let Some(l) = step.lffc {
            self.cfg.lffc = l;
        }
        if step.modes.is_some_and(|m| m.iter().any(|m| m.uses_nn())) {
            // As the stage does: the NN sees this tick's reference (a BPG step must use the
            // inputs of the output it judges).
            let ws = self.cfg.workspace;
            let mut ref_n = [0.0; AXES];
            for a in 0..AXES {
                ref_n[a] = ws.normalize(a, step.reference_um[a]);
            }
            self.comp.output(ref_n, [0.5; AXES]);
        }
        for a in 0..AXES {
            let p = self.position_um[a] + (step.reference_um[a] - self.position_um[a]) * DT / 1e-3;
            self.position_um[a] = p.min(self.limit_um[a]);
        }
        self.update_duty();
        step
    }
}
