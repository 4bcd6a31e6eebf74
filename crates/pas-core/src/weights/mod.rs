//! The weights file: a versioned, self-describing JSON document holding a trained
//! [`Compensator`].
//!
//! A file names its format ([`FORMAT`]) and version ([`VERSION`]), the variant, the axes each
//! network serves, the shape (inputs, hidden size, bias), the output gain of eq (10), the
//! normalization ranges (the workspace the inputs were normalized over), the learning rate and
//! the statistics of the training, the weights themselves, optionally a learned correction of
//! a repeated trajectory ([`learned`]) and a checksum.
//!
//! # Checksum
//! The checksum is FNV-1a 64 over a canonical binary encoding of the document. Since version 2
//! it covers **every field**, in file order: format, version, variant, hidden size, bias,
//! turning-value source, reversal blend, output gain, normalization ranges, learning rate,
//! `trained`, the training statistics, and per network its axes, its input names and every
//! weight (numbers as IEEE-754 bit patterns, little-endian; strings and lists
//! length-prefixed). JSON numbers written by `serde_json` round-trip exactly, so a file that was
//! not edited always verifies, and a single changed digit anywhere does not.
//!
//! Version 1 files (written before version 2) still load: their checksum is verified as
//! version 1 computed it, over everything that changes what the networks compute (variant,
//! shape, bias, turning-value source, reversal blend, output gain, normalization, weights) —
//! `learning_rate`, `trained` and `training` were outside it. Version 2 files load as they
//! are. Version 3 added an optional `learned` section (a learned correction of a repeated
//! trajectory, see [`learned`]) that the checksum covers too. This build writes version 4:
//! version 3's fields, then an optional `hysteresis` section (the identified hysteresis model
//! of mode `pi-pim`, see [`hysteresis`]), covered by the checksum after `learned`. Version 2
//! and 3 files load as they are; a `hysteresis` section in a file older than version 4 is
//! refused. Version 5 adds the variant `state` ([`crate::state_nn`]): its nets' inputs are
//! named `x_ref_n`, `x_play_0.05_d`, … with the play radii in the names (checked like every
//! input name, so a build with other radii refuses the file); nothing else changed, so this
//! build writes version 5 and versions 1–4 load as they are; a `state` file older than
//! version 5 is refused.
//!
//! # Physical bounds
//! A file that verifies can still be absurd (±1e308 weights with a correct checksum would
//! saturate the duty). The NN output is a *correction* of the LFFC duty (eqs 3–4), which the
//! compensator clips to ±[`MAX_OUTPUT_DUTY`]; a file is refused when its weights are beyond
//! what any such correction needs:
//! - every output weight row must satisfy `0.1 · Σ_j |wL_jl| ≤` [`MAX_OUTPUT_SPAN_DUTY`]:
//!   since every hidden activation lies in (0, 1), that sum is the largest `|NN|` the network
//!   could produce for any input (eqs 10–11); [`MAX_OUTPUT_SPAN_DUTY`] is 100 (a hundred times
//!   the whole duty range, two hundred times the clip), which leaves ample room for trained
//!   nodes whose contributions cancel;
//! - every hidden weight must satisfy `|wJ_ij| ≤` [`MAX_HIDDEN_WEIGHT`] (10⁴): the inputs are
//!   normalized to the workspace, and a weight of 10⁴ already makes a sigmoid's transition
//!   1/10⁴ of the workspace wide (≈ 2 nm on the default 17.5 µm, 35× finer than one encoder
//!   count), so no measurement can have taught a steeper one;
//! - `training.elapsed_s` and `training.last_sse` must be ≥ 0.
//!
//! Measured for scale: after the default 300 s of training on the simulator (seed 1, as in
//! `docs/results.md`), `0.1 · Σ_j |wL_jl|` is 0.97 / 1.12 duty (two nets, X / Y) and 0.94 /
//! 0.65 (one net), and the largest `|wJ_ij|` is 7.3: the bounds leave margins of about 90× and
//! 1400× over trained weights.
//!
//! [`WeightsFile::parse`] refuses — with a [`WeightsError`] that says why — anything that is
//! not valid JSON, not this format, an unknown version, a wrong shape, a non-finite value, a bad
//! normalization range, a checksum mismatch or a weight beyond the bounds. Refusing never
//! touches the weights in use: the caller only swaps compensators once a file has parsed.
//!
//! ```
//! use pas_core::compensator::{Compensator, NnConfig};
//! use pas_core::weights::WeightsFile;
//! use pas_core::Workspace;
//!
//! let comp = Compensator::new(&NnConfig::default(), 7);
//! let text = WeightsFile::from_compensator(&comp, &Workspace::default()).to_json_string();
//! let back = WeightsFile::parse(&text).unwrap().into_compensator().unwrap();
//! assert_eq!(back, comp);
//! ```

