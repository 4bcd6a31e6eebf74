//! The connection to the daemon: a blocking NDJSON client over TCP.
//!
//! On connect the daemon sends a hello line; requests are one JSON object per line with an
//! integer `id`, the command name `cmd` and its parameters beside them; each gets exactly one
//! response `{id, ok, result | error: {code, message}}`. Lines without an `id` carrying an
//! `event` field are stream events; they are queued while a response is awaited and handed
//! out by [`Conn::next_event`].
//!
//! Connection and authentication failures are [`CliError::Connect`] (exit 3); an `ok: false`
//! response is [`CliError::Refused`] (exit 1); anything else that breaks the protocol is
//! [`CliError::Failed`] (exit 1).

use crate::error::CliError;
use anyhow::anyhow;
use serde_json::{Map, Value};
use std::collections::VecDeque;
use std::io::{BufRead, BufReader, ErrorKind, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::path::Path;
use std::time::{Duration, Instant};

/// How long connecting and the hello may take.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(3);

/// Longest line accepted from the daemon (the protocol's bound is 64 KiB; a weights
/// document is the largest message).
const MAX_LINE_BYTES: usize = 1 << 20;

/// An open connection that has received the daemon's hello.
pub struct Conn {
    reader: BufReader<TcpStream>,
    writer: TcpStream,
    next_id: u64,
    events: VecDeque<Value>,
    hello: Value,
    partial: Vec<u8>,
}

impl std::fmt::Debug for Conn {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Conn").field("hello", &self.hello).finish()
    }
}

/// Reads the token from a token file (surrounding whitespace removed).
pub fn read_token(path: &Path) -> Result<String, CliError> {
    let s = std::fs::read_to_string(path)
        .map_err(|e| CliError::Connect(format!("reading token file {}: {e}", path.display())))?;
    let token = s.trim().to_string();
    if token.is_empty() {
        return Err(CliError::Connect(format!(
            "token file {} is empty",
            path.display()
        )));
    }
    Ok(token)
}

impl Conn {
    /// Connects to `addr`, reads the hello, and authenticates with `token` if given.
    pub fn connect(addr: &str, token: Option<&str>) -> Result<Conn, CliError> {
        let addrs: Vec<_> = addr
            .to_socket_addrs()
            .map_err(|e| CliError::Connect(format!("{addr}: {e}")))?
            .collect();
        let mut last_err = None;
        let mut stream = None;
        for a in &addrs {
            match TcpStream::connect_timeout(a, CONNECT_TIMEOUT) {
                Ok(s) => {
                    stream = Some(s);
                    break;
                }
                Err(e) => last_err = Some(e),
            }
        }
        let stream = stream.ok_or_else(|| {
            CliError::Connect(match last_err {
                Some(e) => format!("{addr}: {e} (is pas-daemon running?)"),
                None => format!("{addr}: no address"),
            })
        })?;
        let _ = stream.set_nodelay(true);
        let writer = stream
            .try_clone()
            .map_err(|e| CliError::Connect(format!("{addr}: {e}")))?;
        let mut conn = Conn {
            reader: BufReader::new(stream),
            writer,
            next_id: 1,
            events: VecDeque::new(),
            hello: Value::Null,
            partial: Vec::new(),
        };
        conn.hello = conn
            .read_line(Some(CONNECT_TIMEOUT))
            .map_err(|e| CliError::Connect(format!("{addr}: no hello from the daemon: {e}")))?
            .ok_or_else(|| CliError::Connect(format!("{addr}: no hello from the daemon")))?;
        if let Some(token) = token {
            conn.request("auth", serde_json::json!({ "token": token }))
                .map_err(|e| match e {
                    CliError::Refused { code, message } => {
                        CliError::Connect(format!("authentication failed: {code}: {message}"))
                    }
                    other => other,
                })?;
        }
        Ok(conn)
    }

    /// The daemon's hello object.
    pub fn hello(&self) -> &Value {
        &self.hello
    }

    /// The workspace from the hello, if it carries one (`workspace: {min_um, max_um}`).
    pub fn workspace(&self) -> Option<pas_core::Workspace> {
        let ws = self
            .hello
            .get("workspace")
            .or_else(|| self.hello.get("hello").and_then(|h| h.get("workspace")))?;
        serde_json::from_value(ws.clone()).ok()
    }

