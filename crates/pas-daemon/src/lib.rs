//! # pas-daemon — the stand-alone control unit
//!
//! The hard-periodic control thread, the NDJSON/TCP protocol, the control lease and the MCAP
//! recorder. The wire types in [`protocol`] and the blocking [`client`] are also what host
//! programs (`pas-cli`) use, so the two sides cannot drift apart.
//!
//! # Layout
//! - [`protocol`] — hello, requests with typed parameters, responses, events, error codes.
//! - [`client`] — a blocking `std::net` client of the protocol.
//!
//! ```no_run
//! use pas_daemon::client::{Client, ClientOptions};
//! let mut c = Client::connect("127.0.0.1:7700", &ClientOptions::default())?;
//! let status = c.request("status", serde_json::Value::Null)?;
//! println!("{}", status["position_um"]);
//! # Ok::<(), pas_daemon::client::ClientError>(())
//! ```

pub mod client;
pub mod protocol;
