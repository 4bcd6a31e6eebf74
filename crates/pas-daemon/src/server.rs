//! The server's shared state and its commands: what each request does, how a waiting
//! command (`move` with `wait`, `track`, `calibrate`) waits, and what ends a wait early.
//! The connections themselves (framing, authentication, the lease, ordering) are
//! [`crate::session`]'s.
//!
//! - Every stage command is checked by the stage in the control thread before it acts
//!   (`Stage::validate`, then `apply`), and the verdict comes back before the response is
//!   sent: a refusal is synchronous and changes nothing.
//! - A waiting command ends early when the daemon shuts down (`shutting_down`), when any
//!   connection's `stop` or `servo off` is accepted (`busy`: "... was stopped"), and when its
//!   own connection closes — then, with `server.stop_on_disconnect` (the default), the
//!   activity it started is stopped.

use crate::bridge::{Accepted, Applied, BridgeCmd, BridgeReq, Recorded, StageEventMsg};
use crate::config::ServerConfig;
use crate::control::{LoopShared, Snapshot};
use crate::recorder::{RecorderMsg, RecorderShared};
use crate::session::Conn;
use crate::state;
pub(crate) use crate::waits::Waits;
use crate::waits::{Armed, Interrupt};
use crate::wire::{command_error, FromWire, ToWire};
use pas_core::compensator::{Compensator, NnVariant};
use pas_core::identify::Capture;
use pas_core::setpoint::TrajectoryError;
use pas_core::stage::{ActivityKind, Command as StageCmd, StageEvent, Trajectory};
use pas_core::weights::WeightsFile;
use pas_core::{Mode, Workspace};
use pas_protocol::{
    self as protocol, axes_mask, CalibrateResult, Command, CommandName, DriveResult, Empty,
    ErrorBody, ErrorCode, LoopStatus, ModeResult, MoveResult, RecordResult, RecordingStatus,
    ResetResult, RtStatus, SaveResult, ServoResult, Started, StatusResult, StopResult,
    SubscribeResult, TrackResult, TrackShape, TrackStarted, TrainStarted, TrainStopped,
    WeightsPutResult,
};
use serde::Serialize;
use serde_json::Value;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{broadcast, oneshot, watch};

pub use crate::session::run;

mod wave;

/// Time the control thread has to answer a command before the daemon calls it broken.
const CONTROL_REPLY_TIMEOUT: Duration = Duration::from_secs(2);

/// Everything the connection tasks share.
pub struct ServerState {
    /// The hello line (without newline).
    pub hello_line: String,
    /// The token clients must send (and its brake), if any.
    pub auth: Option<crate::auth::Auth>,
    /// Commands to the control thread.
    pub bridge: std::sync::mpsc::Sender<BridgeReq>,
    /// The control thread's state snapshot, republished by the bridge in order with the
    /// replies and events.
    pub snapshot: watch::Receiver<Snapshot>,
    /// Loop counters.
    pub loop_shared: Arc<LoopShared>,
    /// What the runtime parameters' ranges depend on besides the soft limits.
    pub param_facts: pas_core::stage::params::RangeFacts,
    /// The runtime parameters `param_save` writes.
    pub chosen_params: crate::params::Chosen,
    /// The position sensor's resolution (one encoder count), µm: the smallest tolerance a
    /// waiting `move` can be held to.
    pub resolution_um: f64,
    /// The time limit of a `reference` without `timeout_s`, s (from `[stage.reference]`).
    pub reference_default_timeout_s: f64,
    /// The encoder's maximum speed, µm/s: trajectories may peak at half of it.
    pub encoder_max_speed_um_per_s: f64,
    /// The loop's timing since start and over the recent window, as `status` reports it.
    pub loop_window: Arc<crate::loop_window::LoopWindow>,
    /// Real-time settings obtained.
    pub rt: RtStatus,
    /// Stage events.
    pub events: broadcast::Sender<StageEventMsg>,
    /// The live sample stream.
    pub streams: crate::stream::StreamHub,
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
    /// Connection and lease settings.
    pub config: ServerConfig,
    /// The stall that faults the loop, ms (`None`: the simulated plant never faults on one).
    pub stall_fault_ms: Option<f64>,
    /// The order of application (`Applied::seq`) of the last `stop` or `servo off` the stage
    /// accepted: a waiting command applied before it was stopped.
    pub stops: watch::Sender<u64>,
}

impl ServerState {
    /// Writes `text` into the file `name` of the state directory atomically
    /// ([`state::write_atomic`], off the async workers); returns its path. An error is `io`
    /// and says `what` was not kept and where.
    pub(crate) async fn keep_in_state_dir(
        &self,
        name: &'static str,
        text: String,
        what: &str,
    ) -> Result<std::path::PathBuf, ErrorBody> {
        let dir = self.state_dir.clone();
        tokio::task::spawn_blocking(move || state::write_atomic(&dir, name, text.as_bytes()))
            .await
            .map_err(|e| ErrorBody::new(ErrorCode::Internal, e.to_string()))?
            .map_err(|e| {
                ErrorBody::new(
                    ErrorCode::Io,
                    format!(
                        "{what} not saved: cannot write {}: {e}",
                        self.state_dir.join(name).display()
                    ),
                )
            })
    }

