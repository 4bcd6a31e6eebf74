//! The markers of a recording: the `/pas/event` messages `plot` draws as vertical lines with
//! short labels ([`marker_of`] turns one event line into a marker or into nothing).
//!
//! Marked: mode changes (`mode_changed`: "mode pi-nn"), the commands that start or change an
//! activity (`command` events: "move", "track circle", "train", "servo on", "stop", "reset",
//! "reference", and any command this version does not know: its name), runtime parameter
//! changes (`param_changed`: "x.pi.kp = 0.006"; their `param_set` command is not marked
//! besides), the ends of activities ("settled", "track done", "train done", "calibrated",
//! "identified", "referenced", "scan done", and any unknown `*_done` event) and faults ("fault
//! encoder_jump"). Each line of a scan (`scan_line_start`) is a [`MarkerKind::Line`] marker:
//! a light line, never labelled in the figure (a scan has many), counted apart in the
//! summary. An unknown event with a loop time is marked by its name, so a newer
//! daemon's events still show.
//!
//! Not marked: per-period and per-report events (`learn_cycle`, `train_progress`,
//! `identify_point`, `identify_relay`, a scan line's errors `scan_line`: tens of them would
//! hide the rest), the `mode`
//! command (its `mode_changed` marks it, and only when the mode did change), and commands
//! about the recording, the weights' storage or the session (`record_*`, `save`, `auth`,
//! ...), which do not change what the stage does.

use crate::figure::MarkerKind;
use pas_protocol::Event;
use serde_json::Value;

/// One marker: the loop time of its event, a short label and its kind.
#[derive(Debug, Clone, PartialEq)]
pub struct EventMarker {
    /// Loop time of the event, s (the samples' clock).
    pub t_s: f64,
    /// Short label.
    pub label: String,
    /// What it marks.
    pub kind: MarkerKind,
}

/// Commands whose `command` events are not marked (see the module docs).
const UNMARKED_COMMANDS: [&str; 16] = [
    "mode",
    "param_set",
    "param_save",
    "auth",
    "status",
    "save",
    "weights_get",
    "subscribe",
    "unsubscribe",
    "record_start",
    "record_stop",
    "record_list",
    "record_fetch",
    "record_delete",
    "stream_start",
    "stream_stop",
];

/// Events that are not marked (see the module docs), by name: checked before parsing, so
/// that one this version cannot parse is still not marked.
const UNMARKED_EVENTS: [&str; 10] = [
    "learn_cycle",
    "scan_line",
    "train_progress",
    "identify_point",
    "identify_relay",
    "status",
    "samples",
    "shutdown",
    "closing",
    "recording_ended",
];

/// The marker of one `/pas/event` message (a JSON object), if it is marked.
pub fn marker_of(json: &[u8]) -> Option<EventMarker> {
    let v: Value = serde_json::from_slice(json).ok()?;
    let name = v.get("event")?.as_str()?.to_string();
    if UNMARKED_EVENTS.contains(&name.as_str()) {
        return None;
    }
    let t_s = v.get("t_s").and_then(Value::as_f64)?;
    // An event whose members this version does not parse is treated as an unknown one.
    let event = serde_json::from_value(v).unwrap_or(Event::Unknown);
    let (label, kind) = match event {
        Event::ModeChanged(m) => (format!("mode {}", m.mode), MarkerKind::Mode),
        Event::ParamChanged(p) => (format!("{} = {}", p.name, p.new), MarkerKind::Other),
        Event::Command(c) => (command_label(&c.cmd, &c.params)?, MarkerKind::Start),
        Event::MoveSettled(_) => ("settled".into(), MarkerKind::End),
        Event::TrackDone(_) => ("track done".into(), MarkerKind::End),
        Event::WaveDone(w) => (
            if w.stopped {
                "wave stopped".into()
            } else {
                "wave done".into()
            },
            MarkerKind::End,
        ),
        Event::TrainDone(_) => ("train done".into(), MarkerKind::End),
        Event::CalibrationDone(_) => ("calibrated".into(), MarkerKind::End),
        Event::IdentifyDone(_) => ("identified".into(), MarkerKind::End),
        Event::ReferenceDone(_) => ("referenced".into(), MarkerKind::End),
        Event::ScanLineStart(l) => (format!("line {}", l.line), MarkerKind::Line),
        Event::ScanFrame(f) => (format!("frame {}", f.frame), MarkerKind::Other),
        Event::ScanDone(_) => ("scan done".into(), MarkerKind::End),
        Event::HysteresisSwept(_) => ("hysteresis swept".into(), MarkerKind::End),
        Event::Fault(f) => (format!("fault {}", f.fault), MarkerKind::Fault),
        Event::Unknown => {
            let kind = if name.ends_with("_done") {
                MarkerKind::End
            } else {
                MarkerKind::Other
            };
            (name.replace('_', " "), kind)
        }
        Event::LearnCycle(_)
        | Event::ScanLine(_)
        | Event::TrainProgress(_)
        | Event::IdentifyPoint(_)
        | Event::IdentifyRelay(_)
        | Event::Status(_)
        | Event::Samples(_)
        | Event::Shutdown
        | Event::Closing(_)
        | Event::RecordingEnded(_) => return None,
    };
    Some(EventMarker { t_s, label, kind })
}

