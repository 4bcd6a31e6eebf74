//! The NN feedforward of both axes (eqs 3–7): two 2-input networks or one 4-input network.
//!
//! [`Compensator`] owns the network(s), their configuration and the statistics of the training
//! that produced them. It is fixed-capacity (no heap; see [`crate::nn`]) and `Clone`, so the
//! daemon can hand it to the control thread and copy it back out without allocating there.
//!
//! - [`NnVariant::Two`] — the paper's choice (eqs 6–7): one net per axis, inputs
//!   `{X_REF^n, X_T^n}` and `{Y_REF^n, Y_T^n}`, one output each.
//! - [`NnVariant::One`] — eq (5): one net with inputs `{X_REF^n, Y_REF^n, X_T^n, Y_T^n}` and
//!   two outputs (`NN^X`, `NN^Y`), kept so that the comparison of Fig. 7 can be run.
//! - [`NnVariant::State`] — beyond the paper: one net per axis whose inputs carry the
//!   hysteresis state, `{X_REF^n, d_1, d_2, d_3}` with `d_k` the normalized offsets of play
//!   operators of the reference (turning values are not used); see [`crate::state_nn`] for
//!   the inputs, its learning rule and its first fit against an identified model.
//!
//! Inputs are the reference and turning value normalized to [0, 1] over the workspace
//! ([`crate::Workspace::normalize`]). Inputs are clamped to [[`INPUT_MIN`], [`INPUT_MAX`]]
//! (a turning value may lie a little outside the workspace) and a non-finite input makes the
//! output 0 for that axis, so the compensator never emits a non-finite duty term.

// Index loops over axes, inputs and nodes mirror the paper's subscripts (eqs 9-19).
#![allow(clippy::needless_range_loop)]

use crate::nn::{Activations, Net, NetShape, MAX_HIDDEN};
use crate::rng::Rng;
use crate::state_nn::{StatePlays, STATE_PLAYS};
use crate::types::{Axes, AXES};
use serde::{Deserialize, Serialize};

/// Lowest normalized input the networks are fed (inputs below are clamped).
pub const INPUT_MIN: f64 = -0.5;
/// Highest normalized input the networks are fed (inputs above are clamped).
pub const INPUT_MAX: f64 = 1.5;
/// Largest NN duty term magnitude: the NN corrects the LFFC line, and no plausible correction
/// is larger than half the duty range; a runaway output is clipped here.
pub const MAX_OUTPUT_DUTY: f64 = 0.5;
/// Largest normalized error magnitude one BPG step uses; larger errors (a fault, a bad
/// measurement) are clipped so a single sample cannot throw the weights far.
pub const MAX_ERROR_N: f64 = 0.5;

/// Where the turning-value input of the networks comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum TurningSource {
    /// The turning values the caller passes: the reversal points of the *measured* position
    /// (the paper's section 2 definition).
    Measured,
    /// The reversal points of the *reference* the networks are fed, tracked inside the
    /// compensator (see [`Compensator`]). A feedforward inverse model is a function of the
    /// desired motion: when the reference reverses, the duty has to jump to the other branch
    /// of the loop right away. Measured turning values are only confirmed once the position
    /// has come back by the tracker's band, and just after a reversal the plant barely moves
    /// (the reversal curves of the hysteresis start flat), so with them the network keeps
    /// driving the old branch for a while and the error spikes at every reversal.
    #[default]
    Reference,
}

/// Default [`NnConfig::reversal_blend_n`]: 0.03 of the workspace (≈ 0.5 µm on the default
/// 17.5 µm).
pub const DEFAULT_REVERSAL_BLEND_N: f64 = 0.03;

/// Reversal band of the reference turning-value tracker, normalized units (≈ 0.035 µm on the
/// default 17.5 µm workspace): the reference is computed, not measured, so only rounding has
/// to be rejected.
pub const REFERENCE_REVERSAL_N: f64 = 0.002;

/// Turning-value tracker on a noise-free signal (the normalized reference).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct ReferenceTurning {
    started: bool,
    /// +1 rising, −1 falling, 0 unknown.
    direction: i8,
    extreme_n: f64,
    turning_n: f64,
}

impl ReferenceTurning {
    fn update(&mut self, r: f64) -> f64 {
        if !r.is_finite() {
            return self.turning_n;
        }
        if !self.started {
            *self = ReferenceTurning {
                started: true,
                direction: 0,
                extreme_n: r,
                turning_n: r,
            };
            return r;
        }
        match self.direction {
            1 if r >= self.extreme_n => self.extreme_n = r,
            -1 if r <= self.extreme_n => self.extreme_n = r,
            _ => {
                let back = (r - self.extreme_n) * f64::from(-self.direction);
                let unknown = self.direction == 0;
                if unknown && (r - self.extreme_n).abs() > REFERENCE_REVERSAL_N {
                    self.direction = if r > self.extreme_n { 1 } else { -1 };
                    self.turning_n = self.extreme_n;
                    self.extreme_n = r;
                } else if !unknown && back > REFERENCE_REVERSAL_N {
                    self.turning_n = self.extreme_n;
                    self.direction = -self.direction;
                    self.extreme_n = r;
                }
            }
        }
        self.turning_n
    }
}

/// The current and the previous turning value of one axis, as the networks were fed them.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct TurningMemory {
    started: bool,
    current_n: f64,
    previous_n: f64,
}

