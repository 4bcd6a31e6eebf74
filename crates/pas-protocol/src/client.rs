//! A small blocking client of the protocol over `std::net`, with one typed method per
//! command, for `pas-cli`, the end-to-end tests and any Rust host program.
//!
//! ```no_run
//! use pas_protocol::client::{Client, ClientOptions};
//! use pas_protocol::{Event, MoveParams};
//! use std::time::Duration;
//!
//! let mut client = Client::connect("127.0.0.1:7700", &ClientOptions::default())?;
//! client.servo(true)?;
//! client.move_to(&MoveParams::to([Some(10.0), Some(5.0)]))?;
//! while let Some(event) = client.next_event(Duration::from_secs(5))? {
//!     if let Event::MoveSettled(s) = event {
//!         println!("settled at {:?} µm", s.position_um);
//!         break;
//!     }
//! }
//! # Ok::<(), pas_protocol::client::ClientError>(())
//! ```
//!
//! Event lines that arrive while a request waits for its response are queued (up to
//! [`MAX_QUEUED_EVENTS`], oldest dropped first) and returned by [`Client::next_event`], or
//! handed to a callback with [`Client::call_with_events`].

use crate::command::{request_value, CommandName};
use crate::error::{ErrorBody, ErrorCode};
use crate::event::Event;
use crate::line::{Hello, ServerLine};
use crate::params::*;
use crate::results::*;
use crate::values::{Axes, Mode, Workspace};
use crate::{RequestId, MAX_LINE_BYTES, PROTOCOL_NAME, PROTOCOL_VERSION};
use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::Value;
use std::collections::VecDeque;
use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

/// Most events kept while nobody reads them.
pub const MAX_QUEUED_EVENTS: usize = 10_000;

/// Errors of the client. [`ClientError::Refused`] is the daemon saying no (with its stable
/// code); everything else is about reaching or talking to it.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// No connection could be made.
    #[error("cannot connect to {addr}: {source}")]
    Connect {
        /// The address tried.
        addr: String,
        /// The OS error.
        source: io::Error,
    },
    /// The daemon refused the token (or asked for one that was not given).
    #[error("authentication failed: {0}")]
    Auth(String),
    /// The daemon answered with an error.
    #[error("daemon refused `{cmd}`: {code}: {message}")]
    Refused {
        /// The command refused.
        cmd: String,
        /// Stable code.
        code: ErrorCode,
        /// Human explanation.
        message: String,
        /// What was running when this error ended it (`None`: refused before it started).
        during: Option<String>,
    },
    /// No response in time.
    #[error("no response from the daemon within {0:?}")]
    Timeout(Duration),
    /// The daemon closed the connection.
    #[error("the daemon closed the connection")]
    Closed,
    /// The daemon sent something that is not this protocol.
    #[error("protocol error: {0}")]
    Protocol(String),
    /// Reading or writing the socket failed.
    #[error("connection error: {0}")]
    Io(#[from] io::Error),
}

impl ClientError {
    /// The daemon's error code if the daemon refused the request.
    pub fn code(&self) -> Option<ErrorCode> {
        match self {
            ClientError::Refused { code, .. } => Some(*code),
            _ => None,
        }
    }
}

/// How to connect.
#[derive(Debug, Clone)]
pub struct ClientOptions {
    /// Time limit to establish the TCP connection and receive the hello.
    pub connect_timeout: Duration,
    /// Time limit for each response; `None` waits forever (long `track` or `calibrate`).
    pub response_timeout: Option<Duration>,
    /// Token to send with `auth` right after the hello (if the daemon requires one).
    pub token: Option<String>,
}

impl Default for ClientOptions {
    fn default() -> Self {
        ClientOptions {
            connect_timeout: Duration::from_secs(5),
            response_timeout: Some(Duration::from_secs(120)),
            token: None,
        }
    }
}