    /// Reads one line as JSON. `timeout` None blocks; on timeout returns `Ok(None)` and keeps
    /// any partial line for the next call.
    fn read_line(&mut self, timeout: Option<Duration>) -> Result<Option<Value>, CliError> {
        self.reader
            .get_ref()
            .set_read_timeout(timeout.map(|t| t.max(Duration::from_millis(1))))
            .map_err(|e| CliError::Failed(e.into()))?;
        match self.reader.read_until(b'\n', &mut self.partial) {
            Ok(0) => Err(CliError::Failed(anyhow!(
                "the daemon closed the connection"
            ))),
            Ok(_) if self.partial.last() == Some(&b'\n') => {
                let line = std::mem::take(&mut self.partial);
                let v: Value = serde_json::from_slice(&line).map_err(|e| {
                    CliError::Failed(anyhow!("daemon sent a line that is not JSON: {e}"))
                })?;
                Ok(Some(v))
            }
            Ok(_) => Err(CliError::Failed(anyhow!(
                "the daemon closed the connection mid-line"
            ))),
            Err(e)
                if matches!(
                    e.kind(),
                    ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted
                ) =>
            {
                if self.partial.len() > MAX_LINE_BYTES {
                    return Err(CliError::Failed(anyhow!("daemon line too long")));
                }
                Ok(None)
            }
            Err(e) => Err(CliError::Failed(anyhow!("reading from daemon: {e}"))),
        }
    }

    /// Sends a request without waiting for its response; returns its id.
    pub fn send(&mut self, cmd: &str, params: Value) -> Result<u64, CliError> {
        let id = self.next_id;
        self.next_id += 1;
        let mut obj = match params {
            Value::Object(m) => m,
            Value::Null => Map::new(),
            other => {
                return Err(CliError::Failed(anyhow!(
                    "parameters of {cmd} must be an object, got {other}"
                )))
            }
        };
        obj.insert("id".into(), Value::from(id));
        obj.insert("cmd".into(), Value::from(cmd));
        let mut line = serde_json::to_vec(&Value::Object(obj)).map_err(anyhow::Error::from)?;
        line.push(b'\n');
        self.writer
            .write_all(&line)
            .map_err(|e| CliError::Failed(anyhow!("sending {cmd}: {e}")))?;
        Ok(id)
    }

    /// Waits for the response to `id` (events arriving meanwhile are queued). `timeout`
    /// None waits forever.
    pub fn wait_response(&mut self, id: u64, timeout: Option<Duration>) -> Result<Value, CliError> {
        let deadline = timeout.map(|t| Instant::now() + t);
        loop {
            let left = match deadline {
                Some(d) => {
                    let now = Instant::now();
                    if now >= d {
                        return Err(CliError::Failed(anyhow!(
                            "no response from the daemon within {:.1} s",
                            timeout.unwrap_or_default().as_secs_f64()
                        )));
                    }
                    Some(d - now)
                }
                None => None,
            };
            let Some(msg) = self.read_line(left.or(Some(Duration::from_secs(3600))))? else {
                continue;
            };
            match msg.get("id") {
                Some(v) if v.as_u64() == Some(id) => return response_result(msg),
                Some(Value::Null) if msg.get("ok").is_some() => {
                    // The daemon could not parse one of our lines.
                    return response_result(msg);
                }
                _ if msg.get("event").is_some() => self.events.push_back(msg),
                _ => {} // a response to an earlier request we no longer wait for
            }
        }
    }

    /// Sends a request and waits for its response (default timeout 30 s).
    pub fn request(&mut self, cmd: &str, params: Value) -> Result<Value, CliError> {
        self.request_timeout(cmd, params, Some(Duration::from_secs(30)))
    }

    /// Sends a request and waits for its response with `timeout`.
    pub fn request_timeout(
        &mut self,
        cmd: &str,
        params: Value,
        timeout: Option<Duration>,
    ) -> Result<Value, CliError> {
        let id = self.send(cmd, params)?;
        self.wait_response(id, timeout)
    }

