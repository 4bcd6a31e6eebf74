//! Gain scheduling of the PI by the plant's local slope: the scale `k` by which each axis's
//! `Kp` and `Ki` are multiplied, tick by tick, from the identified hysteresis model
//! ([`crate::hysteresis`]), its configuration ([`GainScheduleConfig`]) and its smoothing
//! ([`GainSchedule`]).
//!
//! # Why
//! The PI's loop gain is `Kp · s` (and `Ki · s`), `s` the plant's local slope in µm per unit
//! duty. On this stage `s` is ~200 µm/duty on the steep ridge of every ascending branch and
//! ~6 µm/duty elsewhere: the default gains ([`crate::pi::PiConfig::default`]) were tuned so
//! that the loop is stable and does not overshoot on the ridge, and are therefore ~30× too
//! low on the flat part. There `Ki · s` is ~6 /s, a time constant of ~160 ms: the 0.4 µm a
//! feedforward leaves (0.07 duty) takes the integrator 100–200 ms to supply, and the duty it
//! then holds carries over into the next move, where on the ridge it is many µm.
//!
//! # The schedule
//! With a model held, per axis and per tick,
//!
//! ```text
//! k* = clamp(s_ref / s_local, 1, max_scale)
//! k  = k + (k* − k) · dt / (τ + dt)        τ = filter_s rising, filter_s / FALL_RATIO falling
//! Kp_eff = k · Kp,   Ki_eff = k · Ki
//! ```
//!
//! so the loop gain `Kp · k · s_local` is that of the ridge, where the configured gains were
//! tuned, wherever the stage is (up to `max_scale`). `k ≥ 1`: nowhere is the loop made
//! slower than the configured PI.
//!
//! - `s_local` is the model's slope at its current state and duty
//!   ([`crate::hysteresis::AxisModel::secant_slopes`]) in the direction the PI pushes: the up slope
//!   when the error asks for more duty, the down slope when it asks for less. Just after a
//!   reversal that is the small elastic slope of the plays that follow at once, which the
//!   model knows. Inside a deadband around the target (the error within `deadband_um`) the
//!   sign of the error is the encoder's noise, so the larger of the two slopes is taken (the
//!   smaller `k`): on the ridge, a dither between an elastic slope down and the ridge's slope
//!   up must not raise the gain on the ridge.
//! - `s_ref` is the slope the configured gains were tuned for: a configured value (default
//!   [`DEFAULT_REFERENCE_SLOPE_UM_PER_DUTY`], the plant's ridge), or the model's steepest
//!   slope on the paths it was fitted on
//!   ([`crate::hysteresis::AxisModel::steepest_ascending_slope`], computed once, at the fit;
//!   see [`GainScheduleConfig::default`] for why that is not the default).
//! - Both slopes are secants over half a grid step of duty
//!   ([`crate::hysteresis::AxisModel::secant_slopes`]), not the model's local derivative,
//!   which jumps between the pieces of a piecewise-linear model.
//! - The filter keeps the gain from jumping (the proportional term is `Kp · k · e`, so a step
//!   of `k` steps the duty); it falls [`FALL_RATIO`] times faster than it rises, because
//!   entering the ridge with the gain of the flat part is the unsafe direction and a lower
//!   gain is never the unstable one.
//! - Bumpless: the PI's integral is held as duty ([`crate::pi`]), so scaling only scales its
//!   increments; the integral itself does not change when `k` does.
//! - Without a model, or disabled, `k = 1`: today's PI. The filter restarts at 1 whenever the
//!   schedule was not in use, so switching it on never steps the gain.
//!
//! # The model-linearized feedback
//! [`crate::model_feedback`] (`[stage.model_feedback]`) does exactly what this approximates:
//! its PI acts in µm and its correction passes through the model's inverse, so the loop gain
//! follows the local slope without a bound and the integral holds a position correction
//! instead of a duty. Where it is in use (`pi-pim` holding and moving), the duty PI and so
//! this scale are not used; elsewhere (trajectories, the other modes) the schedule still
//! applies when enabled. Both are off by default and independent.
//!
//! # Limits of the argument
//! - The loop gain that matters for stability is the small-signal one, and the resonance
//!   bounds it everywhere, not only on the ridge: `max_scale` must stay below the ultimate
//!   gain over `Kp` at the flattest operating point (see [`GainScheduleConfig::default`]).
//! - The model's slope is the fit's: where the model is flatter than the plant (just before
//!   the ridge, or a model whose state has drifted from the plant's history) the gain is too
//!   high by their ratio, which `max_scale` bounds. A feedforward that leaves µm of error on
//!   the ridge (`pi-lffc`, a 60 s `pi-nn`) makes that worse: the proportional term of the
//!   flat part's gain on a µm error is many µm on the ridge.

