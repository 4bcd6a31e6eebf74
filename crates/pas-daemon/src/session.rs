//! The TCP connections: accepting within `max_clients`, one session per client (the hello,
//! line framing, authentication, the control lease, answering in order), and the event pump.
//!
//! - Connections are bounded by a semaphore (`max_clients`); one too many gets a single
//!   `busy` response line naming the limit instead of the hello and is closed.
//! - A session reads its socket all the time, also while one of its commands waits (a `move`
//!   with `wait`, a `track`): its own `stop` and its disconnect are seen at once.
//!   - `stop` and `servo off` are emergency commands: accepted from any authenticated
//!     connection with or without the lease, sent to the stage the moment they are read (not
//!     behind a waiting command), and they end every waiting command.
//!   - Every other request runs in order, one at a time, in the session's worker.
//!   - Responses leave in request order (the response to a `stop` read during a `track`
//!     follows the `track`'s, which the stop ends).
//! - When the client's stream ends (it closed, or died): a waiting command ends at once (and,
//!   with `server.stop_on_disconnect`, stops what it started), requests already read still run
//!   except those that need the lease, and the lease is released as soon as the worker is done.
//! - A writer task is fed by a bounded channel (responses wait for room; events are dropped
//!   for a client too slow to read them); an event pump forwards stage events and `subscribe`
//!   status events.
//! - Lines are at most [`MAX_LINE_BYTES`]; a longer one is answered with `too_large` and
//!   skipped up to its newline, and the connection stays usable. Non-UTF-8 → `bad_request`.
//! - Mutating commands (but `stop` and `servo off`) need the control lease: the first
//!   connection to send one while it is free takes it.
//! - Shutdown (the `shutdown` future of [`run`]): stop accepting, let each connection finish
//!   the requests it has read (a waiting command ends with `shutting_down`), send a `shutdown`
//!   event, close.

use crate::server::{run_command, typed, ServerState, Waits};
use pas_protocol::{
    AuthResult, Command, ErrorBody, ErrorCode, Event, Request, Response, MAX_LINE_BYTES,
};
use serde_json::Value;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::tcp::OwnedReadHalf;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{broadcast, mpsc, oneshot, watch, Semaphore};

/// Outgoing lines a connection may have queued before events to it are dropped.
const CONN_QUEUE: usize = 1024;

/// Requests one connection may have read and not yet answered; beyond this the session stops
/// reading until the client reads its responses.
const MAX_PIPELINED: usize = 64;

/// Per-connection state shared by its reader, its worker and its event pump.
pub struct Conn {
    /// Connection number (unique in the daemon's life).
    pub id: u64,
    /// The client's address.
    pub peer: SocketAddr,
    /// Whether the connection has authenticated (always, without a token).
    pub authed: AtomicBool,
    /// Status event rate, mHz (0 = not subscribed).
    pub subscribe_mhz: AtomicU64,
    /// Pinged when `subscribe_mhz` changes.
    pub subscribe_changed: watch::Sender<()>,
    /// True once the client's stream ended.
    closed: watch::Sender<bool>,
}

impl Conn {
    fn is_closed(&self) -> bool {
        *self.closed.borrow()
    }
}

/// Serves `listener` until `shutdown` resolves; then waits (at most `drain`) for the
/// connections to finish.
pub async fn run(
    listener: TcpListener,
    state: Arc<ServerState>,
    shutdown: impl std::future::Future<Output = ()>,
    drain: Duration,
) {
    let limit = Arc::new(Semaphore::new(state.max_clients));
    let (stop_tx, stop_rx) = watch::channel(false);
    let mut tasks = tokio::task::JoinSet::new();
    let mut next_id = 1u64;
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            accepted = listener.accept() => {
                let (stream, peer) = match accepted {
                    Ok(a) => a,
                    Err(e) => {
                        eprintln!("pas-daemon: accept: {e}");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                        continue;
                    }
                };
                let _ = stream.set_nodelay(true);
                let id = next_id;
                next_id += 1;
                match limit.clone().try_acquire_owned() {
                    Ok(permit) => {
                        let state = state.clone();
                        let stop = stop_rx.clone();
                        tasks.spawn(async move {
                            serve(stream, peer, id, state, stop).await;
                            drop(permit);
                        });
                    }
                    Err(_) => {
                        let max = state.max_clients;
                        tasks.spawn(async move { refuse(stream, max).await });
                    }
                }
                // Reap finished connections so the set does not grow.
                while tasks.try_join_next().is_some() {}
            }
        }
    }
    drop(listener);
    state.shutting_down.store(true, Ordering::SeqCst);
    let _ = stop_tx.send(true);
    let _ = tokio::time::timeout(drain, async { while tasks.join_next().await.is_some() {} }).await;
    tasks.abort_all();
}

