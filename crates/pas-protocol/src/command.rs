//! The command table and request parsing: [`CommandName`] names every command once (its wire
//! string, whether it needs the control lease), [`Command`] carries each with its typed
//! parameters, and [`Request::parse`] turns a line into a request or into the exact response
//! to send back.

use crate::error::{ErrorBody, ErrorCode};
use crate::params::*;
use crate::RequestId;
use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::{Map, Value};
use std::fmt;

/// Every command of the protocol. This is the command table: the wire names are written here
/// and nowhere else.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CommandName {
    /// `auth {token}` — authenticate the connection.
    Auth,
    /// `status {}` — the stage, loop, recorder and lease state.
    Status,
    /// `move {x_um?, y_um?, relative?, wait?, tolerance_um?, timeout_s?}` — point-to-point
    /// move to an absolute target, or by a displacement from the current one.
    Move,
    /// `drive {duty: [x, y]}` — open-loop duties, servo off.
    Drive,
    /// `mode {mode}` — select the controller.
    Mode,
    /// `servo {on}` — servo on or off (off = safe state).
    Servo,
    /// `stop {}` — hold where you are.
    Stop,
    /// `reset {}` — clear a latched fault.
    Reset,
    /// `track {shape, ...}` — run a circle or sine trajectory.
    Track,
    /// `wave {x?, y?, cycles?, continuous?, wait?, timeout_s?}` — a waveform per axis (sine,
    /// triangle, square, table) on one clock.
    Wave,
    /// `scan {x_um, y_um, lines, line_rate_hz, serpentine?, turnaround_fraction?, wait?}` —
    /// a raster scan, the errors reported per line.
    Scan,
    /// `train {budget_s, axes?, variant?}` — start NN training.
    Train,
    /// `train_stop {}` — stop training, keep what was learnt.
    TrainStop,
    /// `weights_get {}` — the weights document in use.
    WeightsGet,
    /// `weights_put {weights}` — validate and load a weights document.
    WeightsPut,
    /// `save {}` — persist the weights in use to the state directory.
    Save,
    /// `record_start {name, decimation?}` — start an MCAP recording in the record directory.
    RecordStart,
    /// `record_stop {}` — finish the recording, returns its path.
    RecordStop,
    /// `record_list {}` — the recordings in the record directory.
    RecordList,
    /// `record_fetch {name, offset?, max_bytes?}` — one chunk of a recording (base64).
    RecordFetch,
    /// `record_delete {name}` — remove a recording.
    RecordDelete,
    /// `calibrate {wait?, timeout_s?}` — measure the LFFC boundary pairs on the plant.
    Calibrate,
    /// `identify {axes?, apply?, timeout_s?}` — measure the axes' dynamics, tune the PI.
    Identify,
    /// `reference {axes?, timeout_s?}` — find the zero of incremental encoders at the
    /// negative stop.
    Reference,
    /// `param_list {}` — every runtime parameter: value, unit, range, doc.
    ParamList,
    /// `param_get {name}` — one runtime parameter.
    ParamGet,
    /// `param_set {name, value}` — change a runtime parameter at a tick boundary.
    ParamSet,
    /// `param_save {}` — keep the current parameters in the state directory.
    ParamSave,
    /// `subscribe {rate_hz}` — status events at a rate (plus stage events).
    Subscribe,
    /// `unsubscribe {}` — stop status events.
    Unsubscribe,
    /// `stream_start {decimation?, fields?}` — `samples` events of the live loop data.
    StreamStart,
    /// `stream_stop {}` — end the sample stream, with its counts.
    StreamStop,
}

