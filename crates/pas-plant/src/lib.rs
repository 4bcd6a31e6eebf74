//! # pas-plant — the plant backends
//!
//! The [`Plant`] trait is what the control loop talks to, once per tick: read both axes'
//! positions (µm, from encoder counts), write both axes' duties (0..1). Two backends implement
//! it: the simulated stage and the real device I/O.
//!
//! # Layout
//! - [`plant`] — the [`Plant`] trait and its error type [`PlantError`] with a matchable
//!   [`PlantErrorKind`].
//! - [`sim`] — the simulated stage.
//! - [`device`] — Linux sysfs PWM + counter device backend.

pub mod calibration;
pub mod device;
pub mod plant;
pub mod sim;

pub use plant::{Plant, PlantError, PlantErrorKind};
