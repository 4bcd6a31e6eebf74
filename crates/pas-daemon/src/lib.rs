//! # pas-daemon — the stand-alone control unit
//!
//! The hard-periodic control thread, the NDJSON/TCP protocol, the control lease and the MCAP
//! recorder. The wire types in [`protocol`] and the blocking [`client`] are also what host
//! programs (`pas-cli`) use, so the two sides cannot drift apart.
//!
//! # Layout
//! - [`protocol`] — hello, requests with typed parameters, responses, events, error codes.
//! - [`bridge`] — the thread between client tasks and the control rings.
//! - [`client`] — a blocking `std::net` client of the protocol.
//! - [`config`] — TOML configuration, command-line flags, start-up checks.
//! - [`control`] — the control thread: absolute deadlines, the tick, lateness, skipping.
//! - [`recorder`] — the recorder thread writing MCAP (samples and events).
//! - [`ring`] — lock-free fixed-capacity SPSC ring (commands in, samples/events out).
//! - [`triple`] — triple buffer for the state snapshot the control thread publishes.
//! - [`daemon`] — assembly and life cycle: threads, server, signals, shutdown order.
//! - [`notify`] — systemd `sd_notify` (READY, WATCHDOG) over `$NOTIFY_SOCKET`.
//! - [`histogram`] — lock-free lateness histogram and loop counters.
//! - [`server`] — the server's shared state and its commands (what each request does, how
//!   waits end).
//! - [`session`] — the TCP connections: accept, framing, auth, lease, ordered answers, events.
//! - [`state`] — atomic writes into the state directory (saved weights).
//! - [`rt`] — monotonic clock, absolute sleeps, SCHED_FIFO / affinity / mlockall / slack.
//!
//! ```no_run
//! use pas_daemon::client::{Client, ClientOptions};
//! let mut c = Client::connect("127.0.0.1:7700", &ClientOptions::default())?;
//! let status = c.request("status", serde_json::Value::Null)?;
//! println!("{}", status["position_um"]);
//! # Ok::<(), pas_daemon::client::ClientError>(())
//! ```

pub mod bridge;
pub mod client;
pub mod config;
pub mod control;
pub mod daemon;
pub mod histogram;
pub mod notify;
pub mod protocol;
pub mod recorder;
pub mod ring;
pub mod rt;
pub mod server;
pub mod session;
pub mod state;
pub mod triple;
