//! The control thread: a dedicated OS thread that runs the stage at a fixed rate on absolute
//! deadlines, and the lock-free plumbing between it and the rest of the daemon.
//!
//! One tick, in order:
//! 1. read the plant (encoder → µm; a read error becomes `None`, an encoder fault);
//! 2. apply the commands waiting in the command ring (each answered in the out ring; a
//!    weights load takes its compensator from the weights-in ring, a snapshot puts a copy
//!    into the weights-out ring, a wave takes its waveforms from the wave ring);
//! 3. `Stage::tick` (setpoints, controllers, limiter, fault detection);
//! 4. write the duties to the plant (the simulator advances one period here);
//! 5. push the tick's events to the out ring, every one the stage queued in it
//!    ([`Stage::pop_event`] after the first), in the order they happened;
//! 6. publish the state snapshot (triple buffer), which counts the out-ring items pushed so
//!    far ([`Snapshot::out_items`]);
//! 7. push the sample to the recorder ring when recording, and to the stream ring when a
//!    client streams ([`crate::stream`]); a full ring counts a drop, it never waits.
//!
//! Replies, events and snapshots so leave in tick order: every out-ring item counted by a
//! snapshot is in the ring before the snapshot is visible, and the bridge republishes them
//! in that order (see [`crate::bridge`]). No event of a tick waits for a later one, so the
//! snapshot that shows an activity over comes after the event that ended it (a scan's last
//! `scan_line` and its `scan_done`, a stopped wave's `wave_done`), however many events the
//! tick made. A reply carries the loop time of the tick that
//! applied its command; an event carries its tick's loop time and measured position.
//!
//! The loop's time is its tick count × the period (`dt_s` is constant), so a late tick delays
//! the control but never distorts it. Wall-clock lateness of each tick start against its
//! absolute deadline goes into the [`LoopStats`] histogram. After a tick that ends past the
//! next deadline, the missed deadlines are skipped and counted — never made up by a burst of
//! catch-up ticks; too many in a row latch a `missed_deadlines` fault.
//!
//! Nothing in [`ControlLoop::tick_once`] allocates, locks, logs or does I/O other than the
//! plant's: `tests/no_alloc.rs` runs it under a counting allocator. Nothing that crosses the
//! rings owns heap: the compensator is fixed-size data and travels by value in its own
//! small rings ([`WEIGHTS_RING`] slots each way, so the command and out rings keep small
//! slots); a wave (its tables inline, [`pas_core::wave::MAX_TABLE_POINTS`] points per axis,
//! some 16 KiB) travels the same way in the wave ring ([`WAVE_RING`] slots), is copied into
//! the stage's activity and dropped; what the control thread drops frees nothing.

use crate::histogram::{LoopStats, STALL_REPORT_NS};
use crate::ring::{self, Consumer, Producer};
use crate::rt::{self, RtConfig};
use crate::stream::{StreamSample, STREAM_RING};
use crate::triple::{self, triple_buffer};
use pas_core::hysteresis::SweepRecord;
use pas_core::stage::Weights;
use pas_core::stage::{Command, CommandError, FaultKind, Sample, Stage, StageEvent, StageStatus};
use pas_core::wave::Wave;
use pas_plant::Plant;
use pas_protocol::RtStatus;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;

/// Capacity of the command ring. The bridge keeps fewer commands than this outstanding.
pub const COMMAND_RING: usize = 256;

/// Capacity of the out ring (replies and events): ≥ the command ring's replies and their
/// events (a command queues at most a few: a parameter set or a mode change one, a stop the
/// activity's end) plus, for every tick of the bridge's longest wake-up interval, the most
/// events a tick hands out ([`pas_core::stage::MAX_TICK_EVENTS`]).
pub const OUT_RING: usize = 8192;

/// Capacity of each weights ring (in and out). A compensator is a few KiB, so these rings
/// are kept apart from the command and out rings; the sender keeps at most this many weights
/// commands outstanding.
pub const WEIGHTS_RING: usize = 2;

/// Capacity of the wave ring: waves (plain data of some 16 KiB, their tables inline) on their
/// way to the control thread, each taken by one [`ControlCmd::Wave`]. The bridge pushes one
/// only while the ring has room, so it never overflows.
pub const WAVE_RING: usize = 2;

