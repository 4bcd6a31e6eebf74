//! The weights file: a versioned, self-describing JSON document holding a trained
//! [`Compensator`].
//!
//! A file names its format ([`FORMAT`]) and version ([`VERSION`]), the variant, the axes each
//! network serves, the shape (inputs, hidden size, bias), the output gain of eq (10), the
//! normalization ranges (the workspace the inputs were normalized over), the learning rate and
//! the statistics of the training, the weights themselves and a checksum.
//!
//! The checksum is FNV-1a 64 over a canonical binary encoding of everything that changes what
//! the networks compute: variant, shape, bias, turning-value source, reversal blend, the
//! normalization ranges and every weight as its
//! IEEE-754 bit pattern (little-endian), in file order. JSON numbers written by `serde_json`
//! round-trip exactly, so a file that was not edited always verifies, and a single changed digit
//! in any weight does not.
//!
//! [`WeightsFile::parse`] refuses — with a [`WeightsError`] that says why — anything that is
//! not valid JSON, not this format, another version, a wrong shape, a non-finite value, a bad
//! normalization range or a checksum mismatch. Refusing never touches the weights in use: the
//! caller only swaps compensators once a file has parsed.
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

use crate::compensator::{Compensator, NnConfig, NnVariant, TrainStats, TurningSource};
use crate::nn::{Net, NetShape, MAX_HIDDEN, OUTPUT_GAIN};
use crate::types::{Workspace, AXES};
use serde::{Deserialize, Serialize};

/// The `format` field of every weights file.
pub const FORMAT: &str = "pas-nn-weights";
/// The version this build writes and the only one it reads.
pub const VERSION: u32 = 1;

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
    #[error("unsupported weights file version {0}; this build reads version {VERSION}")]
    Version(u64),
    /// The declared shape and the weights disagree, or the shape is out of capacity.
    #[error("weights file has a bad shape: {0}")]
    Shape(String),
    /// A weight or a parameter is NaN or infinite.
    #[error("weights file contains a non-finite value in {0}")]
    NonFinite(String),
    /// The normalization ranges are not a usable workspace.
    #[error("weights file has a bad normalization range: {0}")]
    Normalization(String),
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
    /// Always [`VERSION`].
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
    };
    if bias {
        v.push("bias".into());
    }
    v
}