impl TurningMemory {
    fn update(&mut self, t: f64) {
        if !t.is_finite() {
            return;
        }
        if !self.started {
            *self = TurningMemory {
                started: true,
                current_n: t,
                previous_n: t,
            };
        } else if t != self.current_n {
            self.previous_n = self.current_n;
            self.current_n = t;
        }
    }
}

/// What the networks were fed in one [`Compensator::output`] call; a BPG step must use the
/// same ([`Compensator::learn_inputs`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct NnInputs {
    /// Normalized reference per axis.
    pub reference_n: Axes<f64>,
    /// Normalized turning value per axis (the one that started the current segment).
    pub turning_n: Axes<f64>,
    /// The turning value before it (the start of the previous segment).
    pub previous_turning_n: Axes<f64>,
    /// Weight of `turning_n` in the output per axis, 0..1 (1 = no blending; see
    /// [`NnConfig::reversal_blend_n`]).
    pub blend: Axes<f64>,
    /// [`NnVariant::State`]: the play offsets of the reference per axis (0 otherwise).
    pub plays: Axes<[f64; STATE_PLAYS]>,
}

/// Which network structure compensates the two axes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum NnVariant {
    /// Two 2-input, 1-output networks, one per axis (eqs 6–7) — the paper's choice.
    #[default]
    Two,
    /// One 4-input, 2-output network (eq 5).
    One,
    /// Two networks, one per axis, whose inputs carry the hysteresis state (the reference
    /// and play offsets of it, [`crate::state_nn`]) — not the paper's.
    State,
}

impl NnVariant {
    /// The config / wire name.
    pub const fn as_str(self) -> &'static str {
        match self {
            NnVariant::Two => "two",
            NnVariant::One => "one",
            NnVariant::State => "state",
        }
    }
}

/// Configuration of the NN feedforward.
///
/// Defaults (and why):
/// - `variant = two`: the paper's choice (Fig. 7: two nets learn faster and better, and the
///   axes are mechanically uncoupled).
/// - `hidden = 16`: the inverse of the plant over (reference, turning value) is a smooth 2-D
///   surface with one steep band (the steep part of the loop) and a steep edge along the
///   diagonal `ref = TV` (just after a reversal); 16 sigmoids with bias can place transitions
///   on both. In the training study 24 and 32 nodes were no better within 300 s of online
///   training (more weights to move per measurement), and a forward pass of 16 stays far
///   below a microsecond. Capacity is [`MAX_HIDDEN`] = 32.
/// - `bias = true`: a documented deviation from eq (9) (see [`crate::nn`]); without it every
///   sigmoid's transition passes through the origin of the input square, and the fit and the
///   online learning are markedly worse. `bias = false` is the paper's form.
/// - `learning_rate = 0.6`: ε of eqs (12)–(13), for errors in normalized units measured at
///   the plant, with the trainer's default of one update every 2 ms along its ramps. The
///   plant's local gain varies ~30× along the loop (≈ 6 µm per unit duty on the flat parts,
///   ≈ 200 on the steep one), which multiplies ε; 0.3–1.0 trained well in the training study,
///   2 was noisy and ≥ 6 diverged on the steep part.
/// - `turning = reference`: see [`TurningSource::Reference`]; with measured turning values and
///   per-tick learning the training study diverged (the NN's output moves the position,
///   which moves the measured turning values, which are the NN's input).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NnConfig {
    /// Two nets (eqs 6–7) or one (eq 5).
    pub variant: NnVariant,
    /// Hidden nodes `n` per network, 1..=32.
    pub hidden: usize,
    /// Append a constant-1 bias input (documented deviation; `false` = the paper's eq 9).
    pub bias: bool,
    /// Learning rate ε of eqs (12)–(13).
    pub learning_rate: f64,
    /// Turning values of the reference (default) or of the measured position (the paper).
    pub turning: TurningSource,
    /// Reversal blend distance, normalized units (0 = off, the paper). Right after a reversal
    /// the output is blended from the network evaluated with the *previous* turning value
    /// (the branch the motion was on) to the one with the new turning value, linearly over
    /// this distance of the reference from the new turning value: `NN = w·f(ref, TV) +
    /// (1 − w)·f(ref, TV_prev)`, `w = min(1, |ref − TV| / reversal_blend_n)`. The true inverse
    /// is continuous at a reversal, but steep, and a smooth network misses it by a little: the
    /// missed part appeared as a duty jump of up to 0.18 in one tick at every reversal (tens of
    /// µm on the steep part of the loop, ringing the flexure). The blend makes the output
    /// continuous by construction; the BPG step distributes the error over both evaluations
    /// with the same weights. The 4-input net of eq (5) is blended bilinearly over both axes.
    pub reversal_blend_n: f64,
}

/// Why an [`NnConfig`] is invalid; the message names the field as the `[stage.nn]` table
/// spells it.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum NnConfigError {
    /// [`NnConfig::hidden`] is outside `1..=MAX_HIDDEN`.
    #[error("nn.hidden must be in 1..={MAX_HIDDEN}, got {0}")]
    Hidden(usize),
    /// [`NnConfig::reversal_blend_n`] is outside [0, 1] (or not finite).
    #[error("nn.reversal_blend_n must be in [0, 1], got {0}")]
    ReversalBlend(f64),
    /// [`NnConfig::learning_rate`] is not a finite number above 0.
    #[error("nn.learning_rate must be finite and > 0, got {0}")]
    LearningRate(f64),
}

