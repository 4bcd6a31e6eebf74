//! The bridge thread between the asynchronous server and the control thread: it owns the
//! non-real-time ends of the control rings.
//!
//! - Commands from any number of client tasks arrive on a channel; the bridge numbers them
//!   and pushes them into the single-producer command ring (keeping a backlog if the ring is
//!   momentarily full), then answers each client when the control thread's reply comes back
//!   through the out ring.
//! - `SnapshotWeights` is answered with a copy of the compensator the tick hands out; that
//!   box, or the one a `LoadWeights` replaced, goes back to the stage as `SpareWeights` so
//!   the next snapshot does not allocate on the control thread. Refused commands (and a
//!   spare the stage does not need) are dropped here — heap never dies on the control
//!   thread.
//! - Stage events become protocol event lines ([`crate::wire::stage_event`]), broadcast to
//!   the client tasks and sent to the recorder.
//!
//! It wakes every [`IDLE_WAKE`] when idle (to forward events) and every [`BUSY_WAKE`] while a
//! reply is outstanding, so a command is answered within about a tick plus that interval.

use crate::control::{ControlMsg, Outgoing, COMMAND_RING};
use crate::recorder::RecorderMsg;
use crate::ring::{Consumer, Producer};
use pas_core::compensator::Compensator;
use pas_core::stage::{Command, CommandError, StageEvent};
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{broadcast, oneshot};

/// Wake-up interval with nothing outstanding.
pub const IDLE_WAKE: Duration = Duration::from_millis(1);
/// Wake-up interval while a reply is outstanding.
pub const BUSY_WAKE: Duration = Duration::from_micros(50);

/// What a command returns when the stage accepted it.
#[derive(Debug)]
pub enum Accepted {
    /// Done.
    Done,
    /// The compensator snapshot asked for by `SnapshotWeights`.
    Weights(Box<Compensator>),
}

/// A command and where to send its answer.
pub struct BridgeReq {
    /// The stage command.
    pub cmd: Command,
    /// The answer.
    pub reply: oneshot::Sender<Result<Accepted, CommandError>>,
}

/// A stage event as broadcast to client tasks.
#[derive(Debug, Clone)]
pub struct StageEventMsg {
    /// Loop time, s.
    pub t_s: f64,
    /// The stage event.
    pub event: StageEvent,
    /// Its protocol line (without the newline), serialized once for every client.
    pub line: Arc<str>,
}

struct Pending {
    reply: oneshot::Sender<Result<Accepted, CommandError>>,
    wants_weights: bool,
}

/// The bridge's state; run it with [`Bridge::spawn`].
pub struct Bridge {
    commands: Producer<ControlMsg>,
    out: Consumer<Outgoing>,
    rx: Receiver<BridgeReq>,
    events: broadcast::Sender<StageEventMsg>,
    recorder: Sender<RecorderMsg>,
    position: Box<dyn FnMut() -> [f64; 2] + Send>,
    stop: Arc<AtomicBool>,
    pending: HashMap<u64, Pending>,
    backlog: VecDeque<(u64, BridgeReq)>,
    next_seq: u64,
}

