//! The TCP connections: accepting within `max_clients`, one session per client (the hello,
//! line framing, authentication, the control lease, answering in order), and the event pump.
//!
//! - Connections are bounded by a semaphore (`max_clients`); a slot is free as soon as its
//!   session has ended, and a connection that finds none waits [`ACCEPT_GRACE`] for one (a
//!   client that closes and reconnects at once is not refused for the moment the server takes
//!   to see the close); then it gets a single `busy` response line naming the limit instead of
//!   the hello and is closed.
//! - No squatting: with a token, a connection that has not authenticated within
//!   `server.auth_timeout_s` is closed; a connection idle for `server.idle_timeout_s` (no
//!   request read, none running, not subscribed, no activity of its own running) is closed
//!   (idle counted from the first idle-timer check that finds it no longer busy, so a close
//!   never follows an activity's end at once); TCP keepalive
//!   (`server.keepalive_s`) finds peers that vanished. Each close is announced by a
//!   `{"event":"closing","reason":...}` line.
//! - Before authentication nothing but a well-formed `auth` request is read: any other line is
//!   answered `unauthorized` (`id: null`, no detail) and counts as a failure; after
//!   `server.max_auth_failures` failures the connection is closed. Wrong tokens are delayed
//!   and logged ([`crate::auth`]).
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

use crate::auth::parse_auth_line;
use crate::bridge::{Recorded, StageEventMsg};
use crate::server::{run_command, typed, ServerState, Waits};
use pas_protocol::event::Closing;
use pas_protocol::{
    AuthResult, Command, ErrorBody, ErrorCode, Event, Request, Response, MAX_LINE_BYTES,
};
use serde_json::Value;
use std::collections::VecDeque;
use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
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

/// How long a connection waits for a free slot before it is refused with `busy`.
pub const ACCEPT_GRACE: Duration = Duration::from_millis(250);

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
    /// Loop time of the last stage event the event pump forwarded to this client, s (the
    /// bits of an `f64`; 0 before the first): a `status` it asks for next waits for a
    /// snapshot at least that new ([`crate::server::ServerState::status_after`]).
    pub last_event_t_s: AtomicU64,
    /// Pinged when `subscribe_mhz` changes.
    pub subscribe_changed: watch::Sender<()>,
    /// The connection's live sample stream (its own bounded queue, see [`crate::stream`]).
    pub stream: crate::stream::ConnStream,
    /// True once the client's stream ended.
    closed: watch::Sender<bool>,
    /// Requests read and not yet answered.
    pending: AtomicUsize,
    /// Asks the event pump to forward every event published so far, then to answer.
    pump_barrier: mpsc::Sender<oneshot::Sender<()>>,
}

/// How long a response waits for the event pump to forward the events before it
/// ([`Conn::events_forwarded`]); a pump that takes longer (a host stalled for that long) lets
/// the response go rather than hold it.
const PUMP_BARRIER_WAIT: Duration = Duration::from_millis(500);

impl Conn {
    fn is_closed(&self) -> bool {
        *self.closed.borrow()
    }

    /// The loop time of the last stage event forwarded to this client, s (0 before one).
    pub fn last_event_t_s(&self) -> f64 {
        f64::from_bits(self.last_event_t_s.load(Ordering::Acquire))
    }

    /// Forwards a stage event's line to the client and notes its loop time.
    fn forward_event(&self, out: &mpsc::Sender<String>, msg: &StageEventMsg) {
        let _ = out.try_send(msg.line.to_string());
        if msg.t_s > self.last_event_t_s() {
            self.last_event_t_s
                .store(msg.t_s.to_bits(), Ordering::Release);
        }
    }