/// What the control thread is asked to do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ControlCmd {
    /// A stage command.
    Stage(Command),
    /// Use the next compensator of the weights-in ring (pushed there before this command).
    LoadWeights,
    /// Put a copy of the compensator in use into the weights-out ring.
    SnapshotWeights,
    /// Start the next wave of the wave ring (pushed there before this command):
    /// [`Stage::start_wave`].
    Wave,
    /// Put a copy of the last hysteresis sweep's record into the sweep-out ring.
    SnapshotSweep,
    /// Replace an axis's tuning (an applied identification): [`Stage::apply_tuning`].
    ApplyTuning {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// The tuning.
        tuning: pas_core::stage::AxisTuning,
    },
}

impl From<Command> for ControlCmd {
    fn from(cmd: Command) -> Self {
        ControlCmd::Stage(cmd)
    }
}

/// A command for the control thread, tagged so its reply can be matched.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlMsg {
    /// Sequence number chosen by the sender.
    pub seq: u64,
    /// The command.
    pub cmd: ControlCmd,
}

/// What leaves the control thread besides samples, weights snapshots and the state snapshot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Outgoing {
    /// The stage's answer to command `seq`. For an accepted `SnapshotWeights` the copy is
    /// already in the weights-out ring.
    Reply {
        /// The command's sequence number.
        seq: u64,
        /// The stage's verdict.
        result: Result<(), CommandError>,
        /// Loop time of the tick that applied (or refused) the command, s.
        t_s: f64,
    },
    /// Something that happened in a tick.
    Event {
        /// Loop time of the tick, s.
        t_s: f64,
        /// The event.
        event: StageEvent,
        /// Measured position in that tick, µm.
        position_um: [f64; 2],
    },
}

/// The state snapshot published every tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Snapshot {
    /// The stage's status.
    pub status: StageStatus,
    /// Loop time, s.
    pub t_s: f64,
    /// Ticks run.
    pub ticks: u64,
    /// Whether the last plant read failed.
    pub read_failed: bool,
    /// Out-ring items pushed up to and including this tick: all of them are in the ring
    /// before this snapshot is published.
    pub out_items: u64,
    /// Every runtime parameter's value in this tick ([`pas_core::stage::Param::ALL`]'s
    /// order).
    pub params: pas_core::stage::ParamValues,
}

/// Counters and flags shared between the control thread and the rest of the daemon.
pub struct LoopShared {
    /// Lateness histogram, ticks, missed deadlines.
    pub stats: LoopStats,
    /// Whether samples go to the recorder ring (set by the recorder).
    pub recording: AtomicBool,
    /// Push one sample in this many ticks (≥ 1).
    pub decimation: AtomicU32,
    /// Samples the recorder ring could not take.
    pub dropped_samples: AtomicU64,
    /// Whether samples go to the stream ring (set by the streamer while a client streams).
    pub streaming: AtomicBool,
    /// Samples the stream ring could not take.
    pub stream_dropped: AtomicU64,
    /// Out-ring items the bridge could not take (should stay 0).
    pub dropped_out: AtomicU64,
    /// Asks the real-time loop to stop.
    pub stop: AtomicBool,
}

impl Default for LoopShared {
    fn default() -> Self {
        LoopShared {
            stats: LoopStats::new(),
            recording: AtomicBool::new(false),
            decimation: AtomicU32::new(1),
            dropped_samples: AtomicU64::new(0),
            streaming: AtomicBool::new(false),
            stream_dropped: AtomicU64::new(0),
            dropped_out: AtomicU64::new(0),
            stop: AtomicBool::new(false),
        }
    }
}

/// The other ends of the control loop's rings, for the non-real-time side.
pub struct ControlEnds {
    /// Commands in.
    pub commands: Producer<ControlMsg>,
    /// Weights (compensator and learned correction) in, each taken by one `LoadWeights`
    /// command (push it first).
    pub weights_in: Producer<Weights>,
    /// Waves in, each taken by one [`ControlCmd::Wave`] (push it first).
    pub waves_in: Producer<Wave>,
    /// Replies and events out.
    pub out: Consumer<Outgoing>,
    /// Weights snapshots out, one per accepted `SnapshotWeights`.
    pub weights_out: Consumer<Weights>,
    /// Hysteresis sweep records out, one per accepted `SnapshotSweep` (the bridge counts
    /// them with the weights commands, so at most [`WEIGHTS_RING`] are outstanding).
    pub sweep_out: Consumer<SweepRecord>,
    /// Samples out (for the recorder).
    pub samples: Consumer<Sample>,
    /// Samples out with their tick (for the live stream).
    pub stream: Consumer<StreamSample>,
    /// The state snapshot.
    pub snapshot: triple::Reader<Snapshot>,
    /// Shared counters and flags.
    pub shared: Arc<LoopShared>,
}