impl CommandName {
    /// All commands, in documentation order.
    pub const ALL: [CommandName; 32] = [
        CommandName::Auth,
        CommandName::Status,
        CommandName::Move,
        CommandName::Drive,
        CommandName::Mode,
        CommandName::Servo,
        CommandName::Stop,
        CommandName::Reset,
        CommandName::Track,
        CommandName::Wave,
        CommandName::Scan,
        CommandName::Train,
        CommandName::TrainStop,
        CommandName::WeightsGet,
        CommandName::WeightsPut,
        CommandName::Save,
        CommandName::RecordStart,
        CommandName::RecordStop,
        CommandName::RecordList,
        CommandName::RecordFetch,
        CommandName::RecordDelete,
        CommandName::Calibrate,
        CommandName::Identify,
        CommandName::Reference,
        CommandName::ParamList,
        CommandName::ParamGet,
        CommandName::ParamSet,
        CommandName::ParamSave,
        CommandName::Subscribe,
        CommandName::Unsubscribe,
        CommandName::StreamStart,
        CommandName::StreamStop,
    ];

    /// The wire name.
    pub const fn as_str(self) -> &'static str {
        match self {
            CommandName::Auth => "auth",
            CommandName::Status => "status",
            CommandName::Move => "move",
            CommandName::Drive => "drive",
            CommandName::Mode => "mode",
            CommandName::Servo => "servo",
            CommandName::Stop => "stop",
            CommandName::Reset => "reset",
            CommandName::Track => "track",
            CommandName::Wave => "wave",
            CommandName::Scan => "scan",
            CommandName::Train => "train",
            CommandName::TrainStop => "train_stop",
            CommandName::WeightsGet => "weights_get",
            CommandName::WeightsPut => "weights_put",
            CommandName::Save => "save",
            CommandName::RecordStart => "record_start",
            CommandName::RecordStop => "record_stop",
            CommandName::RecordList => "record_list",
            CommandName::RecordFetch => "record_fetch",
            CommandName::RecordDelete => "record_delete",
            CommandName::Calibrate => "calibrate",
            CommandName::Identify => "identify",
            CommandName::Reference => "reference",
            CommandName::ParamList => "param_list",
            CommandName::ParamGet => "param_get",
            CommandName::ParamSet => "param_set",
            CommandName::ParamSave => "param_save",
            CommandName::Subscribe => "subscribe",
            CommandName::Unsubscribe => "unsubscribe",
            CommandName::StreamStart => "stream_start",
            CommandName::StreamStop => "stream_stop",
        }
    }

    /// The command of a wire name, `None` if there is none.
    pub fn from_wire(s: &str) -> Option<CommandName> {
        CommandName::ALL.into_iter().find(|c| c.as_str() == s)
    }

    /// Whether the command changes the stage or the daemon's files and so needs the control
    /// lease. Observers (status, weights_get, subscriptions) do not. The daemon records each
    /// accepted mutating command as a `command` event.
    pub const fn is_mutating(self) -> bool {
        !matches!(
            self,
            CommandName::Auth
                | CommandName::Status
                | CommandName::WeightsGet
                | CommandName::Subscribe
                | CommandName::Unsubscribe
                | CommandName::RecordList
                | CommandName::RecordFetch
                | CommandName::StreamStart
                | CommandName::StreamStop
                | CommandName::ParamList
                | CommandName::ParamGet
        )
    }

    /// The wire names of all commands, comma-separated (for error messages and help).
    pub fn list() -> String {
        let names: Vec<&str> = CommandName::ALL.iter().map(|c| c.as_str()).collect();
        names.join(", ")
    }
}

