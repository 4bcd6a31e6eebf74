//! Input shaping of moves and the notch on the servo output: the configuration
//! ([`ShapingConfig`]: the shaper's kind, each axis's lightly damped mode, the driver lag the
//! feedforward leads, the notch), the shaper ([`Shaper`]) and the notch biquad ([`Notch`]).
//!
//! # Input shaper
//! The flexure's mode (some hundreds of Hz, ζ of a few %) rings at every change of the
//! reference's acceleration. An input shaper is a short sequence of impulses `Aᵢ` at delays
//! `tᵢ` (`Σ Aᵢ = 1`, all `Aᵢ > 0`) whose response to the mode cancels at its end; the shaped
//! reference is the convolution of the move profile with those impulses,
//!
//! ```text
//! r_s(t) = Σᵢ Aᵢ · r(t − tᵢ)
//! ```
//!
//! Because the move profile is a closed-form function of time ([`crate::setpoint::MovePlan`]),
//! the shaped reference is sampled at the delayed times directly: no history buffer. The
//! weights are positive and sum to 1, so the shaped reference never leaves the range of the
//! profile (no overshoot of the reference) and its peak velocity is at most the profile's.
//!
//! With `K = exp(−ζπ/√(1−ζ²))` and the damped period `Td = 1/(f·√(1−ζ²))` (Singhose, "Command
//! shaping for flexible systems", 2009):
//!
//! | kind | impulses | delays | length | insensitivity (≤ 5 % vibration) |
//! | --- | --- | --- | --- | --- |
//! | `zv` | `1, K` / (1+K) | 0, Td/2 | Td/2 | about ±3 % of the frequency |
//! | `zvd` | `1, 2K, K²` / (1+K)² | 0, Td/2, Td | Td | about ±15 % |
//! | `ei` | `(1+V)/4, (1−V)/2·K, (1+V)/4·K²` / Σ | 0, Td/2, Td | Td | about ±20 % |
//!
//! The EI (extra-insensitive) shaper here takes the undamped EI weights for a tolerated
//! vibration `V` = 5 % ([`EI_VIBRATION`]) and the same damping correction `Kⁱ` as ZVD: at the
//! design mode its residual vibration is then `V·K²/Σ`, a little under `V`, and its derivative
//! with respect to the frequency is zero, which is what widens its insensitive band.
//!
//! ZVD is the default: a flexure's resonance moves with its load, and the ZV shaper's band
//! is too narrow for a mode that is only known to a few %.
//!
//! # Notch
//! [`Notch`] is a second-order notch (the RBJ biquad, prewarped bilinear transform) at the
//! mode's frequency with a −3 dB width `width_hz`, run on the feedback's output (the PI's
//! `p + i`): it removes the loop's gain at the resonance, where the PI would otherwise
//! excite the mode, while leaving the feedforward (already shaped) undelayed. Its gain at
//! DC is 1, so it does not change the loop's steady state.

use crate::types::{Axes, AXES};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Which input shaper moves pass through.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum ShaperKind {
    /// No shaping: the reference is the move profile.
    Off,
    /// Zero vibration: two impulses over half a period; needs the frequency within ~3 %.
    Zv,
    /// Zero vibration and derivative: three impulses over one period; ±15 % insensitive.
    #[default]
    Zvd,
    /// Extra-insensitive: three impulses over one period; ±20 % under 5 % vibration.
    Ei,
}

impl ShaperKind {
    /// Every kind, in order of length.
    pub const ALL: [ShaperKind; 4] = [
        ShaperKind::Off,
        ShaperKind::Zv,
        ShaperKind::Zvd,
        ShaperKind::Ei,
    ];

    /// The wire / config name.
    pub const fn as_str(self) -> &'static str {
        match self {
            ShaperKind::Off => "off",
            ShaperKind::Zv => "zv",
            ShaperKind::Zvd => "zvd",
            ShaperKind::Ei => "ei",
        }
    }
}

impl std::fmt::Display for ShaperKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A lightly damped mode of one axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModeParams {
    /// Natural (undamped) frequency, Hz.
    pub frequency_hz: f64,
    /// Damping ratio, dimensionless, in [0, 1).
    pub damping_ratio: f64,
}

/// The default simulated stage's modes (`pas_plant::sim`): X 600 Hz, ζ 0.05; Y 640 Hz,
/// ζ 0.045.
pub const DEFAULT_MODES: Axes<ModeParams> = [
    ModeParams {
        frequency_hz: 600.0,
        damping_ratio: 0.05,
    },
    ModeParams {
        frequency_hz: 640.0,
        damping_ratio: 0.045,
    },
];

