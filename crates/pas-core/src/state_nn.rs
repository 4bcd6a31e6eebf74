//! The state-aware NN variant ([`crate::compensator::NnVariant::State`], `--variant state`):
//! its hysteresis-state inputs ([`StatePlays`]), the local-slope estimate its online learning
//! rule divides by ([`SlopeEstimate`]) and its first fit against an identified hysteresis
//! model's inverse ([`prefit`], off the control thread). The paper's variants (`two`, `one`)
//! do not use anything here.
//!
//! # Why
//! The paper's inputs (reference, turning value) do not determine a Preisach state: two
//! histories with the same last reversal can need different duties. And error-at-the-plant
//! BPG learns at the plant's local slope, which varies ~30× (6–200 µm per unit duty) along
//! the loop: it crawls on the flat parts and is noisy on the steep one.
//!
//! # The inputs
//! One net per axis (as `two`), inputs `{ref_n, d_1, d_2, d_3}` (plus the bias input), where
//! `ref_n` is the normalized reference and `d_k = (ref_n − F_{r_k}[ref_n]) / r_k ∈ [−1, 1]`
//! the normalized offset of the play operator `F_r` of the reference at the radii
//! [`PLAY_RADII_N`] (normalized units). The inverse of a Prandtl–Ishlinskii model is itself
//! `a·ref + Σ w_k F_{r_k}[ref]`, and `F_r = ref − r·d_r`, so the inverse is linear in these
//! inputs; the sigmoids add what a weighted sum of plays cannot (the asymmetric loop). The
//! offsets are fed instead of the play outputs themselves because the outputs are nearly
//! collinear with `ref_n` (BPG on collinear inputs is slow); the offsets are the part of the
//! state the reference alone does not carry. The radii span what a trajectory does: 0.03
//! (≈ 0.5 µm on the default 17.5 µm workspace, just after a reversal, where the inverse is
//! steepest), 0.1 and 0.3 (a circle of r = 7.5 µm travels 0.86 between its reversals).
//! Measured with `examples/train_study.rs --prefit` (seed 1, the first fit alone): radii
//! 0.05/0.15/0.4 left the circle's max error at 1.0/1.2 µm, 0.03/0.1/0.3 at 0.52/0.59 µm.
//! Three plays and the reference
//! fill the nets' [`crate::nn::MAX_INPUTS`] = 4, so the paper's nets' capacity is unchanged.
//! The plays are advanced with the reference every tick (also while the stage servos with PI:
//! [`crate::compensator::Compensator::observe_reference`]), in place, without allocation; they
//! start at rest at the first reference seen.
//!
//! # The online learning rule
//! The plant error `e = ref − act` (µm) is turned into the duty the output lacks,
//! `e / s` with `s` the plant's local slope (µm per unit duty): a Gauss–Newton step through the
//! plant instead of the paper's unit-gain "specialized learning", so the step in duty is the
//! same on the flat and the steep parts. The BPG then runs with `e_n' = e·… / s` expressed
//! like the paper's normalized error: `e_n · span / s` (`span` the workspace, µm; the paper's
//! rule is the special case `s = span`). `s` is estimated online from what the loop does
//! ([`SlopeEstimate`]): the ratio of the position's and the duty's moves along the training
//! ramp, each an exponential average of the signed change in the ramp's direction (so encoder
//! jitter cancels), regularized towards the LFFC line's slope where the duty hardly moves
//! (at reversals), clamped to [[`MIN_SLOPE_UM_PER_DUTY`], [`MAX_SLOPE_UM_PER_DUTY`]].
//! The identified model's slope would be an alternative, but the trainer runs without one too.
//!
//! # The first fit ([`prefit`])
//! When an identified model of both axes is held (`pas-cli calibrate --hysteresis`, the sweep
//! is time on the live loop), training a fresh `state` compensator starts with a supervised
//! fit of the nets to the model's inverse minus the LFFC line along virtual trajectory-shaped
//! references (random centre and amplitude, a few half-cosine swings each, so nested minor
//! loops occur), each sample weighted by the model's local slope there (the fit's error is
//! in duty, but what the stage shows is that error times the slope: see
//! [`PrefitConfig::slope_weight`]); then, with the hidden layer the BPG steps left, the output
//! layer is solved by weighted least squares (the net's output is linear in it) with each
//! sample weighted by the square of that slope ratio, so the solve minimises the position
//! error the model predicts rather than the duty error ([`PrefitConfig::solve_steps`]); then
//! the trainer refines it online on the live loop as above. The steps and the solve are
//! made [`PrefitConfig::restarts`] times from different initial weights and virtual
//! references, and per axis the attempt with the lowest residual is kept: one attempt now and
//! then ends in a poor fit that the online learning does not repair. The fit is computation
//! only: the daemon runs it off the control thread (as it fits the hysteresis model) and loads
//! the result before the training starts. The fit sets the compensator's learning rate to
//! [`PREFIT_ONLINE_LEARNING_RATE`] (saved with the weights): the online steps then refine the
//! fit instead of undoing it. Without a model the training is online only, at the configured
//! rate.
//!
//! # What "training time" includes
//! The sweep of `calibrate --hysteresis` runs on the live loop (6.2 s of loop time on the
//! default simulated stage) and counts as training time; the fit is computation (about 1.5 s per attempt
//! on one core, release build) and not loop time; then the online budget.

// Index loops over axes and plays mirror the subscripts above.
#![allow(clippy::needless_range_loop)]

use crate::compensator::Compensator;
use crate::hysteresis::{AxisModel, HysteresisModel, ModelState};
use crate::lffc::LffcConfig;
use crate::nn::MAX_HIDDEN;
use crate::rng::Rng;
use crate::types::{Axes, Workspace, AXES};
use nalgebra::{SMatrix, SVector};