/// Longest the shutdown ramp to the safe duty may take, s. At the default ramp rate
/// (0.5 duty/s) a swing from either end of the duty range takes 1 s.
pub const SHUTDOWN_RAMP_MAX_S: f64 = 2.0;

/// Loop parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopConfig {
    /// Period, ns.
    pub period_ns: u64,
    /// A stall (from the first deadline a run of late ticks missed to the tick that ran)
    /// this long latches `missed_deadlines`; `None` never faults (the simulated plant, which
    /// advances with the ticks, so a host stall only delays it).
    pub stall_fault_ns: Option<u64>,
    /// Capacity of the sample ring.
    pub sample_ring: usize,
}

/// The control loop: the plant, the stage and the thread's ends of the rings.
pub struct ControlLoop {
    plant: Box<dyn Plant>,
    stage: Stage,
    period_ns: u64,
    dt_s: f64,
    commands: Consumer<ControlMsg>,
    weights_in: Consumer<Weights>,
    waves_in: Consumer<Wave>,
    out: Producer<Outgoing>,
    weights_out: Producer<Weights>,
    sweep_out: Producer<SweepRecord>,
    samples: Producer<Sample>,
    stream: Producer<StreamSample>,
    snapshot: triple::Writer<Snapshot>,
    shared: Arc<LoopShared>,
    stall_fault_ns: Option<u64>,
    /// The first deadline the current stall missed.
    stall_from_ns: Option<u64>,
    deadline_fault_sent: bool,
    decimation_count: u32,
    ticks: u64,
    /// Loop time of the last tick, s (the stage's: the sum of `dt_s`).
    t_s: f64,
    /// Out-ring items pushed so far.
    out_items: u64,
}

impl ControlLoop {
    /// A loop around `plant` and `stage`, with its rings allocated now.
    pub fn new(plant: Box<dyn Plant>, stage: Stage, cfg: LoopConfig) -> (ControlLoop, ControlEnds) {
        let (cmd_tx, cmd_rx) = ring::channel(COMMAND_RING);
        let (out_tx, out_rx) = ring::channel(OUT_RING);
        let (win_tx, win_rx) = ring::channel(WEIGHTS_RING);
        let (wout_tx, wout_rx) = ring::channel(WEIGHTS_RING);
        let (wave_tx, wave_rx) = ring::channel(WAVE_RING);
        let (sweep_tx, sweep_rx) = ring::channel(WEIGHTS_RING);
        let (sample_tx, sample_rx) = ring::channel(cfg.sample_ring);
        let (stream_tx, stream_rx) = ring::channel(STREAM_RING);
        let (snap_w, snap_r) = triple_buffer(Snapshot {
            status: stage.status(),
            t_s: 0.0,
            ticks: 0,
            read_failed: false,
            out_items: 0,
            params: stage.params(),
        });
        let shared = Arc::new(LoopShared::default());
        let lp = ControlLoop {
            plant,
            stage,
            period_ns: cfg.period_ns,
            dt_s: cfg.period_ns as f64 * 1e-9,
            commands: cmd_rx,
            weights_in: win_rx,
            waves_in: wave_rx,
            out: out_tx,
            weights_out: wout_tx,
            sweep_out: sweep_tx,
            samples: sample_tx,
            stream: stream_tx,
            snapshot: snap_w,
            shared: shared.clone(),
            stall_fault_ns: cfg.stall_fault_ns,
            stall_from_ns: None,
            deadline_fault_sent: false,
            decimation_count: 0,
            ticks: 0,
            t_s: 0.0,
            out_items: 0,
        };
        let ends = ControlEnds {
            commands: cmd_tx,
            weights_in: win_tx,
            waves_in: wave_tx,
            out: out_rx,
            weights_out: wout_rx,
            sweep_out: sweep_rx,
            samples: sample_rx,
            stream: stream_rx,
            snapshot: snap_r,
            shared,
        };
        (lp, ends)
    }