/// The default simulated stage's driver lag (the PWM filter's time constant), s.
pub const DEFAULT_DRIVER_LAG_S: f64 = 1.25e-3;

/// Tolerated residual vibration of the EI shaper at its design mode (5 %).
pub const EI_VIBRATION: f64 = 0.05;

/// Default [`NotchConfig::below_damping`]: a mode damped less than this (ζ < 0.03) gets the
/// notch without `enabled`.
///
/// Why: the default PI gains ([`crate::pi::PiConfig::default`]) were tuned on the default
/// stage (ζ 0.05 / 0.045), where the duty feedback on the steep ridge of the hysteresis rings
/// the mode a little and the ringing dies out. On the comparison's other resonance (both axes
/// 400 Hz, ζ 0.02; `pas-cli experiment`, `examples/plant_study.rs`) the same feedback rings
/// the mode up to the encoder's speed: with the notch off, 300 s trainings (plateau stop off)
/// peaked at 5.0–6.7 mm/s true speed (the encoder's limit is 6.1 mm/s) and faulted on 2 of 4
/// seeds, the state NN's sine at 20 Hz faulted on 3 of 3 seeds (just fitted, or trained 300 s),
/// `pi-pim`'s was 2.710 / 2.342 µm max error in the comparison (docs/results.md, seed 1); with
/// the notch at the mode: training peaks 2.0–3.8 mm/s and no fault (4 seeds, both NN layouts),
/// the state NN's 20 Hz sine 0.86 / 0.93 µm, `pi-pim`'s 0.893 / 0.875 µm in the comparison. 0.03 lies between the two: an identified 0.045 (within the 30 %
/// the identification is held to, `tests/core_identify.rs`) stays above it, an identified
/// 0.02 below, so the default stage and the paper's figures run without the notch as before.
pub const DEFAULT_NOTCH_BELOW_DAMPING: f64 = 0.03;

/// The notch on one axis's servo output.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NotchConfig {
    /// Whether the notch runs whatever the mode's damping. Default off.
    pub enabled: bool,
    /// The notch also runs while the axis's mode (`mode`, as configured or as an applied
    /// identification set it) has a damping ratio below this; 0 = only when `enabled`.
    /// Default [`DEFAULT_NOTCH_BELOW_DAMPING`] (see there why).
    pub below_damping: f64,
    /// Centre frequency, Hz; `None` (the default): the axis's mode frequency (so a tuning
    /// that moves the mode moves the notch).
    pub frequency_hz: Option<f64>,
    /// Width between the −3 dB points, Hz.
    pub width_hz: f64,
}

impl Default for NotchConfig {
    /// Off unless the mode is damped less than [`DEFAULT_NOTCH_BELOW_DAMPING`]; at the mode;
    /// 300 Hz wide (Q = 2 at 600 Hz: deep enough at a mode known to ±15 %, and only ~20° of
    /// phase at a tenth of the mode).
    fn default() -> Self {
        NotchConfig {
            enabled: false,
            below_damping: DEFAULT_NOTCH_BELOW_DAMPING,
            frequency_hz: None,
            width_hz: 300.0,
        }
    }
}

/// How moves are shaped and the servo output filtered: part of
/// [`crate::stage::StageConfig`] (`[stage.shaping]`), replaced per axis at run time by
/// [`crate::stage::Stage::apply_tuning`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ShapingConfig {
    /// The input shaper of moves (both axes). Default `zvd`.
    pub shaper: ShaperKind,
    /// The lowest lightly damped mode per axis, which the shaper cancels. Default: the
    /// default simulated stage's ([`DEFAULT_MODES`]).
    pub mode: Axes<ModeParams>,
    /// The driver's lag per axis, s: the feedforward is computed from `r + lag·ṙ` of the
    /// shaped reference (the inverse of a first-order lag), so the stage follows the
    /// reference instead of trailing it by the lag. 0 = no lead. Default
    /// [`DEFAULT_DRIVER_LAG_S`].
    pub driver_lag_s: Axes<f64>,
    /// The notch on the servo output per axis. Default off, on for a mode damped less than
    /// [`DEFAULT_NOTCH_BELOW_DAMPING`] ([`ShapingConfig::notch_on`]).
    pub notch: Axes<NotchConfig>,
}

