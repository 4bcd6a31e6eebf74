//! Replacing an axis's tuning at run time: [`AxisTuning`] (PI gains, the lightly damped mode
//! the shaper cancels, the driver lag the feedforward leads) and [`Stage::apply_tuning`].
//!
//! `apply_tuning` is called between ticks (it is plain data work: no allocation, a few
//! `exp`/`cos`), by whoever measured the axis — the daemon applying an identification, or
//! re-applying one kept from an earlier run at start. What changes, and when:
//! - the PI gains, from the next tick; the integral keeps its duty, so the output changes
//!   only by the change of `Kp · e` (none at rest);
//! - the mode: the input shaper of every move planned from now on (a move already running
//!   keeps the shaper it was planned with), and the notch when it is on and follows the
//!   mode (no `frequency_hz` of its own), from the next tick;
//! - the driver lag: the feedforward's lead from the next tick, and the limits of moves
//!   planned from now on when they are derived from the lag.
//!
//! [`Stage::config`] reports the tuning in use (its `pi`, `shaping.mode` and
//! `shaping.driver_lag_s`).

use super::command::{CommandError, CommandKind};
use super::Stage;
use crate::pi::PiConfig;
use crate::shaper::{validate_lag, ModeParams, Shaper};
use serde::{Deserialize, Serialize};

/// What an identification of one axis sets.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxisTuning {
    /// PI gains (for `pi`, `pi-lffc` and `pi-nn` alike).
    pub pi: PiConfig,
    /// The lowest lightly damped mode, which the input shaper cancels.
    pub mode: ModeParams,
    /// The driver's lag, s (0 = no lead).
    pub driver_lag_s: f64,
}

/// A refused [`Stage::apply_tuning`] for a bad axis index.
const NO_SUCH_AXIS: CommandError = CommandError::BadRequest("no such axis");
/// A refused [`Stage::apply_tuning`] for bad gains.
const BAD_PI: CommandError =
    CommandError::BadRequest("PI gains must be finite, kp >= 0 and ti > 0");
/// A refused [`Stage::apply_tuning`] for a bad mode or lag.
const BAD_MODE: CommandError = CommandError::BadRequest(
    "mode frequency must be finite and > 0, damping in [0, 1), driver lag finite and >= 0",
);

impl Stage {
    /// The tuning of `axis` in use (`None` for a bad axis).
    pub fn tuning(&self, axis: usize) -> Option<AxisTuning> {
        (axis < crate::AXES).then(|| AxisTuning {
            pi: self.ctrl[axis].pi(),
            mode: self.cfg.shaping.mode[axis],
            driver_lag_s: self.cfg.shaping.driver_lag_s[axis],
        })
    }

