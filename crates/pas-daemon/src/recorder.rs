//! The recorder thread: takes the control thread's samples from their ring and the daemon's
//! events from a channel and writes them into an MCAP file, so the control thread never
//! touches a file.
//!
//! Two channels, JSON message encoding, each with a `jsonschema` schema (what Foxglove and the
//! `mcap` Python package read without plugins):
//! - `/pas/sample` — one message per tick (or per `decimation` ticks): the stage's `Sample`.
//! - `/pas/event` — `{"event": ..., ...}`: accepted commands, mode changes, faults, training
//!   progress, calibration results.
//!
//! Chunks are compressed with zstd unless `recorder.compression` is `none`
//! ([`Recorder::with_compression`]); the compression runs on this thread (no extra
//! compressor threads that would compete with the control thread for the CPUs).
//!
//! Log time is the loop's time (tick count × period) in ns, so samples are evenly spaced
//! whatever the wall clock did. The writer is flushed every `flush_interval_s` (the mcap
//! `Writer::flush` ends the current chunk); under it a [`ChunkFile`] puts each flush on disk
//! in one piece with a provisional end of file, so a killed daemon leaves a complete file
//! that the standard readers read to the last flush. `record_start` commits the file's start
//! at once, so a full disk refuses it with `io` (and the file is removed). `record_stop` and
//! shutdown call `finish`, which writes the summary and index and whose error is reported.
//!
//! A write error ends the recording cleanly: the file keeps everything up to the last
//! successful flush (a complete MCAP), `status` shows why under `recording.error`, the daemon
//! logs one line, and the control loop goes on; the next `record_start` works again once
//! there is room.
//!
//! Samples are dropped only if the ring is full (the recorder fell seconds behind): the
//! control thread counts them and `status` reports them.

use crate::chunk_file::{ChunkFile, Sink};
use crate::config::RecordCompression;
use crate::control::LoopShared;
use crate::ring::Consumer;
use pas_core::stage::Sample;
use pas_protocol::{ErrorBody, ErrorCode, RecordResult};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Topic of the per-tick samples.
pub const SAMPLE_TOPIC: &str = "/pas/sample";
/// Topic of the events.
pub const EVENT_TOPIC: &str = "/pas/event";

/// JSON Schema of `/pas/sample` (the fields of `pas_core::stage::Sample`).
pub const SAMPLE_SCHEMA: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "pas.Sample",
  "description": "One control tick of the pas stage; [x, y] arrays, positions in um, duties 0..1.",
  "type": "object",
  "properties": {
    "t_s": {"type": "number", "description": "loop time, s"},
    "reference_um": {"$ref": "#/$defs/xy"},
    "position_um": {"$ref": "#/$defs/xy"},
    "duty": {"$ref": "#/$defs/xy"},
    "lffc": {"$ref": "#/$defs/xy"},
    "nn": {"$ref": "#/$defs/xy"},
    "p": {"$ref": "#/$defs/xy"},
    "i": {"$ref": "#/$defs/xy"},
    "turning_um": {"$ref": "#/$defs/xy"},
    "mode": {"type": "string"},
    "servo": {"type": "boolean"},
    "training": {"type": "boolean"},
    "fault": {"type": ["string", "null"]}
  },
  "required": ["t_s", "reference_um", "position_um", "duty", "lffc", "nn", "p", "i",
               "turning_um", "mode", "servo", "training", "fault"],
  "$defs": {
    "xy": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2}
  }
}"##;

/// JSON Schema of `/pas/event`.
pub const EVENT_SCHEMA: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "pas.Event",
  "description": "Something that happened: command, mode_changed, fault, train_progress, ...",
  "type": "object",
  "properties": {
    "event": {"type": "string"},
    "t_s": {"type": "number", "description": "loop time, s"}
  },
  "required": ["event"],
  "additionalProperties": true
}"##;

/// Requests to the recorder thread.
pub enum RecorderMsg {
    /// Open `path` (which must not exist) and record from now on.
    Start {
        /// Full path of the new file.
        path: PathBuf,
        /// Keep one sample in this many ticks.
        decimation: u32,
        /// The answer.
        reply: tokio::sync::oneshot::Sender<Result<RecordResult, ErrorBody>>,
    },
    /// Finish the open recording.
    Stop {
        /// The answer.
        reply: tokio::sync::oneshot::Sender<Result<RecordResult, ErrorBody>>,
    },
    /// An event line (a JSON object) at loop time `t_s`.
    Event {
        /// Loop time, s.
        t_s: f64,
        /// The JSON object.
        json: String,
    },
    /// Finish any recording and end the thread.
    Shutdown,
}

