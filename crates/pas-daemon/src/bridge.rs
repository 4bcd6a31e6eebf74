//! The bridge thread between the asynchronous server and the control thread: it owns the
//! non-real-time ends of the control rings.
//!
//! - Commands from any number of client tasks arrive on a channel; the bridge numbers them
//!   and pushes them into the single-producer command ring (keeping a backlog if the ring is
//!   momentarily full), then answers each client when the control thread's reply comes back
//!   through the out ring.
//! - A hysteresis sweep's record (`SnapshotSweep`) leaves the same way, by value in its own
//!   ring, counted with the weights commands.
//! - Weights travel by value in their own rings: for a `LoadWeights` the bridge moves the
//!   compensator into the weights-in ring just before the command; a `SnapshotWeights` is
//!   answered with the copy the control thread put in the weights-out ring before its reply.
//!   At most [`WEIGHTS_RING`] weights commands are outstanding, so the rings never overflow.
//!   A wave goes the same way: moved into the wave ring just before its `Wave` command, and
//!   only while the ring has room (the control thread takes one per command).
//! - Stage events become protocol event lines, broadcast to the client tasks and sent to the
//!   recorder.
//!
//! - One ordered path: at each wake the bridge reads the control thread's snapshot first,
//!   takes exactly the out-ring items that snapshot counts ([`Snapshot::out_items`]: they are
//!   all in the ring before it is published), handles them in ring order — each reply, each
//!   event — then republishes the snapshot on a tokio `watch`, then answers the replies taken.
//!   So the server sees events and snapshots in tick order (a snapshot never overtakes an
//!   event of its own or an earlier tick), and when a reply arrives the snapshot of the tick
//!   that applied its command is already published (a `status` after a reply reflects it).
//! - The recording's `command` events are written here too, in the same order: an accepted
//!   command's [`Recorded`] goes to the recorder with the loop time of the tick that applied
//!   it, before the events of that tick; one without a stage command (`record_start`, `save`)
//!   gets the loop time of the last snapshot republished.
//!
//! It wakes every [`IDLE_WAKE`] when idle (to forward events) and every [`BUSY_WAKE`] while a
//! reply is outstanding, so a command is answered within about a tick plus that interval.

use crate::control::Snapshot;
use crate::control::{ControlCmd, ControlMsg, Outgoing, COMMAND_RING, WEIGHTS_RING};
use crate::recorder::RecorderMsg;
use crate::ring::{Consumer, Producer};
use crate::triple;
use pas_core::hysteresis::SweepRecord;
use pas_core::stage::Weights;
use pas_core::stage::{Command, CommandError, StageEvent};
use pas_core::wave::Wave;
use pas_protocol::event::CommandEvent;
use pas_protocol::{CommandName, Event};
use serde_json::Value;
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{broadcast, oneshot, watch};

/// Wake-up interval with nothing outstanding.
pub const IDLE_WAKE: Duration = Duration::from_millis(1);
/// Wake-up interval while a reply is outstanding.
pub const BUSY_WAKE: Duration = Duration::from_micros(50);

/// What a command returns when the stage accepted it.
#[derive(Debug)]
pub enum Accepted {
    /// Done.
    Done,
    /// The weights snapshot asked for by `SnapshotWeights`.
    Weights(Box<Weights>),
    /// The sweep record asked for by `SnapshotSweep`.
    Sweep(Box<SweepRecord>),
}

/// What a client task asks of the control thread.
#[derive(Debug)]
pub enum BridgeCmd {
    /// A stage command.
    Stage(Command),
    /// Use these weights (boxed only on this side; they cross to the control thread by
    /// value).
    LoadWeights(Box<Weights>),
    /// A copy of the weights in use.
    SnapshotWeights,
    /// Start this wave (boxed only on this side; it crosses to the control thread by value
    /// in the wave ring).
    Wave(Box<Wave>),
    /// A copy of the last hysteresis sweep's record.
    SnapshotSweep,
    /// Replace an axis's tuning (an applied identification).
    ApplyTuning {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// The tuning.
        tuning: pas_core::stage::AxisTuning,
    },
    /// Nothing for the control thread: only write the request's `record`.
    RecordOnly,
}