/// Reads newline-terminated lines of at most [`MAX_LINE_BYTES`] from a blocking stream whose
/// read timeout may fire: partial lines stay buffered across timeouts.
#[derive(Debug, Default)]
pub struct LineBuffer {
    buf: Vec<u8>,
}

impl LineBuffer {
    /// Takes the next complete line out of the buffer, if there is one (without `\n`).
    pub fn take_line(&mut self) -> Option<Vec<u8>> {
        let pos = self.buf.iter().position(|&b| b == b'\n')?;
        let mut line: Vec<u8> = self.buf.drain(..=pos).collect();
        line.pop();
        if line.last() == Some(&b'\r') {
            line.pop();
        }
        Some(line)
    }

    /// Reads once from `r` into the buffer. `Ok(false)` at end of stream.
    pub fn fill<R: Read>(&mut self, r: &mut R) -> io::Result<bool> {
        let mut chunk = [0u8; 8192];
        let n = r.read(&mut chunk)?;
        if n == 0 {
            return Ok(false);
        }
        self.buf.extend_from_slice(&chunk[..n]);
        if self.buf.len() > MAX_LINE_BYTES && !self.buf[..MAX_LINE_BYTES].contains(&b'\n') {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                format!("line longer than {MAX_LINE_BYTES} bytes"),
            ));
        }
        Ok(true)
    }
}

/// A connection to the daemon.
#[derive(Debug)]
pub struct Client {
    stream: TcpStream,
    lines: LineBuffer,
    hello: Hello,
    next_id: RequestId,
    events: VecDeque<Event>,
    response_timeout: Option<Duration>,
    peer: SocketAddr,
}

fn is_timeout(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
    )
}

impl Client {
    /// Connects, reads the hello and authenticates if a token is given.
    pub fn connect(addr: impl ToSocketAddrs, opts: &ClientOptions) -> Result<Client, ClientError> {
        let addrs: Vec<SocketAddr> = addr
            .to_socket_addrs()
            .map_err(|source| ClientError::Connect {
                addr: "(unresolved)".into(),
                source,
            })?
            .collect();
        let mut last = None;
        let mut stream = None;
        for a in &addrs {
            match TcpStream::connect_timeout(a, opts.connect_timeout) {
                Ok(s) => {
                    stream = Some((s, *a));
                    break;
                }
                Err(e) => last = Some((a.to_string(), e)),
            }
        }
        let (stream, peer) = match stream {
            Some(s) => s,
            None => {
                let (addr, source) = last.unwrap_or_else(|| {
                    (
                        "(no address)".into(),
                        io::Error::new(io::ErrorKind::NotFound, "address resolved to nothing"),
                    )
                });
                return Err(ClientError::Connect { addr, source });
            }
        };
        stream.set_nodelay(true)?;
        let mut client = Client {
            stream,
            lines: LineBuffer::default(),
            // Replaced by the daemon's hello below.
            hello: Hello {
                protocol: String::new(),
                protocol_version: 0,
                daemon_version: String::new(),
                axes: Vec::new(),
                workspace: Workspace {
                    min_um: [0.0; 2],
                    max_um: [0.0; 2],
                },
                rate_hz: 0.0,
                auth_required: false,
            },
            next_id: 1,
            events: VecDeque::new(),
            response_timeout: opts.response_timeout,
            peer,
        };
        let deadline = Instant::now() + opts.connect_timeout;
        loop {
            match client.read_line(Some(deadline))? {
                ServerLine::Hello(h) => {
                    client.hello = h;
                    break;
                }
                ServerLine::Response(r) => {
                    // The daemon refuses a connection (too many clients) with one error line.
                    let e = r.error.unwrap_or_else(|| {
                        ErrorBody::new(ErrorCode::Internal, "response before hello")
                    });
                    return Err(ClientError::Refused {
                        cmd: "connect".into(),
                        code: e.code,
                        message: e.message,
                        during: e.during,
                    });
                }
                ServerLine::Event(e) => client.push_event(e),
            }
        }
        if client.hello.protocol != PROTOCOL_NAME {
            return Err(ClientError::Protocol(format!(
                "peer speaks `{}`, not `{PROTOCOL_NAME}`",
                client.hello.protocol
            )));
        }
        if client.hello.protocol_version != PROTOCOL_VERSION {
            return Err(ClientError::Protocol(format!(
                "daemon speaks protocol version {}, this client {PROTOCOL_VERSION}",
                client.hello.protocol_version
            )));
        }
        match (&opts.token, client.hello.auth_required) {
            (Some(token), true) => {
                client.auth(token)?;
            }
            (None, true) => {
                return Err(ClientError::Auth(
                    "the daemon requires a token (give one, e.g. from its token file)".into(),
                ))
            }
            _ => {}
        }
        Ok(client)
    }

