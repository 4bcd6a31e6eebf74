//! Every event line the daemon sends, as one enum tagged by its `event` member. Stage events
//! carry `t_s`, the loop time of the tick in which they happened; a client ignores events it
//! does not know ([`Event::Unknown`]).

use crate::identify::{IdentifyStop, RelayCycle, ResponsePoint};
use crate::results::StatusResult;
use crate::values::{Axes, AxisName, Fault, LffcPair, Mode, TrainEndReason};
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// An event line: `{"event": "<name>", <members>}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event {
    /// The status object, to subscribers at their rate.
    Status(Box<StatusResult>),
    /// All axes of the last move are on target.
    MoveSettled(MoveSettled),
    /// A trajectory finished.
    TrackDone(TrackDone),
    /// A wave ended (its cycles done, or stopped).
    WaveDone(crate::wave::WaveDone),
    /// A measured period of a learning trajectory ended.
    LearnCycle(crate::learn::LearnCycle),
    /// An SSE report of the training (eqs 18–19).
    TrainProgress(TrainProgress),
    /// Training ended.
    TrainDone(TrainDone),
    /// Calibration finished.
    CalibrationDone(CalibrationDone),
    /// Identification measured a point of an axis's frequency response.
    IdentifyPoint(IdentifyPoint),
    /// Identification measured an axis's relay limit cycle.
    IdentifyRelay(IdentifyRelay),
    /// Identification ended.
    IdentifyDone(IdentifyDone),
    /// A reference run ended.
    ReferenceDone(crate::reference::ReferenceDone),
    /// A line of a scan starts.
    ScanLineStart(crate::scan::ScanLineStart),
    /// A line of a scan ended (its errors).
    ScanLine(crate::scan::ScanLineEnd),
    /// A frame of a learning scan ended (its errors).
    ScanFrame(crate::scan::ScanFrame),
    /// A scan finished.
    ScanDone(crate::scan::ScanDone),
    /// The hysteresis sweep of `calibrate --hysteresis` ended.
    HysteresisSwept(crate::hysteresis::HysteresisSwept),
    /// A runtime parameter was set.
    ParamChanged(crate::runtime_params::ParamChanged),
    /// A fault was latched.
    Fault(FaultEvent),
    /// The controller mode changed.
    ModeChanged(ModeChanged),
    /// A command the daemon accepted (in recordings only: the `/pas/event` channel).
    Command(CommandEvent),
    /// The daemon is shutting down; the connection closes next.
    Shutdown,
    /// A recording ended on its own: writing it failed (a full disk, an I/O error).
    RecordingEnded(RecordingEnded),
    /// The daemon closes this connection (not authenticated in time, idle, too many failed
    /// authentications); the connection closes next.
    Closing(Closing),
    /// Samples of the live stream (`stream_start`).
    Samples(Box<crate::recordings::SampleBatch>),
    /// An event this client version does not know (a newer daemon).
    #[serde(other)]
    Unknown,
}

impl Event {
    /// The wire name of the event (`unknown` for [`Event::Unknown`]).
    pub fn name(&self) -> &'static str {
        match self {
            Event::Status(_) => "status",
            Event::MoveSettled(_) => "move_settled",
            Event::TrackDone(_) => "track_done",
            Event::WaveDone(_) => "wave_done",
            Event::LearnCycle(_) => "learn_cycle",
            Event::TrainProgress(_) => "train_progress",
            Event::TrainDone(_) => "train_done",
            Event::CalibrationDone(_) => "calibration_done",
            Event::IdentifyPoint(_) => "identify_point",
            Event::IdentifyRelay(_) => "identify_relay",
            Event::IdentifyDone(_) => "identify_done",
            Event::ReferenceDone(_) => "reference_done",
            Event::ScanLineStart(_) => "scan_line_start",
            Event::ScanLine(_) => "scan_line",
            Event::ScanFrame(_) => "scan_frame",
            Event::ScanDone(_) => "scan_done",
            Event::HysteresisSwept(_) => "hysteresis_swept",
            Event::ParamChanged(_) => "param_changed",
            Event::Fault(_) => "fault",
            Event::ModeChanged(_) => "mode_changed",
            Event::Command(_) => "command",
            Event::Shutdown => "shutdown",
            Event::Closing(_) => "closing",
            Event::RecordingEnded(_) => "recording_ended",
            Event::Samples(_) => "samples",
            Event::Unknown => "unknown",
        }
    }

    /// The loop time of the tick the event belongs to, s (`None` for `shutdown` and unknown
    /// events).
    pub fn t_s(&self) -> Option<f64> {
        match self {
            Event::Status(s) => Some(s.t_s),
            Event::MoveSettled(e) => Some(e.t_s),
            Event::TrackDone(e) => Some(e.t_s),
            Event::WaveDone(e) => Some(e.t_s),
            Event::LearnCycle(e) => Some(e.t_s),
            Event::TrainProgress(e) => Some(e.t_s),
            Event::TrainDone(e) => Some(e.t_s),
            Event::CalibrationDone(e) => Some(e.t_s),
            Event::IdentifyPoint(e) => Some(e.t_s),
            Event::IdentifyRelay(e) => Some(e.t_s),
            Event::IdentifyDone(e) => Some(e.t_s),
            Event::ReferenceDone(e) => Some(e.t_s),
            Event::ScanLineStart(e) => Some(e.t_s),
            Event::ScanLine(e) => Some(e.t_s),
            Event::ScanFrame(e) => Some(e.t_s),
            Event::ScanDone(e) => Some(e.t_s),
            Event::HysteresisSwept(e) => Some(e.t_s),
            Event::ParamChanged(e) => Some(e.t_s),
            Event::Fault(e) => Some(e.t_s),
            Event::ModeChanged(e) => Some(e.t_s),
            Event::Command(e) => Some(e.t_s),
            Event::Samples(b) => b.t_s.first().copied(),
            Event::Shutdown | Event::Closing(_) | Event::RecordingEnded(_) | Event::Unknown => None,
        }
    }

    /// The line to send, without the newline.
    pub fn to_line(&self) -> String {
        serde_json::to_string(self).expect("an event always serializes")
    }
}

