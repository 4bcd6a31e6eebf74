//! The live sample stream: `stream_start` / `stream_stop` and the `samples` events, fed
//! from the control thread without ever slowing it.
//!
//! - While any connection streams, the control thread pushes every tick's sample (with its
//!   tick number) into a ring of its own ([`STREAM_RING`]), beside the recorder's; a full
//!   ring drops the sample (counted in `LoopShared::stream_dropped`), it never waits. Pushing
//!   a `Copy` value into the preallocated ring neither allocates nor locks.
//! - The streamer thread ([`Streamer`]) drains that ring, keeps each stream's ticks (those
//!   divisible by its `decimation`), batches consecutive kept samples (at most
//!   [`BATCH_SPAN_S`] of loop time or a line's worth of samples) and hands each batch, as one
//!   `samples` event line, to its connection's stream queue with `try_send`.
//! - Each connection's stream queue is bounded ([`STREAM_QUEUE`] lines) and read by the
//!   connection's writer beside its other output: a client that reads too slowly fills its
//!   socket and then that queue, and the batches that find it full are dropped and counted —
//!   nothing else waits for it, not the streamer, not other clients, not the loop.
//! - Every kept tick is either delivered or counted in the stream's `dropped` (a gap in the
//!   ticks the ring delivered counts the ticks missing from it), so `delivered + dropped`
//!   is exactly the number of kept ticks from the first one delivered to the last one seen.

use crate::control::LoopShared;
use crate::ring::Consumer;
use crate::wire::ToWire;
use pas_core::stage::Sample;
use pas_protocol::event::Event;
use pas_protocol::recordings::{
    SampleBatch, StreamField, StreamStartParams, StreamStarted, StreamStopped,
};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::mpsc;

/// Samples the ring between the control thread and the streamer holds: 1.6 s at 10 kHz.
pub const STREAM_RING: usize = 16_384;

/// `samples` lines a connection may have queued before batches to it are dropped. With the
/// socket's own buffer in front, a few batches: enough to ride out a reader's hiccup, small
/// enough that a stalled reader costs the daemon well under a megabyte.
pub const STREAM_QUEUE: usize = 8;

/// Longest loop time one batch spans, s: what a reader waits at most for a sample.
pub const BATCH_SPAN_S: f64 = 0.02;

/// Largest line a batch may make, bytes (the protocol's limit is 64 KiB).
const BATCH_LINE_BYTES: usize = 40_000;

/// How often the streamer wakes, at most this long after the control thread pushed.
const WAKE: Duration = Duration::from_millis(2);

/// One tick's sample as the stream ring carries it.
#[derive(Debug, Clone, Copy)]
pub struct StreamSample {
    /// The loop's tick number (1 for the first tick).
    pub tick: u64,
    /// The sample.
    pub sample: Sample,
}

/// What a stream delivered and lost, shared by the streamer and the connection.
#[derive(Debug, Default)]
pub struct StreamCounters {
    delivered: AtomicU64,
    dropped: AtomicU64,
}

impl StreamCounters {
    fn read(&self) -> StreamStopped {
        StreamStopped {
            delivered: self.delivered.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
        }
    }
}

/// A connection's side of the stream: its bounded queue of `samples` lines (read by its
/// writer) and the counters of its stream, if one runs.
pub struct ConnStream {
    lines: mpsc::Sender<String>,
    active: Mutex<Option<Arc<StreamCounters>>>,
}

impl ConnStream {
    /// A connection's stream side and the queue its writer reads.
    pub fn new() -> (ConnStream, mpsc::Receiver<String>) {
        let (tx, rx) = mpsc::channel(STREAM_QUEUE);
        (
            ConnStream {
                lines: tx,
                active: Mutex::new(None),
            },
            rx,
        )
    }

    /// Whether a stream runs (a streaming connection is not idle).
    pub fn is_active(&self) -> bool {
        self.active
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .is_some()
    }
}

/// What the connections ask of the streamer.
enum StreamCtl {
    Add {
        conn: u64,
        decimation: u32,
        fields: Vec<StreamField>,
        lines: mpsc::Sender<String>,
        counters: Arc<StreamCounters>,
    },
    Remove {
        conn: u64,
    },
}

/// The server's handle on the streamer.
pub struct StreamHub {
    ctl: Mutex<Sender<StreamCtl>>,
    rate_hz: f64,
}