    /// The daemon's hello.
    pub fn hello(&self) -> &Hello {
        &self.hello
    }

    /// The daemon's address.
    pub fn peer(&self) -> SocketAddr {
        self.peer
    }

    /// Changes the response time limit (`None` = forever).
    pub fn set_response_timeout(&mut self, timeout: Option<Duration>) {
        self.response_timeout = timeout;
    }

    /// Sends `auth`. A wrong token is [`ClientError::Auth`].
    pub fn auth(&mut self, token: &str) -> Result<AuthResult, ClientError> {
        let params = AuthParams {
            token: token.to_string(),
        };
        match self.call(CommandName::Auth, &params) {
            Err(ClientError::Refused { message, .. }) => Err(ClientError::Auth(message)),
            r => r,
        }
    }

    /// Sends command `name` with `params` (a parameter type of [`crate::params`], or
    /// [`NoParams`]) and waits for its response, read as `T`; events that arrive meanwhile
    /// are queued for [`Client::next_event`].
    pub fn call<T: DeserializeOwned>(
        &mut self,
        name: CommandName,
        params: &impl Serialize,
    ) -> Result<T, ClientError> {
        let mut queued = Vec::new();
        let r = self.call_with_events(name, params, |e| queued.push(e.clone()));
        for e in queued {
            self.push_event(e);
        }
        r
    }

    /// Like [`Client::call`], handing each event that arrives before the response to
    /// `on_event` instead of queueing it.
    pub fn call_with_events<T: DeserializeOwned>(
        &mut self,
        name: CommandName,
        params: &impl Serialize,
        mut on_event: impl FnMut(&Event),
    ) -> Result<T, ClientError> {
        let malformed = |e: serde_json::Error| {
            ClientError::Protocol(format!("the result of `{name}` is malformed: {e}"))
        };
        let id = self.send(name, params)?;
        let deadline = self.response_timeout.map(|t| Instant::now() + t);
        loop {
            let text = self.read_text(deadline)?;
            // The daemon writes a response's `id` first (an event's `event`): read the
            // answer straight into `T`, without the JSON tree in between.
            if text.starts_with("{\"id\":") {
                if let Ok(r) = serde_json::from_str::<TypedResponse<T>>(&text) {
                    if r.id == Some(id) {
                        return match (r.ok, r.result) {
                            (true, Some(v)) => Ok(v),
                            (true, None) => serde_json::from_value(Value::Null).map_err(malformed),
                            (false, _) => Err(refusal(name, r.error)),
                        };
                    }
                }
            }
            let line = ServerLine::parse(&text).map_err(ClientError::Protocol)?;
            if let Some(result) = self.answer_of(name, id, line, &mut on_event)? {
                return serde_json::from_value(result).map_err(malformed);
            }
        }
    }