async fn refuse(mut stream: TcpStream, max: usize) {
    let r = Response::err(
        None,
        ErrorBody::new(
            ErrorCode::Busy,
            format!("too many clients (at most {max}); try again later"),
        ),
    );
    let _ = stream
        .write_all(format!("{}\n", r.to_line()).as_bytes())
        .await;
    let _ = stream.shutdown().await;
}

/// What the line reader produced.
enum LineItem {
    Line(Vec<u8>),
    TooLarge,
    Eof,
}

/// Newline framing with a length limit over the read half.
struct LineReader {
    rd: OwnedReadHalf,
    buf: Vec<u8>,
    /// Inside an oversized line: drop bytes up to the next newline.
    discarding: bool,
}

impl LineReader {
    /// The next line. Cancel-safe: bytes read stay in `buf` for the next call.
    async fn next(&mut self) -> std::io::Result<LineItem> {
        let mut chunk = [0u8; 8192];
        loop {
            if let Some(pos) = self.buf.iter().position(|&b| b == b'\n') {
                let mut line: Vec<u8> = self.buf.drain(..=pos).collect();
                if self.discarding {
                    self.discarding = false;
                    continue;
                }
                if line.len() > MAX_LINE_BYTES {
                    return Ok(LineItem::TooLarge);
                }
                line.pop();
                if line.last() == Some(&b'\r') {
                    line.pop();
                }
                return Ok(LineItem::Line(line));
            }
            if self.buf.len() >= MAX_LINE_BYTES {
                self.buf.clear();
                if !self.discarding {
                    self.discarding = true;
                    return Ok(LineItem::TooLarge);
                }
            }
            let n = self.rd.read(&mut chunk).await?;
            if n == 0 {
                if !self.buf.is_empty() && !self.discarding {
                    // A last line without its newline still gets an answer.
                    let line = std::mem::take(&mut self.buf);
                    return Ok(LineItem::Line(line));
                }
                return Ok(LineItem::Eof);
            }
            self.buf.extend_from_slice(&chunk[..n]);
        }
    }
}

/// A response in the connection's ordered output: ready, or still being computed.
enum Slot {
    Ready(String),
    Pending(oneshot::Receiver<String>),
}

/// `stop` and `servo off`: accepted without the lease and run the moment they are read.
fn is_emergency(cmd: &Command) -> bool {
    match cmd {
        Command::Stop => true,
        Command::Servo(p) => !p.on,
        _ => false,
    }
}

async fn serve(
    stream: TcpStream,
    peer: SocketAddr,
    id: u64,
    state: Arc<ServerState>,
    shutdown: watch::Receiver<bool>,
) {
    state.clients.fetch_add(1, Ordering::Relaxed);
    let (rd, mut wr) = stream.into_split();
    let (out_tx, mut out_rx) = mpsc::channel::<String>(CONN_QUEUE);
    let writer = tokio::spawn(async move {
        let mut buf = Vec::with_capacity(4096);
        while let Some(line) = out_rx.recv().await {
            buf.clear();
            buf.extend_from_slice(line.as_bytes());
            buf.push(b'\n');
            while let Ok(more) = out_rx.try_recv() {
                buf.extend_from_slice(more.as_bytes());
                buf.push(b'\n');
            }
            if wr.write_all(&buf).await.is_err() {
                break;
            }
        }
        let _ = wr.shutdown().await;
    });
    let (sub_tx, sub_rx) = watch::channel(());
    let (closed_tx, closed_rx) = watch::channel(false);
    let conn = Arc::new(Conn {
        id,
        peer,
        authed: AtomicBool::new(state.token.is_none()),
        subscribe_mhz: AtomicU64::new(0),
        subscribe_changed: sub_tx,
        closed: closed_tx,
    });
    let _ = out_tx.send(state.hello_line.clone()).await;
    let pump = tokio::spawn(event_pump(
        state.clone(),
        conn.clone(),
        out_tx.clone(),
        sub_rx,
    ));
    let waits = Waits {
        shutdown: shutdown.clone(),
        closed: closed_rx,
    };
    let (slots_tx, mut slots_rx) = mpsc::channel::<Slot>(MAX_PIPELINED);
    let (work_tx, mut work_rx) = mpsc::channel::<(Request, oneshot::Sender<String>)>(MAX_PIPELINED);

    let reader = read_requests(
        &state,
        &conn,
        LineReader {
            rd,
            buf: Vec::new(),
            discarding: false,
        },
        shutdown.clone(),
        &waits,
        slots_tx,
        work_tx,
    );
    let worker = async {
        while let Some((req, reply)) = work_rx.recv().await {
            let r = answer(&state, &conn, req, &waits).await;
            let _ = reply.send(r.to_line());
        }
        // Nothing of this connection runs any more: the lease is free.
        release_lease(&state, conn.id);
    };
    let responder = async {
        while let Some(slot) = slots_rx.recv().await {
            let line = match slot {
                Slot::Ready(l) => l,
                Slot::Pending(rx) => match rx.await {
                    Ok(l) => l,
                    Err(_) => continue,
                },
            };
            // A writer that has gone (the client left) still lets the queue drain.
            let _ = out_tx.send(line).await;
        }
    };
    tokio::join!(reader, worker, responder);
    release_lease(&state, conn.id);
    pump.abort();
    if *shutdown.borrow() {
        let _ = out_tx.send(Event::Shutdown.to_line()).await;
    }
    drop(out_tx);
    let _ = tokio::time::timeout(Duration::from_secs(2), writer).await;
    state.clients.fetch_sub(1, Ordering::Relaxed);
}