impl From<Command> for BridgeCmd {
    fn from(cmd: Command) -> Self {
        BridgeCmd::Stage(cmd)
    }
}

/// A command and where to send its answer.
pub struct BridgeReq {
    /// The command.
    pub cmd: BridgeCmd,
    /// Recorded as a `command` event if the stage accepts `cmd`.
    pub record: Option<Recorded>,
    /// The answer.
    pub reply: Answer,
}

/// Where a command's answer goes.
pub type Answer = oneshot::Sender<Result<Applied, CommandError>>;

/// An accepted command with the loop time of the tick that applied it.
#[derive(Debug)]
pub struct Applied {
    /// Loop time of the tick that applied the command, s (for [`BridgeCmd::RecordOnly`]: of
    /// the last snapshot republished).
    pub t_s: f64,
    /// The command's place in the order the control thread applies commands in (0 for
    /// [`BridgeCmd::RecordOnly`], which the control thread never sees): of two applied
    /// commands, the one with the larger `seq` was applied after the other.
    pub seq: u64,
    /// What the command returned.
    pub accepted: Accepted,
}

/// A protocol command as the recording keeps it (a `command` event).
#[derive(Debug, Clone)]
pub struct Recorded {
    /// The command.
    pub name: CommandName,
    /// Its parameters.
    pub params: Value,
}

/// A stage event as broadcast to client tasks.
#[derive(Debug, Clone)]
pub struct StageEventMsg {
    /// Loop time, s.
    pub t_s: f64,
    /// The stage event.
    pub event: StageEvent,
    /// Measured position in the event's tick, µm.
    pub position_um: [f64; 2],
    /// Its protocol line (without the newline), serialized once for every client.
    pub line: Arc<str>,
}

struct Pending {
    reply: Answer,
    record: Option<Recorded>,
    /// A weights command (counted against [`WEIGHTS_RING`]).
    weights: bool,
    /// A snapshot: the answer is the copy in the weights-out ring.
    wants_weights: bool,
    /// A sweep snapshot: the answer is the copy in the sweep-out ring.
    wants_sweep: bool,
}

/// The bridge's state; run it with [`Bridge::spawn`].
pub struct Bridge {
    commands: Producer<ControlMsg>,
    weights_in: Producer<Weights>,
    waves_in: Producer<Wave>,
    out: Consumer<Outgoing>,
    weights_out: Consumer<Weights>,
    sweep_out: Consumer<SweepRecord>,
    rx: Receiver<BridgeReq>,
    events: broadcast::Sender<StageEventMsg>,
    recorder: Sender<RecorderMsg>,
    snapshot: triple::Reader<Snapshot>,
    snapshots: watch::Sender<Snapshot>,
    /// Out-ring items taken so far.
    consumed: u64,
    /// Loop time of the last snapshot republished, s.
    last_t_s: f64,
    /// Answers taken in this round, sent after the snapshot is republished.
    answers: Vec<(Answer, Result<Applied, CommandError>)>,
    stop: Arc<AtomicBool>,
    pending: HashMap<u64, Pending>,
    backlog: VecDeque<(u64, BridgeReq)>,
    /// Weights commands in flight.
    weights_pending: usize,
    next_seq: u64,
}