/// Number of play operators per axis the `state` nets see.
pub const STATE_PLAYS: usize = 3;
/// Radii of the plays, normalized units (see the module docs).
pub const PLAY_RADII_N: [f64; STATE_PLAYS] = [0.03, 0.1, 0.3];
/// The learning rate ε a compensator gets from [`prefit`] for the online refinement that
/// follows: at the default 0.6 the live loop's errors undid the first fit (circle max error
/// 0.52/0.59 µm after the fit, 0.51/0.93 µm after 50 s more at 0.1), at 0.01 they refine it
/// (0.44/0.67 µm; seed 1, `examples/train_study.rs --prefit`).
pub const PREFIT_ONLINE_LEARNING_RATE: f64 = 0.01;
/// Smallest slope the online estimate reports, µm per unit duty.
pub const MIN_SLOPE_UM_PER_DUTY: f64 = 3.0;
/// Largest slope the online estimate reports, µm per unit duty.
pub const MAX_SLOPE_UM_PER_DUTY: f64 = 300.0;
/// Time constant of the slope estimate's averages, s.
pub const SLOPE_TAU_S: f64 = 0.01;
/// Regularization of the slope estimate, duty per second of average duty speed: where the
/// duty moves slower than this the estimate leans to the LFFC line's slope.
pub const SLOPE_PRIOR_DUTY_PER_S: f64 = 0.2;

/// The play operators of one axis's normalized reference.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StatePlays {
    started: bool,
    z: [f64; STATE_PLAYS],
}

impl StatePlays {
    /// Advances the plays with reference `r` (normalized) and returns the offsets
    /// `d_k = (r − F_k) / r_k`; a non-finite reference leaves the state and returns `None`.
    pub fn update(&mut self, r: f64) -> Option<[f64; STATE_PLAYS]> {
        if !r.is_finite() {
            return None;
        }
        if !self.started {
            self.started = true;
            self.z = [r; STATE_PLAYS];
        }
        let mut d = [0.0; STATE_PLAYS];
        for k in 0..STATE_PLAYS {
            self.z[k] = crate::hysteresis::play(self.z[k], r, PLAY_RADII_N[k]);
            d[k] = ((r - self.z[k]) / PLAY_RADII_N[k]).clamp(-1.0, 1.0);
        }
        Some(d)
    }
}

/// Online estimate of one axis's local slope (µm per unit duty); see the module docs.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SlopeEstimate {
    started: bool,
    last_position_um: f64,
    last_duty: f64,
    /// Averages of the signed moves in the ramp's direction, µm/s and duty/s.
    position_rate: f64,
    duty_rate: f64,
}

impl SlopeEstimate {
    /// One tick: `position_um` measured now, `duty` written on the previous tick, `direction`
    /// the sign of the reference's motion (0: not moving, the averages only decay).
    pub fn update(&mut self, position_um: f64, duty: f64, direction: f64, dt_s: f64) {
        if !(position_um.is_finite() && duty.is_finite() && dt_s > 0.0) {
            return;
        }
        if !self.started {
            *self = SlopeEstimate {
                started: true,
                last_position_um: position_um,
                last_duty: duty,
                position_rate: 0.0,
                duty_rate: 0.0,
            };
            return;
        }
        let sign = direction.signum();
        let dp = sign * (position_um - self.last_position_um) / dt_s;
        let du = sign * (duty - self.last_duty) / dt_s;
        let a = (dt_s / SLOPE_TAU_S).min(1.0);
        self.position_rate += a * (dp - self.position_rate);
        self.duty_rate += a * (du - self.duty_rate);
        self.last_position_um = position_um;
        self.last_duty = duty;
    }

    /// The slope, µm per unit duty, leaning to `prior` (the LFFC line's) where the duty
    /// hardly moves.
    pub fn slope(&self, prior_um_per_duty: f64) -> f64 {
        let prior = if prior_um_per_duty.is_finite() && prior_um_per_duty > 0.0 {
            prior_um_per_duty
        } else {
            MIN_SLOPE_UM_PER_DUTY
        };
        let k = SLOPE_PRIOR_DUTY_PER_S;
        let s = (self.position_rate.max(0.0) + prior * k) / (self.duty_rate.max(0.0) + k);
        s.clamp(MIN_SLOPE_UM_PER_DUTY, MAX_SLOPE_UM_PER_DUTY)
    }
}

/// The factor the `state` rule multiplies the normalized plant error by: `span / s`.
pub fn error_scale(span_um: f64, slope_um_per_duty: f64) -> f64 {
    let s = slope_um_per_duty.clamp(MIN_SLOPE_UM_PER_DUTY, MAX_SLOPE_UM_PER_DUTY);
    if span_um.is_finite() && span_um > 0.0 {
        span_um / s
    } else {
        1.0
    }
}

/// Settings of [`prefit`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PrefitConfig {
    /// Supervised BPG steps per axis (one sample of one virtual reference each).
    pub steps: usize,
    /// Learning rate at the start (decays linearly to a tenth of it).
    pub learning_rate: f64,
    /// Samples per half-cosine swing of a virtual reference.
    pub samples_per_swing: usize,
    /// Swings per virtual centre and amplitude.
    pub swings: usize,
    /// Smallest and largest half-amplitude of the virtual references, normalized.
    pub amplitude_n: (f64, f64),
    /// Exponent of the slope weighting: each sample's step is scaled by
    /// `(s / s_line)^p`, `s` the model's local slope along the virtual reference (µm per
    /// duty), `s_line` the LFFC line's, clamped to `slope_weight_range`. 0: every sample alike.
    pub slope_weight_power: f64,
    /// Smallest and largest slope weight.
    pub slope_weight_range: (f64, f64),
    /// Samples of the output layer's least-squares solve after the BPG steps (0: none):
    /// the BPG steps end noisy (their last tenth's RMS stays at ~0.016 duty however many
    /// steps), and a duty error shows in position times the local slope; the solve finds
    /// the output weights that minimise the slope-weighted squared error over these
    /// samples exactly (normal equations of the hidden nodes in use, Cholesky, no heap).
    pub solve_steps: usize,
    /// Exponent of the solve's weight `(s / s_line)^q`, clamped to `solve_weight_range`.
    pub solve_weight_power: f64,
    /// Smallest and largest weight of the solve.
    pub solve_weight_range: (f64, f64),
    /// Attempts of the whole fit (the steps and the solve), each from its own initial
    /// weights and virtual references; per axis the net with the lowest residual
    /// ([`PrefitReport::rms_duty`]: the fit's own figure, not the stage's) is kept. 1: the
    /// compensator's own weights only.
    pub restarts: usize,
}

