//! The wire protocol shared by the daemon and every host client (`pas-cli`, tests, scripts):
//! the hello line, requests and their typed parameters, responses, event lines and the stable
//! error codes. `docs/protocol.md` is the prose version of this module.
//!
//! # Framing
//! Newline-delimited JSON over TCP: one JSON object per line, UTF-8, at most
//! [`MAX_LINE_BYTES`] bytes including the newline.
//!
//! - On connect the daemon sends one [`Hello`] line.
//! - A request is `{"id": <integer>, "cmd": "<name>", <parameters beside them>}`.
//! - Every request gets exactly one [`Response`] line with the same `id`: `{"id", "ok": true,
//!   "result": ...}` or `{"id", "ok": false, "error": {"code", "message"}}`. A line that cannot
//!   be parsed far enough to find its integer `id` gets a response with `"id": null`.
//! - Streams (status at a rate, training progress, faults...) arrive as event lines
//!   `{"event": "<name>", ...}`, interleaved with responses. An event line never has an `id`.
//!
//! # Strictness
//! A motion controller must never silently ignore a misspelled parameter: an unknown field, a
//! missing required field, a wrong type or a non-finite number is refused with
//! [`ErrorCode::BadRequest`] and nothing happens.

use pas_core::Workspace;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use std::fmt;

/// Protocol name in the hello line.
pub const PROTOCOL_NAME: &str = "pas";

/// Protocol version in the hello line. Bumped on any incompatible change of this module.
pub const PROTOCOL_VERSION: u32 = 1;

/// Longest accepted line in bytes, newline included. Large enough for a weights document of
/// the biggest network (32 hidden neurons, four inputs: a few hundred numbers), small enough
/// that a client cannot make the daemon buffer without bound.
pub const MAX_LINE_BYTES: usize = 64 * 1024;

/// Default TCP port of the daemon.
pub const DEFAULT_PORT: u16 = 7700;

/// Axis names on the wire, index 0 = X, 1 = Y.
pub const AXIS_NAMES: [&str; 2] = ["x", "y"];

/// Request id: any JSON integer that fits an `i64`.
pub type RequestId = i64;

// ---------------------------------------------------------------------------------------------
// Hello
// ---------------------------------------------------------------------------------------------

/// First line the daemon sends on every connection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    /// Always [`PROTOCOL_NAME`].
    pub protocol: String,
    /// [`PROTOCOL_VERSION`] of the daemon.
    pub protocol_version: u32,
    /// Version of the `pas-daemon` package.
    pub daemon_version: String,
    /// Axis names, `["x", "y"]`.
    pub axes: Vec<String>,
    /// The positions `move` accepts.
    pub workspace: Workspace,
    /// Control loop rate.
    pub rate_hz: f64,
    /// Whether an `auth` request must come first.
    pub auth_required: bool,
}

// ---------------------------------------------------------------------------------------------
// Error codes and responses
// ---------------------------------------------------------------------------------------------

/// Stable machine-readable error codes. The wire string of each is its snake_case name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// The line or its parameters are malformed: not UTF-8, not JSON, unknown field, wrong
    /// type, non-finite number, value outside its documented domain.
    BadRequest,
    /// `cmd` names no command.
    UnknownCommand,
    /// A target outside the workspace, a duty outside [0, 1], a rate outside its bounds.
    OutOfRange,
    /// Another connection holds the control lease, or the stage is busy (training,
    /// calibrating), or the daemon has no room for another client.
    Busy,
    /// A fault is latched; `reset` clears it.
    Fault,
    /// The command needs trained NN weights.
    NotTrained,
    /// A file operation of the daemon failed (recording, saving weights).
    Io,
    /// Authentication is required first, or the token is wrong.
    Unauthorized,
    /// The line is longer than [`MAX_LINE_BYTES`].
    TooLarge,
    /// The daemon is shutting down and no longer takes commands.
    ShuttingDown,
    /// A bug or an unexpected condition inside the daemon.
    Internal,
    /// A code this client version does not know (a newer daemon). Never sent by this daemon.
    #[serde(other)]
    Unknown,
}