    /// Sends command `name` and returns its result as JSON (for results that are documents,
    /// like `weights_get`, and for scripts that pass parameters through).
    pub fn request(
        &mut self,
        name: CommandName,
        params: &impl Serialize,
    ) -> Result<Value, ClientError> {
        let mut queued = Vec::new();
        let r = self.request_with_events(name, params, |e| queued.push(e.clone()));
        for e in queued {
            self.push_event(e);
        }
        r
    }

    fn request_with_events(
        &mut self,
        name: CommandName,
        params: &impl Serialize,
        mut on_event: impl FnMut(&Event),
    ) -> Result<Value, ClientError> {
        let id = self.send(name, params)?;
        let deadline = self.response_timeout.map(|t| Instant::now() + t);
        loop {
            let line = self.read_line(deadline)?;
            if let Some(result) = self.answer_of(name, id, line, &mut on_event)? {
                return Ok(result);
            }
        }
    }

    /// What `line` means to a caller waiting for the response `id` to `name`: its result
    /// (`Some`), its refusal or a protocol error (`Err`), or nothing yet (`None`: an event,
    /// handed to `on_event`).
    fn answer_of(
        &mut self,
        name: CommandName,
        id: RequestId,
        line: ServerLine,
        on_event: &mut impl FnMut(&Event),
    ) -> Result<Option<Value>, ClientError> {
        match line {
            ServerLine::Response(r) if r.id == Some(id) => {
                if r.ok {
                    Ok(Some(r.result.unwrap_or(Value::Null)))
                } else {
                    Err(refusal(name, r.error))
                }
            }
            ServerLine::Response(r) => Err(ClientError::Protocol(format!(
                "response for id {:?} while waiting for id {id}: {:?}",
                r.id, r.error
            ))),
            ServerLine::Event(e) => {
                on_event(&e);
                Ok(None)
            }
            ServerLine::Hello(_) => Err(ClientError::Protocol("second hello".into())),
        }
    }

    /// Sends a request without waiting; returns its id. Use [`Client::read`] to read what the
    /// daemon sends.
    pub fn send(
        &mut self,
        name: CommandName,
        params: &impl Serialize,
    ) -> Result<RequestId, ClientError> {
        let params =
            serde_json::to_value(params).map_err(|e| ClientError::Protocol(e.to_string()))?;
        if !(params.is_object() || params.is_null()) {
            return Err(ClientError::Protocol(format!(
                "parameters must be a JSON object, got {params}"
            )));
        }
        let id = self.next_id;
        self.next_id += 1;
        let mut line = serde_json::to_vec(&request_value(id, name, params))
            .map_err(|e| ClientError::Protocol(e.to_string()))?;
        line.push(b'\n');
        self.stream.write_all(&line)?;
        Ok(id)
    }

    /// `status`.
    pub fn status(&mut self) -> Result<StatusResult, ClientError> {
        self.call(CommandName::Status, &NoParams {})
    }

    /// `move`: a point-to-point move (with `wait`, answered when settled or at the timeout).
    pub fn move_to(&mut self, params: &MoveParams) -> Result<MoveResult, ClientError> {
        self.call(CommandName::Move, params)
    }

    /// `drive`: open-loop duties, servo off.
    pub fn drive(&mut self, duty: Axes<f64>) -> Result<DriveResult, ClientError> {
        self.call(CommandName::Drive, &DriveParams { duty })
    }

    /// `mode`.
    pub fn set_mode(&mut self, mode: Mode) -> Result<ModeResult, ClientError> {
        self.call(CommandName::Mode, &ModeParams { mode })
    }

    /// `servo`.
    pub fn servo(&mut self, on: bool) -> Result<ServoResult, ClientError> {
        self.call(CommandName::Servo, &ServoParams { on })
    }

    /// `stop`: end the activity, hold where the stage is.
    pub fn stop(&mut self) -> Result<StopResult, ClientError> {
        self.call(CommandName::Stop, &NoParams {})
    }

    /// `reset`: clear a latched fault.
    pub fn reset(&mut self) -> Result<ResetResult, ClientError> {
        self.call(CommandName::Reset, &NoParams {})
    }

