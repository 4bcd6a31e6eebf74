//! Conversions between the stage's types (`pas_core`) and their wire forms (`pas_protocol`).
//!
//! `pas-protocol` depends on serde only, so the mapping lives here, beside both. Every
//! conversion is an exhaustive `match`: a stage variant added without a wire form, or a stage
//! error without an error code, does not compile — nothing goes through a string and nothing
//! falls back to `internal`.

use pas_core::compensator::NnVariant;
use pas_core::lffc::LffcConfig;
use pas_core::raster::RasterError;
use pas_core::stage::{ActivityKind, CommandError, FaultKind, ParamError, StageEvent};
use pas_core::train::TrainStopReason;
use pas_core::{Mode, Workspace};
use pas_protocol as wire;
use pas_protocol::event::{
    CalibrationDone, FaultEvent, IdentifyDone, IdentifyPoint, IdentifyRelay, ModeChanged,
    MoveSettled, TrackDone, TrainDone, TrainProgress,
};
use pas_protocol::{ErrorBody, ErrorCode, Event};

pub use crate::identify::axis_name;

/// The wire form of a stage value.
pub trait ToWire {
    /// The `pas_protocol` type.
    type Wire;
    /// Converts.
    fn to_wire(&self) -> Self::Wire;
}

/// A stage value from its wire form.
pub trait FromWire<W> {
    /// Converts.
    fn from_wire(w: W) -> Self;
}

impl ToWire for Mode {
    type Wire = wire::Mode;
    fn to_wire(&self) -> wire::Mode {
        match self {
            Mode::Open => wire::Mode::Open,
            Mode::Lffc => wire::Mode::Lffc,
            Mode::LffcNn => wire::Mode::LffcNn,
            Mode::Pi => wire::Mode::Pi,
            Mode::PiLffc => wire::Mode::PiLffc,
            Mode::PiNn => wire::Mode::PiNn,
            Mode::PiPim => wire::Mode::PiPim,
        }
    }
}

impl FromWire<wire::Mode> for Mode {
    fn from_wire(m: wire::Mode) -> Mode {
        match m {
            wire::Mode::Open => Mode::Open,
            wire::Mode::Lffc => Mode::Lffc,
            wire::Mode::LffcNn => Mode::LffcNn,
            wire::Mode::Pi => Mode::Pi,
            wire::Mode::PiLffc => Mode::PiLffc,
            wire::Mode::PiNn => Mode::PiNn,
            wire::Mode::PiPim => Mode::PiPim,
        }
    }
}

impl ToWire for NnVariant {
    type Wire = wire::NnVariant;
    fn to_wire(&self) -> wire::NnVariant {
        match self {
            NnVariant::Two => wire::NnVariant::Two,
            NnVariant::One => wire::NnVariant::One,
            NnVariant::State => wire::NnVariant::State,
        }
    }
}

impl FromWire<wire::NnVariant> for NnVariant {
    fn from_wire(v: wire::NnVariant) -> NnVariant {
        match v {
            wire::NnVariant::Two => NnVariant::Two,
            wire::NnVariant::One => NnVariant::One,
            wire::NnVariant::State => NnVariant::State,
        }
    }
}

impl ToWire for FaultKind {
    type Wire = wire::Fault;
    fn to_wire(&self) -> wire::Fault {
        match self {
            FaultKind::EncoderRead => wire::Fault::EncoderRead,
            FaultKind::EncoderNonFinite => wire::Fault::EncoderNonFinite,
            FaultKind::EncoderJump => wire::Fault::EncoderJump,
            FaultKind::OutputNonFinite => wire::Fault::OutputNonFinite,
            FaultKind::MissedDeadlines => wire::Fault::MissedDeadlines,
            FaultKind::PlantWrite => wire::Fault::PlantWrite,
        }
    }
}

