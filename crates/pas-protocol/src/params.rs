//! The typed parameters of each command and their checks beyond types (finiteness,
//! positivity, bounds), with the typed error of those checks ([`ParamError`]). Range checks
//! that depend on the stage (the workspace) are the stage's own.

use crate::values::{Axes, AxisName, Mode, NnVariant};
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// Semantic checks of parameters beyond their types (finiteness, positivity). Range checks
/// that depend on the stage (workspace) are done by the stage itself.
pub trait Validate {
    /// The error names the offending field.
    fn validate(&self) -> Result<(), ParamError>;
}

/// Why a command's parameters were refused (answered as `bad_request`, with this message
/// after "bad parameters for `<cmd>`: "). Each message names the offending field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParamError {
    /// A number is NaN or infinite.
    #[error("`{0}` must be a finite number")]
    NotFinite(&'static str),
    /// A number that must be above 0 is not.
    #[error("`{field}` must be > 0, got {value}")]
    NotPositive {
        /// The field.
        field: &'static str,
        /// The value given.
        value: f64,
    },
    /// A number is above its largest allowed value.
    #[error("`{field}` must be at most {max}")]
    AboveMax {
        /// The field.
        field: &'static str,
        /// The largest allowed value.
        max: f64,
    },
    /// A number is outside its interval.
    #[error("`{field}` must be within [{min}, {max}]")]
    OutsideBounds {
        /// The field.
        field: &'static str,
        /// The smallest allowed value.
        min: f64,
        /// The largest allowed value.
        max: f64,
    },
    /// A `move` names no axis.
    #[error("give `x_um`, `y_um` or both")]
    NoTarget,
    /// `tolerance_um` or `timeout_s` without `wait`.
    #[error("`tolerance_um` and `timeout_s` need `\"wait\": true`")]
    NeedsWait,
    /// A trajectory shape without the field that sizes it.
    #[error("a {shape} needs `{field}`")]
    ShapeNeeds {
        /// `circle` or `sine`.
        shape: &'static str,
        /// The missing field.
        field: &'static str,
    },
    /// A trajectory shape given the other shape's size field.
    #[error("a {shape} takes `{takes}`, not `{given}`")]
    ShapeTakes {
        /// `circle` or `sine`.
        shape: &'static str,
        /// The field this shape takes.
        takes: &'static str,
        /// The field given instead.
        given: &'static str,
    },
    /// `axes` given for a circle.
    #[error("a circle always moves both axes; drop `axes`")]
    CircleAxes,
    /// An empty `axes` list.
    #[error("`axes` must name at least one axis")]
    NoAxes,
    /// `calibrate` with `hysteresis` but not `wait`.
    #[error("`hysteresis` needs `\"wait\": true` (the daemon fits the model when the sweep ends)")]
    HysteresisNeedsWait,
    /// `calibrate` with `axes` but not `hysteresis`.
    #[error("`axes` is for `\"hysteresis\": true`; the LFFC calibration measures both axes")]
    AxesNeedHysteresis,
    /// `learn` and `learned` together.
    #[error("learn (refine a correction) and learned (apply one unchanged) exclude each other")]
    LearnAndLearned,
    /// A trajectory longer than [`MAX_TRACK_S`].
    #[error("the trajectory lasts {0} s; at most {MAX_TRACK_S} s (cycles / frequency_hz)")]
    TrackTooLong(f64),
    /// A scan whose lines last longer than [`MAX_TRACK_S`].
    #[error(
        "the scan's {lines} lines at {line_rate_hz} lines/s last {}; at most {MAX_TRACK_S} s: at least {} lines/s for {lines} lines",
        format_duration_s(f64::from(*lines) / line_rate_hz),
        f64::from(*lines) / MAX_TRACK_S
    )]
    ScanTooLong {
        /// Number of lines.
        lines: u32,
        /// Lines per second.
        line_rate_hz: f64,
    },
    /// A learning scan whose frames together last longer than [`MAX_TRACK_S`].
    #[error(
        "the scan's {frames} frames of {lines} lines at {line_rate_hz} lines/s last {}; at most {MAX_TRACK_S} s: at most {} frames at this rate",
        format_duration_s(f64::from(*frames) * f64::from(*lines) / line_rate_hz),
        (MAX_TRACK_S * line_rate_hz / f64::from(*lines)).floor()
    )]
    ScanFramesTooLong {
        /// Frames asked for.
        frames: u32,
        /// Lines per frame.
        lines: u32,
        /// Lines per second.
        line_rate_hz: f64,
    },
    /// `weights` is not a JSON object.
    #[error("`weights` must be a JSON object (a weights document)")]
    WeightsNotObject,
    /// `decimation` is 0.
    #[error("`decimation` must be >= 1")]
    ZeroDecimation,
    /// An empty file name.
    #[error("`name` must not be empty")]
    EmptyName,
    /// A file name longer than [`MAX_RECORD_NAME_BYTES`].
    #[error("`name` is longer than {MAX_RECORD_NAME_BYTES} bytes")]
    NameTooLong,
    /// A hidden file name.
    #[error("`name` must not start with `.`")]
    HiddenName,
    /// A character outside the file-name set.
    #[error(
        "`name` may only contain ASCII letters, digits, `-`, `_` and `.`; found {0:?} (it is a file name in the daemon's record directory, not a path)"
    )]
    NameCharacter(char),
    /// A `wave`'s waveform without a field its shape needs, or with one it does not take
    /// ([`crate::wave`]); the message names the axis and the field.
    #[error("{0}")]
    Wave(String),
}