impl fmt::Display for CommandName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Every command with its typed parameters.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// See [`CommandName::Auth`].
    Auth(AuthParams),
    /// See [`CommandName::Status`].
    Status,
    /// See [`CommandName::Move`].
    Move(MoveParams),
    /// See [`CommandName::Drive`].
    Drive(DriveParams),
    /// See [`CommandName::Mode`].
    Mode(ModeParams),
    /// See [`CommandName::Servo`].
    Servo(ServoParams),
    /// See [`CommandName::Stop`].
    Stop,
    /// See [`CommandName::Reset`].
    Reset,
    /// See [`CommandName::Track`].
    Track(TrackParams),
    /// See [`CommandName::Wave`].
    Wave(crate::wave::WaveParams),
    /// See [`CommandName::Scan`].
    Scan(crate::scan::ScanParams),
    /// See [`CommandName::Train`].
    Train(TrainParams),
    /// See [`CommandName::TrainStop`].
    TrainStop,
    /// See [`CommandName::WeightsGet`].
    WeightsGet,
    /// See [`CommandName::WeightsPut`].
    WeightsPut(WeightsPutParams),
    /// See [`CommandName::Save`].
    Save,
    /// See [`CommandName::RecordStart`].
    RecordStart(RecordStartParams),
    /// See [`CommandName::RecordStop`].
    RecordStop,
    /// See [`CommandName::RecordList`].
    RecordList,
    /// See [`CommandName::RecordFetch`].
    RecordFetch(crate::recordings::RecordFetchParams),
    /// See [`CommandName::RecordDelete`].
    RecordDelete(crate::recordings::RecordDeleteParams),
    /// See [`CommandName::Calibrate`].
    Calibrate(CalibrateParams),
    /// See [`CommandName::Identify`].
    Identify(crate::identify::IdentifyParams),
    /// See [`CommandName::Reference`].
    Reference(crate::reference::ReferenceParams),
    /// See [`CommandName::ParamList`].
    ParamList,
    /// See [`CommandName::ParamGet`].
    ParamGet(crate::runtime_params::ParamGetParams),
    /// See [`CommandName::ParamSet`].
    ParamSet(crate::runtime_params::ParamSetParams),
    /// See [`CommandName::ParamSave`].
    ParamSave,
    /// See [`CommandName::Subscribe`].
    Subscribe(SubscribeParams),
    /// See [`CommandName::Unsubscribe`].
    Unsubscribe,
    /// See [`CommandName::StreamStart`].
    StreamStart(crate::recordings::StreamStartParams),
    /// See [`CommandName::StreamStop`].
    StreamStop,
}

impl Command {
    /// The command's entry in the table.
    pub fn name(&self) -> CommandName {
        match self {
            Command::Auth(_) => CommandName::Auth,
            Command::Status => CommandName::Status,
            Command::Move(_) => CommandName::Move,
            Command::Drive(_) => CommandName::Drive,
            Command::Mode(_) => CommandName::Mode,
            Command::Servo(_) => CommandName::Servo,
            Command::Stop => CommandName::Stop,
            Command::Reset => CommandName::Reset,
            Command::Track(_) => CommandName::Track,
            Command::Wave(_) => CommandName::Wave,
            Command::Scan(_) => CommandName::Scan,
            Command::Train(_) => CommandName::Train,
            Command::TrainStop => CommandName::TrainStop,
            Command::WeightsGet => CommandName::WeightsGet,
            Command::WeightsPut(_) => CommandName::WeightsPut,
            Command::Save => CommandName::Save,
            Command::RecordStart(_) => CommandName::RecordStart,
            Command::RecordStop => CommandName::RecordStop,
            Command::RecordList => CommandName::RecordList,
            Command::RecordFetch(_) => CommandName::RecordFetch,
            Command::RecordDelete(_) => CommandName::RecordDelete,
            Command::Calibrate(_) => CommandName::Calibrate,
            Command::Identify(_) => CommandName::Identify,
            Command::Reference(_) => CommandName::Reference,
            Command::ParamList => CommandName::ParamList,
            Command::ParamGet(_) => CommandName::ParamGet,
            Command::ParamSet(_) => CommandName::ParamSet,
            Command::ParamSave => CommandName::ParamSave,
            Command::Subscribe(_) => CommandName::Subscribe,
            Command::Unsubscribe => CommandName::Unsubscribe,
            Command::StreamStart(_) => CommandName::StreamStart,
            Command::StreamStop => CommandName::StreamStop,
        }
    }

    /// Whether the command needs the control lease ([`CommandName::is_mutating`]).
    pub fn is_mutating(&self) -> bool {
        self.name().is_mutating()
    }

