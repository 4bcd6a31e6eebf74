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
//! pi-pim   duty = PIM⁻¹(ref) + PI(ref − act)             the identified inverse model
//! ```
//!
//! In `pi-pim` the inverse hysteresis model ([`crate::hysteresis`]) replaces the LFFC: it
//! is a model of the whole duty → position map, the straight line included. Its duty is
//! computed by the caller (the stage holds the model's state) and passed in the `nn` slot,
//! the model-based feedforward term; the breakdown (and so status and recordings) reports it
//! as `nn`, with `lffc` 0.
//!
//! The PI sees the duty range left by the feedforward and the added duty (identification's
//! excitation, a learned correction), `[0 − ff, 1 − ff]`, so its anti-windup acts on the
//! real actuator limits; the sum passes the output [`Limiter`].
//! The NN term is computed by the caller (one [`crate::compensator::Compensator`] call
//! for both axes) and passed in.
//!
//! # Feedforward reference
//! The feedforward (LFFC, and the NN's input, computed by the caller) is evaluated at its own
//! reference, `ff_reference_um`: the stage passes the reference led by the driver's lag
//! (`r + lag·ṙ`, the inverse of a first-order lag), while the PI acts on `r − act`.
//!
//! # Notch
//! With a [`Notch`] set ([`AxisController::set_notch`]), the feedback `p + i` passes it
//! before it is added to the feedforward: `duty = limit(ff + notch(p + i))`. The breakdown's
//! `p` and `i` are the PI's terms before the notch. Engaging settles the notch at the
//! feedback it engages with, so the switch stays bumpless.
//!
//! # Model-linearized feedback
//! [`AxisController::update_linearized`] replaces the duty PI by the position-unit PI of
//! [`crate::model_feedback`] whose output passes through the hysteresis model's inverse:
//! `duty = limit(Γ⁻¹(y_ff + notch(Kp·e + I)) + added)`; the notch then filters the position
//! correction. The stage decides where it is used and advances the model's state.