impl Default for ShapingConfig {
    fn default() -> Self {
        ShapingConfig {
            shaper: ShaperKind::default(),
            mode: DEFAULT_MODES,
            driver_lag_s: [DEFAULT_DRIVER_LAG_S; AXES],
            notch: [NotchConfig::default(); AXES],
        }
    }
}

/// Why a [`ShapingConfig`] (or a mode given at run time) was refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ShapingError {
    /// A mode frequency is not finite and > 0.
    #[error("shaping axis {axis}: mode frequency_hz must be finite and > 0 (got {value})")]
    Frequency {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// The value found.
        value: f64,
    },
    /// A damping ratio is not in [0, 1).
    #[error("shaping axis {axis}: mode damping_ratio must be in [0, 1) (got {value})")]
    Damping {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// The value found.
        value: f64,
    },
    /// A driver lag is not finite and ≥ 0.
    #[error("shaping axis {axis}: driver_lag_s must be finite and >= 0 (got {value})")]
    Lag {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// The value found.
        value: f64,
    },
    /// A notch frequency or width is not finite and > 0.
    #[error("shaping axis {axis}: notch {field} must be finite and > 0 (got {value})")]
    Notch {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// `frequency_hz` or `width_hz`.
        field: &'static str,
        /// The value found.
        value: f64,
    },
    /// A notch's `below_damping` is not finite and in [0, 1].
    #[error("shaping axis {axis}: notch below_damping must be in [0, 1] (got {value})")]
    NotchDamping {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// The value found.
        value: f64,
    },
}

impl ModeParams {
    /// Checks the mode of `axis` (for the error's message).
    pub fn validate(&self, axis: usize) -> Result<(), ShapingError> {
        if !(self.frequency_hz.is_finite() && self.frequency_hz > 0.0) {
            return Err(ShapingError::Frequency {
                axis,
                value: self.frequency_hz,
            });
        }
        if !(self.damping_ratio.is_finite() && (0.0..1.0).contains(&self.damping_ratio)) {
            return Err(ShapingError::Damping {
                axis,
                value: self.damping_ratio,
            });
        }
        Ok(())
    }
}

/// Checks a driver lag of `axis`.
pub fn validate_lag(axis: usize, lag_s: f64) -> Result<(), ShapingError> {
    if lag_s.is_finite() && lag_s >= 0.0 {
        Ok(())
    } else {
        Err(ShapingError::Lag { axis, value: lag_s })
    }
}

impl ShapingConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), ShapingError> {
        for axis in 0..AXES {
            self.mode[axis].validate(axis)?;
            validate_lag(axis, self.driver_lag_s[axis])?;
            let n = &self.notch[axis];
            if let Some(f) = n.frequency_hz {
                if !(f.is_finite() && f > 0.0) {
                    return Err(ShapingError::Notch {
                        axis,
                        field: "frequency_hz",
                        value: f,
                    });
                }
            }
            if !(n.width_hz.is_finite() && n.width_hz > 0.0) {
                return Err(ShapingError::Notch {
                    axis,
                    field: "width_hz",
                    value: n.width_hz,
                });
            }
            if !(n.below_damping.is_finite() && (0.0..=1.0).contains(&n.below_damping)) {
                return Err(ShapingError::NotchDamping {
                    axis,
                    value: n.below_damping,
                });
            }
        }
        Ok(())
    }

    /// Whether the notch runs on `axis`: enabled, or the axis's mode damped less than its
    /// [`NotchConfig::below_damping`].
    pub fn notch_on(&self, axis: usize) -> bool {
        let n = &self.notch[axis];
        n.enabled || self.mode[axis].damping_ratio < n.below_damping
    }

    /// The notch's centre frequency on `axis`, Hz (its own, or the mode's).
    pub fn notch_frequency_hz(&self, axis: usize) -> f64 {
        self.notch[axis]
            .frequency_hz
            .unwrap_or(self.mode[axis].frequency_hz)
    }
}

/// Most impulses a shaper has.
pub const MAX_IMPULSES: usize = 3;

/// An input shaper: impulses `amplitude[i]` at `delay_s[i]` (the first at 0), plain data.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shaper {
    len: usize,
    amplitude: [f64; MAX_IMPULSES],
    delay_s: [f64; MAX_IMPULSES],
}

impl Shaper {
    /// The identity (one impulse of 1 at 0).
    pub const fn identity() -> Shaper {
        Shaper {
            len: 1,
            amplitude: [1.0, 0.0, 0.0],
            delay_s: [0.0; MAX_IMPULSES],
        }
    }

