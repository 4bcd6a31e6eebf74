//! The TCP server: one tokio task per client, the hello, line framing, authentication, the
//! control lease, and the commands.
//!
//! - Connections are bounded by a semaphore (`max_clients`); one too many gets a single
//!   `busy` response line instead of the hello and is closed.
//! - Each connection has a reader (this task: reads a line, answers it, in order), a writer
//!   task fed by a bounded channel (responses wait for room; events are dropped for a client
//!   too slow to read them), and an event pump (stage events and `subscribe` status events).
//! - Lines are at most [`MAX_LINE_BYTES`]; a longer one is answered with `too_large` and
//!   skipped up to its newline, and the connection stays usable. Non-UTF-8 → `bad_request`.
//! - Mutating commands need the control lease: the first connection to send one while it is
//!   free takes it; it is released when that connection closes.
//! - Every stage command is checked by the stage in the control thread before it acts
//!   (`Stage::validate`, then `apply`), and the verdict comes back before the response is
//!   sent: a refusal is synchronous and changes nothing.
//! - Shutdown (the `shutdown` future of [`run`]): stop accepting, let each connection finish
//!   the request it is answering (a waiting command ends with `shutting_down`), send a
//!   `shutdown` event, close.

use crate::bridge::{Accepted, BridgeReq, StageEventMsg};
use crate::control::{LoopShared, Snapshot};
use crate::protocol::{
    self, axes_mask, Command, ErrorBody, ErrorCode, EventLine, LoopStatus, MoveResult,
    RecordResult, RecordingStatus, Request, Response, RtStatus, StatusResult, TrackResult,
    TrackShape, MAX_LINE_BYTES,
};
use crate::recorder::{RecorderMsg, RecorderShared};
use crate::state;
use crate::triple;
use pas_core::compensator::Compensator;
use pas_core::stage::{Activity, Command as StageCmd, CommandError, StageEvent, Trajectory};
use pas_core::weights::WeightsFile;
use pas_core::Workspace;
use serde_json::{json, Value};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::tcp::OwnedReadHalf;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{broadcast, mpsc, oneshot, watch, Semaphore};

/// Outgoing lines a connection may have queued before events to it are dropped.
const CONN_QUEUE: usize = 1024;

/// Time the control thread has to answer a command before the daemon calls it broken.
const CONTROL_REPLY_TIMEOUT: Duration = Duration::from_secs(2);

/// Everything the connection tasks share.
pub struct ServerState {
    /// The hello line (without newline).
    pub hello_line: String,
    /// The token clients must send, if any.
    pub token: Option<String>,
    /// Commands to the control thread.
    pub bridge: std::sync::mpsc::Sender<BridgeReq>,
    /// The control thread's state snapshot.
    pub snapshot: Arc<Mutex<triple::Reader<Snapshot>>>,
    /// Loop counters.
    pub loop_shared: Arc<LoopShared>,
    /// Real-time settings obtained.
    pub rt: RtStatus,
    /// Stage events.
    pub events: broadcast::Sender<StageEventMsg>,
    /// The recorder.
    pub recorder: std::sync::mpsc::Sender<RecorderMsg>,
    /// Recorder state.
    pub recorder_shared: Arc<RecorderShared>,
    /// The connection holding the control lease: (connection id, peer).
    pub lease: Mutex<Option<(u64, SocketAddr)>>,
    /// Connected clients.
    pub clients: AtomicUsize,
    /// The workspace.
    pub workspace: Workspace,
    /// Loop rate, Hz.
    pub rate_hz: f64,
    /// Recording directory (absolute).
    pub record_dir: PathBuf,
    /// State directory (absolute).
    pub state_dir: PathBuf,
    /// Plant backend name.
    pub plant_name: &'static str,
    /// Most simultaneous clients.
    pub max_clients: usize,
    /// Set when shutdown begins.
    pub shutting_down: AtomicBool,
    /// Seed of the initial hidden-layer weights when `train` switches the NN layout.
    pub nn_seed: u64,
}