use serde::{Deserialize, Serialize};

/// How many times faster the scale falls than it rises ([`GainSchedule::update`]).
pub const FALL_RATIO: f64 = 8.0;

/// Settings of the gain schedule (`[stage.gain_schedule]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GainScheduleConfig {
    /// Scale the PI's gains by the local slope while a hysteresis model is held.
    pub enabled: bool,
    /// Largest scale of the gains (≥ 1).
    pub max_scale: f64,
    /// Time constant of the scale's filter while it rises, s (it falls
    /// [`FALL_RATIO`] times faster).
    pub filter_s: f64,
    /// The slope the configured gains were tuned for, µm per duty; `None`: the model's
    /// steepest slope on the paths it was fitted on
    /// ([`crate::hysteresis::AxisModel::steepest_ascending_slope`]).
    pub reference_slope_um_per_duty: Option<f64>,
    /// Within this error of the target the larger of the two slopes is used, µm; `None`:
    /// two encoder counts.
    pub deadband_um: Option<f64>,
}

/// The default reference slope, µm per duty: the plant's ridge (the default stage climbs
/// 10 → 15 µm between duty 0.75 and 0.79, ~125 µm/duty; the fitted model's secants on the
/// plant's ridge during `pi-pim` moves are 100–115), and the slope used when the
/// configuration asks for the model's and the model has none (a model read from a file).
pub const DEFAULT_REFERENCE_SLOPE_UM_PER_DUTY: f64 = 120.0;

/// Default largest scale (see [`GainScheduleConfig::default`]).
pub const DEFAULT_MAX_SCALE: f64 = 8.0;
/// Default filter time constant, s.
pub const DEFAULT_FILTER_S: f64 = 2e-3;

impl Default for GainScheduleConfig {
    /// Off; when on: at most 8× the configured gains, a 2 ms filter, a reference slope of
    /// 120 µm/duty ([`DEFAULT_REFERENCE_SLOPE_UM_PER_DUTY`]), a deadband of two counts.
    ///
    /// - **Off** because it is not better on every test: on the default stage (12 random
    ///   moves of 1–15 µm, 300 µm/s, ZVD, `examples/ptp_fast.rs`) it halves the settle time
    ///   in `pi` (median 169 → 90 ms, max 266 → 119 ms, overshoot unchanged) and in `pi-pim`
    ///   (33–120 ms instead of 100–210 ms) but raises `pi-pim`'s overshoot (1 ms mean) from
    ///   0.08 to 0.29 µm, and `pi-lffc` and `pi-nn` then fault (encoder overspeed) where
    ///   they did not: their feedforward leaves µm of error on the ridge, and `Kp·k·e` with
    ///   the flat part's `k` is then tens of µm there before the scale has fallen. In
    ///   `tests/core_ptp.rs` (seed 3) `pi` goes from a median of 173 ms (max 234, one move
    ///   unsettled in 300 ms) to 84 ms (max 123), and stays stable with 300, 900 and 1200 Hz
    ///   flexures, but with a 400 Hz, ζ 0.02 one it faulted: the higher resonance peak
    ///   lowers the ultimate gain below `max_scale·Kp`.
    /// - **`max_scale` 8**: the resonance bounds the small-signal loop gain wherever the
    ///   stage is. The relay test of [`crate::pi::PiConfig::default`] found the ultimate gain
    ///   at 9 µm to be 8.9e-2 duty/µm, 22× the default `Kp`: at 20 the loop oscillated at
    ///   rest there and faulted; 8 leaves a gain margin of ~2.8.
    /// - **The reference slope 120 µm/duty, not the model's**: the fitted model is
    ///   piecewise linear on a grid of ~0.06 duty, and where several ramps overlap its
    ///   secants on the sweep's own paths reach 586 / 786 µm/duty (x / y), five times the
    ///   plant's ridge. With that reference `k` stayed at its limit on the plant's ridge
    ///   (the model's slope there was ~110) and the loop oscillated.
    fn default() -> Self {
        GainScheduleConfig {
            enabled: false,
            max_scale: DEFAULT_MAX_SCALE,
            filter_s: DEFAULT_FILTER_S,
            reference_slope_um_per_duty: Some(DEFAULT_REFERENCE_SLOPE_UM_PER_DUTY),
            deadband_um: None,
        }
    }
}

/// Why a [`GainScheduleConfig`] was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GainScheduleError {
    /// `max_scale` must be finite and ≥ 1.
    #[error("gain_schedule.max_scale must be finite and >= 1 (got {0})")]
    MaxScale(f64),
    /// `filter_s` must be finite and ≥ 0.
    #[error("gain_schedule.filter_s must be finite and >= 0 (got {0})")]
    Filter(f64),
    /// The reference slope must be finite and > 0.
    #[error("gain_schedule.reference_slope_um_per_duty must be finite and > 0 (got {0})")]
    ReferenceSlope(f64),
    /// The deadband must be finite and ≥ 0.
    #[error("gain_schedule.deadband_um must be finite and >= 0 (got {0})")]
    Deadband(f64),
}