impl ErrorCode {
    /// Every code the daemon can send.
    pub const ALL: [ErrorCode; 11] = [
        ErrorCode::BadRequest,
        ErrorCode::UnknownCommand,
        ErrorCode::OutOfRange,
        ErrorCode::Busy,
        ErrorCode::Fault,
        ErrorCode::NotTrained,
        ErrorCode::Io,
        ErrorCode::Unauthorized,
        ErrorCode::TooLarge,
        ErrorCode::ShuttingDown,
        ErrorCode::Internal,
    ];

    /// The wire string.
    pub const fn as_str(self) -> &'static str {
        match self {
            ErrorCode::BadRequest => "bad_request",
            ErrorCode::UnknownCommand => "unknown_command",
            ErrorCode::OutOfRange => "out_of_range",
            ErrorCode::Busy => "busy",
            ErrorCode::Fault => "fault",
            ErrorCode::NotTrained => "not_trained",
            ErrorCode::Io => "io",
            ErrorCode::Unauthorized => "unauthorized",
            ErrorCode::TooLarge => "too_large",
            ErrorCode::ShuttingDown => "shutting_down",
            ErrorCode::Internal => "internal",
            ErrorCode::Unknown => "unknown",
        }
    }

    /// The code for a wire string, `None` if unknown.
    pub fn from_wire(s: &str) -> Option<ErrorCode> {
        ErrorCode::ALL.iter().copied().find(|c| c.as_str() == s)
    }
}

impl fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The `error` member of a failed response.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ErrorBody {
    /// Stable code to match on.
    pub code: ErrorCode,
    /// Human-readable explanation naming the offending field or value.
    pub message: String,
}

impl ErrorBody {
    /// A new error body.
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        ErrorBody {
            code,
            message: message.into(),
        }
    }
}

impl fmt::Display for ErrorBody {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.code, self.message)
    }
}

/// One response line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Response {
    /// The request's id; `null` when the line was too broken to find it.
    pub id: Option<RequestId>,
    /// Whether the command succeeded.
    pub ok: bool,
    /// The result of a successful command.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub result: Option<Value>,
    /// The error of a failed command.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<ErrorBody>,
}

impl Response {
    /// A successful response.
    pub fn ok(id: RequestId, result: Value) -> Self {
        Response {
            id: Some(id),
            ok: true,
            result: Some(result),
            error: None,
        }
    }

    /// A failed response.
    pub fn err(id: Option<RequestId>, error: ErrorBody) -> Self {
        Response {
            id,
            ok: false,
            result: None,
            error: Some(error),
        }
    }

    /// The line to send, without the newline.
    pub fn to_line(&self) -> String {
        serde_json::to_string(self).expect("a response always serializes")
    }
}

// ---------------------------------------------------------------------------------------------
// Requests
// ---------------------------------------------------------------------------------------------

/// A parsed, type-checked request.
#[derive(Debug, Clone, PartialEq)]
pub struct Request {
    /// The id to answer with.
    pub id: RequestId,
    /// The command and its parameters.
    pub command: Command,
}

/// A request line that could not be turned into a [`Request`]: the response to send.
#[derive(Debug, Clone, PartialEq)]
pub struct ParseFailure {
    /// The id if it could be read, else `None` (answered with `"id": null`).
    pub id: Option<RequestId>,
    /// What was wrong.
    pub error: ErrorBody,
}

impl ParseFailure {
    fn bad(id: Option<RequestId>, message: impl Into<String>) -> Self {
        ParseFailure {
            id,
            error: ErrorBody::new(ErrorCode::BadRequest, message),
        }
    }

    /// The response to send.
    pub fn response(&self) -> Response {
        Response::err(self.id, self.error.clone())
    }
}

