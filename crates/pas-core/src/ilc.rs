//! Iterative learning control (ILC) for repeated trajectories: a per-phase feedforward
//! correction of the duty, refined cycle by cycle.
//!
//! A trajectory that repeats (a circle, a sine) asks the plant for the same duty at the same
//! phase every period, and whatever the feedforward (LFFC, NN) gets wrong there the PI has to
//! supply late, from the error it causes. ILC moves that effort into the feedforward: it keeps
//! a table of a duty correction `c(φ)` per phase bin, adds `c` to the controller's output, and
//! after every period updates it with what the feedback still had to add:
//!
//! ```text
//! c_{k+1}(φ) = Q[ c_k(φ) + γ · fb_k(φ) ]        fb = the PI's output (p + i, after the notch)
//! duty(t)    = LFFC + NN + PI + s(t) · c(θ(t) + θ̇(t) · lead)
//! ```
//!
//! # Why the feedback, not the error
//! A correction learned from the position error needs a gain in duty per µm, and the local
//! slope of this plant's hysteresis varies ~30× along a loop (6 to 200 µm per unit duty, see
//! the simulator's calibration): one gain is either too slow on the flat part or unstable on
//! the ridge. The PI's output already is in duty and already went through the loop: learning
//! from it converges where `|1 − γ·T(jω)| < 1`, `T` the closed loop's reference-to-position
//! response, which is bounded near 1 wherever the loop is stable, on any slope. Its fixed point
//! is the duty the trajectory needs with the PI idle (`fb = 0`, hence no error).
//!
//! # The plant's delay
//! The feedback acts late: a duty written at `t` shows in the position after the driver's lag
//! and the flexure's response, and the PI answers the error after that. The table is indexed
//! by the phase at which the feedback was observed and read `lead` ahead
//! (`θ + θ̇·lead`), so the correction arrives when the plant needs it. Scans lead by the
//! axis's driver lag ([`crate::shaper::ShapingConfig`]); tracks by the driver lag plus
//! [`TRACK_LOOP_LEAD_S`], the closed loop's own delay (measured, see there).
//!
//! # Track learning: what limits it and what each setting answers
//! Measured on the default simulated stage with `examples/ilc_study.rs` (numbers there and
//! in the guide). With the first version (gain 0.5, lead = driver lag, no notch) the circle
//! (2 Hz) in `pi-lffc` plateaued at ~0.37 µm after 30 periods and the 20 Hz sine at 0.83 µm;
//! `pi` faulted. In that order:
//! - **The ridge rings.** On the steep upward branch (duty ≈ 0.78, ~30× the flat part's
//!   slope) the loop rings at the flexure's mode (±0.3 µm, a 1.7 ms period, sustained by
//!   the encoder's quantization): not repetitive, so the filter keeps it out of the table and
//!   no correction removes it; it was the circle's floor. Track learning therefore runs with
//!   the notch on the servo output ([`IlcConfig::notch`]): `pi-pim`'s floor 0.36 → 0.22 µm.
//! - **The gain sets the floor and the speed.** With the filter, the fixed point keeps a
//!   residual feedback ∝ 1/γ, and on the flat part the closed loop at 2 Hz passes only about
//!   half of the correction per period (|T| ≈ 0.45): γ = 1 ([`IlcConfig::track_gain`]) is
//!   what reaches 0.25 µm within 20 periods. Too much at 20 Hz in `pi-lffc`, where a large
//!   correction moves the hysteresis' path (the plant is not linear): the growth guard
//!   ([`IlcConfig::guard`]) halves γ when a period's RMS error grows (over the last period's,
//!   or slowly, over the run's lowest: [`GUARD_DRIFT_SHARE`]), and each bin may move
//!   at most [`IlcConfig::max_step_duty`] per period (without the limit `pi` drove the
//!   ridge's corner past the encoder's speed at 10 Hz).
//! - **A new table must not step the duty.** Its change at the phase where it takes over was
//!   held by the PI's integral until then: the learn-track activity moves it out of the
//!   integral in the same tick (`integral_shift_duty`), and the PI's range accounts for the
//!   correction. Without that, `pi-lffc` at γ = 1 faulted on the first new table (a 0.1-duty
//!   step on y, overspeed).
//! - **The constant part stays with the integral** ([`IlcConfig::zero_mean`]): in `pi` the
//!   correction would otherwise have to carry the whole duty (~0.5) and hit its clamp.
//! - **The lead.** 2 ms (driver lag + 0.75 ms) beat the driver lag alone in `pi-lffc` and
//!   `pi-nn` and equalled it in `pi-pim`; 3–4 ms helped the circle in `pi-lffc` but not the
//!   sine at 20 Hz.
//!
//! What is left: the 20 Hz sine in `pi-lffc` and `pi-nn` ends at 0.45–0.65 µm (the steep
//! branch again, now at the top of the sine), and the max error of a converged period varies
//! by about a count from period to period (quantization).
//!
//! # Robustness filter
//! `Q` is a zero-phase (centred, circular over the period) moving average, by default one
//! period of the axis's lowest mode wide: its first null sits on the mode, so what the loop
//! cannot follow (the resonance, encoder noise) does not accumulate from cycle to cycle, and
//! being centred it delays nothing. The correction is clamped to ±`max_correction_duty`.
//! (A wider filter at 20 Hz, 3 ms, did worse than the mode's period in every mode tried.)
//!
//! # Fixed size, no allocation
//! The table has [`MAX_BINS`] bins per axis (fewer when a period has fewer ticks: at most one
//! bin per tick), inline. Observing is O(1) per tick; the update and the filter run once per
//! period, O(bins), in the tick that ends it.