fn net_axes(variant: NnVariant, index: usize) -> Vec<String> {
    match variant {
        NnVariant::Two => vec![AXIS_NAMES[index].to_string()],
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
            checksum: String::new(),
        };
        file.checksum = file.compute_checksum();
        file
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
            Some(v) if v == u64::from(VERSION) => {}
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

    /// Checks format, version, shape, finiteness, normalization and checksum.
    pub fn validate(&self) -> Result<(), WeightsError> {
        if self.format != FORMAT {
            return Err(WeightsError::Format(self.format.clone()));
        }
        if self.version != VERSION {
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
        cfg.validate().map_err(WeightsError::Shape)?;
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
        let computed = self.compute_checksum();
        if computed != self.checksum {
            return Err(WeightsError::Checksum {
                stored: self.checksum.clone(),
                computed,
            });
        }
        Ok(())
    }

    /// The checksum of the content (see the module docs for what it covers).
    pub fn compute_checksum(&self) -> String {
        let mut h = Fnv1a64::new();
        h.bytes(FORMAT.as_bytes());
        h.u64(u64::from(self.version));
        h.bytes(self.variant.as_str().as_bytes());
        h.u64(self.hidden as u64);
        h.u64(u64::from(self.bias));
        h.bytes(match self.turning {
            TurningSource::Measured => b"measured",
            TurningSource::Reference => b"reference",
        });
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

#[cfg(test)]
mod tests {
    use super::*;

    fn trained(variant: NnVariant, bias: bool) -> Compensator {
        let cfg = NnConfig {
            variant,
            bias,
            hidden: 9,
            ..NnConfig::default()
        };
        let mut c = Compensator::new(&cfg, 11);
        for k in 0..20 {
            let r = [0.05 * k as f64, 1.0 - 0.04 * k as f64];
            c.learn(r, [0.3, 0.6], [0.1, -0.05], [true, true]);
        }
        c.stats_mut().elapsed_s = 12.5;
        c.stats_mut().last_sse = [0.25, 0.125];
        c
    }

    fn text() -> String {
        WeightsFile::from_compensator(&trained(NnVariant::Two, true), &Workspace::default())
            .to_json_string()
    }

    #[test]
    fn round_trip_all_variants() {
        for variant in [NnVariant::Two, NnVariant::One] {
            for bias in [false, true] {
                let c = trained(variant, bias);
                let ws = Workspace {
                    min_um: [1.0, 2.0],
                    max_um: [17.0, 19.5],
                };
                let text = WeightsFile::from_compensator(&c, &ws).to_json_string();
                let file = WeightsFile::parse(&text).unwrap();
                assert_eq!(file.workspace(), &ws);
                let back = file.into_compensator().unwrap();
                assert_eq!(back.config(), c.config());
                assert_eq!(back.nets(), c.nets());
                assert!(back.is_trained());
                assert_eq!(back.stats(), c.stats());
            }
        }
    }

    #[test]
    fn truncated_files_are_refused() {
        let t = text();
        for cut in [0, 1, t.len() / 3, t.len() / 2, t.len() - 2] {
            let e = WeightsFile::parse(&t[..cut]).unwrap_err();
            assert!(matches!(e, WeightsError::Json(_)), "cut {cut}: {e}");
        }
    }

    #[test]
    fn a_changed_weight_fails_the_checksum() {
        let mut v: serde_json::Value = serde_json::from_str(&text()).unwrap();
        let w = &mut v["nets"][1]["hidden"][3][1];
        *w = serde_json::json!(w.as_f64().unwrap() + 1e-9);
        let e = WeightsFile::from_value(v).unwrap_err();
        assert!(matches!(e, WeightsError::Checksum { .. }), "{e}");
    }

    #[test]
    fn a_corrupted_byte_is_refused() {
        // Flip one digit inside the weights region of the text.
        let t = text();
        let at = t.find("\"output\"").unwrap() + 20;
        let mut bytes = t.into_bytes();
        let pos = (at..bytes.len())
            .find(|&i| bytes[i].is_ascii_digit())
            .unwrap();
        bytes[pos] = if bytes[pos] == b'7' { b'3' } else { b'7' };
        let e = WeightsFile::parse(std::str::from_utf8(&bytes).unwrap()).unwrap_err();
        assert!(matches!(e, WeightsError::Checksum { .. }), "{e}");
    }

    #[test]
    fn a_changed_turning_source_fails_the_checksum() {
        let mut v: serde_json::Value = serde_json::from_str(&text()).unwrap();
        assert_eq!(v["turning"], "reference");
        v["turning"] = serde_json::json!("measured");
        assert!(matches!(
            WeightsFile::from_value(v).unwrap_err(),
            WeightsError::Checksum { .. }
        ));
    }

    #[test]
    fn bad_checksum_is_refused() {
        let mut v: serde_json::Value = serde_json::from_str(&text()).unwrap();
        v["checksum"] = serde_json::json!("fnv1a64:0000000000000000");
        assert!(matches!(
            WeightsFile::from_value(v).unwrap_err(),
            WeightsError::Checksum { .. }
        ));
    }

    #[test]
    fn wrong_shapes_are_refused() {
        let base: serde_json::Value = serde_json::from_str(&text()).unwrap();
        let mut cases = Vec::new();
        let mut v = base.clone();
        v["hidden"] = serde_json::json!(10);
        cases.push(v);
        let mut v = base.clone();
        v["nets"][0]["hidden"].as_array_mut().unwrap().pop();
        cases.push(v);
        let mut v = base.clone();
        v["nets"][0]["output"][0]
            .as_array_mut()
            .unwrap()
            .push(serde_json::json!(0.5));
        cases.push(v);
        let mut v = base.clone();
        v["nets"].as_array_mut().unwrap().pop();
        cases.push(v);
        let mut v = base.clone();
        v["bias"] = serde_json::json!(false);
        cases.push(v);
        let mut v = base.clone();
        v["variant"] = serde_json::json!("one");
        cases.push(v);
        let mut v = base.clone();
        v["hidden"] = serde_json::json!(MAX_HIDDEN + 1);
        cases.push(v);
        for (k, v) in cases.into_iter().enumerate() {
            let e = WeightsFile::from_value(v).unwrap_err();
            assert!(matches!(e, WeightsError::Shape(_)), "case {k}: {e}");
        }
    }

    #[test]
    fn non_finite_values_are_refused() {
        // JSON has no NaN literal; serde_json writes it as null, which is refused as a type
        // error, and a huge literal overflows to infinity on parse.
        let t = text();
        let at = t.find("\"hidden\": [").unwrap();
        let rest = &t[at..];
        let num_start = at + rest.find(|c: char| c == '-' || c.is_ascii_digit()).unwrap();
        let num_end = num_start + t[num_start..].find([',', '\n', ']']).unwrap();
        for bad in ["null", "NaN", "1e999"] {
            let edited = format!("{}{}{}", &t[..num_start], bad, &t[num_end..]);
            let e = WeightsFile::parse(&edited).unwrap_err();
            assert!(
                matches!(e, WeightsError::Json(_) | WeightsError::NonFinite(_)),
                "{bad}: {e}"
            );
        }
        // A file built in code with a NaN (not through JSON) is refused by name.
        let mut f = WeightsFile::parse(&t).unwrap();
        f.nets[0].output[0][2] = f64::NAN;
        assert!(matches!(
            f.validate().unwrap_err(),
            WeightsError::NonFinite(_)
        ));
        assert!(f.into_compensator().is_err());
    }

    #[test]
    fn other_formats_versions_and_ranges_are_refused() {
        let base: serde_json::Value = serde_json::from_str(&text()).unwrap();
        let mut v = base.clone();
        v["format"] = serde_json::json!("something-else");
        assert!(matches!(
            WeightsFile::from_value(v).unwrap_err(),
            WeightsError::Format(_)
        ));
        let mut v = base.clone();
        v["version"] = serde_json::json!(2);
        assert_eq!(
            WeightsFile::from_value(v).unwrap_err(),
            WeightsError::Version(2)
        );
        let mut v = base.clone();
        v["normalization"]["max_um"][1] = serde_json::json!(0.1);
        assert!(matches!(
            WeightsFile::from_value(v).unwrap_err(),
            WeightsError::Normalization(_)
        ));
        let mut v = base.clone();
        v["extra"] = serde_json::json!(1);
        assert!(matches!(
            WeightsFile::from_value(v).unwrap_err(),
            WeightsError::Json(_)
        ));
        assert!(matches!(
            WeightsFile::parse("[1,2]").unwrap_err(),
            WeightsError::Json(_)
        ));
    }
}