/// `d` seconds for a message: "12.5 s", or in scientific notation when huge.
fn format_duration_s(d: f64) -> String {
    if d < 1e9 {
        format!("{d} s")
    } else {
        format!("{d:.3e} s")
    }
}

pub(crate) fn finite(field: &'static str, v: f64) -> Result<(), ParamError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(ParamError::NotFinite(field))
    }
}

pub(crate) fn positive(field: &'static str, v: f64) -> Result<(), ParamError> {
    finite(field, v)?;
    if v > 0.0 {
        Ok(())
    } else {
        Err(ParamError::NotPositive { field, value: v })
    }
}

pub(crate) fn at_most(field: &'static str, v: f64, max: f64) -> Result<(), ParamError> {
    if v > max {
        Err(ParamError::AboveMax { field, max })
    } else {
        Ok(())
    }
}

/// A waiting command's optional `timeout_s`: positive, at most [`MAX_WAIT_S`].
pub(crate) fn wait_limit(timeout_s: Option<f64>) -> Result<(), ParamError> {
    if let Some(t) = timeout_s {
        positive("timeout_s", t)?;
        at_most("timeout_s", t, MAX_WAIT_S)?;
    }
    Ok(())
}

/// An optional axis list: absent (both axes) or naming at least one.
pub(crate) fn some_axes(axes: &Option<Vec<AxisName>>) -> Result<(), ParamError> {
    if axes.as_ref().is_some_and(|list| list.is_empty()) {
        return Err(ParamError::NoAxes);
    }
    Ok(())
}

/// Parameters of commands that take none: any member besides `id` and `cmd` is refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoParams {}

impl Validate for NoParams {
    fn validate(&self) -> Result<(), ParamError> {
        Ok(())
    }
}

/// `auth` parameters.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AuthParams {
    /// The daemon's token (the contents of its `--token-file`, trimmed).
    pub token: String,
}

impl Validate for AuthParams {
    fn validate(&self) -> Result<(), ParamError> {
        Ok(())
    }
}

/// Default time limit of a waiting `move`, s.
pub const DEFAULT_MOVE_TIMEOUT_S: f64 = 5.0;

/// Longest time any waiting command may ask for, s (one hour).
pub const MAX_WAIT_S: f64 = 3600.0;