// Index loops over axes, inputs and nodes mirror the paper's subscripts (eqs 9-19).
#![allow(clippy::needless_range_loop)]

use crate::compensator::{
    Compensator, NnConfig, NnConfigError, NnVariant, TrainStats, TurningSource, MAX_OUTPUT_DUTY,
};
use crate::hysteresis::HysteresisModel;
use crate::nn::{Net, NetShape, MAX_HIDDEN, OUTPUT_GAIN};
use crate::stage::LearnedCorrection;
use crate::types::{Workspace, AXES};
use serde::{Deserialize, Serialize};

/// The `format` field of every weights file.
pub const FORMAT: &str = "pas-nn-weights";
/// The version this build writes (its checksum covers every field; version 3 adds the
/// optional `learned` section, [`learned`], version 4 the optional `hysteresis` section,
/// [`hysteresis`], version 5 the variant `state`).
pub const VERSION: u32 = 5;
/// The oldest version this build reads (version 1: the checksum left out `learning_rate`,
/// `trained` and `training`).
pub const OLDEST_VERSION: u32 = 1;
/// Largest worst-case NN output a file may describe, duty units: `0.1 · Σ_j |wL_jl|` per
/// output (see the module docs, "Physical bounds").
pub const MAX_OUTPUT_SPAN_DUTY: f64 = 100.0;
/// Largest magnitude of a hidden-layer weight a file may hold (see the module docs).
pub const MAX_HIDDEN_WEIGHT: f64 = 1e4;

/// Why a weights file was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WeightsError {
    /// The text is not JSON, or not the structure of a weights file.
    #[error("weights file is not valid: {0}")]
    Json(String),
    /// The `format` field is missing or names another format.
    #[error("not a pas weights file: format is `{0}`, expected `{FORMAT}`")]
    Format(String),
    /// Another version of the format.
    #[error(
        "unsupported weights file version {0}; this build reads versions {OLDEST_VERSION} to {VERSION}"
    )]
    Version(u64),
    /// The declared shape and the weights disagree, or the shape is out of capacity.
    #[error("weights file has a bad shape: {0}")]
    Shape(String),
    /// The NN parameters the file declares are outside their domain.
    #[error("weights file has a bad NN parameter: {0}")]
    Nn(NnConfigError),
    /// A weight or a parameter is NaN or infinite.
    #[error("weights file contains a non-finite value in {0}")]
    NonFinite(String),
    /// The normalization ranges are not a usable workspace.
    #[error("weights file has a bad normalization range: {0}")]
    Normalization(String),
    /// A weight or a statistic is beyond the physical bounds (see the module docs).
    #[error("weights file is beyond the physical bounds: {0}")]
    OutOfBounds(String),
    /// The checksum does not match the content.
    #[error("weights file checksum mismatch: file says {stored}, content gives {computed}")]
    Checksum {
        /// The checksum written in the file.
        stored: String,
        /// The checksum of the content as read.
        computed: String,
    },
}

/// The weights of one network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetWeights {
    /// Axes whose duty this network drives (`["x"]`, `["y"]`, or `["x", "y"]` for eq 5).
    pub axes: Vec<String>,
    /// Names of the inputs, in order (the bias input last, if any).
    pub inputs: Vec<String>,
    /// Hidden-layer weights `wJ`, one row per hidden node, one entry per input (eq 9).
    pub hidden: Vec<Vec<f64>>,
    /// Output-layer weights `wL`, one row per output, one entry per hidden node (eq 11).
    pub output: Vec<Vec<f64>>,
}