    /// The stage (for tests and experiments between ticks).
    pub fn stage(&self) -> &Stage {
        &self.stage
    }

    fn send_out(&mut self, item: Outgoing) {
        match self.out.push(item) {
            Ok(()) => self.out_items += 1,
            Err(_) => {
                self.shared.dropped_out.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Carries out one command (allocation-free: a compensator moves by value).
    fn execute(&mut self, cmd: ControlCmd) -> Result<(), CommandError> {
        match cmd {
            ControlCmd::Stage(cmd) => self.stage.apply(cmd),
            ControlCmd::LoadWeights => match self.weights_in.pop() {
                Some(w) => self.stage.load_all_weights(w),
                None => Err(CommandError::BadRequest(
                    "load_weights without a compensator in the weights ring",
                )),
            },
            // By value out of the ring, checked and copied into the activity: no heap.
            ControlCmd::Wave => match self.waves_in.pop() {
                Some(w) => self.stage.start_wave(&w),
                None => Err(CommandError::BadRequest(
                    "wave without a wave in the wave ring",
                )),
            },
            ControlCmd::SnapshotWeights => {
                self.weights_out.push(self.stage.weights()).map_err(|_| {
                    CommandError::Busy("the weights ring is full; collect the snapshots first")
                })
            }
            ControlCmd::SnapshotSweep => {
                // A copy of fixed-size arrays: no heap.
                self.sweep_out
                    .push(self.stage.sweep().clone())
                    .map_err(|_| {
                        CommandError::Busy("the sweep ring is full; collect the records first")
                    })
            }
            ControlCmd::ApplyTuning { axis, tuning } => self.stage.apply_tuning(axis, tuning),
        }
    }

    /// One tick of the loop body (no waiting). Allocation-free.
    pub fn tick_once(&mut self) {
        let measured = self.plant.read_positions().ok();
        // The stage's clock of this tick (it adds `dt_s` first thing in `tick`).
        let tick_t_s = self.t_s + self.dt_s;
        while let Some(msg) = self.commands.pop() {
            let result = self.execute(msg.cmd);
            self.send_out(Outgoing::Reply {
                seq: msg.seq,
                result,
                t_s: tick_t_s,
            });
            // The command's own events (a parameter set, a mode change, an activity's end)
            // leave after its reply: the stage's queue holds a tick's worth only, and any
            // number of commands may arrive in one tick.
            while let Some(e) = self.stage.pop_event() {
                let position_um = self.stage.status().position_um;
                self.send_out(Outgoing::Event {
                    t_s: tick_t_s,
                    event: e,
                    position_um,
                });
            }
        }
        let tick = self.stage.tick(measured, self.dt_s);
        if self.plant.write_duties(tick.duty).is_err() {
            // Latched now; the next tick ramps the output to the safe duty.
            let _ = self.stage.apply(Command::Fault(FaultKind::PlantWrite));
        }
        self.ticks += 1;
        self.t_s = tick.sample.t_s;
        self.shared.stats.count_tick();
        let status = self.stage.status();
        // Every event of the tick leaves before its snapshot.
        let mut event = tick.event;
        while let Some(e) = event {
            self.send_out(Outgoing::Event {
                t_s: tick.sample.t_s,
                event: e,
                position_um: status.position_um,
            });
            event = self.stage.pop_event();
        }
        self.snapshot.publish(Snapshot {
            status,
            t_s: tick.sample.t_s,
            ticks: self.ticks,
            read_failed: measured.is_none(),
            out_items: self.out_items,
            params: self.stage.params(),
        });
        if self.shared.recording.load(Ordering::Relaxed) {
            self.decimation_count += 1;
            if self.decimation_count >= self.shared.decimation.load(Ordering::Relaxed).max(1) {
                self.decimation_count = 0;
                if self.samples.push(tick.sample).is_err() {
                    self.shared.dropped_samples.fetch_add(1, Ordering::Relaxed);
                }
            }
        } else {
            self.decimation_count = 0;
        }
        if self.shared.streaming.load(Ordering::Relaxed) {
            let s = StreamSample {
                tick: self.ticks,
                sample: tick.sample,
            };
            if self.stream.push(s).is_err() {
                self.shared.stream_dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Runs `n` ticks back to back, without a clock (tests, benchmarks, experiments: the
    /// simulator advances one period per tick whatever the wall clock says).
    pub fn run_ticks(&mut self, n: u64) {
        for _ in 0..n {
            self.tick_once();
        }
    }

    /// Accounts for the deadlines between `deadline_ns` and `now_ns` that were missed, and
    /// returns the next deadline to wait for. A run of late ticks is one stall, measured in
    /// time from the first deadline it missed; it latches a fault when it reaches
    /// `stall_fault_ns` (if set).
    fn skip_missed(&mut self, mut deadline_ns: u64, now_ns: u64) -> u64 {
        if now_ns > deadline_ns {
            let from = *self.stall_from_ns.get_or_insert(deadline_ns);
            let stall_ns = now_ns - from;
            let skipped = (now_ns - deadline_ns) / self.period_ns + 1;
            deadline_ns += skipped * self.period_ns;
            self.shared.stats.count_missed(skipped);
            self.shared.stats.record_stall(stall_ns);
            if self.stall_fault_ns.is_some_and(|limit| stall_ns >= limit)
                && !self.deadline_fault_sent
            {
                self.deadline_fault_sent = true;
                let _ = self.stage.apply(Command::Fault(FaultKind::MissedDeadlines));
            }
        } else {
            if let Some(from) = self.stall_from_ns.take() {
                if now_ns.saturating_sub(from) >= STALL_REPORT_NS {
                    self.shared.stats.count_stall();
                }
            }
            self.deadline_fault_sent = false;
        }
        deadline_ns
    }

    /// Runs on absolute deadlines until `shared.stop` is set, then ramps the output to the
    /// stage's safe duty (at most [`SHUTDOWN_RAMP_MAX_S`], still on deadlines) and puts the
    /// plant into its safe state. Call on the dedicated thread after [`rt::apply_to_current_thread`].
    pub fn run_realtime(&mut self, spin_us: u32) {
        let spin_ns = u64::from(spin_us) * 1000;
        let mut deadline = rt::now_ns() + self.period_ns;
        while !self.shared.stop.load(Ordering::Relaxed) {
            deadline = self.tick_on_deadline(deadline, spin_ns);
        }
        // Ramp the output to the safe duty on deadlines (no step at shutdown), bounded in
        // time, then let the backend write its own safe state.
        self.stage.enter_safe_state();
        let max_ticks = (SHUTDOWN_RAMP_MAX_S / self.dt_s).ceil() as u64;
        let mut n = 0;
        while !self.stage.at_safe_duty() && n < max_ticks {
            deadline = self.tick_on_deadline(deadline, spin_ns);
            n += 1;
        }
        let _ = self.plant.safe_state();
    }

    /// Waits for `deadline_ns`, measures the lateness, runs one tick; returns the next
    /// deadline (missed ones skipped).
    fn tick_on_deadline(&mut self, deadline_ns: u64, spin_ns: u64) -> u64 {
        rt::wait_until_ns(deadline_ns, spin_ns);
        let start = rt::now_ns();
        self.shared
            .stats
            .record_lateness(start.saturating_sub(deadline_ns));
        self.tick_once();
        self.skip_missed(deadline_ns + self.period_ns, rt::now_ns())
    }

    /// Runs `n` shutdown ticks without a clock: the ramp [`ControlLoop::run_realtime`] makes
    /// on its way out. Returns the number of ticks the ramp took (at most `max_ticks`).
    pub fn ramp_to_safe_ticks(&mut self, max_ticks: u64) -> u64 {
        self.stage.enter_safe_state();
        let mut n = 0;
        while !self.stage.at_safe_duty() && n < max_ticks {
            self.tick_once();
            n += 1;
        }
        n
    }

    /// Starts the control thread: applies the real-time settings, then runs until stopped.
    /// Returns the join handle (yielding the loop back) and what the settings obtained.
    pub fn spawn(
        mut self,
        rt_cfg: RtConfig,
    ) -> std::io::Result<(std::thread::JoinHandle<ControlLoop>, RtStatus)> {
        let (tx, rx) = std::sync::mpsc::channel();
        let handle = std::thread::Builder::new()
            .name("pas-control".into())
            .spawn(move || {
                let mut st = rt::apply_to_current_thread(&rt_cfg);
                // Held while the loop runs; closing the file withdraws the request.
                let dma = rt_cfg
                    .cpu_dma_latency_us
                    .and_then(|us| rt::hold_cpu_dma_latency(us, &mut st));
                let _ = tx.send(st);
                self.run_realtime(rt_cfg.spin_us);
                drop(dma);
                self
            })?;
        let st = rx.recv().unwrap_or_default();
        Ok((handle, st))
    }
}

/// A control loop on the simulated stage (default configs) for the crate's unit tests: period
/// `period_ns`, sample ring of `sample_ring`, plant and stage seeded with `seed`.
#[cfg(test)]
pub(crate) fn sim_loop(
    period_ns: u64,
    sample_ring: usize,
    seed: u64,
) -> (ControlLoop, ControlEnds) {
    use pas_plant::sim::{SimConfig, SimPlant};
    let plant = SimPlant::new(&SimConfig::default(), period_ns as f64 * 1e-9, seed);
    let stage = Stage::new(
        &pas_core::stage::StageConfig::default(),
        plant.facts(),
        seed,
    );
    ControlLoop::new(
        Box::new(plant),
        stage,
        LoopConfig {
            period_ns,
            stall_fault_ns: None,
            sample_ring,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use pas_core::stage::StageConfig;

    fn make(period_ns: u64) -> (ControlLoop, ControlEnds) {
        sim_loop(period_ns, 1024, 7)
    }

    #[test]
    fn commands_are_answered_and_time_is_ticks_times_period() {
        let (mut lp, mut ends) = make(100_000);
        lp.run_ticks(10);
        ends.commands
            .push(ControlMsg {
                seq: 1,
                cmd: Command::Servo(true).into(),
            })
            .unwrap();
        ends.commands
            .push(ControlMsg {
                seq: 2,
                cmd: Command::Move {
                    target_um: [Some(99.0), None],
                }
                .into(),
            })
            .unwrap();
        lp.run_ticks(1);
        match ends.out.pop() {
            Some(Outgoing::Reply { seq: 1, result, .. }) => assert!(result.is_ok()),
            other => panic!("{other:?}"),
        }
        match ends.out.pop() {
            Some(Outgoing::Reply { seq: 2, result, .. }) => {
                assert!(matches!(result, Err(CommandError::OutOfRange(_))))
            }
            other => panic!("{other:?}"),
        }
        let snap = ends.snapshot.read();
        assert_eq!(snap.ticks, 11);
        assert!((snap.t_s - 11.0 * 1e-4).abs() < 1e-12);
        assert!(snap.status.servo);
    }

    #[test]
    fn the_out_ring_holds_every_event_of_the_ticks_between_two_bridge_wakes() {
        // The fastest loop the config allows, the bridge's longest sleep; ten times over.
        let ticks = (crate::config::RATE_HZ_RANGE.1 * crate::bridge::IDLE_WAKE.as_secs_f64()).ceil()
            as usize;
        assert!(OUT_RING >= COMMAND_RING + 10 * ticks * pas_core::stage::MAX_TICK_EVENTS);
    }

    /// Out-ring items up to the snapshot's count (`taken` so far before): (events in order,
    /// replies).
    fn drain(ends: &mut ControlEnds, taken: &mut u64) -> (Vec<StageEvent>, usize) {
        let n = ends.snapshot.read().out_items;
        let (mut events, mut replies) = (Vec::new(), 0);
        while *taken < n {
            match ends.out.pop() {
                Some(Outgoing::Event { event, .. }) => events.push(event),
                Some(Outgoing::Reply { result, .. }) => {
                    result.unwrap();
                    replies += 1;
                }
                None => panic!("the snapshot counts {n} items, the ring held {taken}"),
            }
            *taken += 1;
        }
        (events, replies)
    }

    #[test]
    fn every_event_of_a_tick_leaves_before_its_snapshot() {
        use pas_core::raster::{Raster, DEFAULT_TURNAROUND_FRACTION};
        use pas_core::stage::{ActivityKind, Param, ParamValue};
        let (mut lp, mut ends) = make(100_000);
        lp.run_ticks(15_000); // start-up ramp done
        let mut seq = 0;
        let mut send = |ends: &mut ControlEnds, cmd: Command| {
            seq += 1;
            ends.commands
                .push(ControlMsg {
                    seq,
                    cmd: cmd.into(),
                })
                .unwrap();
        };
        send(&mut ends, Command::Servo(true));
        send(
            &mut ends,
            Command::Scan(Raster {
                x_um: [6.0, 12.0],
                y_um: [8.0, 10.0],
                lines: 3,
                line_rate_hz: 5.0,
                serpentine: true,
                turnaround_fraction: DEFAULT_TURNAROUND_FRACTION,
            }),
        );
        lp.run_ticks(1);
        let mut taken = 0;
        drain(&mut ends, &mut taken);
        assert_eq!(ends.snapshot.read().status.activity, ActivityKind::Scanning);
        // Into the first line, then three events in one tick: two parameter sets the scan
        // allows, then the stop that ends it with its scan_done.
        let mut ticks = 0;
        while !drain(&mut ends, &mut taken)
            .0
            .contains(&StageEvent::ScanLineStart { line: 0 })
        {
            lp.run_ticks(1);
            ticks += 1;
            assert!(ticks < 200_000, "no line started");
        }
        for rate in [0.01, 0.02] {
            send(
                &mut ends,
                Command::SetParam {
                    param: Param::NnLearningRate,
                    value: ParamValue::Number(rate),
                },
            );
        }
        send(&mut ends, Command::Stop);
        lp.run_ticks(1);
        let snap = ends.snapshot.read();
        assert_eq!(snap.status.activity, ActivityKind::Idle);
        let (events, replies) = drain(&mut ends, &mut taken);
        assert_eq!(replies, 3);
        assert_eq!(events.len(), 3, "{events:?}");
        assert!(matches!(events[0], StageEvent::ParamChanged { .. }));
        assert!(matches!(events[1], StageEvent::ParamChanged { .. }));
        assert!(
            matches!(
                events[2],
                StageEvent::ScanDone {
                    lines: 0,
                    stopped: true,
                    ..
                }
            ),
            "the scan's end leaves with the snapshot that shows it idle: {events:?}"
        );
        lp.run_ticks(1);
        assert!(
            drain(&mut ends, &mut taken).0.is_empty(),
            "nothing left for a later tick"
        );
    }

    #[test]
    fn more_commands_in_a_tick_than_the_stage_queues_events_lose_none() {
        use pas_core::stage::{Param, ParamValue};
        let (mut lp, mut ends) = make(100_000);
        lp.run_ticks(15_000); // start-up ramp done
        let mut taken = 0;
        drain(&mut ends, &mut taken);
        // Three times the stage's own queue of parameter sets, all in one tick.
        let n = 3 * pas_core::stage::MAX_TICK_EVENTS;
        for k in 0..n {
            ends.commands
                .push(ControlMsg {
                    seq: k as u64 + 1,
                    cmd: Command::SetParam {
                        param: Param::NnLearningRate,
                        value: ParamValue::Number(0.001 * (k + 1) as f64),
                    }
                    .into(),
                })
                .unwrap();
        }
        lp.run_ticks(1);
        let (events, replies) = drain(&mut ends, &mut taken);
        assert_eq!(replies, n);
        let changed: Vec<_> = events
            .iter()
            .filter(|e| matches!(e, StageEvent::ParamChanged { .. }))
            .collect();
        assert_eq!(changed.len(), n, "every set's event leaves: {events:?}");
    }

    #[test]
    fn samples_flow_only_while_recording_and_drops_are_counted() {
        let (mut lp, mut ends) = make(100_000);
        lp.run_ticks(5);
        assert!(ends.samples.pop().is_none());
        ends.shared.recording.store(true, Ordering::Relaxed);
        ends.shared.decimation.store(2, Ordering::Relaxed);
        lp.run_ticks(10);
        assert_eq!(ends.samples.len(), 5);
        ends.shared.decimation.store(1, Ordering::Relaxed);
        lp.run_ticks(2000);
        assert_eq!(ends.samples.len(), 1024);
        assert_eq!(
            ends.shared.dropped_samples.load(Ordering::Relaxed),
            2000 - (1024 - 5)
        );
    }

    #[test]
    fn missed_deadlines_are_skipped_counted_and_a_long_stall_latches_a_fault() {
        let (mut lp, ends) = make(100_000);
        lp.stall_fault_ns = Some(500_000);
        lp.run_ticks(3);
        // On time: no skip.
        assert_eq!(lp.skip_missed(1_000_000, 999_000), 1_000_000);
        assert_eq!(ends.shared.stats.missed_deadlines(), 0);
        // 2.5 periods past the deadline: three deadlines skipped, the next one is in the future.
        let next = lp.skip_missed(1_000_000, 1_250_000);
        assert_eq!(next, 1_300_000);
        assert_eq!(ends.shared.stats.missed_deadlines(), 3);
        assert!(lp.stage().status().fault.is_none());
        // Still late: one stall of 350 µs, then 550 µs since its first missed deadline.
        lp.skip_missed(1_300_000, 1_350_000);
        assert!(lp.stage().status().fault.is_none());
        lp.skip_missed(1_400_000, 1_550_000);
        assert_eq!(lp.stage().status().fault, Some(FaultKind::MissedDeadlines));
        assert_eq!(ends.shared.stats.longest_stall_ns(), 550_000);
    }

    #[test]
    fn without_a_stall_limit_a_long_stall_is_counted_not_faulted() {
        let (mut lp, ends) = make(100_000);
        lp.run_ticks(3);
        // A 50 ms host stall, then on time again.
        lp.skip_missed(1_000_000, 51_000_000);
        lp.skip_missed(51_100_000, 51_050_000);
        assert!(lp.stage().status().fault.is_none());
        assert_eq!(ends.shared.stats.longest_stall_ns(), 50_000_000);
        assert_eq!(ends.shared.stats.stalls(), 1);
        // A short one (under a millisecond) is not a reported stall.
        lp.skip_missed(51_200_000, 51_350_000);
        lp.skip_missed(51_400_000, 51_390_000);
        assert_eq!(ends.shared.stats.stalls(), 1);
    }

    #[test]
    fn shutdown_ramps_to_the_safe_duty_without_a_step() {
        let (mut lp, mut ends) = make(100_000);
        lp.run_ticks(15_000); // start-up ramp done
        ends.commands
            .push(ControlMsg {
                seq: 1,
                cmd: Command::Drive { duty: [0.9, 0.1] }.into(),
            })
            .unwrap();
        lp.run_ticks(30_000);
        let before = lp.stage().status().duty;
        assert!((before[0] - 0.9).abs() < 1e-6 && (before[1] - 0.1).abs() < 1e-6);
        let mut last = before;
        let rate = StageConfig::default().safe_ramp_duty_per_s;
        let mut ticks = 0;
        while !lp.stage().at_safe_duty() && ticks < 30_000 {
            lp.ramp_to_safe_ticks(1);
            let d = lp.stage().status().duty;
            for a in 0..2 {
                assert!(
                    (d[a] - last[a]).abs() <= rate * 1e-4 + 1e-12,
                    "step {d:?} {last:?}"
                );
            }
            last = d;
            ticks += 1;
        }
        assert!(
            lp.stage().at_safe_duty(),
            "not at the safe duty after {ticks} ticks"
        );
        // 0.4 duty at 0.5 duty/s: 0.8 s = 8000 ticks.
        assert!((7_900..=8_100).contains(&ticks), "{ticks} ticks");
        assert_eq!(lp.stage().status().fault, None);
    }

    #[test]
    fn realtime_thread_runs_and_stops() {
        let (lp, ends) = make(1_000_000);
        let cfg = RtConfig {
            sched_fifo_priority: 0,
            mlockall: false,
            ..RtConfig::default()
        };
        let (h, st) = lp.spawn(cfg).unwrap();
        assert_eq!(st.timer_slack_ns, Some(1));
        // Runs: ticks are counted (a bounded wait for 10 of them, not a sleep).
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
        while ends.shared.stats.ticks() < 10 {
            assert!(
                std::time::Instant::now() < deadline,
                "only {} ticks in 20 s at 1 kHz",
                ends.shared.stats.ticks()
            );
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        ends.shared.stop.store(true, Ordering::Relaxed);
        let lp = h.join().unwrap();
        let ticks = ends.shared.stats.ticks();
        assert!(ticks >= 10, "{ticks} ticks");
        assert_eq!(lp.ticks, ticks);
        assert_eq!(ends.shared.stats.samples(), ticks);
        // On its way out the loop ramped the output to the safe duty (no step at shutdown).
        assert!(lp.stage().at_safe_duty(), "{:?}", lp.stage().status().duty);
    }
}