    /// The shaper of `kind` for `mode` (validated; an invalid mode gives the identity).
    pub fn new(kind: ShaperKind, mode: ModeParams) -> Shaper {
        if kind == ShaperKind::Off || mode.validate(0).is_err() {
            return Shaper::identity();
        }
        let z = mode.damping_ratio;
        let root = (1.0 - z * z).sqrt();
        let k = (-z * PI / root).exp();
        let half_s = 0.5 / (mode.frequency_hz * root);
        let (len, raw) = match kind {
            ShaperKind::Off => unreachable!("handled above"),
            ShaperKind::Zv => (2, [1.0, k, 0.0]),
            ShaperKind::Zvd => (3, [1.0, 2.0 * k, k * k]),
            ShaperKind::Ei => {
                let v = EI_VIBRATION;
                (
                    3,
                    [
                        (1.0 + v) / 4.0,
                        (1.0 - v) / 2.0 * k,
                        (1.0 + v) / 4.0 * k * k,
                    ],
                )
            }
        };
        let sum: f64 = raw.iter().sum();
        let mut amplitude = [0.0; MAX_IMPULSES];
        let mut delay_s = [0.0; MAX_IMPULSES];
        for i in 0..len {
            amplitude[i] = raw[i] / sum;
            delay_s[i] = i as f64 * half_s;
        }
        Shaper {
            len,
            amplitude,
            delay_s,
        }
    }

    /// The impulses: (amplitude, delay s).
    pub fn impulses(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        (0..self.len).map(|i| (self.amplitude[i], self.delay_s[i]))
    }

    /// How long the shaper stretches a move, s (its last delay).
    pub fn duration_s(&self) -> f64 {
        self.delay_s[self.len - 1]
    }

    /// `Σ Aᵢ·f(t − tᵢ)` of a function of time `f` returning (position, velocity).
    #[inline]
    pub fn shape(&self, t_s: f64, f: impl Fn(f64) -> (f64, f64)) -> (f64, f64) {
        let (mut p, mut v) = (0.0, 0.0);
        for i in 0..self.len {
            let (pi, vi) = f(t_s - self.delay_s[i]);
            p += self.amplitude[i] * pi;
            v += self.amplitude[i] * vi;
        }
        (p, v)
    }

    /// Residual vibration of `mode` after the shaper, as a fraction of an unshaped impulse's
    /// (the percentage vibration of the shaping literature).
    pub fn residual_vibration(&self, mode: ModeParams) -> f64 {
        let w = 2.0 * PI * mode.frequency_hz;
        let z = mode.damping_ratio;
        let wd = w * (1.0 - z * z).sqrt();
        let tn = self.duration_s();
        let (mut c, mut s) = (0.0, 0.0);
        for (a, t) in self.impulses() {
            let e = a * (z * w * (t - tn)).exp();
            c += e * (wd * t).cos();
            s += e * (wd * t).sin();
        }
        (c * c + s * s).sqrt()
    }
}

/// A second-order notch filter (direct form I: the last two inputs and outputs), its
/// coefficients recomputed only when its frequency, width or the tick period changes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Notch {
    frequency_hz: f64,
    width_hz: f64,
    dt_s: f64,
    b: [f64; 3],
    a: [f64; 2],
    /// x[n−1], x[n−2].
    x: [f64; 2],
    /// y[n−1], y[n−2].
    y: [f64; 2],
}

impl Notch {
    /// A notch at `frequency_hz`, `width_hz` wide (−3 dB), at rest at 0.
    pub fn new(frequency_hz: f64, width_hz: f64) -> Notch {
        Notch {
            frequency_hz,
            width_hz,
            dt_s: 0.0,
            b: [1.0, 0.0, 0.0],
            a: [0.0, 0.0],
            x: [0.0; 2],
            y: [0.0; 2],
        }
    }

    /// Moves the notch (the state is kept; coefficients are recomputed on the next update).
    pub fn retune(&mut self, frequency_hz: f64, width_hz: f64) {
        self.frequency_hz = frequency_hz;
        self.width_hz = width_hz;
        self.dt_s = 0.0;
    }

    /// Centre frequency, Hz.
    pub fn frequency_hz(&self) -> f64 {
        self.frequency_hz
    }

    /// Width between the −3 dB points, Hz.
    pub fn width_hz(&self) -> f64 {
        self.width_hz
    }