/// What `status` shows about the recorder, and its announcements to the clients.
pub struct RecorderShared {
    /// Path of the open recording.
    pub path: Mutex<Option<String>>,
    /// Samples written to the current or last recording.
    pub samples_written: AtomicU64,
    /// Why the last recording ended on its own (a write error); cleared by the next start.
    pub error: Mutex<Option<String>>,
    /// Event lines for the clients (`recording_ended`), sent by the recorder thread.
    pub events: tokio::sync::broadcast::Sender<Arc<str>>,
}

impl Default for RecorderShared {
    fn default() -> Self {
        RecorderShared {
            path: Mutex::new(None),
            samples_written: AtomicU64::new(0),
            error: Mutex::new(None),
            events: tokio::sync::broadcast::channel(16).0,
        }
    }
}

/// Opens the disk side of a new recording (which must not exist yet).
pub type SinkFactory = Box<dyn FnMut(&Path) -> std::io::Result<Box<dyn Sink>> + Send>;

/// The default [`SinkFactory`]: a new file.
fn new_file(path: &Path) -> std::io::Result<Box<dyn Sink>> {
    let file = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)?;
    Ok(Box::new(file))
}

type McapWriter = mcap::Writer<ChunkFile<Box<dyn Sink>>>;

struct Open {
    writer: McapWriter,
    path: PathBuf,
    sample_channel: u16,
    event_channel: u16,
    sample_seq: u32,
    event_seq: u32,
    dropped_at_start: u64,
    last_flush: Instant,
}

fn io_err(what: &str, path: &Path, e: impl std::fmt::Display) -> ErrorBody {
    ErrorBody::new(ErrorCode::Io, format!("{what} {}: {e}", path.display()))
}

/// An mcap error with its cause (its own text hides the I/O error, e.g. the full disk).
fn describe(e: &mcap::McapError) -> String {
    match std::error::Error::source(e) {
        Some(cause) => cause.to_string(),
        None => e.to_string(),
    }
}

impl Open {
    fn create(
        path: &Path,
        dropped_at_start: u64,
        compression: RecordCompression,
        new_sink: &mut SinkFactory,
    ) -> Result<Open, ErrorBody> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)
                .map_err(|e| io_err("cannot create record directory", dir, e))?;
        }
        let sink = new_sink(path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::AlreadyExists {
                ErrorBody::new(
                    ErrorCode::Io,
                    format!(
                        "recording {} already exists; choose another name",
                        path.display()
                    ),
                )
            } else {
                io_err("cannot create recording", path, e)
            }
        })?;
        // Everything below writes to memory; the flush at the end puts the file's start on
        // disk, so a full disk refuses the start (and the file is removed again).
        let started = (|| {
            let mut writer = mcap::WriteOptions::new()
                .compression(match compression {
                    RecordCompression::None => None,
                    RecordCompression::Zstd => Some(mcap::Compression::Zstd),
                })
                // Compress on this thread: the two cores belong to the control thread first.
                .compression_threads(0)
                .profile("")
                .library(concat!("pas-daemon ", env!("CARGO_PKG_VERSION")))
                .create(ChunkFile::new(sink))?;
            let mk = |w: &mut McapWriter, name: &str, schema: &str, topic: &str| {
                let sid = w.add_schema(name, "jsonschema", schema.as_bytes())?;
                w.add_channel(sid, topic, "json", &BTreeMap::new())
            };
            let sample_channel = mk(&mut writer, "pas.Sample", SAMPLE_SCHEMA, SAMPLE_TOPIC)?;
            let event_channel = mk(&mut writer, "pas.Event", EVENT_SCHEMA, EVENT_TOPIC)?;
            writer.flush()?;
            Ok::<_, mcap::McapError>((writer, sample_channel, event_channel))
        })();
        let (writer, sample_channel, event_channel) = match started {
            Ok(w) => w,
            Err(e) => {
                let _ = std::fs::remove_file(path);
                return Err(io_err("cannot write recording", path, describe(&e)));
            }
        };
        Ok(Open {
            writer,
            path: path.to_path_buf(),
            sample_channel,
            event_channel,
            sample_seq: 0,
            event_seq: 0,
            dropped_at_start,
            last_flush: Instant::now(),
        })
    }

    fn write(&mut self, channel: u16, seq: u32, t_s: f64, data: &[u8]) -> mcap::McapResult<()> {
        let log_time = (t_s.max(0.0) * 1e9) as u64;
        self.writer.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: channel,
                sequence: seq,
                log_time,
                publish_time: log_time,
            },
            data,
        )
    }
}

