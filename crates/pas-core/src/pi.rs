//! PI feedback with anti-windup and bumpless switching.
//!
//! The paper's PI (section 4) in its standard (ISA) form with the paper's parameters, the
//! proportional gain `Kp` and the integral time `Ti`:
//!
//! ```text
//! u(t) = Kp · ( e(t) + 1/Ti · ∫ e dt ),      e = ref − act  (µm),  u in duty
//! ```
//!
//! The integral is kept as its duty contribution `i` (so a change of `Kp` or `Ti` does not bump
//! the output) and integrated with the forward-Euler rule `i += Kp/Ti · e · dt`.
//!
//! # Anti-windup
//! The PI sees the duty range that is left after the feedforward: `[0 − ff, 1 − ff]` (the
//! controller passes those limits). Two guards mitigate integral windup:
//! 1. *conditional integration*: while the output is saturated and the error pushes further
//!    into the saturation, the integral is frozen;
//! 2. *integral clamp*: the integral alone never leaves the limits, so after a long
//!    saturation it starts unwinding from the limit, not from far beyond it.
//!
//! # Bumpless switching
//! [`Pi::engage`] sets the integral so that the PI's output equals a given duty for the
//! current error; the stage calls it when the servo is switched on or the mode changes, so the
//! total duty is continuous. Switching off needs nothing: the caller holds the last duty.
//!
//! # Gain scale
//! [`Pi::set_gain_scale`] multiplies both gains by `k ≥ 0` from the next update on
//! (`Kp·k`, `Ki·k`): the gain schedule ([`crate::gain_schedule`]) sets it every tick so that
//! the loop gain `Kp·k·s` follows the plant's local slope `s`. Since the integral is held as
//! duty, a change of `k` scales only its increments; the proportional term changes by
//! `Kp·Δk·e`, which the schedule keeps small by smoothing `k`. The configured gains
//! ([`Pi::config`]) are not changed by the scale.
//!
//! # Default gains
//! See [`PiConfig::default`] for the tuned gains and how they were found.

use serde::{Deserialize, Serialize};

/// Gains of one axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PiConfig {
    /// Proportional gain `Kp`, duty per µm of error.
    pub kp_duty_per_um: f64,
    /// Integral time `Ti`, seconds.
    pub ti_s: f64,
}

/// Default proportional gain, duty per µm (see [`PiConfig::default`]).
pub const DEFAULT_KP_DUTY_PER_UM: f64 = 4.0e-3;
/// Default integral time, seconds (see [`PiConfig::default`]).
pub const DEFAULT_TI_S: f64 = 3.8e-3;

impl Default for PiConfig {
    /// The gains used by `pi`, `pi-lffc` and `pi-nn` alike, tuned as the paper did (section
    /// 4) on the default simulated stage by `examples/tune_pi.rs`:
    ///
    /// 1. Ziegler–Nichols closed loop. P alone does not give a clean stability limit on this
    ///    plant: at every reversal the Preisach branch starts flat, so a small oscillation
    ///    loses its loop gain and dies out. The ultimate point was therefore measured with a
    ///    relay in the loop (Åström–Hägglund's form of the ZN experiment), ±0.01 duty around
    ///    the duty that holds 9 µm: limit cycle 0.14 µm amplitude, `Tu` = 1.65 ms (the 600 Hz
    ///    flexure mode), `Ku = 4·d/(π·a)` = 8.9e-2 duty/µm. The ZN PI rule gives
    ///    `Kp = 0.45·Ku` = 4.0e-2 duty/µm, `Ti = Tu/1.2` = 1.37 ms — far too aggressive here:
    ///    the loop is unstable on steps (the steep part of the hysteresis has ~7× the local
    ///    gain of the operating point).
    /// 2. Then, as the paper did by hand, a search for no overshoot on steps to 5 and 10 µm
    ///    (2 → 5 → 10 → 5 µm, mode `pi`, both axes, unshaped steps): `Kp` scaled by
    ///    0.05–0.28 and `Ti` by 1–4 from the ZN values, keeping the fastest settling with
    ///    overshoot ≤ 0.9 encoder count. Result: `Kp = 0.1·Kp_ZN` = 4.0e-3 duty/µm,
    ///    `Ti = 2.8·Ti_ZN` = 3.8 ms (`Ki` = 1.05 duty/(µm·s)); overshoot 0.055 µm, settling
    ///    (within 2 counts) 0.14 s. Faster settings overshoot; slower ones still overshoot
    ///    ~0.04 µm (creep continues a move after the loop has stopped it).
    fn default() -> Self {
        PiConfig {
            kp_duty_per_um: DEFAULT_KP_DUTY_PER_UM,
            ti_s: DEFAULT_TI_S,
        }
    }
}

/// Why a [`PiConfig`] was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PiError {
    /// Kp must be finite and ≥ 0.
    #[error("kp_duty_per_um must be finite and >= 0 (got {0})")]
    Kp(f64),
    /// Ti must be finite and > 0.
    #[error("ti_s must be finite and > 0 (got {0})")]
    Ti(f64),
}

