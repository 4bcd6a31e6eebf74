//! # pas-core — the paper's control math
//!
//! Pure control math for a two-axis piezo actuated stage (PAS): no I/O, no threads, no clock
//! (time comes in as `dt`), no allocation inside a tick.
//!
//! # Layout
//! - [`types`] — shared vocabulary: axes, [`Mode`], [`Breakdown`], [`Workspace`].
//! - [`lffc`] — linear feedforward, eqs (1)–(2).
//! - [`nn`] — the NN of eqs (5)–(15) and its BPG update.
//! - [`compensator`] — NN feedforward for both axes (two networks or one).
//! - [`turning`] — turning-value tracker.
//! - [`pi`] — PI feedback with anti-windup.
//! - [`gain_schedule`] — the PI's gains scaled by the plant's local slope (from the
//!   hysteresis model), so that the loop gain is that of the steep ridge everywhere.
//! - [`model_feedback`] — the PI in position units through the hysteresis model's inverse
//!   (feedback linearized by the model), as fast on the flat part of the curve as on the ridge.
//! - [`limiter`] — output limiter.
//! - [`setpoint`] — move profiles and trajectories.
//! - [`wave`] — the wave generator's waveforms (sine, triangle, square with shaped edges, a
//!   table of points), their limits check and timing.
//! - [`raster`] — raster scans: the path, its timing, lines and validation.
//! - [`shaper`] — input shapers (ZV / ZVD / EI) of moves, the servo output's notch, and
//!   their configuration [`shaper::ShapingConfig`].
//! - [`controller`] — per-axis controller by mode.
//! - [`ilc`] — iterative learning control: the per-phase duty correction of a repeated
//!   trajectory, refined from the feedback after every period.
//! - [`train`] — the training state machine.
//! - [`weights`] — the weights file.
//! - [`hysteresis`] — the identified inverse hysteresis model of `pi-pim` (a modified
//!   Prandtl–Ishlinskii model per axis), its sweep record and its constrained fit.
//! - [`identify`] — what the `identify` activity measured turned into a model (gain, driver
//!   lag, lowest mode), PI gains and a plausibility verdict.
//! - [`lsq`] — linear least squares (SVD; with box bounds) for offline identification fits.
//! - [`stage`] — the two-axis stage controller run by the daemon and the experiments: the
//!   tick and the [`stage::PlantFacts`] it takes from the plant; [`stage::command`] (commands
//!   and their admission), [`stage::config`], [`stage::report`] (faults, events, samples,
//!   status), [`stage::activity`] (one self-contained state machine per activity).
//! - [`runner`] — the closed loop read → tick → write, for the experiments, examples and tests.
//! - [`rng`] — the one deterministic PRNG.

pub mod compensator;
pub mod controller;
pub mod gain_schedule;
pub mod hysteresis;
pub mod identify;
pub mod ilc;
pub mod lffc;
pub mod limiter;
pub mod lsq;
pub mod model_feedback;
pub mod nn;
pub mod pi;
pub mod raster;
pub mod rng;
pub mod runner;
pub mod setpoint;
pub mod shaper;
pub mod stage;
pub mod state_nn;
pub mod train;
pub mod turning;
pub mod types;
pub mod wave;
pub mod weights;

pub use types::{Axes, Breakdown, Mode, Workspace, AXES};