impl StreamHub {
    /// `stream_start` for connection `conn_id`: replaces a stream it already runs.
    pub fn start(
        &self,
        conn: &ConnStream,
        conn_id: u64,
        p: StreamStartParams,
    ) -> Result<StreamStarted, pas_protocol::ErrorBody> {
        let decimation = p.decimation.unwrap_or(1).max(1);
        let mut fields = p.fields.unwrap_or_else(|| StreamField::ALL.to_vec());
        fields.sort();
        fields.dedup();
        let counters = Arc::new(StreamCounters::default());
        *conn.active.lock().unwrap_or_else(|e| e.into_inner()) = Some(counters.clone());
        self.send(StreamCtl::Add {
            conn: conn_id,
            decimation,
            fields: fields.clone(),
            lines: conn.lines.clone(),
            counters,
        })?;
        Ok(StreamStarted {
            decimation,
            fields,
            rate_hz: self.rate_hz / f64::from(decimation),
        })
    }

    /// `stream_stop` for connection `conn_id`: the stream's counts (zeros without one).
    pub fn stop(
        &self,
        conn: &ConnStream,
        conn_id: u64,
    ) -> Result<StreamStopped, pas_protocol::ErrorBody> {
        let counters = conn.active.lock().unwrap_or_else(|e| e.into_inner()).take();
        self.send(StreamCtl::Remove { conn: conn_id })?;
        Ok(counters.map(|c| c.read()).unwrap_or_default())
    }

    fn send(&self, msg: StreamCtl) -> Result<(), pas_protocol::ErrorBody> {
        self.ctl
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .send(msg)
            .map_err(|_| {
                pas_protocol::ErrorBody::new(
                    pas_protocol::ErrorCode::ShuttingDown,
                    "the sample streamer has stopped",
                )
            })
    }
}

/// One connection's stream in the streamer.
struct Sub {
    conn: u64,
    decimation: u64,
    fields: Vec<StreamField>,
    lines: mpsc::Sender<String>,
    counters: Arc<StreamCounters>,
    /// The next kept tick expected (`None` before the first).
    next_tick: Option<u64>,
    batch: Vec<Sample>,
    first_tick: u64,
    max_batch: usize,
    span_ticks: u64,
    dropped: u64,
    delivered: u64,
    closed: bool,
}

/// Bytes one sample takes in a batch line with `fields` (an upper estimate).
fn sample_bytes(fields: &[StreamField]) -> usize {
    24 + fields
        .iter()
        .map(|f| match f {
            StreamField::Mode => 12,
            StreamField::Servo | StreamField::Training => 6,
            StreamField::Fault => 24,
            _ => 48,
        })
        .sum::<usize>()
}

impl Sub {
    fn take(&mut self, s: &StreamSample) {
        if !s.tick.is_multiple_of(self.decimation) {
            return;
        }
        if let Some(next) = self.next_tick {
            if s.tick < next {
                return;
            }
            if s.tick > next {
                // Ticks the ring did not deliver (it was full).
                self.flush();
                self.dropped += (s.tick - next) / self.decimation;
            }
        }
        self.next_tick = Some(s.tick + self.decimation);
        if self.batch.is_empty() {
            self.first_tick = s.tick;
        }
        self.batch.push(s.sample);
        if self.batch.len() >= self.max_batch {
            self.flush();
        }
    }

    /// Sends the batch if it spans its time by `newest_tick`.
    fn flush_if_due(&mut self, newest_tick: u64) {
        if !self.batch.is_empty() && newest_tick >= self.first_tick + self.span_ticks {
            self.flush();
        }
    }

    fn flush(&mut self) {
        if self.batch.is_empty() || self.closed {
            self.batch.clear();
            return;
        }
        let n = self.batch.len() as u64;
        let line = Event::Samples(Box::new(self.to_batch())).to_line();
        self.batch.clear();
        match self.lines.try_send(line) {
            Ok(()) => self.delivered += n,
            Err(mpsc::error::TrySendError::Full(_)) => self.dropped += n,
            Err(mpsc::error::TrySendError::Closed(_)) => self.closed = true,
        }
        self.counters
            .delivered
            .store(self.delivered, Ordering::Relaxed);
        self.counters.dropped.store(self.dropped, Ordering::Relaxed);
    }