    /// The next event (queued or read from the socket within `timeout`); `Ok(None)` on
    /// timeout. Responses read meanwhile (to requests sent with [`Conn::send`]) are
    /// returned as well, so a caller streaming events can see the end of its command.
    pub fn next_message(&mut self, timeout: Duration) -> Result<Option<Value>, CliError> {
        if let Some(e) = self.events.pop_front() {
            return Ok(Some(e));
        }
        self.read_line(Some(timeout))
    }

    /// The next event only (queued or within `timeout`).
    pub fn next_event(&mut self, timeout: Duration) -> Result<Option<Value>, CliError> {
        let deadline = Instant::now() + timeout;
        loop {
            let now = Instant::now();
            if now >= deadline && self.events.is_empty() {
                return Ok(None);
            }
            match self.next_message(deadline.saturating_duration_since(now))? {
                Some(m) if m.get("event").is_some() => return Ok(Some(m)),
                Some(_) => continue,
                None => return Ok(None),
            }
        }
    }
}

/// Turns a response object into its result or a [`CliError::Refused`].
pub fn response_result(msg: Value) -> Result<Value, CliError> {
    match msg.get("ok").and_then(Value::as_bool) {
        Some(true) => Ok(msg.get("result").cloned().unwrap_or(Value::Null)),
        Some(false) => {
            let err = msg.get("error");
            let code = err
                .and_then(|e| e.get("code"))
                .and_then(Value::as_str)
                .unwrap_or("unknown")
                .to_string();
            let message = err
                .and_then(|e| e.get("message"))
                .and_then(Value::as_str)
                .unwrap_or("")
                .to_string();
            Err(CliError::Refused { code, message })
        }
        None => Err(CliError::Failed(anyhow!(
            "daemon response without `ok`: {msg}"
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{BufRead, BufReader, Write};
    use std::net::TcpListener;

    /// A one-connection fake daemon answering `status` and refusing everything else.
    fn fake_daemon() -> (String, std::thread::JoinHandle<()>) {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap().to_string();
        let h = std::thread::spawn(move || {
            let (s, _) = l.accept().unwrap();
            let mut w = s.try_clone().unwrap();
            writeln!(w, r#"{{"hello":{{"protocol":1}},"workspace":{{"min_um":[0.5,0.5],"max_um":[18.0,18.0]}}}}"#).unwrap();
            let r = BufReader::new(s);
            for line in r.lines().take(10) {
                let Ok(line) = line else { break };
                let v: Value = serde_json::from_str(&line).unwrap();
                let id = v["id"].clone();
                if v["cmd"] == "status" {
                    writeln!(w, r#"{{"event":"tick","n":1}}"#).unwrap();
                    writeln!(
                        w,
                        "{}",
                        serde_json::json!({"id": id, "ok": true, "result": {"mode": "pi"}})
                    )
                    .unwrap();
                } else {
                    writeln!(w, "{}", serde_json::json!({"id": id, "ok": false, "error": {"code": "out_of_range", "message": "no"}})).unwrap();
                }
            }
        });
        (addr, h)
    }

    #[test]
    fn request_response_and_events() {
        let (addr, h) = fake_daemon();
        let mut c = Conn::connect(&addr, None).unwrap();
        assert_eq!(c.workspace().unwrap().max_um, [18.0, 18.0]);
        let r = c.request("status", Value::Null).unwrap();
        assert_eq!(r["mode"], "pi");
        let e = c.next_event(Duration::from_millis(100)).unwrap().unwrap();
        assert_eq!(e["event"], "tick");
        match c.request("move", serde_json::json!({"target_um": [40.0, 1.0]})) {
            Err(CliError::Refused { code, .. }) => assert_eq!(code, "out_of_range"),
            other => panic!("{other:?}"),
        }
        drop(c);
        h.join().unwrap();
    }

    #[test]
    fn no_daemon_is_a_connect_error() {
        // Bind then drop to get a port nobody listens on.
        let port = TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let e = Conn::connect(&format!("127.0.0.1:{port}"), None).unwrap_err();
        assert_eq!(e.exit_code(), crate::error::EXIT_CONNECT);
    }
}