/// Largest `max_scale` accepted.
pub const MAX_MAX_SCALE: f64 = 200.0;
/// Longest filter time constant accepted, s.
pub const MAX_FILTER_S: f64 = 1.0;

impl GainScheduleConfig {
    /// Checks the settings.
    pub fn validate(&self) -> Result<(), GainScheduleError> {
        if !(self.max_scale.is_finite() && (1.0..=MAX_MAX_SCALE).contains(&self.max_scale)) {
            return Err(GainScheduleError::MaxScale(self.max_scale));
        }
        if !(self.filter_s.is_finite() && (0.0..=MAX_FILTER_S).contains(&self.filter_s)) {
            return Err(GainScheduleError::Filter(self.filter_s));
        }
        if let Some(s) = self.reference_slope_um_per_duty {
            if !(s.is_finite() && s > 0.0) {
                return Err(GainScheduleError::ReferenceSlope(s));
            }
        }
        if let Some(d) = self.deadband_um {
            if !(d.is_finite() && d >= 0.0) {
                return Err(GainScheduleError::Deadband(d));
            }
        }
        Ok(())
    }

    /// The scale the schedule aims for: `clamp(reference / local, 1, max_scale)`, `local` the
    /// up slope if `error_um > deadband_um`, the down slope if `error_um < −deadband_um`, the
    /// larger of the two inside the deadband. A slope that is not finite and positive gives 1.
    #[inline]
    pub fn target(
        &self,
        reference_slope: f64,
        (up, down): (f64, f64),
        error_um: f64,
        deadband_um: f64,
    ) -> f64 {
        let local = if error_um > deadband_um {
            up
        } else if error_um < -deadband_um {
            down
        } else {
            up.max(down)
        };
        let k = reference_slope / local;
        if k.is_finite() && local > 0.0 {
            k.clamp(1.0, self.max_scale)
        } else {
            1.0
        }
    }
}

/// The smoothed scale of one axis (1 when the schedule is not in use).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GainSchedule {
    scale: f64,
}

impl Default for GainSchedule {
    fn default() -> Self {
        GainSchedule { scale: 1.0 }
    }
}

impl GainSchedule {
    /// The scale in use.
    pub fn scale(&self) -> f64 {
        self.scale
    }

    /// Back to 1 (the schedule is not in use).
    pub fn reset(&mut self) {
        self.scale = 1.0;
    }