/// The label of a `command` event, `None` for the unmarked commands.
fn command_label(cmd: &str, params: &Value) -> Option<String> {
    if UNMARKED_COMMANDS.contains(&cmd) {
        return None;
    }
    let flag = |key: &str| params.get(key).and_then(Value::as_bool);
    Some(match cmd {
        "servo" => match flag("on") {
            Some(true) => "servo on".into(),
            Some(false) => "servo off".into(),
            None => "servo".into(),
        },
        "track" => {
            let shape = params.get("shape").and_then(Value::as_str).unwrap_or("");
            let learn = if flag("learn") == Some(true) {
                " (learn)"
            } else if flag("learned") == Some(true) {
                " (learned)"
            } else {
                ""
            };
            format!("track {shape}{learn}").trim_end().to_string()
        }
        "move" if flag("relative") == Some(true) => "move (relative)".into(),
        other => other.replace('_', " "),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn m(line: &str) -> Option<(String, MarkerKind)> {
        marker_of(line.as_bytes()).map(|m| (m.label, m.kind))
    }

    #[test]
    fn events_become_short_labels() {
        use MarkerKind::*;
        let some = |l: &str, k| Some((l.to_string(), k));
        assert_eq!(
            m(r#"{"event":"mode_changed","t_s":1.0,"mode":"pi-nn"}"#),
            some("mode pi-nn", Mode)
        );
        assert_eq!(
            m(
                r#"{"event":"command","t_s":1.0,"cmd":"track","params":{"shape":"circle","frequency_hz":2.0}}"#
            ),
            some("track circle", Start)
        );
        assert_eq!(
            m(r#"{"event":"command","t_s":1.0,"cmd":"servo","params":{"on":true}}"#),
            some("servo on", Start)
        );
        assert_eq!(
            m(r#"{"event":"command","t_s":1.0,"cmd":"train_stop","params":{}}"#),
            some("train stop", Start)
        );
        // A command this version does not know is marked by its name; a parameter's set is
        // marked by its `param_changed` only.
        assert_eq!(
            m(r#"{"event":"command","t_s":1.0,"cmd":"wave_start","params":{"name":"a"}}"#),
            some("wave start", Start)
        );
        assert_eq!(
            m(r#"{"event":"command","t_s":1.0,"cmd":"param_set","params":{"name":"x.pi.kp"}}"#),
            None
        );
        assert_eq!(
            m(r#"{"event":"param_changed","t_s":3.0,"name":"x.pi.kp","old":0.004,"new":0.006}"#),
            some("x.pi.kp = 0.006", Other)
        );
        assert_eq!(
            m(r#"{"event":"move_settled","t_s":2.0,"position_um":[1,2],"settle_s":[0.1,0]}"#),
            some("settled", End)
        );
        assert_eq!(
            m(r#"{"event":"track_done","t_s":2.0,"max_error_um":[1,2],"rms_error_um":[1,1]}"#),
            some("track done", End)
        );
        assert_eq!(
            m(r#"{"event":"fault","t_s":2.0,"fault":"encoder_jump"}"#),
            some("fault encoder_jump", Fault)
        );
        assert_eq!(
            m(r#"{"event":"reference_done","t_s":3.0,"axes":[true,true],"shift_um":[1,0]}"#),
            some("referenced", End)
        );
        // Unknown events with a loop time: their name; `*_done` ends an activity.
        assert_eq!(
            m(r#"{"event":"homing_done","t_s":3.0,"axes":[true,true]}"#),
            some("homing done", End)
        );
        assert_eq!(
            m(r#"{"event":"orbit_step","t_s":3.0,"step":2}"#),
            some("orbit step", Other)
        );
        // A scan: each line's start a line marker, its end unmarked, the scan's end.
        assert_eq!(
            m(r#"{"event":"scan_line_start","t_s":3.0,"line":2}"#),
            some("line 2", Line)
        );
        assert_eq!(
            m(
                r#"{"event":"scan_line","t_s":3.1,"line":2,"max_error_um":[1,1],"rms_error_um":[1,1]}"#
            ),
            None
        );
        assert_eq!(
            m(
                r#"{"event":"scan_done","t_s":4.0,"lines":3,"max_error_um":[1,1],"rms_error_um":[1,1]}"#
            ),
            some("scan done", End)
        );
    }

    #[test]
    fn noise_and_bookkeeping_are_not_marked() {
        for line in [
            r#"{"event":"command","t_s":1.0,"cmd":"mode","params":{"mode":"pi"}}"#,
            r#"{"event":"command","t_s":1.0,"cmd":"record_stop","params":{}}"#,
            r#"{"event":"train_progress","t_s":1.0,"sse":[1,1],"measurements":5,"elapsed_s":1}"#,
            r#"{"event":"learn_cycle","t_s":1.0}"#,
            // No loop time, not an object, not an event.
            r#"{"event":"shutdown"}"#,
            r#"[1, 2]"#,
            r#"{"t_s": 1.0}"#,
            "not json",
        ] {
            assert_eq!(m(line), None, "{line}");
        }
    }
}