fn release_lease(state: &ServerState, conn_id: u64) {
    let mut lease = state.lease.lock().unwrap_or_else(|e| e.into_inner());
    if lease.is_some_and(|(lid, _)| lid == conn_id) {
        *lease = None;
    }
}

/// The session's reader: reads lines until the stream ends or the daemon shuts down, answers
/// what needs no work at once, runs emergency commands at once, and queues the rest for the
/// worker; every response takes its place in `slots` in request order.
async fn read_requests(
    state: &Arc<ServerState>,
    conn: &Arc<Conn>,
    mut reader: LineReader,
    mut shutdown: watch::Receiver<bool>,
    waits: &Waits,
    slots: mpsc::Sender<Slot>,
    work: mpsc::Sender<(Request, oneshot::Sender<String>)>,
) {
    loop {
        let item = tokio::select! {
            biased;
            _ = shutdown_began(&mut shutdown) => return,
            item = reader.next() => item,
        };
        let slot = match item {
            Ok(LineItem::Eof) | Err(_) => {
                // The client closed its side or died: waiting commands end now.
                conn.closed.send_replace(true);
                return;
            }
            Ok(LineItem::TooLarge) => Slot::Ready(
                Response::err(
                    None,
                    ErrorBody::new(
                        ErrorCode::TooLarge,
                        format!(
                            "line longer than {MAX_LINE_BYTES} bytes; it was discarded up to its newline"
                        ),
                    ),
                )
                .to_line(),
            ),
            Ok(LineItem::Line(line)) => {
                if line.iter().all(|b| b.is_ascii_whitespace()) {
                    continue;
                }
                match Request::parse(&line) {
                    Err(f) => Slot::Ready(f.response().to_line()),
                    Ok(req) => {
                        if let Command::Auth(p) = &req.command {
                            let r = match authenticate(state, conn, &p.token) {
                                Ok(v) => Response::ok_value(req.id, v),
                                Err(e) => Response::err(Some(req.id), e),
                            };
                            Slot::Ready(r.to_line())
                        } else if is_emergency(&req.command) && conn.authed.load(Ordering::Relaxed)
                        {
                            let (tx, rx) = oneshot::channel();
                            let (state, conn, waits) = (state.clone(), conn.clone(), waits.clone());
                            tokio::spawn(async move {
                                let r = answer(&state, &conn, req, &waits).await;
                                let _ = tx.send(r.to_line());
                            });
                            Slot::Pending(rx)
                        } else {
                            let (tx, rx) = oneshot::channel();
                            if work.send((req, tx)).await.is_err() {
                                return;
                            }
                            Slot::Pending(rx)
                        }
                    }
                }
            }
        };
        if slots.send(slot).await.is_err() {
            return;
        }
    }
}

/// Resolves once the daemon's shutdown began (never if its sender is gone).
async fn shutdown_began(rx: &mut watch::Receiver<bool>) {
    if rx.wait_for(|v| *v).await.is_err() {
        std::future::pending::<()>().await;
    }
}