impl Bridge {
    /// A bridge over the rings. `position` reads the current position (for `move_settled`).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        commands: Producer<ControlMsg>,
        weights_in: Producer<Weights>,
        waves_in: Producer<Wave>,
        out: Consumer<Outgoing>,
        weights_out: Consumer<Weights>,
        sweep_out: Consumer<SweepRecord>,
        rx: Receiver<BridgeReq>,
        events: broadcast::Sender<StageEventMsg>,
        recorder: Sender<RecorderMsg>,
        snapshot: triple::Reader<Snapshot>,
        snapshots: watch::Sender<Snapshot>,
        stop: Arc<AtomicBool>,
    ) -> Bridge {
        Bridge {
            commands,
            weights_in,
            waves_in,
            out,
            weights_out,
            sweep_out,
            rx,
            events,
            recorder,
            snapshot,
            snapshots,
            consumed: 0,
            last_t_s: 0.0,
            answers: Vec::new(),
            stop,
            pending: HashMap::new(),
            backlog: VecDeque::new(),
            weights_pending: 0,
            next_seq: 1,
        }
    }

    /// Starts the thread.
    pub fn spawn(self) -> std::io::Result<std::thread::JoinHandle<()>> {
        std::thread::Builder::new()
            .name("pas-bridge".into())
            .spawn(move || self.run())
    }

    fn run(mut self) {
        loop {
            let wake = if self.pending.is_empty() && self.backlog.is_empty() {
                IDLE_WAKE
            } else {
                BUSY_WAKE
            };
            match self.rx.recv_timeout(wake) {
                Ok(req) => {
                    self.enqueue(req);
                    while let Ok(req) = self.rx.try_recv() {
                        self.enqueue(req);
                    }
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => {
                    if self.pending.is_empty() && self.backlog.is_empty() {
                        self.drain_out();
                        return;
                    }
                }
            }
            self.feed();
            self.drain_out();
            if self.stop.load(Ordering::Relaxed) {
                self.drain_out();
                return;
            }
        }
    }

    fn enqueue(&mut self, req: BridgeReq) {
        if matches!(req.cmd, BridgeCmd::RecordOnly) {
            // Nothing for the control thread: record it after everything republished so far.
            if let Some(r) = req.record {
                self.record(self.last_t_s, r);
            }
            let _ = req.reply.send(Ok(Applied {
                t_s: self.last_t_s,
                seq: 0,
                accepted: Accepted::Done,
            }));
            return;
        }
        let seq = self.next_seq;
        self.next_seq += 1;
        self.backlog.push_back((seq, req));
    }

    /// Moves backlog into the command ring while fewer than its capacity are outstanding
    /// (and fewer than [`WEIGHTS_RING`] weights commands), in order.
    fn feed(&mut self) {
        while self.pending.len() < COMMAND_RING / 2 {
            let Some((_, req)) = self.backlog.front() else {
                return;
            };
            let weights = matches!(
                req.cmd,
                BridgeCmd::LoadWeights(_)
                    | BridgeCmd::SnapshotWeights
                    | BridgeCmd::SnapshotSweep
                    | BridgeCmd::RecordOnly
            );
            if weights && self.weights_pending >= WEIGHTS_RING {
                return;
            }
            // The control thread takes one wave per wave command: room in the ring now is
            // room for this one.
            let wave = matches!(req.cmd, BridgeCmd::Wave(_));
            if self.commands.len() >= self.commands.capacity()
                || (weights && self.weights_in.len() >= self.weights_in.capacity())
                || (wave && self.waves_in.len() >= self.waves_in.capacity())
            {
                return;
            }
            let Some((seq, req)) = self.backlog.pop_front() else {
                return;
            };
            let wants_sweep = matches!(req.cmd, BridgeCmd::SnapshotSweep);
            let (cmd, wants_weights) = match req.cmd {
                BridgeCmd::Stage(c) => (ControlCmd::Stage(c), false),
                BridgeCmd::LoadWeights(comp) => {
                    // Room was checked above and this is the ring's only producer.
                    let _ = self.weights_in.push(*comp);
                    (ControlCmd::LoadWeights, false)
                }
                BridgeCmd::SnapshotWeights => (ControlCmd::SnapshotWeights, true),
                BridgeCmd::Wave(w) => {
                    // Room was checked above and this is the ring's only producer.
                    let _ = self.waves_in.push(*w);
                    (ControlCmd::Wave, false)
                }
                BridgeCmd::SnapshotSweep => (ControlCmd::SnapshotSweep, false),
                BridgeCmd::ApplyTuning { axis, tuning } => {
                    (ControlCmd::ApplyTuning { axis, tuning }, false)
                }
                BridgeCmd::RecordOnly => continue,
            };
            // Room was checked above and this is the ring's only producer.
            let _ = self.commands.push(ControlMsg { seq, cmd });
            self.weights_pending += usize::from(weights);
            self.pending.insert(
                seq,
                Pending {
                    reply: req.reply,
                    record: req.record,
                    weights,
                    wants_weights,
                    wants_sweep,
                },
            );
        }
    }

    /// Writes a `command` event into the recording.
    fn record(&self, t_s: f64, r: Recorded) {
        let line = Event::Command(CommandEvent {
            t_s,
            cmd: r.name.as_str().to_string(),
            params: r.params,
        });
        let _ = self.recorder.send(RecorderMsg::Event {
            t_s,
            json: line.to_line(),
        });
    }

    /// Takes the out-ring items the current snapshot counts, handles them in order,
    /// republishes the snapshot, then answers.
    fn drain_out(&mut self) {
        let snap = self.snapshot.read();
        while self.consumed < snap.out_items {
            let Some(item) = self.out.pop() else {
                // Cannot happen (the items are pushed before the snapshot is published);
                // never wait for them.
                break;
            };
            self.consumed += 1;
            self.handle(item);
        }
        if snap.ticks > 0 {
            self.last_t_s = snap.t_s;
            self.snapshots.send_replace(snap);
        }
        for (reply, answer) in self.answers.drain(..) {
            let _ = reply.send(answer);
        }
    }

    fn handle(&mut self, item: Outgoing) {
        match item {
            Outgoing::Reply { seq, result, t_s } => {
                let Some(mut p) = self.pending.remove(&seq) else {
                    return;
                };
                self.weights_pending -= usize::from(p.weights);
                if result.is_ok() {
                    if let Some(r) = p.record.take() {
                        self.record(t_s, r);
                    }
                }
                let answer = match result {
                    Err(e) => Err(e),
                    // The control thread put the copy in the ring before its reply.
                    Ok(()) if p.wants_weights => match self.weights_out.pop() {
                        Some(comp) => Ok(Accepted::Weights(Box::new(comp))),
                        None => Err(CommandError::BadRequest(
                            "the control loop returned no weights snapshot",
                        )),
                    },
                    Ok(()) if p.wants_sweep => match self.sweep_out.pop() {
                        Some(rec) => Ok(Accepted::Sweep(Box::new(rec))),
                        None => Err(CommandError::BadRequest(
                            "the control loop returned no sweep record",
                        )),
                    },
                    Ok(()) => Ok(Accepted::Done),
                };
                let answer = answer.map(|accepted| Applied { t_s, seq, accepted });
                self.answers.push((p.reply, answer));
            }
            Outgoing::Event {
                t_s,
                event,
                position_um,
            } => {
                if let StageEvent::Fault(kind) = &event {
                    // The control thread never logs; its faults are logged here.
                    eprintln!("pas-daemon: fault latched at t = {t_s:.4} s: {kind}");
                }
                let line: Arc<str> = crate::wire::stage_event(t_s, &event, position_um)
                    .to_line()
                    .into();
                let _ = self.recorder.send(RecorderMsg::Event {
                    t_s,
                    json: line.to_string(),
                });
                let _ = self.events.send(StageEventMsg {
                    t_s,
                    event,
                    position_um,
                    line,
                });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc;

    #[test]
    fn commands_round_trip_through_the_rings() {
        let (lp, mut ends) = crate::control::sim_loop(100_000, 1024, 5);
        let shared = ends.shared.clone();
        let (h, _) = lp
            .spawn(crate::rt::RtConfig {
                sched_fifo_priority: 0,
                mlockall: false,
                ..Default::default()
            })
            .unwrap();
        let (tx, rx) = mpsc::channel();
        let (ev_tx, mut ev_rx) = broadcast::channel(64);
        let (rec_tx, _rec_rx) = mpsc::channel();
        let stop = Arc::new(AtomicBool::new(false));
        let (snap_tx, _snap_rx) = watch::channel(ends.snapshot.read());
        let b = Bridge::new(
            ends.commands,
            ends.weights_in,
            ends.waves_in,
            ends.out,
            ends.weights_out,
            ends.sweep_out,
            rx,
            ev_tx,
            rec_tx,
            ends.snapshot,
            snap_tx,
            stop.clone(),
        )
        .spawn()
        .unwrap();
        let send = |cmd: BridgeCmd| {
            let (otx, orx) = oneshot::channel();
            tx.send(BridgeReq {
                cmd,
                record: None,
                reply: otx,
            })
            .unwrap();
            orx
        };
        let ask = |cmd: BridgeCmd| send(cmd).blocking_recv().unwrap().map(|a| a.accepted);
        assert!(matches!(
            ask(Command::Servo(true).into()),
            Ok(Accepted::Done)
        ));
        let e = ask(Command::Move {
            target_um: [Some(1e6), None],
        }
        .into())
        .unwrap_err();
        assert!(matches!(e, CommandError::OutOfRange(_)), "{e:?}");
        // Weights by value: several loads and snapshots queued at once (more than the weights
        // rings hold) are each answered, in order, with the weights loaded just before.
        let mut answers = Vec::new();
        for seed in 0..5u64 {
            let comp = pas_core::compensator::Compensator::new(&Default::default(), 100 + seed);
            answers.push((seed, send(BridgeCmd::LoadWeights(Box::new(comp.into())))));
            answers.push((seed, send(BridgeCmd::SnapshotWeights)));
        }
        for (k, (seed, rx)) in answers.into_iter().enumerate() {
            match rx.blocking_recv().unwrap().map(|a| a.accepted) {
                Ok(Accepted::Done) => assert_eq!(k % 2, 0),
                Ok(Accepted::Weights(c)) => {
                    assert_eq!(k % 2, 1);
                    let expected =
                        pas_core::compensator::Compensator::new(&Default::default(), 100 + seed);
                    assert_eq!(c.compensator.nets(), expected.nets(), "snapshot {seed}");
                }
                Ok(Accepted::Sweep(_)) => panic!("{k}: a sweep record nobody asked for"),
                Err(e) => panic!("{k}: {e}"),
            }
        }
        // A sweep record comes back through its own ring (empty: nothing was swept).
        match ask(BridgeCmd::SnapshotSweep) {
            Ok(Accepted::Sweep(r)) => assert!(r.is_empty()),
            other => panic!("expected a sweep record, got {other:?}"),
        }
        assert!(matches!(
            ask(Command::SetMode(pas_core::Mode::Pi).into()),
            Ok(Accepted::Done)
        ));
        // The mode change comes out as an event.
        let deadline = std::time::Instant::now() + Duration::from_secs(5);
        let mut saw_mode = false;
        while std::time::Instant::now() < deadline && !saw_mode {
            match ev_rx.try_recv() {
                Ok(m) => saw_mode = m.line.starts_with(r#"{"event":"mode_changed""#),
                Err(_) => std::thread::sleep(Duration::from_millis(2)),
            }
        }
        assert!(saw_mode);
        stop.store(true, Ordering::Relaxed);
        shared.stop.store(true, Ordering::Relaxed);
        b.join().unwrap();
        let lp = h.join().unwrap();
        let last = pas_core::compensator::Compensator::new(&Default::default(), 104);
        assert_eq!(lp.stage().compensator().nets(), last.nets());
    }
}