/// `move` parameters: absolute targets (or, with `relative`, displacements), one axis or
/// both.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MoveParams {
    /// Target of X in µm (with `relative`: its displacement); absent = X keeps its reference
    /// (with `relative`: its target).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub x_um: Option<f64>,
    /// Target of Y in µm (with `relative`: its displacement); absent = Y keeps its reference
    /// (with `relative`: its target).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub y_um: Option<f64>,
    /// `x_um` / `y_um` are displacements from the current target (the target of a move in
    /// progress, else the held reference), resolved by the stage in the tick that applies
    /// the move; a target outside the workspace is refused with the absolute target named.
    #[serde(default, skip_serializing_if = "is_false")]
    pub relative: bool,
    /// Answer only when the moved axes are within `tolerance_um` of their targets (or at
    /// `timeout_s`); otherwise answer as soon as the move is queued.
    #[serde(default)]
    pub wait: bool,
    /// On-target tolerance for `wait`, µm (default: the daemon's on-target window, two
    /// counts of its plant's position resolution unless configured — 0.122 µm on the
    /// default stage).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tolerance_um: Option<f64>,
    /// Time limit for `wait`, s (default [`DEFAULT_MOVE_TIMEOUT_S`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timeout_s: Option<f64>,
}

impl MoveParams {
    /// A move to `target_um` (an axis given `None` keeps its reference), answered at once.
    pub fn to(target_um: Axes<Option<f64>>) -> MoveParams {
        MoveParams {
            x_um: target_um[0],
            y_um: target_um[1],
            relative: false,
            wait: false,
            tolerance_um: None,
            timeout_s: None,
        }
    }

    /// A move by `delta_um` from the current target (an axis given `None` keeps its
    /// target), answered at once.
    pub fn by(delta_um: Axes<Option<f64>>) -> MoveParams {
        MoveParams {
            relative: true,
            ..MoveParams::to(delta_um)
        }
    }

    /// The same move, answered when the moved axes are within `tolerance_um` of their
    /// targets or after `timeout_s`.
    pub fn waiting(self, tolerance_um: impl Into<Option<f64>>, timeout_s: f64) -> MoveParams {
        MoveParams {
            wait: true,
            tolerance_um: tolerance_um.into(),
            timeout_s: Some(timeout_s),
            ..self
        }
    }

    /// The targets per axis.
    pub fn target_um(&self) -> Axes<Option<f64>> {
        [self.x_um, self.y_um]
    }
}

impl Validate for MoveParams {
    fn validate(&self) -> Result<(), ParamError> {
        if self.x_um.is_none() && self.y_um.is_none() {
            return Err(ParamError::NoTarget);
        }
        if let Some(x) = self.x_um {
            finite("x_um", x)?;
        }
        if let Some(y) = self.y_um {
            finite("y_um", y)?;
        }
        if let Some(t) = self.tolerance_um {
            positive("tolerance_um", t)?;
        }
        wait_limit(self.timeout_s)?;
        if !self.wait && (self.tolerance_um.is_some() || self.timeout_s.is_some()) {
            return Err(ParamError::NeedsWait);
        }
        Ok(())
    }
}

/// `drive` parameters: open-loop duties of both axes; turns the servo off.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DriveParams {
    /// Duty per axis `[x, y]`, each in [0, 1] (checked by the stage: `out_of_range`).
    pub duty: [f64; 2],
}

impl Validate for DriveParams {
    fn validate(&self) -> Result<(), ParamError> {
        finite("duty[0]", self.duty[0])?;
        finite("duty[1]", self.duty[1])
    }
}

/// `mode` parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModeParams {
    /// `open`, `lffc`, `lffc-nn`, `pi`, `pi-lffc` or `pi-nn`.
    pub mode: Mode,
}

impl Validate for ModeParams {
    fn validate(&self) -> Result<(), ParamError> {
        Ok(())
    }
}

/// `servo` parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServoParams {
    /// `true` = closed loop per the mode, `false` = safe state.
    pub on: bool,
}

impl Validate for ServoParams {
    fn validate(&self) -> Result<(), ParamError> {
        Ok(())
    }
}

/// Shape of a `track` trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrackShape {
    /// Both axes on a circle: X = cx + r·cos, Y = cy + r·sin.
    Circle,
    /// A sine on the chosen axes: center + amplitude·sin.
    Sine,
}

/// Longest trajectory `track` accepts, s (ten minutes).
pub const MAX_TRACK_S: f64 = 600.0;