    pub(crate) fn snapshot(&self) -> Snapshot {
        *self.snapshot.borrow()
    }

    /// What the control thread publishes from now on, in tick order: subscribe before
    /// sending the command whose consequences are awaited.
    pub(crate) fn follow(&self) -> Follow {
        Follow {
            events: self.events.subscribe(),
            snapshots: self.snapshot.clone(),
            since_t_s: f64::INFINITY,
            pending: None,
            missed: 0,
        }
    }

    /// The status object for `conn`, from a snapshot no older than the last stage event
    /// forwarded to it: the bridge broadcasts a tick's events before it republishes the
    /// tick's snapshot, so a client that read an event (`train_done`) and asked for `status`
    /// at once could be answered from the tick before (`training` still true). Waits for
    /// that snapshot at most [`SNAPSHOT_CATCH_UP`] (a loop that stopped publishing, a fault
    /// or a stalled host, is answered from the last one).
    pub async fn status_after(&self, conn: &Conn) -> StatusResult {
        snapshot_catch_up(
            self.snapshot.clone(),
            conn.last_event_t_s(),
            SNAPSHOT_CATCH_UP,
            |s: &Snapshot| s.t_s,
        )
        .await;
        self.status(conn.id)
    }

    /// The status object for connection `conn_id`.
    pub fn status(&self, conn_id: u64) -> StatusResult {
        let snap = self.snapshot();
        let st = snap.status;
        let lease = *self.lease.lock().unwrap_or_else(|e| e.into_inner());
        let (lateness_us, recent) = self.loop_window.report();
        StatusResult {
            position_um: st.position_um,
            reference_um: st.reference_um,
            target_um: st.target_um,
            duty: st.duty,
            mode: st.mode.to_wire(),
            servo: st.servo,
            fault: st.fault.map(|f| f.to_wire()),
            training: st.activity == ActivityKind::Training,
            trained: st.trained,
            on_target: st.on_target,
            activity: st.activity.to_wire(),
            referenced: st.referenced,
            hysteresis_model: st.hysteresis_model,
            notch_on: st.notch_on,
            t_s: snap.t_s,
            loop_: LoopStatus {
                rate_hz: self.rate_hz,
                ticks: self.loop_shared.stats.ticks(),
                missed_deadlines: self.loop_shared.stats.missed_deadlines(),
                lateness_us,
                stalls: self.loop_shared.stats.stalls(),
                longest_stall_ms: self.loop_shared.stats.longest_stall_ns() as f64 * 1e-6,
                stall_fault_ms: self.stall_fault_ms,
                recent,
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
                error: self
                    .recorder_shared
                    .error
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .clone(),
            },
            plant: self.plant_name.to_string(),
            lease_held: lease.is_some(),
            lease_yours: lease.is_some_and(|(id, _)| id == conn_id),
            lease_holder: lease.map(|(_, peer)| peer.to_string()),
            clients: self.clients.load(Ordering::Relaxed),
        }
    }

    /// Sends a stage command to the control thread and waits for its verdict.
    pub(crate) async fn stage(&self, cmd: impl Into<BridgeCmd>) -> Result<Applied, ErrorBody> {
        self.stage_as(cmd, &mut None).await
    }

    /// Like [`ServerState::stage`]; if the stage accepts `cmd`, the protocol command in
    /// `record` (taken) is recorded with the loop time of the tick that applied it.
    pub(crate) async fn stage_as(
        &self,
        cmd: impl Into<BridgeCmd>,
        record: &mut Option<Recorded>,
    ) -> Result<Applied, ErrorBody> {
        self.send_bridge(cmd.into(), record.take()).await
    }