    /// `track`: a trajectory (with `wait`, answered at its end with the errors).
    pub fn track(&mut self, params: &TrackParams) -> Result<TrackReply, ClientError> {
        self.call(CommandName::Track, params)
    }

    /// `scan`: a raster scan (with `wait`, answered at its end with the errors per line).
    pub fn scan(
        &mut self,
        params: &crate::scan::ScanParams,
    ) -> Result<crate::scan::ScanReply, ClientError> {
        self.call(CommandName::Scan, params)
    }

    /// `train`: start training; `train_progress` and `train_done` events follow.
    pub fn train(&mut self, params: &TrainParams) -> Result<TrainStarted, ClientError> {
        self.call(CommandName::Train, params)
    }

    /// `train_stop`.
    pub fn train_stop(&mut self) -> Result<TrainStopped, ClientError> {
        self.call(CommandName::TrainStop, &NoParams {})
    }

    /// `weights_get`: the weights document in use.
    pub fn weights_get(&mut self) -> Result<Value, ClientError> {
        self.request(CommandName::WeightsGet, &NoParams {})
    }

    /// `weights_put`: validate and load a weights document.
    pub fn weights_put(&mut self, weights: Value) -> Result<WeightsPutResult, ClientError> {
        self.call(CommandName::WeightsPut, &WeightsPutParams { weights })
    }

    /// `save`: persist the weights in use on the daemon's host.
    pub fn save(&mut self) -> Result<SaveResult, ClientError> {
        self.call(CommandName::Save, &NoParams {})
    }

    /// `record_start`.
    pub fn record_start(
        &mut self,
        params: &RecordStartParams,
    ) -> Result<RecordResult, ClientError> {
        self.call(CommandName::RecordStart, params)
    }

    /// `record_stop`.
    pub fn record_stop(&mut self) -> Result<RecordResult, ClientError> {
        self.call(CommandName::RecordStop, &NoParams {})
    }

    /// `record_list`: the recordings in the daemon's record directory.
    pub fn record_list(&mut self) -> Result<crate::recordings::RecordListResult, ClientError> {
        self.call(CommandName::RecordList, &NoParams {})
    }

    /// `record_fetch`: one chunk of a recording.
    pub fn record_fetch(
        &mut self,
        params: &crate::recordings::RecordFetchParams,
    ) -> Result<crate::recordings::RecordChunk, ClientError> {
        self.call(CommandName::RecordFetch, params)
    }

    /// Fetches the whole recording `name` chunk by chunk into `out` (memory: one chunk);
    /// returns its size. Fails with [`ClientError::Protocol`] if the file changes size
    /// meanwhile (deleted and recorded again under the same name) or a chunk is malformed.
    pub fn record_fetch_to(
        &mut self,
        name: &str,
        out: &mut impl Write,
    ) -> Result<u64, ClientError> {
        let mut offset = 0u64;
        let mut size = None;
        loop {
            let chunk = self.record_fetch(&crate::recordings::RecordFetchParams {
                name: name.to_string(),
                offset,
                max_bytes: None,
            })?;
            if *size.get_or_insert(chunk.size_bytes) != chunk.size_bytes || chunk.offset != offset {
                return Err(ClientError::Protocol(format!(
                    "recording {name} changed while it was fetched (size {size:?} -> {}); \
                     fetch it again",
                    chunk.size_bytes
                )));
            }
            let data = chunk
                .data()
                .map_err(|e| ClientError::Protocol(format!("chunk at {offset}: {e}")))?;
            out.write_all(&data)?;
            offset += data.len() as u64;
            if chunk.eof {
                out.flush()?;
                return Ok(offset);
            }
            if data.is_empty() {
                return Err(ClientError::Protocol(format!(
                    "empty chunk at {offset} before the end of {name}"
                )));
            }
        }
    }