/// `track` parameters. A circle needs `radius_um`; a sine needs `amplitude_um`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackParams {
    /// `circle` or `sine`.
    pub shape: TrackShape,
    /// Center per axis `[x, y]`, µm; default: the workspace center.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub center_um: Option<[f64; 2]>,
    /// Circle radius, µm (circle only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub radius_um: Option<f64>,
    /// Sine amplitude, µm (sine only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub amplitude_um: Option<f64>,
    /// Frequency, Hz.
    pub frequency_hz: f64,
    /// Number of periods (default 1; fractions allowed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cycles: Option<f64>,
    /// Sine only: the axes that move (default both); the others hold their reference.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axes: Option<Vec<AxisName>>,
    /// `true` (default): answer at the end with the errors; `false`: answer at once, a
    /// `track_done` event follows.
    #[serde(default = "default_true")]
    pub wait: bool,
    /// Learn a per-phase correction of this trajectory while it runs (iterative learning:
    /// a `learn_cycle` event per period; the daemon keeps the correction). Needs a mode with
    /// the PI.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub learn: bool,
    /// Apply the correction learned before for this trajectory (same shape, size, centre,
    /// frequency and mode) without changing it; refused if there is none for it.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub learned: bool,
}

fn is_false(b: &bool) -> bool {
    !*b
}

fn default_true() -> bool {
    true
}

impl TrackParams {
    /// Number of periods.
    pub fn cycles(&self) -> f64 {
        self.cycles.unwrap_or(1.0)
    }

    /// Duration of the trajectory, s.
    pub fn duration_s(&self) -> f64 {
        self.cycles() / self.frequency_hz
    }
}

impl Validate for TrackParams {
    fn validate(&self) -> Result<(), ParamError> {
        positive("frequency_hz", self.frequency_hz)?;
        if let Some(c) = self.cycles {
            positive("cycles", c)?;
        }
        if let Some(c) = self.center_um {
            finite("center_um[0]", c[0])?;
            finite("center_um[1]", c[1])?;
        }
        match self.shape {
            TrackShape::Circle => {
                let r = self.radius_um.ok_or(ParamError::ShapeNeeds {
                    shape: "circle",
                    field: "radius_um",
                })?;
                positive("radius_um", r)?;
                if self.amplitude_um.is_some() {
                    return Err(ParamError::ShapeTakes {
                        shape: "circle",
                        takes: "radius_um",
                        given: "amplitude_um",
                    });
                }
                if self.axes.is_some() {
                    return Err(ParamError::CircleAxes);
                }
            }
            TrackShape::Sine => {
                let a = self.amplitude_um.ok_or(ParamError::ShapeNeeds {
                    shape: "sine",
                    field: "amplitude_um",
                })?;
                positive("amplitude_um", a)?;
                if self.radius_um.is_some() {
                    return Err(ParamError::ShapeTakes {
                        shape: "sine",
                        takes: "amplitude_um",
                        given: "radius_um",
                    });
                }
                if self.axes.as_ref().is_some_and(|list| list.is_empty()) {
                    return Err(ParamError::NoAxes);
                }
            }
        }
        let d = self.duration_s();
        if !(d.is_finite() && d <= MAX_TRACK_S) {
            return Err(ParamError::TrackTooLong(d));
        }
        if self.learn && self.learned {
            return Err(ParamError::LearnAndLearned);
        }
        Ok(())
    }
}

/// Longest training budget `train` accepts, s (four hours).
pub const MAX_TRAIN_BUDGET_S: f64 = 4.0 * 3600.0;

/// `train` parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainParams {
    /// Time budget, s of plant time.
    pub budget_s: f64,
    /// Axes to train (default both).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axes: Option<Vec<AxisName>>,
    /// NN layout to train: `"two"` (one 2-input net per axis, eqs 6–7) or `"one"` (a single
    /// 4-input net, eq 5). Default: the layout in use. A layout other than the one in use
    /// starts from fresh, untrained weights (the result says `fresh_layout: true`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub variant: Option<NnVariant>,
}