impl PiConfig {
    /// Checks the gains.
    pub fn validate(&self) -> Result<(), PiError> {
        if !(self.kp_duty_per_um.is_finite() && self.kp_duty_per_um >= 0.0) {
            return Err(PiError::Kp(self.kp_duty_per_um));
        }
        if !(self.ti_s.is_finite() && self.ti_s > 0.0) {
            return Err(PiError::Ti(self.ti_s));
        }
        Ok(())
    }

    /// Integral gain `Ki = Kp / Ti`, duty per (µm·s).
    pub fn ki_duty_per_um_s(&self) -> f64 {
        self.kp_duty_per_um / self.ti_s
    }
}

/// Every term of one PI update, in duty.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PiOutput {
    /// Proportional term `Kp · e`.
    pub p: f64,
    /// Integral term.
    pub i: f64,
    /// `p + i`, clamped to the limits given to [`Pi::update`].
    pub output: f64,
}

/// PI state of one axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pi {
    cfg: PiConfig,
    integral: f64,
    /// The gain scale `k` (1: the configured gains).
    scale: f64,
}

impl Pi {
    /// A PI with zero integral.
    pub fn new(cfg: PiConfig) -> Pi {
        Pi {
            cfg,
            integral: 0.0,
            scale: 1.0,
        }
    }

    /// The gains in use.
    pub fn config(&self) -> PiConfig {
        self.cfg
    }

    /// Replaces the gains. The integral is kept as its duty contribution, so the output does
    /// not jump beyond the change of `Kp · e`.
    pub fn set_config(&mut self, cfg: PiConfig) {
        self.cfg = cfg;
    }

    /// Replaces the gains without a step of the output: the integral takes up the change of
    /// the proportional term at `error_um` (the error of the last update), so `p + i` is the
    /// same for that error before and after. A change of `Ti` alone changes nothing now (the
    /// integral is kept as duty). When the integral cannot take the change up (it would leave
    /// the duty range the next [`Pi::update`] clamps it to: a large error near saturation),
    /// the duty steps by the part it cannot — within the range, as always.
    pub fn set_config_bumpless(&mut self, cfg: PiConfig, error_um: f64) {
        let shift = (self.cfg.kp_duty_per_um - cfg.kp_duty_per_um) * self.scale * error_um;
        if shift.is_finite() {
            self.integral += shift;
        }
        self.cfg = cfg;
    }

    /// Multiplies `Kp` and `Ki` by `scale` from the next update on (see the
    /// [module docs](self)); a scale that is not finite and ≥ 0 is taken as 1.
    #[inline]
    pub fn set_gain_scale(&mut self, scale: f64) {
        self.scale = if scale.is_finite() && scale >= 0.0 {
            scale
        } else {
            1.0
        };
    }

    /// The gain scale in use (1: the configured gains).
    pub fn gain_scale(&self) -> f64 {
        self.scale
    }

    /// The integral term, duty.
    pub fn integral(&self) -> f64 {
        self.integral
    }

    /// Adds `delta` to the integral (duty): a feedforward that takes over part of what the
    /// integral held moves it out of the integral in the same tick, so the output does not
    /// step. The next [`Pi::update`] clamps it to its limits as always.
    pub fn shift_integral(&mut self, delta: f64) {
        if delta.is_finite() {
            self.integral += delta;
        }
    }

    /// Clears the integral.
    pub fn reset(&mut self) {
        self.integral = 0.0;
    }

    /// Bumpless engage: sets the integral so that the output for `error_um` is `output`
    /// (clamped to `[lo, hi]`).
    pub fn engage(&mut self, error_um: f64, output: f64, lo: f64, hi: f64) {
        let i = output - self.cfg.kp_duty_per_um * self.scale * error_um;
        self.integral = if i.is_finite() { i.clamp(lo, hi) } else { 0.0 };
    }