/// Forwards stage events (to the lease holder and subscribers) and periodic status events
/// (to subscribers).
async fn event_pump(
    state: Arc<ServerState>,
    conn: Arc<Conn>,
    out: mpsc::Sender<String>,
    mut sub_rx: watch::Receiver<()>,
) {
    let mut events = state.events.subscribe();
    let mut ticker: Option<tokio::time::Interval> = None;
    loop {
        let status_due = async {
            match ticker.as_mut() {
                Some(t) => {
                    t.tick().await;
                }
                None => std::future::pending::<()>().await,
            }
        };
        tokio::select! {
            ev = events.recv() => {
                let msg = match ev {
                    Ok(m) => m,
                    Err(broadcast::error::RecvError::Lagged(_)) => continue,
                    Err(broadcast::error::RecvError::Closed) => return,
                };
                let holds_lease = state
                    .lease
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .is_some_and(|(id, _)| id == conn.id);
                let subscribed = conn.subscribe_mhz.load(Ordering::Relaxed) > 0;
                if (holds_lease || subscribed) && conn.authed.load(Ordering::Relaxed) {
                    let _ = out.try_send(msg.line.to_string());
                }
            }
            _ = status_due => {
                let st = state.status(conn.id);
                // An `unsubscribe` may have been answered meanwhile.
                if conn.subscribe_mhz.load(Ordering::Relaxed) > 0 {
                    let _ = out.try_send(Event::Status(Box::new(st)).to_line());
                }
            }
            changed = sub_rx.changed() => {
                if changed.is_err() {
                    return;
                }
                let mhz = conn.subscribe_mhz.load(Ordering::Relaxed);
                ticker = if mhz == 0 {
                    None
                } else {
                    let period = Duration::from_secs_f64(1000.0 / mhz as f64);
                    let mut t = tokio::time::interval(period);
                    t.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
                    Some(t)
                };
            }
        }
    }
}

/// Constant-time comparison, so the token cannot be guessed byte by byte from timing.
fn token_eq(a: &str, b: &str) -> bool {
    let (a, b) = (a.as_bytes(), b.as_bytes());
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// `auth`: checks the token and marks the connection authenticated.
fn authenticate(state: &ServerState, conn: &Conn, token: &str) -> Result<Value, ErrorBody> {
    match &state.token {
        None => Ok(typed(&AuthResult {
            auth_required: Some(false),
        })),
        Some(t) if token_eq(t, token) => {
            conn.authed.store(true, Ordering::Relaxed);
            Ok(typed(&AuthResult::default()))
        }
        Some(_) => Err(ErrorBody::new(ErrorCode::Unauthorized, "wrong token")),
    }
}

async fn answer(
    state: &Arc<ServerState>,
    conn: &Arc<Conn>,
    req: Request,
    waits: &Waits,
) -> Response {
    let id = req.id;
    match execute(state, conn, req, waits).await {
        Ok(v) => Response::ok_value(id, v),
        Err(e) => Response::err(Some(id), e),
    }
}

async fn execute(
    state: &Arc<ServerState>,
    conn: &Arc<Conn>,
    req: Request,
    waits: &Waits,
) -> Result<Value, ErrorBody> {
    if !conn.authed.load(Ordering::Relaxed) {
        return Err(ErrorBody::new(
            ErrorCode::Unauthorized,
            "authenticate first: {\"id\":1,\"cmd\":\"auth\",\"token\":\"...\"}",
        ));
    }
    if state.shutting_down.load(Ordering::SeqCst) {
        return Err(ErrorBody::new(
            ErrorCode::ShuttingDown,
            "the daemon is shutting down",
        ));
    }
    let emergency = is_emergency(&req.command);
    if req.command.is_mutating() && !emergency {
        if conn.is_closed() {
            // Read before the client left; nobody is there to watch what it would do.
            return Err(ErrorBody::new(
                ErrorCode::Busy,
                "the connection closed before this command ran; it was not run",
            ));
        }
        let mut lease = state.lease.lock().unwrap_or_else(|e| e.into_inner());
        match *lease {
            None => *lease = Some((conn.id, conn.peer)),
            Some((holder, _)) if holder == conn.id => {}
            Some((_, peer)) => {
                return Err(ErrorBody::new(
                    ErrorCode::Busy,
                    format!(
                        "the control lease is held by another connection ({peer}); it is \
                         released when that connection closes (`stop` and `servo off` need \
                         no lease)"
                    ),
                ))
            }
        }
    }
    let name = req.command.name();
    let params = req.command.params_value();
    let result = run_command(state, conn, req.command, waits).await;
    if result.is_ok() && name.is_mutating() {
        state.log_command(name, params);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_comparison() {
        assert!(token_eq("abc", "abc"));
        assert!(!token_eq("abc", "abd"));
        assert!(!token_eq("abc", "abcd"));
    }
}
