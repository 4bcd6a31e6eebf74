//! The training's configuration ([`TrainConfig`], [`PairDistribution`]) and what the
//! [`super::Trainer`] reports: phases, progress, steps and stop reasons.

use crate::types::Axes;
use serde::{Deserialize, Serialize};

/// Largest fixed training set ([`TrainConfig::set_size`]).
pub const MAX_SET_SIZE: usize = 256;
/// Number of measurements per SSE value, eqs (18)–(19).
pub const PAPER_SSE_WINDOW: u32 = 500;
/// Repetitions of the BPG on one training pair, section 3.
pub const PAPER_REPETITIONS: u32 = 100;
/// Weight of the newest SSE report in the moving average the plateau test uses.
pub const PLATEAU_EMA_WEIGHT: f64 = 0.1;

/// What the stage does with an axis this tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrainPhase {
    /// Servo the axis to `reference_um` with PI (mode `pi`).
    Approach,
    /// Apply LFFC + NN open loop for `reference_um` (mode `lffc-nn`, Fig. 6).
    Step,
}

/// Why training ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrainStopReason {
    /// [`super::Trainer::request_stop`] was called.
    Requested,
    /// The time budget is spent.
    Budget,
    /// The SSE stopped improving.
    Plateau,
}

impl TrainStopReason {
    /// The wire name.
    pub const fn as_str(self) -> &'static str {
        match self {
            TrainStopReason::Requested => "requested",
            TrainStopReason::Budget => "budget",
            TrainStopReason::Plateau => "plateau",
        }
    }
}

/// One SSE report (eqs 18–19).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct TrainProgress {
    /// Sum of squared normalized errors over the last window, per axis (0 for axes not
    /// trained).
    pub sse: Axes<f64>,
    /// Measurements (BPG updates) since training started.
    pub measurements: u64,
    /// Tick time since training started, s.
    pub elapsed_s: f64,
}

/// What the trainer asks of the stage this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrainStep {
    /// Reference per axis, µm (always inside the workspace).
    pub reference_um: Axes<f64>,
    /// Phase per axis.
    pub phase: Axes<TrainPhase>,
    /// An SSE report, every [`TrainConfig::sse_window`] measurements.
    pub progress: Option<TrainProgress>,
    /// Set once when training ends (and on every tick after).
    pub done: Option<TrainStopReason>,
}

/// How training pairs are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum PairDistribution {
    /// `ref` and `TV` uniform over the workspace (the paper).
    Uniform,
    /// Pairs shaped like sine / circle trajectories (see the module docs).
    #[default]
    Trajectory,
}

/// Configuration of the training. Every field has a default; [`TrainConfig::paper`] is the
/// paper's procedure as closely as it is described.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// How pairs are drawn.
    pub pairs: PairDistribution,
    /// Fixed training set size (0 = a fresh random pair every time), at most 256.
    pub set_size: usize,
    /// Repetitions per pair (the paper: 100).
    pub repetitions: u32,
    /// Margin kept from the workspace bounds when drawing pairs, µm.
    pub margin_um: f64,
    /// Smallest |ref − TV| of a uniform pair, µm.
    pub min_step_um: f64,
    /// Trajectory pairs: smallest amplitude, µm.
    pub min_amplitude_um: f64,
    /// Trajectory pairs: largest amplitude, µm (clipped to what fits in the workspace).
    pub max_amplitude_um: f64,
    /// Approach `TV` from the reference's side (see the module docs).
    pub pre_approach: bool,
    /// Uniform pairs: distance of the pre-approach point from `TV`, µm.
    pub pre_approach_um: f64,
    /// Arrival tolerance of an approach, µm.
    pub approach_tolerance_um: f64,
    /// How long the axis must stay within tolerance to count as arrived, s.
    pub approach_hold_s: f64,
    /// After this long an approach is given up and the trainer proceeds, s (counted from the
    /// end of its ramp).
    pub approach_timeout_s: f64,
    /// Duration of the half-cosine ramp of an approach's (and a pre-approach's) reference
    /// from where the last phase left it to its target, s (0 = a step, as the paper and the
    /// defaults). A step leaves the PI's proportional term to kick the plant: on the steep
    /// part of the hysteresis that is µm per tick, and on a lightly damped flexure (400 Hz,
    /// ζ 0.02) without the notch such a mode now gets it rang the mode past the encoder's
    /// speed (see the module docs of [`super`]).
    pub approach_ramp_s: f64,
    /// Duration of the half-cosine ramp from `TV` to `ref`, s (0 = the paper's pure step).
    pub step_ramp_s: f64,
    /// Interval of BPG updates along the ramp, s (0 = none, only the settled one).
    pub ramp_learn_interval_s: f64,
    /// Settle time at `ref` before the measurement, s.
    pub settle_s: f64,
    /// Measurements per SSE report (eqs 18–19: 500).
    pub sse_window: u32,
    /// Stop when the SSE plateaus.
    pub plateau_stop: bool,
    /// Reports in a row without relative improvement `plateau_rel` that count as a plateau.
    pub plateau_reports: u32,
    /// Relative improvement of the best SSE that resets the plateau count.
    pub plateau_rel: f64,
    /// Apply the BPG updates (`false` = an evaluation run: the same schedule and SSE reports,
    /// weights unchanged).
    pub learn: bool,
    /// Trajectory pairs: full cycles swept between the two extremes (tv → other → tv, each
    /// half-cycle one ramp of `step_ramp_s`) before the final ramp to `ref` (0 = none).
    pub sweep_cycles: u32,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            pairs: PairDistribution::Trajectory,
            set_size: 0,
            repetitions: 1,
            margin_um: 0.25,
            min_step_um: 0.5,
            min_amplitude_um: 1.0,
            max_amplitude_um: 8.75,
            pre_approach: true,
            pre_approach_um: 1.0,
            approach_tolerance_um: 0.1,
            approach_hold_s: 0.005,
            approach_timeout_s: 1.0,
            approach_ramp_s: 0.0,
            step_ramp_s: 0.25,
            ramp_learn_interval_s: 0.002,
            settle_s: 0.05,
            sse_window: PAPER_SSE_WINDOW,
            plateau_stop: true,
            plateau_reports: 100,
            plateau_rel: 0.02,
            learn: true,
            sweep_cycles: 2,
        }
    }
}

