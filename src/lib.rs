//! # pas — umbrella package
//!
//! Re-exports the workspace crates so that the end-to-end tests in `tests/` and the criterion
//! benchmarks in `benches/` build from the workspace root.
//!
//! # Layout
//! - [`core`] — `pas-core`: the paper's control math (LFFC, NN, PI, turning values, setpoints,
//!   training, weights file).
//! - [`plant`] — `pas-plant`: the `Plant` trait, the simulated stage and the device backend.
//! - [`daemon`] — `pas-daemon`: control thread, TCP protocol, recording.
//! - [`cli`] — `pas-cli`: the host command line.

pub use pas_cli as cli;
pub use pas_core as core;
pub use pas_daemon as daemon;
pub use pas_plant as plant;