impl Default for NnConfig {
    fn default() -> Self {
        NnConfig {
            variant: NnVariant::Two,
            hidden: 16,
            bias: true,
            learning_rate: 0.6,
            turning: TurningSource::Reference,
            reversal_blend_n: DEFAULT_REVERSAL_BLEND_N,
        }
    }
}

impl NnConfig {
    /// The paper's form: two nets, no bias (eq 9 as printed), measured turning values, the
    /// default `n` and ε.
    pub fn paper() -> Self {
        NnConfig {
            bias: false,
            turning: TurningSource::Measured,
            reversal_blend_n: 0.0,
            ..NnConfig::default()
        }
    }

    /// Checks the ranges; the error names the offending field.
    pub fn validate(&self) -> Result<(), NnConfigError> {
        if !(1..=MAX_HIDDEN).contains(&self.hidden) {
            return Err(NnConfigError::Hidden(self.hidden));
        }
        if !(self.reversal_blend_n.is_finite() && (0.0..=1.0).contains(&self.reversal_blend_n)) {
            return Err(NnConfigError::ReversalBlend(self.reversal_blend_n));
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return Err(NnConfigError::LearningRate(self.learning_rate));
        }
        Ok(())
    }

    /// The shape of each network of this configuration.
    pub fn net_shape(&self) -> NetShape {
        let (inputs, outputs) = match self.variant {
            NnVariant::Two => (2, 1),
            NnVariant::One => (2 * AXES, AXES),
            NnVariant::State => (1 + STATE_PLAYS, 1),
        };
        NetShape {
            inputs,
            hidden: self.hidden.clamp(1, MAX_HIDDEN),
            outputs,
            bias: self.bias,
        }
    }

    /// How many networks this configuration uses (2 for `Two`, 1 for `One`).
    pub fn net_count(&self) -> usize {
        match self.variant {
            NnVariant::Two | NnVariant::State => AXES,
            NnVariant::One => 1,
        }
    }
}

/// What the training that produced the weights did (kept with the weights, saved in the file).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainStats {
    /// BPG updates applied (per axis).
    pub updates: Axes<u64>,
    /// Plant time spent training, s.
    pub elapsed_s: f64,
    /// Last reported SSE per axis (eqs 18–19), normalized units².
    pub last_sse: Axes<f64>,
}

/// The NN feedforward for both axes.
#[derive(Debug, Clone, PartialEq)]
pub struct Compensator {
    cfg: NnConfig,
    /// `Two`: net per axis; `One`: only `nets[0]` is used.
    nets: [Net; AXES],
    trained: bool,
    stats: TrainStats,
    /// Last outputs, duty units (diagnostics).
    last_output: Axes<f64>,
    /// Inputs of the last [`Compensator::output`] call.
    last_inputs: NnInputs,
    /// Current and previous turning value fed to the networks, per axis.
    turning_memory: [TurningMemory; AXES],
    /// Reference turning-value trackers ([`TurningSource::Reference`]).
    reference_turning: [ReferenceTurning; AXES],
    /// Play operators of the reference ([`NnVariant::State`]).
    plays: [StatePlays; AXES],
}

fn clamp_input(v: f64) -> Option<f64> {
    v.is_finite().then(|| v.clamp(INPUT_MIN, INPUT_MAX))
}

impl Compensator {
    /// An untrained compensator (outputs 0) with hidden weights drawn from `seed`. An invalid
    /// `hidden` is clamped into 1..=32 (call [`NnConfig::validate`] first to refuse it).
    pub fn new(cfg: &NnConfig, seed: u64) -> Compensator {
        let mut cfg = *cfg;
        cfg.hidden = cfg.hidden.clamp(1, MAX_HIDDEN);
        let shape = cfg.net_shape();
        let mut rng = Rng::new(seed);
        let a = Net::new(shape, &mut rng);
        let b = Net::new(shape, &mut rng);
        Compensator {
            cfg,
            nets: [a, b],
            trained: false,
            stats: TrainStats::default(),
            last_output: [0.0; AXES],
            last_inputs: NnInputs::default(),
            turning_memory: [TurningMemory::default(); AXES],
            reference_turning: [ReferenceTurning::default(); AXES],
            plays: [StatePlays::default(); AXES],
        }
    }

    /// Rebuilds a compensator from its parts (the weights file). `nets` must have
    /// `cfg.net_count()` entries of shape `cfg.net_shape()`.
    pub(crate) fn from_parts(
        cfg: NnConfig,
        nets: &[Net],
        trained: bool,
        stats: TrainStats,
    ) -> Option<Compensator> {
        if nets.len() != cfg.net_count() || nets.iter().any(|n| n.shape() != cfg.net_shape()) {
            return None;
        }
        let first = nets[0].clone();
        let second = nets.get(1).cloned().unwrap_or_else(|| first.clone());
        Some(Compensator {
            cfg,
            nets: [first, second],
            trained,
            stats,
            last_output: [0.0; AXES],
            last_inputs: NnInputs::default(),
            turning_memory: [TurningMemory::default(); AXES],
            reference_turning: [ReferenceTurning::default(); AXES],
            plays: [StatePlays::default(); AXES],
        })
    }

    /// The configuration.
    pub fn config(&self) -> &NnConfig {
        &self.cfg
    }