/// The whole weights file. `Serialize + Deserialize`, so the daemon can embed it as a JSON
/// value in protocol messages; always go through [`WeightsFile::parse`] /
/// [`WeightsFile::validate`] before use.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WeightsFile {
    /// Always [`FORMAT`].
    pub format: String,
    /// [`VERSION`] when written by this build; [`OLDEST_VERSION`]..=[`VERSION`] are read.
    pub version: u32,
    /// Two nets (eqs 6–7) or one (eq 5).
    pub variant: NnVariant,
    /// Hidden nodes `n` per network.
    pub hidden: usize,
    /// Whether a constant-1 bias input is appended.
    pub bias: bool,
    /// Where the turning-value input comes from (`reference` or `measured`).
    pub turning: TurningSource,
    /// Reversal blend distance, normalized units (0 = off).
    pub reversal_blend_n: f64,
    /// The output gain of eq (10) the weights were trained with (must be 0.1).
    pub output_gain: f64,
    /// The workspace the inputs are normalized over (`X^n = (X − min) / (max − min)`), µm.
    pub normalization: Workspace,
    /// Learning rate ε used for training.
    pub learning_rate: f64,
    /// Whether the weights were trained (at least one BPG update).
    pub trained: bool,
    /// What the training did.
    pub training: TrainStats,
    /// The networks (2 for `two`: X then Y; 1 for `one`).
    pub nets: Vec<NetWeights>,
    /// A learned correction of a repeated trajectory (version 3 and later; absent when none
    /// is held), see [`learned`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learned: Option<LearnedDoc>,
    /// The identified hysteresis model of `pi-pim` (version 4 and later; absent when none is
    /// held), see [`hysteresis`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hysteresis: Option<HysteresisDoc>,
    /// `fnv1a64:` and 16 hex digits, see the module docs.
    pub checksum: String,
}

const AXIS_NAMES: [&str; AXES] = ["x", "y"];

fn input_names(variant: NnVariant, axis: usize, bias: bool) -> Vec<String> {
    let mut v: Vec<String> = match variant {
        NnVariant::Two => vec![
            format!("{}_ref_n", AXIS_NAMES[axis]),
            format!("{}_turning_n", AXIS_NAMES[axis]),
        ],
        NnVariant::One => vec![
            "x_ref_n".into(),
            "y_ref_n".into(),
            "x_turning_n".into(),
            "y_turning_n".into(),
        ],
        NnVariant::State => std::iter::once(format!("{}_ref_n", AXIS_NAMES[axis]))
            .chain(
                crate::state_nn::PLAY_RADII_N
                    .iter()
                    .map(|r| format!("{}_play_{r}_d", AXIS_NAMES[axis])),
            )
            .collect(),
    };
    if bias {
        v.push("bias".into());
    }
    v
}

fn net_axes(variant: NnVariant, index: usize) -> Vec<String> {
    match variant {
        NnVariant::Two | NnVariant::State => vec![AXIS_NAMES[index].to_string()],
        NnVariant::One => AXIS_NAMES.iter().map(|s| s.to_string()).collect(),
    }
}

/// FNV-1a, 64 bit.
struct Fnv1a64(u64);

impl Fnv1a64 {
    const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    fn new() -> Self {
        Fnv1a64(Self::OFFSET)
    }
    fn bytes(&mut self, b: &[u8]) {
        for &x in b {
            self.0 ^= u64::from(x);
            self.0 = self.0.wrapping_mul(Self::PRIME);
        }
    }
    fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.u64(v.to_bits());
    }
    /// A length-prefixed string.
    fn str(&mut self, s: &str) {
        self.u64(s.len() as u64);
        self.bytes(s.as_bytes());
    }
}

fn turning_name(t: TurningSource) -> &'static str {
    match t {
        TurningSource::Measured => "measured",
        TurningSource::Reference => "reference",
    }
}

