//! The typed parameters of each command and their checks beyond types (finiteness,
//! positivity, bounds). Range checks that depend on the stage (the workspace) are the
//! stage's own.

use crate::values::{Axes, AxisName, Mode, NnVariant};
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// Semantic checks of parameters beyond their types (finiteness, positivity). Range checks
/// that depend on the stage (workspace) are done by the stage itself.
pub trait Validate {
    /// `Err(message)` names the offending field.
    fn validate(&self) -> Result<(), String>;
}

fn finite(name: &str, v: f64) -> Result<(), String> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(format!("`{name}` must be a finite number"))
    }
}

fn positive(name: &str, v: f64) -> Result<(), String> {
    finite(name, v)?;
    if v > 0.0 {
        Ok(())
    } else {
        Err(format!("`{name}` must be > 0, got {v}"))
    }
}

/// Parameters of commands that take none: any member besides `id` and `cmd` is refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoParams {}

impl Validate for NoParams {
    fn validate(&self) -> Result<(), String> {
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
    fn validate(&self) -> Result<(), String> {
        Ok(())
    }
}

/// Default position tolerance for `move` with `wait`, µm: two encoder counts (0.061 µm each).
pub const DEFAULT_TOLERANCE_UM: f64 = 0.122;

/// Default time limit of a waiting `move`, s.
pub const DEFAULT_MOVE_TIMEOUT_S: f64 = 5.0;

/// Longest time any waiting command may ask for, s (one hour).
pub const MAX_WAIT_S: f64 = 3600.0;

/// `move` parameters: absolute targets, one axis or both.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MoveParams {
    /// Target of X in µm; absent = X keeps its reference.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub x_um: Option<f64>,
    /// Target of Y in µm; absent = Y keeps its reference.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub y_um: Option<f64>,
    /// Answer only when the moved axes are within `tolerance_um` of their targets (or at
    /// `timeout_s`); otherwise answer as soon as the move is queued.
    #[serde(default)]
    pub wait: bool,
    /// On-target tolerance for `wait`, µm (default [`DEFAULT_TOLERANCE_UM`]).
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
            wait: false,
            tolerance_um: None,
            timeout_s: None,
        }
    }

    /// The same move, answered when the moved axes are within `tolerance_um` of their
    /// targets or after `timeout_s`.
    pub fn waiting(self, tolerance_um: f64, timeout_s: f64) -> MoveParams {
        MoveParams {
            wait: true,
            tolerance_um: Some(tolerance_um),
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
    fn validate(&self) -> Result<(), String> {
        if self.x_um.is_none() && self.y_um.is_none() {
            return Err("give `x_um`, `y_um` or both".into());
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
        if let Some(t) = self.timeout_s {
            positive("timeout_s", t)?;
            if t > MAX_WAIT_S {
                return Err(format!("`timeout_s` must be at most {MAX_WAIT_S}"));
            }
        }
        if !self.wait && (self.tolerance_um.is_some() || self.timeout_s.is_some()) {
            return Err("`tolerance_um` and `timeout_s` need `\"wait\": true`".into());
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
    fn validate(&self) -> Result<(), String> {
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
    fn validate(&self) -> Result<(), String> {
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
    fn validate(&self) -> Result<(), String> {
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
    fn validate(&self) -> Result<(), String> {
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
                let r = self.radius_um.ok_or("a circle needs `radius_um`")?;
                positive("radius_um", r)?;
                if self.amplitude_um.is_some() {
                    return Err("a circle takes `radius_um`, not `amplitude_um`".into());
                }
                if self.axes.is_some() {
                    return Err("a circle always moves both axes; drop `axes`".into());
                }
            }
            TrackShape::Sine => {
                let a = self.amplitude_um.ok_or("a sine needs `amplitude_um`")?;
                positive("amplitude_um", a)?;
                if self.radius_um.is_some() {
                    return Err("a sine takes `amplitude_um`, not `radius_um`".into());
                }
                if let Some(list) = &self.axes {
                    if list.is_empty() {
                        return Err("`axes` must name at least one axis".into());
                    }
                }
            }
        }
        let d = self.duration_s();
        if !(d.is_finite() && d <= MAX_TRACK_S) {
            return Err(format!(
                "the trajectory lasts {d} s; at most {MAX_TRACK_S} s (cycles / frequency_hz)"
            ));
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
    fn validate(&self) -> Result<(), String> {
        positive("budget_s", self.budget_s)?;
        if self.budget_s > MAX_TRAIN_BUDGET_S {
            return Err(format!("`budget_s` must be at most {MAX_TRAIN_BUDGET_S}"));
        }
        if let Some(list) = &self.axes {
            if list.is_empty() {
                return Err("`axes` must name at least one axis".into());
            }
        }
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
    fn validate(&self) -> Result<(), String> {
        if self.weights.is_object() {
            Ok(())
        } else {
            Err("`weights` must be a JSON object (a weights document)".into())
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
    fn validate(&self) -> Result<(), String> {
        validate_file_name(&self.name)?;
        if self.decimation == Some(0) {
            return Err("`decimation` must be >= 1".into());
        }
        Ok(())
    }
}

/// Checks a client-given file name: no path separators, no `..`, no hidden names, a small
/// character set. The daemon never opens a path a client names; it only joins such a name to
/// its own directory.
pub fn validate_file_name(name: &str) -> Result<(), String> {
    if name.is_empty() {
        return Err("`name` must not be empty".into());
    }
    if name.len() > MAX_RECORD_NAME_BYTES {
        return Err(format!(
            "`name` is longer than {MAX_RECORD_NAME_BYTES} bytes"
        ));
    }
    if name.starts_with('.') {
        return Err("`name` must not start with `.`".into());
    }
    if let Some(c) = name
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.')))
    {
        return Err(format!(
            "`name` may only contain ASCII letters, digits, `-`, `_` and `.`; found {c:?} (it is a file name in the daemon's record directory, not a path)"
        ));
    }
    Ok(())
}

/// Default time limit of a waiting `calibrate`, s.
pub const DEFAULT_CALIBRATE_TIMEOUT_S: f64 = 60.0;

/// `calibrate` parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrateParams {
    /// `true` (default): answer when calibration is done, with the measured pairs; `false`:
    /// answer at once, a `calibration_done` event follows.
    #[serde(default = "default_true")]
    pub wait: bool,
    /// Time limit for `wait`, s (default [`DEFAULT_CALIBRATE_TIMEOUT_S`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timeout_s: Option<f64>,
}

impl Default for CalibrateParams {
    fn default() -> Self {
        CalibrateParams {
            wait: true,
            timeout_s: None,
        }
    }
}

impl Validate for CalibrateParams {
    fn validate(&self) -> Result<(), String> {
        if let Some(t) = self.timeout_s {
            positive("timeout_s", t)?;
            if t > MAX_WAIT_S {
                return Err(format!("`timeout_s` must be at most {MAX_WAIT_S}"));
            }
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
    fn validate(&self) -> Result<(), String> {
        positive("rate_hz", self.rate_hz)?;
        let (lo, hi) = SUBSCRIBE_RATE_HZ;
        if self.rate_hz < lo || self.rate_hz > hi {
            return Err(format!("`rate_hz` must be within [{lo}, {hi}]"));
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