    /// Resolves once the event pump has forwarded (queued for the writer) every stage and
    /// daemon event published before the call. A command's response waits for it, so that
    /// the events its command caused and its wait saw (a scan's `scan_line`s and
    /// `scan_done`, a move's `move_settled`) reach the client before the response: the pump
    /// and the worker are separate tasks, and under load the worker's answer overtook the
    /// pump's last events.
    async fn events_forwarded(&self) {
        let (tx, rx) = oneshot::channel();
        if self.pump_barrier.send(tx).await.is_ok() {
            let _ = tokio::time::timeout(PUMP_BARRIER_WAIT, rx).await;
        }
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
                if let Err(e) = set_keepalive(&stream, state.config.keepalive_s) {
                    eprintln!("pas-daemon: TCP keepalive for {peer}: {e}");
                }
                let id = next_id;
                next_id += 1;
                let (state, stop, limit) = (state.clone(), stop_rx.clone(), limit.clone());
                tasks.spawn(async move {
                    let permit = match limit.clone().try_acquire_owned() {
                        Ok(p) => Some(p),
                        Err(_) => tokio::time::timeout(ACCEPT_GRACE, limit.acquire_owned())
                            .await
                            .ok()
                            .and_then(Result::ok),
                    };
                    match permit {
                        Some(permit) => serve(stream, peer, id, state, stop, permit).await,
                        None => refuse(stream, state.max_clients).await,
                    }
                });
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

/// Turns on TCP keepalive: first probe after `idle_s` of silence, then every 10 s, 3 probes.
fn set_keepalive(stream: &TcpStream, idle_s: f64) -> std::io::Result<()> {
    use std::os::fd::AsRawFd;
    if idle_s <= 0.0 {
        return Ok(());
    }
    let fd = stream.as_raw_fd();
    let set = |level: libc::c_int, name: libc::c_int, v: libc::c_int| {
        // SAFETY: `fd` is an open socket for the duration of the call; `v` outlives it.
        let r = unsafe {
            libc::setsockopt(
                fd,
                level,
                name,
                (&v as *const libc::c_int).cast(),
                std::mem::size_of::<libc::c_int>() as libc::socklen_t,
            )
        };
        if r == 0 {
            Ok(())
        } else {
            Err(std::io::Error::last_os_error())
        }
    };
    set(libc::SOL_SOCKET, libc::SO_KEEPALIVE, 1)?;
    set(
        libc::IPPROTO_TCP,
        libc::TCP_KEEPIDLE,
        idle_s.ceil().max(1.0) as libc::c_int,
    )?;
    set(libc::IPPROTO_TCP, libc::TCP_KEEPINTVL, 10)?;
    set(libc::IPPROTO_TCP, libc::TCP_KEEPCNT, 3)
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

/// A response in the connection's ordered output.
enum Slot {
    /// Answered.
    Ready(String),
    /// A request queued for the worker; the worker answers in request order, so its response
    /// fills the first `Work` slot.
    Work,
    /// An emergency command, running in a task of its own.
    Emergency(oneshot::Receiver<String>),
}

/// `stop` and `servo off`: accepted without the lease and run the moment they are read.
fn is_emergency(cmd: &Command) -> bool {
    match cmd {
        Command::Stop => true,
        Command::Servo(p) => !p.on,
        _ => false,
    }
}

/// The answer of the request the worker is running.
type Working<'a> = Pin<Box<dyn Future<Output = Response> + Send + 'a>>;

/// One connection, in a single task: the reader, the worker and the ordered output are
/// branches of one `select!` loop, not tasks or futures joined by channels (a message between
/// futures of one task wakes the task while it runs, which made the runtime wake its other
/// worker thread on every request and doubled the `status` round trip).
async fn serve(
    stream: TcpStream,
    peer: SocketAddr,
    id: u64,
    state: Arc<ServerState>,
    shutdown: watch::Receiver<bool>,
    permit: tokio::sync::OwnedSemaphorePermit,
) {
    state.clients.fetch_add(1, Ordering::Relaxed);
    let (rd, mut wr) = stream.into_split();
    let (out_tx, mut out_rx) = mpsc::channel::<String>(CONN_QUEUE);
    let (stream, mut stream_rx) = crate::stream::ConnStream::new();
    let writer = tokio::spawn(async move {
        let mut buf = Vec::with_capacity(4096);
        let mut streaming = true;
        loop {
            // Responses and events first; `samples` lines from their own bounded queue.
            let line = tokio::select! {
                biased;
                line = out_rx.recv() => match line {
                    Some(line) => line,
                    None => break,
                },
                line = stream_rx.recv(), if streaming => match line {
                    Some(line) => line,
                    None => {
                        streaming = false;
                        continue;
                    }
                },
            };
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
    let (barrier_tx, barrier_rx) = mpsc::channel(MAX_PIPELINED + 4);
    let conn = Arc::new(Conn {
        id,
        peer,
        authed: AtomicBool::new(state.auth.is_none()),
        subscribe_mhz: AtomicU64::new(0),
        last_event_t_s: AtomicU64::new(0),
        subscribe_changed: sub_tx,
        stream,
        closed: closed_tx,
        pending: AtomicUsize::new(0),
        pump_barrier: barrier_tx,
    });
    let _ = out_tx.send(state.hello_line.clone()).await;
    let pump = tokio::spawn(event_pump(
        state.clone(),
        conn.clone(),
        out_tx.clone(),
        sub_rx,
        barrier_rx,
    ));
    let waits = Waits {
        shutdown: shutdown.clone(),
        closed: closed_rx,
    };
    let mut reader = Reader::new(
        &state,
        LineReader {
            rd,
            buf: Vec::new(),
            discarding: false,
        },
        shutdown.clone(),
    );
    let mut slots: VecDeque<Slot> = VecDeque::new();
    let mut work: VecDeque<Request> = VecDeque::new();
    let mut working: Option<Working<'_>> = None;
    let mut reading = true;
    let mut closing = None;
    loop {
        if working.is_none() {
            if let Some(req) = work.pop_front() {
                working = Some(Box::pin(answer(&state, &conn, req, &waits)));
            }
        }
        while matches!(slots.front(), Some(Slot::Ready(_))) {
            if let Some(Slot::Ready(line)) = slots.pop_front() {
                // A writer that has gone (the client left) still lets the queue drain.
                let _ = out_tx.send(line).await;
            }
            conn.pending.fetch_sub(1, Ordering::Relaxed);
        }
        if !reading && working.is_none() {
            // Nothing of this connection runs any more: the lease is free.
            release_lease(&state, conn.id);
            if slots.is_empty() {
                break;
            }
        }
        let may_read = reading && slots.len() < MAX_PIPELINED;
        let emergency = match slots.front_mut() {
            Some(Slot::Emergency(rx)) => Some(rx),
            _ => None,
        };
        let has_emergency = emergency.is_some();
        tokio::select! {
            biased;
            response = async { working.as_mut().expect("guarded").await }, if working.is_some() => {
                working = None;
                if let Some(slot) = slots.iter_mut().find(|s| matches!(s, Slot::Work)) {
                    *slot = Slot::Ready(response.to_line());
                }
            }
            line = async { emergency.expect("guarded").await }, if has_emergency => {
                slots.pop_front();
                conn.pending.fetch_sub(1, Ordering::Relaxed);
                if let Ok(line) = line {
                    let _ = out_tx.send(line).await;
                }
            }
            read = reader.next(&state, &conn), if may_read => match read {
                Read::End(reason) => {
                    reading = false;
                    closing = reason;
                }
                Read::Line(line) => {
                    let (slot, close) = reader
                        .take(&state, &conn, line, &waits, &mut work)
                        .await;
                    conn.pending.fetch_add(1, Ordering::Relaxed);
                    slots.push_back(slot);
                    if let Some(reason) = close {
                        conn.closed.send_replace(true);
                        reading = false;
                        closing = Some(reason);
                    }
                }
            },
        }
    }
    drop(working);
    release_lease(&state, conn.id);
    let _ = state.streams.stop(&conn.stream, conn.id);
    pump.abort();
    // The slot is free now; what is left is flushing the last lines.
    state.clients.fetch_sub(1, Ordering::Relaxed);
    drop(permit);
    if let Some(reason) = closing {
        let _ = out_tx
            .send(Event::Closing(Closing { reason }).to_line())
            .await;
    }
    if *shutdown.borrow() {
        let _ = out_tx.send(Event::Shutdown.to_line()).await;
    }
    drop(out_tx);
    let _ = tokio::time::timeout(Duration::from_secs(2), writer).await;
}

fn release_lease(state: &ServerState, conn_id: u64) {
    let mut lease = state.lease.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((lid, peer)) = *lease {
        if lid != conn_id {
            return;
        }
        eprintln!("pas-daemon: control lease released by {peer}");
        *lease = None;
    }
}

/// Whether `conn` holds the lease while the stage runs an activity (a `train` answered at
/// once whose progress events the client is reading): such a connection is not idle.
fn runs_an_activity(state: &ServerState, conn: &Conn) -> bool {
    holds_lease(state, conn)
        && state.snapshot.borrow().status.activity != pas_core::stage::ActivityKind::Idle
}

/// Whether `conn` holds the control lease.
fn holds_lease(state: &ServerState, conn: &Conn) -> bool {
    state
        .lease
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .is_some_and(|(id, _)| id == conn.id)
}

/// What the session's reader read.
enum Read {
    /// A line with something in it (`None`: an oversized one, discarded).
    Line(Option<Vec<u8>>),
    /// Reading ends: the stream ended, the daemon shuts down, or the connection must close
    /// (with the reason, announced to the client).
    End(Option<String>),
}

/// The session's reader: reads lines until the stream ends, the daemon shuts down or the
/// connection must close (not authenticated in time, idle); answers what needs no work at
/// once, starts emergency commands at once, and queues the rest for the worker.
struct Reader {
    lines: LineReader,
    shutdown: watch::Receiver<bool>,
    auth_timeout_s: f64,
    idle_timeout_s: f64,
    idle_limit: Option<Duration>,
    /// The timers live as long as the connection and are re-armed only when they fire (a
    /// timer registered per request wakes the runtime's timer driver on every line).
    auth_timer: Pin<Box<tokio::time::Sleep>>,
    idle_timer: Pin<Box<tokio::time::Sleep>>,
    last_read: tokio::time::Instant,
    /// Whether the connection was busy (a request pending or running, subscribed, streaming,
    /// its activity running) when the idle timer last fired.
    was_busy: bool,
    auth_failures: u32,
}

impl Reader {
    fn new(state: &ServerState, lines: LineReader, shutdown: watch::Receiver<bool>) -> Self {
        let cfg = &state.config;
        let now = tokio::time::Instant::now();
        let auth_deadline = now + Duration::from_secs_f64(cfg.auth_timeout_s);
        let idle_limit =
            (cfg.idle_timeout_s > 0.0).then(|| Duration::from_secs_f64(cfg.idle_timeout_s));
        Reader {
            lines,
            shutdown,
            auth_timeout_s: cfg.auth_timeout_s,
            idle_timeout_s: cfg.idle_timeout_s,
            idle_limit,
            auth_timer: Box::pin(tokio::time::sleep_until(auth_deadline)),
            idle_timer: Box::pin(tokio::time::sleep_until(
                idle_limit.map_or(auth_deadline, |l| now + l),
            )),
            last_read: now,
            was_busy: false,
            auth_failures: 0,
        }
    }

    /// The next line worth answering, or the end of reading. Cancel-safe.
    async fn next(&mut self, state: &ServerState, conn: &Conn) -> Read {
        loop {
            let authed = conn.authed.load(Ordering::Relaxed);
            let item = tokio::select! {
                biased;
                _ = shutdown_began(&mut self.shutdown) => return Read::End(None),
                _ = self.auth_timer.as_mut(), if !authed => {
                    conn.closed.send_replace(true);
                    return Read::End(Some(format!(
                        "not authenticated within {} s", self.auth_timeout_s
                    )));
                }
                _ = self.idle_timer.as_mut(), if self.idle_limit.is_some() => {
                    let limit = self.idle_limit.unwrap_or_default();
                    let now = tokio::time::Instant::now();
                    let busy = conn.pending.load(Ordering::Relaxed) > 0
                        || conn.subscribe_mhz.load(Ordering::Relaxed) > 0
                        || conn.stream.is_active()
                        || runs_an_activity(state, conn);
                    if busy || self.was_busy {
                        // Busy now, or at the last check: idle at the most since now (an
                        // activity that ended a moment ago gets the connection a whole idle
                        // timeout, not a close at once, ahead of the activity's last event).
                        self.last_read = now;
                    }
                    self.was_busy = busy;
                    if now < self.last_read + limit {
                        // Lines were read since the timer was armed: idle only from the last.
                        self.idle_timer.as_mut().reset(self.last_read + limit);
                        continue;
                    }
                    conn.closed.send_replace(true);
                    return Read::End(Some(format!("idle for {} s", self.idle_timeout_s)));
                }
                item = self.lines.next() => item,
            };
            let line = match item {
                Ok(LineItem::Eof) | Err(_) => {
                    // The client closed its side or died: waiting commands end now.
                    conn.closed.send_replace(true);
                    return Read::End(None);
                }
                Ok(LineItem::TooLarge) => None,
                Ok(LineItem::Line(line)) => {
                    if line.iter().all(|b| b.is_ascii_whitespace()) {
                        continue;
                    }
                    Some(line)
                }
            };
            self.last_read = tokio::time::Instant::now();
            return Read::Line(line);
        }
    }

    /// Handles a line read: its response slot, and the reason to close the connection now
    /// (too many failed authentications).
    async fn take(
        &mut self,
        state: &Arc<ServerState>,
        conn: &Arc<Conn>,
        line: Option<Vec<u8>>,
        waits: &Waits,
        work: &mut VecDeque<Request>,
    ) -> (Slot, Option<String>) {
        if !conn.authed.load(Ordering::Relaxed) {
            let (slot, close) =
                before_auth(state, conn, line.as_deref(), &mut self.auth_failures).await;
            let reason = close.then(|| format!("{} failed authentications", self.auth_failures));
            return (slot, reason);
        }
        let Some(line) = line else {
            let too_large = ErrorBody::new(
                ErrorCode::TooLarge,
                format!(
                    "line longer than {MAX_LINE_BYTES} bytes; it was discarded up to its newline"
                ),
            );
            return (Slot::Ready(Response::err(None, too_large).to_line()), None);
        };
        let slot = match Request::parse(&line) {
            Err(f) => Slot::Ready(f.response().to_line()),
            Ok(req) => {
                if let Command::Auth(_) = &req.command {
                    let r = Response::ok_value(
                        req.id,
                        typed(&AuthResult {
                            auth_required: state.auth.is_none().then_some(false),
                        }),
                    );
                    Slot::Ready(r.to_line())
                } else if is_emergency(&req.command) {
                    let (tx, rx) = oneshot::channel();
                    let (state, conn, waits) = (state.clone(), conn.clone(), waits.clone());
                    tokio::spawn(async move {
                        let r = answer(&state, &conn, req, &waits).await;
                        let _ = tx.send(r.to_line());
                    });
                    Slot::Emergency(rx)
                } else {
                    work.push_back(req);
                    Slot::Work
                }
            }
        };
        (slot, None)
    }
}

/// A line read before authentication (`None`: an oversized one): only a well-formed `auth`
/// is looked at. Returns its response and whether to close the connection now.
async fn before_auth(
    state: &ServerState,
    conn: &Conn,
    line: Option<&[u8]>,
    failures: &mut u32,
) -> (Slot, bool) {
    let Some(auth) = &state.auth else {
        unreachable!("a connection is unauthenticated only when the daemon has a token")
    };
    let max = state.config.max_auth_failures;
    let refused = |id: Option<i64>, m: &str| {
        Slot::Ready(Response::err(id, ErrorBody::new(ErrorCode::Unauthorized, m)).to_line())
    };
    match line.and_then(parse_auth_line) {
        Some((id, token)) if auth.check(&token) => {
            auth.succeeded(conn.peer.ip());
            conn.authed.store(true, Ordering::Relaxed);
            let ok = Response::ok_value(id, typed(&AuthResult::default()));
            (Slot::Ready(ok.to_line()), false)
        }
        Some((id, _)) => {
            *failures += 1;
            let (from_address, delay) = auth.failed(conn.peer.ip());
            eprintln!(
                "pas-daemon: wrong token from {} (failure {} on this connection, {} from this \
                 address; answered after {} ms)",
                conn.peer,
                failures,
                from_address,
                delay.as_millis()
            );
            tokio::time::sleep(delay).await;
            (refused(Some(id), "wrong token"), *failures >= max)
        }
        None => {
            *failures += 1;
            let m = "authenticate first: {\"id\":1,\"cmd\":\"auth\",\"token\":\"...\"}";
            (refused(None, m), *failures >= max)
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
    mut barrier_rx: mpsc::Receiver<oneshot::Sender<()>>,
) {
    let mut events = state.events.subscribe();
    let mut daemon_events = state.recorder_shared.events.subscribe();
    let mut ticker: Option<tokio::time::Interval> = None;
    let wanted = |state: &ServerState, conn: &Conn| {
        (holds_lease(state, conn) || conn.subscribe_mhz.load(Ordering::Relaxed) > 0)
            && conn.authed.load(Ordering::Relaxed)
    };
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
                if wanted(&state, &conn) {
                    conn.forward_event(&out, &msg);
                }
            }
            ev = daemon_events.recv() => {
                let line = match ev {
                    Ok(l) => l,
                    Err(broadcast::error::RecvError::Lagged(_)) => continue,
                    Err(broadcast::error::RecvError::Closed) => return,
                };
                if wanted(&state, &conn) {
                    let _ = out.try_send(line.to_string());
                }
            }
            _ = status_due => {
                let st = state.status(conn.id);
                // An `unsubscribe` may have been answered meanwhile.
                if conn.subscribe_mhz.load(Ordering::Relaxed) > 0 {
                    let _ = out.try_send(Event::Status(Box::new(st)).to_line());
                }
            }
            ack = barrier_rx.recv() => {
                let Some(ack) = ack else {
                    return;
                };
                // Everything already published goes to the writer before the answer.
                loop {
                    match events.try_recv() {
                        Ok(m) => {
                            if wanted(&state, &conn) {
                                conn.forward_event(&out, &m);
                            }
                        }
                        Err(broadcast::error::TryRecvError::Lagged(_)) => continue,
                        Err(_) => break,
                    }
                }
                loop {
                    match daemon_events.try_recv() {
                        Ok(line) => {
                            if wanted(&state, &conn) {
                                let _ = out.try_send(line.to_string());
                            }
                        }
                        Err(broadcast::error::TryRecvError::Lagged(_)) => continue,
                        Err(_) => break,
                    }
                }
                let _ = ack.send(());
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

async fn answer(
    state: &Arc<ServerState>,
    conn: &Arc<Conn>,
    req: Request,
    waits: &Waits,
) -> Response {
    let id = req.id;
    let r = match execute(state, conn, req, waits).await {
        Ok(v) => Response::ok_value(id, v),
        Err(e) => Response::err(Some(id), e),
    };
    conn.events_forwarded().await;
    r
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
            None => {
                eprintln!(
                    "pas-daemon: control lease taken by {} (`{}`)",
                    conn.peer,
                    req.command.name()
                );
                *lease = Some((conn.id, conn.peer));
            }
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
    // A mutating command is recorded (the `command` event) once accepted: with the tick
    // that applied its stage command, or after the fact if it sent none.
    let name = req.command.name();
    let mut record = name.is_mutating().then(|| Recorded {
        name,
        params: req.command.params_value(),
    });
    let result = run_command(state, conn, req.command, waits, &mut record).await;
    if let (Ok(_), Some(record)) = (&result, record) {
        state.log_command(record).await;
    }
    result
}
