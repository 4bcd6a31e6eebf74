//! Per-axis controller composing LFFC, NN, PI and the limiter by mode.
//!
//! # Mapping to the paper's Fig. 8
//! Fig. 8 puts the trained NN inverse model in parallel with the PI: the PI acts on the
//! position error, the inverse model maps the reference (and the turning value) to the duty
//! the plant needs, and the two are summed into the PWM duty. In this crate the inverse model
//! is, as in eqs (3)–(4), `LFFC + NN`: the LFFC carries the straight line and the NN the
//! nonlinear correction it was trained to add (Fig. 6 trains the NN *on top of* the LFFC).
//! So, per axis:
//!
//! ```text
//! open     duty = fixed (drive)
//! lffc     duty = LFFC(ref)                              eqs 1–2, open loop
//! lffc-nn  duty = LFFC(ref) + NN(ref_n, TV_n)            eqs 3–4, open loop (Fig. 6)
//! pi       duty = PI(ref − act)
//! pi-lffc  duty = LFFC(ref) + PI(ref − act)              the NN's baseline
//! pi-nn    duty = LFFC(ref) + NN(ref_n, TV_n) + PI(ref − act)   Fig. 8
//! ```
//!
//! The PI sees the duty range left by the feedforward, `[0 − ff, 1 − ff]`, so its
//! anti-windup acts on the real actuator limits; the sum passes the output [`Limiter`].
//! The NN term is computed by the caller (one [`crate::compensator::Compensator`] call
//! for both axes) and passed in.

use crate::lffc::LffcConfig;
use crate::limiter::{Limiter, LimiterConfig};
use crate::pi::{Pi, PiConfig};
use crate::types::{Breakdown, Mode};

/// Result of one controller update.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Update {
    /// Every term; `total` is the limited duty to write.
    pub breakdown: Breakdown,
    /// The raw sum was not finite; `total` is the last safe duty (the caller latches a fault).
    pub non_finite: bool,
}

/// The controller of one axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisController {
    lffc: LffcConfig,
    pi: Pi,
    limiter: Limiter,
    /// Duty added before the limiter in closed-loop modes (identification's excitation).
    excitation: f64,
}

impl AxisController {
    /// A controller holding `initial_duty`.
    pub fn new(
        lffc: LffcConfig,
        pi: PiConfig,
        limiter: LimiterConfig,
        initial_duty: f64,
    ) -> AxisController {
        AxisController {
            lffc,
            pi: Pi::new(pi),
            limiter: Limiter::new(limiter, initial_duty),
            excitation: 0.0,
        }
    }

    /// The LFFC in use.
    pub fn lffc(&self) -> LffcConfig {
        self.lffc
    }

    /// Replaces the LFFC (e.g. after calibration).
    pub fn set_lffc(&mut self, lffc: LffcConfig) {
        self.lffc = lffc;
    }

    /// The PI gains in use.
    pub fn pi(&self) -> PiConfig {
        self.pi.config()
    }

    /// Replaces the PI gains (the integral's duty is kept: no bump).
    pub fn set_pi(&mut self, pi: PiConfig) {
        self.pi.set_config(pi);
    }

    /// Sets the duty added to the output before the limiter in the closed-loop modes from
    /// the next update (identification's excitation; 0 otherwise).
    pub fn set_excitation(&mut self, duty: f64) {
        self.excitation = duty;
    }

    /// The last duty written.
    pub fn last_duty(&self) -> f64 {
        self.limiter.last_duty()
    }

    /// The feedforward of `mode` for `reference_um` and the NN term `nn`.
    #[inline]
    pub fn feedforward(&self, mode: Mode, reference_um: f64, nn: f64) -> (f64, f64) {
        let lffc = if mode.uses_lffc() {
            self.lffc.output(reference_um)
        } else {
            0.0
        };
        let nn = if mode.uses_nn() { nn } else { 0.0 };
        (lffc, nn)
    }