// Per-axis index loops mirror the per-DOF equations.
#![allow(clippy::needless_range_loop)]

use crate::types::{Axes, AXES};
use serde::{Deserialize, Serialize};
use std::f64::consts::TAU;

/// Most phase bins per axis (the table's fixed size).
pub const MAX_BINS: usize = 1024;

/// Settings of the learning (the `learn` table of the stage's configuration).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IlcConfig {
    /// Learning gain γ of scan learning: the share of the feedback's duty moved into the
    /// correction per frame, in (0, 1].
    pub gain: f64,
    /// Learning gain γ of track learning (`track --learn`), in (0, 1]: its starting value,
    /// lowered by the growth guard ([`IlcConfig::guard`]).
    pub track_gain: f64,
    /// Lead of scan learning's correction over the feedback it learned from, s (`None`: the
    /// axis's driver lag).
    pub lead_s: Option<f64>,
    /// Lead of track learning's correction, s (`None`: the axis's driver lag plus
    /// [`TRACK_LOOP_LEAD_S`]).
    pub track_lead_s: Option<f64>,
    /// Width of the zero-phase moving average, s (`None`: one period of the axis's lowest
    /// mode; 0: no filter).
    pub filter_s: Option<f64>,
    /// Largest |correction|, duty.
    pub max_correction_duty: f64,
    /// Track learning: keep the correction's mean over a period at zero, so the constant
    /// part of the feedback stays with the PI's integral, which holds it anyway (`pi` needs
    /// a large constant duty the correction's clamp would cut).
    pub zero_mean: bool,
    /// Track learning runs with the notch on the servo output ([`crate::shaper::Notch`], at
    /// the axis's mode, the configured width) on both axes, whether `x.notch.enabled` is set
    /// or not; the notch is switched back off when the learning ends. On the steep part of
    /// the hysteresis the loop rings at the mode, which no learned correction removes.
    pub notch: bool,
    /// Track learning's growth guard: a period whose RMS error (on either axis) exceeds the
    /// previous period's by more than [`GUARD_SHARE`] plus [`GUARD_MARGIN_UM`], or the
    /// lowest of the run's learned periods (since the guard last acted) by more than
    /// [`GUARD_DRIFT_SHARE`] plus [`GUARD_MARGIN_UM`], halves the gain, down to a quarter of
    /// `track_gain`.
    pub guard: bool,
    /// Track learning: the largest change of the correction in one period, duty per bin.
    /// The plant is not linear (the steep part of the hysteresis moves with the duty's
    /// history), so a period's feedback predicts only a small change well.
    pub max_step_duty: f64,
}

/// What track learning's default lead adds to the driver lag, s: the closed loop answers
/// later than the driver alone. On the default simulated stage (`examples/ilc_study.rs`,
/// gain 1) leads of 1.25, 2, 3 and 4 ms gave the circle (2 Hz) after 20 periods 0.31,
/// 0.25, 0.30 and 0.32 µm in `pi-lffc`, 0.22, 0.22, 0.25 and 0.32 µm in `pi-pim`.
pub const TRACK_LOOP_LEAD_S: f64 = 0.75e-3;