    fn to_batch(&self) -> SampleBatch {
        let xy = |f: fn(&Sample) -> [f64; 2]| Some(self.batch.iter().map(f).collect());
        let mut b = SampleBatch {
            first_tick: self.first_tick,
            decimation: self.decimation as u32,
            dropped: self.dropped,
            t_s: self.batch.iter().map(|s| s.t_s).collect(),
            ..SampleBatch::default()
        };
        for f in &self.fields {
            match f {
                StreamField::ReferenceUm => b.reference_um = xy(|s| s.reference_um),
                StreamField::PositionUm => b.position_um = xy(|s| s.position_um),
                StreamField::Duty => b.duty = xy(|s| s.duty),
                StreamField::Lffc => b.lffc = xy(|s| s.lffc),
                StreamField::Nn => b.nn = xy(|s| s.nn),
                StreamField::P => b.p = xy(|s| s.p),
                StreamField::I => b.i = xy(|s| s.i),
                StreamField::TurningUm => b.turning_um = xy(|s| s.turning_um),
                StreamField::Mode => {
                    b.mode = Some(self.batch.iter().map(|s| s.mode.to_wire()).collect())
                }
                StreamField::Servo => b.servo = Some(self.batch.iter().map(|s| s.servo).collect()),
                StreamField::Training => {
                    b.training = Some(self.batch.iter().map(|s| s.training).collect())
                }
                StreamField::Fault => {
                    b.fault = Some(
                        self.batch
                            .iter()
                            .map(|s| s.fault.map(|f| f.to_wire()))
                            .collect(),
                    )
                }
            }
        }
        b
    }
}

/// The streamer thread's state; run it with [`Streamer::spawn`].
pub struct Streamer {
    samples: Consumer<StreamSample>,
    ctl: Receiver<StreamCtl>,
    loop_shared: Arc<LoopShared>,
    subs: Vec<Sub>,
    period_s: f64,
}

impl Streamer {
    /// A streamer over the control thread's stream ring, and the server's handle on it.
    pub fn new(
        samples: Consumer<StreamSample>,
        loop_shared: Arc<LoopShared>,
        rate_hz: f64,
    ) -> (Streamer, StreamHub) {
        let (tx, rx) = std::sync::mpsc::channel();
        (
            Streamer {
                samples,
                ctl: rx,
                loop_shared,
                subs: Vec::new(),
                period_s: 1.0 / rate_hz,
            },
            StreamHub {
                ctl: Mutex::new(tx),
                rate_hz,
            },
        )
    }

    /// Starts the thread; it ends when the [`StreamHub`] is dropped.
    pub fn spawn(self) -> std::io::Result<std::thread::JoinHandle<()>> {
        std::thread::Builder::new()
            .name("pas-stream".into())
            .spawn(move || self.run())
    }

    fn control(&mut self, msg: StreamCtl) {
        match msg {
            StreamCtl::Add {
                conn,
                decimation,
                fields,
                lines,
                counters,
            } => {
                self.subs.retain(|s| s.conn != conn);
                let span_ticks = ((BATCH_SPAN_S / self.period_s).round() as u64).max(1);
                let max_batch = (BATCH_LINE_BYTES / sample_bytes(&fields)).max(1);
                self.subs.push(Sub {
                    conn,
                    decimation: u64::from(decimation.max(1)),
                    fields,
                    lines,
                    counters,
                    next_tick: None,
                    batch: Vec::with_capacity(max_batch),
                    first_tick: 0,
                    max_batch,
                    span_ticks,
                    dropped: 0,
                    delivered: 0,
                    closed: false,
                });
            }
            StreamCtl::Remove { conn } => {
                // What was batched so far is sent first.
                if let Some(s) = self.subs.iter_mut().find(|s| s.conn == conn) {
                    s.flush();
                }
                self.subs.retain(|s| s.conn != conn);
            }
        }
        self.loop_shared
            .streaming
            .store(!self.subs.is_empty(), Ordering::Relaxed);
    }

    fn run(mut self) {
        let mut newest = 0u64;
        loop {
            match self.ctl.recv_timeout(WAKE) {
                Ok(msg) => {
                    // Samples taken before a change belong to the streams as they were.
                    self.drain(&mut newest);
                    self.control(msg);
                    while let Ok(msg) = self.ctl.try_recv() {
                        self.control(msg);
                    }
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => {
                    self.loop_shared.streaming.store(false, Ordering::Relaxed);
                    return;
                }
            }
            self.drain(&mut newest);
            for s in &mut self.subs {
                s.flush_if_due(newest);
            }
            let before = self.subs.len();
            self.subs.retain(|s| !s.closed);
            if self.subs.len() != before {
                self.loop_shared
                    .streaming
                    .store(!self.subs.is_empty(), Ordering::Relaxed);
            }
        }
    }

    fn drain(&mut self, newest: &mut u64) {
        while let Some(s) = self.samples.pop() {
            *newest = s.tick;
            for sub in &mut self.subs {
                sub.take(&s);
            }
        }
    }
}