/// The recorder thread's state.
pub struct Recorder {
    samples: Consumer<Sample>,
    rx: Receiver<RecorderMsg>,
    loop_shared: Arc<LoopShared>,
    shared: Arc<RecorderShared>,
    flush_interval: Duration,
    open: Option<Open>,
    buf: Vec<u8>,
    new_sink: SinkFactory,
    compression: RecordCompression,
}

impl Recorder {
    /// A recorder reading `samples` and `rx`.
    pub fn new(
        samples: Consumer<Sample>,
        rx: Receiver<RecorderMsg>,
        loop_shared: Arc<LoopShared>,
        flush_interval_s: f64,
    ) -> (Recorder, Arc<RecorderShared>) {
        let shared = Arc::new(RecorderShared::default());
        (
            Recorder {
                samples,
                rx,
                loop_shared,
                shared: shared.clone(),
                flush_interval: Duration::from_secs_f64(flush_interval_s),
                open: None,
                buf: Vec::with_capacity(1024),
                new_sink: Box::new(new_file),
                compression: RecordCompression::Zstd,
            },
            shared,
        )
    }

    /// Replaces how recordings open their file (tests inject a full disk with it).
    pub fn with_sink_factory(mut self, new_sink: SinkFactory) -> Recorder {
        self.new_sink = new_sink;
        self
    }

    /// Sets how the chunks of the next recordings are compressed (default zstd).
    pub fn with_compression(mut self, compression: RecordCompression) -> Recorder {
        self.compression = compression;
        self
    }

    /// Starts the thread.
    pub fn spawn(self) -> std::io::Result<std::thread::JoinHandle<()>> {
        std::thread::Builder::new()
            .name("pas-recorder".into())
            .spawn(move || self.run())
    }

    fn run(mut self) {
        loop {
            match self.rx.recv_timeout(Duration::from_millis(5)) {
                Ok(RecorderMsg::Start {
                    path,
                    decimation,
                    reply,
                }) => {
                    let r = self.start(&path, decimation);
                    let _ = reply.send(r);
                }
                Ok(RecorderMsg::Stop { reply }) => {
                    let r = self.stop();
                    let _ = reply.send(r);
                }
                Ok(RecorderMsg::Event { t_s, json }) => {
                    self.drain_samples();
                    if let Some(open) = &mut self.open {
                        let seq = open.event_seq;
                        open.event_seq = open.event_seq.wrapping_add(1);
                        let ch = open.event_channel;
                        if let Err(e) = open.write(ch, seq, t_s, json.as_bytes()) {
                            self.end_on_error("write", e);
                        }
                    }
                }
                Ok(RecorderMsg::Shutdown) | Err(RecvTimeoutError::Disconnected) => {
                    if self.open.is_some() {
                        match self.stop() {
                            Ok(r) => eprintln!(
                                "pas-daemon: recording {} finished ({} samples, {} dropped)",
                                r.path, r.samples_written, r.dropped_samples
                            ),
                            Err(e) => eprintln!("pas-daemon: recorder: {e}"),
                        }
                    }
                    return;
                }
                Err(RecvTimeoutError::Timeout) => {}
            }
            self.drain_samples();
            if let Some(open) = &mut self.open {
                if open.last_flush.elapsed() >= self.flush_interval {
                    open.last_flush = Instant::now();
                    if let Err(e) = open.writer.flush() {
                        self.end_on_error("flush", e);
                    }
                }
            }
        }
    }