impl Default for PrefitConfig {
    /// 600 000 steps per axis per attempt (about 1.5 s on one core in a release build), ε 6 decaying
    /// to 0.6, 250 samples per swing, 4 swings per centre and amplitude, half-amplitudes
    /// 0.05–0.45 of the workspace. Measured with `examples/train_study.rs --prefit` (circle
    /// r = 7.5 µm at 2 Hz, the earlier radii 0.05/0.15/0.4): 150 000 steps left −71 %, ε 0.5
    /// −72 %, ε 2 −77 %; 32 hidden nodes and 1 200 000 steps were no better.
    ///
    /// Slope weighting `p = 1`, clamped to 0.25–4: a duty error costs position in proportion
    /// to the local slope, which on this stage is ~30× larger on the steep ridge of the
    /// ascending branches than on the flat part, so an unweighted fit spends its capacity
    /// where a duty error hardly shows. Measured with `examples/train_study.rs --prefit
    /// --budgets 50 --set nn.variant="state"` (circle r = 7.5 µm at 2 Hz, max error x / y, µm),
    /// seeds 1 / 2 / 3: `p = 0` 0.42 / 0.73, 0.56 / 1.02, 0.70 / 0.86; `p = 1` 0.49 / 0.63,
    /// 0.48 / 0.98, 0.54 / 0.77; `p = 2` (seeds 2 / 3) 0.52 / 1.09, 0.47 / 0.65. The worse axis
    /// improves on every seed with `p = 1`; y of seed 2 stays near 1 µm (its worst point is on
    /// the ridge, where 0.007 duty is 1.3 µm).
    ///
    /// The output layer's solve: 200 000 samples (about 0.3 s), weight `(s / s_line)²`
    /// clamped to 0.01–100 (the position error squared; no step size to keep stable, so
    /// unlike the BPG weight it needs no tight clamp). Why: seed 2's y misses because the
    /// first fit misses the model there: its feedforward run open loop through the fitted
    /// model along the circle leaves 1.66 µm at 10.9 µm rising (0.022 duty low; RMS duty
    /// error 0.012 along the circle), while `pi-pim` (the model's own inverse) tracks within
    /// 0.58 / 0.60 µm and the 50 s online afterwards change the circle by < 0.01 µm
    /// (`train_study --diag --pim`); 4× the BPG steps or wider plays (0.03/0.1/0.45,
    /// 0.03/0.15/0.45, 0.05/0.2/0.45) did not lower it, the solve did (1.66 → 0.62 µm through
    /// the model, RMS 0.012 → 0.010 duty). Measured with `examples/train_study.rs --prefit
    /// --budgets 50 --set nn.variant="state"` (the sweep's 6.2 s + 50 s online), max x / y µm,
    /// seeds 1–5: without the solve 0.49 / 0.63, 0.48 / 0.98, 0.54 / 0.77, 0.72 / 1.10,
    /// 0.77 / 0.66; with it 0.56 / 0.65, 0.63 / 0.78, 0.82 / 0.65, 0.56 / 0.54, 0.65 / 0.56
    /// (worst axis over the seeds 1.10 → 0.82 µm; `p = 1` in the solve: 0.86; 600 000
    /// samples: no better).
    ///
    /// Three attempts ([`PrefitConfig::restarts`]), the same measurement over seeds 1–20
    /// (table in `examples/train_study.rs`): one attempt left 17 of 20 seeds within 0.82 µm,
    /// worst 1.054 µm (seed 7: its x fit's residual was 0.0129 duty against ~0.010 on the
    /// other seeds, and along the circle through the model its RMS duty error was 0.0198 and
    /// its position error up to 1.30 µm); three left 20 of 20,
    /// worst 0.760 µm. The fit takes three times as long (about 4.5 s on one core).
    /// What it costs: the comparison's procedure (`examples/plant_study.rs state --plant 0`,
    /// 300 s online, circle and sines of 5 µm; `PREFIT_RESTARTS=1` against the default),
    /// seeds 1–5, worse axis max, µm: circle 0.62, 0.62, 1.18, 0.97, 0.50 → 0.53, 0.58, 0.68,
    /// 0.95, 0.62 (the worst seed much better), but the 20 Hz sine 0.85, 1.14, 1.08, 0.90, 0.83
    /// → 1.08, 1.08, 1.44, 0.95, 1.32: the residual weights the ridge (the squared slope ratio)
    /// and says nothing of the driver's lag a fast reference meets, so the kept fit is the
    /// better one at 2 Hz and not always at 20 Hz. `pi-pim` is ahead of the state NN at 20 Hz
    /// either way (0.77 µm).
    /// Tried and not kept: a Levenberg–Marquardt refinement of every weight after the solve
    /// (the same slope-weighted error, 30 000 samples per axis): it fit the model 2–4× closer
    /// along the circle (max 0.27–0.92 µm through the model against 0.9–1.44 µm) but left the
    /// stage no better: 17 of 20 seeds within 0.82 µm after 20 iterations, 15 of 20 after 40.
    /// Past the first fit's residual, what the circle shows is the model's mismatch to the
    /// plant (the sweep's fit residual is 0.18 µm RMS, 1.0 µm max), which `pi-pim` carries too
    /// (0.57–0.64 µm on these seeds).
    fn default() -> Self {
        PrefitConfig {
            steps: 600_000,
            learning_rate: 6.0,
            samples_per_swing: 250,
            swings: 4,
            amplitude_n: (0.05, 0.45),
            slope_weight_power: 1.0,
            slope_weight_range: (0.25, 4.0),
            solve_steps: 200_000,
            solve_weight_power: 2.0,
            solve_weight_range: (0.01, 100.0),
            restarts: 3,
        }
    }
}

