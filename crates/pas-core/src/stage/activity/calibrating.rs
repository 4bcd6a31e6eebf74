//! The calibrate activity: measures the LFFC boundary pairs (paper section 2) on the plant.
//!
//! Both axes at once, mode `pi`, each leg a gentle move ([`MoveLimits::GENTLE`]: unshaped,
//! slow, ending in a one-sided approach, so each boundary is reached on its branch without
//! passing it). The LFFC is the chord of the minor
//! loop between the two boundaries (the paper's Fig. 5 loop, 2 ↔ 16 µm): first to `b_max`
//! (this makes `b_max` the upper turning value), then down to `b_min` — approached from
//! above, on the branch that comes from `b_max` — settle `settle_s`, average the duty over
//! `average_s` → `dv_min`; then up to `b_max` — approached from below, on the branch from
//! `b_min` — settle, average → `dv_max`. By return-point memory the loop closes, so the pair
//! is the same whatever the history before the procedure. The new LFFC is used from then on
//! and reported in `CalibrationDone`. A result is reported but not used (`applied: false`)
//! when a boundary was not held within `calibrate.reach_tolerance_um` while averaging (a
//! stroke too short or a saturated driver would otherwise measure the duty limit) or a line
//! is invalid.

use super::{Ctx, Step};
use crate::lffc::LffcConfig;
use crate::setpoint::{MoveLimits, MovePlan};
use crate::stage::StageEvent;
use crate::types::{Axes, Mode, AXES};

/// Legs of the calibration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Leg {
    ToMax,
    AtMin,
    AtMax,
}

/// A calibration in progress.
#[derive(Debug, Clone, Copy)]
pub struct CalibrateActivity {
    leg: Leg,
    /// The LFFC boundaries being measured.
    boundaries: Axes<LffcConfig>,
    profiles: Axes<MovePlan>,
    target_um: Axes<f64>,
    t_s: f64,
    duty_sum: Axes<f64>,
    samples: u64,
    dv_min: Axes<f64>,
    /// Largest |reference − position| seen while averaging, per axis, over both boundaries.
    max_error_um: Axes<f64>,
}

impl CalibrateActivity {
    /// A calibration of the boundaries of `lffc`, starting from the reference `from_um`.
    pub fn new(lffc: Axes<LffcConfig>, from_um: Axes<f64>, cfg: &MoveLimits) -> CalibrateActivity {
        let mut c = CalibrateActivity {
            leg: Leg::ToMax,
            boundaries: lffc,
            profiles: [MovePlan::hold(0.0); AXES],
            target_um: from_um,
            t_s: 0.0,
            duty_sum: [0.0; AXES],
            samples: 0,
            dv_min: [0.0; AXES],
            max_error_um: [0.0; AXES],
        };
        c.plan(Leg::ToMax, from_um, cfg);
        c
    }

    fn plan(&mut self, leg: Leg, from_um: Axes<f64>, cfg: &MoveLimits) {
        self.leg = leg;
        self.t_s = 0.0;
        self.duty_sum = [0.0; AXES];
        self.samples = 0;
        for axis in 0..AXES {
            let l = self.boundaries[axis];
            let to = match leg {
                Leg::ToMax | Leg::AtMax => l.b_max_um,
                Leg::AtMin => l.b_min_um,
            };
            self.profiles[axis] = MovePlan::plan(from_um[axis], to, cfg);
            self.target_um[axis] = to;
        }
    }

