//! # pas-protocol — the wire between the daemon and its clients
//!
//! Every line the daemon and a client exchange is a type of this crate: the hello, each
//! request with its typed parameters, each command's result, each event, the stable error
//! codes. The daemon's server builds its answers from these types and every client
//! (`pas-cli`, the end-to-end tests, a Rust host program) reads them back with the same
//! types, so the two sides cannot drift apart. `docs/protocol.md` is the prose version.
//!
//! The crate depends on serde (and serde_json for the framing) only: it knows nothing of the
//! control math or the daemon's internals. Values the stage also has (a controller mode, a
//! fault, an activity, the workspace) have their own wire types here ([`values`]); the daemon
//! converts its stage types into them with exhaustive matches (`pas_daemon::wire`), so a new
//! stage variant without a wire form does not compile.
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
//!   `{"event": "<name>", ...}` ([`Event`]), interleaved with responses. An event line never
//!   has an `id`.
//!
//! # Strictness
//! A motion controller must never silently ignore a misspelled parameter: an unknown field, a
//! missing required field, a wrong type or a non-finite number is refused with
//! [`ErrorCode::BadRequest`] and nothing happens.
//!
//! # Layout
//! - [`values`] — wire forms of shared values: axes, mode, fault, activity, workspace, LFFC pair.
//! - [`error`] — [`ErrorCode`] and the `error` member of a failed response.
//! - [`command`] — the command table ([`CommandName`]), [`Request`] parsing, [`Command`].
//! - [`params`] — the typed parameters of each command and their checks.
//! - [`results`] — the typed result of each command, the status object.
//! - [`event`] — [`Event`], every event line the daemon sends.
//! - [`identify`] — `identify`'s parameters, result and event values.
//! - [`learn`] — learning on repeated trajectories: the `learn_cycle` event.
//! - [`recordings`] — `record_list`/`record_fetch`/`record_delete` (chunked, base64) and the
//!   live sample stream (`stream_start`, `samples`, `stream_stop`).
//! - [`reference`] — `reference`'s parameters, result and event.
//! - [`wave`] — `wave`'s parameters (a waveform per axis), results and event.
//! - [`scan`] — `scan`'s parameters, result and events (a raster scan, line by line).
//! - [`runtime_params`] — the runtime parameters: `param_list`/`param_get`/`param_set`/
//!   `param_save`, the `param_changed` event, the saved-parameters file.
//! - [`line`](mod@line) — [`Hello`], [`Response`], [`ServerLine`] (anything the daemon sends).
//! - [`client`] — the blocking `std::net` client with typed calls.
//!
//! ```no_run
//! use pas_protocol::client::{Client, ClientOptions};
//! use pas_protocol::MoveParams;
//!
//! let mut client = Client::connect(pas_protocol::DEFAULT_ADDR, &ClientOptions::default())?;
//! println!("stage workspace: {:?}", client.hello().workspace);
//! client.servo(true)?;
//! let moved = client.move_to(&MoveParams::to([Some(10.0), None]).waiting(0.122, 5.0))?;
//! println!("settled: {} at {:?} µm", moved.settled, moved.position_um);
//! let status = client.status()?;
//! println!("activity {:?}, fault {:?}", status.activity, status.fault);
//! # Ok::<(), pas_protocol::client::ClientError>(())
//! ```

pub mod client;
pub mod command;
pub mod error;
pub mod event;
pub mod hysteresis;
pub mod identify;
pub mod learn;
pub mod line;
pub mod params;
pub mod recordings;
pub mod reference;
pub mod results;
pub mod runtime_params;
pub mod scan;
pub mod values;
pub mod wave;

pub use command::{Command, CommandName, ParseFailure, Request};
pub use error::{ErrorBody, ErrorCode};
pub use event::Event;
pub use hysteresis::*;
pub use identify::*;
pub use learn::*;
pub use line::{Hello, Response, ServerLine};
pub use params::*;
pub use reference::*;
pub use results::*;
pub use runtime_params::{
    ParamChanged, ParamGetParams, ParamInfo, ParamListResult, ParamSaveResult, ParamSetParams,
    ParamSetResult, ParamValue, SavedParams, PARAMS_FILE, SAVED_PARAMS_VERSION,
};
pub use scan::*;
pub use values::*;
pub use wave::*;

/// Protocol name in the hello line.
pub const PROTOCOL_NAME: &str = "pas";

/// Protocol version in the hello line. Bumped on any incompatible change of this crate.
pub const PROTOCOL_VERSION: u32 = 1;

/// Longest accepted line in bytes, newline included. Large enough for a weights document of
/// the biggest network (32 hidden neurons, four inputs: a few hundred numbers), small enough
/// that a client cannot make the daemon buffer without bound.
pub const MAX_LINE_BYTES: usize = 64 * 1024;

/// Default TCP port of the daemon.
pub const DEFAULT_PORT: u16 = 7700;

/// Default address of the daemon (and what it listens on by default): loopback, port
/// [`DEFAULT_PORT`].
pub const DEFAULT_ADDR: &str = "127.0.0.1:7700";

/// Request id: any JSON integer that fits an `i64`.
pub type RequestId = i64;

#[cfg(test)]
mod tests {
    #[test]
    fn default_addr_uses_the_default_port() {
        let addr: std::net::SocketAddr = super::DEFAULT_ADDR.parse().unwrap();
        assert_eq!(addr.port(), super::DEFAULT_PORT);
        assert!(addr.ip().is_loopback());
    }
}