    /// One tick towards `target` (first order, `filter_s` rising, `filter_s / FALL_RATIO`
    /// falling; exact for any `dt_s`: the step never passes the target); returns the scale.
    #[inline]
    pub fn update(&mut self, cfg: &GainScheduleConfig, target: f64, dt_s: f64) -> f64 {
        let tau = if target > self.scale {
            cfg.filter_s
        } else {
            cfg.filter_s / FALL_RATIO
        };
        let a = if tau > 0.0 { dt_s / (tau + dt_s) } else { 1.0 };
        let next = self.scale + (target - self.scale) * a;
        self.scale = if next.is_finite() {
            next.clamp(1.0, cfg.max_scale.max(1.0))
        } else {
            1.0
        };
        self.scale
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 1e-4;

    #[test]
    fn the_target_is_the_ratio_of_the_slopes_in_the_direction_pushed_clamped() {
        let cfg = GainScheduleConfig {
            max_scale: 20.0,
            ..GainScheduleConfig::default()
        };
        // Up 10, down 50, reference 100: pushing up k = 10, down k = 2.
        assert_eq!(cfg.target(100.0, (10.0, 50.0), 1.0, 0.1), 10.0);
        assert_eq!(cfg.target(100.0, (10.0, 50.0), -1.0, 0.1), 2.0);
        // Inside the deadband the larger slope: k = 2.
        assert_eq!(cfg.target(100.0, (10.0, 50.0), 0.05, 0.1), 2.0);
        assert_eq!(cfg.target(100.0, (10.0, 50.0), -0.05, 0.1), 2.0);
        // Clamped to [1, max_scale].
        assert_eq!(cfg.target(100.0, (0.5, 0.5), 1.0, 0.1), 20.0);
        assert_eq!(cfg.target(100.0, (400.0, 400.0), 1.0, 0.1), 1.0);
        // A slope that is not positive and finite: 1.
        assert_eq!(cfg.target(100.0, (0.0, 0.0), 1.0, 0.1), 1.0);
        assert_eq!(cfg.target(100.0, (f64::NAN, 1.0), 1.0, 0.1), 1.0);
        assert_eq!(cfg.target(f64::NAN, (10.0, 10.0), 1.0, 0.1), 1.0);
    }

    #[test]
    fn the_scale_is_smooth_rises_with_the_filter_and_falls_faster() {
        let cfg = GainScheduleConfig {
            max_scale: 20.0,
            ..GainScheduleConfig::default()
        };
        let mut g = GainSchedule::default();
        assert_eq!(g.scale(), 1.0);
        // Towards 20: after one filter time constant ~63 % of the way, never a jump.
        let ticks = (cfg.filter_s / DT).round() as usize;
        let mut last = g.scale();
        for _ in 0..ticks {
            let k = g.update(&cfg, 20.0, DT);
            assert!(k >= last && k - last <= 19.0 * DT / cfg.filter_s + 1e-12);
            last = k;
        }
        let frac = (g.scale() - 1.0) / 19.0;
        assert!((0.58..0.68).contains(&frac), "{frac}");
        for _ in 0..20 * ticks {
            g.update(&cfg, 20.0, DT);
        }
        assert!((g.scale() - 20.0).abs() < 1e-3);
        // Down to 1: FALL_RATIO times faster (63 % within a filter time over FALL_RATIO).
        for _ in 0..(ticks as f64 / FALL_RATIO).round() as usize {
            g.update(&cfg, 1.0, DT);
        }
        let frac = (20.0 - g.scale()) / 19.0;
        assert!((0.58..0.68).contains(&frac), "{frac}");
        // Never outside [1, max_scale], and a NaN target restarts at 1.
        g.update(&cfg, 1e9, 1.0);
        assert_eq!(g.scale(), cfg.max_scale);
        g.update(&cfg, f64::NAN, DT);
        assert_eq!(g.scale(), 1.0);
        g.update(&cfg, 5.0, DT);
        g.reset();
        assert_eq!(g.scale(), 1.0);
    }

    /// One hysteretic cell (play radius 0.25, ramp over its output 0.25..0.75) of 40 µm/duty
    /// on a linear 5 µm/duty.
    fn one_cell_model() -> crate::hysteresis::AxisModel {
        crate::hysteresis::AxisModel::new(0.0, 0.5, 2, 0.0, 5.0, &[0.0, 0.0, 40.0]).unwrap()
    }

    #[test]
    fn the_slopes_are_the_branch_up_and_the_elastic_one_after_a_reversal() {
        let m = one_cell_model();
        // From the top down to 0, then up to 0.75: on the ascending branch the cell fills.
        let mut st = m.state_at(1.0);
        m.observe(&mut st, 0.0);
        m.observe(&mut st, 0.75);
        let (up, down) = m.secant_slopes(&st, 0.75);
        assert!((up - 45.0).abs() < 1e-9, "{up}");
        // Down from there, the play holds: only the linear part follows at once.
        assert!((down - 5.0).abs() < 1e-9, "{down}");
        // The schedule then pushes up with 120/45, down with 120/5 = 24 → max_scale.
        let cfg = GainScheduleConfig::default();
        assert!((cfg.target(120.0, (up, down), 1.0, 0.1) - 120.0 / 45.0).abs() < 1e-9);
        assert_eq!(cfg.target(120.0, (up, down), -1.0, 0.1), cfg.max_scale);
        // A model from its parameters has no fitted steepest slope; a fit has one.
        assert_eq!(m.steepest_ascending_slope(), None);
        let duty: Vec<f64> = (0..4000)
            .map(|i| {
                let x = (i % 1000) as f64 / 500.0;
                0.05 + 0.9 * if x < 1.0 { x } else { 2.0 - x }
            })
            .collect();
        let position = m.simulate(&duty);
        let fit = crate::hysteresis::fit_axis(
            &duty,
            &position,
            1000,
            &crate::hysteresis::FitConfig::default(),
        )
        .unwrap();
        let s = fit.model.steepest_ascending_slope().expect("a fit has one");
        assert!((30.0..60.0).contains(&s), "{s}");
    }

    #[test]
    fn settings_are_validated() {
        assert!(GainScheduleConfig::default().validate().is_ok());
        for bad in [
            GainScheduleConfig {
                max_scale: 0.5,
                ..Default::default()
            },
            GainScheduleConfig {
                max_scale: f64::NAN,
                ..Default::default()
            },
            GainScheduleConfig {
                filter_s: -1.0,
                ..Default::default()
            },
            GainScheduleConfig {
                reference_slope_um_per_duty: Some(0.0),
                ..Default::default()
            },
            GainScheduleConfig {
                deadband_um: Some(f64::INFINITY),
                ..Default::default()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }
}