impl ToWire for ActivityKind {
    type Wire = wire::Activity;
    fn to_wire(&self) -> wire::Activity {
        match self {
            ActivityKind::Idle => wire::Activity::Idle,
            ActivityKind::Moving => wire::Activity::Moving,
            ActivityKind::Tracking => wire::Activity::Tracking,
            ActivityKind::Training => wire::Activity::Training,
            ActivityKind::Calibrating => wire::Activity::Calibrating,
            ActivityKind::Identifying => wire::Activity::Identifying,
            ActivityKind::Referencing => wire::Activity::Referencing,
            ActivityKind::Waving => wire::Activity::Waving,
            ActivityKind::Scanning => wire::Activity::Scanning,
        }
    }
}

impl ToWire for TrainStopReason {
    type Wire = wire::TrainEndReason;
    fn to_wire(&self) -> wire::TrainEndReason {
        match self {
            TrainStopReason::Requested => wire::TrainEndReason::Requested,
            TrainStopReason::Budget => wire::TrainEndReason::Budget,
            TrainStopReason::Plateau => wire::TrainEndReason::Plateau,
        }
    }
}

impl ToWire for Workspace {
    type Wire = wire::Workspace;
    fn to_wire(&self) -> wire::Workspace {
        wire::Workspace {
            min_um: self.min_um,
            max_um: self.max_um,
        }
    }
}

impl ToWire for LffcConfig {
    type Wire = wire::LffcPair;
    fn to_wire(&self) -> wire::LffcPair {
        wire::LffcPair {
            b_min_um: self.b_min_um,
            dv_min: self.dv_min,
            b_max_um: self.b_max_um,
            dv_max: self.dv_max,
        }
    }
}

impl<T: ToWire> ToWire for [T; 2] {
    type Wire = [T::Wire; 2];
    fn to_wire(&self) -> [T::Wire; 2] {
        [self[0].to_wire(), self[1].to_wire()]
    }
}

/// The error code of a stage refusal.
pub fn error_code(e: &CommandError) -> ErrorCode {
    match e {
        CommandError::OutOfRange(_)
        | CommandError::RelativeOutOfRange { .. }
        | CommandError::SoftLimit { .. }
        | CommandError::TrackSoftLimit { .. } => ErrorCode::OutOfRange,
        CommandError::Wave(w) if w.is_limit() => ErrorCode::OutOfRange,
        CommandError::Wave(_) => ErrorCode::BadRequest,
        CommandError::Scan(RasterError::Bad(_)) => ErrorCode::BadRequest,
        CommandError::Scan(
            RasterError::OutOfRange { .. }
            | RasterError::TooFast { .. }
            | RasterError::TooFastForFeedforward { .. },
        ) => ErrorCode::OutOfRange,
        CommandError::Param(ParamError::Refused { .. }) => ErrorCode::BadRequest,
        CommandError::Param(ParamError::Busy { .. }) => ErrorCode::Busy,
        CommandError::BadRequest(_) => ErrorCode::BadRequest,
        CommandError::Busy(_) => ErrorCode::Busy,
        CommandError::Fault(_) => ErrorCode::Fault,
        CommandError::NotTrained(_) => ErrorCode::NotTrained,
    }
}

/// The protocol error of a stage refusal: its code and the stage's message.
pub fn command_error(e: &CommandError) -> ErrorBody {
    ErrorBody::new(error_code(e), e.to_string())
}