impl WeightsFile {
    /// The file describing `comp`, whose inputs were normalized over `workspace`.
    pub fn from_compensator(comp: &Compensator, workspace: &Workspace) -> WeightsFile {
        let cfg = comp.config();
        let nets = comp
            .nets()
            .iter()
            .enumerate()
            .map(|(k, net)| {
                let s = net.shape();
                let fan_in = s.hidden_fan_in();
                let hidden = (0..s.hidden)
                    .map(|j| (0..fan_in).map(|i| net.hidden_weight(i, j)).collect())
                    .collect();
                let output = (0..s.outputs)
                    .map(|l| (0..s.hidden).map(|j| net.output_weight(j, l)).collect())
                    .collect();
                NetWeights {
                    axes: net_axes(cfg.variant, k),
                    inputs: input_names(cfg.variant, k, cfg.bias),
                    hidden,
                    output,
                }
            })
            .collect();
        let mut file = WeightsFile {
            format: FORMAT.to_string(),
            version: VERSION,
            variant: cfg.variant,
            hidden: cfg.hidden,
            bias: cfg.bias,
            turning: cfg.turning,
            reversal_blend_n: cfg.reversal_blend_n,
            output_gain: OUTPUT_GAIN,
            normalization: *workspace,
            learning_rate: cfg.learning_rate,
            trained: comp.is_trained(),
            training: *comp.stats(),
            nets,
            learned: None,
            hysteresis: None,
            checksum: String::new(),
        };
        file.checksum = file.compute_checksum();
        file
    }

    /// The file with `learned` as its learned correction (`None`: none), checksum updated.
    pub fn with_learned(mut self, learned: Option<&LearnedCorrection>) -> WeightsFile {
        self.learned = learned.map(LearnedDoc::from_learned);
        self.checksum = self.compute_checksum();
        self
    }

    /// The file with `model` as its hysteresis model (`None`: none), checksum updated.
    pub fn with_hysteresis(mut self, model: Option<&HysteresisModel>) -> WeightsFile {
        self.hysteresis = model.map(HysteresisDoc::from_model);
        self.checksum = self.compute_checksum();
        self
    }

    /// The hysteresis model the file holds, if any (validates the section).
    pub fn hysteresis(&self) -> Result<Option<HysteresisModel>, WeightsError> {
        self.hysteresis
            .as_ref()
            .map(HysteresisDoc::to_model)
            .transpose()
    }

    /// The learned correction the file holds, if any (validates the section).
    pub fn learned(&self) -> Result<Option<LearnedCorrection>, WeightsError> {
        self.learned
            .as_ref()
            .map(LearnedDoc::to_learned)
            .transpose()
    }

    /// Pretty-printed JSON text of the file.
    pub fn to_json_string(&self) -> String {
        // Serializing plain structs of numbers, strings and vectors cannot fail.
        serde_json::to_string_pretty(self).expect("weights file serializes")
    }

    /// Parses and fully validates a weights file (see the module docs).
    pub fn parse(text: &str) -> Result<WeightsFile, WeightsError> {
        let value: serde_json::Value =
            serde_json::from_str(text).map_err(|e| WeightsError::Json(e.to_string()))?;
        Self::from_value(value)
    }

    /// Validates a weights file already decoded as a JSON value (e.g. embedded in a protocol
    /// message).
    pub fn from_value(value: serde_json::Value) -> Result<WeightsFile, WeightsError> {
        let obj = value
            .as_object()
            .ok_or_else(|| WeightsError::Json("expected a JSON object".into()))?;
        match obj.get("format").and_then(|f| f.as_str()) {
            Some(FORMAT) => {}
            Some(other) => return Err(WeightsError::Format(other.to_string())),
            None => return Err(WeightsError::Format("<missing>".to_string())),
        }
        match obj.get("version").and_then(|v| v.as_u64()) {
            Some(v) if (u64::from(OLDEST_VERSION)..=u64::from(VERSION)).contains(&v) => {}
            Some(v) => return Err(WeightsError::Version(v)),
            None => {
                return Err(WeightsError::Json(
                    "missing or non-integer `version`".into(),
                ))
            }
        }
        let file: WeightsFile =
            serde_json::from_value(value).map_err(|e| WeightsError::Json(e.to_string()))?;
        file.validate()?;
        Ok(file)
    }