use crate::hysteresis::{AxisModel, ModelState};
use crate::lffc::LffcConfig;
use crate::limiter::{Limiter, LimiterConfig};
use crate::model_feedback::{ModelFeedback, ModelFeedbackConfig, Saturation};
use crate::pi::{Pi, PiConfig};
use crate::shaper::Notch;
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
    notch: Option<Notch>,
    limiter: Limiter,
    /// Duty added before the limiter in closed-loop modes (identification's excitation,
    /// a learned correction).
    excitation: f64,
    /// The feedback (`p + i`, after the notch) of the last update, duty (0 in a mode
    /// without PI and while holding).
    last_feedback: f64,
    /// The position correction before the notch of the last update, µm, if that update was
    /// the model-linearized feedback's (where a notch switched on settles: it filters µm
    /// there, not duty).
    last_correction_um: Option<f64>,
    /// The model-linearized PI ([`crate::model_feedback`]).
    lin: ModelFeedback,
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
            notch: None,
            limiter: Limiter::new(limiter, initial_duty),
            excitation: 0.0,
            last_feedback: 0.0,
            last_correction_um: None,
            lin: ModelFeedback::default(),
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

    /// Replaces the PI gains without a step of the feedback at `error_um`, the error of the
    /// last update ([`Pi::set_config_bumpless`]).
    pub fn set_pi_bumpless(&mut self, pi: PiConfig, error_um: f64) {
        self.pi.set_config_bumpless(pi, error_um);
    }

    /// Settles the notch (if any) at what it filtered in the last update: a notch just
    /// switched on starts at rest there, so the duty does not step. That is the feedback's
    /// duty after the duty PI, and the position correction, µm, after the model-linearized
    /// feedback ([`AxisController::update_linearized`]).
    pub fn settle_notch(&mut self) {
        if let Some(n) = &mut self.notch {
            n.settle_at(self.last_correction_um.unwrap_or(self.last_feedback));
        }
    }

    /// Multiplies the PI's gains by `scale` from the next update on ([`Pi::set_gain_scale`]:
    /// the gain schedule, [`crate::gain_schedule`]).
    #[inline]
    pub fn set_gain_scale(&mut self, scale: f64) {
        self.pi.set_gain_scale(scale);
    }

    /// The PI's gain scale in use.
    pub fn gain_scale(&self) -> f64 {
        self.pi.gain_scale()
    }

    /// Sets the duty added to the output before the limiter in the closed-loop modes from
    /// the next update (identification's excitation; 0 otherwise).
    pub fn set_excitation(&mut self, duty: f64) {
        self.excitation = duty;
    }

    /// Adds `duty` to the PI's integral ([`Pi::shift_integral`]): a learned correction that
    /// takes over what the integral held, without a step of the duty.
    pub fn shift_integral(&mut self, duty: f64) {
        self.pi.shift_integral(duty);
    }

    /// The notch on the feedback (`None`: none).
    pub fn notch(&self) -> Option<&Notch> {
        self.notch.as_ref()
    }

    /// Sets (or removes) the notch on the feedback. A notch replaced by one of another
    /// frequency keeps its state (no bump).
    pub fn set_notch(&mut self, frequency_hz: Option<f64>, width_hz: f64) {
        self.notch = match (frequency_hz, self.notch) {
            (None, _) => None,
            (Some(f), Some(mut n)) => {
                n.retune(f, width_hz);
                Some(n)
            }
            (Some(f), None) => Some(Notch::new(f, width_hz)),
        };
    }

    /// The feedback (`p + i`, after the notch) of the last update, duty: what the PI had to
    /// add to the feedforward (0 in a mode without PI and while holding).
    pub fn last_feedback(&self) -> f64 {
        self.last_feedback
    }

    /// The PI's integral term, duty.
    pub fn integral(&self) -> f64 {
        self.pi.integral()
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
        let nn = if mode.uses_nn() || mode.uses_pim() {
            nn
        } else {
            0.0
        };
        (lffc, nn)
    }

    /// Bumpless engage of `mode`: sets the PI integral so that the next update with the same
    /// inputs gives the last duty written.
    pub fn engage(
        &mut self,
        mode: Mode,
        reference_um: f64,
        ff_reference_um: f64,
        position_um: f64,
        nn: f64,
    ) {
        let (lffc, nn) = self.feedforward(mode, ff_reference_um, nn);
        let ff = lffc + nn + self.excitation;
        let last = self.limiter.last_duty();
        self.pi
            .engage(reference_um - position_um, last - ff, -ff, 1.0 - ff);
        if let Some(n) = &mut self.notch {
            n.settle_at(last - ff);
        }
    }

    /// One update in `mode` (not `open`; see [`AxisController::hold`]): the feedforward at
    /// `ff_reference_um`, the PI on `reference_um − position_um`.
    #[inline]
    pub fn update(
        &mut self,
        mode: Mode,
        reference_um: f64,
        ff_reference_um: f64,
        position_um: f64,
        nn: f64,
        dt_s: f64,
    ) -> Update {
        let (lffc, nn) = self.feedforward(mode, ff_reference_um, nn);
        // The range the PI may use is what the feedforward and the added duty leave.
        let ff = lffc + nn + self.excitation;
        let (p, i, fb) = if mode.uses_pi() {
            let out = self
                .pi
                .update(reference_um - position_um, dt_s, -ff, 1.0 - ff);
            let fb = match &mut self.notch {
                Some(n) => n.update(out.output, dt_s),
                None => out.output,
            };
            (out.p, out.i, fb)
        } else {
            (0.0, 0.0, 0.0)
        };
        self.last_feedback = fb;
        self.last_correction_um = None;
        let raw = if mode == Mode::Open {
            self.limiter.last_duty()
        } else {
            ff + fb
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

    /// The position the model-linearized feedback corrects around: `r_ff` in `pi-pim`,
    /// the model's output at the feedforward's duty otherwise.
    #[inline]
    fn linearized_base(
        mode: Mode,
        model: &AxisModel,
        state: &ModelState,
        ff_reference_um: f64,
        ff_duty: f64,
    ) -> f64 {
        if mode.uses_pim() {
            ff_reference_um
        } else {
            model.output(state, ff_duty.clamp(0.0, 1.0))
        }
    }

    /// Bumpless engage of the model-linearized feedback in `mode` ([`crate::model_feedback`]):
    /// the next [`AxisController::update_linearized`] with the same inputs writes the last
    /// duty.
    #[allow(clippy::too_many_arguments)]
    pub fn engage_linearized(
        &mut self,
        cfg: &ModelFeedbackConfig,
        model: &AxisModel,
        state: &ModelState,
        mode: Mode,
        reference_um: f64,
        ff_reference_um: f64,
        position_um: f64,
        nn: f64,
    ) {
        let (lffc, nn) = self.feedforward(mode, ff_reference_um, nn);
        let ff = lffc + nn;
        let base = Self::linearized_base(mode, model, state, ff_reference_um, ff);
        let last = self.limiter.last_duty() - self.excitation;
        let v = self.lin.engage(
            cfg,
            model,
            state,
            base,
            ff.clamp(0.0, 1.0),
            reference_um - position_um,
            last,
        );
        if let Some(n) = &mut self.notch {
            n.settle_at(v);
        }
    }

    /// The model-linearized feedback's integral, µm.
    pub fn linearized_integral_um(&self) -> f64 {
        self.lin.integral_um()
    }

    /// One update in `mode` (with PI) with the model-linearized feedback
    /// ([`crate::model_feedback`]): the feedforward at `ff_reference_um` (in `pi-pim`, `nn`
    /// is the model's duty for it), the position PI on `reference_um − position_um`, its
    /// correction through the inverse of `model` from `state` (not advanced: the caller
    /// observes the duty written).
    #[allow(clippy::too_many_arguments)]
    #[inline]
    pub fn update_linearized(
        &mut self,
        cfg: &ModelFeedbackConfig,
        model: &AxisModel,
        state: &ModelState,
        mode: Mode,
        reference_um: f64,
        ff_reference_um: f64,
        position_um: f64,
        nn: f64,
        dt_s: f64,
    ) -> Update {
        let (lffc, nn) = self.feedforward(mode, ff_reference_um, nn);
        let ff = lffc + nn;
        let base = Self::linearized_base(mode, model, state, ff_reference_um, ff);
        let error_um = reference_um - position_um;
        let c = self.lin.correction(cfg, error_um);
        let v = match &mut self.notch {
            Some(n) => n.update(c.total_um(), dt_s),
            None => c.total_um(),
        };
        let origin = ff.clamp(0.0, 1.0);
        let guess = self.limiter.last_duty() - self.excitation;
        let u = self.lin.inverse(cfg, model, state, base + v, origin, guess);
        let raw = u + self.excitation;
        let l = self.limiter.apply(raw, dt_s);
        // Anti-windup: in a saturated tick, the correction the duty written achieves.
        let written = (l.duty - self.excitation).clamp(0.0, 1.0);
        let achieved = || {
            model.output(state, written) + cfg.slope_floor_um_per_duty * (written - origin) - base
        };
        let saturation = if u >= 1.0 || written < u - 1e-12 {
            Saturation::High(achieved())
        } else if u <= 0.0 || written > u + 1e-12 {
            Saturation::Low(achieved())
        } else {
            Saturation::None
        };
        self.lin.integrate(cfg, error_um, dt_s, saturation);
        // Without a feedforward (`pi`, or `model_feedback.feedforward` off) the feedback is
        // the whole duty: its P share at the local slope.
        let (p, i) = if !mode.uses_feedforward() {
            self.lin.split_local(c, u)
        } else {
            self.lin.split(c, v, u - ff)
        };
        self.last_feedback = l.duty - ff - self.excitation;
        self.last_correction_um = Some(c.total_um());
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
        self.last_feedback = 0.0;
        self.last_correction_um = None;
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
            let u = c.update(mode, 10.0, 10.0, 9.0, 0.02, 1e-4).breakdown;
            assert_eq!(u.lffc != 0.0, mode.uses_lffc(), "{mode}");
            assert_eq!(u.nn != 0.0, mode.uses_nn() || mode.uses_pim(), "{mode}");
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
        for mode in [Mode::Pi, Mode::PiLffc, Mode::PiNn, Mode::PiPim] {
            c.engage(mode, 10.0, 10.0, 9.5, 0.03);
            let u = c.update(mode, 10.0, 10.0, 9.5, 0.03, 0.0);
            assert!((u.breakdown.total - 0.63).abs() < 1e-9, "{mode}");
        }
    }

    #[test]
    fn output_stays_in_range_and_non_finite_is_held() {
        let mut c = ctrl();
        let u = c.update(Mode::PiNn, 1e9, 1e9, 0.0, 0.0, 1e-4);
        assert_eq!(u.breakdown.total, 1.0);
        let u = c.update(Mode::PiNn, 10.0, 10.0, 10.0, f64::NAN, 1e-4);
        assert!(u.non_finite);
        assert_eq!(u.breakdown.total, 1.0);
    }

    #[test]
    fn the_notch_filters_the_feedback_only_and_engages_bumplessly() {
        let dt = 1e-4;
        // A 600 Hz error of 0.1 µm: the feedback's 600 Hz part is removed, the LFFC stays.
        let peak = |notch: bool| {
            let mut c = ctrl();
            if notch {
                c.set_notch(Some(600.0), 300.0);
            }
            c.engage(Mode::PiLffc, 10.0, 10.0, 10.0, 0.0);
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for k in 0..2000 {
                let e = 0.1 * (2.0 * std::f64::consts::PI * 600.0 * k as f64 * dt).sin();
                let u = c.update(Mode::PiLffc, 10.0, 10.0, 10.0 - e, 0.0, dt);
                if k > 1000 {
                    let fb = u.breakdown.total - u.breakdown.lffc;
                    lo = lo.min(fb);
                    hi = hi.max(fb);
                }
            }
            hi - lo
        };
        let (off, on) = (peak(false), peak(true));
        assert!(
            on < 0.1 * off,
            "feedback swing at 600 Hz: {off} without, {on} with the notch"
        );
        // Bumpless with the notch: engaging at a held duty keeps it.
        let mut c = ctrl();
        c.set_notch(Some(600.0), 300.0);
        assert_eq!(c.notch().map(|n| n.frequency_hz()), Some(600.0));
        for _ in 0..10 {
            c.update(Mode::PiLffc, 10.0, 10.0, 10.0, 0.0, dt);
        }
        c.hold(0.63, dt);
        c.engage(Mode::PiLffc, 10.0, 10.0, 9.5, 0.0);
        for _ in 0..3 {
            // The integral adds Kp/Ti·e·dt = 5e-5 per tick.
            let u = c.update(Mode::PiLffc, 10.0, 10.0, 9.5, 0.0, dt);
            assert!(
                (u.breakdown.total - 0.63).abs() < 1e-3,
                "{}",
                u.breakdown.total
            );
        }
        c.set_notch(None, 300.0);
        assert!(c.notch().is_none());
    }

    #[test]
    fn the_feedforward_follows_its_own_reference() {
        let mut c = ctrl();
        let u = c
            .update(Mode::PiLffc, 10.0, 12.0, 10.0, 0.0, 1e-4)
            .breakdown;
        assert!((u.lffc - LffcConfig::default().output(12.0)).abs() < 1e-12);
        assert_eq!(
            u.p, 0.0,
            "the PI sees reference − position, not the led reference"
        );
    }
}