/// `identify_point`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IdentifyPoint {
    /// Loop time, s.
    pub t_s: f64,
    /// The axis.
    pub axis: AxisName,
    /// The point.
    pub point: ResponsePoint,
}

/// `identify_relay`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IdentifyRelay {
    /// Loop time, s.
    pub t_s: f64,
    /// The axis.
    pub axis: AxisName,
    /// The limit cycle.
    pub relay: RelayCycle,
}

/// `identify_done`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IdentifyDone {
    /// Loop time, s.
    pub t_s: f64,
    /// The axes asked for.
    pub axes: Axes<bool>,
    /// The operating point held, µm.
    pub operating_point_um: Axes<f64>,
    /// Why it ended early, if it did.
    pub stopped: Option<IdentifyStop>,
}

/// `move_settled`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MoveSettled {
    /// Loop time, s.
    pub t_s: f64,
    /// Measured position in the tick the move settled, µm.
    pub position_um: Axes<f64>,
    /// Per axis, loop time from the tick that applied the move to the tick the position
    /// entered its settle window and stayed, s (0 for an axis that never left it).
    pub settle_s: Axes<f64>,
}

/// `track_done`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackDone {
    /// Loop time, s.
    pub t_s: f64,
    /// Largest |reference − position| per axis over the trajectory, µm.
    pub max_error_um: Axes<f64>,
    /// RMS error per axis over the trajectory, µm.
    pub rms_error_um: Axes<f64>,
}

/// `train_progress`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrainProgress {
    /// Loop time, s.
    pub t_s: f64,
    /// Sum of squared normalized errors over the last window, per axis (eqs 18–19).
    pub sse: Axes<f64>,
    /// Measurements (BPG updates) since training started.
    pub measurements: u64,
    /// Loop time since training started, s.
    pub elapsed_s: f64,
}

/// `train_done`. The number of measurements is in the last `train_progress`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrainDone {
    /// Loop time, s.
    pub t_s: f64,
    /// Why training ended.
    pub reason: TrainEndReason,
    /// The last reported SSE per axis.
    pub sse: Axes<f64>,
}

/// `calibration_done`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CalibrationDone {
    /// Loop time, s.
    pub t_s: f64,
    /// The measured boundary pairs per axis.
    pub lffc: Axes<LffcPair>,
    /// Whether the measurement became the LFFC in use.
    pub applied: bool,
    /// Largest |reference − position| while averaging at the boundaries, per axis, µm.
    pub max_error_um: Axes<f64>,
}

/// `fault`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FaultEvent {
    /// Loop time, s.
    pub t_s: f64,
    /// The fault latched.
    pub fault: Fault,
}

/// `recording_ended`: a recording ended on a write error; the file holds what was flushed
/// before it, readable by standard MCAP readers.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RecordingEnded {
    /// The recording's path on the daemon's host.
    pub path: String,
    /// Samples counted into it.
    pub samples_written: u64,
    /// What failed, for people (also in `status.recording.error`).
    pub error: String,
}

/// `closing`: why the daemon closes the connection.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Closing {
    /// For people: "idle for 300 s", "not authenticated within 5 s", ...
    pub reason: String,
}

/// `mode_changed`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ModeChanged {
    /// Loop time, s.
    pub t_s: f64,
    /// The new mode.
    pub mode: Mode,
}

/// `command`: an accepted command as the recording keeps it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CommandEvent {
    /// Loop time of the tick that applied the command, s.
    pub t_s: f64,
    /// The command's wire name.
    pub cmd: String,
    /// Its parameters as sent.
    pub params: Value,
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn events_keep_their_wire_shape() {
        let e = Event::Fault(FaultEvent {
            t_s: 1.5,
            fault: Fault::EncoderJump,
        });
        assert_eq!(
            serde_json::to_value(&e).unwrap(),
            json!({"event": "fault", "t_s": 1.5, "fault": "encoder_jump"})
        );
        assert_eq!(
            serde_json::to_value(Event::Shutdown).unwrap(),
            json!({"event": "shutdown"})
        );
        let back: Event = serde_json::from_str(&e.to_line()).unwrap();
        assert_eq!(back, e);
        assert_eq!(back.name(), "fault");
        assert_eq!(back.t_s(), Some(1.5));
    }

    #[test]
    fn unknown_events_are_ignorable() {
        let e: Event =
            serde_json::from_value(json!({"event": "teleported", "to": [1, 2]})).unwrap();
        assert_eq!(e, Event::Unknown);
    }

    #[test]
    fn train_done_parses_integers_as_numbers() {
        let e: Event = serde_json::from_value(
            json!({"event": "train_done", "t_s": 3, "reason": "budget", "sse": [0, 0.5]}),
        )
        .unwrap();
        match e {
            Event::TrainDone(d) => {
                assert_eq!(d.reason, TrainEndReason::Budget);
                assert_eq!(d.sse, [0.0, 0.5]);
            }
            other => panic!("{other:?}"),
        }
    }
}