/// The event line of a stage event that happened in the tick at loop time `t_s`, when the
/// measured position was `position_um`.
pub fn stage_event(t_s: f64, event: &StageEvent, position_um: [f64; 2]) -> Event {
    match *event {
        StageEvent::MoveSettled { settle_s } => Event::MoveSettled(MoveSettled {
            t_s,
            position_um,
            settle_s,
        }),
        StageEvent::TrackDone {
            max_error_um,
            rms_error_um,
        } => Event::TrackDone(TrackDone {
            t_s,
            max_error_um,
            rms_error_um,
        }),
        StageEvent::WaveDone {
            max_error_um,
            rms_error_um,
            cycles,
            stopped,
        } => Event::WaveDone(pas_protocol::WaveDone {
            t_s,
            max_error_um,
            rms_error_um,
            cycles,
            stopped,
        }),
        StageEvent::LearnCycle {
            cycle,
            max_error_um,
            rms_error_um,
            peak_correction_duty,
        } => Event::LearnCycle(pas_protocol::LearnCycle {
            t_s,
            cycle,
            max_error_um,
            rms_error_um,
            peak_correction_duty,
        }),
        StageEvent::TrainProgress(p) => Event::TrainProgress(TrainProgress {
            t_s,
            sse: p.sse,
            measurements: p.measurements,
            elapsed_s: p.elapsed_s,
        }),
        StageEvent::TrainDone { reason, sse } => Event::TrainDone(TrainDone {
            t_s,
            reason: reason.to_wire(),
            sse,
        }),
        StageEvent::CalibrationDone {
            lffc,
            applied,
            max_error_um,
        } => Event::CalibrationDone(CalibrationDone {
            t_s,
            lffc: lffc.to_wire(),
            applied,
            max_error_um,
        }),
        StageEvent::IdentifyPoint { axis, point } => Event::IdentifyPoint(IdentifyPoint {
            t_s,
            axis: axis_name(axis),
            point: point.to_wire(),
        }),
        StageEvent::IdentifyRelay { axis, relay } => Event::IdentifyRelay(IdentifyRelay {
            t_s,
            axis: axis_name(axis),
            relay: relay.to_wire(),
        }),
        StageEvent::IdentifyDone {
            axes,
            operating_point_um,
            stopped,
        } => Event::IdentifyDone(IdentifyDone {
            t_s,
            axes,
            operating_point_um,
            stopped: stopped.map(|s| s.to_wire()),
        }),
        StageEvent::HysteresisSwept { axes, samples } => {
            Event::HysteresisSwept(wire::HysteresisSwept { t_s, axes, samples })
        }
        StageEvent::ReferenceDone { axes, shift_um } => Event::ReferenceDone(wire::ReferenceDone {
            t_s,
            axes,
            shift_um,
        }),
        StageEvent::ScanLineStart { line } => {
            Event::ScanLineStart(pas_protocol::ScanLineStart { t_s, line })
        }
        StageEvent::ScanLine {
            line,
            max_error_um,
            rms_error_um,
        } => Event::ScanLine(pas_protocol::ScanLineEnd {
            t_s,
            line,
            max_error_um,
            rms_error_um,
        }),
        StageEvent::ScanFrame {
            frame,
            max_error_um,
            rms_error_um,
            peak_correction_duty,
        } => Event::ScanFrame(pas_protocol::ScanFrame {
            t_s,
            frame,
            max_error_um,
            rms_error_um,
            peak_correction_duty,
        }),
        StageEvent::ScanDone {
            lines,
            max_error_um,
            rms_error_um,
            stopped,
        } => Event::ScanDone(pas_protocol::ScanDone {
            t_s,
            lines,
            max_error_um,
            rms_error_um,
            stopped,
        }),
        StageEvent::ParamChanged { param, old, new } => {
            Event::ParamChanged(pas_protocol::ParamChanged {
                t_s,
                name: param.name().to_string(),
                old: old.to_wire(),
                new: new.to_wire(),
            })
        }
        StageEvent::Fault(kind) => Event::Fault(FaultEvent {
            t_s,
            fault: kind.to_wire(),
        }),
        StageEvent::ModeChanged(mode) => Event::ModeChanged(ModeChanged {
            t_s,
            mode: mode.to_wire(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The wire strings of the stage's own serde names and of the protocol agree, so the
    /// config file, the weights file and the wire name each value the same way.
    #[test]
    fn wire_names_agree_with_the_stage_names() {
        for m in Mode::ALL {
            assert_eq!(m.to_wire().as_str(), m.as_str());
            assert_eq!(Mode::from_wire(m.to_wire()), m);
        }
        for v in [NnVariant::Two, NnVariant::One, NnVariant::State] {
            assert_eq!(v.to_wire().as_str(), v.as_str());
            assert_eq!(NnVariant::from_wire(v.to_wire()), v);
        }
        for f in [
            FaultKind::EncoderRead,
            FaultKind::EncoderNonFinite,
            FaultKind::EncoderJump,
            FaultKind::OutputNonFinite,
            FaultKind::MissedDeadlines,
            FaultKind::PlantWrite,
        ] {
            assert_eq!(f.to_wire().as_str(), f.as_str());
        }
        for r in [
            TrainStopReason::Requested,
            TrainStopReason::Budget,
            TrainStopReason::Plateau,
        ] {
            assert_eq!(r.to_wire().as_str(), r.as_str());
        }
        for a in [
            ActivityKind::Idle,
            ActivityKind::Moving,
            ActivityKind::Tracking,
            ActivityKind::Training,
            ActivityKind::Calibrating,
            ActivityKind::Identifying,
            ActivityKind::Referencing,
            ActivityKind::Waving,
        ] {
            assert_eq!(
                serde_json::to_value(a.to_wire()).unwrap(),
                serde_json::to_value(a).unwrap()
            );
        }
    }

    #[test]
    fn every_stage_error_has_its_own_code() {
        let cases = [
            (CommandError::OutOfRange("o"), ErrorCode::OutOfRange),
            (CommandError::BadRequest("b"), ErrorCode::BadRequest),
            (CommandError::Busy("b"), ErrorCode::Busy),
            (
                CommandError::Fault(FaultKind::EncoderJump),
                ErrorCode::Fault,
            ),
            (CommandError::NotTrained("n"), ErrorCode::NotTrained),
            (
                CommandError::RelativeOutOfRange {
                    axis: 0,
                    from_um: 1.0,
                    delta_um: -2.0,
                    target_um: -1.0,
                    min_um: 0.5,
                    max_um: 18.0,
                    soft: false,
                },
                ErrorCode::OutOfRange,
            ),
            (
                CommandError::SoftLimit {
                    axis: 1,
                    target_um: 13.0,
                    min_um: 5.0,
                    max_um: 12.0,
                },
                ErrorCode::OutOfRange,
            ),
            (
                CommandError::TrackSoftLimit {
                    axis: 0,
                    min_um: 5.0,
                    max_um: 12.0,
                },
                ErrorCode::OutOfRange,
            ),
            (
                CommandError::Param(ParamError::Refused {
                    param: pas_core::stage::Param::Kp(0),
                    value: pas_core::stage::ParamValue::Number(1.0),
                    range: pas_core::stage::ParamRange::Bool,
                }),
                ErrorCode::BadRequest,
            ),
            (
                CommandError::Param(ParamError::Busy {
                    param: pas_core::stage::Param::Kp(0),
                    activity: ActivityKind::Training,
                }),
                ErrorCode::Busy,
            ),
        ];
        for (e, code) in cases {
            let body = command_error(&e);
            assert_eq!(body.code, code, "{e:?}");
            assert_ne!(body.code, ErrorCode::Internal);
            assert_eq!(body.message, e.to_string());
        }
    }

    #[test]
    fn stage_events_become_typed_event_lines() {
        let settled = StageEvent::MoveSettled {
            settle_s: [0.0035, 0.0],
        };
        let e = stage_event(1.25, &settled, [3.0, 4.0]);
        assert_eq!(
            serde_json::to_value(&e).unwrap(),
            serde_json::json!({"event": "move_settled", "t_s": 1.25, "position_um": [3.0, 4.0],
                               "settle_s": [0.0035, 0.0]})
        );
        let e = stage_event(
            2.0,
            &StageEvent::TrainDone {
                reason: TrainStopReason::Plateau,
                sse: [0.5, 0.25],
            },
            [0.0, 0.0],
        );
        assert_eq!(
            serde_json::to_value(&e).unwrap(),
            serde_json::json!({"event": "train_done", "t_s": 2.0, "reason": "plateau", "sse": [0.5, 0.25]})
        );
    }
}