impl Validate for TrainParams {
    fn validate(&self) -> Result<(), ParamError> {
        positive("budget_s", self.budget_s)?;
        at_most("budget_s", self.budget_s, MAX_TRAIN_BUDGET_S)?;
        some_axes(&self.axes)?;
        Ok(())
    }
}

/// `weights_put` parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WeightsPutParams {
    /// The weights document as `weights_get` returns it (validated by the daemon: version,
    /// shape, finiteness, checksum).
    pub weights: Value,
}

impl Validate for WeightsPutParams {
    fn validate(&self) -> Result<(), ParamError> {
        if self.weights.is_object() {
            Ok(())
        } else {
            Err(ParamError::WeightsNotObject)
        }
    }
}

/// Longest recording name, bytes.
pub const MAX_RECORD_NAME_BYTES: usize = 128;

/// `record_start` parameters.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordStartParams {
    /// File name inside the daemon's record directory: ASCII letters, digits, `-`, `_`, `.`,
    /// not starting with `.`; `.mcap` is appended unless present.
    pub name: String,
    /// Keep one sample in `decimation` (default 1: every tick).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decimation: Option<u32>,
}

impl RecordStartParams {
    /// The file name the recording gets (`name` with `.mcap` appended if missing).
    pub fn file_name(&self) -> String {
        if self.name.ends_with(".mcap") {
            self.name.clone()
        } else {
            format!("{}.mcap", self.name)
        }
    }
}

impl Validate for RecordStartParams {
    fn validate(&self) -> Result<(), ParamError> {
        validate_file_name(&self.name)?;
        if self.decimation == Some(0) {
            return Err(ParamError::ZeroDecimation);
        }
        Ok(())
    }
}

/// Checks a client-given file name: no path separators, no `..`, no hidden names, a small
/// character set. The daemon never opens a path a client names; it only joins such a name to
/// its own directory.
pub fn validate_file_name(name: &str) -> Result<(), ParamError> {
    if name.is_empty() {
        return Err(ParamError::EmptyName);
    }
    if name.len() > MAX_RECORD_NAME_BYTES {
        return Err(ParamError::NameTooLong);
    }
    if name.starts_with('.') {
        return Err(ParamError::HiddenName);
    }
    if let Some(c) = name
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.')))
    {
        return Err(ParamError::NameCharacter(c));
    }
    Ok(())
}

/// Default time limit of a waiting `calibrate`, s.
pub const DEFAULT_CALIBRATE_TIMEOUT_S: f64 = 60.0;

/// `calibrate` parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrateParams {
    /// `true` (default): answer when calibration is done, with the measured pairs; `false`:
    /// answer at once, a `calibration_done` event follows.
    #[serde(default = "default_true")]
    pub wait: bool,
    /// Time limit for `wait`, s (default [`DEFAULT_CALIBRATE_TIMEOUT_S`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timeout_s: Option<f64>,
    /// `true`: sweep the hysteresis and fit the inverse model of mode `pi-pim` instead of
    /// measuring the LFFC ([`crate::HysteresisResult`]; needs `wait`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub hysteresis: bool,
    /// With `hysteresis`: the axes to sweep and fit (default both; the other keeps its
    /// model).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axes: Option<Vec<AxisName>>,
}

impl Default for CalibrateParams {
    fn default() -> Self {
        CalibrateParams {
            wait: true,
            timeout_s: None,
            hysteresis: false,
            axes: None,
        }
    }
}

impl Validate for CalibrateParams {
    fn validate(&self) -> Result<(), ParamError> {
        wait_limit(self.timeout_s)?;
        some_axes(&self.axes)?;
        if self.hysteresis && !self.wait {
            return Err(ParamError::HysteresisNeedsWait);
        }
        if self.axes.is_some() && !self.hysteresis {
            return Err(ParamError::AxesNeedHysteresis);
        }
        Ok(())
    }
}

/// Lowest and highest status event rates, Hz.
pub const SUBSCRIBE_RATE_HZ: (f64, f64) = (0.1, 1000.0);