impl Bridge {
    /// A bridge over the rings. `position` reads the current position (for `move_settled`).
    pub fn new(
        commands: Producer<ControlMsg>,
        out: Consumer<Outgoing>,
        rx: Receiver<BridgeReq>,
        events: broadcast::Sender<StageEventMsg>,
        recorder: Sender<RecorderMsg>,
        position: Box<dyn FnMut() -> [f64; 2] + Send>,
        stop: Arc<AtomicBool>,
    ) -> Bridge {
        Bridge {
            commands,
            out,
            rx,
            events,
            recorder,
            position,
            stop,
            pending: HashMap::new(),
            backlog: VecDeque::new(),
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
        let seq = self.next_seq;
        self.next_seq += 1;
        self.backlog.push_back((seq, req));
    }

    /// Moves backlog into the command ring while fewer than its capacity are outstanding.
    fn feed(&mut self) {
        while self.pending.len() < COMMAND_RING / 2 {
            let Some((seq, req)) = self.backlog.pop_front() else {
                return;
            };
            let wants_weights = matches!(req.cmd, Command::SnapshotWeights);
            match self.commands.push(ControlMsg { seq, cmd: req.cmd }) {
                Ok(()) => {
                    self.pending.insert(
                        seq,
                        Pending {
                            reply: req.reply,
                            wants_weights,
                        },
                    );
                }
                Err(msg) => {
                    self.backlog.push_front((
                        seq,
                        BridgeReq {
                            cmd: msg.cmd,
                            reply: req.reply,
                        },
                    ));
                    return;
                }
            }
        }
    }

    fn drain_out(&mut self) {
        while let Some(item) = self.out.pop() {
            match item {
                Outgoing::Reply {
                    seq,
                    result,
                    refused,
                } => {
                    drop(refused);
                    let Some(p) = self.pending.remove(&seq) else {
                        continue;
                    };
                    match result {
                        Err(e) => {
                            let _ = p.reply.send(Err(e));
                        }
                        Ok(()) if p.wants_weights => {
                            // The compensator follows in the same tick's Weights item.
                            self.pending.insert(seq, p);
                        }
                        Ok(()) => {
                            let _ = p.reply.send(Ok(Accepted::Done));
                        }
                    }
                }
                Outgoing::Weights { seq, weights } => {
                    let waiting = seq.and_then(|s| {
                        if self.pending.get(&s).is_some_and(|p| p.wants_weights) {
                            self.pending.remove(&s)
                        } else {
                            None
                        }
                    });
                    if let Some(p) = waiting {
                        let copy = Box::new((*weights).clone());
                        let _ = p.reply.send(Ok(Accepted::Weights(copy)));
                    }
                    // Nobody waits for the answer: a refusal (a spare already held) only
                    // brings the box back here to be dropped.
                    let (reply, _) = oneshot::channel();
                    self.enqueue(BridgeReq {
                        cmd: Command::SpareWeights(weights),
                        reply,
                    });
                }
                Outgoing::Event { t_s, event } => {
                    let line: Arc<str> = crate::wire::stage_event(t_s, &event, (self.position)())
                        .to_line()
                        .into();
                    let _ = self.recorder.send(RecorderMsg::Event {
                        t_s,
                        json: line.to_string(),
                    });
                    let _ = self.events.send(StageEventMsg { t_s, event, line });
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{ControlLoop, LoopConfig};
    use pas_core::stage::{Stage, StageConfig};
    use pas_plant::sim::{SimConfig, SimPlant};
    use std::sync::mpsc;

    #[test]
    fn commands_round_trip_through_the_rings() {
        let plant = SimPlant::new(&SimConfig::default(), 1e-4, 5);
        let stage = Stage::new(&StageConfig::default(), 5);
        let (lp, ends) = ControlLoop::new(
            Box::new(plant),
            stage,
            LoopConfig {
                period_ns: 100_000,
                missed_deadline_fault: 1_000_000,
                sample_ring: 1024,
            },
        );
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
        let b = Bridge::new(
            ends.commands,
            ends.out,
            rx,
            ev_tx,
            rec_tx,
            Box::new(|| [0.0, 0.0]),
            stop.clone(),
        )
        .spawn()
        .unwrap();
        let ask = |cmd| {
            let (otx, orx) = oneshot::channel();
            tx.send(BridgeReq { cmd, reply: otx }).unwrap();
            orx.blocking_recv().unwrap()
        };
        assert!(matches!(ask(Command::Servo(true)), Ok(Accepted::Done)));
        let e = ask(Command::Move {
            target_um: [Some(1e6), None],
        })
        .unwrap_err();
        assert!(matches!(e, CommandError::OutOfRange(_)), "{e:?}");
        // Repeated snapshots: each box goes back to the stage as its spare.
        for _ in 0..3 {
            assert!(matches!(
                ask(Command::SnapshotWeights),
                Ok(Accepted::Weights(_))
            ));
        }
        assert!(matches!(
            ask(Command::SetMode(pas_core::Mode::Pi)),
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
        assert!(
            lp.stage().holds_spare_weights(),
            "the snapshot box came back"
        );
    }
}
