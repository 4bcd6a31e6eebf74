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
//! - **A new table must not step the duty, nor kick the integral.** Replaced whole at a
//!   period's end, the table stepped the duty by its change at that phase (`pi-lffc` at
//!   γ = 1 faulted on the first new table: a 0.1-duty step on y, overspeed). Handing that
//!   change to the PI's integral in the same tick kept the duty continuous, but the integral
//!   then held a constant the new table did not ask for, the loop took it back over the next
//!   period, and the learning learned that recovery as if it were repetitive: a period-two
//!   oscillation at the hand-over. In `experiment`'s comparison (the `pi-pim` stage learns
//!   the 20 Hz sine after running it as a plain track, which leaves the first learned period
//!   at 0.9 µm instead of 0.5) the table's change at the period's start alternated by
//!   ±0.004 duty, correlated −1.00 with the previous period's change from period 10 on, and
//!   the last ten periods reached 0.55–0.62 µm (RMS 0.16–0.20 µm) on seeds 1–5; on a fresh
//!   stage the same mode was there at a tenth of the size and slowly growing. Track learning
//!   therefore updates **bin by bin** ([`Learner::per_bin`], a repetitive controller's
//!   form): each bin as soon as its filter window has been observed, half a window behind
//!   the observation, while the correction is read `lead` ahead of it — every bin is read
//!   with the previous period's update, neighbours alike, so the duty never steps, and a
//!   period's end only takes the table's mean out of every bin alike (a constant the
//!   integral takes over exactly). The first period is still learned whole at its end, with
//!   the hand-over (the feedback's mean, which `zero_mean` leaves to the integral, is known
//!   only then; estimated from the bins seen so far it distorted the first table, and
//!   `pi-lffc`'s circle ended at 0.28 µm instead of 0.25). Where the learning started, a
//!   bin with one period's change more meets one without it: the duty moves there by the
//!   last period's change of that bin, once a period, which vanishes as the learning
//!   converges. The comparison's last ten learned periods: 0.49 / 0.50 µm max, RMS 0.09 /
//!   0.085, on seeds 1–5 (`examples/ilc_compare.rs`). In `pi` and `pi-lffc` at 10–20 Hz,
//!   where the feedback carries most of the duty and the guard halves the gain, the
//!   learning now takes other paths: `pi-lffc` at 20 Hz ends better (0.38 / 0.12 µm max /
//!   RMS after 50 periods, was 0.51 / 0.17), at 10 Hz worse (0.58 / 0.18, was 0.30 / 0.08;
//!   without the guard 0.37 / 0.17), `pi` at 20 Hz worse (1.56 / 0.76, was 0.74 / 0.28).
//! - **The constant part stays with the integral** ([`IlcConfig::zero_mean`]): in `pi` the
//!   correction would otherwise have to carry the whole duty (~0.5) and hit its clamp. Bin
//!   by bin, the feedback is learned without its mean over the last period (the bins' last
//!   visits), and what is left in the table's mean moves to the integral at a period's end.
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
//! bin per tick), inline. Per period (scan learning): observing is O(1) per tick; the update
//! and the filter run once per period, O(bins), in the tick that ends it. Bin by bin (track
//! learning): leaving a bin costs the filter's window (17 bins at 20 Hz on the default
//! stage), a period's end O(bins) for the mean.
//!
//! Where the learning started, a bin observed last in a period meets one observed first in
//! the next: the filter's window there mixes bins updated once more on one side, which
//! moves those few bins a few per cent more while the table still changes (none once it has
//! converged).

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
    /// or not; when the learning ends the notch goes back off unless `x.notch.enabled` or the
    /// mode's damping below `notch.below_damping` (default 0.03) keeps it on. On the steep
    /// part of the hysteresis the loop rings at the mode, which no learned correction removes.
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
    /// The correction as it stood at the last period's end ([`Learner::period_correction`]).
    period_corr: Correction,
    /// Bin by bin, per axis: updates still due to the last period's trailing bins (whose
    /// filter window ends in the next period), each copied into `period_corr` as it is made.
    period_pending: Axes<usize>,
    /// Per period: the feedback summed per bin over the period in progress (scratch of the
    /// update after). Per bin ([`Learner::per_bin`]): `c + γ · (fb − dc)` of each bin, from
    /// its last visit (what the filter averages).
    sum: [[f64; MAX_BINS]; AXES],
    count: [u32; MAX_BINS],
    /// Updating bin by bin (`None`: once per period).
    per_bin: Option<PerBin>,
}