    /// Ends the open recording after a write error: the file keeps what the last successful
    /// flush put on disk (a complete MCAP, see [`ChunkFile`]), `status` says why, one log line.
    fn end_on_error(&mut self, what: &str, e: mcap::McapError) {
        self.loop_shared.recording.store(false, Ordering::Release);
        let Some(open) = self.open.take() else {
            return;
        };
        *self.shared.path.lock().unwrap_or_else(|e| e.into_inner()) = None;
        let written = self.shared.samples_written.load(Ordering::Relaxed);
        let msg = format!(
            "recording {} ended: {what} failed: {}; the file holds what was flushed before \
             ({written} samples counted)",
            open.path.display(),
            describe(&e)
        );
        eprintln!("pas-daemon: recorder: {msg}");
        let ended = pas_protocol::Event::RecordingEnded(pas_protocol::event::RecordingEnded {
            path: open.path.display().to_string(),
            samples_written: written,
            error: msg.clone(),
        });
        *self.shared.error.lock().unwrap_or_else(|e| e.into_inner()) = Some(msg);
        // No receiver (no client connected) is fine: `status` keeps the error.
        let _ = self.shared.events.send(ended.to_line().into());
        // Dropping the writer finishes it in memory only: the failed file discards it.
        drop(open);
        // Samples queued meanwhile belong to no recording.
        while self.samples.pop().is_some() {}
    }

    fn drain_samples(&mut self) {
        while let Some(sample) = self.samples.pop() {
            let Some(open) = &mut self.open else {
                continue;
            };
            self.buf.clear();
            if serde_json::to_writer(&mut self.buf, &sample).is_err() {
                continue;
            }
            let seq = open.sample_seq;
            open.sample_seq = open.sample_seq.wrapping_add(1);
            let ch = open.sample_channel;
            match open.write(ch, seq, sample.t_s, &self.buf) {
                Ok(()) => {
                    self.shared.samples_written.fetch_add(1, Ordering::Relaxed);
                }
                Err(e) => {
                    self.end_on_error("write", e);
                    return;
                }
            }
        }
    }

    fn start(&mut self, path: &Path, decimation: u32) -> Result<RecordResult, ErrorBody> {
        if let Some(open) = &self.open {
            return Err(ErrorBody::new(
                ErrorCode::Busy,
                format!("already recording to {}", open.path.display()),
            ));
        }
        // Samples queued before this start belong to no recording.
        self.drain_samples();
        let dropped = self.loop_shared.dropped_samples.load(Ordering::Relaxed);
        let open = Open::create(path, dropped, self.compression, &mut self.new_sink)?;
        self.shared.samples_written.store(0, Ordering::Relaxed);
        *self.shared.error.lock().unwrap_or_else(|e| e.into_inner()) = None;
        *self.shared.path.lock().unwrap_or_else(|e| e.into_inner()) =
            Some(path.display().to_string());
        self.open = Some(open);
        self.loop_shared
            .decimation
            .store(decimation.max(1), Ordering::Relaxed);
        self.loop_shared.recording.store(true, Ordering::Release);
        Ok(RecordResult {
            path: path.display().to_string(),
            samples_written: 0,
            dropped_samples: 0,
        })
    }