    /// The NN configuration the file describes.
    pub fn nn_config(&self) -> NnConfig {
        NnConfig {
            variant: self.variant,
            hidden: self.hidden,
            bias: self.bias,
            learning_rate: self.learning_rate,
            turning: self.turning,
            reversal_blend_n: self.reversal_blend_n,
        }
    }

    /// The workspace the weights' inputs are normalized over. A daemon whose workspace differs
    /// should refuse the file: the networks would be fed inputs on another scale.
    pub fn workspace(&self) -> &Workspace {
        &self.normalization
    }

    fn shape(&self) -> NetShape {
        self.nn_config().net_shape()
    }

    /// Checks format, version, shape, finiteness, normalization, checksum and the physical
    /// bounds.
    pub fn validate(&self) -> Result<(), WeightsError> {
        if self.format != FORMAT {
            return Err(WeightsError::Format(self.format.clone()));
        }
        if !(OLDEST_VERSION..=VERSION).contains(&self.version) {
            return Err(WeightsError::Version(u64::from(self.version)));
        }
        if !(1..=MAX_HIDDEN).contains(&self.hidden) {
            return Err(WeightsError::Shape(format!(
                "hidden = {} is outside 1..={MAX_HIDDEN}",
                self.hidden
            )));
        }
        for (what, v) in [
            ("output_gain", self.output_gain),
            ("learning_rate", self.learning_rate),
            ("reversal_blend_n", self.reversal_blend_n),
            ("training.elapsed_s", self.training.elapsed_s),
            ("training.last_sse[0]", self.training.last_sse[0]),
            ("training.last_sse[1]", self.training.last_sse[1]),
        ] {
            if !v.is_finite() {
                return Err(WeightsError::NonFinite(what.to_string()));
            }
        }
        if self.output_gain != OUTPUT_GAIN {
            return Err(WeightsError::Shape(format!(
                "output_gain = {} but this build's eq (10) gain is {OUTPUT_GAIN}",
                self.output_gain
            )));
        }
        for axis in 0..AXES {
            let (lo, hi) = (
                self.normalization.min_um[axis],
                self.normalization.max_um[axis],
            );
            if !(lo.is_finite() && hi.is_finite()) {
                return Err(WeightsError::NonFinite(format!(
                    "normalization of axis {axis}"
                )));
            }
            if hi <= lo {
                return Err(WeightsError::Normalization(format!(
                    "axis {axis}: max_um {hi} is not above min_um {lo}"
                )));
            }
        }
        let shape = self.shape();
        let cfg = self.nn_config();
        cfg.validate().map_err(WeightsError::Nn)?;
        if self.nets.len() != cfg.net_count() {
            return Err(WeightsError::Shape(format!(
                "variant `{}` needs {} network(s), the file has {}",
                self.variant.as_str(),
                cfg.net_count(),
                self.nets.len()
            )));
        }
        let fan_in = shape.hidden_fan_in();
        for (k, net) in self.nets.iter().enumerate() {
            if net.axes != net_axes(self.variant, k) {
                return Err(WeightsError::Shape(format!(
                    "network {k} serves axes {:?}, expected {:?}",
                    net.axes,
                    net_axes(self.variant, k)
                )));
            }
            if net.inputs != input_names(self.variant, k, self.bias) {
                return Err(WeightsError::Shape(format!(
                    "network {k} has inputs {:?}, expected {:?}",
                    net.inputs,
                    input_names(self.variant, k, self.bias)
                )));
            }
            if net.hidden.len() != shape.hidden || net.hidden.iter().any(|r| r.len() != fan_in) {
                return Err(WeightsError::Shape(format!(
                    "network {k}: hidden weights must be {} rows of {fan_in}",
                    shape.hidden
                )));
            }
            if net.output.len() != shape.outputs
                || net.output.iter().any(|r| r.len() != shape.hidden)
            {
                return Err(WeightsError::Shape(format!(
                    "network {k}: output weights must be {} row(s) of {}",
                    shape.outputs, shape.hidden
                )));
            }
            for (layer, rows) in [("hidden", &net.hidden), ("output", &net.output)] {
                for (r, row) in rows.iter().enumerate() {
                    if let Some(c) = row.iter().position(|w| !w.is_finite()) {
                        return Err(WeightsError::NonFinite(format!(
                            "network {k} {layer} weight [{r}][{c}]"
                        )));
                    }
                }
            }
        }
        if self.variant == NnVariant::State && self.version < 5 {
            return Err(WeightsError::Shape(format!(
                "a version {} file cannot hold the variant `state` (version 5 and later)",
                self.version
            )));
        }
        if let Some(l) = &self.learned {
            if self.version < 3 {
                return Err(WeightsError::Shape(format!(
                    "a version {} file cannot hold a learned correction (version 3 and later)",
                    self.version
                )));
            }
            l.validate()?;
        }
        if let Some(h) = &self.hysteresis {
            if self.version < 4 {
                return Err(WeightsError::Shape(format!(
                    "a version {} file cannot hold a hysteresis model (version 4 and later)",
                    self.version
                )));
            }
            h.validate()?;
        }
        let computed = self.compute_checksum();
        if computed != self.checksum {
            return Err(WeightsError::Checksum {
                stored: self.checksum.clone(),
                computed,
            });
        }
        self.check_bounds()
    }