/// Relative growth of a period's RMS error the guard tolerates.
pub const GUARD_SHARE: f64 = 0.1;
/// Growth of a period's RMS error over the lowest of the run's learned periods the guard
/// tolerates (plus [`GUARD_MARGIN_UM`]): a learning that drifts away by a few per cent per
/// period passes the period-to-period test ([`GUARD_SHARE`]) every time. Measured with
/// `examples/ilc_study.rs` on a 400 Hz, ζ 0.02 flexure (`ILC_MODE_HZ=400 ILC_ZETA=0.02`,
/// `pi-pim`, sine 20 Hz): y's RMS error went from 0.12 µm (period 25) to 0.73 µm (period
/// 125), 3–8 % per period, without the guard halving the gain once.
pub const GUARD_DRIFT_SHARE: f64 = 0.25;
/// Absolute growth of a period's RMS error the guard tolerates, µm (about half an encoder
/// count of the default stage: the converged periods' RMS varies by less).
pub const GUARD_MARGIN_UM: f64 = 0.03;
/// The guard lowers the gain to at most this share of `track_gain`.
pub const GUARD_MIN_GAIN_SHARE: f64 = 0.25;

impl Default for IlcConfig {
    fn default() -> Self {
        IlcConfig {
            gain: 0.5,
            track_gain: 1.0,
            lead_s: None,
            track_lead_s: None,
            filter_s: None,
            max_correction_duty: 0.5,
            zero_mean: true,
            notch: true,
            guard: true,
            max_step_duty: 0.05,
        }
    }
}

/// Why an [`IlcConfig`] was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IlcConfigError {
    /// A field out of range.
    #[error("learn.{field} is out of range (got {value})")]
    Field {
        /// The field.
        field: &'static str,
        /// Its value.
        value: f64,
    },
}

impl IlcConfig {
    /// Checks the settings.
    pub fn validate(&self) -> Result<(), IlcConfigError> {
        let bad = |field, value: f64| Err(IlcConfigError::Field { field, value });
        if !(self.gain.is_finite() && self.gain > 0.0 && self.gain <= 1.0) {
            return bad("gain", self.gain);
        }
        let g = self.track_gain;
        if !(g.is_finite() && g > 0.0 && g <= 1.0) {
            return bad("track_gain", g);
        }
        if let Some(l) = self.lead_s {
            if !(l.is_finite() && (0.0..=0.1).contains(&l)) {
                return bad("lead_s", l);
            }
        }
        if let Some(l) = self.track_lead_s {
            if !(l.is_finite() && (0.0..=0.1).contains(&l)) {
                return bad("track_lead_s", l);
            }
        }
        if let Some(f) = self.filter_s {
            if !(f.is_finite() && (0.0..=0.1).contains(&f)) {
                return bad("filter_s", f);
            }
        }
        let s = self.max_step_duty;
        if !(s.is_finite() && s > 0.0 && s <= 1.0) {
            return bad("max_step_duty", s);
        }
        let m = self.max_correction_duty;
        if !(m.is_finite() && m > 0.0 && m <= 1.0) {
            return bad("max_correction_duty", m);
        }
        Ok(())
    }
}

/// Number of bins for a period of `period_s` at ticks of `dt_s`: one per tick, at most
/// [`MAX_BINS`], at least 8.
pub fn bins_for(period_s: f64, dt_s: f64) -> usize {
    let ticks = if dt_s > 0.0 && period_s.is_finite() {
        (period_s / dt_s).floor()
    } else {
        MAX_BINS as f64
    };
    (ticks.max(8.0) as usize).min(MAX_BINS)
}

/// A per-phase duty correction of both axes: `bins` bins over one period (θ in [0, 2π)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correction {
    bins: usize,
    duty: [[f64; MAX_BINS]; AXES],
}

impl Correction {
    /// No correction, `bins` bins (clamped to 1..=[`MAX_BINS`]).
    pub fn zero(bins: usize) -> Correction {
        Correction {
            bins: bins.clamp(1, MAX_BINS),
            duty: [[0.0; MAX_BINS]; AXES],
        }
    }

    /// From per-axis values (each `bins` long, 1..=[`MAX_BINS`], finite); `None` otherwise.
    pub fn from_values(values: [&[f64]; AXES]) -> Option<Correction> {
        let bins = values[0].len();
        if bins == 0 || bins > MAX_BINS || values.iter().any(|v| v.len() != bins) {
            return None;
        }
        let mut c = Correction::zero(bins);
        for a in 0..AXES {
            if values[a].iter().any(|v| !v.is_finite()) {
                return None;
            }
            c.duty[a][..bins].copy_from_slice(values[a]);
        }
        Some(c)
    }