    /// One update with error `error_um` (ref − act) over `dt_s`, the output limited to
    /// `[lo, hi]` (the duty range left after the feedforward).
    #[inline]
    pub fn update(&mut self, error_um: f64, dt_s: f64, lo: f64, hi: f64) -> PiOutput {
        let p = self.cfg.kp_duty_per_um * self.scale * error_um;
        let unclamped = p + self.integral;
        // Conditional integration: freeze while saturated and the error pushes further out.
        let pushing_out =
            (unclamped >= hi && error_um > 0.0) || (unclamped <= lo && error_um < 0.0);
        if !pushing_out {
            self.integral += self.cfg.ki_duty_per_um_s() * self.scale * error_um * dt_s;
        }
        // Integral clamp: never wind beyond the limits.
        if lo <= hi {
            self.integral = self.integral.clamp(lo, hi);
        }
        if !self.integral.is_finite() {
            self.integral = 0.0;
        }
        let raw = p + self.integral;
        let output = if lo <= hi { raw.clamp(lo, hi) } else { raw };
        PiOutput {
            p,
            i: self.integral,
            output,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A first-order plant: position relaxes to `gain · duty` with time constant `tau`.
    struct FirstOrder {
        position_um: f64,
        gain_um_per_duty: f64,
        tau_s: f64,
    }

    impl FirstOrder {
        fn step(&mut self, duty: f64, dt_s: f64) {
            let target = self.gain_um_per_duty * duty;
            self.position_um += (target - self.position_um) * dt_s / self.tau_s;
        }
    }

    #[test]
    fn recovers_from_long_saturation_without_overshoot() {
        let cfg = PiConfig {
            kp_duty_per_um: 0.005,
            ti_s: 0.01,
        };
        let mut pi = Pi::new(cfg);
        let mut plant = FirstOrder {
            position_um: 0.0,
            gain_um_per_duty: 30.0,
            tau_s: 0.002,
        };
        let dt = 1e-4;
        // 5 s asking for 40 µm, which needs duty 1.33 > 1: saturated the whole time.
        for _ in 0..50_000 {
            let out = pi.update(40.0 - plant.position_um, dt, 0.0, 1.0);
            plant.step(out.output, dt);
        }
        assert!((plant.position_um - 30.0).abs() < 0.01);
        assert!(pi.integral() <= 1.0);
        // Then a reachable target below: it must be reached from above without undershoot.
        let target = 15.0;
        let mut min_pos = f64::INFINITY;
        for _ in 0..20_000 {
            let out = pi.update(target - plant.position_um, dt, 0.0, 1.0);
            assert!((0.0..=1.0).contains(&out.output));
            plant.step(out.output, dt);
            min_pos = min_pos.min(plant.position_um);
        }
        assert!(
            (plant.position_um - target).abs() < 1e-3,
            "{}",
            plant.position_um
        );
        assert!(min_pos > target - 0.01, "overshoot to {min_pos}");
    }

    #[test]
    fn windup_would_overshoot_without_the_guards() {
        // The same scenario with an integrator that is never limited: shows the test above
        // can fail.
        let kp = 0.005;
        let ki = kp / 0.01;
        let mut integral = 0.0;
        let mut plant = FirstOrder {
            position_um: 0.0,
            gain_um_per_duty: 30.0,
            tau_s: 0.002,
        };
        let dt = 1e-4;
        for _ in 0..50_000 {
            let e = 40.0 - plant.position_um;
            integral += ki * e * dt;
            plant.step((kp * e + integral).clamp(0.0, 1.0), dt);
        }
        // 2 s later the wound-up integrator still holds the stage at its stroke end.
        for _ in 0..20_000 {
            let e = 15.0 - plant.position_um;
            integral += ki * e * dt;
            plant.step((kp * e + integral).clamp(0.0, 1.0), dt);
        }
        assert!(plant.position_um > 20.0, "{}", plant.position_um);
    }

    #[test]
    fn engage_is_bumpless() {
        let mut pi = Pi::new(PiConfig::default());
        pi.engage(0.3, 0.42, 0.0, 1.0);
        let out = pi.update(0.3, 0.0, 0.0, 1.0);
        assert!((out.output - 0.42).abs() < 1e-12);
        assert!((out.p + out.i - 0.42).abs() < 1e-12);
    }

    #[test]
    fn the_gain_scale_scales_both_terms_and_keeps_the_integral() {
        let cfg = PiConfig::default();
        let mut pi = Pi::new(cfg);
        pi.engage(0.0, 0.3, 0.0, 1.0);
        pi.set_gain_scale(10.0);
        assert_eq!(pi.gain_scale(), 10.0);
        // The integral is not touched by the scale; p and the increment are 10×.
        assert_eq!(pi.integral(), 0.3);
        let out = pi.update(0.5, 1e-4, 0.0, 1.0);
        assert!((out.p - 10.0 * cfg.kp_duty_per_um * 0.5).abs() < 1e-15);
        let step = 10.0 * cfg.ki_duty_per_um_s() * 0.5 * 1e-4;
        assert!((out.i - (0.3 + step)).abs() < 1e-15);
        // Engaging under a scale is bumpless: the output is the duty asked for.
        pi.engage(0.5, 0.42, 0.0, 1.0);
        let out = pi.update(0.5, 0.0, 0.0, 1.0);
        assert!((out.output - 0.42).abs() < 1e-12);
        // A scale that is not finite and >= 0 is 1.
        pi.set_gain_scale(f64::NAN);
        assert_eq!(pi.gain_scale(), 1.0);
        pi.set_gain_scale(-2.0);
        assert_eq!(pi.gain_scale(), 1.0);
    }

    #[test]
    fn gains_are_validated() {
        assert!(PiConfig::default().validate().is_ok());
        assert!(PiConfig {
            kp_duty_per_um: -1.0,
            ti_s: 1.0
        }
        .validate()
        .is_err());
        assert!(PiConfig {
            kp_duty_per_um: 1.0,
            ti_s: 0.0
        }
        .validate()
        .is_err());
        assert!(PiConfig {
            kp_duty_per_um: f64::NAN,
            ti_s: 1.0
        }
        .validate()
        .is_err());
    }
}