/// Every command with its typed parameters.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// `auth {token}` — authenticate the connection.
    Auth(AuthParams),
    /// `status {}` — the stage, loop, recorder and lease state.
    Status,
    /// `move {x_um?, y_um?, wait?, tolerance_um?, timeout_s?}` — absolute point-to-point move.
    Move(MoveParams),
    /// `drive {duty: [x, y]}` — open-loop duties, servo off.
    Drive(DriveParams),
    /// `mode {mode}` — select the controller.
    Mode(ModeParams),
    /// `servo {on}` — servo on or off (off = safe state).
    Servo(ServoParams),
    /// `stop {}` — hold where you are.
    Stop,
    /// `reset {}` — clear a latched fault.
    Reset,
    /// `track {shape, ...}` — run a circle or sine trajectory.
    Track(TrackParams),
    /// `train {budget_s, axes?}` — start NN training.
    Train(TrainParams),
    /// `train_stop {}` — stop training, keep what was learnt.
    TrainStop,
    /// `weights_get {}` — the weights document in use.
    WeightsGet,
    /// `weights_put {weights}` — validate and load a weights document.
    WeightsPut(WeightsPutParams),
    /// `save {}` — persist the weights in use to the state directory.
    Save,
    /// `record_start {name}` — start an MCAP recording in the record directory.
    RecordStart(RecordStartParams),
    /// `record_stop {}` — finish the recording, returns its path.
    RecordStop,
    /// `calibrate {wait?, timeout_s?}` — measure the LFFC boundary pairs on the plant.
    Calibrate(CalibrateParams),
    /// `subscribe {rate_hz}` — status events at a rate (plus stage events).
    Subscribe(SubscribeParams),
    /// `unsubscribe {}` — stop status events.
    Unsubscribe,
}

/// Names of all commands, in documentation order.
pub const COMMAND_NAMES: [&str; 19] = [
    "auth",
    "status",
    "move",
    "drive",
    "mode",
    "servo",
    "stop",
    "reset",
    "track",
    "train",
    "train_stop",
    "weights_get",
    "weights_put",
    "save",
    "record_start",
    "record_stop",
    "calibrate",
    "subscribe",
    "unsubscribe",
];

impl Command {
    /// The wire name.
    pub fn name(&self) -> &'static str {
        match self {
            Command::Auth(_) => "auth",
            Command::Status => "status",
            Command::Move(_) => "move",
            Command::Drive(_) => "drive",
            Command::Mode(_) => "mode",
            Command::Servo(_) => "servo",
            Command::Stop => "stop",
            Command::Reset => "reset",
            Command::Track(_) => "track",
            Command::Train(_) => "train",
            Command::TrainStop => "train_stop",
            Command::WeightsGet => "weights_get",
            Command::WeightsPut(_) => "weights_put",
            Command::Save => "save",
            Command::RecordStart(_) => "record_start",
            Command::RecordStop => "record_stop",
            Command::Calibrate(_) => "calibrate",
            Command::Subscribe(_) => "subscribe",
            Command::Unsubscribe => "unsubscribe",
        }
    }

    /// Whether the command changes the stage or the daemon's files and so needs the control
    /// lease. Observers (status, weights_get, subscriptions) do not.
    pub fn is_mutating(&self) -> bool {
        !matches!(
            self,
            Command::Auth(_)
                | Command::Status
                | Command::WeightsGet
                | Command::Subscribe(_)
                | Command::Unsubscribe
        )
    }
}

impl Request {
    /// Parses one request line (without its newline). Never panics; every failure carries the
    /// response to send.
    pub fn parse(line: &[u8]) -> Result<Request, ParseFailure> {
        let text = std::str::from_utf8(line)
            .map_err(|e| ParseFailure::bad(None, format!("line is not valid UTF-8: {e}")))?;
        let value: Value = serde_json::from_str(text)
            .map_err(|e| ParseFailure::bad(None, format!("line is not valid JSON: {e}")))?;
        let Value::Object(mut map) = value else {
            return Err(ParseFailure::bad(
                None,
                "a request must be a JSON object with `id` and `cmd`",
            ));
        };
        let id = match map.remove("id") {
            None => return Err(ParseFailure::bad(None, "missing integer `id`")),
            Some(v) => v.as_i64().ok_or_else(|| {
                ParseFailure::bad(None, format!("`id` must be an integer (i64), got {v}"))
            })?,
        };
        let cmd = match map.remove("cmd") {
            None => return Err(ParseFailure::bad(Some(id), "missing string `cmd`")),
            Some(Value::String(s)) => s,
            Some(v) => {
                return Err(ParseFailure::bad(
                    Some(id),
                    format!("`cmd` must be a string, got {v}"),
                ))
            }
        };
        let command = Command::from_parts(&cmd, map).map_err(|error| ParseFailure {
            id: Some(id),
            error,
        })?;
        Ok(Request { id, command })
    }

    /// The JSON object of this request (used by clients and tests).
    pub fn to_value(&self) -> Value {
        let mut map = match self.command.params_value() {
            Value::Object(m) => m,
            _ => Map::new(),
        };
        map.insert("id".into(), Value::from(self.id));
        map.insert("cmd".into(), Value::from(self.command.name()));
        Value::Object(map)
    }
}