    fn design(&mut self, dt_s: f64) {
        self.dt_s = dt_s;
        let nyquist = 0.5 / dt_s;
        // A notch at or beyond Nyquist cannot be realised: pass through.
        if !(self.frequency_hz < 0.95 * nyquist && self.width_hz > 0.0) {
            self.b = [1.0, 0.0, 0.0];
            self.a = [0.0, 0.0];
            return;
        }
        let w0 = 2.0 * PI * self.frequency_hz * dt_s;
        let q = self.frequency_hz / self.width_hz;
        let alpha = w0.sin() / (2.0 * q);
        let c = w0.cos();
        let a0 = 1.0 + alpha;
        self.b = [1.0 / a0, -2.0 * c / a0, 1.0 / a0];
        self.a = [-2.0 * c / a0, (1.0 - alpha) / a0];
    }

    /// Sets the state to the steady state of a constant input `x` (DC gain 1: the output is
    /// `x` from the next update on, whatever the coefficients): a bumpless start.
    pub fn settle_at(&mut self, x: f64) {
        let x = if x.is_finite() { x } else { 0.0 };
        self.x = [x; 2];
        self.y = [x; 2];
    }

    /// One sample.
    #[inline]
    pub fn update(&mut self, x: f64, dt_s: f64) -> f64 {
        if dt_s != self.dt_s && dt_s > 0.0 {
            self.design(dt_s);
        }
        let (b, a) = (self.b, self.a);
        let y =
            b[0] * x + b[1] * self.x[0] + b[2] * self.x[1] - a[0] * self.y[0] - a[1] * self.y[1];
        self.x = [x, self.x[0]];
        self.y = [y, self.y[0]];
        if !y.is_finite() {
            self.settle_at(0.0);
        }
        y
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const M: ModeParams = DEFAULT_MODES[0];

    fn at(f_ratio: f64) -> ModeParams {
        ModeParams {
            frequency_hz: M.frequency_hz * f_ratio,
            ..M
        }
    }

    #[test]
    fn impulses_sum_to_one_and_cancel_the_design_mode() {
        for kind in ShaperKind::ALL {
            let s = Shaper::new(kind, M);
            let sum: f64 = s.impulses().map(|(a, _)| a).sum();
            assert!((sum - 1.0).abs() < 1e-12, "{kind}");
            assert!(s.impulses().all(|(a, _)| a > 0.0), "{kind}");
            let v = s.residual_vibration(M);
            match kind {
                ShaperKind::Off => assert!((v - 1.0).abs() < 1e-12),
                ShaperKind::Zv | ShaperKind::Zvd => assert!(v < 1e-9, "{kind}: {v}"),
                ShaperKind::Ei => assert!(v <= EI_VIBRATION && v > 0.03, "{kind}: {v}"),
            }
        }
        // One damped period for ZVD and EI, half for ZV.
        let td = 1.0 / (M.frequency_hz * (1.0 - M.damping_ratio.powi(2)).sqrt());
        assert!((Shaper::new(ShaperKind::Zvd, M).duration_s() - td).abs() < 1e-12);
        assert!((Shaper::new(ShaperKind::Zv, M).duration_s() - td / 2.0).abs() < 1e-12);
    }

    #[test]
    fn robustness_to_a_wrong_frequency_ranks_zv_zvd_ei() {
        // Largest frequency error (as a ratio) with residual vibration ≤ 5 %.
        let band = |kind| {
            let s = Shaper::new(kind, M);
            let mut r = 0.0;
            while r < 0.5
                && s.residual_vibration(at(1.0 + r)) <= 0.05
                && s.residual_vibration(at(1.0 - r)) <= 0.05
            {
                r += 0.001;
            }
            r
        };
        let (zv, zvd, ei) = (
            band(ShaperKind::Zv),
            band(ShaperKind::Zvd),
            band(ShaperKind::Ei),
        );
        assert!(zv > 0.015 && zv < 0.05, "zv ±{zv}");
        assert!((0.14..0.25).contains(&zvd), "zvd ±{zvd}");
        assert!(ei > zvd && ei < 0.35, "ei ±{ei} vs zvd ±{zvd}");
    }

    #[test]
    fn shaping_a_step_is_a_staircase_within_the_step() {
        let s = Shaper::new(ShaperKind::Zvd, M);
        let step = |t: f64| (if t >= 0.0 { 5.0 } else { 1.0 }, 0.0);
        assert!((s.shape(-1e-9, step).0 - 1.0).abs() < 1e-12);
        let mid = s.shape(s.duration_s() * 0.75, step).0;
        assert!(mid > 1.0 && mid < 5.0);
        assert!((s.shape(s.duration_s(), step).0 - 5.0).abs() < 1e-12);
    }

    #[test]
    fn the_config_is_validated() {
        assert!(ShapingConfig::default().validate().is_ok());
        let mut c = ShapingConfig::default();
        c.mode[1].frequency_hz = 0.0;
        assert!(matches!(
            c.validate(),
            Err(ShapingError::Frequency { axis: 1, .. })
        ));
        let mut c = ShapingConfig::default();
        c.mode[0].damping_ratio = 1.0;
        assert!(matches!(c.validate(), Err(ShapingError::Damping { .. })));
        let mut c = ShapingConfig::default();
        c.driver_lag_s[0] = f64::NAN;
        assert!(matches!(c.validate(), Err(ShapingError::Lag { .. })));
        let mut c = ShapingConfig::default();
        c.notch[0].width_hz = -1.0;
        assert!(matches!(c.validate(), Err(ShapingError::Notch { .. })));
        let mut c = ShapingConfig::default();
        c.notch[1].frequency_hz = Some(0.0);
        assert!(matches!(
            c.validate(),
            Err(ShapingError::Notch {
                axis: 1,
                field: "frequency_hz",
                ..
            })
        ));
        let json = r#"{"shaper": "ei", "mode": [{"frequency_hz": 500.0, "damping_ratio": 0.02},
                       {"frequency_hz": 700.0, "damping_ratio": 0.03}]}"#;
        let c: ShapingConfig = serde_json::from_str(json).unwrap();
        assert_eq!(c.shaper, ShaperKind::Ei);
        assert_eq!(c.mode[1].frequency_hz, 700.0);
        assert_eq!(c.notch_frequency_hz(0), 500.0);
    }

    #[test]
    fn a_mode_damped_below_the_threshold_gets_the_notch() {
        let c = ShapingConfig::default();
        assert!(!c.notch_on(0) && !c.notch_on(1), "the default stage: off");
        let mut c = ShapingConfig::default();
        c.mode[1].damping_ratio = 0.02;
        assert!(!c.notch_on(0) && c.notch_on(1), "ζ 0.02 < 0.03: on");
        c.notch[1].below_damping = 0.0;
        assert!(!c.notch_on(1), "0: only when enabled");
        c.notch[1].enabled = true;
        assert!(c.notch_on(1));
        for bad in [-0.1, 1.5, f64::NAN] {
            let mut c = ShapingConfig::default();
            c.notch[0].below_damping = bad;
            assert!(matches!(
                c.validate(),
                Err(ShapingError::NotchDamping { axis: 0, .. })
            ));
        }
        let json = r#"{"notch": [{"enabled": true}, {"below_damping": 0.0}]}"#;
        let c: ShapingConfig = serde_json::from_str(json).unwrap();
        assert_eq!(c.notch[0].below_damping, DEFAULT_NOTCH_BELOW_DAMPING);
        assert_eq!(c.notch[1].below_damping, 0.0);
    }

    /// Gain of the notch at `f_hz`, measured by running a sine through it.
    fn gain(n: &mut Notch, f_hz: f64, dt: f64) -> f64 {
        let mut peak: f64 = 0.0;
        let ticks = (0.2 / dt) as usize;
        for k in 0..ticks {
            let y = n.update((2.0 * PI * f_hz * k as f64 * dt).sin(), dt);
            if k > ticks / 2 {
                peak = peak.max(y.abs());
            }
        }
        peak
    }

    #[test]
    fn the_notch_removes_its_frequency_and_passes_dc_and_low_frequencies() {
        let dt = 1e-4;
        let mut n = Notch::new(600.0, 300.0);
        assert!(gain(&mut n, 600.0, dt) < 0.02);
        let mut n = Notch::new(600.0, 300.0);
        assert!(gain(&mut n, 20.0, dt) > 0.99);
        let mut n = Notch::new(600.0, 300.0);
        let g = gain(&mut n, 750.0, dt);
        assert!(g > 0.5 && g < 0.8, "{g}");
        // Bumpless: settled at a constant, the output is that constant.
        let mut n = Notch::new(600.0, 300.0);
        n.settle_at(0.37);
        for _ in 0..100 {
            assert!((n.update(0.37, dt) - 0.37).abs() < 1e-12);
        }
    }
}