    async fn send_bridge(
        &self,
        cmd: BridgeCmd,
        record: Option<Recorded>,
    ) -> Result<Applied, ErrorBody> {
        let (tx, rx) = oneshot::channel();
        self.bridge
            .send(BridgeReq {
                cmd,
                record,
                reply: tx,
            })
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

    /// Halts every activity (`Stop`) and tells the waiting commands.
    pub(crate) async fn stop_all(
        &self,
        cmd: StageCmd,
        record: &mut Option<Recorded>,
    ) -> Result<(), ErrorBody> {
        let applied = self.stage_as(cmd, record).await?;
        // Waits end only for a stop applied after their own command (by order of
        // application, not of this call: a command applied after this stop but accepted
        // before this line runs is not stopped by it).
        self.stops
            .send_modify(|last| *last = (*last).max(applied.seq));
        Ok(())
    }

    /// Records an accepted command that sent nothing to the stage (`record_start`, `save`)
    /// in the recording's event channel, after everything the bridge has passed on so far.
    pub(crate) async fn log_command(&self, record: Recorded) {
        let _ = self.send_bridge(BridgeCmd::RecordOnly, Some(record)).await;
    }
}

/// What the control thread publishes after a command, in tick order: its events (the
/// broadcast) and its snapshots (the watch). The bridge sends an event before the snapshot
/// of its tick, so a snapshot seen here comes after every event of its tick and before.
pub(crate) struct Follow {
    events: broadcast::Receiver<StageEventMsg>,
    snapshots: watch::Receiver<Snapshot>,
    /// Loop time of the tick that applied the command: older events are not its doing.
    since_t_s: f64,
    /// A snapshot taken but not yet handed out: the events sent before it go first.
    pending: Option<Box<Snapshot>>,
    /// Events this follower lost (it fell behind the broadcast).
    missed: u64,
}

/// What [`Follow::next`] saw.
enum Seen {
    /// A stage event of the applying tick or later.
    Event(StageEventMsg),
    /// A snapshot published after the command's reply (boxed: it carries every runtime
    /// parameter's value, far larger than an event).
    Snapshot(Box<Snapshot>),
}

impl Follow {
    /// The command was applied in the tick at loop time `t_s`.
    pub(crate) fn applied(&mut self, t_s: f64) {
        self.since_t_s = t_s;
        // Every snapshot from now on was republished after the reply, so after the tick
        // that applied the command.
        self.snapshots.borrow_and_update();
    }

    /// Events lost so far because this follower fell behind (0 on any healthy daemon: the
    /// broadcast holds far more than a wait takes between two looks).
    pub(crate) fn missed(&self) -> u64 {
        self.missed
    }

    /// The next event (first, in order) or, when none is waiting, the next snapshot. A
    /// snapshot is handed out only once every event the bridge sent before it has been: the
    /// bridge broadcasts a tick's events before it publishes the tick's snapshot, so once the
    /// snapshot is seen those events are in the channel, and they are taken first.
    async fn next(&mut self) -> Result<Seen, ErrorBody> {
        loop {
            if let Some(snap) = self.pending.take() {
                if let Some(m) = self.try_event()? {
                    self.pending = Some(snap);
                    return Ok(Seen::Event(m));
                }
                return Ok(Seen::Snapshot(snap));
            }
            tokio::select! {
                biased;
                ev = self.events.recv() => match ev {
                    Ok(m) if m.t_s >= self.since_t_s => return Ok(Seen::Event(m)),
                    Ok(_) => {}
                    Err(broadcast::error::RecvError::Lagged(n)) => self.missed += n,
                    Err(broadcast::error::RecvError::Closed) => return Err(loop_stopped()),
                },
                changed = self.snapshots.changed() => {
                    changed.map_err(|_| loop_stopped())?;
                    self.pending = Some(Box::new(*self.snapshots.borrow_and_update()));
                }
            }
        }
    }