    /// Uses learning rate `lr` (ε) from the next update on (the runtime parameter
    /// `nn.learning_rate`; checked by the caller).
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.cfg.learning_rate = lr;
    }

    /// The networks in use (2 for `Two`: X then Y; 1 for `One`).
    pub fn nets(&self) -> &[Net] {
        &self.nets[..self.cfg.net_count()]
    }

    /// Whether at least one BPG update was applied (or trained weights were loaded).
    pub fn is_trained(&self) -> bool {
        self.trained
    }

    /// Training statistics.
    pub fn stats(&self) -> &TrainStats {
        &self.stats
    }

    /// Training statistics, for the trainer to update.
    pub fn stats_mut(&mut self) -> &mut TrainStats {
        &mut self.stats
    }

    /// The outputs of the last [`Compensator::output`] call, duty units.
    pub fn last_output(&self) -> Axes<f64> {
        self.last_output
    }

    /// The 4-input net of eq (5) sees both axes' turning values, so its blend is bilinear:
    /// every combination of (current, previous) turning value per axis, weighted by the
    /// product of the axes' blend weights (the weights sum to 1).
    fn one_blend_terms(inputs: &NnInputs) -> [(f64, Axes<f64>); 4] {
        let mut terms = [(0.0, [0.0; AXES]); 4];
        for (k, term) in terms.iter_mut().enumerate() {
            let mut weight = 1.0;
            let mut tv = [0.0; AXES];
            for axis in 0..AXES {
                let w = inputs.blend[axis].clamp(0.0, 1.0);
                if (k >> axis) & 1 == 0 {
                    weight *= w;
                    tv[axis] = inputs.turning_n[axis];
                } else {
                    weight *= 1.0 - w;
                    tv[axis] = inputs.previous_turning_n[axis];
                }
            }
            *term = (weight, tv);
        }
        terms
    }

    fn inputs(&self, reference_n: Axes<f64>, turning_n: Axes<f64>) -> Option<[f64; 4]> {
        let r0 = clamp_input(reference_n[0])?;
        let r1 = clamp_input(reference_n[1])?;
        let t0 = clamp_input(turning_n[0])?;
        let t1 = clamp_input(turning_n[1])?;
        Some([r0, r1, t0, t1])
    }

    fn axis_inputs(reference_n: f64, turning_n: f64) -> Option<[f64; 2]> {
        Some([clamp_input(reference_n)?, clamp_input(turning_n)?])
    }

    fn forward_axis(&self, axis: usize, reference_n: f64, turning_n: f64) -> Option<Activations> {
        Self::axis_inputs(reference_n, turning_n).map(|x| self.nets[axis].forward(&x))
    }

    /// Forgets the runtime state (turning values, plays, last inputs and output), keeping the
    /// weights: the next reference starts every tracker afresh.
    pub fn reset_runtime(&mut self) {
        self.last_output = [0.0; AXES];
        self.last_inputs = NnInputs::default();
        self.turning_memory = [TurningMemory::default(); AXES];
        self.reference_turning = [ReferenceTurning::default(); AXES];
        self.plays = [StatePlays::default(); AXES];
    }

    /// Advances the plays of [`NnVariant::State`] with the reference; the offsets per axis
    /// (`None` for a non-finite reference).
    fn observe_plays(&mut self, reference_n: Axes<f64>) -> Axes<Option<[f64; STATE_PLAYS]>> {
        [
            self.plays[0].update(reference_n[0]),
            self.plays[1].update(reference_n[1]),
        ]
    }

    /// Feeds the reference to the reference turning-value trackers without evaluating the
    /// networks (the trainer calls it while the stage servos with PI, so the trackers see the
    /// whole reference history). Returns the turning values the networks would use.
    pub fn observe_reference(&mut self, reference_n: Axes<f64>, turning_n: Axes<f64>) -> Axes<f64> {
        if self.cfg.variant == NnVariant::State {
            self.observe_plays(reference_n);
        }
        let t = match self.cfg.turning {
            TurningSource::Measured => turning_n,
            TurningSource::Reference => {
                let mut t = [0.0; AXES];
                for axis in 0..AXES {
                    t[axis] = self.reference_turning[axis].update(reference_n[axis]);
                }
                t
            }
        };
        for axis in 0..AXES {
            self.turning_memory[axis].update(t[axis]);
        }
        t
    }

    /// The inputs of the last [`Compensator::output`] call — what the networks actually saw,
    /// which is what a BPG step must use.
    pub fn last_inputs(&self) -> NnInputs {
        self.last_inputs
    }

    /// Copies the learned state (networks, trained flag, statistics) of `other`, keeping this
    /// compensator's runtime state (reference turning values, last output). No allocation.
    pub fn copy_weights_from(&mut self, other: &Compensator) {
        self.cfg = other.cfg;
        self.nets.clone_from(&other.nets);
        self.trained = other.trained;
        self.stats = other.stats;
    }

    /// The NN duty term per axis (eqs 8–11 with the 0.1 output gain) for the normalized
    /// reference and turning values. With [`TurningSource::Reference`] the turning values
    /// passed are ignored and the reference's own are used. Non-finite inputs give 0 on the
    /// axes they concern.
    pub fn output(&mut self, reference_n: Axes<f64>, turning_n: Axes<f64>) -> Axes<f64> {
        if self.cfg.variant == NnVariant::State {
            return self.state_output(reference_n);
        }
        let turning_n = self.observe_reference(reference_n, turning_n);
        let mut inputs = NnInputs {
            reference_n,
            turning_n,
            previous_turning_n: turning_n,
            blend: [1.0; AXES],
            plays: [[0.0; STATE_PLAYS]; AXES],
        };
        if self.cfg.reversal_blend_n > 0.0 {
            for axis in 0..AXES {
                let m = self.turning_memory[axis];
                // Blend only when there is a previous, different turning value (otherwise both
                // evaluations would be the same).
                if m.started && m.current_n == turning_n[axis] && m.previous_n != m.current_n {
                    inputs.previous_turning_n[axis] = m.previous_n;
                    let d = (reference_n[axis] - turning_n[axis]).abs();
                    if d.is_finite() {
                        inputs.blend[axis] = (d / self.cfg.reversal_blend_n).min(1.0);
                    }
                }
            }
        }
        self.last_inputs = inputs;
        let mut out = [0.0; AXES];
        match self.cfg.variant {
            NnVariant::Two => {
                for (axis, o) in out.iter_mut().enumerate() {
                    let r = reference_n[axis];
                    let w = inputs.blend[axis];
                    if let Some(a) = self.forward_axis(axis, r, turning_n[axis]) {
                        *o = w * a.output[0];
                    }
                    if w < 1.0 {
                        let prev = inputs.previous_turning_n[axis];
                        if let Some(a) = self.forward_axis(axis, r, prev) {
                            *o += (1.0 - w) * a.output[0];
                        }
                    }
                }
            }
            NnVariant::State => {}
            NnVariant::One => {
                for (weight, tv) in Self::one_blend_terms(&inputs) {
                    if weight > 0.0 {
                        if let Some(x) = self.inputs(reference_n, tv) {
                            let a = self.nets[0].forward(&x);
                            for axis in 0..AXES {
                                out[axis] += weight * a.output[axis];
                            }
                        }
                    }
                }
            }
        }
        self.finish_output(out)
    }

    fn finish_output(&mut self, mut out: Axes<f64>) -> Axes<f64> {
        for o in out.iter_mut() {
            *o = if o.is_finite() {
                o.clamp(-MAX_OUTPUT_DUTY, MAX_OUTPUT_DUTY)
            } else {
                0.0
            };
        }
        self.last_output = out;
        out
    }

    /// The input vector of a [`NnVariant::State`] net: the clamped reference, then the play
    /// offsets (`None` for a non-finite reference).
    fn state_axis_inputs(reference_n: f64, plays: &[f64; STATE_PLAYS]) -> Option<[f64; 4]> {
        let r = clamp_input(reference_n)?;
        let mut x = [r, 0.0, 0.0, 0.0];
        x[1..].copy_from_slice(plays);
        Some(x)
    }

    /// One supervised BPG step of the [`NnVariant::State`] net of `axis` at the inputs
    /// (`reference_n`, play offsets `plays`) towards `target` (duty); returns the net's output
    /// before the step (`None`: not a `state` compensator or a non-finite input, nothing
    /// changed). For [`crate::state_nn::prefit`], which runs its own plays.
    pub(crate) fn state_fit_step(
        &mut self,
        axis: usize,
        reference_n: f64,
        plays: &[f64; STATE_PLAYS],
        target: f64,
        lr: f64,
    ) -> Option<f64> {
        if self.cfg.variant != NnVariant::State || axis >= AXES || !target.is_finite() {
            return None;
        }
        let x = Self::state_axis_inputs(reference_n, plays)?;
        let a = self.nets[axis].forward(&x);
        let y = a.output[0];
        let e = (target - y).clamp(-MAX_ERROR_N, MAX_ERROR_N);
        let before = self.nets[axis].clone();
        self.nets[axis].learn(&a, &[e], lr);
        if self.nets[axis].is_finite() {
            self.stats.updates[axis] += 1;
            self.trained = true;
        } else {
            self.nets[axis] = before;
        }
        Some(y)
    }

    /// The activations of the [`NnVariant::State`] net of `axis` at (`reference_n`, `plays`)
    /// (`None`: not a `state` compensator or a non-finite input). For
    /// [`crate::state_nn::prefit`].
    pub(crate) fn state_activations(
        &self,
        axis: usize,
        reference_n: f64,
        plays: &[f64; STATE_PLAYS],
    ) -> Option<Activations> {
        if self.cfg.variant != NnVariant::State || axis >= AXES {
            return None;
        }
        let x = Self::state_axis_inputs(reference_n, plays)?;
        Some(self.nets[axis].forward(&x))
    }

    /// Sets the output weights of the [`NnVariant::State`] net of `axis` so that its output
    /// is `Σ_j v_j·h_j` (`v = OUTPUT_GAIN·wL`, the hidden nodes in use); false (nothing
    /// changed) for another variant or a non-finite weight.
    pub(crate) fn set_state_output_weights(
        &mut self,
        axis: usize,
        v: &nalgebra::SVector<f64, MAX_HIDDEN>,
    ) -> bool {
        if self.cfg.variant != NnVariant::State || axis >= AXES {
            return false;
        }
        let hidden = self.nets[axis].shape().hidden;
        if !v.iter().take(hidden).all(|x| x.is_finite()) {
            return false;
        }
        for j in 0..hidden {
            *self.nets[axis].output_weight_mut(j, 0) = v[j] / crate::nn::OUTPUT_GAIN;
        }
        self.trained = true;
        true
    }

    /// The [`NnVariant::State`] net of `axis` (`None`: another variant). For
    /// [`crate::state_nn::prefit`], which keeps the best of several attempts.
    pub(crate) fn state_net(&self, axis: usize) -> Option<&Net> {
        (self.cfg.variant == NnVariant::State && axis < AXES).then(|| &self.nets[axis])
    }

    /// Replaces the [`NnVariant::State`] net of `axis` by `net` of the same shape; false
    /// (nothing changed) for another variant, another shape or a non-finite weight.
    pub(crate) fn set_state_net(&mut self, axis: usize, net: Net) -> bool {
        if self.cfg.variant != NnVariant::State
            || axis >= AXES
            || net.shape() != self.nets[axis].shape()
            || !net.is_finite()
        {
            return false;
        }
        self.nets[axis] = net;
        self.trained = true;
        true
    }

    /// Takes the update count of `axis` from `other`, the attempt whose net of that axis
    /// was kept (the fit's attempts are made on copies). For [`crate::state_nn::prefit`].
    pub(crate) fn take_fit_count(&mut self, axis: usize, other: &Compensator) {
        if axis < AXES {
            self.stats.updates[axis] = other.stats.updates[axis];
        }
    }

    /// [`Compensator::output`] of [`NnVariant::State`]: the plays advance with the reference,
    /// no turning value and no reversal blend (the plays are continuous in the reference).
    fn state_output(&mut self, reference_n: Axes<f64>) -> Axes<f64> {
        let offsets = self.observe_plays(reference_n);
        let mut inputs = NnInputs {
            reference_n,
            turning_n: reference_n,
            previous_turning_n: reference_n,
            blend: [1.0; AXES],
            plays: [[0.0; STATE_PLAYS]; AXES],
        };
        let mut out = [0.0; AXES];
        for axis in 0..AXES {
            if let Some(d) = offsets[axis] {
                inputs.plays[axis] = d;
                if let Some(x) = Self::state_axis_inputs(reference_n[axis], &d) {
                    out[axis] = self.nets[axis].forward(&x).output[0];
                }
            }
        }
        self.last_inputs = inputs;
        self.finish_output(out)
    }

    /// One BPG step (eqs 12–17) on the axes selected by `axes_mask`, with `error_n` the
    /// normalized error measured at the plant (`ref_n − act_n`, eqs 16–17) for the inputs
    /// `reference_n`, `turning_n` that produced the output. Non-finite errors or inputs skip
    /// the axis; errors are clipped to ±[`MAX_ERROR_N`]. Returns the number of axes updated.
    pub fn learn(
        &mut self,
        reference_n: Axes<f64>,
        turning_n: Axes<f64>,
        error_n: Axes<f64>,
        axes_mask: Axes<bool>,
    ) -> usize {
        let lr = self.cfg.learning_rate;
        self.learn_with_rate(reference_n, turning_n, error_n, axes_mask, lr)
    }

    /// [`Compensator::learn`] with an explicit learning rate instead of the configured one
    /// (the trainer scales it when it batches updates).
    pub fn learn_with_rate(
        &mut self,
        reference_n: Axes<f64>,
        turning_n: Axes<f64>,
        error_n: Axes<f64>,
        axes_mask: Axes<bool>,
        lr: f64,
    ) -> usize {
        let inputs = NnInputs {
            reference_n,
            turning_n,
            previous_turning_n: turning_n,
            blend: [1.0; AXES],
            plays: [[0.0; STATE_PLAYS]; AXES],
        };
        self.learn_inputs(&inputs, error_n, axes_mask, lr)
    }

    /// One BPG step for the output produced from `inputs` (usually
    /// [`Compensator::last_inputs`]), blended outputs included: with `y = w·f(x₁) +
    /// (1 − w)·f(x₂)` the gradient is `w·∇f(x₁) + (1 − w)·∇f(x₂)`, so each evaluation gets
    /// its share of the error. Otherwise as [`Compensator::learn`], with learning rate `lr`.
    pub fn learn_inputs(
        &mut self,
        inputs: &NnInputs,
        error_n: Axes<f64>,
        axes_mask: Axes<bool>,
        lr: f64,
    ) -> usize {
        let reference_n = inputs.reference_n;
        let turning_n = inputs.turning_n;
        if !(lr.is_finite() && lr > 0.0) {
            return 0;
        }
        let mut e = [0.0; AXES];
        let mut use_axis = [false; AXES];
        for axis in 0..AXES {
            if axes_mask[axis] && error_n[axis].is_finite() {
                e[axis] = error_n[axis].clamp(-MAX_ERROR_N, MAX_ERROR_N);
                use_axis[axis] = true;
            }
        }
        let mut updated = 0;
        match self.cfg.variant {
            NnVariant::Two => {
                for axis in 0..AXES {
                    if !use_axis[axis] {
                        continue;
                    }
                    let w = inputs.blend[axis].clamp(0.0, 1.0);
                    let r = reference_n[axis];
                    if let Some(a) = self.forward_axis(axis, r, turning_n[axis]) {
                        let before = self.nets[axis].clone();
                        let prev = if w < 1.0 {
                            self.forward_axis(axis, r, inputs.previous_turning_n[axis])
                        } else {
                            None
                        };
                        self.nets[axis].learn(&a, &[w * e[axis]], lr);
                        if let Some(p) = prev {
                            self.nets[axis].learn(&p, &[(1.0 - w) * e[axis]], lr);
                        }
                        if self.nets[axis].is_finite() {
                            self.stats.updates[axis] += 1;
                            updated += 1;
                        } else {
                            self.nets[axis] = before;
                        }
                    }
                }
            }
            NnVariant::State => {
                for axis in 0..AXES {
                    if !use_axis[axis] {
                        continue;
                    }
                    let x = Self::state_axis_inputs(reference_n[axis], &inputs.plays[axis]);
                    if let Some(x) = x {
                        let before = self.nets[axis].clone();
                        let a = self.nets[axis].forward(&x);
                        self.nets[axis].learn(&a, &[e[axis]], lr);
                        if self.nets[axis].is_finite() {
                            self.stats.updates[axis] += 1;
                            updated += 1;
                        } else {
                            self.nets[axis] = before;
                        }
                    }
                }
            }
            NnVariant::One => {
                if use_axis.iter().any(|&u| u) && self.inputs(reference_n, turning_n).is_some() {
                    let before = self.nets[0].clone();
                    let terms = Self::one_blend_terms(inputs);
                    let mut acts = [None; 4];
                    for (act, (weight, tv)) in acts.iter_mut().zip(terms) {
                        if weight > 0.0 {
                            *act = self.inputs(reference_n, tv).map(|x| before.forward(&x));
                        }
                    }
                    for (act, (weight, _)) in acts.iter().zip(terms) {
                        if let Some(a) = act {
                            self.nets[0].learn(a, &[weight * e[0], weight * e[1]], lr);
                        }
                    }
                    if self.nets[0].is_finite() {
                        for axis in 0..AXES {
                            if use_axis[axis] {
                                self.stats.updates[axis] += 1;
                                updated += 1;
                            }
                        }
                    } else {
                        self.nets[0] = before;
                    }
                }
            }
        }
        if updated > 0 {
            self.trained = true;
        }
        updated
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn untrained_outputs_zero_for_both_variants() {
        for variant in [NnVariant::Two, NnVariant::One] {
            let cfg = NnConfig {
                variant,
                ..NnConfig::default()
            };
            let mut c = Compensator::new(&cfg, 1);
            assert!(!c.is_trained());
            assert_eq!(c.output([0.2, 0.9], [0.5, 0.1]), [0.0, 0.0]);
        }
    }

    #[test]
    fn learning_moves_the_output_toward_the_error_on_masked_axes_only() {
        for variant in [NnVariant::Two, NnVariant::One] {
            let cfg = NnConfig {
                variant,
                ..NnConfig::default()
            };
            let mut c = Compensator::new(&cfg, 2);
            let r = [0.4, 0.6];
            let t = [0.1, 0.9];
            // Positive error at X (position below the reference): more duty wanted.
            for _ in 0..50 {
                c.learn(r, t, [0.1, 0.1], [true, false]);
            }
            let y = c.output(r, t);
            assert!(c.is_trained());
            assert!(y[0] > 0.0, "{variant:?}: {y:?}");
            if variant == NnVariant::Two {
                assert_eq!(y[1], 0.0, "Y must not have learned");
            }
            assert_eq!(c.stats().updates, [50, 0]);
        }
    }

    #[test]
    fn non_finite_inputs_and_errors_are_harmless() {
        let cfg = NnConfig {
            turning: TurningSource::Measured,
            ..NnConfig::default()
        };
        let mut c = Compensator::new(&cfg, 3);
        c.learn([0.5, 0.5], [0.5, 0.5], [0.2, 0.2], [true, true]);
        let y = c.output([f64::NAN, 0.5], [0.5, f64::INFINITY]);
        assert_eq!(y, [0.0, 0.0]);
        // With reference turning values the passed ones are ignored; a NaN reference still
        // gives 0 and does not disturb the tracker.
        let mut r = Compensator::new(&NnConfig::default(), 3);
        r.learn([0.5, 0.5], [0.5, 0.5], [0.2, 0.2], [true, true]);
        let y = r.output([f64::NAN, 0.5], [0.5, f64::INFINITY]);
        assert_eq!(y[0], 0.0);
        assert!(y[1].is_finite() && y[1] != 0.0);
        assert_eq!(r.last_inputs().turning_n[1], 0.5);
        let before = c.clone();
        assert_eq!(
            c.learn([0.5, 0.5], [0.5, 0.5], [f64::NAN, f64::NAN], [true, true]),
            0
        );
        assert_eq!(c.nets(), before.nets());
        assert_eq!(c.stats(), before.stats());
    }

    #[test]
    fn reference_turning_values_follow_the_reference_reversals() {
        let mut c = Compensator::new(&NnConfig::default(), 4);
        // Up 0.2 → 0.8, down to 0.3, up to 0.6: turning values 0.2 (rising), 0.8 (falling),
        // 0.3 (rising again).
        let mut seen = Vec::new();
        let path: Vec<f64> = (0..=60)
            .map(|k| 0.2 + 0.01 * k as f64)
            .chain((1..=50).map(|k| 0.8 - 0.01 * k as f64))
            .chain((1..=30).map(|k| 0.3 + 0.01 * k as f64))
            .collect();
        for &r in &path {
            c.output([r, 0.5], [0.0, 0.0]);
            let t = c.last_inputs().turning_n[0];
            if seen.last() != Some(&t) {
                seen.push(t);
            }
        }
        let expect = [0.2, 0.8, 0.3];
        assert_eq!(seen.len(), 3, "{seen:?}");
        for (s, e) in seen.iter().zip(expect) {
            assert!((s - e).abs() < 1e-9, "{seen:?}");
        }
        // Copying weights keeps the tracker state.
        let other = Compensator::new(&NnConfig::default(), 5);
        c.copy_weights_from(&other);
        assert_eq!(c.nets(), other.nets());
        c.output([0.61, 0.5], [0.0, 0.0]);
        assert!((c.last_inputs().turning_n[0] - 0.3).abs() < 1e-9);
    }

    /// With the reversal blend the output is continuous when the reference reverses (the
    /// turning value flips); without it, it jumps. The BPG step of a blended output matches
    /// the finite-difference gradient of ½e² through both evaluations.
    #[test]
    fn reversal_blend_makes_the_output_continuous_and_learns_through_both_terms() {
        for variant in [NnVariant::Two, NnVariant::One] {
            let mut max_step = [0.0f64; 2];
            for (k, blend) in [0.0, DEFAULT_REVERSAL_BLEND_N].into_iter().enumerate() {
                let cfg = NnConfig {
                    variant,
                    reversal_blend_n: blend,
                    ..NnConfig::default()
                };
                let mut c = Compensator::new(&cfg, 6);
                // Give the output layer random weights (as after training).
                let mut rng = Rng::new(8);
                for _ in 0..200 {
                    let r = [rng.uniform(), rng.uniform()];
                    let t = [rng.uniform(), rng.uniform()];
                    c.learn(r, t, [0.3 * rng.normal(), 0.3 * rng.normal()], [true; AXES]);
                }
                // A slow sine on X (reversals at 0.2 and 0.8), Y fixed.
                let mut last: Option<f64> = None;
                for i in 0..4000 {
                    let r = 0.5 + 0.3 * (i as f64 * 0.005).sin();
                    let y = c.output([r, 0.5], [0.0, 0.0])[0];
                    if let Some(l) = last {
                        max_step[k] = max_step[k].max((y - l).abs());
                    }
                    last = Some(y);
                }
            }
            assert!(
                max_step[1] < 0.002,
                "{variant:?}: blended step {}",
                max_step[1]
            );
            assert!(max_step[0] > 5.0 * max_step[1], "{variant:?}: {max_step:?}");
        }
        // Gradient of a blended output (w strictly between 0 and 1).
        let mut c = Compensator::new(&NnConfig::default(), 9);
        let mut rng = Rng::new(10);
        for _ in 0..200 {
            let r = [rng.uniform(), rng.uniform()];
            c.learn(
                r,
                [0.4, 0.4],
                [0.3 * rng.normal(), 0.3 * rng.normal()],
                [true; AXES],
            );
        }
        let inputs = NnInputs {
            reference_n: [0.61, 0.3],
            turning_n: [0.6, 0.3],
            previous_turning_n: [0.2, 0.3],
            blend: [0.4, 1.0],
            plays: Default::default(),
        };
        let eval = |c: &Compensator| {
            let f = |tv: f64| c.nets[0].forward(&[0.61, tv]).output[0];
            0.4 * f(0.6) + 0.6 * f(0.2)
        };
        let target = eval(&c) + 0.05;
        let loss = |c: &Compensator| 0.5 * (target - eval(c)).powi(2);
        let e = target - eval(&c);
        let mut stepped = c.clone();
        let lr = 1e-3;
        stepped.learn_inputs(&inputs, [e, 0.0], [true, false], lr);
        let h = 1e-6;
        for j in 0..c.config().hidden {
            let mut p = c.clone();
            *p.nets[0].output_weight_mut(j, 0) += h;
            let mut m = c.clone();
            *m.nets[0].output_weight_mut(j, 0) -= h;
            let grad = (loss(&p) - loss(&m)) / (2.0 * h);
            let delta = stepped.nets[0].output_weight(j, 0) - c.nets[0].output_weight(j, 0);
            assert!(
                (delta + lr * grad).abs() < 1e-9,
                "wL[{j}]: {delta:e} vs {:e}",
                -lr * grad
            );
        }
    }

    #[test]
    fn config_validation_and_serde_defaults() {
        assert!(NnConfig::default().validate().is_ok());
        assert!(NnConfig::paper().validate().is_ok());
        let with = |f: fn(&mut NnConfig)| {
            let mut c = NnConfig::default();
            f(&mut c);
            c.validate()
        };
        assert_eq!(with(|c| c.hidden = 0), Err(NnConfigError::Hidden(0)));
        assert_eq!(
            with(|c| c.hidden = MAX_HIDDEN + 1),
            Err(NnConfigError::Hidden(MAX_HIDDEN + 1))
        );
        assert_eq!(
            with(|c| c.reversal_blend_n = 1.5),
            Err(NnConfigError::ReversalBlend(1.5))
        );
        assert!(matches!(
            with(|c| c.reversal_blend_n = f64::NAN),
            Err(NnConfigError::ReversalBlend(_))
        ));
        assert_eq!(
            with(|c| c.learning_rate = 0.0),
            Err(NnConfigError::LearningRate(0.0))
        );
        assert!(matches!(
            with(|c| c.learning_rate = f64::NAN),
            Err(NnConfigError::LearningRate(_))
        ));
        assert_eq!(
            NnConfigError::Hidden(0).to_string(),
            format!("nn.hidden must be in 1..={MAX_HIDDEN}, got 0")
        );
        let c: NnConfig = serde_json::from_str(r#"{"variant":"one"}"#).unwrap();
        assert_eq!(c.variant, NnVariant::One);
        assert_eq!(c.hidden, NnConfig::default().hidden);
        assert!(serde_json::from_str::<NnConfig>(r#"{"hiden":3}"#).is_err());
    }
}