impl TrainConfig {
    /// The paper's procedure: uniform pairs from a fixed set, 100 repetitions per pair, a pure
    /// step, one BPG update per repetition after settling. On the simulated stage it makes
    /// about two measurements per second and gave no gain over `pi-lffc` within 300 s; with a
    /// large ε (≥ 20) the pure open-loop steps plus a large NN term rang the flexure hard
    /// enough to trip the encoder-overspeed fault.
    pub fn paper() -> Self {
        TrainConfig {
            pairs: PairDistribution::Uniform,
            set_size: 50,
            repetitions: PAPER_REPETITIONS,
            step_ramp_s: 0.0,
            ramp_learn_interval_s: 0.0,
            sweep_cycles: 0,
            ..TrainConfig::default()
        }
    }

    /// Checks the ranges; the error names the offending field.
    pub fn validate(&self) -> Result<(), TrainConfigError> {
        let non_neg = [
            ("margin_um", self.margin_um),
            ("min_step_um", self.min_step_um),
            ("min_amplitude_um", self.min_amplitude_um),
            ("max_amplitude_um", self.max_amplitude_um),
            ("pre_approach_um", self.pre_approach_um),
            ("approach_tolerance_um", self.approach_tolerance_um),
            ("approach_hold_s", self.approach_hold_s),
            ("approach_timeout_s", self.approach_timeout_s),
            ("approach_ramp_s", self.approach_ramp_s),
            ("step_ramp_s", self.step_ramp_s),
            ("ramp_learn_interval_s", self.ramp_learn_interval_s),
            ("settle_s", self.settle_s),
            ("plateau_rel", self.plateau_rel),
        ];
        for (field, value) in non_neg {
            if !(value.is_finite() && value >= 0.0) {
                return Err(TrainConfigError::Negative { field, value });
            }
        }
        if self.set_size > MAX_SET_SIZE {
            return Err(TrainConfigError::SetSize(self.set_size));
        }
        if self.repetitions == 0 {
            return Err(TrainConfigError::NoRepetitions);
        }
        if self.sse_window == 0 {
            return Err(TrainConfigError::EmptySseWindow);
        }
        if self.approach_tolerance_um == 0.0 {
            return Err(TrainConfigError::ZeroApproachTolerance);
        }
        Ok(())
    }
}

/// Why a [`TrainConfig`] is invalid; the message names the field as the `[stage.train]`
/// table spells it.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum TrainConfigError {
    /// A length, duration or ratio that must be finite and not negative is not.
    #[error("train.{field} must be finite and >= 0, got {value}")]
    Negative {
        /// The field's name.
        field: &'static str,
        /// The value found.
        value: f64,
    },
    /// [`TrainConfig::set_size`] is above [`MAX_SET_SIZE`].
    #[error("train.set_size must be at most {MAX_SET_SIZE}, got {0}")]
    SetSize(usize),
    /// [`TrainConfig::repetitions`] is 0.
    #[error("train.repetitions must be at least 1")]
    NoRepetitions,
    /// [`TrainConfig::sse_window`] is 0.
    #[error("train.sse_window must be at least 1")]
    EmptySseWindow,
    /// [`TrainConfig::approach_tolerance_um`] is 0: no approach could ever arrive.
    #[error("train.approach_tolerance_um must be > 0")]
    ZeroApproachTolerance,
}
