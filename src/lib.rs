//! # pas — umbrella package
//!
//! Re-exports the workspace crates so that the end-to-end tests in `tests/` and the criterion
//! benchmarks in `benches/` build from the workspace root.
//!
//! # Layout
//! - [`core`] — `pas-core`: the paper's control math (LFFC, NN, PI, turning values, setpoints,
//!   training, weights file).
//! - [`plant`] — `pas-plant`: the `Plant` trait, the simulated stage and the device backend.
//! - [`protocol`] — `pas-protocol`: the wire types and the blocking client.
//! - [`daemon`] — `pas-daemon`: control thread, TCP server, recording.
//! - [`cli`] — `pas-cli`: the host command line.

pub use pas_cli as cli;
pub use pas_core as core;
pub use pas_daemon as daemon;
pub use pas_plant as plant;
pub use pas_protocol as protocol;