    /// The physical bounds of the module docs.
    fn check_bounds(&self) -> Result<(), WeightsError> {
        for (what, v) in [
            ("training.elapsed_s", self.training.elapsed_s),
            ("training.last_sse[0]", self.training.last_sse[0]),
            ("training.last_sse[1]", self.training.last_sse[1]),
        ] {
            if v < 0.0 {
                return Err(WeightsError::OutOfBounds(format!(
                    "{what} = {v} is negative"
                )));
            }
        }
        for (k, net) in self.nets.iter().enumerate() {
            for (j, row) in net.hidden.iter().enumerate() {
                if let Some(i) = row.iter().position(|w| w.abs() > MAX_HIDDEN_WEIGHT) {
                    return Err(WeightsError::OutOfBounds(format!(
                        "network {k} hidden weight [{j}][{i}] = {:e} exceeds ±{MAX_HIDDEN_WEIGHT:e}",
                        row[i]
                    )));
                }
            }
            for (l, row) in net.output.iter().enumerate() {
                let span = OUTPUT_GAIN * row.iter().map(|w| w.abs()).sum::<f64>();
                if span > MAX_OUTPUT_SPAN_DUTY {
                    return Err(WeightsError::OutOfBounds(format!(
                        "network {k} output {l} could reach |NN| = {span:e} duty (0.1 · Σ|wL|), \
                         beyond {MAX_OUTPUT_SPAN_DUTY} (the output is a duty correction, \
                         clipped to ±{MAX_OUTPUT_DUTY})"
                    )));
                }
            }
        }
        Ok(())
    }

    /// The checksum of the content as its version computes it (see the module docs for what
    /// it covers).
    pub fn compute_checksum(&self) -> String {
        match self.version {
            1 => self.checksum_v1(),
            2 => format!("fnv1a64:{:016x}", self.hash_v2().0),
            3 => {
                let mut h = self.hash_v2();
                LearnedDoc::hash_into(self.learned.as_ref(), &mut h);
                format!("fnv1a64:{:016x}", h.0)
            }
            _ => {
                let mut h = self.hash_v2();
                LearnedDoc::hash_into(self.learned.as_ref(), &mut h);
                HysteresisDoc::hash_into(self.hysteresis.as_ref(), &mut h);
                format!("fnv1a64:{:016x}", h.0)
            }
        }
    }