/// The state of bin-by-bin updating ([`Learner::per_bin`]).
#[derive(Debug, Clone, Copy, PartialEq)]
struct PerBin {
    /// The bin being observed, its feedback summed and its samples.
    bin: Option<usize>,
    bin_sum: Axes<f64>,
    bin_count: u32,
    /// No period has ended yet: the first is learned per period (the feedback's mean is
    /// not known before it ends).
    first: bool,
    /// Bins left (observed to their end) since the learning started or was flushed.
    left: usize,
    /// The mean feedback of each bin at its last visit (`seen`: visited at all), and their
    /// sum over the visited bins: the feedback's mean over the last period, which
    /// `zero_mean` learns without (it stays with the PI's integral).
    fb_mean: [[f64; MAX_BINS]; AXES],
    seen: [bool; MAX_BINS],
    fb_sum: Axes<f64>,
    seen_bins: usize,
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
            period_corr: start,
            period_pending: [0; AXES],
            sum: [[0.0; MAX_BINS]; AXES],
            count: [0; MAX_BINS],
            per_bin: None,
        }
    }

    /// This learning updated bin by bin (track learning) after its first period (learned
    /// whole at its end, as without): each bin is updated as soon as the feedback over its
    /// filter's window has been observed, half a filter width behind the observation,
    /// instead of the whole table at the end of a period. The correction is read `lead`
    /// ahead of the observation, so every bin is read with the update of the period before,
    /// neighbouring bins alike, and nothing needs to be handed to the PI's integral except
    /// the table's mean ([`Learner::end_period`]). With `zero_mean` the feedback is learned
    /// without its mean over the last period (the bins' last visits).
    pub fn per_bin(mut self) -> Learner {
        let n = self.corr.bins;
        for a in 0..AXES {
            // An unobserved bin's value in a window: its correction as it is.
            self.sum[a][..n].copy_from_slice(&self.corr.duty[a][..n]);
        }
        self.per_bin = Some(PerBin {
            first: true,
            bin: None,
            bin_sum: [0.0; AXES],
            bin_count: 0,
            left: 0,
            fb_mean: [[0.0; MAX_BINS]; AXES],
            seen: [false; MAX_BINS],
            fb_sum: [0.0; AXES],
            seen_bins: 0,
        });
        self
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

    /// The correction as it stood at the end of the last period (or at the start, before
    /// one ended): what a learning that stops keeps. Bin by bin ([`Learner::per_bin`]) the
    /// table in use holds part of the period in progress mid-period — the bins behind the
    /// observation one period's change ahead of those in front, a seam where they meet that
    /// a run applying the table would meet once every period. A period's change is whole
    /// half a filter window into the next: its last bins are updated when their window
    /// ends, and those updates are taken into this table as they are made (a learning
    /// stopped within that half window keeps them one period behind). Per period the two
    /// are the same.
    pub fn period_correction(&self) -> &Correction {
        &self.period_corr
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
        if self.per_bin.as_ref().is_some_and(|p| !p.first) {
            self.observe_per_bin(i, feedback_duty);
            return;
        }
        for a in 0..AXES {
            if feedback_duty[a].is_finite() {
                self.sum[a][i] += feedback_duty[a];
            }
        }
        self.count[i] += 1;
    }

    /// Bin by bin: the feedback at bin `i`. Leaving a bin (the phase only moves forward; a
    /// bin skipped counts as left without feedback) stores its `c + γ · (fb − dc)` and
    /// updates the bin half a filter width behind it.
    fn observe_per_bin(&mut self, i: usize, feedback_duty: Axes<f64>) {
        let n = self.corr.bins;
        let pb = self.per_bin.as_mut().expect("per bin");
        let mut at = match pb.bin {
            Some(b) => b,
            None => {
                pb.bin = Some(i);
                i
            }
        };
        // At most one period of bins is left at once.
        let mut steps = 0;
        while at != i && steps < n {
            self.leave_bin(at);
            at = (at + 1) % n;
            steps += 1;
        }
        let pb = self.per_bin.as_mut().expect("per bin");
        pb.bin = Some(i);
        for a in 0..AXES {
            if feedback_duty[a].is_finite() {
                pb.bin_sum[a] += feedback_duty[a];
            }
        }
        pb.bin_count += 1;
    }

    /// Bin by bin: bin `y` is left with the feedback collected in it.
    fn leave_bin(&mut self, y: usize) {
        let n = self.corr.bins;
        let pb = self.per_bin.as_mut().expect("per bin");
        let count = std::mem::take(&mut pb.bin_count);
        let sums = std::mem::take(&mut pb.bin_sum);
        if count > 0 {
            if !pb.seen[y] {
                pb.seen[y] = true;
                pb.seen_bins += 1;
            } else {
                for a in 0..AXES {
                    pb.fb_sum[a] -= pb.fb_mean[a][y];
                }
            }
            for a in 0..AXES {
                let mean = sums[a] / f64::from(count);
                pb.fb_mean[a][y] = mean;
                pb.fb_sum[a] += mean;
            }
        }
        pb.left += 1;
        let left = pb.left;
        for a in 0..AXES {
            let pb = self.per_bin.as_ref().expect("per bin");
            let dc = if self.zero_mean && pb.seen_bins > 0 {
                pb.fb_sum[a] / pb.seen_bins as f64
            } else {
                0.0
            };
            let c = self.corr.duty[a][y];
            self.sum[a][y] = if count > 0 {
                c + self.gain * (pb.fb_mean[a][y] - dc)
            } else {
                c
            };
            // The bin whose window [x − h, x + h] ends here, if it was observed itself.
            let h = self.half_width[a];
            if left > h {
                self.update_bin(a, (y + n - h) % n);
            }
        }
    }

    /// Bin by bin: `c[x] ← Q[raw](x)`, the change limited to the step, clamped.
    fn update_bin(&mut self, a: usize, x: usize) {
        let n = self.corr.bins;
        let h = self.half_width[a];
        let mut acc = 0.0;
        for k in 0..=2 * h {
            acc += self.sum[a][(x + n + k - h) % n];
        }
        let old = self.corr.duty[a][x];
        let new = old + (acc / (2 * h + 1) as f64 - old).clamp(-self.max_step, self.max_step);
        self.corr.duty[a][x] = new.clamp(-self.max_duty, self.max_duty);
        if self.period_pending[a] > 0 {
            // One of the last period's trailing bins: part of that period's table.
            self.period_pending[a] -= 1;
            self.period_corr.duty[a][x] = self.corr.duty[a][x];
        }
    }

    /// Bin by bin: the learning ends; the bin in progress is left and the bins behind it
    /// that wait for their window's end are updated with what was observed (the window
    /// wraps to the start of the last period). Afterwards observing starts afresh.
    pub fn flush(&mut self) {
        let n = self.corr.bins;
        let Some(pb) = self.per_bin.as_ref() else {
            return;
        };
        let (false, Some(y)) = (pb.first, pb.bin) else {
            return;
        };
        self.leave_bin(y);
        let left = self.per_bin.as_ref().expect("per bin").left;
        for a in 0..AXES {
            let h = self.half_width[a];
            // Bins y − h + 1 ..= y are waiting (those that were observed).
            for j in (0..h.min(left)).rev() {
                self.update_bin(a, (y + n - j) % n);
            }
        }
        let pb = self.per_bin.as_mut().expect("per bin");
        pb.bin = None;
        pb.left = 0;
    }

    /// Ends a period. Per period (and bin by bin the first): `c ← Q[c + γ · mean feedback]`
    /// per bin (a bin that saw no feedback keeps its value), clamped, then the collected
    /// feedback is cleared, O(bins). Bin by bin ([`Learner::per_bin`]) the bins are already
    /// updated: with `zero_mean` the table's mean is taken out of every bin alike (the
    /// caller hands it to the integral, a change that is the same at every phase), O(bins).
    pub fn end_period(&mut self) {
        // The first period is learned whole; after a later one its trailing bins are due.
        let trailing = self.per_bin.as_ref().is_some_and(|p| !p.first);
        self.end_period_inner();
        self.period_corr = self.corr;
        // The bin in progress and the h before it: each is updated when the window of the
        // bin h after it ends, the first h + 1 updates of the next period.
        self.period_pending = if trailing {
            self.half_width.map(|h| h + 1)
        } else {
            [0; AXES]
        };
    }

    fn end_period_inner(&mut self) {
        let n = self.corr.bins;
        if let Some(pb) = self.per_bin.as_mut().filter(|p| p.first) {
            // The first period is learned whole (below); its feedback per bin is where the
            // mean of the next period's starts.
            for i in 0..n {
                if self.count[i] > 0 {
                    pb.seen[i] = true;
                    pb.seen_bins += 1;
                    for a in 0..AXES {
                        let mean = self.sum[a][i] / f64::from(self.count[i]);
                        pb.fb_mean[a][i] = mean;
                        pb.fb_sum[a] += mean;
                    }
                }
            }
            pb.first = false;
            self.end_period_whole();
            for a in 0..AXES {
                self.sum[a][..n].copy_from_slice(&self.corr.duty[a][..n]);
            }
            return;
        }
        if self.per_bin.is_some() {
            if self.zero_mean {
                for a in 0..AXES {
                    let mean = self.corr.duty[a][..n].iter().sum::<f64>() / n as f64;
                    for i in 0..n {
                        self.corr.duty[a][i] =
                            (self.corr.duty[a][i] - mean).clamp(-self.max_duty, self.max_duty);
                        // The stored windows hold c: they move with it.
                        self.sum[a][i] -= mean;
                    }
                }
            }
            return;
        }
        self.end_period_whole();
    }

    /// [`Learner::end_period`] per period.
    fn end_period_whole(&mut self) {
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

    /// A bin-by-bin learner over 100 bins of a 1 s period, lead 0.
    fn per_bin(start: Correction, filter_s: f64, gain: f64, zero_mean: bool) -> Learner {
        let cfg = IlcConfig {
            lead_s: Some(0.0),
            filter_s: Some(filter_s),
            ..IlcConfig::default()
        };
        Learner::new(&cfg, start, 1.0, [0.0; 2], [600.0; 2])
            .tuned(gain, zero_mean, 1.0)
            .per_bin()
    }

    fn mid(k: usize) -> f64 {
        (k as f64 + 0.5) / 100.0 * TAU
    }

    /// Bin by bin: the first period is learned at its end; from then on, entering bin k
    /// leaves bin k − 1 and updates the bin whose filter window that completes, k − 1 − h:
    /// nothing at or ahead of the observation changes (what the lead reads there is the
    /// previous period's update).
    #[test]
    fn per_bin_updates_only_behind_the_observation() {
        // A 30 ms filter over 10 ms bins: 3 bins, h = 1.
        let mut l = per_bin(Correction::zero(100), 0.03, 0.5, false);
        for period in 0..4 {
            for k in 0..100 {
                let before = *l.correction();
                l.observe(mid(k), [0.02 * (1.0 + mid(k).cos()), -0.02]);
                let changed: Vec<usize> = (0..100)
                    .filter(|&i| l.correction().values(0)[i] != before.values(0)[i])
                    .collect();
                let expect = if period == 0 || (period == 1 && k < 2) {
                    vec![]
                } else {
                    vec![(k + 98) % 100]
                };
                assert_eq!(changed, expect, "period {period}, bin {k}");
            }
            let before = *l.correction();
            l.end_period();
            let changed = (0..100)
                .filter(|&i| l.correction().values(0)[i] != before.values(0)[i])
                .count();
            assert_eq!(changed, if period == 0 { 100 } else { 0 }, "{period}");
        }
    }

    /// Bin by bin, the table a stopped learning keeps ([`Learner::period_correction`]) is
    /// the table at a period's end plus that period's last h + 1 bins as they are updated
    /// early in the next one (their window ends there); the bins the next period updates
    /// after those are not in it.
    #[test]
    fn the_period_table_takes_the_last_bins_of_its_period_as_they_are_updated() {
        // h = 1: bins 98 and 99 are updated on entering bins 0 and 1, bin 0 on entering 2.
        let mut l = per_bin(Correction::zero(100), 0.03, 0.5, false);
        let fb = |k: usize| [0.02 * (1.0 + mid(k).cos()), -0.02];
        for _ in 0..3 {
            for k in 0..100 {
                l.observe(mid(k), fb(k));
            }
            l.end_period();
        }
        let at_end = *l.period_correction();
        assert_eq!(at_end, *l.correction());
        for k in 0..3 {
            l.observe(mid(k), fb(k));
        }
        let (kept, in_use) = (l.period_correction(), l.correction());
        for a in 0..AXES {
            for i in [98, 99] {
                assert_ne!(kept.values(a)[i], at_end.values(a)[i], "axis {a} bin {i}");
                assert_eq!(kept.values(a)[i], in_use.values(a)[i], "axis {a} bin {i}");
            }
            assert_ne!(in_use.values(a)[0], at_end.values(a)[0], "axis {a}");
            assert_eq!(kept.values(a)[0], at_end.values(a)[0], "axis {a}");
            for i in 1..98 {
                assert_eq!(kept.values(a)[i], at_end.values(a)[i], "axis {a} bin {i}");
            }
        }
    }

    /// Without a filter each bin moves `gain · feedback` once a period (the first at its
    /// end); `flush` updates the bins still waiting when the learning ends, after which
    /// every bin has been updated once per period.
    #[test]
    fn per_bin_learns_gain_times_the_feedback_once_a_period() {
        let mut l = per_bin(Correction::zero(100), 0.0, 0.5, false);
        for _ in 0..3 {
            for k in 0..100 {
                l.observe(mid(k), [0.02, -0.04]);
            }
            l.end_period();
        }
        // The last bin waits for the next one to be entered.
        assert!((l.correction().values(0)[99] - 0.02).abs() < 1e-12);
        l.flush();
        for i in 0..100 {
            assert!(
                (l.correction().values(0)[i] - 0.03).abs() < 1e-12,
                "bin {i}"
            );
            assert!(
                (l.correction().values(1)[i] + 0.06).abs() < 1e-12,
                "bin {i}"
            );
        }
    }

    /// With `zero_mean` a constant feedback is not learned at all: in the first period its
    /// mean is taken out at the end, from then on its mean over the last period as it is
    /// observed.
    #[test]
    fn per_bin_keeps_the_mean_out_of_the_table() {
        let mut l = per_bin(Correction::zero(100), 0.03, 1.0, true);
        for _ in 0..3 {
            for k in 0..100 {
                l.observe(mid(k), [0.3, -0.2]);
            }
            l.end_period();
        }
        l.flush();
        assert!(l.correction().peak(0) < 1e-12, "{}", l.correction().peak(0));
        assert!(l.correction().peak(1) < 1e-12, "{}", l.correction().peak(1));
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