fn params<P: DeserializeOwned + Validate>(
    cmd: &str,
    map: Map<String, Value>,
) -> Result<P, ErrorBody> {
    let p: P = serde_json::from_value(Value::Object(map)).map_err(|e| {
        ErrorBody::new(
            ErrorCode::BadRequest,
            format!("bad parameters for `{cmd}`: {e}"),
        )
    })?;
    p.validate().map_err(|m| {
        ErrorBody::new(
            ErrorCode::BadRequest,
            format!("bad parameters for `{cmd}`: {m}"),
        )
    })?;
    Ok(p)
}

impl Command {
    /// Builds a command from its name and the request's other members.
    pub fn from_parts(cmd: &str, map: Map<String, Value>) -> Result<Command, ErrorBody> {
        Ok(match cmd {
            "auth" => Command::Auth(params(cmd, map)?),
            "status" => params::<NoParams>(cmd, map).map(|_| Command::Status)?,
            "move" => Command::Move(params(cmd, map)?),
            "drive" => Command::Drive(params(cmd, map)?),
            "mode" => Command::Mode(params(cmd, map)?),
            "servo" => Command::Servo(params(cmd, map)?),
            "stop" => params::<NoParams>(cmd, map).map(|_| Command::Stop)?,
            "reset" => params::<NoParams>(cmd, map).map(|_| Command::Reset)?,
            "track" => Command::Track(params(cmd, map)?),
            "train" => Command::Train(params(cmd, map)?),
            "train_stop" => params::<NoParams>(cmd, map).map(|_| Command::TrainStop)?,
            "weights_get" => params::<NoParams>(cmd, map).map(|_| Command::WeightsGet)?,
            "weights_put" => Command::WeightsPut(params(cmd, map)?),
            "save" => params::<NoParams>(cmd, map).map(|_| Command::Save)?,
            "record_start" => Command::RecordStart(params(cmd, map)?),
            "record_stop" => params::<NoParams>(cmd, map).map(|_| Command::RecordStop)?,
            "calibrate" => Command::Calibrate(params(cmd, map)?),
            "subscribe" => Command::Subscribe(params(cmd, map)?),
            "unsubscribe" => params::<NoParams>(cmd, map).map(|_| Command::Unsubscribe)?,
            other => {
                return Err(ErrorBody::new(
                    ErrorCode::UnknownCommand,
                    format!(
                        "unknown command `{other}`; commands: {}",
                        COMMAND_NAMES.join(", ")
                    ),
                ))
            }
        })
    }

    /// The parameters as a JSON object (empty for commands without parameters).
    pub fn params_value(&self) -> Value {
        fn v<T: Serialize>(t: &T) -> Value {
            serde_json::to_value(t).expect("parameters always serialize")
        }
        match self {
            Command::Auth(p) => v(p),
            Command::Move(p) => v(p),
            Command::Drive(p) => v(p),
            Command::Mode(p) => v(p),
            Command::Servo(p) => v(p),
            Command::Track(p) => v(p),
            Command::Train(p) => v(p),
            Command::WeightsPut(p) => v(p),
            Command::RecordStart(p) => v(p),
            Command::Calibrate(p) => v(p),
            Command::Subscribe(p) => v(p),
            _ => Value::Object(Map::new()),
        }
    }
}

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
    /// The targets per axis.
    pub fn target_um(&self) -> [Option<f64>; 2] {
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
    pub mode: pas_core::Mode,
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

/// Axis selection on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AxisName {
    /// X.
    X,
    /// Y.
    Y,
}

impl AxisName {
    /// Index, 0 = X.
    pub fn index(self) -> usize {
        match self {
            AxisName::X => 0,
            AxisName::Y => 1,
        }
    }
}

/// A list of axes as a mask, `None` = both.
pub fn axes_mask(axes: &Option<Vec<AxisName>>) -> [bool; 2] {
    match axes {
        None => [true, true],
        Some(list) => {
            let mut m = [false, false];
            for a in list {
                m[a.index()] = true;
            }
            m
        }
    }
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
    pub variant: Option<pas_core::compensator::NnVariant>,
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

// ---------------------------------------------------------------------------------------------
// Results
// ---------------------------------------------------------------------------------------------

/// Lateness percentiles of the control loop, µs after the deadline.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LatenessUs {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// 99.9th percentile.
    pub p999: f64,
    /// Largest seen.
    pub max: f64,
}