impl PrefitConfig {
    /// The weight of a BPG step at the model's local slope `slope_um_per_duty`: `slope_ratio_weight`
    /// with [`PrefitConfig::slope_weight_power`] and [`PrefitConfig::slope_weight_range`].
    pub fn slope_weight(&self, slope_um_per_duty: f64, line: &LffcConfig) -> f64 {
        slope_ratio_weight(
            slope_um_per_duty,
            line,
            self.slope_weight_power,
            self.slope_weight_range,
        )
    }

    /// The weight of a sample in the output layer's solve at slope `slope_um_per_duty`:
    /// `slope_ratio_weight` with [`PrefitConfig::solve_weight_power`] and
    /// [`PrefitConfig::solve_weight_range`].
    pub fn solve_weight(&self, slope_um_per_duty: f64, line: &LffcConfig) -> f64 {
        slope_ratio_weight(
            slope_um_per_duty,
            line,
            self.solve_weight_power,
            self.solve_weight_range,
        )
    }
}

/// `(slope / s_line)^power` clamped to `range`, `s_line` the LFFC line's slope in µm per
/// duty; 1 for power 0 or before a slope is known (`slope_um_per_duty` 0 or not a number).
fn slope_ratio_weight(
    slope_um_per_duty: f64,
    line: &LffcConfig,
    power: f64,
    range: (f64, f64),
) -> f64 {
    let line_slope = 1.0 / line.slope_duty_per_um().abs().max(1e-9);
    if power == 0.0 || slope_um_per_duty.is_nan() || slope_um_per_duty <= 0.0 {
        return 1.0;
    }
    (slope_um_per_duty / line_slope)
        .powf(power)
        .clamp(range.0, range.1)
}

/// What [`prefit`] reached: the fit's RMS error per axis, duty.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PrefitReport {
    /// RMS error of the nets against the model's inverse minus the LFFC, duty, per axis.
    /// With the output layer's solve ([`PrefitConfig::solve_steps`] > 0) it is the solve's
    /// residual: `√(Σ w·(target − y)² / Σ w)` over the solve's unsaturated samples, each
    /// weighted by [`PrefitConfig::solve_weight`] (the squared slope ratio, so the steep part
    /// counts most). Without the solve, or on an axis the solve left alone (no unsaturated
    /// sample, or a system it could not solve), it is the unweighted RMS of the BPG steps
    /// over their last tenth. With several attempts ([`PrefitConfig::restarts`]) it is the
    /// kept attempt's figure, per axis.
    pub rms_duty: Axes<f64>,
    /// Steps made per axis, over all attempts.
    pub steps: usize,
}

/// Virtual references the fit interleaves: consecutive samples of one slow reference are
/// nearly the same, and BPG on them forgets the rest of the loop; a step from each in turn
/// decorrelates them.
const PREFIT_STREAMS: usize = 16;

/// One virtual reference of one axis and the model's state along it.
#[derive(Debug, Clone, Copy, Default)]
struct Stream {
    centre: f64,
    amplitude: f64,
    swings_left: usize,
    from: f64,
    to: f64,
    k: usize,
    plays: StatePlays,
    model: ModelState,
    /// The previous sample (reference µm, duty), for the local slope.
    last: Option<(f64, f64)>,
    /// The last local slope measured along this stream, µm per duty.
    slope: f64,
}

/// One sample of a virtual reference: the net's inputs, its target and weight.
#[derive(Debug, Clone, Copy)]
struct FitSample {
    r_n: f64,
    d: [f64; STATE_PLAYS],
    /// The model's inverse minus the LFFC line, duty.
    target: f64,
    /// The slope weight of the BPG step.
    weight: f64,
    /// The model's local slope there, µm per duty (0: not known yet).
    slope: f64,
    /// The inverse is at an end of the duty range: not a sample of the inverse.
    saturated: bool,
}

impl Stream {
    /// Advances the stream by one sample: the reference, its plays, the model's inverse and
    /// its local slope. `None` for a non-finite reference.
    fn sample(
        &mut self,
        rng: &mut Rng,
        cfg: &PrefitConfig,
        m: &AxisModel,
        lffc: &LffcConfig,
        workspace: &Workspace,
        axis: usize,
    ) -> Option<FitSample> {
        let r_n = self.next(rng, cfg);
        let d = self.plays.update(r_n)?;
        let r_um = workspace.denormalize(axis, r_n);
        let line = lffc.output(r_um);
        if !self.model.started() {
            self.model = m.state_at(line.clamp(0.0, 1.0));
        }
        let prev = self.model.last_input().unwrap_or(0.5);
        let u = m.inverse(&self.model, r_um, prev);
        m.observe(&mut self.model, u);
        if let Some((r0, u0)) = self.last {
            if (u - u0).abs() > 1e-7 {
                self.slope = ((r_um - r0) / (u - u0)).abs();
            }
        }
        self.last = Some((r_um, u));
        Some(FitSample {
            r_n,
            d,
            target: u - line,
            weight: cfg.slope_weight(self.slope, lffc),
            slope: self.slope,
            saturated: u <= 0.0 || u >= 1.0,
        })
    }