    /// Builds a command from its wire name and the request's other members.
    pub fn from_parts(cmd: &str, map: Map<String, Value>) -> Result<Command, ErrorBody> {
        let Some(name) = CommandName::from_wire(cmd) else {
            return Err(ErrorBody::new(
                ErrorCode::UnknownCommand,
                format!("unknown command `{cmd}`; commands: {}", CommandName::list()),
            ));
        };
        let none = |map| params::<NoParams>(name, map);
        Ok(match name {
            CommandName::Auth => Command::Auth(params(name, map)?),
            CommandName::Status => none(map).map(|_| Command::Status)?,
            CommandName::Move => Command::Move(params(name, map)?),
            CommandName::Drive => Command::Drive(params(name, map)?),
            CommandName::Mode => Command::Mode(params(name, map)?),
            CommandName::Servo => Command::Servo(params(name, map)?),
            CommandName::Stop => none(map).map(|_| Command::Stop)?,
            CommandName::Reset => none(map).map(|_| Command::Reset)?,
            CommandName::Track => Command::Track(params(name, map)?),
            CommandName::Wave => Command::Wave(params(name, map)?),
            CommandName::Scan => Command::Scan(params(name, map)?),
            CommandName::Train => Command::Train(params(name, map)?),
            CommandName::TrainStop => none(map).map(|_| Command::TrainStop)?,
            CommandName::WeightsGet => none(map).map(|_| Command::WeightsGet)?,
            CommandName::WeightsPut => Command::WeightsPut(params(name, map)?),
            CommandName::Save => none(map).map(|_| Command::Save)?,
            CommandName::RecordStart => Command::RecordStart(params(name, map)?),
            CommandName::RecordStop => none(map).map(|_| Command::RecordStop)?,
            CommandName::RecordList => none(map).map(|_| Command::RecordList)?,
            CommandName::RecordFetch => Command::RecordFetch(params(name, map)?),
            CommandName::RecordDelete => Command::RecordDelete(params(name, map)?),
            CommandName::Calibrate => Command::Calibrate(params(name, map)?),
            CommandName::Identify => Command::Identify(params(name, map)?),
            CommandName::Reference => Command::Reference(params(name, map)?),
            CommandName::ParamList => none(map).map(|_| Command::ParamList)?,
            CommandName::ParamGet => Command::ParamGet(params(name, map)?),
            CommandName::ParamSet => Command::ParamSet(params(name, map)?),
            CommandName::ParamSave => none(map).map(|_| Command::ParamSave)?,
            CommandName::Subscribe => Command::Subscribe(params(name, map)?),
            CommandName::Unsubscribe => none(map).map(|_| Command::Unsubscribe)?,
            CommandName::StreamStart => Command::StreamStart(params(name, map)?),
            CommandName::StreamStop => none(map).map(|_| Command::StreamStop)?,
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
            Command::Wave(p) => v(p),
            Command::Scan(p) => v(p),
            Command::Train(p) => v(p),
            Command::WeightsPut(p) => v(p),
            Command::RecordStart(p) => v(p),
            Command::Calibrate(p) => v(p),
            Command::Identify(p) => v(p),
            Command::Reference(p) => v(p),
            Command::ParamGet(p) => v(p),
            Command::ParamSet(p) => v(p),
            Command::Subscribe(p) => v(p),
            Command::RecordFetch(p) => v(p),
            Command::RecordDelete(p) => v(p),
            Command::StreamStart(p) => v(p),
            Command::Status
            | Command::Stop
            | Command::Reset
            | Command::TrainStop
            | Command::WeightsGet
            | Command::Save
            | Command::RecordStop
            | Command::RecordList
            | Command::StreamStop
            | Command::ParamList
            | Command::ParamSave
            | Command::Unsubscribe => Value::Object(Map::new()),
        }
    }
}

fn params<P: DeserializeOwned + Validate>(
    cmd: CommandName,
    map: Map<String, Value>,
) -> Result<P, ErrorBody> {
    let p: P = serde_json::from_value(Value::Object(map)).map_err(|e| {
        ErrorBody::new(
            ErrorCode::BadRequest,
            format!("bad parameters for `{cmd}`: {e}"),
        )
    })?;
    p.validate().map_err(|e| {
        ErrorBody::new(
            ErrorCode::BadRequest,
            format!("bad parameters for `{cmd}`: {e}"),
        )
    })?;
    Ok(p)
}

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
    pub fn response(&self) -> crate::Response {
        crate::Response::err(self.id, self.error.clone())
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
        request_value(self.id, self.command.name(), self.command.params_value())
    }
}