impl ServerState {
    fn snapshot(&self) -> Snapshot {
        self.snapshot
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .read()
    }

    /// The status object for connection `conn_id`.
    pub fn status(&self, conn_id: u64) -> StatusResult {
        let snap = self.snapshot();
        let st = snap.status;
        let lease = *self.lease.lock().unwrap_or_else(|e| e.into_inner());
        StatusResult {
            position_um: st.position_um,
            reference_um: st.reference_um,
            target_um: st.target_um,
            duty: st.duty,
            mode: st.mode,
            servo: st.servo,
            fault: st.fault.map(|f| f.as_str().to_string()),
            training: st.training,
            trained: st.trained,
            on_target: st.on_target,
            activity: activity_name(st.activity).to_string(),
            t_s: snap.t_s,
            loop_: LoopStatus {
                rate_hz: self.rate_hz,
                ticks: self.loop_shared.stats.ticks(),
                missed_deadlines: self.loop_shared.stats.missed_deadlines(),
                lateness_us: self.loop_shared.stats.lateness_us(),
            },
            rt: self.rt.clone(),
            recording: RecordingStatus {
                path: self
                    .recorder_shared
                    .path
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .clone(),
                samples_written: self.recorder_shared.samples_written.load(Ordering::Relaxed),
                dropped_samples: self.loop_shared.dropped_samples.load(Ordering::Relaxed),
            },
            plant: self.plant_name.to_string(),
            lease_held: lease.is_some(),
            lease_yours: lease.is_some_and(|(id, _)| id == conn_id),
            clients: self.clients.load(Ordering::Relaxed),
        }
    }

    /// Sends a stage command to the control thread and waits for its verdict.
    async fn stage(&self, cmd: StageCmd) -> Result<Accepted, ErrorBody> {
        let (tx, rx) = oneshot::channel();
        self.bridge
            .send(BridgeReq { cmd, reply: tx })
            .map_err(|_| ErrorBody::new(ErrorCode::ShuttingDown, "the control loop has stopped"))?;
        match tokio::time::timeout(CONTROL_REPLY_TIMEOUT, rx).await {
            Ok(Ok(Ok(a))) => Ok(a),
            Ok(Ok(Err(e))) => Err(command_error(&e)),
            Ok(Err(_)) => Err(ErrorBody::new(
                ErrorCode::ShuttingDown,
                "the control loop has stopped",
            )),
            Err(_) => Err(ErrorBody::new(
                ErrorCode::Internal,
                "the control loop did not answer within 2 s",
            )),
        }
    }

    /// Records an accepted command in the recording's event channel.
    fn log_command(&self, name: &str, params: Value) {
        let t_s = self.snapshot().t_s;
        let line = EventLine::new(
            "command",
            &json!({ "t_s": t_s, "cmd": name, "params": params }),
        );
        let _ = self.recorder.send(RecorderMsg::Event {
            t_s,
            json: line.to_line(),
        });
    }
}

fn activity_name(a: Activity) -> &'static str {
    match a {
        Activity::Idle => "idle",
        Activity::Moving => "moving",
        Activity::Tracking => "tracking",
        Activity::Training => "training",
        Activity::Calibrating => "calibrating",
    }
}

/// The protocol error for a stage refusal.
pub fn command_error(e: &CommandError) -> ErrorBody {
    ErrorBody::new(
        ErrorCode::from_wire(e.code()).unwrap_or(ErrorCode::Internal),
        e.to_string(),
    )
}

/// Puts the numbers into an `out_of_range` refusal of a move: which axis, the target and
/// the workspace, so a user sees at once what was refused (the stage's own message is fixed
/// text, built without allocating on the control thread).
fn explain_out_of_range(e: ErrorBody, target_um: &[Option<f64>; 2], ws: &Workspace) -> ErrorBody {
    if e.code != ErrorCode::OutOfRange {
        return e;
    }
    let outside: Vec<String> = target_um
        .iter()
        .enumerate()
        .filter_map(|(a, t)| {
            let t = (*t)?;
            (!ws.contains(a, t)).then(|| {
                format!(
                    "{} target {t} µm is outside the workspace [{}, {}] µm",
                    ["x", "y"][a],
                    ws.min_um[a],
                    ws.max_um[a]
                )
            })
        })
        .collect();
    if outside.is_empty() {
        return e;
    }
    ErrorBody::new(
        ErrorCode::OutOfRange,
        format!("{}; nothing moved", outside.join("; ")),
    )
}