    /// Number of bins.
    pub fn bins(&self) -> usize {
        self.bins
    }

    /// The values of `axis`, one per bin.
    pub fn values(&self, axis: usize) -> &[f64] {
        &self.duty[axis][..self.bins]
    }

    /// Largest |value| of `axis`, duty.
    pub fn peak(&self, axis: usize) -> f64 {
        self.values(axis).iter().fold(0.0f64, |m, v| m.max(v.abs()))
    }

    /// The correction of `axis` at phase `theta_rad` (any real; periodic), linearly
    /// interpolated between bins.
    #[inline]
    pub fn at(&self, axis: usize, theta_rad: f64) -> f64 {
        let n = self.bins;
        let x = theta_rad.rem_euclid(TAU) / TAU * n as f64;
        // rem_euclid can return TAU itself for tiny negative inputs: wrap the index.
        let i = (x.floor() as usize) % n;
        let f = x - x.floor();
        let t = &self.duty[axis];
        t[i] + f * (t[(i + 1) % n] - t[i])
    }
}

/// The learning state of one trajectory: the correction in use and the feedback collected
/// over the period in progress.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Learner {
    gain: f64,
    lead_s: Axes<f64>,
    /// Half width of the moving average per axis, bins.
    half_width: Axes<usize>,
    max_duty: f64,
    zero_mean: bool,
    /// Largest change of a bin per period, duty.
    max_step: f64,
    corr: Correction,
    /// Feedback summed per bin over the period in progress (scratch of the update after).
    sum: [[f64; MAX_BINS]; AXES],
    count: [u32; MAX_BINS],
}

impl Learner {
    /// Learning with `cfg` from `start` (its number of bins is kept). `period_s` is the
    /// trajectory's period; `driver_lag_s` and `mode_hz` per axis supply the defaults of the
    /// lead and the filter width.
    pub fn new(
        cfg: &IlcConfig,
        start: Correction,
        period_s: f64,
        driver_lag_s: Axes<f64>,
        mode_hz: Axes<f64>,
    ) -> Learner {
        let bin_s = period_s / start.bins as f64;
        let mut lead_s = [0.0; AXES];
        let mut half_width = [0; AXES];
        for a in 0..AXES {
            lead_s[a] = cfg.lead_s.unwrap_or(driver_lag_s[a]).max(0.0);
            let width_s = cfg.filter_s.unwrap_or(if mode_hz[a] > 0.0 {
                1.0 / mode_hz[a]
            } else {
                0.0
            });
            let width_bins = if bin_s > 0.0 { width_s / bin_s } else { 0.0 };
            // An odd number of bins (2h + 1) closest to the width, at most half the period.
            half_width[a] = ((width_bins - 1.0) / 2.0).round().max(0.0) as usize;
            half_width[a] = half_width[a].min((start.bins - 1) / 2);
        }
        Learner {
            gain: cfg.gain,
            lead_s,
            half_width,
            max_duty: cfg.max_correction_duty,
            zero_mean: false,
            max_step: f64::INFINITY,
            corr: start,
            sum: [[0.0; MAX_BINS]; AXES],
            count: [0; MAX_BINS],
        }
    }

    /// This learning with gain `gain` (in (0, 1]), with `zero_mean` the correction's mean
    /// over a period kept at zero (see [`IlcConfig::zero_mean`]), and each bin changed by
    /// at most `max_step_duty` per period. [`Learner::new`] uses `cfg.gain`, keeps the mean
    /// and does not limit the change.
    pub fn tuned(mut self, gain: f64, zero_mean: bool, max_step_duty: f64) -> Learner {
        self.gain = gain;
        self.zero_mean = zero_mean;
        self.max_step = max_step_duty;
        self
    }

    /// The learning gain in use.
    pub fn gain(&self) -> f64 {
        self.gain
    }

    /// Sets the learning gain (from the next period).
    pub fn set_gain(&mut self, gain: f64) {
        self.gain = gain;
    }

    /// The correction in use.
    pub fn correction(&self) -> &Correction {
        &self.corr
    }