/// Control loop timing in `status`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LoopStatus {
    /// Loop rate.
    pub rate_hz: f64,
    /// Ticks run since start.
    pub ticks: u64,
    /// Deadlines skipped because a tick ran later than a whole period.
    pub missed_deadlines: u64,
    /// Lateness of the tick starts since start.
    pub lateness_us: LatenessUs,
}

/// Real-time settings the control thread asked for and what it obtained.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct RtStatus {
    /// `SCHED_FIFO` priority obtained, `null` if not (normal scheduling).
    pub sched_fifo_priority: Option<i32>,
    /// CPU the thread is pinned to, `null` if not pinned.
    pub cpu: Option<usize>,
    /// Whether `mlockall` succeeded.
    pub mlockall: bool,
    /// Timer slack of the control thread, ns (`null` if it could not be set).
    pub timer_slack_ns: Option<u64>,
    /// Busy-wait before each deadline, µs.
    pub spin_us: u32,
    /// Why a requested setting was not obtained (empty when all were).
    pub notes: Vec<String>,
}

/// Recorder state in `status`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct RecordingStatus {
    /// Path of the open recording, `null` if none.
    pub path: Option<String>,
    /// Samples written to the current (or last) recording.
    pub samples_written: u64,
    /// Samples the control thread could not hand to the recorder (ring full) since start.
    pub dropped_samples: u64,
}

/// The `status` result (and the body of `status` events).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusResult {
    /// Measured position `[x, y]`, µm.
    pub position_um: [f64; 2],
    /// Reference `[x, y]`, µm.
    pub reference_um: [f64; 2],
    /// Final target of the current move (the reference when holding) `[x, y]`, µm.
    pub target_um: [f64; 2],
    /// Duty sent to the plant `[x, y]`, 0..1.
    pub duty: [f64; 2],
    /// Controller mode.
    pub mode: pas_core::Mode,
    /// Whether the servo is on.
    pub servo: bool,
    /// Latched fault, `null` if none.
    pub fault: Option<String>,
    /// Whether training runs.
    pub training: bool,
    /// Whether NN weights are trained / loaded.
    pub trained: bool,
    /// Whether each axis is on target.
    pub on_target: [bool; 2],
    /// What the stage is doing: `idle`, `moving`, `tracking`, `training`, `calibrating`.
    pub activity: String,
    /// Loop time (ticks × period), s.
    pub t_s: f64,
    /// Control loop timing.
    #[serde(rename = "loop")]
    pub loop_: LoopStatus,
    /// Real-time settings obtained.
    pub rt: RtStatus,
    /// Recorder.
    pub recording: RecordingStatus,
    /// Plant backend (`sim` or `device`).
    pub plant: String,
    /// Whether some connection holds the control lease.
    pub lease_held: bool,
    /// Whether the asking connection holds it.
    pub lease_yours: bool,
    /// Connected clients.
    pub clients: usize,
}

/// Result of `move`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MoveResult {
    /// Measured position when answering, µm.
    pub position_um: [f64; 2],
    /// Target per axis (the reference for an axis not moved), µm.
    pub target_um: [f64; 2],
    /// Whether the moved axes are within tolerance (always `false` without `wait`).
    pub settled: bool,
    /// Time from queueing to answering, s.
    pub elapsed_s: f64,
}

/// Result of a waiting `track` (and body of the `track_done` event).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackResult {
    /// Largest |reference − position| per axis over the trajectory, µm.
    pub max_error_um: [f64; 2],
    /// RMS error per axis over the trajectory, µm.
    pub rms_error_um: [f64; 2],
}

/// Result of `record_start` / `record_stop`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordResult {
    /// Full path of the recording file.
    pub path: String,
    /// Samples written so far (`record_stop`: in total).
    pub samples_written: u64,
    /// Samples dropped during this recording.
    pub dropped_samples: u64,
}

// ---------------------------------------------------------------------------------------------
// Events
// ---------------------------------------------------------------------------------------------

/// An event line as any client sees it: its name and its other members. The typed bodies of
/// this daemon's events are documented in `docs/protocol.md`; a client should ignore events
/// it does not know.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EventLine {
    /// Event name: `status`, `move_settled`, `track_done`, `train_progress`, `train_done`,
    /// `calibration_done`, `fault`, `mode_changed`, `shutdown`.
    pub event: String,
    /// The other members.
    #[serde(flatten)]
    pub body: Map<String, Value>,
}