/// `subscribe` parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SubscribeParams {
    /// Status events per second, within [`SUBSCRIBE_RATE_HZ`].
    pub rate_hz: f64,
}

impl Validate for SubscribeParams {
    fn validate(&self) -> Result<(), ParamError> {
        positive("rate_hz", self.rate_hz)?;
        let (min, max) = SUBSCRIBE_RATE_HZ;
        if self.rate_hz < min || self.rate_hz > max {
            return Err(ParamError::OutsideBounds {
                field: "rate_hz",
                min,
                max,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_values_are_refused_by_validation() {
        let m = MoveParams::to([Some(f64::NAN), None]);
        assert!(m.validate().is_err());
        let d = DriveParams {
            duty: [0.5, f64::INFINITY],
        };
        assert!(d.validate().is_err());
    }

    #[test]
    fn move_builders() {
        let m = MoveParams::to([Some(3.0), None]).waiting(0.2, 4.0);
        assert!(m.wait && m.validate().is_ok());
        assert_eq!(m.target_um(), [Some(3.0), None]);
        assert_eq!((m.tolerance_um, m.timeout_s), (Some(0.2), Some(4.0)));
        assert!(MoveParams::to([None, None]).validate().is_err());
        let r = MoveParams::by([None, Some(-2.0)]);
        assert!(r.relative && !MoveParams::to([Some(1.0), None]).relative);
        assert!(MoveParams::by([None, None]).validate().is_err());
        let v = serde_json::to_value(r).unwrap();
        assert_eq!(
            v,
            serde_json::json!({"y_um": -2.0, "relative": true, "wait": false})
        );
        assert!(!serde_json::to_value(MoveParams::to([Some(1.0), None]))
            .unwrap()
            .as_object()
            .unwrap()
            .contains_key("relative"));
    }

    #[test]
    fn refusals_are_typed_and_their_messages_name_the_field() {
        let m = MoveParams::to([Some(1.0), None]).waiting(0.1, MAX_WAIT_S + 1.0);
        let e = m.validate().unwrap_err();
        assert_eq!(
            e,
            ParamError::AboveMax {
                field: "timeout_s",
                max: MAX_WAIT_S
            }
        );
        assert_eq!(e.to_string(), "`timeout_s` must be at most 3600");
        let mut m = MoveParams::to([Some(1.0), None]);
        m.tolerance_um = Some(0.1);
        assert_eq!(m.validate(), Err(ParamError::NeedsWait));
        let sine = TrackParams {
            shape: TrackShape::Sine,
            center_um: None,
            radius_um: Some(2.0),
            amplitude_um: Some(2.0),
            frequency_hz: 1.0,
            cycles: None,
            axes: None,
            wait: true,
            learn: false,
            learned: false,
        };
        let e = sine.validate().unwrap_err();
        assert_eq!(
            e,
            ParamError::ShapeTakes {
                shape: "sine",
                takes: "amplitude_um",
                given: "radius_um"
            }
        );
        assert_eq!(
            e.to_string(),
            "a sine takes `amplitude_um`, not `radius_um`"
        );
        let e = SubscribeParams { rate_hz: 0.01 }.validate().unwrap_err();
        assert!(matches!(
            e,
            ParamError::OutsideBounds {
                field: "rate_hz",
                ..
            }
        ));
        assert_eq!(e.to_string(), "`rate_hz` must be within [0.1, 1000]");
        let t = TrainParams {
            budget_s: -1.0,
            axes: Some(Vec::new()),
            variant: None,
        };
        assert_eq!(
            t.validate(),
            Err(ParamError::NotPositive {
                field: "budget_s",
                value: -1.0
            })
        );
        assert_eq!(
            validate_file_name("a b"),
            Err(ParamError::NameCharacter(' '))
        );
    }

    #[test]
    fn record_names_are_file_names() {
        assert!(validate_file_name("run-1_a.mcap").is_ok());
        for bad in [
            "",
            "../x",
            "a/b",
            "/etc/passwd",
            ".hidden",
            "a\\b",
            "é",
            "a b",
        ] {
            assert!(validate_file_name(bad).is_err(), "{bad}");
        }
    }
}