    /// Bumpless engage of `mode`: sets the PI integral so that the next update with the same
    /// inputs gives the last duty written.
    pub fn engage(&mut self, mode: Mode, reference_um: f64, position_um: f64, nn: f64) {
        let (lffc, nn) = self.feedforward(mode, reference_um, nn);
        let ff = lffc + nn;
        let last = self.limiter.last_duty();
        self.pi
            .engage(reference_um - position_um, last - ff, -ff, 1.0 - ff);
    }

    /// One update in `mode` (not `open`; see [`AxisController::hold`]).
    #[inline]
    pub fn update(
        &mut self,
        mode: Mode,
        reference_um: f64,
        position_um: f64,
        nn: f64,
        dt_s: f64,
    ) -> Update {
        let (lffc, nn) = self.feedforward(mode, reference_um, nn);
        let ff = lffc + nn;
        let (p, i, fb) = if mode.uses_pi() {
            let out = self
                .pi
                .update(reference_um - position_um, dt_s, -ff, 1.0 - ff);
            (out.p, out.i, out.output)
        } else {
            (0.0, 0.0, 0.0)
        };
        let raw = if mode == Mode::Open {
            self.limiter.last_duty()
        } else {
            ff + fb + self.excitation
        };
        let l = self.limiter.apply(raw, dt_s);
        Update {
            breakdown: Breakdown {
                lffc,
                nn,
                p,
                i,
                total: l.duty,
            },
            non_finite: l.non_finite,
        }
    }

    /// Open loop: writes `duty` (through the limiter); no feedforward, no feedback.
    #[inline]
    pub fn hold(&mut self, duty: f64, dt_s: f64) -> Update {
        let l = self.limiter.apply(duty, dt_s);
        Update {
            breakdown: Breakdown {
                total: l.duty,
                ..Breakdown::default()
            },
            non_finite: l.non_finite,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ctrl() -> AxisController {
        AxisController::new(
            LffcConfig::default(),
            PiConfig {
                kp_duty_per_um: 0.01,
                ti_s: 0.01,
            },
            LimiterConfig::default(),
            0.5,
        )
    }

    #[test]
    fn modes_compose_the_terms() {
        let lffc = LffcConfig::default();
        for mode in Mode::ALL {
            let mut c = ctrl();
            let u = c.update(mode, 10.0, 9.0, 0.02, 1e-4).breakdown;
            assert_eq!(u.lffc != 0.0, mode.uses_lffc(), "{mode}");
            assert_eq!(u.nn != 0.0, mode.uses_nn(), "{mode}");
            assert_eq!(u.p != 0.0, mode.uses_pi(), "{mode}");
            if mode.uses_lffc() {
                assert!((u.lffc - lffc.output(10.0)).abs() < 1e-12);
            }
            if mode != Mode::Open {
                let sum = u.lffc + u.nn + u.p + u.i;
                assert!((u.total - sum.clamp(0.0, 1.0)).abs() < 1e-12, "{mode}");
            } else {
                assert_eq!(u.total, 0.5);
            }
        }
    }

    #[test]
    fn engage_is_bumpless_across_modes() {
        let mut c = ctrl();
        c.hold(0.63, 1e-4);
        for mode in [Mode::Pi, Mode::PiLffc, Mode::PiNn] {
            c.engage(mode, 10.0, 9.5, 0.03);
            let u = c.update(mode, 10.0, 9.5, 0.03, 0.0);
            assert!((u.breakdown.total - 0.63).abs() < 1e-9, "{mode}");
        }
    }

    #[test]
    fn output_stays_in_range_and_non_finite_is_held() {
        let mut c = ctrl();
        let u = c.update(Mode::PiNn, 1e9, 0.0, 0.0, 1e-4);
        assert_eq!(u.breakdown.total, 1.0);
        let u = c.update(Mode::PiNn, 10.0, 10.0, f64::NAN, 1e-4);
        assert!(u.non_finite);
        assert_eq!(u.breakdown.total, 1.0);
    }
}