/// Per-connection state shared by its reader and its event pump.
struct Conn {
    id: u64,
    peer: SocketAddr,
    authed: AtomicBool,
    /// Status event rate, mHz (0 = not subscribed).
    subscribe_mhz: AtomicU64,
    subscribe_changed: watch::Sender<()>,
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

async fn serve(
    stream: TcpStream,
    peer: SocketAddr,
    id: u64,
    state: Arc<ServerState>,
    mut stop: watch::Receiver<bool>,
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
    let conn = Arc::new(Conn {
        id,
        peer,
        authed: AtomicBool::new(state.token.is_none()),
        subscribe_mhz: AtomicU64::new(0),
        subscribe_changed: sub_tx,
    });
    let _ = out_tx.send(state.hello_line.clone()).await;
    let pump = tokio::spawn(event_pump(
        state.clone(),
        conn.clone(),
        out_tx.clone(),
        sub_rx,
    ));
    let mut reader = LineReader {
        rd,
        buf: Vec::new(),
        discarding: false,
    };
    loop {
        let item = tokio::select! {
            biased;
            _ = stop.changed() => break,
            item = reader.next() => item,
        };
        let response = match item {
            Ok(LineItem::Eof) | Err(_) => break,
            Ok(LineItem::TooLarge) => Response::err(
                None,
                ErrorBody::new(
                    ErrorCode::TooLarge,
                    format!(
                        "line longer than {MAX_LINE_BYTES} bytes; it was discarded up to its newline"
                    ),
                ),
            ),
            Ok(LineItem::Line(line)) => {
                if line.iter().all(|b| b.is_ascii_whitespace()) {
                    continue;
                }
                answer(&state, &conn, &line, &stop).await
            }
        };
        if out_tx.send(response.to_line()).await.is_err() {
            break;
        }
    }
    // Release the lease if this connection held it.
    {
        let mut lease = state.lease.lock().unwrap_or_else(|e| e.into_inner());
        if lease.is_some_and(|(lid, _)| lid == id) {
            *lease = None;
        }
    }
    pump.abort();
    if *stop.borrow() {
        let _ = out_tx
            .send(EventLine::new("shutdown", &json!({})).to_line())
            .await;
    }
    drop(out_tx);
    let _ = tokio::time::timeout(Duration::from_secs(2), writer).await;
    state.clients.fetch_sub(1, Ordering::Relaxed);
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
                    let _ = out.try_send(msg.line.to_line());
                }
            }
            _ = status_due => {
                let st = state.status(conn.id);
                // An `unsubscribe` may have been answered meanwhile.
                if conn.subscribe_mhz.load(Ordering::Relaxed) > 0 {
                    let _ = out.try_send(EventLine::new("status", &st).to_line());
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

fn bad(message: impl Into<String>) -> ErrorBody {
    ErrorBody::new(ErrorCode::BadRequest, message)
}

/// Constant-time comparison, so the token cannot be guessed byte by byte from timing.
fn token_eq(a: &str, b: &str) -> bool {
    let (a, b) = (a.as_bytes(), b.as_bytes());
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

async fn answer(
    state: &Arc<ServerState>,
    conn: &Arc<Conn>,
    line: &[u8],
    stop: &watch::Receiver<bool>,
) -> Response {
    let req = match Request::parse(line) {
        Ok(r) => r,
        Err(f) => return f.response(),
    };
    let id = req.id;
    match execute(state, conn, req, stop).await {
        Ok(v) => Response::ok(id, v),
        Err(e) => Response::err(Some(id), e),
    }
}

async fn execute(
    state: &Arc<ServerState>,
    conn: &Arc<Conn>,
    req: Request,
    stop: &watch::Receiver<bool>,
) -> Result<Value, ErrorBody> {
    if let Command::Auth(p) = &req.command {
        return match &state.token {
            None => Ok(json!({ "auth_required": false })),
            Some(t) if token_eq(t, &p.token) => {
                conn.authed.store(true, Ordering::Relaxed);
                Ok(json!({}))
            }
            Some(_) => Err(ErrorBody::new(ErrorCode::Unauthorized, "wrong token")),
        };
    }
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
    if req.command.is_mutating() {
        let mut lease = state.lease.lock().unwrap_or_else(|e| e.into_inner());
        match *lease {
            None => *lease = Some((conn.id, conn.peer)),
            Some((holder, _)) if holder == conn.id => {}
            Some((_, peer)) => {
                return Err(ErrorBody::new(
                    ErrorCode::Busy,
                    format!(
                        "the control lease is held by another connection ({peer}); it is \
                         released when that connection closes"
                    ),
                ))
            }
        }
    }
    let name = req.command.name();
    let params = req.command.params_value();
    let result = run_command(state, conn, req.command, stop).await;
    if result.is_ok() && !matches!(name, "status" | "weights_get" | "subscribe" | "unsubscribe") {
        state.log_command(name, params);
    }
    result
}

/// Waits for a stage event matching `pick` (or a fault, or `until` passing, or shutdown).
async fn wait_event<T>(
    state: &ServerState,
    events: &mut broadcast::Receiver<StageEventMsg>,
    stop: &watch::Receiver<bool>,
    timeout: Duration,
    what: &str,
    mut pick: impl FnMut(&StageEvent) -> Option<T>,
    mut gave_up: impl FnMut(&Snapshot) -> bool,
) -> Result<T, ErrorBody> {
    let deadline = tokio::time::Instant::now() + timeout;
    let mut stop = stop.clone();
    let mut poll = tokio::time::interval(Duration::from_millis(20));
    // The snapshot is published in the tick, the event reaches the broadcast up to a
    // millisecond later (through the bridge): an activity that looks finished is only
    // believed after this grace period without the event.
    let grace = Duration::from_millis(200);
    let mut gave_up_since: Option<Instant> = None;
    loop {
        tokio::select! {
            ev = events.recv() => match ev {
                Ok(m) => {
                    if let Some(t) = pick(&m.event) {
                        return Ok(t);
                    }
                    if let StageEvent::Fault(k) = m.event {
                        return Err(ErrorBody::new(ErrorCode::Fault, format!("fault latched during {what}: {k}")));
                    }
                }
                Err(broadcast::error::RecvError::Lagged(_)) => {}
                Err(broadcast::error::RecvError::Closed) => {
                    return Err(ErrorBody::new(ErrorCode::ShuttingDown, "the control loop has stopped"));
                }
            },
            _ = poll.tick() => {
                let snap = state.snapshot();
                if let Some(k) = snap.status.fault {
                    return Err(ErrorBody::new(ErrorCode::Fault, format!("fault latched during {what}: {k}")));
                }
                if gave_up(&snap) {
                    let since = *gave_up_since.get_or_insert_with(Instant::now);
                    if since.elapsed() >= grace {
                        return Err(ErrorBody::new(ErrorCode::Busy, format!("{what} was stopped")));
                    }
                } else {
                    gave_up_since = None;
                }
            }
            _ = tokio::time::sleep_until(deadline) => {
                return Err(ErrorBody::new(ErrorCode::Internal, format!("{what} did not finish within {timeout:?}")));
            }
            _ = stop.changed() => {
                return Err(ErrorBody::new(ErrorCode::ShuttingDown, format!("the daemon is shutting down; {what} was interrupted")));
            }
        }
    }
}

async fn run_command(
    state: &Arc<ServerState>,
    conn: &Arc<Conn>,
    cmd: Command,
    stop: &watch::Receiver<bool>,
) -> Result<Value, ErrorBody> {
    let ok = |v: Value| Ok::<Value, ErrorBody>(v);
    match cmd {
        Command::Auth(_) => unreachable!("handled before"),
        Command::Status => ok(serde_json::to_value(state.status(conn.id)).unwrap_or_default()),
        Command::Move(p) => {
            let start = Instant::now();
            let target = p.target_um();
            state
                .stage(StageCmd::Move { target_um: target })
                .await
                .map_err(|e| explain_out_of_range(e, &target, &state.workspace))?;
            // The reply leaves the control thread a moment before the tick that applied the
            // command publishes its snapshot: judge only snapshots from later ticks.
            let applied_after = state.snapshot().ticks;
            let tol = p.tolerance_um.unwrap_or(protocol::DEFAULT_TOLERANCE_UM);
            let timeout =
                Duration::from_secs_f64(p.timeout_s.unwrap_or(protocol::DEFAULT_MOVE_TIMEOUT_S));
            let mut settled = false;
            let mut snap = state.snapshot();
            if p.wait {
                let mut stop = stop.clone();
                loop {
                    snap = state.snapshot();
                    if let Some(k) = snap.status.fault {
                        return Err(ErrorBody::new(
                            ErrorCode::Fault,
                            format!("fault latched during the move: {k}"),
                        ));
                    }
                    let fresh = snap.ticks > applied_after;
                    let moving = snap.status.activity == Activity::Moving;
                    settled = fresh
                        && !moving
                        && (0..2).all(|a| match target[a] {
                            Some(t) => (snap.status.position_um[a] - t).abs() <= tol,
                            None => true,
                        });
                    if settled || start.elapsed() >= timeout {
                        break;
                    }
                    tokio::select! {
                        _ = tokio::time::sleep(Duration::from_millis(1)) => {}
                        _ = stop.changed() => return Err(ErrorBody::new(
                            ErrorCode::ShuttingDown,
                            "the daemon is shutting down; the wait was interrupted",
                        )),
                    }
                }
            }
            let mut target_um = snap.status.target_um;
            for a in 0..2 {
                if let Some(t) = target[a] {
                    target_um[a] = t;
                }
            }
            ok(serde_json::to_value(MoveResult {
                position_um: snap.status.position_um,
                target_um,
                settled,
                elapsed_s: start.elapsed().as_secs_f64(),
            })
            .unwrap_or_default())
        }
        Command::Drive(p) => {
            state.stage(StageCmd::Drive { duty: p.duty }).await?;
            ok(json!({ "duty": p.duty }))
        }
        Command::Mode(p) => {
            state.stage(StageCmd::SetMode(p.mode)).await?;
            ok(json!({ "mode": p.mode }))
        }
        Command::Servo(p) => {
            state.stage(StageCmd::Servo(p.on)).await?;
            ok(json!({ "servo": p.on }))
        }
        Command::Stop => {
            state.stage(StageCmd::Stop).await?;
            ok(json!({ "position_um": state.snapshot().status.position_um }))
        }
        Command::Reset => {
            state.stage(StageCmd::Reset).await?;
            ok(json!({ "fault": null }))
        }
        Command::Track(p) => {
            let ws = &state.workspace;
            let center = p.center_um.unwrap_or([
                0.5 * (ws.min_um[0] + ws.max_um[0]),
                0.5 * (ws.min_um[1] + ws.max_um[1]),
            ]);
            let traj = match p.shape {
                TrackShape::Circle => Trajectory::Circle {
                    radius_um: p.radius_um.unwrap_or_default(),
                    freq_hz: p.frequency_hz,
                    center_um: center,
                    cycles: p.cycles(),
                },
                TrackShape::Sine => {
                    let mask = axes_mask(&p.axes);
                    let a = p.amplitude_um.unwrap_or_default();
                    Trajectory::Sine {
                        amplitude_um: [
                            if mask[0] { a } else { 0.0 },
                            if mask[1] { a } else { 0.0 },
                        ],
                        freq_hz: p.frequency_hz,
                        center_um: center,
                        phase_rad: [0.0, 0.0],
                        cycles: p.cycles(),
                    }
                }
            };
            // Subscribe before queueing so the end cannot be missed.
            let mut events = state.events.subscribe();
            state.stage(StageCmd::Track(traj)).await?;
            let duration_s = p.duration_s();
            if !p.wait {
                return ok(json!({ "started": true, "duration_s": duration_s }));
            }
            let timeout = Duration::from_secs_f64(2.0 * duration_s + 60.0);
            let r = wait_event(
                state,
                &mut events,
                stop,
                timeout,
                "the trajectory",
                |e| match e {
                    StageEvent::TrackDone {
                        max_error_um,
                        rms_error_um,
                    } => Some(TrackResult {
                        max_error_um: *max_error_um,
                        rms_error_um: *rms_error_um,
                    }),
                    _ => None,
                },
                |s| s.status.activity == Activity::Idle,
            )
            .await;
            ok(serde_json::to_value(r?).unwrap_or_default())
        }
        Command::Train(p) => {
            let mut fresh_layout = false;
            if let Some(variant) = p.variant {
                let current = snapshot_weights(state).await?;
                if current.config().variant != variant {
                    // Another layout cannot inherit the weights in use: it starts untrained.
                    let mut nn = *current.config();
                    nn.variant = variant;
                    let fresh = Compensator::new(&nn, state.nn_seed);
                    state.stage(StageCmd::LoadWeights(Box::new(fresh))).await?;
                    fresh_layout = true;
                }
            }
            state
                .stage(StageCmd::StartTraining {
                    axes: axes_mask(&p.axes),
                    budget_s: p.budget_s,
                })
                .await?;
            ok(json!({ "started": true, "budget_s": p.budget_s, "fresh_layout": fresh_layout }))
        }
        Command::TrainStop => {
            state.stage(StageCmd::StopTraining).await?;
            ok(json!({ "stopped": true }))
        }
        Command::WeightsGet => {
            let comp = snapshot_weights(state).await?;
            let doc = WeightsFile::from_compensator(&comp, &state.workspace);
            serde_json::to_value(&doc)
                .map_err(|e| ErrorBody::new(ErrorCode::Internal, e.to_string()))
        }
        Command::WeightsPut(p) => {
            let doc = WeightsFile::from_value(p.weights)
                .map_err(|e| bad(format!("invalid weights document: {e}")))?;
            if doc.workspace() != &state.workspace {
                return Err(bad(format!(
                    "the weights were trained for workspace {:?}, the stage uses {:?}; the \
                     NN inputs are normalised over the workspace, so they do not apply",
                    doc.workspace(),
                    state.workspace
                )));
            }
            let comp = doc
                .into_compensator()
                .map_err(|e| bad(format!("invalid weights document: {e}")))?;
            let trained = comp.is_trained();
            state.stage(StageCmd::LoadWeights(Box::new(comp))).await?;
            ok(json!({ "trained": trained }))
        }
        Command::Save => {
            let comp = snapshot_weights(state).await?;
            if !comp.is_trained() {
                return Err(ErrorBody::new(
                    ErrorCode::NotTrained,
                    "nothing to save: the compensator is untrained (train or weights_put first)",
                ));
            }
            let doc = WeightsFile::from_compensator(&comp, &state.workspace);
            let text = doc.to_json_string();
            let dir = state.state_dir.clone();
            let path = tokio::task::spawn_blocking(move || {
                state::write_atomic(&dir, state::WEIGHTS_FILE, text.as_bytes())
            })
            .await
            .map_err(|e| ErrorBody::new(ErrorCode::Internal, e.to_string()))?
            .map_err(|e| {
                ErrorBody::new(
                    ErrorCode::Io,
                    format!(
                        "cannot save weights into {}: {e}",
                        state.state_dir.display()
                    ),
                )
            })?;
            ok(json!({ "path": path.display().to_string() }))
        }
        Command::RecordStart(p) => {
            let path = state.record_dir.join(p.file_name());
            let (tx, rx) = oneshot::channel();
            state
                .recorder
                .send(RecorderMsg::Start {
                    path,
                    decimation: p.decimation.unwrap_or(1),
                    reply: tx,
                })
                .map_err(|_| ErrorBody::new(ErrorCode::ShuttingDown, "the recorder has stopped"))?;
            let r: RecordResult = rx.await.map_err(|_| {
                ErrorBody::new(ErrorCode::ShuttingDown, "the recorder has stopped")
            })??;
            ok(serde_json::to_value(r).unwrap_or_default())
        }
        Command::RecordStop => {
            let (tx, rx) = oneshot::channel();
            state
                .recorder
                .send(RecorderMsg::Stop { reply: tx })
                .map_err(|_| ErrorBody::new(ErrorCode::ShuttingDown, "the recorder has stopped"))?;
            let r: RecordResult = rx.await.map_err(|_| {
                ErrorBody::new(ErrorCode::ShuttingDown, "the recorder has stopped")
            })??;
            ok(serde_json::to_value(r).unwrap_or_default())
        }
        Command::Calibrate(p) => {
            let mut events = state.events.subscribe();
            state.stage(StageCmd::Calibrate).await?;
            if !p.wait {
                return ok(json!({ "started": true }));
            }
            let timeout = Duration::from_secs_f64(
                p.timeout_s.unwrap_or(protocol::DEFAULT_CALIBRATE_TIMEOUT_S),
            );
            let lffc = wait_event(
                state,
                &mut events,
                stop,
                timeout,
                "the calibration",
                |e| match e {
                    StageEvent::CalibrationDone {
                        lffc,
                        applied,
                        max_error_um,
                    } => Some((*lffc, *applied, *max_error_um)),
                    _ => None,
                },
                |_| false,
            )
            .await?;
            let (lffc, applied, max_error_um) = lffc;
            if !applied {
                return Err(ErrorBody::new(
                    ErrorCode::OutOfRange,
                    format!(
                        "calibration not applied: the servo did not hold the boundaries \
                         (largest error x {:.3} µm, y {:.3} µm) or a measured line is invalid \
                         ({lffc:?}); the LFFC in use is unchanged",
                        max_error_um[0], max_error_um[1]
                    ),
                ));
            }
            ok(json!({ "lffc": lffc, "applied": true, "max_error_um": max_error_um }))
        }
        Command::Subscribe(p) => {
            let mhz = (p.rate_hz * 1000.0).round().max(1.0) as u64;
            conn.subscribe_mhz.store(mhz, Ordering::Relaxed);
            let _ = conn.subscribe_changed.send(());
            ok(json!({ "rate_hz": p.rate_hz }))
        }
        Command::Unsubscribe => {
            conn.subscribe_mhz.store(0, Ordering::Relaxed);
            let _ = conn.subscribe_changed.send(());
            ok(json!({}))
        }
    }
}

async fn snapshot_weights(
    state: &ServerState,
) -> Result<Box<pas_core::compensator::Compensator>, ErrorBody> {
    match state.stage(StageCmd::SnapshotWeights).await? {
        Accepted::Weights(c) => Ok(c),
        Accepted::Done => Err(ErrorBody::new(
            ErrorCode::Internal,
            "the control loop returned no weights snapshot",
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn out_of_range_moves_are_explained_with_numbers() {
        let ws = Workspace::default();
        let e = ErrorBody::new(ErrorCode::OutOfRange, "x target is outside the workspace");
        let e = explain_out_of_range(e, &[Some(50.0), Some(3.0)], &ws);
        assert_eq!(e.code, ErrorCode::OutOfRange);
        assert_eq!(
            e.message,
            "x target 50 µm is outside the workspace [0.5, 18] µm; nothing moved"
        );
        let busy = ErrorBody::new(ErrorCode::Busy, "busy");
        assert_eq!(
            explain_out_of_range(busy.clone(), &[Some(50.0), None], &ws).message,
            "busy"
        );
    }

    #[test]
    fn token_comparison() {
        assert!(token_eq("abc", "abc"));
        assert!(!token_eq("abc", "abd"));
        assert!(!token_eq("abc", "abcd"));
    }
}