    /// Version 2 and later: every field of version 2, in file order (version 3 goes on with
    /// the `learned` section).
    fn hash_v2(&self) -> Fnv1a64 {
        let mut h = Fnv1a64::new();
        h.str(&self.format);
        h.u64(u64::from(self.version));
        h.str(self.variant.as_str());
        h.u64(self.hidden as u64);
        h.u64(u64::from(self.bias));
        h.str(turning_name(self.turning));
        h.f64(self.reversal_blend_n);
        h.f64(self.output_gain);
        for axis in 0..AXES {
            h.f64(self.normalization.min_um[axis]);
            h.f64(self.normalization.max_um[axis]);
        }
        h.f64(self.learning_rate);
        h.u64(u64::from(self.trained));
        for axis in 0..AXES {
            h.u64(self.training.updates[axis]);
        }
        h.f64(self.training.elapsed_s);
        for axis in 0..AXES {
            h.f64(self.training.last_sse[axis]);
        }
        h.u64(self.nets.len() as u64);
        for net in &self.nets {
            for names in [&net.axes, &net.inputs] {
                h.u64(names.len() as u64);
                for name in names {
                    h.str(name);
                }
            }
            for rows in [&net.hidden, &net.output] {
                h.u64(rows.len() as u64);
                for row in rows {
                    h.u64(row.len() as u64);
                    for &w in row {
                        h.f64(w);
                    }
                }
            }
        }
        h
    }

    /// Version 1: what changes what the networks compute (kept to verify version 1 files).
    fn checksum_v1(&self) -> String {
        let mut h = Fnv1a64::new();
        h.bytes(FORMAT.as_bytes());
        h.u64(u64::from(self.version));
        h.bytes(self.variant.as_str().as_bytes());
        h.u64(self.hidden as u64);
        h.u64(u64::from(self.bias));
        h.bytes(turning_name(self.turning).as_bytes());
        h.f64(self.reversal_blend_n);
        h.f64(self.output_gain);
        for axis in 0..AXES {
            h.f64(self.normalization.min_um[axis]);
            h.f64(self.normalization.max_um[axis]);
        }
        h.u64(self.nets.len() as u64);
        for net in &self.nets {
            for rows in [&net.hidden, &net.output] {
                h.u64(rows.len() as u64);
                for row in rows {
                    h.u64(row.len() as u64);
                    for &w in row {
                        h.f64(w);
                    }
                }
            }
        }
        format!("fnv1a64:{:016x}", h.0)
    }

    /// The file describing `weights` (the compensator and the learned correction).
    pub fn from_weights(weights: &crate::stage::Weights, workspace: &Workspace) -> WeightsFile {
        WeightsFile::from_compensator(&weights.compensator, workspace)
            .with_learned(weights.learned.as_ref())
            .with_hysteresis(weights.hysteresis.as_ref())
    }

    /// The compensator, the learned correction and the hysteresis model the file describes
    /// (validates first).
    pub fn into_weights(self) -> Result<crate::stage::Weights, WeightsError> {
        let learned = self.learned()?;
        let hysteresis = self.hysteresis()?;
        Ok(crate::stage::Weights {
            compensator: self.into_compensator()?,
            learned,
            hysteresis,
        })
    }

    /// The compensator the file describes (validates first).
    pub fn into_compensator(self) -> Result<Compensator, WeightsError> {
        self.validate()?;
        let shape = self.shape();
        let mut nets = Vec::with_capacity(self.nets.len());
        for (k, nw) in self.nets.iter().enumerate() {
            let hidden: Vec<f64> = nw.hidden.iter().flatten().copied().collect();
            let output: Vec<f64> = nw.output.iter().flatten().copied().collect();
            let net = Net::from_weights(shape, &hidden, &output)
                .ok_or_else(|| WeightsError::Shape(format!("network {k} does not fit")))?;
            nets.push(net);
        }
        Compensator::from_parts(self.nn_config(), &nets, self.trained, self.training)
            .ok_or_else(|| WeightsError::Shape("networks do not match the variant".into()))
    }
}

pub mod hysteresis;
pub mod learned;
pub use hysteresis::HysteresisDoc;
pub use learned::LearnedDoc;

#[cfg(test)]
mod tests;
