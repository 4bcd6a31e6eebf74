//! The connection to the daemon: [`pas_protocol::client::Client`] (the protocol's own blocking
//! client, with typed calls) with its errors mapped to the CLI's exit codes.
//!
//! - cannot connect, the daemon requires a token, the token is wrong → exit 3;
//! - the daemon answered `ok: false` → exit 1 with its code and message;
//! - the connection broke, timed out, or the peer spoke something else → exit 1.

use crate::action::Global;
use crate::error::CliError;
use anyhow::anyhow;
use pas_protocol::client::{Client, ClientError, ClientOptions};
use pas_protocol::{CommandName, ErrorCode, Event, ServerLine, Workspace};
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::path::Path;
use std::time::Duration;

/// How long connecting and the hello may take.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(3);

/// Default time to wait for a response. Commands that wait in the daemon (`move --wait`,
/// `track`, `calibrate`) set their own from their parameters.
pub const RESPONSE_TIMEOUT: Duration = Duration::from_secs(30);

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

/// Maps a client error to the CLI's error (and so its exit code).
pub fn map_err(e: ClientError) -> CliError {
    match e {
        ClientError::Connect { addr, source }
            if matches!(
                source.kind(),
                std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock
            ) =>
        {
            CliError::Connect(format!(
                "{addr}: timed out after {} s without an answer (is the host reachable, the \
                 address right, and no firewall in the way?)",
                CONNECT_TIMEOUT.as_secs()
            ))
        }
        ClientError::Connect { addr, source } => {
            CliError::Connect(format!("{addr}: {source} (is pas-daemon running?)"))
        }
        ClientError::Auth(m) => CliError::Connect(format!("authentication failed: {m}")),
        ClientError::Refused {
            code: ErrorCode::Unauthorized,
            message,
            ..
        } => CliError::Connect(format!("unauthorized: {message}")),
        ClientError::Refused {
            code: ErrorCode::Fault,
            message,
            during: Some(during),
            ..
        } => CliError::Faulted { during, message },
        ClientError::Refused { code, message, .. } => CliError::Refused {
            code: code.as_str().to_string(),
            message,
        },
        other => CliError::Failed(anyhow!("{other}")),
    }
}

/// An open, authenticated connection.
pub struct Daemon {
    client: Client,
}

impl Daemon {
    /// Connects to `global.addr`, reads the hello, authenticates if a token file is given.
    pub fn connect(global: &Global) -> Result<Daemon, CliError> {
        let token = global.token_file.as_deref().map(read_token).transpose()?;
        let opts = ClientOptions {
            connect_timeout: CONNECT_TIMEOUT,
            response_timeout: Some(RESPONSE_TIMEOUT),
            token,
        };
        let client = Client::connect(global.addr.as_str(), &opts).map_err(|e| match e {
            ClientError::Protocol(m) => CliError::Connect(format!("{}: {m}", global.addr)),
            ClientError::Timeout(_) => CliError::Connect(format!(
                "{}: connected, but no hello within {} s: is a pas-daemon listening there \
                 (or is it too busy to answer)?",
                global.addr,
                CONNECT_TIMEOUT.as_secs()
            )),
            ClientError::Closed => CliError::Connect(format!(
                "{}: connected, but the peer closed the connection before the daemon's hello",
                global.addr
            )),
            other => map_err(other),
        })?;
        Ok(Daemon { client })
    }

    /// The daemon's control loop rate from its hello, Hz.
    pub fn rate_hz(&self) -> f64 {
        self.client.hello().rate_hz
    }

    /// The daemon's workspace from its hello.
    pub fn workspace(&self) -> Workspace {
        self.client.hello().workspace
    }

    /// Runs typed calls of the client (default response timeout), its errors mapped to the
    /// CLI's: `d.with(|c| c.servo(true))`.
    pub fn with<T>(
        &mut self,
        f: impl FnOnce(&mut Client) -> Result<T, ClientError>,
    ) -> Result<T, CliError> {
        f(&mut self.client).map_err(map_err)
    }

    /// Sends command `name` with `params` and waits up to `timeout` for its result.
    pub fn call_timeout<T: DeserializeOwned>(
        &mut self,
        name: CommandName,
        params: &impl Serialize,
        timeout: Duration,
    ) -> Result<T, CliError> {
        self.client.set_response_timeout(Some(timeout));
        let r = self.client.call(name, params).map_err(map_err);
        self.client.set_response_timeout(Some(RESPONSE_TIMEOUT));
        r
    }

    /// Sends a request without waiting; its response comes through [`Daemon::next_line`].
    pub fn send(&mut self, name: CommandName, params: &impl Serialize) -> Result<i64, CliError> {
        self.client.send(name, params).map_err(map_err)
    }

    /// The next line of any kind within `timeout`; `Ok(None)` on timeout or interruption.
    pub fn next_line(&mut self, timeout: Duration) -> Result<Option<ServerLine>, CliError> {
        match self.client.read(timeout) {
            Ok(l) => Ok(Some(l)),
            Err(ClientError::Timeout(_)) => Ok(None),
            Err(ClientError::Io(e)) if e.kind() == std::io::ErrorKind::Interrupted => Ok(None),
            Err(e) => Err(map_err(e)),
        }
    }

    /// The next event within `timeout` (queued ones first); `Ok(None)` on timeout or when a
    /// signal interrupted the wait, so callers can poll Ctrl-C.
    pub fn next_event(&mut self, timeout: Duration) -> Result<Option<Event>, CliError> {
        match self.client.next_event(timeout) {
            Ok(e) => Ok(e),
            Err(ClientError::Io(e)) if e.kind() == std::io::ErrorKind::Interrupted => Ok(None),
            Err(e) => Err(map_err(e)),
        }
    }
}