    /// One tick.
    pub fn advance(&mut self, ctx: &mut Ctx) -> Step {
        let cal = ctx.cfg.calibrate;
        self.t_s += ctx.dt_s;
        let mut reference = [0.0; AXES];
        let mut done = true;
        let mut end_s: f64 = 0.0;
        for axis in 0..AXES {
            reference[axis] = self.profiles[axis].sample(self.t_s).0;
            done &= self.profiles[axis].done(self.t_s);
            end_s = end_s.max(self.profiles[axis].duration_s());
        }
        let mut step = Step::follow(reference, self.target_um);
        step.modes = Some([Mode::Pi; AXES]);
        let measuring = matches!(self.leg, Leg::AtMin | Leg::AtMax);
        let settled_at = end_s + if measuring { cal.settle_s } else { 0.0 };
        if !(done && self.t_s >= settled_at) {
            return step;
        }
        if measuring && self.t_s < settled_at + cal.average_s {
            for axis in 0..AXES {
                self.duty_sum[axis] += ctx.duty[axis];
                let e = (reference[axis] - ctx.position_um[axis]).abs();
                self.max_error_um[axis] = self.max_error_um[axis].max(e);
            }
            self.samples += 1;
            return step;
        }
        let n = self.samples.max(1) as f64;
        match self.leg {
            Leg::ToMax => self.plan(Leg::AtMin, reference, &MoveLimits::GENTLE),
            Leg::AtMin => {
                for axis in 0..AXES {
                    self.dv_min[axis] = self.duty_sum[axis] / n;
                }
                self.plan(Leg::AtMax, reference, &MoveLimits::GENTLE);
            }
            Leg::AtMax => {
                let mut lffc = [LffcConfig::default(); AXES];
                for axis in 0..AXES {
                    let old = self.boundaries[axis];
                    lffc[axis] = LffcConfig {
                        b_min_um: old.b_min_um,
                        dv_min: self.dv_min[axis],
                        b_max_um: old.b_max_um,
                        dv_max: self.duty_sum[axis] / n,
                    };
                }
                let max_error_um = self.max_error_um;
                let reached = (0..AXES).all(|a| max_error_um[a] <= cal.reach_tolerance_um);
                let applied = reached && lffc.iter().all(|l| l.validate().is_ok());
                if applied {
                    step.lffc = Some(lffc);
                }
                step.end = Some(StageEvent::CalibrationDone {
                    lffc,
                    applied,
                    max_error_um,
                });
            }
        }
        step.target_um = self.target_um;
        step
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::activity::testkit::TestPlant;

    fn run(plant: &mut TestPlant) -> (Axes<LffcConfig>, bool, Axes<f64>) {
        let lffc = plant.cfg.lffc;
        let start = plant.reference_um;
        let mut c = CalibrateActivity::new(lffc, start, &MoveLimits::GENTLE);
        for _ in 0..100_000 {
            let step = plant.advance(|ctx| c.advance(ctx));
            assert_eq!(step.modes, Some([Mode::Pi; AXES]));
            if let Some(StageEvent::CalibrationDone {
                lffc,
                applied,
                max_error_um,
            }) = step.end
            {
                assert_eq!(step.lffc.is_some(), applied);
                return (lffc, applied, max_error_um);
            }
        }
        panic!("the calibration did not end");
    }

    #[test]
    fn measures_the_duty_at_both_boundaries() {
        let mut plant = TestPlant::at([9.0, 9.0]);
        let (lffc, applied, max_error_um) = run(&mut plant);
        assert!(applied, "{max_error_um:?}");
        for l in lffc {
            // The test plant: duty = sqrt(pos / 30).
            assert!(
                (l.dv_min - (l.b_min_um / 30.0).sqrt()).abs() < 2e-3,
                "{l:?}"
            );
            assert!(
                (l.dv_max - (l.b_max_um / 30.0).sqrt()).abs() < 2e-3,
                "{l:?}"
            );
        }
        assert_eq!(plant.cfg.lffc, lffc, "the stage is handed the new LFFC");
    }

    #[test]
    fn a_boundary_not_held_is_reported_and_not_applied() {
        let mut plant = TestPlant::at([9.0, 9.0]);
        let before = plant.cfg.lffc;
        // X's stroke ends at 12 µm: the upper boundary (16 µm) cannot be held.
        plant.limit_um = [12.0, f64::INFINITY];
        let (_, applied, max_error_um) = run(&mut plant);
        assert!(!applied);
        assert!(max_error_um[0] > 3.0, "{max_error_um:?}");
        assert!(max_error_um[1] < 0.5, "{max_error_um:?}");
        assert_eq!(plant.cfg.lffc, before);
    }
}