    /// `record_delete`.
    pub fn record_delete(
        &mut self,
        name: &str,
    ) -> Result<crate::recordings::RecordDeleted, ClientError> {
        self.call(
            CommandName::RecordDelete,
            &crate::recordings::RecordDeleteParams {
                name: name.to_string(),
            },
        )
    }

    /// `stream_start`: `samples` events follow (read them with [`Client::next_event`]).
    pub fn stream_start(
        &mut self,
        params: &crate::recordings::StreamStartParams,
    ) -> Result<crate::recordings::StreamStarted, ClientError> {
        self.call(CommandName::StreamStart, params)
    }

    /// `stream_stop`: the stream's delivered and dropped counts.
    pub fn stream_stop(&mut self) -> Result<crate::recordings::StreamStopped, ClientError> {
        self.call(CommandName::StreamStop, &NoParams {})
    }

    /// `calibrate`.
    pub fn calibrate(&mut self, params: &CalibrateParams) -> Result<CalibrateReply, ClientError> {
        self.call(CommandName::Calibrate, params)
    }

    /// `subscribe`: status events at `rate_hz` (and the stage's events).
    pub fn subscribe(&mut self, rate_hz: f64) -> Result<SubscribeResult, ClientError> {
        self.call(CommandName::Subscribe, &SubscribeParams { rate_hz })
    }

    /// `unsubscribe`.
    pub fn unsubscribe(&mut self) -> Result<Empty, ClientError> {
        self.call(CommandName::Unsubscribe, &NoParams {})
    }