/// The request object `{"id", "cmd", <params>}` for `params` (a JSON object or `null`).
pub fn request_value(id: RequestId, cmd: CommandName, params: Value) -> Value {
    let mut map = match params {
        Value::Object(m) => m,
        _ => Map::new(),
    };
    map.insert("id".into(), Value::from(id));
    map.insert("cmd".into(), Value::from(cmd.as_str()));
    Value::Object(map)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<Request, ParseFailure> {
        Request::parse(s.as_bytes())
    }

    fn code_of(s: &str) -> (Option<RequestId>, ErrorCode) {
        let f = parse(s).unwrap_err();
        (f.id, f.error.code)
    }

    #[test]
    fn the_table_names_each_command_once() {
        for (i, c) in CommandName::ALL.iter().enumerate() {
            assert_eq!(CommandName::from_wire(c.as_str()), Some(*c));
            assert!(CommandName::ALL[..i]
                .iter()
                .all(|o| o.as_str() != c.as_str()));
        }
        assert_eq!(CommandName::from_wire("fly"), None);
        assert!(!CommandName::Status.is_mutating());
        assert!(CommandName::Move.is_mutating());
    }

    #[test]
    fn every_command_parses_from_its_own_name() {
        // Parameters that satisfy each command, so every row of the table is exercised.
        for c in CommandName::ALL {
            let params = match c {
                CommandName::Auth => r#","token":"t""#,
                CommandName::Move => r#","x_um":5"#,
                CommandName::Drive => r#","duty":[0.5,0.5]"#,
                CommandName::Mode => r#","mode":"pi""#,
                CommandName::Servo => r#","on":true"#,
                CommandName::Track => r#","shape":"circle","radius_um":2,"frequency_hz":1"#,
                CommandName::Wave => r#","x":{"shape":"sine","amplitude_um":1,"frequency_hz":2}"#,
                CommandName::Scan => r#","x_um":[2,16],"y_um":[2,16],"lines":4,"line_rate_hz":10"#,
                CommandName::Train => r#","budget_s":1"#,
                CommandName::WeightsPut => r#","weights":{}"#,
                CommandName::RecordStart => r#","name":"a""#,
                CommandName::Subscribe => r#","rate_hz":1"#,
                CommandName::RecordFetch | CommandName::RecordDelete => r#","name":"a""#,
                CommandName::ParamGet => r#","name":"x.pi.kp""#,
                CommandName::ParamSet => r#","name":"x.pi.kp","value":0.004"#,
                _ => "",
            };
            let line = format!(r#"{{"id":1,"cmd":"{c}"{params}}}"#);
            let r = parse(&line).unwrap_or_else(|e| panic!("{line}: {e:?}"));
            assert_eq!(r.command.name(), c);
            assert_eq!(parse(&r.to_value().to_string()).unwrap(), r);
        }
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
        // Unknown command keeps its id and lists the commands.
        let f = parse(r#"{"id":4,"cmd":"fly"}"#).unwrap_err();
        assert_eq!((f.id, f.error.code), (Some(4), ErrorCode::UnknownCommand));
        assert!(
            f.error.message.contains("unsubscribe"),
            "{}",
            f.error.message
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
    fn request_round_trips_through_value() {
        let r = parse(r#"{"id":9,"cmd":"train","budget_s":60,"axes":["x"]}"#).unwrap();
        let line = r.to_value().to_string();
        assert_eq!(parse(&line).unwrap(), r);
    }
}