impl EventLine {
    /// A new event from a name and a serializable body (which must serialize to an object).
    pub fn new<T: Serialize>(event: &str, body: &T) -> EventLine {
        let body = match serde_json::to_value(body).expect("event bodies always serialize") {
            Value::Object(m) => m,
            Value::Null => Map::new(),
            other => {
                let mut m = Map::new();
                m.insert("value".into(), other);
                m
            }
        };
        EventLine {
            event: event.to_string(),
            body,
        }
    }

    /// The body deserialized as `T`.
    pub fn body_as<T: DeserializeOwned>(&self) -> Result<T, serde_json::Error> {
        serde_json::from_value(Value::Object(self.body.clone()))
    }

    /// The line to send, without the newline.
    pub fn to_line(&self) -> String {
        serde_json::to_string(self).expect("an event always serializes")
    }
}

/// Anything the daemon sends, for clients.
#[derive(Debug, Clone, PartialEq)]
pub enum ServerLine {
    /// The greeting.
    Hello(Hello),
    /// A response to a request.
    Response(Response),
    /// An event.
    Event(EventLine),
}

impl ServerLine {
    /// Classifies and parses one line from the daemon.
    pub fn parse(line: &str) -> Result<ServerLine, String> {
        let value: Value =
            serde_json::from_str(line).map_err(|e| format!("daemon sent invalid JSON: {e}"))?;
        let Value::Object(map) = &value else {
            return Err("daemon sent a line that is not a JSON object".into());
        };
        let err = |e: serde_json::Error| format!("daemon sent a malformed line: {e}");
        if map.contains_key("event") {
            serde_json::from_value(value)
                .map(ServerLine::Event)
                .map_err(err)
        } else if map.contains_key("ok") {
            serde_json::from_value(value)
                .map(ServerLine::Response)
                .map_err(err)
        } else if map.contains_key("protocol") {
            serde_json::from_value(value)
                .map(ServerLine::Hello)
                .map_err(err)
        } else {
            Err("daemon sent a line that is neither hello, response nor event".into())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn parse(s: &str) -> Result<Request, ParseFailure> {
        Request::parse(s.as_bytes())
    }

    fn code_of(s: &str) -> (Option<RequestId>, ErrorCode) {
        let f = parse(s).unwrap_err();
        (f.id, f.error.code)
    }

    #[test]
    fn parses_status_and_move() {
        let r = parse(r#"{"id": 7, "cmd": "status"}"#).unwrap();
        assert_eq!(r.id, 7);
        assert_eq!(r.command, Command::Status);
        let r = parse(r#"{"id": 8, "cmd": "move", "x_um": 10, "wait": true, "tolerance_um": 0.1}"#)
            .unwrap();
        match r.command {
            Command::Move(m) => {
                assert_eq!(m.target_um(), [Some(10.0), None]);
                assert!(m.wait);
                assert_eq!(m.tolerance_um, Some(0.1));
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn unparseable_lines_get_null_id() {
        assert_eq!(code_of("not json"), (None, ErrorCode::BadRequest));
        assert_eq!(code_of("[1,2]"), (None, ErrorCode::BadRequest));
        assert_eq!(
            code_of(r#"{"cmd":"status"}"#),
            (None, ErrorCode::BadRequest)
        );
        assert_eq!(
            code_of(r#"{"id":"7","cmd":"status"}"#),
            (None, ErrorCode::BadRequest)
        );
        assert_eq!(
            code_of(r#"{"id":1.5,"cmd":"status"}"#),
            (None, ErrorCode::BadRequest)
        );
        let f = Request::parse(b"{\"id\":1,\"cmd\":\"st\xffatus\"}").unwrap_err();
        assert_eq!((f.id, f.error.code), (None, ErrorCode::BadRequest));
        assert!(f.error.message.contains("UTF-8"));
    }

    #[test]
    fn strict_parameters() {
        // Misspelled parameter.
        let (id, code) = code_of(r#"{"id":3,"cmd":"move","x":10}"#);
        assert_eq!((id, code), (Some(3), ErrorCode::BadRequest));
        // Wrong type.
        assert_eq!(
            code_of(r#"{"id":3,"cmd":"move","x_um":"10"}"#).1,
            ErrorCode::BadRequest
        );
        // Parameters on a command that takes none.
        assert_eq!(
            code_of(r#"{"id":3,"cmd":"status","verbose":true}"#).1,
            ErrorCode::BadRequest
        );
        // A number JSON cannot hold as f64 is refused by the parser.
        assert_eq!(
            code_of(r#"{"id":3,"cmd":"move","x_um":1e999}"#).1,
            ErrorCode::BadRequest
        );
        // Unknown command keeps its id.
        assert_eq!(
            code_of(r#"{"id":4,"cmd":"fly"}"#),
            (Some(4), ErrorCode::UnknownCommand)
        );
        // Missing cmd keeps its id.
        assert_eq!(code_of(r#"{"id":5}"#), (Some(5), ErrorCode::BadRequest));
        // Neither axis.
        assert_eq!(code_of(r#"{"id":3,"cmd":"move"}"#).1, ErrorCode::BadRequest);
        // Bad mode name.
        assert_eq!(
            code_of(r#"{"id":3,"cmd":"mode","mode":"pi_nn"}"#).1,
            ErrorCode::BadRequest
        );
    }

    #[test]
    fn non_finite_values_are_refused_by_validation() {
        let m = MoveParams {
            x_um: Some(f64::NAN),
            y_um: None,
            wait: false,
            tolerance_um: None,
            timeout_s: None,
        };
        assert!(m.validate().is_err());
        let d = DriveParams {
            duty: [0.5, f64::INFINITY],
        };
        assert!(d.validate().is_err());
    }

    #[test]
    fn track_shapes_are_checked() {
        assert!(
            parse(r#"{"id":1,"cmd":"track","shape":"circle","radius_um":5,"frequency_hz":1}"#)
                .is_ok()
        );
        assert!(parse(
            r#"{"id":1,"cmd":"track","shape":"circle","amplitude_um":5,"frequency_hz":1}"#
        )
        .is_err());
        assert!(parse(r#"{"id":1,"cmd":"track","shape":"sine","amplitude_um":5,"frequency_hz":2,"axes":["x"],"cycles":3}"#).is_ok());
        assert!(parse(
            r#"{"id":1,"cmd":"track","shape":"sine","amplitude_um":5,"frequency_hz":0}"#
        )
        .is_err());
        assert!(parse(
            r#"{"id":1,"cmd":"track","shape":"square","amplitude_um":5,"frequency_hz":1}"#
        )
        .is_err());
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

    #[test]
    fn request_round_trips_through_value() {
        let r = parse(r#"{"id":9,"cmd":"train","budget_s":60,"axes":["x"]}"#).unwrap();
        let line = r.to_value().to_string();
        assert_eq!(parse(&line).unwrap(), r);
    }

    #[test]
    fn error_codes_have_stable_strings() {
        for c in ErrorCode::ALL {
            assert_eq!(serde_json::to_value(c).unwrap(), json!(c.as_str()));
            assert_eq!(ErrorCode::from_wire(c.as_str()), Some(c));
        }
        let c: ErrorCode = serde_json::from_value(json!("something_new")).unwrap();
        assert_eq!(c, ErrorCode::Unknown);
    }

    #[test]
    fn server_lines_are_classified() {
        let resp = Response::err(None, ErrorBody::new(ErrorCode::TooLarge, "x")).to_line();
        assert!(matches!(
            ServerLine::parse(&resp),
            Ok(ServerLine::Response(_))
        ));
        let ev = EventLine::new("fault", &json!({"fault": "encoder"})).to_line();
        match ServerLine::parse(&ev).unwrap() {
            ServerLine::Event(e) => {
                assert_eq!(e.event, "fault");
                assert_eq!(e.body["fault"], "encoder");
            }
            other => panic!("{other:?}"),
        }
        let hello = Hello {
            protocol: PROTOCOL_NAME.into(),
            protocol_version: PROTOCOL_VERSION,
            daemon_version: "0.1.0".into(),
            axes: vec!["x".into(), "y".into()],
            workspace: Workspace::default(),
            rate_hz: 10_000.0,
            auth_required: false,
        };
        let line = serde_json::to_string(&hello).unwrap();
        assert_eq!(ServerLine::parse(&line).unwrap(), ServerLine::Hello(hello));
    }
}