    /// The next sample of the reference, normalized.
    fn next(&mut self, rng: &mut Rng, cfg: &PrefitConfig) -> f64 {
        let n = cfg.samples_per_swing.max(2);
        if self.k >= n || self.amplitude == 0.0 {
            self.k = 0;
            self.from = if self.amplitude == 0.0 {
                rng.uniform()
            } else {
                self.to
            };
            if self.swings_left == 0 {
                let (lo, hi) = cfg.amplitude_n;
                self.amplitude = rng.uniform_in(lo, hi);
                self.centre = rng.uniform_in(self.amplitude, 1.0 - self.amplitude);
                self.swings_left = cfg.swings.max(1);
                let up = rng.uniform() < 0.5;
                self.to = self.centre + if up { self.amplitude } else { -self.amplitude };
            } else {
                self.to = 2.0 * self.centre - self.from;
                self.swings_left -= 1;
            }
        }
        let s = self.k as f64 / n as f64;
        self.k += 1;
        let c = 0.5 * (1.0 - (core::f64::consts::PI * s).cos());
        self.from + c * (self.to - self.from)
    }
}

/// Fits the nets of `comp` (a `state` compensator) to `model`'s inverse minus `lffc` along
/// virtual references over `workspace` (see the module docs). `comp`'s runtime state (its
/// own plays, last inputs) is not touched; its weights, trained flag and update counts are.
/// Returns `None` (nothing changed) if `comp` is not a `state` compensator or the model
/// lacks an axis. Allocation-free, but seconds of computation: run it off the control thread.
pub fn prefit(
    comp: &mut Compensator,
    model: &HysteresisModel,
    lffc: &Axes<LffcConfig>,
    workspace: &Workspace,
    cfg: &PrefitConfig,
    seed: u64,
) -> Option<PrefitReport> {
    if comp.config().variant != crate::compensator::NnVariant::State || !model.complete() {
        return None;
    }
    let models = [model.axes[0]?, model.axes[1]?];
    // The first attempt fits `comp`'s own weights; each further one a net drawn afresh.
    let mut best = comp.clone();
    let mut report = fit_once(&mut best, &models, lffc, workspace, cfg, seed);
    for k in 1..cfg.restarts.max(1) {
        let attempt_seed = seed.wrapping_add((k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let mut attempt = Compensator::new(comp.config(), attempt_seed);
        let r = fit_once(&mut attempt, &models, lffc, workspace, cfg, attempt_seed);
        for axis in 0..AXES {
            if r.rms_duty[axis] < report.rms_duty[axis] {
                if let Some(net) = attempt.state_net(axis) {
                    if best.set_state_net(axis, net.clone()) {
                        report.rms_duty[axis] = r.rms_duty[axis];
                        best.take_fit_count(axis, &attempt);
                    }
                }
            }
        }
        report.steps += r.steps;
    }
    for axis in 0..AXES {
        if let Some(net) = best.state_net(axis) {
            if comp.set_state_net(axis, net.clone()) {
                comp.take_fit_count(axis, &best);
            }
        }
    }
    comp.set_learning_rate(PREFIT_ONLINE_LEARNING_RATE);
    Some(report)
}

/// One attempt of [`prefit`]: the BPG steps and the output layer's solve on `comp`'s nets,
/// with the virtual references drawn from `seed`.
fn fit_once(
    comp: &mut Compensator,
    models: &[AxisModel; AXES],
    lffc: &Axes<LffcConfig>,
    workspace: &Workspace,
    cfg: &PrefitConfig,
    seed: u64,
) -> PrefitReport {
    let mut rng = Rng::new(seed);
    let mut streams = [[Stream::default(); PREFIT_STREAMS]; AXES];
    let tail_start = cfg.steps - cfg.steps / 10;
    let mut tail = ([0.0; AXES], 0usize);
    let warmup = 4 * PREFIT_STREAMS * cfg.samples_per_swing;
    for step in 0..cfg.steps {
        let lr = cfg.learning_rate * (1.0 - 0.9 * step as f64 / cfg.steps as f64);
        let j = step % PREFIT_STREAMS;
        for axis in 0..AXES {
            let st = &mut streams[axis][j];
            let Some(smp) = st.sample(&mut rng, cfg, &models[axis], &lffc[axis], workspace, axis)
            else {
                continue;
            };
            // The first swings of a stream start from a state at rest, and a reference the
            // model cannot reach saturates the duty: neither is a sample of the inverse.
            if step < warmup || smp.saturated {
                continue;
            }
            if let Some(y) = comp.state_fit_step(axis, smp.r_n, &smp.d, smp.target, lr * smp.weight)
            {
                if step >= tail_start {
                    tail.0[axis] += (smp.target - y).powi(2);
                }
            }
        }
        if step >= tail_start {
            tail.1 += 1;
        }
    }
    let mut rms_duty = tail.0.map(|s| (s / tail.1.max(1) as f64).sqrt());
    if cfg.solve_steps > 0 {
        rms_duty = solve_output_layer(
            comp,
            &mut streams,
            &mut rng,
            cfg,
            models,
            lffc,
            workspace,
            rms_duty,
        );
    }
    PrefitReport {
        rms_duty,
        steps: cfg.steps,
    }
}

/// The output layer's weighted least squares (see [`PrefitConfig::solve_steps`]): with the
/// hidden layer the BPG steps left, the net's output is linear in its output weights, so the
/// weights that minimise `Σ w·(target − y)²` over samples of the virtual references are the
/// solution of the normal equations. Returns the weighted RMS duty error over the samples
/// with the solved weights, per axis; an axis with no unsaturated sample or whose system
/// cannot be solved keeps its weights and `fallback`'s figure (the BPG steps' RMS).
#[allow(clippy::too_many_arguments)]
fn solve_output_layer(
    comp: &mut Compensator,
    streams: &mut [[Stream; PREFIT_STREAMS]; AXES],
    rng: &mut Rng,
    cfg: &PrefitConfig,
    models: &[AxisModel; AXES],
    lffc: &Axes<LffcConfig>,
    workspace: &Workspace,
    fallback: Axes<f64>,
) -> Axes<f64> {
    let hidden = comp.config().net_shape().hidden;
    let mut ata = [SMatrix::<f64, MAX_HIDDEN, MAX_HIDDEN>::zeros(); AXES];
    let mut atb = [SVector::<f64, MAX_HIDDEN>::zeros(); AXES];
    // Σ w·t² and Σ w, for the residual.
    let mut sums = [(0.0, 0.0); AXES];
    for step in 0..cfg.solve_steps {
        let j = step % PREFIT_STREAMS;
        for axis in 0..AXES {
            let st = &mut streams[axis][j];
            let Some(smp) = st.sample(rng, cfg, &models[axis], &lffc[axis], workspace, axis) else {
                continue;
            };
            if smp.saturated {
                continue;
            }
            if let Some(a) = comp.state_activations(axis, smp.r_n, &smp.d) {
                let w = cfg.solve_weight(smp.slope, &lffc[axis]);
                let h = a.hidden;
                ata[axis].ger(w, &h, &h, 1.0);
                atb[axis].axpy(w * smp.target, &h, 1.0);
                sums[axis].0 += w * smp.target * smp.target;
                sums[axis].1 += w;
            }
        }
    }
    let mut rms = fallback;
    for axis in 0..AXES {
        // No sample: the ridge alone would zero the axis's output weights.
        if sums[axis].1 <= 0.0 {
            continue;
        }
        // A small ridge keeps unused or collinear nodes' weights bounded.
        let scale = ata[axis].trace() / hidden.max(1) as f64;
        for k in 0..MAX_HIDDEN {
            ata[axis][(k, k)] += if k < hidden {
                1e-9 * scale.max(1e-12)
            } else {
                1.0
            };
        }
        let Some(chol) = ata[axis].cholesky() else {
            continue;
        };
        let x = chol.solve(&atb[axis]);
        if x.iter().all(|v| v.is_finite()) && comp.set_state_output_weights(axis, &x) {
            // Weighted residual Σw(t − y)² = Σw t² − 2xᵀb + xᵀAx = Σw t² − xᵀb at the solution.
            let sse = (sums[axis].0 - x.dot(&atb[axis])).max(0.0);
            rms[axis] = (sse / sums[axis].1.max(1e-12)).sqrt();
        }
    }
    rms
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::compensator::{NnConfig, NnVariant};

    #[test]
    fn play_offsets_carry_the_history_the_reference_does_not() {
        // Two histories end at the same reference 0.5: one rising from 0.2, one falling from
        // 0.8. The turning-value-free offsets differ in sign on every play.
        let mut up = StatePlays::default();
        let mut down = StatePlays::default();
        let mut du = None;
        let mut dd = None;
        for k in 0..=30 {
            du = up.update(0.2 + 0.01 * k as f64);
            dd = down.update(0.8 - 0.01 * k as f64);
        }
        let (du, dd) = (du.unwrap(), dd.unwrap());
        // Rising 0.3, past the radius of the two smaller plays: d = +1; the largest play
        // (radius 0.3) has just moved: d = 1. Falling: the mirror image.
        let expect = [1.0, 1.0, 1.0];
        for k in 0..STATE_PLAYS {
            assert!((du[k] - expect[k]).abs() < 1e-9, "{du:?}");
            assert!((dd[k] + expect[k]).abs() < 1e-9, "{dd:?}");
        }
        // Going back down 0.1: the smallest play (radius 0.03) follows, the middle one
        // (radius 0.1, at 0.4 after the rise) has not moved: (0.4 − 0.4)/0.1 = 0; the largest
        // (at 0.2) neither: (0.4 − 0.2)/0.3.
        let mut d = [0.0; STATE_PLAYS];
        for k in 1..=10 {
            d = up.update(0.5 - 0.01 * k as f64).unwrap();
        }
        assert!((d[0] + 1.0).abs() < 1e-9, "{d:?}");
        assert!(d[1].abs() < 1e-9, "{d:?}");
        assert!((d[2] - 0.2 / 0.3).abs() < 1e-9, "{d:?}");
        assert!(up.update(f64::NAN).is_none());
        // Nothing moved by the NaN.
        assert!((up.update(0.4).unwrap()[2] - d[2]).abs() < 1e-9);
    }

    /// The same reference on a rising and a falling branch needs different duties; the
    /// `state` nets tell them apart through the plays (with the plays zeroed they cannot:
    /// both branches would get the mean).
    #[test]
    fn state_nets_learn_a_branch_dependent_correction_and_keep_the_paper_variants() {
        let cfg = state_nn();
        let mut c = Compensator::new(&cfg, 3);
        assert_eq!(c.nets().len(), 2);
        assert_eq!(c.nets()[0].shape().inputs, 1 + STATE_PLAYS);
        // A triangle 0.2 ↔ 0.8 on X: the target is +0.05 duty rising, −0.05 falling.
        let target = |rising: bool| if rising { 0.05 } else { -0.05 };
        let mut r = 0.2;
        let mut rising = true;
        for _ in 0..60_000 {
            r += if rising { 0.004 } else { -0.004 };
            if r >= 0.8 {
                rising = false;
            } else if r <= 0.2 {
                rising = true;
            }
            let y = c.output([r, 0.5], [0.0; AXES]);
            let e = [target(rising) - y[0], 0.0];
            let inputs = c.last_inputs();
            c.learn_inputs(&inputs, e, [true, false], 1.0);
        }
        let mut at_half = [0.0; 2];
        for _ in 0..2 {
            for k in 0..300 {
                let r = 0.5 + 0.3 * (k as f64 * core::f64::consts::PI / 150.0).sin();
                let y = c.output([r, 0.5], [0.0; AXES])[0];
                // Through 0.5 rising (k = 0) and falling (k = 150).
                if k == 0 {
                    at_half[0] = y;
                } else if k == 150 {
                    at_half[1] = y;
                }
            }
        }
        assert!(at_half[0] > 0.03 && at_half[1] < -0.03, "{at_half:?}");
        assert_eq!(c.stats().updates, [60_000, 0]);
        // The paper's variants are as they were: two 2-input nets, one 4-input net.
        assert_eq!(NnConfig::default().net_shape().inputs, 2);
        let one = NnConfig {
            variant: NnVariant::One,
            ..NnConfig::default()
        };
        assert_eq!((one.net_shape().inputs, one.net_count()), (4, 1));
    }

    /// Max |model position − reference| of the fitted feedforward (LFFC line + nets) over a
    /// triangle 0.1 ↔ 0.9 of the normalized workspace, run twice, on axis x.
    fn feedforward_position_error(
        comp: &mut Compensator,
        m: &crate::hysteresis::AxisModel,
        line: &LffcConfig,
        ws: &Workspace,
    ) -> f64 {
        let mut state = m.state_at(line.output(ws.denormalize(0, 0.1)).clamp(0.0, 1.0));
        let mut worst = 0.0f64;
        for k in 0..4 * 400 {
            let phase = (k % 800) as f64 / 400.0;
            let r_n = 0.1 + 0.8 * if phase < 1.0 { phase } else { 2.0 - phase };
            let r_um = ws.denormalize(0, r_n);
            let nn = comp.output([r_n, 0.5], [0.0; AXES])[0];
            let u = (line.output(r_um) + nn).clamp(0.0, 1.0);
            let y = m.step_forward(&mut state, u);
            if k >= 800 {
                worst = worst.max((y - r_um).abs());
            }
        }
        worst
    }

    /// The state layout's NN settings, the rest default.
    fn state_nn() -> NnConfig {
        NnConfig {
            variant: NnVariant::State,
            ..NnConfig::default()
        }
    }

    /// A hysteresis model of `m` on both axes.
    fn on_both_axes(m: crate::hysteresis::AxisModel) -> HysteresisModel {
        HysteresisModel {
            axes: [Some(m), Some(m)],
            ..HysteresisModel::default()
        }
    }

    /// The steep test model of [`slope_weighting_fits_the_steep_part_closer_in_position`]
    /// and an LFFC line through its ends.
    fn steep_model() -> (crate::hysteresis::AxisModel, LffcConfig, Workspace) {
        use crate::hysteresis::{cell_count, AxisModel};
        let mut w = vec![0.5; cell_count(8)];
        w[4] = 120.0;
        let m = AxisModel::new(0.1, 0.1, 8, -1.0, 10.0, &w).unwrap();
        let ws = Workspace::default();
        let line = LffcConfig {
            b_min_um: ws.min_um[0],
            dv_min: m.inverse(&m.state_at(0.2), ws.min_um[0], 0.2),
            b_max_um: ws.max_um[0],
            dv_max: m.inverse(&m.state_at(0.7), ws.max_um[0], 0.7),
        };
        (m, line, ws)
    }

    #[test]
    fn an_axis_with_no_unsaturated_sample_keeps_its_weights_through_the_solve() {
        use crate::hysteresis::{cell_count, AxisModel};
        let (m, line, ws) = steep_model();
        // y's model starts at 100 µm, above the workspace: every inverse is at duty 0.
        let far = AxisModel::new(0.1, 0.1, 8, 100.0, 10.0, &vec![0.5; cell_count(8)]).unwrap();
        let model = HysteresisModel {
            axes: [Some(m), Some(far)],
            ..HysteresisModel::default()
        };
        let nn = state_nn();
        let cfg = PrefitConfig {
            steps: 20_000,
            solve_steps: 20_000,
            ..PrefitConfig::default()
        };
        let mut comp = Compensator::new(&nn, 3);
        let hidden = comp.config().net_shape().hidden;
        // Weights from an earlier fit (a fresh net's output weights are 0).
        let earlier = nalgebra::SVector::<f64, MAX_HIDDEN>::from_fn(|j, _| 0.01 * (j as f64 + 1.0));
        assert!(comp.set_state_output_weights(1, &earlier));
        let weights = |c: &Compensator, axis: usize| -> Vec<f64> {
            (0..hidden)
                .map(|j| c.nets()[axis].output_weight(j, 0))
                .collect()
        };
        let before = [weights(&comp, 0), weights(&comp, 1)];
        let report = prefit(&mut comp, &model, &[line; AXES], &ws, &cfg, 1).unwrap();
        assert_ne!(weights(&comp, 0), before[0], "x is fitted");
        assert_eq!(weights(&comp, 1), before[1], "y has nothing to fit");
        // y reports the BPG steps' figure (no sample: 0), a number the wire can carry.
        assert!(report.rms_duty.iter().all(|r| r.is_finite()), "{report:?}");
    }

    #[test]
    fn the_output_solve_fits_the_steep_part_closer_than_the_steps_alone() {
        let (m, line, ws) = steep_model();
        let model = on_both_axes(m);
        let nn = state_nn();
        let mut errors = [0.0; 2];
        let mut rms = [[0.0; AXES]; 2];
        for (i, solve_steps) in [0, 50_000].into_iter().enumerate() {
            // One attempt: the solve's effect, not the choice among attempts.
            let cfg = PrefitConfig {
                steps: 60_000,
                solve_steps,
                restarts: 1,
                ..PrefitConfig::default()
            };
            let mut comp = Compensator::new(&nn, 3);
            rms[i] = prefit(&mut comp, &model, &[line; AXES], &ws, &cfg, 1)
                .unwrap()
                .rms_duty;
            errors[i] = feedforward_position_error(&mut comp, &m, &line, &ws);
        }
        assert!(
            errors[1] < 0.7 * errors[0],
            "steps alone, with the solve: {errors:?} µm"
        );
        // The report is then the solve's weighted residual.
        assert!(rms[1].iter().all(|r| r.is_finite()), "{rms:?}");
        // The weight: the squared slope ratio, clamped; 1 before a slope is known.
        let cfg = PrefitConfig::default();
        let s_line = 1.0 / line.slope_duty_per_um();
        assert!((cfg.solve_weight(3.0 * s_line, &line) - 9.0).abs() < 1e-9);
        assert_eq!(cfg.solve_weight(0.0, &line), 1.0);
        assert_eq!(cfg.solve_weight(1e3 * s_line, &line), 100.0);
        assert_eq!(cfg.solve_weight(1e-3 * s_line, &line), 0.01);
    }

    #[test]
    fn restarts_keep_per_axis_the_attempt_with_the_lowest_residual() {
        let (m, line, ws) = steep_model();
        let model = on_both_axes(m);
        let nn = state_nn();
        let cfg = PrefitConfig {
            steps: 20_000,
            solve_steps: 20_000,
            restarts: 4,
            ..PrefitConfig::default()
        };
        let seed = 5;
        let mut comp = Compensator::new(&nn, 3);
        let report = prefit(&mut comp, &model, &[line; AXES], &ws, &cfg, seed).unwrap();
        assert_eq!(report.steps, 4 * cfg.steps);
        // The attempts, made again one by one: the first on the compensator's own weights,
        // the others on nets drawn afresh.
        let models = [m, m];
        let mut attempts = Vec::new();
        for k in 0..cfg.restarts {
            let s = seed.wrapping_add((k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
            let mut c = if k == 0 {
                Compensator::new(&nn, 3)
            } else {
                Compensator::new(&nn, s)
            };
            let r = fit_once(&mut c, &models, &[line; AXES], &ws, &cfg, s);
            attempts.push((r.rms_duty, c));
        }
        for axis in 0..AXES {
            let (k, best) = attempts
                .iter()
                .enumerate()
                .min_by(|a, b| a.1 .0[axis].total_cmp(&b.1 .0[axis]))
                .unwrap();
            assert_eq!(report.rms_duty[axis], best.0[axis], "axis {axis}");
            assert_eq!(
                comp.nets()[axis],
                best.1.nets()[axis],
                "axis {axis}: attempt {k}"
            );
        }
        // The attempts differ, so the choice is a real one.
        assert!(
            attempts[0].0 != attempts[1].0,
            "{:?}",
            attempts.iter().map(|a| a.0).collect::<Vec<_>>()
        );
        assert!(comp.is_trained());
        // One attempt is the compensator's own fit.
        let mut one = Compensator::new(&nn, 3);
        let r1 = prefit(
            &mut one,
            &model,
            &[line; AXES],
            &ws,
            &PrefitConfig { restarts: 1, ..cfg },
            seed,
        )
        .unwrap();
        assert_eq!(r1.rms_duty, attempts[0].0);
        assert_eq!(one.nets(), attempts[0].1.nets());
    }

    #[test]
    fn slope_weighting_fits_the_steep_part_closer_in_position() {
        use crate::hysteresis::{cell_count, AxisModel};
        // A flat loop (≈ 15 µm per unit duty) with a steep reversible part of 12 µm over
        // 0.1 duty (≈ 135 µm per unit duty) at duty 0.5–0.6: the shape of this stage's ridge.
        let mut w = vec![0.5; cell_count(8)];
        w[4] = 120.0;
        let m = AxisModel::new(0.1, 0.1, 8, -1.0, 10.0, &w).unwrap();
        let model = on_both_axes(m);
        let ws = Workspace::default();
        let line = LffcConfig {
            b_min_um: ws.min_um[0],
            dv_min: m.inverse(&m.state_at(0.2), ws.min_um[0], 0.2),
            b_max_um: ws.max_um[0],
            dv_max: m.inverse(&m.state_at(0.7), ws.max_um[0], 0.7),
        };
        let nn = state_nn();
        let mut errors = [0.0; 2];
        for (i, power) in [0.0, 1.0].into_iter().enumerate() {
            let cfg = PrefitConfig {
                steps: 60_000,
                slope_weight_power: power,
                solve_steps: 0,
                restarts: 1,
                ..PrefitConfig::default()
            };
            let mut comp = Compensator::new(&nn, 3);
            prefit(&mut comp, &model, &[line; AXES], &ws, &cfg, 1).unwrap();
            errors[i] = feedforward_position_error(&mut comp, &m, &line, &ws);
        }
        assert!(
            errors[1] < 0.8 * errors[0],
            "unweighted, weighted: {errors:?}"
        );
        // The weight itself: 1 unweighted or before a slope is known, the ratio to the
        // line's slope, clamped.
        let cfg = PrefitConfig::default();
        let s_line = 1.0 / line.slope_duty_per_um();
        assert_eq!(
            PrefitConfig {
                slope_weight_power: 0.0,
                ..cfg
            }
            .slope_weight(3.0 * s_line, &line),
            1.0
        );
        assert_eq!(cfg.slope_weight(0.0, &line), 1.0);
        assert!((cfg.slope_weight(2.0 * s_line, &line) - 2.0).abs() < 1e-9);
        assert_eq!(cfg.slope_weight(100.0 * s_line, &line), 4.0);
        assert_eq!(cfg.slope_weight(0.01 * s_line, &line), 0.25);
    }

    #[test]
    fn slope_follows_the_ratio_of_moves_and_leans_to_the_prior_at_rest() {
        let mut s = SlopeEstimate::default();
        let dt = 1e-4;
        // 100 µm per unit duty: duty 0.5 duty/s, position 50 µm/s, for 50 ms.
        for k in 0..500 {
            let t = k as f64 * dt;
            s.update(50.0 * t, 0.5 * t, 1.0, dt);
        }
        let est = s.slope(20.0);
        // The prior pulls by k / (0.5 + k) of the way to 20: (50 + 20·0.2)/(0.5 + 0.2).
        assert!((est - (50.0 + 4.0) / 0.7).abs() < 1.0, "{est}");
        // At rest (and moving against the ramp's direction): the prior.
        let mut j = SlopeEstimate::default();
        for k in 0..2000 {
            j.update(9.0 - 1e-3 * k as f64, 0.3, 1.0, dt);
        }
        assert!((j.slope(20.0) - 20.0).abs() < 1e-9, "{}", j.slope(20.0));
        assert_eq!(error_scale(17.5, 35.0), 0.5);
        assert_eq!(error_scale(17.5, 1e9), 17.5 / MAX_SLOPE_UM_PER_DUTY);
    }
}