    /// Replaces the PI gains, the shaping mode and the driver lag of `axis` (see the
    /// [module docs](self)). Admitted as [`CommandKind::ApplyTuning`]: refused while
    /// faulted and while an activity other than a move runs (busy); checked first, so a
    /// refused tuning changes nothing.
    pub fn apply_tuning(&mut self, axis: usize, tuning: AxisTuning) -> Result<(), CommandError> {
        self.admit(CommandKind::ApplyTuning)?;
        if axis >= crate::AXES {
            return Err(NO_SUCH_AXIS);
        }
        tuning.pi.validate().map_err(|_| BAD_PI)?;
        tuning.mode.validate(axis).map_err(|_| BAD_MODE)?;
        validate_lag(axis, tuning.driver_lag_s).map_err(|_| BAD_MODE)?;
        self.ctrl[axis].set_pi(tuning.pi);
        self.cfg.pi[axis] = tuning.pi;
        self.cfg.shaping.mode[axis] = tuning.mode;
        self.cfg.shaping.driver_lag_s[axis] = tuning.driver_lag_s;
        self.shapers[axis] = Shaper::new(self.cfg.shaping.shaper, tuning.mode);
        self.move_limits[axis] = self
            .cfg
            .profile
            .limits(self.cfg.encoder_max_speed_um_per_s, tuning.driver_lag_s);
        // The notch follows the mode, and goes on or off with its damping
        // (`NotchConfig::below_damping`).
        let notch = self.cfg.shaping.notch[axis];
        if self.cfg.shaping.notch_on(axis) {
            let was_on = self.ctrl[axis].notch().is_some();
            let f = self.cfg.shaping.notch_frequency_hz(axis);
            self.ctrl[axis].set_notch(Some(f), notch.width_hz);
            if !was_on {
                // A new notch starts at rest at the feedback it now filters.
                self.ctrl[axis].settle_notch();
            }
        } else {
            self.ctrl[axis].set_notch(None, notch.width_hz);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shaper::{ShaperKind, DEFAULT_MODES};
    use crate::stage::{Command, PlantFacts, StageConfig};
    use crate::types::{Mode, AXES};

    const FACTS: PlantFacts = PlantFacts {
        safe_duty: [0.5; AXES],
        resolution_um: 0.061,
    };
    const DT: f64 = 1e-4;

    /// A stage holding in `pi` with the servo on, its measured position 1 µm below the
    /// reference on both axes.
    fn holding() -> Stage {
        let cfg = StageConfig {
            mode: Mode::Pi,
            start_in_safe_state: false,
            initial_duty: 0.5,
            ..StageConfig::default()
        };
        let mut s = Stage::new(&cfg, FACTS, 1);
        s.tick(Some([9.0; AXES]), DT);
        s.apply(Command::Servo(true)).unwrap();
        s.tick(Some([9.0; AXES]), DT);
        s
    }

    fn tuning() -> AxisTuning {
        AxisTuning {
            pi: PiConfig {
                kp_duty_per_um: 8.0e-3,
                ti_s: 2.0e-3,
            },
            mode: ModeParams {
                frequency_hz: 450.0,
                damping_ratio: 0.02,
            },
            driver_lag_s: 0.8e-3,
        }
    }

    #[test]
    fn a_tuning_replaces_the_gains_the_shaper_and_the_lag_of_one_axis() {
        let mut s = holding();
        let before = s.tuning(1).unwrap();
        let p0 = s.tick(Some([8.9, 8.9]), DT).sample.p;
        s.apply_tuning(0, tuning()).unwrap();
        assert_eq!(s.tuning(0), Some(tuning()));
        assert_eq!(s.tuning(1), Some(before), "the other axis keeps its tuning");
        assert_eq!(s.config().pi[0], tuning().pi);
        assert_eq!(s.config().shaping.mode[0], tuning().mode);
        assert_eq!(s.config().shaping.driver_lag_s[0], 0.8e-3);
        assert_eq!(
            s.shapers[0],
            Shaper::new(ShaperKind::Zvd, tuning().mode),
            "moves planned from now on use the new mode"
        );
        assert_eq!(s.shapers[1], Shaper::new(ShaperKind::Zvd, DEFAULT_MODES[1]));
        // The proportional term doubles with Kp, from the next tick, on that axis only.
        let p1 = s.tick(Some([8.9, 8.9]), DT).sample.p;
        assert!((p1[0] - 2.0 * p0[0]).abs() < 1e-12, "{p0:?} -> {p1:?}");
        assert_eq!(p1[1], p0[1]);
        assert_eq!(s.tuning(2), None);
    }

    #[test]
    fn a_notch_that_follows_the_mode_moves_with_it() {
        let mut cfg = StageConfig::default();
        cfg.shaping.notch[0].enabled = true;
        cfg.shaping.notch[1].enabled = true;
        cfg.shaping.notch[1].frequency_hz = Some(700.0);
        let mut s = Stage::new(&cfg, FACTS, 1);
        let f = |s: &Stage, a: usize| s.ctrl[a].notch().map(|n| n.frequency_hz());
        assert_eq!([f(&s, 0), f(&s, 1)], [Some(600.0), Some(700.0)]);
        s.apply_tuning(0, tuning()).unwrap();
        s.apply_tuning(1, tuning()).unwrap();
        assert_eq!(f(&s, 0), Some(450.0), "follows the mode");
        assert_eq!(f(&s, 1), Some(700.0), "its own frequency");
        assert!(holding().ctrl[0].notch().is_none(), "off by default");
    }

    #[test]
    fn a_lightly_damped_mode_switches_the_notch_on_bumplessly_and_a_damped_one_off() {
        let mut s = holding();
        assert!(s.ctrl[0].notch().is_none());
        s.tick(Some([8.9, 8.9]), DT);
        let d0 = s.tick(Some([8.9, 8.9]), DT).duty[0];
        s.apply_tuning(0, tuning()).unwrap(); // ζ 0.02
        assert_eq!(s.ctrl[0].notch().map(|n| n.frequency_hz()), Some(450.0));
        assert!(s.ctrl[1].notch().is_none(), "the other axis keeps its mode");
        // New gains change the duty by the change of Kp·e: 0.004 → 0.008 at 0.1 µm.
        let d1 = s.tick(Some([8.9, 8.9]), DT).duty[0];
        assert!((d1 - d0 - 4.0e-4).abs() < 1e-4, "{d0} -> {d1}");
        let mut damped = tuning();
        damped.mode.damping_ratio = 0.05;
        s.apply_tuning(0, damped).unwrap();
        assert!(s.ctrl[0].notch().is_none(), "ζ 0.05: off again");
    }

    #[test]
    fn the_stage_config_checks_its_shaping() {
        let mut cfg = StageConfig::default();
        cfg.shaping.mode[1].damping_ratio = -0.1;
        assert!(matches!(
            cfg.validate(),
            Err(crate::stage::ConfigError::Shaping(_))
        ));
    }

    #[test]
    fn a_refused_tuning_changes_nothing() {
        let mut s = holding();
        let before = [s.tuning(0), s.tuning(1)];
        let mut bad = tuning();
        bad.pi.ti_s = 0.0;
        assert!(matches!(
            s.apply_tuning(0, bad),
            Err(CommandError::BadRequest(_))
        ));
        let mut bad = tuning();
        bad.mode.frequency_hz = f64::NAN;
        assert!(s.apply_tuning(1, bad).is_err());
        let mut bad = tuning();
        bad.mode.damping_ratio = 1.5;
        assert!(s.apply_tuning(1, bad).is_err());
        let mut bad = tuning();
        bad.driver_lag_s = -1.0;
        assert!(s.apply_tuning(1, bad).is_err());
        assert_eq!(s.apply_tuning(2, tuning()), Err(NO_SUCH_AXIS));
        assert_eq!([s.tuning(0), s.tuning(1)], before);
        // Busy while training, refused while faulted.
        s.apply(Command::StartTraining {
            axes: [true; AXES],
            budget_s: 10.0,
        })
        .unwrap();
        assert!(matches!(
            s.apply_tuning(0, tuning()),
            Err(CommandError::Busy(_))
        ));
        s.apply(Command::Fault(crate::stage::FaultKind::MissedDeadlines))
            .unwrap();
        assert!(matches!(
            s.apply_tuning(0, tuning()),
            Err(CommandError::Fault(_))
        ));
        assert_eq!([s.tuning(0), s.tuning(1)], before);
        // Allowed during a move.
        let mut s = holding();
        s.apply(Command::Move {
            target_um: [Some(12.0), None],
        })
        .unwrap();
        assert_eq!(s.apply_tuning(0, tuning()), Ok(()));
    }

    #[test]
    fn the_feedforward_leads_a_move_by_the_driver_lag() {
        // Two stages in pi-lffc on a test plant that follows the reference exactly, one with
        // the lead and one without: the LFFC differs by slope·lag·velocity while moving, and
        // not at rest.
        let run = |lag_s: f64| {
            let cfg = StageConfig {
                mode: Mode::PiLffc,
                start_in_safe_state: false,
                initial_duty: 0.5,
                // The derived limits for a 1.25 ms lag, for both stages.
                profile: crate::setpoint::ProfileConfig {
                    derive_from_stage: false,
                    max_velocity_um_per_s: 3050.0,
                    max_accel_um_per_s2: 2.0 * 3050.0 / 1.25e-3,
                    max_jerk_um_per_s3: 4.0 * 3050.0 / (1.25e-3 * 1.25e-3),
                    final_approach_um: 0.0,
                    ..Default::default()
                },
                shaping: crate::shaper::ShapingConfig {
                    driver_lag_s: [lag_s; AXES],
                    ..Default::default()
                },
                ..StageConfig::default()
            };
            let mut s = Stage::new(&cfg, FACTS, 1);
            s.tick(Some([5.0; AXES]), DT);
            s.apply(Command::Servo(true)).unwrap();
            s.tick(Some([5.0; AXES]), DT);
            s.apply(Command::Move {
                target_um: [Some(12.0), None],
            })
            .unwrap();
            let mut pos = [5.0; AXES];
            let mut lffc = Vec::new();
            for _ in 0..200 {
                let t = s.tick(Some(pos), DT);
                pos = t.sample.reference_um;
                lffc.push((t.sample.reference_um[0], t.sample.lffc[0]));
            }
            lffc
        };
        let (led, plain) = (run(1.25e-3), run(0.0));
        let slope = {
            let l = crate::lffc::DEFAULT_AXES[0];
            (l.dv_max - l.dv_min) / (l.b_max_um - l.b_min_um)
        };
        let mut largest: f64 = 0.0;
        for k in 1..led.len() {
            assert_eq!(led[k].0, plain[k].0, "the reference is the same");
            let v = (led[k].0 - led[k - 1].0) / DT;
            let lead = led[k].1 - plain[k].1;
            assert!((lead - slope * 1.25e-3 * v).abs() < 0.05 * slope * 1.25e-3 * 3050.0 + 1e-12);
            largest = largest.max(lead);
        }
        assert!(largest > 0.9 * slope * 1.25e-3 * 3050.0, "{largest}");
        assert_eq!(
            led.last().unwrap().1,
            plain.last().unwrap().1,
            "no lead at rest"
        );
    }
}