    /// An event of the applying tick or later already in the channel, without waiting.
    fn try_event(&mut self) -> Result<Option<StageEventMsg>, ErrorBody> {
        use broadcast::error::TryRecvError;
        loop {
            match self.events.try_recv() {
                Ok(m) if m.t_s >= self.since_t_s => return Ok(Some(m)),
                Ok(_) => {}
                Err(TryRecvError::Lagged(n)) => self.missed += n,
                Err(TryRecvError::Empty) => return Ok(None),
                Err(TryRecvError::Closed) => return Err(loop_stopped()),
            }
        }
    }
}

fn loop_stopped() -> ErrorBody {
    ErrorBody::new(ErrorCode::ShuttingDown, "the control loop has stopped")
}

/// A result in its JSON form.
pub(crate) fn typed<T: Serialize>(result: &T) -> Value {
    serde_json::to_value(result).expect("results always serialize")
}

/// Why an automatic `stop` was recorded.
#[derive(Serialize)]
struct StopReason {
    reason: &'static str,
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
                    protocol::AXIS_NAMES[a],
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

pub(crate) fn bad(message: impl Into<String>) -> ErrorBody {
    ErrorBody::new(ErrorCode::BadRequest, message)
}

/// The error that ends a wait on `what` for `why`; a closed connection first stops the
/// activity the command started (with `server.stop_on_disconnect`).
async fn interrupted(state: &ServerState, what: &str, why: Interrupt) -> ErrorBody {
    match why {
        Interrupt::Shutdown => ErrorBody::new(
            ErrorCode::ShuttingDown,
            format!("the daemon is shutting down; {what} was interrupted"),
        ),
        Interrupt::Stopped => ErrorBody::new(
            ErrorCode::Busy,
            format!("{what} was stopped (a `stop` or `servo off` was accepted)"),
        ),
        Interrupt::Closed => {
            if state.config.stop_on_disconnect {
                let mut record = Some(Recorded {
                    name: CommandName::Stop,
                    params: typed(&StopReason {
                        reason: "connection closed",
                    }),
                });
                if let Err(e) = state.stop_all(StageCmd::Stop, &mut record).await {
                    eprintln!("pas-daemon: stopping {what} of a closed connection: {e}");
                }
                ErrorBody::new(
                    ErrorCode::Busy,
                    format!("the connection closed; {what} was stopped"),
                )
            } else {
                ErrorBody::new(
                    ErrorCode::Busy,
                    format!("the connection closed; {what} goes on"),
                )
            }
        }
    }
}

/// Waits for the stage event `pick` accepts (or a fault, or an interrupt, or the timeout)
/// among what `follow` sees after the command was applied; `Err(busy "... was stopped")`
/// when the activity ended without it ([`wait_end`] says how that is known).
pub(crate) async fn wait_event<T>(
    state: &ServerState,
    follow: &mut Follow,
    armed: &mut Armed,
    timeout: Duration,
    what: &str,
    pick: impl FnMut(&StageEvent) -> Option<T>,
    ended: impl FnMut(&Snapshot) -> bool,
) -> Result<T, ErrorBody> {
    let at_timeout = AtTimeout::Fail;
    match wait_end(
        state,
        follow,
        armed,
        (timeout, at_timeout),
        what,
        pick,
        ended,
    )
    .await?
    {
        Waited::Event(t) => Ok(t),
        Waited::Ended { by_stop: true } => Err(interrupted(state, what, Interrupt::Stopped).await),
        Waited::Ended { by_stop: false } => Err(ErrorBody::new(
            ErrorCode::Busy,
            format!("{what} was stopped"),
        )),
    }
}

/// What the end of a wait's time does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum AtTimeout {
    /// Answer `internal` ("did not finish within ..."); the activity runs on.
    Fail,
    /// Stop the activity (recorded as a `stop` with this reason); the wait goes on to its
    /// end as for any stop, so an activity that reports when stopped answers with that.
    Stop(&'static str),
}

/// How [`wait_end`] ended without an error.
#[derive(Debug)]
pub(crate) enum Waited<T> {
    /// `pick` accepted an event (a stopped activity's own report among them).
    Event(T),
    /// The activity ended without such an event; `by_stop`: a `stop` or `servo off`
    /// applied after the command (or the wait's own, [`AtTimeout::Stop`]) ended it.
    Ended {
        /// A stop ended it.
        by_stop: bool,
    },
}

/// Waits for the end of what a command started: the event `pick` accepts (answered with
/// the first snapshot of its tick or later, so the status a client asks for next shows the
/// end), or a snapshot showing the activity over. The one ordered path makes the second conclusive: every event
/// of a tick leaves the control thread before that tick's snapshot ([`crate::control`]),
/// and [`Follow::next`] hands out a snapshot only after the events sent before it. So when a
/// snapshot on which `ended` holds arrives, the activity's own end event (a stopped wave's
/// `wave_done`, a stopped scan's `scan_done`) would already have come.
///
/// A `stop` or `servo off` applied after the command does not end the wait at once: the
/// wait reads on to the first snapshot after it (already published when the stop is known
/// here), taking the activity's report of its end if it makes one. A fault answers `fault`,
/// the daemon's shutdown and the connection's end answer as [`interrupted`] says. If the
/// follower lost events on the way (it fell behind) and the end is not among those it saw,
/// the answer is `internal`, naming how many, rather than a `busy` the stage never said.
pub(crate) async fn wait_end<T>(
    state: &ServerState,
    follow: &mut Follow,
    armed: &mut Armed,
    (timeout, at_timeout): (Duration, AtTimeout),
    what: &str,
    mut pick: impl FnMut(&StageEvent) -> Option<T>,
    mut ended: impl FnMut(&Snapshot) -> bool,
) -> Result<Waited<T>, ErrorBody> {
    let deadline = tokio::time::Instant::now() + timeout;
    let fault = |k| {
        ErrorBody::new(
            ErrorCode::Fault,
            format!("fault latched during {what}: {k}"),
        )
        .ended(what)
    };
    let mut stop_seen = false;
    let mut timed_out = false;
    // The event `pick` took and its tick's time: answered once a snapshot of that tick (or a
    // later one) is out, so that whatever the client asks next (`status`) already shows
    // what the event ended (a `reference` answered on its `reference_done` was followed by a
    // `status` still `referencing`). A tick's snapshot follows its events; a snapshot handed
    // out after the event may still be an earlier tick's. (1 ns: the two times are the same
    // tick's, computed apart.)
    let mut picked: Option<(T, f64)> = None;
    loop {
        tokio::select! {
            biased;
            seen = follow.next() => match seen? {
                Seen::Event(m) => {
                    if picked.is_some() {
                        continue;
                    }
                    if let Some(t) = pick(&m.event) {
                        picked = Some((t, m.t_s));
                        continue;
                    }
                    if let StageEvent::Fault(k) = m.event {
                        return Err(fault(k));
                    }
                }
                Seen::Snapshot(snap) => {
                    if let Some((t, t_s)) = picked.take() {
                        if snap.t_s + 1e-9 >= t_s {
                            return Ok(Waited::Event(t));
                        }
                        picked = Some((t, t_s));
                        continue;
                    }
                    if let Some(k) = snap.status.fault {
                        return Err(fault(k));
                    }
                    if stop_seen || ended(&snap) {
                        if follow.missed() > 0 {
                            return Err(ErrorBody::new(
                                ErrorCode::Internal,
                                format!(
                                    "{what} ended, but {} of the daemon's events did not reach \
                                     this wait (its report may be among them)",
                                    follow.missed()
                                ),
                            ));
                        }
                        return Ok(Waited::Ended { by_stop: stop_seen });
                    }
                }
            },
            _ = tokio::time::sleep_until(deadline), if !timed_out && picked.is_none() => match at_timeout {
                AtTimeout::Fail => {
                    return Err(ErrorBody::new(
                        ErrorCode::Internal,
                        format!("{what} did not finish within {timeout:?}"),
                    ));
                }
                AtTimeout::Stop(reason) => {
                    // Interrupted by its own stop (applied after the command) from here on.
                    timed_out = true;
                    let mut record = Some(Recorded {
                        name: CommandName::Stop,
                        params: serde_json::json!({ "reason": reason }),
                    });
                    state.stop_all(StageCmd::Stop, &mut record).await?;
                }
            },
            why = armed.interrupted(), if !stop_seen && picked.is_none() => {
                if why == Interrupt::Stopped {
                    stop_seen = true;
                } else {
                    return Err(interrupted(state, what, why).await);
                }
            }
        }
    }
}

/// A move's settle time: the latest of its moved axes' (an axis not moved does not count).
fn moved_settle_s(target: &[Option<f64>; 2], per_axis: [f64; 2]) -> Option<f64> {
    (0..2)
        .filter(|&a| target[a].is_some())
        .map(|a| per_axis[a])
        .reduce(f64::max)
}

/// The longest a `status` waits for the snapshot of the last event its client was sent
/// ([`ServerState::status_after`]).
pub const SNAPSHOT_CATCH_UP: Duration = Duration::from_millis(500);

/// Resolves once `rx` holds a value whose loop time (`t_s_of`) is at least `t_s`, or after
/// `wait`; at once if it already does. Returns whether it caught up.
pub(crate) async fn snapshot_catch_up<T>(
    mut rx: watch::Receiver<T>,
    t_s: f64,
    wait: Duration,
    t_s_of: impl Fn(&T) -> f64,
) -> bool {
    if t_s_of(&rx.borrow()) >= t_s {
        return true;
    }
    matches!(
        tokio::time::timeout(wait, rx.wait_for(|v| t_s_of(v) >= t_s)).await,
        Ok(Ok(_))
    )
}

/// Runs one parsed, authorised command and builds its result.
/// `record` is the command as the recording keeps it: the arm that sends the command's own
/// stage command takes it (so it is recorded with the tick that applied it); the caller
/// records what is left.
pub(crate) async fn run_command(
    state: &Arc<ServerState>,
    conn: &Arc<Conn>,
    cmd: Command,
    waits: &Waits,
    record: &mut Option<Recorded>,
) -> Result<Value, ErrorBody> {
    let ok = |v: Value| Ok::<Value, ErrorBody>(v);
    match cmd {
        Command::Auth(_) => unreachable!("handled before"),
        Command::Status => ok(typed(&state.status_after(conn).await)),
        Command::Move(p) => {
            let start = Instant::now();
            if let Some(t) = p.tolerance_um.filter(|t| *t < state.resolution_um) {
                // Positions are known to one count: a window narrower than that is met only
                // by chance, so the wait could never be trusted (or never end).
                return Err(ErrorBody::new(
                    ErrorCode::OutOfRange,
                    format!(
                        "tolerance_um = {t} µm is below one encoder count ({} µm); use at \
                         least {} µm (nothing moved)",
                        state.resolution_um, state.resolution_um
                    ),
                ));
            }
            let mut target = p.target_um();
            let mut armed = waits.arm(&state.stops);
            let mut follow = state.follow();
            let applied = if p.relative {
                // The stage resolves the displacement in the applying tick and names the
                // absolute target if it refuses it.
                let cmd = StageCmd::MoveBy { delta_um: target };
                let applied = state.stage_as(cmd, record).await?;
                // The snapshot of the applying tick is published before the reply.
                let resolved = state.snapshot().status.target_um;
                for a in 0..2 {
                    target[a] = target[a].map(|_| resolved[a]);
                }
                applied
            } else {
                state
                    .stage_as(StageCmd::Move { target_um: target }, record)
                    .await
                    .map_err(|e| explain_out_of_range(e, &target, &state.workspace))?
            };
            armed.accepted(&applied);
            follow.applied(applied.t_s);
            // The stage's settle window (a runtime parameter) is the default tolerance.
            let window_um = crate::params::settle_windows_um(&state.snapshot().params);
            let tol = |a: usize| p.tolerance_um.unwrap_or(window_um[a]);
            let within = |pos: &[f64; 2]| {
                (0..2).all(|a| match target[a] {
                    Some(t) => (pos[a] - t).abs() <= tol(a),
                    None => true,
                })
            };
            let timeout =
                Duration::from_secs_f64(p.timeout_s.unwrap_or(protocol::DEFAULT_MOVE_TIMEOUT_S));
            let deadline = tokio::time::Instant::now() + timeout;
            let mut snap = state.snapshot();
            let mut position_um = snap.status.position_um;
            let mut settled = false;
            // The stage says when the move settled (`move_settled`, with its settle time by
            // the stage's rule); if its position is not within this request's tolerance, the
            // snapshots after it tell when it is.
            let mut settle_seen = false;
            let mut settle_s = None;
            let fault = |k| {
                ErrorBody::new(
                    ErrorCode::Fault,
                    format!("fault latched during the move: {k}"),
                )
                .ended("the move")
            };
            while p.wait && !settled {
                tokio::select! {
                    seen = follow.next() => match seen? {
                        Seen::Event(m) => match m.event {
                            StageEvent::MoveSettled { settle_s: per_axis } => {
                                settle_seen = true;
                                settle_s = moved_settle_s(&target, per_axis);
                                position_um = m.position_um;
                                settled = within(&m.position_um);
                            }
                            StageEvent::Fault(k) => return Err(fault(k)),
                            _ => {}
                        },
                        Seen::Snapshot(s) => {
                            snap = *s;
                            position_um = s.status.position_um;
                            if let Some(k) = s.status.fault {
                                return Err(fault(k));
                            }
                            settled = settle_seen
                                && s.status.activity != ActivityKind::Moving
                                && within(&s.status.position_um);
                        }
                    },
                    _ = tokio::time::sleep_until(deadline) => break,
                    why = armed.interrupted() => {
                        return Err(interrupted(state, "the move", why).await);
                    }
                }
            }
            if !p.wait {
                position_um = state.snapshot().status.position_um;
            }
            let mut target_um = snap.status.target_um;
            for a in 0..2 {
                if let Some(t) = target[a] {
                    target_um[a] = t;
                }
            }
            ok(typed(&MoveResult {
                position_um,
                target_um,
                settled,
                elapsed_s: start.elapsed().as_secs_f64(),
                settle_s: if settled { settle_s } else { None },
            }))
        }
        Command::Drive(p) => {
            state
                .stage_as(StageCmd::Drive { duty: p.duty }, record)
                .await?;
            ok(typed(&DriveResult { duty: p.duty }))
        }
        Command::Mode(p) => {
            state
                .stage_as(StageCmd::SetMode(Mode::from_wire(p.mode)), record)
                .await?;
            ok(typed(&ModeResult { mode: p.mode }))
        }
        Command::Servo(p) => {
            if p.on {
                state.stage_as(StageCmd::Servo(true), record).await?;
            } else {
                state.stop_all(StageCmd::Servo(false), record).await?;
            }
            ok(typed(&ServoResult { servo: p.on }))
        }
        Command::Stop => {
            state.stop_all(StageCmd::Stop, record).await?;
            ok(typed(&StopResult {
                position_um: state.snapshot().status.position_um,
            }))
        }
        Command::Reset => {
            state.stage_as(StageCmd::Reset, record).await?;
            ok(typed(&ResetResult { fault: None }))
        }
        Command::Wave(p) => wave::run(state, p, waits, record).await,
        Command::Track(p) => {
            let center = p.center_um.unwrap_or(state.workspace.to_wire().center_um());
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
            // Refused here with the numbers (the stage would refuse it too, in fewer words).
            let enc_max = state.encoder_max_speed_um_per_s;
            if let Err(e) = traj.validate(&state.workspace, enc_max) {
                let code = match e {
                    TrajectoryError::Bad(_) => ErrorCode::BadRequest,
                    _ => ErrorCode::OutOfRange,
                };
                let why = traj.explain(&e, &state.workspace, enc_max);
                return Err(ErrorBody::new(code, format!("{why}; nothing moved")));
            }
            // Follow before queueing so the end cannot be missed.
            let mut follow = state.follow();
            let mut armed = waits.arm(&state.stops);
            let cmd = if p.learn || p.learned {
                StageCmd::LearnTrack {
                    traj,
                    learn: p.learn,
                }
            } else {
                StageCmd::Track(traj)
            };
            let applied = state.stage_as(cmd, record).await?;
            armed.accepted(&applied);
            follow.applied(applied.t_s);
            let duration_s = p.duration_s();
            if !p.wait {
                return ok(typed(&TrackStarted {
                    started: true,
                    duration_s,
                }));
            }
            let timeout = Duration::from_secs_f64(2.0 * duration_s + 60.0);
            let r = wait_event(
                state,
                &mut follow,
                &mut armed,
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
                |s| s.status.activity != ActivityKind::Tracking,
            )
            .await;
            ok(typed(&r?))
        }
        Command::Scan(p) => crate::scan::run(state, waits, record, p).await,
        Command::Train(p) => {
            // The weights in use before another layout replaced them (to put back if the
            // stage refuses the training).
            let mut replaced = None;
            if let Some(variant) = p.variant.map(NnVariant::from_wire) {
                let current = snapshot_weights(state).await?;
                if current.compensator.config().variant != variant {
                    // Another layout cannot inherit the weights in use: it starts untrained.
                    // A learned correction stays unless it corrects the NN's feedforward.
                    let mut nn = *current.compensator.config();
                    nn.variant = variant;
                    let fresh = pas_core::stage::Weights {
                        compensator: Compensator::new(&nn, state.nn_seed),
                        learned: current.learned.filter(|l| !l.mode.uses_nn()),
                        hysteresis: current.hysteresis,
                    };
                    state.stage(BridgeCmd::LoadWeights(Box::new(fresh))).await?;
                    replaced = Some(current);
                }
            }
            let fresh_layout = replaced.is_some();
            // A fresh `state` compensator with a model held: first fitted to its inverse.
            let before = match &replaced {
                Some(_) => None,
                None => Some(snapshot_weights(state).await?),
            };
            let current = match &before {
                Some(w) => w.clone(),
                None => snapshot_weights(state).await?,
            };
            let prefit_rms_duty = crate::state_nn::prefit_if_fresh(state, &current).await?;
            if prefit_rms_duty.is_some() && replaced.is_none() {
                replaced = before;
            }
            let started = state
                .stage_as(
                    StageCmd::StartTraining {
                        axes: axes_mask(&p.axes),
                        budget_s: p.budget_s,
                    },
                    record,
                )
                .await;
            if let (Err(e), Some(previous)) = (&started, replaced) {
                // Refused: nothing changes, the weights in use included.
                if let Err(back) = state.stage(BridgeCmd::LoadWeights(previous)).await {
                    return Err(ErrorBody::new(
                        e.code,
                        format!(
                            "{}; the weights in use could not be put back ({})",
                            e.message, back.message
                        ),
                    ));
                }
            }
            started?;
            ok(typed(&TrainStarted {
                started: true,
                budget_s: p.budget_s,
                fresh_layout,
                prefit_rms_duty,
            }))
        }
        Command::TrainStop => {
            state.stage_as(StageCmd::StopTraining, record).await?;
            ok(typed(&TrainStopped { stopped: true }))
        }
        Command::WeightsGet => {
            let weights = snapshot_weights(state).await?;
            let doc = WeightsFile::from_weights(&weights, &state.workspace);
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
            let weights = doc
                .into_weights()
                .map_err(|e| bad(format!("invalid weights document: {e}")))?;
            let trained = weights.compensator.is_trained();
            let learned = weights.learned.is_some();
            let hysteresis = weights.hysteresis.is_some();
            state
                .stage_as(BridgeCmd::LoadWeights(Box::new(weights)), record)
                .await?;
            ok(typed(&WeightsPutResult {
                trained,
                learned,
                hysteresis,
            }))
        }
        Command::Save => {
            let weights = snapshot_weights(state).await?;
            if !weights.compensator.is_trained()
                && weights.learned.is_none()
                && weights.hysteresis.is_none()
            {
                return Err(ErrorBody::new(
                    ErrorCode::NotTrained,
                    pas_protocol::error::NOTHING_TO_SAVE,
                ));
            }
            let doc = WeightsFile::from_weights(&weights, &state.workspace);
            let path = state
                .keep_in_state_dir(state::WEIGHTS_FILE, doc.to_json_string(), "weights")
                .await?;
            ok(typed(&SaveResult {
                path: path.display().to_string(),
            }))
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
            ok(typed(&r))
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
            ok(typed(&r))
        }
        Command::Calibrate(p) if p.hysteresis => {
            let axes = axes_mask(&p.axes);
            let mut follow = state.follow();
            let mut armed = waits.arm(&state.stops);
            let applied = state
                .stage_as(StageCmd::CalibrateHysteresis { axes }, record)
                .await?;
            armed.accepted(&applied);
            follow.applied(applied.t_s);
            let timeout = Duration::from_secs_f64(
                p.timeout_s.unwrap_or(protocol::DEFAULT_CALIBRATE_TIMEOUT_S),
            );
            let samples = wait_event(
                state,
                &mut follow,
                &mut armed,
                timeout,
                "the hysteresis sweep",
                |e| match e {
                    StageEvent::HysteresisSwept { samples, .. } => Some(*samples),
                    _ => None,
                },
                |s| s.status.activity != ActivityKind::Calibrating,
            )
            .await?;
            ok(typed(
                &crate::hysteresis::finish(state, axes, samples).await?,
            ))
        }
        Command::Calibrate(p) => {
            let mut follow = state.follow();
            let mut armed = waits.arm(&state.stops);
            let applied = state.stage_as(StageCmd::Calibrate, record).await?;
            armed.accepted(&applied);
            follow.applied(applied.t_s);
            if !p.wait {
                return ok(typed(&Started { started: true }));
            }
            let timeout = Duration::from_secs_f64(
                p.timeout_s.unwrap_or(protocol::DEFAULT_CALIBRATE_TIMEOUT_S),
            );
            let lffc = wait_event(
                state,
                &mut follow,
                &mut armed,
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
                |s| s.status.activity != ActivityKind::Calibrating,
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
            ok(typed(&CalibrateResult {
                lffc: lffc.to_wire(),
                applied: true,
                max_error_um,
            }))
        }
        Command::Identify(p) => {
            let axes = axes_mask(&p.axes);
            let mut follow = state.follow();
            let mut armed = waits.arm(&state.stops);
            let applied = state.stage_as(StageCmd::Identify { axes }, record).await?;
            armed.accepted(&applied);
            follow.applied(applied.t_s);
            let timeout = Duration::from_secs_f64(
                p.timeout_s.unwrap_or(protocol::DEFAULT_IDENTIFY_TIMEOUT_S),
            );
            let mut capture = Capture::default();
            wait_event(
                state,
                &mut follow,
                &mut armed,
                timeout,
                "the identification",
                |e| capture.take(e).then_some(()),
                |s| s.status.activity != ActivityKind::Identifying,
            )
            .await?;
            let result = crate::identify::finish(state, capture, p.apply).await?;
            ok(typed(&result))
        }
        Command::Reference(p) => {
            let axes = axes_mask(&p.axes);
            let mut follow = state.follow();
            let mut armed = waits.arm(&state.stops);
            let applied = state.stage_as(StageCmd::Reference { axes }, record).await?;
            armed.accepted(&applied);
            follow.applied(applied.t_s);
            let timeout =
                Duration::from_secs_f64(p.timeout_s.unwrap_or(state.reference_default_timeout_s));
            let (axes, shift_um) = wait_event(
                state,
                &mut follow,
                &mut armed,
                timeout,
                "the reference run",
                |e| match e {
                    StageEvent::ReferenceDone { axes, shift_um } => Some((*axes, *shift_um)),
                    _ => None,
                },
                |s| s.status.activity != ActivityKind::Referencing,
            )
            .await?;
            let st = state.snapshot().status;
            ok(typed(&protocol::ReferenceResult {
                axes,
                shift_um,
                position_um: st.position_um,
                referenced: st.referenced,
            }))
        }
        Command::ParamList => ok(crate::params::list(state)),
        Command::ParamGet(p) => crate::params::get(state, &p),
        Command::ParamSet(p) => crate::params::set(state, &p, record).await,
        Command::ParamSave => crate::params::save(state).await,
        Command::Subscribe(p) => {
            let mhz = (p.rate_hz * 1000.0).round().max(1.0) as u64;
            conn.subscribe_mhz.store(mhz, Ordering::Relaxed);
            let _ = conn.subscribe_changed.send(());
            ok(typed(&SubscribeResult { rate_hz: p.rate_hz }))
        }
        Command::Unsubscribe => {
            conn.subscribe_mhz.store(0, Ordering::Relaxed);
            let _ = conn.subscribe_changed.send(());
            ok(typed(&Empty {}))
        }
        Command::RecordList => ok(typed(&crate::recordings::list(state).await?)),
        Command::RecordFetch(p) => ok(typed(&crate::recordings::fetch(state, p).await?)),
        Command::RecordDelete(p) => ok(typed(&crate::recordings::delete(state, p).await?)),
        Command::StreamStart(p) => ok(typed(&state.streams.start(&conn.stream, conn.id, p)?)),
        Command::StreamStop => ok(typed(&state.streams.stop(&conn.stream, conn.id)?)),
    }
}

async fn snapshot_weights(state: &ServerState) -> Result<Box<pas_core::stage::Weights>, ErrorBody> {
    match state.stage(BridgeCmd::SnapshotWeights).await?.accepted {
        Accepted::Weights(c) => Ok(c),
        Accepted::Done | Accepted::Sweep(_) => Err(ErrorBody::new(
            ErrorCode::Internal,
            "the control loop returned no weights snapshot",
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Regression: `status` right after an event could be answered from the snapshot before
    /// the event's tick (tests/daemon_e2e.rs `train_and_track_events` read `training: true`
    /// after `train_done` under load). The catch-up waits for the newer snapshot, returns
    /// at once when it is there, and gives up after its wait when none comes.
    #[tokio::test]
    async fn status_waits_for_the_snapshot_of_the_last_event() {
        let (tx, rx) = watch::channel(1.0_f64);
        assert!(snapshot_catch_up(rx.clone(), 1.0, Duration::from_secs(5), |t| *t).await);
        let publisher = tokio::spawn(async move {
            tokio::time::sleep(Duration::from_millis(20)).await;
            tx.send(1.5).unwrap();
            tx
        });
        assert!(snapshot_catch_up(rx.clone(), 1.5, Duration::from_secs(5), |t| *t).await);
        assert_eq!(*rx.borrow(), 1.5);
        let _tx = publisher.await.unwrap();
        // Nothing newer comes: answered after the wait, from what is there.
        assert!(!snapshot_catch_up(rx.clone(), 2.0, Duration::from_millis(10), |t| *t).await);
    }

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
}