    /// The next event: a queued one, else one read from the socket within `timeout`
    /// (`Ok(None)` when none came). A response line read here is a protocol error (no request
    /// is outstanding through this API).
    pub fn next_event(&mut self, timeout: Duration) -> Result<Option<Event>, ClientError> {
        if let Some(e) = self.events.pop_front() {
            return Ok(Some(e));
        }
        match self.read_line(Some(Instant::now() + timeout)) {
            Ok(ServerLine::Event(e)) => Ok(Some(e)),
            Ok(other) => Err(ClientError::Protocol(format!(
                "expected an event, got {other:?}"
            ))),
            Err(ClientError::Timeout(_)) => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// Reads the next line of any kind within `timeout`.
    pub fn read(&mut self, timeout: Duration) -> Result<ServerLine, ClientError> {
        self.read_line(Some(Instant::now() + timeout))
    }

    fn push_event(&mut self, e: Event) {
        if self.events.len() >= MAX_QUEUED_EVENTS {
            self.events.pop_front();
        }
        self.events.push_back(e);
    }

    fn read_line(&mut self, deadline: Option<Instant>) -> Result<ServerLine, ClientError> {
        let text = self.read_text(deadline)?;
        ServerLine::parse(&text).map_err(ClientError::Protocol)
    }

    /// The next non-empty line, as text.
    fn read_text(&mut self, deadline: Option<Instant>) -> Result<String, ClientError> {
        loop {
            if let Some(line) = self.lines.take_line() {
                let text = String::from_utf8(line)
                    .map_err(|_| ClientError::Protocol("daemon sent non-UTF-8".into()))?;
                if text.trim().is_empty() {
                    continue;
                }
                return Ok(text);
            }
            let timeout = match deadline {
                None => None,
                Some(d) => {
                    let now = Instant::now();
                    if now >= d {
                        return Err(ClientError::Timeout(
                            self.response_timeout.unwrap_or_default(),
                        ));
                    }
                    Some((d - now).max(Duration::from_millis(1)))
                }
            };
            self.stream.set_read_timeout(timeout)?;
            match self.lines.fill(&mut self.stream) {
                Ok(true) => {}
                Ok(false) => return Err(ClientError::Closed),
                // A signal handled while the read waits (Ctrl-C in `pas-cli train`, whose
                // handler only sets a flag): a read with a timeout is not restarted by the
                // kernel even under SA_RESTART. Read again; the deadline still holds, and the
                // caller polls its flag when the call returns.
                Err(e) if is_timeout(&e) || e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) if e.kind() == io::ErrorKind::InvalidData => {
                    return Err(ClientError::Protocol(e.to_string()))
                }
                Err(e) if e.kind() == io::ErrorKind::ConnectionReset => {
                    return Err(ClientError::Closed)
                }
                Err(e) => return Err(ClientError::Io(e)),
            }
        }
    }
}

/// A response line read straight into the result type of its command.
#[derive(serde::Deserialize)]
struct TypedResponse<T> {
    id: Option<RequestId>,
    ok: bool,
    #[serde(default = "none")]
    result: Option<T>,
    #[serde(default)]
    error: Option<ErrorBody>,
}

fn none<T>() -> Option<T> {
    None
}

/// The refusal a failed response to `name` stands for.
fn refusal(name: CommandName, error: Option<ErrorBody>) -> ClientError {
    let e = error
        .unwrap_or_else(|| ErrorBody::new(ErrorCode::Internal, "failed response without error"));
    ClientError::Refused {
        cmd: name.as_str().to_string(),
        code: e.code,
        message: e.message,
        during: e.during,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::line::Response;
    use crate::values::Fault;
    use std::io::BufRead;
    use std::net::TcpListener;

    #[test]
    fn line_buffer_keeps_partial_lines() {
        let mut lb = LineBuffer::default();
        let mut data: &[u8] = b"{\"a\":1}\r\n{\"b\"";
        lb.fill(&mut data).unwrap();
        assert_eq!(lb.take_line().unwrap(), b"{\"a\":1}");
        assert!(lb.take_line().is_none());
        let mut more: &[u8] = b":2}\n";
        lb.fill(&mut more).unwrap();
        assert_eq!(lb.take_line().unwrap(), b"{\"b\":2}");
    }

    /// The greeting of the fake daemons below.
    fn test_hello() -> String {
        let hello = Hello {
            protocol: PROTOCOL_NAME.into(),
            protocol_version: PROTOCOL_VERSION,
            daemon_version: "test".into(),
            axes: vec!["x".into(), "y".into()],
            workspace: Workspace {
                min_um: [0.5; 2],
                max_um: [18.0; 2],
            },
            rate_hz: 10_000.0,
            auth_required: false,
        };
        serde_json::to_string(&hello).unwrap()
    }

    /// A fake daemon on loopback: hello, then answers a request with an event and an error,
    /// and a second one with a typed result.
    #[test]
    fn calls_report_refusals_queue_events_and_type_results() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let server = std::thread::spawn(move || {
            let (s, _) = listener.accept().unwrap();
            s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
            let mut w = s.try_clone().unwrap();
            writeln!(w, "{}", test_hello()).unwrap();
            let mut r = io::BufReader::new(s);
            let mut line = String::new();
            r.read_line(&mut line).unwrap();
            let v: Value = serde_json::from_str(&line).unwrap();
            let id = v["id"].as_i64().unwrap();
            assert_eq!(v["cmd"], "move");
            assert_eq!(v["x_um"], 99.0);
            writeln!(w, r#"{{"event":"fault","t_s":0.5,"fault":"encoder_read"}}"#).unwrap();
            let resp = Response::err(Some(id), ErrorBody::new(ErrorCode::OutOfRange, "x_um 99"));
            writeln!(w, "{}", resp.to_line()).unwrap();
            line.clear();
            r.read_line(&mut line).unwrap();
            let v: Value = serde_json::from_str(&line).unwrap();
            assert_eq!(v["cmd"], "servo");
            let id = v["id"].as_i64().unwrap();
            writeln!(
                w,
                "{}",
                Response::ok(id, &ServoResult { servo: true }).to_line()
            )
            .unwrap();
        });
        let mut c = Client::connect(addr, &ClientOptions::default()).unwrap();
        assert_eq!(c.hello().rate_hz, 10_000.0);
        let err = c.move_to(&MoveParams::to([Some(99.0), None])).unwrap_err();
        assert_eq!(err.code(), Some(ErrorCode::OutOfRange));
        assert_eq!(c.servo(true).unwrap(), ServoResult { servo: true });
        match c.next_event(Duration::from_millis(10)).unwrap().unwrap() {
            Event::Fault(f) => assert_eq!(f.fault, Fault::EncoderRead),
            other => panic!("{other:?}"),
        }
        server.join().unwrap();
        assert!(matches!(
            c.next_event(Duration::from_secs(2)),
            Err(ClientError::Closed) | Ok(None)
        ));
    }

    /// A signal handled while a call waits for its response (Ctrl-C under a flag handler)
    /// does not fail the call: the read with a timeout returns EINTR and is read again.
    #[test]
    fn a_signal_during_a_call_does_not_fail_it() {
        // SA_RESTART (as signal-hook sets it) does not restart a read with SO_RCVTIMEO.
        let flag = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        signal_hook::flag::register(signal_hook::consts::SIGUSR1, flag.clone()).unwrap();
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let (got_request, request_seen) = std::sync::mpsc::channel();
        let (may_answer, answer) = std::sync::mpsc::channel::<()>();
        let server = std::thread::spawn(move || {
            let (s, _) = listener.accept().unwrap();
            s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
            let mut w = s.try_clone().unwrap();
            writeln!(w, "{}", test_hello()).unwrap();
            let mut r = io::BufReader::new(s);
            let mut line = String::new();
            r.read_line(&mut line).unwrap();
            let v: Value = serde_json::from_str(&line).unwrap();
            got_request.send(()).unwrap();
            answer.recv_timeout(Duration::from_secs(10)).unwrap();
            let id = v["id"].as_i64().unwrap();
            let resp = Response::ok(id, &ServoResult { servo: true });
            writeln!(w, "{}", resp.to_line()).unwrap();
        });
        let (tid_tx, tid_rx) = std::sync::mpsc::channel();
        let client = std::thread::spawn(move || {
            // SAFETY: pthread_self has no preconditions.
            tid_tx.send(unsafe { libc::pthread_self() }).unwrap();
            let mut c = Client::connect(addr, &ClientOptions::default()).unwrap();
            c.servo(true)
        });
        let tid = tid_rx.recv_timeout(Duration::from_secs(10)).unwrap();
        request_seen.recv_timeout(Duration::from_secs(10)).unwrap();
        // The client is about to block (or blocks) in its read: signal it a few times, so
        // that at least one signal lands while it waits.
        for _ in 0..20 {
            // SAFETY: `tid` is the client thread, alive until it has its response, which the
            // server sends only after this loop.
            assert_eq!(unsafe { libc::pthread_kill(tid, libc::SIGUSR1) }, 0);
            std::thread::sleep(Duration::from_millis(5));
        }
        may_answer.send(()).unwrap();
        let result = client.join().unwrap();
        server.join().unwrap();
        assert!(
            flag.load(std::sync::atomic::Ordering::SeqCst),
            "the signal was handled"
        );
        assert_eq!(result.unwrap(), ServoResult { servo: true });
    }

    #[test]
    fn connect_failure_is_a_connect_error() {
        // A port bound but never listened on: refused, and reserved while `sock` lives (a
        // port bound, released and reused could be taken by a parallel test meanwhile).
        let sock = tokio::net::TcpSocket::new_v4().unwrap();
        sock.bind("127.0.0.1:0".parse().unwrap()).unwrap();
        let addr = sock.local_addr().unwrap();
        let err = Client::connect(addr, &ClientOptions::default()).unwrap_err();
        assert!(matches!(err, ClientError::Connect { .. }), "{err:?}");
    }
}
