//! The stable error codes of the protocol and the `error` member of a failed response.

use serde::{Deserialize, Serialize};
use std::fmt;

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
    /// The named thing does not exist (a recording `record_fetch` or `record_delete` names).
    NotFound,
    /// Authentication is required first, or the token is wrong.
    Unauthorized,
    /// The line is longer than [`MAX_LINE_BYTES`](crate::MAX_LINE_BYTES).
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
    pub const ALL: [ErrorCode; 12] = [
        ErrorCode::BadRequest,
        ErrorCode::UnknownCommand,
        ErrorCode::OutOfRange,
        ErrorCode::Busy,
        ErrorCode::Fault,
        ErrorCode::NotTrained,
        ErrorCode::Io,
        ErrorCode::NotFound,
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
            ErrorCode::NotFound => "not_found",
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

/// The message of `not_trained` for a save of untrained weights (the daemon's `save`, and
/// `pas-cli save FILE`, which refuses the same fetched document).
pub const NOTHING_TO_SAVE: &str =
    "nothing to save: the compensator is untrained and no learned correction or hysteresis \
     model is held (train it, learn a trajectory with `track ... --learn`, run `calibrate \
     --hysteresis`, or load weights first)";

/// The `error` member of a failed response.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ErrorBody {
    /// Stable code to match on.
    pub code: ErrorCode,
    /// Human-readable explanation naming the offending field or value.
    pub message: String,
    /// Set when the command had been accepted and was running, and this error ended it: what
    /// was running (`"the move"`, `"the trajectory"`). Absent when the command was refused
    /// before it started, so a client can tell "refused" from "ended by a fault".
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub during: Option<String>,
}

impl ErrorBody {
    /// A new error body (a refusal: `during` unset).
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        ErrorBody {
            code,
            message: message.into(),
            during: None,
        }
    }

    /// The same error, marked as having ended the running `what`.
    pub fn ended(mut self, what: impl Into<String>) -> Self {
        self.during = Some(what.into());
        self
    }
}

impl fmt::Display for ErrorBody {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.code, self.message)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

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
    fn during_is_sent_only_when_set() {
        let refused = ErrorBody::new(ErrorCode::Fault, "fault latched");
        assert_eq!(
            serde_json::to_value(&refused).unwrap(),
            json!({"code": "fault", "message": "fault latched"})
        );
        let ended = refused.clone().ended("the trajectory");
        let v = serde_json::to_value(&ended).unwrap();
        assert_eq!(v["during"], "the trajectory");
        let back: ErrorBody = serde_json::from_value(v).unwrap();
        assert_eq!(back, ended);
        let old: ErrorBody =
            serde_json::from_value(json!({"code": "fault", "message": "x"})).unwrap();
        assert_eq!(old.during, None);
    }
}