    fn stop(&mut self) -> Result<RecordResult, ErrorBody> {
        if self.open.is_none() {
            return Err(ErrorBody::new(ErrorCode::BadRequest, "not recording"));
        }
        self.loop_shared.recording.store(false, Ordering::Release);
        // The control thread may have pushed a last sample after seeing the flag.
        std::thread::sleep(Duration::from_millis(1));
        self.drain_samples();
        let mut open = self.open.take().expect("checked above");
        *self.shared.path.lock().unwrap_or_else(|e| e.into_inner()) = None;
        let dropped =
            self.loop_shared.dropped_samples.load(Ordering::Relaxed) - open.dropped_at_start;
        let path = open.path.display().to_string();
        open.writer
            .finish()
            .map_err(|e| io_err("cannot finish recording", &open.path, describe(&e)))?;
        let file = open.writer.into_inner();
        file.finish()
            .map_err(|e| io_err("cannot finish recording", &open.path, e))?;
        Ok(RecordResult {
            path,
            samples_written: self.shared.samples_written.load(Ordering::Relaxed),
            dropped_samples: dropped,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::ControlLoop;
    use std::sync::mpsc;

    #[test]
    fn records_samples_and_events_into_a_readable_mcap() {
        let dir = tempfile::tempdir().unwrap();
        let (mut lp, ends) = crate::control::sim_loop(100_000, 4096, 3);
        let (tx, rx) = mpsc::channel();
        let (rec, rshared) = Recorder::new(ends.samples, rx, ends.shared.clone(), 0.05);
        let h = rec.spawn().unwrap();
        let path = dir.path().join("t.mcap");
        let (otx, orx) = tokio::sync::oneshot::channel();
        tx.send(RecorderMsg::Start {
            path: path.clone(),
            decimation: 1,
            reply: otx,
        })
        .unwrap();
        orx.blocking_recv().unwrap().unwrap();
        lp.run_ticks(1000);
        tx.send(RecorderMsg::Event {
            t_s: 0.1,
            json: r#"{"event":"command","cmd":"move"}"#.into(),
        })
        .unwrap();
        // A second start is refused while recording.
        let (otx, orx) = tokio::sync::oneshot::channel();
        tx.send(RecorderMsg::Start {
            path: dir.path().join("u.mcap"),
            decimation: 1,
            reply: otx,
        })
        .unwrap();
        assert_eq!(
            orx.blocking_recv().unwrap().unwrap_err().code,
            ErrorCode::Busy
        );
        let (otx, orx) = tokio::sync::oneshot::channel();
        tx.send(RecorderMsg::Stop { reply: otx }).unwrap();
        let r = orx.blocking_recv().unwrap().unwrap();
        assert_eq!(r.samples_written, 1000);
        assert_eq!(r.dropped_samples, 0);
        assert!(rshared.path.lock().unwrap().is_none());
        tx.send(RecorderMsg::Shutdown).unwrap();
        h.join().unwrap();

        let bytes = std::fs::read(&path).unwrap();
        let mut samples = 0;
        let mut events = 0;
        let mut last_t = -1.0;
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            match m.channel.topic.as_str() {
                SAMPLE_TOPIC => {
                    samples += 1;
                    let t = v["t_s"].as_f64().unwrap();
                    assert!(t > last_t);
                    last_t = t;
                    assert_eq!(v["position_um"].as_array().unwrap().len(), 2);
                    assert_eq!(m.channel.message_encoding, "json");
                    assert_eq!(m.channel.schema.as_ref().unwrap().encoding, "jsonschema");
                }
                EVENT_TOPIC => {
                    events += 1;
                    assert_eq!(v["event"], "command");
                }
                t => panic!("unexpected topic {t}"),
            }
        }
        assert_eq!((samples, events), (1000, 1));
        // Existing files are never overwritten.
        let mut files: SinkFactory = Box::new(new_file);
        assert_eq!(
            Open::create(&path, 0, RecordCompression::Zstd, &mut files)
                .err()
                .unwrap()
                .code,
            ErrorCode::Io
        );
    }

    /// The compression of each chunk of an MCAP file, in file order.
    fn chunk_compressions(bytes: &[u8]) -> Vec<String> {
        mcap::read::LinearReader::new(bytes)
            .unwrap()
            .filter_map(|r| match r.unwrap() {
                mcap::records::Record::Chunk { header, .. } => Some(header.compression),
                _ => None,
            })
            .collect()
    }

    /// Recordings are zstd-compressed by default and plain with `none`; both hold the same
    /// samples, and the compressed file is several times smaller.
    #[test]
    fn chunks_are_compressed_unless_configured_off() {
        let dir = tempfile::tempdir().unwrap();
        let mut sizes = Vec::new();
        for (compression, expect) in [
            (None, "zstd"),
            (Some(RecordCompression::Zstd), "zstd"),
            (Some(RecordCompression::None), ""),
        ] {
            let (mut lp, ends) = crate::control::sim_loop(100_000, 8192, 3);
            let (tx, rx) = mpsc::channel();
            let (rec, _rshared) = Recorder::new(ends.samples, rx, ends.shared.clone(), 0.05);
            let rec = match compression {
                Some(c) => rec.with_compression(c),
                None => rec,
            };
            let h = rec.spawn().unwrap();
            let path = dir.path().join(format!("c{}.mcap", sizes.len()));
            ask(&tx, start_msg(path.clone())).unwrap();
            lp.run_ticks(5000);
            let r = ask(&tx, |reply| RecorderMsg::Stop { reply }).unwrap();
            assert_eq!(r.samples_written, 5000);
            tx.send(RecorderMsg::Shutdown).unwrap();
            h.join().unwrap();
            let bytes = std::fs::read(&path).unwrap();
            let chunks = chunk_compressions(&bytes);
            assert!(!chunks.is_empty());
            assert!(
                chunks.iter().all(|c| c == expect),
                "{compression:?}: {chunks:?}"
            );
            let samples = mcap::MessageStream::new(&bytes)
                .unwrap()
                .filter(|m| m.as_ref().unwrap().channel.topic == SAMPLE_TOPIC)
                .count();
            assert_eq!(samples, 5000);
            sizes.push(bytes.len());
        }
        assert!(sizes[0] * 2 < sizes[2], "compressed {sizes:?}");
    }

    fn ask(
        tx: &mpsc::Sender<RecorderMsg>,
        msg: impl FnOnce(tokio::sync::oneshot::Sender<Result<RecordResult, ErrorBody>>) -> RecorderMsg,
    ) -> Result<RecordResult, ErrorBody> {
        let (otx, orx) = tokio::sync::oneshot::channel();
        tx.send(msg(otx)).unwrap();
        orx.blocking_recv().expect("the recorder thread answers")
    }

    /// Regression: on a full disk the recording froze silently (status still showed it), the
    /// log got a line per sample, and a later `record_start` panicked the recorder thread.
    #[test]
    fn a_full_disk_ends_the_recording_cleanly_and_start_works_again() {
        use crate::chunk_file::tests::TinyDisk;
        use std::sync::atomic::AtomicI64;
        let dir = tempfile::tempdir().unwrap();
        let (mut lp, ends) = crate::control::sim_loop(100_000, 4096, 3);
        // A disk with room for about 300 samples.
        let space = Arc::new(AtomicI64::new(150_000));
        let disk = space.clone();
        let (tx, rx) = mpsc::channel();
        let (rec, rshared) = Recorder::new(ends.samples, rx, ends.shared.clone(), 0.02);
        let rec = rec.with_sink_factory(Box::new(move |path: &Path| {
            let file = std::fs::OpenOptions::new()
                .write(true)
                .read(true)
                .create_new(true)
                .open(path)?;
            Ok(Box::new(TinyDisk {
                file,
                space: disk.clone(),
            }) as Box<dyn Sink>)
        }));
        let mut announced = rshared.events.subscribe();
        let h = rec.spawn().unwrap();
        let start = |name: &str| {
            let path = dir.path().join(name);
            ask(&tx, |reply| RecorderMsg::Start {
                path,
                decimation: 1,
                reply,
            })
        };
        start("full.mcap").unwrap();
        let on_disk = || {
            let bytes = std::fs::read(dir.path().join("full.mcap")).unwrap();
            mcap::MessageStream::new(&bytes)
                .map(|m| m.filter(|m| m.is_ok()).count())
                .unwrap_or(0)
        };
        // 100 samples, flushed (a bounded wait for the periodic flush).
        lp.run_ticks(100);
        let deadline = Instant::now() + Duration::from_secs(20);
        while on_disk() < 100 {
            assert!(Instant::now() < deadline, "no flush");
            std::thread::sleep(Duration::from_millis(2));
        }
        // Samples in batches until the recording ends on its own (bounded).
        while rshared.error.lock().unwrap().is_none() {
            assert!(Instant::now() < deadline, "the full disk was not noticed");
            if ends.shared.recording.load(Ordering::Relaxed) {
                lp.run_ticks(50);
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        let error = rshared.error.lock().unwrap().clone().unwrap();
        assert!(error.contains("No space left"), "{error}");
        // The clients are told, with the same words as `status`.
        // The recorder publishes the error a moment before it sends the event (bounded wait).
        let line = loop {
            match announced.try_recv() {
                Ok(line) => break line,
                Err(tokio::sync::broadcast::error::TryRecvError::Empty) => {
                    assert!(Instant::now() < deadline, "no recording_ended event");
                    std::thread::sleep(Duration::from_millis(1));
                }
                Err(e) => panic!("no recording_ended event: {e:?}"),
            }
        };
        match pas_protocol::ServerLine::parse(&line).unwrap() {
            pas_protocol::ServerLine::Event(pas_protocol::Event::RecordingEnded(e)) => {
                assert!(e.path.ends_with("full.mcap"), "{e:?}");
                assert_eq!(e.error, error);
                assert!(e.samples_written >= 100, "{e:?}");
            }
            other => panic!("not a recording_ended event: {other:?}"),
        }
        assert!(
            rshared.path.lock().unwrap().is_none(),
            "status still shows it"
        );
        assert!(!ends.shared.recording.load(Ordering::Relaxed));
        // The file is a complete MCAP (no summary) with every flushed sample, in order.
        let bytes = std::fs::read(dir.path().join("full.mcap")).unwrap();
        assert_eq!(&bytes[bytes.len() - 8..], b"\x89MCAP0\r\n");
        let mut samples = 0u64;
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.expect("a complete file");
            assert_eq!(m.channel.topic, SAMPLE_TOPIC);
            assert_eq!(m.sequence as u64, samples);
            samples += 1;
        }
        assert!(samples >= 100, "{samples}: the first flush was lost");
        assert!(samples < rshared.samples_written.load(Ordering::Relaxed));
        // A full disk (what the cut-off tail freed is taken again): refused with `io`,
        // nothing left behind.
        space.store(0, Ordering::SeqCst);
        let e = start("again.mcap").unwrap_err();
        assert_eq!(e.code, ErrorCode::Io, "{e:?}");
        assert!(!dir.path().join("again.mcap").exists());
        // Room again: a recording works and clears the error.
        space.store(100_000_000, Ordering::SeqCst);
        start("again.mcap").unwrap();
        assert!(rshared.error.lock().unwrap().is_none());
        lp.run_ticks(100);
        let r = ask(&tx, |reply| RecorderMsg::Stop { reply }).unwrap();
        assert_eq!(r.samples_written, 100);
        let bytes = std::fs::read(dir.path().join("again.mcap")).unwrap();
        assert!(mcap::Summary::read(&bytes).unwrap().is_some(), "finished");
        // The thread never panicked.
        tx.send(RecorderMsg::Shutdown).unwrap();
        h.join().expect("the recorder thread ended normally");
    }

    /// A sink that fails where told: its `sync` (the last step of finishing a file) with
    /// EIO, or blocks its `n`-th write until released (a recorder thread stuck on a slow
    /// disk).
    struct Faulty {
        file: std::fs::File,
        fail_sync: bool,
        writes: u32,
        block_write: Option<Gate>,
    }

    /// Where [`Faulty`] blocks: its `at`-th write says so on `entered`, then waits for
    /// `release` (at most 20 s).
    struct Gate {
        at: u32,
        entered: mpsc::Sender<()>,
        release: Arc<Mutex<mpsc::Receiver<()>>>,
    }

    impl Sink for Faulty {
        fn write_all_at(&mut self, data: &[u8], offset: u64) -> std::io::Result<()> {
            self.writes += 1;
            if let Some(gate) = &self.block_write {
                if self.writes == gate.at {
                    let _ = gate.entered.send(());
                    let _ = gate
                        .release
                        .lock()
                        .unwrap()
                        .recv_timeout(Duration::from_secs(20));
                }
            }
            std::os::unix::fs::FileExt::write_all_at(&self.file, data, offset)
        }
        fn set_len(&mut self, len: u64) -> std::io::Result<()> {
            self.file.set_len(len)
        }
        fn sync(&mut self) -> std::io::Result<()> {
            if self.fail_sync {
                return Err(std::io::Error::from_raw_os_error(libc::EIO));
            }
            Ok(())
        }
    }

    /// A control loop on the simulator with a sample ring of `ring` and a recorder whose
    /// files are made by `sink` (from a new file).
    fn rig(
        ring: usize,
        sink: impl FnMut(std::fs::File) -> Box<dyn Sink> + Send + 'static,
    ) -> (
        ControlLoop,
        Arc<LoopShared>,
        mpsc::Sender<RecorderMsg>,
        Arc<RecorderShared>,
        std::thread::JoinHandle<()>,
    ) {
        let (lp, ends) = crate::control::sim_loop(100_000, ring, 3);
        let (tx, rx) = mpsc::channel();
        let (rec, rshared) = Recorder::new(ends.samples, rx, ends.shared.clone(), 0.02);
        let mut sink = sink;
        let rec = rec.with_sink_factory(Box::new(move |path: &Path| {
            let file = std::fs::OpenOptions::new()
                .write(true)
                .read(true)
                .create_new(true)
                .open(path)?;
            Ok(sink(file))
        }));
        let h = rec.spawn().unwrap();
        (lp, ends.shared, tx, rshared, h)
    }

    fn start_msg(
        path: PathBuf,
    ) -> impl FnOnce(tokio::sync::oneshot::Sender<Result<RecordResult, ErrorBody>>) -> RecorderMsg
    {
        move |reply| RecorderMsg::Start {
            path,
            decimation: 1,
            reply,
        }
    }

    /// `record_stop` on a disk whose sync fails: answered `io` naming the file and the
    /// cause; the recorder goes on and the next recording (a good disk again) works.
    #[test]
    fn a_failed_sync_at_finish_is_an_io_error_and_the_recorder_goes_on() {
        let dir = tempfile::tempdir().unwrap();
        let fail = Arc::new(std::sync::atomic::AtomicBool::new(true));
        let failing = fail.clone();
        let (mut lp, _shared, tx, rshared, h) = rig(4096, move |file| {
            Box::new(Faulty {
                file,
                fail_sync: failing.load(Ordering::SeqCst),
                writes: 0,
                block_write: None,
            })
        });
        ask(&tx, start_msg(dir.path().join("a.mcap"))).unwrap();
        lp.run_ticks(100);
        let e = ask(&tx, |reply| RecorderMsg::Stop { reply }).unwrap_err();
        assert_eq!(e.code, ErrorCode::Io, "{e:?}");
        assert!(e.message.contains("cannot finish recording"), "{e:?}");
        assert!(e.message.contains("a.mcap"), "{e:?}");
        assert!(e.message.contains("Input/output error"), "{e:?}");
        assert!(rshared.path.lock().unwrap().is_none(), "still shown open");
        // Not recording any more: a stop is refused, a start works.
        assert_eq!(
            ask(&tx, |reply| RecorderMsg::Stop { reply })
                .unwrap_err()
                .code,
            ErrorCode::BadRequest
        );
        fail.store(false, Ordering::SeqCst);
        ask(&tx, start_msg(dir.path().join("b.mcap"))).unwrap();
        lp.run_ticks(100);
        let r = ask(&tx, |reply| RecorderMsg::Stop { reply }).unwrap();
        assert_eq!(r.samples_written, 100);
        let bytes = std::fs::read(dir.path().join("b.mcap")).unwrap();
        assert!(mcap::Summary::read(&bytes).unwrap().is_some(), "finished");
        // A failing finish at shutdown does not panic the thread either.
        fail.store(true, Ordering::SeqCst);
        ask(&tx, start_msg(dir.path().join("c.mcap"))).unwrap();
        lp.run_ticks(10);
        tx.send(RecorderMsg::Shutdown).unwrap();
        h.join().expect("the recorder thread ended normally");
    }

    /// A recorder stuck on a slow disk: the control thread goes on, the samples its ring
    /// cannot take are counted as dropped, and `record_stop` reports them — every tick of
    /// the recording is either written or counted dropped.
    #[test]
    fn samples_a_stuck_recorder_cannot_take_are_counted_dropped() {
        const RING: usize = 16;
        let dir = tempfile::tempdir().unwrap();
        let (entered_tx, entered) = mpsc::channel();
        let (release, release_rx) = mpsc::channel();
        let release_rx = Arc::new(Mutex::new(release_rx));
        let (mut lp, shared, tx, _rshared, h) = rig(RING, move |file| {
            // Write 1 is the start of the file (at `record_start`), write 2 the first
            // periodic flush: that one hangs.
            Box::new(Faulty {
                file,
                fail_sync: false,
                writes: 0,
                block_write: Some(Gate {
                    at: 2,
                    entered: entered_tx.clone(),
                    release: release_rx.clone(),
                }),
            })
        });
        ask(&tx, start_msg(dir.path().join("slow.mcap"))).unwrap();
        lp.run_ticks(10);
        entered
            .recv_timeout(Duration::from_secs(20))
            .expect("the recorder reached its flush");
        // Stuck: the ring fills, the rest is dropped.
        lp.run_ticks(1000);
        let dropped = shared.dropped_samples.load(Ordering::Relaxed);
        assert!(
            dropped >= 1000 - RING as u64,
            "{dropped} dropped of 1000 ticks into a ring of {RING}"
        );
        release.send(()).unwrap();
        let r = ask(&tx, |reply| RecorderMsg::Stop { reply }).unwrap();
        assert_eq!(r.dropped_samples, dropped);
        assert_eq!(r.samples_written + r.dropped_samples, 1010, "{r:?}");
        // The file holds exactly the samples written, in order, sequence gaps and all.
        let bytes = std::fs::read(dir.path().join("slow.mcap")).unwrap();
        let samples = mcap::MessageStream::new(&bytes)
            .unwrap()
            .filter(|m| m.as_ref().unwrap().channel.topic == SAMPLE_TOPIC)
            .count() as u64;
        assert_eq!(samples, r.samples_written);
        tx.send(RecorderMsg::Shutdown).unwrap();
        h.join().unwrap();
    }
}
