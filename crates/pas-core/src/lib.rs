//! # pas-core — the paper's control math
//!
//! Pure control math for a two-axis piezo actuated stage (PAS): no I/O, no threads, no clock
//! (time comes in as `dt`), no allocation inside a tick.
//!
//! # Layout
//! - [`types`] — shared vocabulary: axes, [`Mode`], [`Breakdown`], [`Workspace`].

pub mod types;

pub use types::{Axes, Breakdown, Mode, Workspace, AXES};
