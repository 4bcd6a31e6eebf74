//! The lines the daemon sends besides events: the [`Hello`] greeting and the [`Response`] to
//! each request; [`ServerLine`] classifies any line a client reads.

use crate::error::ErrorBody;
use crate::event::Event;
use crate::values::Workspace;
use crate::RequestId;
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// First line the daemon sends on every connection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    /// Always [`crate::PROTOCOL_NAME`].
    pub protocol: String,
    /// [`crate::PROTOCOL_VERSION`] of the daemon.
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

/// One response line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Response {
    /// The request's id; `null` when the line was too broken to find it.
    pub id: Option<RequestId>,
    /// Whether the command succeeded.
    pub ok: bool,
    /// The result of a successful command (one of the types of [`crate::results`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub result: Option<Value>,
    /// The error of a failed command.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<ErrorBody>,
}

impl Response {
    /// A successful response with a typed result.
    pub fn ok<T: Serialize>(id: RequestId, result: &T) -> Self {
        Response::ok_value(
            id,
            serde_json::to_value(result).expect("results always serialize"),
        )
    }

    /// A successful response with a result already in JSON form (a weights document).
    pub fn ok_value(id: RequestId, result: Value) -> Self {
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

/// Anything the daemon sends, for clients.
#[derive(Debug, Clone, PartialEq)]
pub enum ServerLine {
    /// The greeting.
    Hello(Hello),
    /// A response to a request.
    Response(Response),
    /// An event.
    Event(Event),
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
    use crate::error::ErrorCode;
    use crate::event::FaultEvent;
    use crate::values::Fault;

    #[test]
    fn server_lines_are_classified() {
        let resp = Response::err(None, ErrorBody::new(ErrorCode::TooLarge, "x")).to_line();
        assert!(matches!(
            ServerLine::parse(&resp),
            Ok(ServerLine::Response(_))
        ));
        let ev = Event::Fault(FaultEvent {
            t_s: 0.25,
            fault: Fault::EncoderRead,
        });
        assert_eq!(
            ServerLine::parse(&ev.to_line()).unwrap(),
            ServerLine::Event(ev)
        );
        let hello = Hello {
            protocol: crate::PROTOCOL_NAME.into(),
            protocol_version: crate::PROTOCOL_VERSION,
            daemon_version: "0.1.0".into(),
            axes: vec!["x".into(), "y".into()],
            workspace: Workspace {
                min_um: [0.5, 0.5],
                max_um: [18.0, 18.0],
            },
            rate_hz: 10_000.0,
            auth_required: false,
        };
        let line = serde_json::to_string(&hello).unwrap();
        assert_eq!(ServerLine::parse(&line).unwrap(), ServerLine::Hello(hello));
        assert!(ServerLine::parse("[1]").is_err());
        assert!(ServerLine::parse(r#"{"x":1}"#).is_err());
    }
}