    /// The duty correction of `axis` to add now, at phase `theta_rad` with phase rate
    /// `rate_rad_per_s`, scaled by `scale` (the trajectory's rate relative to its full rate:
    /// the correction fades in and out with the ramps).
    #[inline]
    pub fn output(&self, axis: usize, theta_rad: f64, rate_rad_per_s: f64, scale: f64) -> f64 {
        scale
            * self
                .corr
                .at(axis, theta_rad + rate_rad_per_s * self.lead_s[axis])
    }

    /// Collects the feedback `feedback_duty` (both axes) the loop needed at phase `theta_rad`.
    #[inline]
    pub fn observe(&mut self, theta_rad: f64, feedback_duty: Axes<f64>) {
        let n = self.corr.bins;
        let x = theta_rad.rem_euclid(TAU) / TAU * n as f64;
        let i = (x.floor() as usize) % n;
        for a in 0..AXES {
            if feedback_duty[a].is_finite() {
                self.sum[a][i] += feedback_duty[a];
            }
        }
        self.count[i] += 1;
    }

    /// Ends a period: `c ← Q[c + γ · mean feedback]` per bin (a bin that saw no feedback
    /// keeps its value), clamped, then the collected feedback is cleared. O(bins).
    pub fn end_period(&mut self) {
        let n = self.corr.bins;
        for a in 0..AXES {
            // raw = c + γ·fb, into the scratch.
            for i in 0..n {
                let c = self.corr.duty[a][i];
                self.sum[a][i] = if self.count[i] > 0 {
                    c + self.gain * self.sum[a][i] / self.count[i] as f64
                } else {
                    c
                };
            }
            if self.zero_mean {
                let mean = self.sum[a][..n].iter().sum::<f64>() / n as f64;
                for v in &mut self.sum[a][..n] {
                    *v -= mean;
                }
            }
            // Centred circular moving average of 2h + 1 bins, by a running sum.
            let h = self.half_width[a];
            let w = (2 * h + 1) as f64;
            let raw = &self.sum[a];
            let mut acc = 0.0;
            for k in 0..=2 * h {
                acc += raw[(k + n - h) % n];
            }
            // The bins entering and leaving the window, advanced with a wrap instead of a
            // division per bin (this runs in the tick that ends a period).
            let (mut enter, mut leave) = ((h + 1) % n, (n - h) % n);
            for i in 0..n {
                let old = self.corr.duty[a][i];
                let new = old + (acc / w - old).clamp(-self.max_step, self.max_step);
                self.corr.duty[a][i] = new.clamp(-self.max_duty, self.max_duty);
                acc += raw[enter] - raw[leave];
                enter += 1;
                if enter == n {
                    enter = 0;
                }
                leave += 1;
                if leave == n {
                    leave = 0;
                }
            }
        }
        for a in 0..AXES {
            self.sum[a][..n].fill(0.0);
        }
        self.count[..n].fill(0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn learner(bins: usize, filter_s: f64, gain: f64) -> Learner {
        let cfg = IlcConfig {
            gain,
            lead_s: Some(0.0),
            filter_s: Some(filter_s),
            ..IlcConfig::default()
        };
        Learner::new(&cfg, Correction::zero(bins), 1.0, [0.0; 2], [600.0; 2])
    }

    #[test]
    fn bins_follow_the_period_up_to_the_maximum() {
        assert_eq!(bins_for(0.05, 1e-4), 500);
        assert_eq!(bins_for(0.1, 1e-4), 1000);
        assert_eq!(bins_for(0.5, 1e-4), MAX_BINS);
        assert_eq!(bins_for(1e-4, 1e-4), 8);
    }

    #[test]
    fn the_table_interpolates_and_wraps() {
        let mut v = [0.0; 4];
        v[1] = 1.0;
        let c = Correction::from_values([&v, &v]).unwrap();
        let bin = TAU / 4.0;
        assert!((c.at(0, bin) - 1.0).abs() < 1e-12);
        assert!((c.at(0, 1.5 * bin) - 0.5).abs() < 1e-12);
        assert!((c.at(1, bin + TAU) - 1.0).abs() < 1e-12);
        assert!((c.at(1, bin - TAU) - 1.0).abs() < 1e-12);
        // Between the last bin and the first.
        assert!(c.at(0, 3.5 * bin).abs() < 1e-12);
        assert!(Correction::from_values([&v, &v[..3]]).is_none());
        assert!(Correction::from_values([&[f64::NAN], &[0.0]]).is_none());
    }

    #[test]
    fn a_period_moves_gain_times_the_mean_feedback_into_the_table() {
        let mut l = learner(4, 0.0, 0.5);
        let bin = TAU / 4.0;
        // Two samples in bin 2, one in bin 0.
        l.observe(2.1 * bin, [0.2, -0.2]);
        l.observe(2.6 * bin, [0.4, -0.4]);
        l.observe(0.5 * bin, [0.1, 0.0]);
        l.end_period();
        let c = l.correction();
        assert!((c.values(0)[2] - 0.15).abs() < 1e-12, "{:?}", c.values(0));
        assert!((c.values(1)[2] + 0.15).abs() < 1e-12);
        assert!((c.values(0)[0] - 0.05).abs() < 1e-12);
        assert_eq!(c.values(0)[1], 0.0);
        // The next period starts from the table and fresh sums.
        l.observe(2.5 * bin, [0.0, 0.0]);
        l.end_period();
        assert!((l.correction().values(0)[2] - 0.15).abs() < 1e-12);
    }

    #[test]
    fn the_filter_is_centred_and_circular() {
        // 100 bins over 1 s: 10 ms per bin; a 30 ms filter averages 3 bins.
        let mut l = learner(100, 0.03, 1.0);
        l.observe(0.0, [0.9, 0.0]);
        l.end_period();
        let v = l.correction().values(0);
        for (i, expect) in [(99, 0.3), (0, 0.3), (1, 0.3), (2, 0.0), (98, 0.0)] {
            assert!((v[i] - expect).abs() < 1e-12, "bin {i}: {}", v[i]);
        }
    }

    #[test]
    fn the_correction_is_clamped() {
        let mut l = learner(8, 0.0, 1.0);
        for _ in 0..10 {
            l.observe(0.0, [1.0, -1.0]);
            l.end_period();
        }
        assert_eq!(l.correction().values(0)[0], 0.5);
        assert_eq!(l.correction().values(1)[0], -0.5);
    }

    #[test]
    fn the_output_leads_and_scales() {
        let mut v = [0.0; 8];
        v[2] = 1.0;
        let cfg = IlcConfig {
            lead_s: Some(0.25),
            ..IlcConfig::default()
        };
        let l = Learner::new(
            &cfg,
            Correction::from_values([&v, &v]).unwrap(),
            1.0,
            [0.0; 2],
            [600.0; 2],
        );
        // At 1 rev/s, a 0.25 s lead reads a quarter period (two bins) ahead.
        assert!((l.output(0, 0.0, TAU, 1.0) - 1.0).abs() < 1e-12);
        assert!((l.output(0, 0.0, TAU, 0.5) - 0.5).abs() < 1e-12);
        assert_eq!(l.output(0, 0.0, 0.0, 1.0), 0.0);
    }

    #[test]
    fn tuned_keeps_the_mean_at_zero_and_limits_the_step() {
        let cfg = IlcConfig {
            lead_s: Some(0.0),
            filter_s: Some(0.0),
            ..IlcConfig::default()
        };
        let mut l = Learner::new(&cfg, Correction::zero(4), 1.0, [0.0; 2], [600.0; 2])
            .tuned(1.0, true, 0.05);
        assert_eq!(l.gain(), 1.0);
        let bin = TAU / 4.0;
        // x: 0.04 in bin 0, 0 elsewhere (mean 0.01); y: 0.2 in every bin.
        for k in 0..4 {
            l.observe(
                (k as f64 + 0.5) * bin,
                [if k == 0 { 0.04 } else { 0.0 }, 0.2],
            );
        }
        l.end_period();
        let c = l.correction();
        assert!((c.values(0)[0] - 0.03).abs() < 1e-12, "{:?}", c.values(0));
        assert!((c.values(0)[1] + 0.01).abs() < 1e-12);
        assert_eq!(c.values(1), [0.0; 4]);
        // A large feedback moves each bin by at most the step.
        for k in 0..4 {
            l.observe(
                (k as f64 + 0.5) * bin,
                [if k == 0 { 0.8 } else { 0.0 }, 0.0],
            );
        }
        l.end_period();
        let c = l.correction();
        assert!((c.values(0)[0] - 0.08).abs() < 1e-12, "{:?}", c.values(0));
        assert!((c.values(0)[1] + 0.06).abs() < 1e-12, "{:?}", c.values(0));
        l.set_gain(0.25);
        assert_eq!(l.gain(), 0.25);
    }
}
