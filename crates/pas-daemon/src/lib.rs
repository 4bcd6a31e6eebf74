//! # pas-daemon — the stand-alone control unit
//!
//! The hard-periodic control thread, the NDJSON/TCP server, the control lease and the MCAP
//! recorder. The wire types and the blocking client are the `pas-protocol` crate, which host
//! programs (`pas-cli`) use too, so the two sides cannot drift apart; [`wire`] converts the
//! stage's types into them.
//!
//! # Layout
//! - [`auth`] — token check (constant time), per-address failure delays, pre-auth parsing.
//! - [`bridge`] — the thread between client tasks and the control rings: replies, events
//!   and snapshots reach the server (and the recorder) in tick order.
//! - [`config`] — TOML configuration, command-line flags, start-up checks.
//! - [`control`] — the control thread: absolute deadlines, the tick, lateness, skipping.
//! - [`recorder`] — the recorder thread writing MCAP (samples and events).
//! - [`recordings`] — `record_list`, `record_fetch` (chunks), `record_delete`.
//! - [`stream`] — the live sample stream: its ring, the streamer thread, `samples` events.
//! - [`chunk_file`] — the recorder's file: each flush on disk whole, with a provisional end.
//! - [`ring`] — wait-free fixed-capacity SPSC ring over `rtrb` (commands in; replies,
//!   events, samples out; compensators by value both ways).
//! - [`triple`] — triple buffer for the state snapshot the control thread publishes.
//! - [`daemon`] — assembly and life cycle: threads, server, signals, shutdown order.
//! - [`notify`] — systemd `sd_notify` (READY, WATCHDOG) over `$NOTIFY_SOCKET`.
//! - [`identify`] — `identify`'s wire forms and its applied result in the state directory.
//! - [`params`] — `param_list`/`param_get`/`param_set`/`param_save` and the saved
//!   parameters in the state directory, applied at start.
//! - [`histogram`] — lock-free lateness histogram and loop counters.
//! - [`loop_window`] — the loop timing `status` reports, since start and over the last 10 s.
//! - [`scan`] — `scan`: the raster to the stage, its per-line events collected into the
//!   answer.
//! - [`server`] — the server's shared state and its commands (what each request does, how
//!   waits end).
//! - [`session`] — the TCP connections: accept, framing, auth, lease, ordered answers, events.
//! - [`state`] — atomic writes into the state directory (saved weights).
//! - [`rt`] — monotonic clock, absolute sleeps, SCHED_FIFO / affinity / mlockall / slack.
//! - [`waits`] — what ends a waiting command early: shutdown, disconnect, a later stop.
//! - [`wire`] — stage types to and from their `pas-protocol` forms; stage errors to codes.
//!
//! ```no_run
//! use pas_protocol::client::{Client, ClientOptions};
//! let mut c = Client::connect(pas_protocol::DEFAULT_ADDR, &ClientOptions::default())?;
//! let status = c.status()?;
//! println!("{:?} µm, {:?}", status.position_um, status.activity);
//! # Ok::<(), pas_protocol::client::ClientError>(())
//! ```

pub mod auth;
pub mod bridge;
pub mod chunk_file;
pub mod config;
pub mod control;
pub mod daemon;
pub mod histogram;
pub mod hysteresis;
pub mod identify;
pub mod loop_window;
pub mod notify;
pub mod params;
pub mod recorder;
pub mod recordings;
pub mod ring;
pub mod rt;
pub mod scan;
pub mod server;
pub mod session;
pub mod state;
pub mod state_nn;
pub mod stream;
pub mod triple;
pub mod waits;
pub mod wire;
