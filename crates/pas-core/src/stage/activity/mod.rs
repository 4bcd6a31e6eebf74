//! What the stage is doing: exactly one [`Activity`] at a time, each a self-contained state
//! machine in its own module.
//!
//! | activity | module | reference | per-axis mode | ends with |
//! | --- | --- | --- | --- | --- |
//! | idle | — | held | the user's | — |
//! | move | [`moving`] | shaped move | the user's | `MoveSettled` |
//! | track | [`tracking`] | approach, then the trajectory | the user's | `TrackDone` |
//! | learn-track (reported as tracking) | [`learning`] | as track, a learned duty correction added | the user's (a PI mode) | `LearnCycle` per period, `TrackDone` |
//! | train | [`training`] | the [`crate::train::Trainer`]'s | `pi` / `lffc-nn` | `TrainDone` |
//! | calibrate | [`calibrating`] | three shaped legs | `pi` | `CalibrationDone` |
//! | identify | [`identifying`] | held, a bounded excitation added to the duty | `pi` | `IdentifyDone` |
//! | wave | [`waving`] | approach, then a waveform per axis on one clock | the user's | `WaveDone` (also when stopped) |
//! | calibrate --hysteresis (reported as calibrating) | [`sweeping`] | ramps through nested loops | `pi` | `HysteresisSwept` |
//! | reference | [`referencing`] | the measured position; the selected axes open loop (`Step::duty`) | the user's | `ReferenceDone` |
//! | scan | [`scanning`] | approach, then the raster | the user's | `ScanLineStart` and `ScanLine` per line, `ScanDone` (also when stopped) |
//! | learn-scan (reported as scanning) | [`scan_learning`] | as scan, frame after frame, a learned duty correction added | the user's (a PI mode) | the scan's per line, `ScanFrame` per frame, `ScanDone` (also when stopped) |
//!
//! The stage advances its activity once per tick, only while the servo is on and no fault
//! is latched (a fault or `Servo(false)` ends the activity first). It hands the activity a
//! [`Ctx`] — what the tick measured and what the stage holds — and gets back a [`Step`]: the
//! reference and target per axis, optionally per-axis modes that override the user's mode,
//! an excitation added to the duty (identification), an event, an LFFC to use from now on,
//! and `end` (the final event) when the activity is
//! over; the stage is then idle. [`Activity::abort`] ends an activity early (`Stop`,
//! `Servo(false)`, a fault, a new activity) and says what to report and whether to hold the
//! measured position instead of the last reference.
//!
//! Whether an activity keeps other commands from running ("busy") is decided in one place,
//! [`super::command::busy`].
//!
//! # Adding an activity (identify, learn-track, reference, scan...)
//! 1. A module here with a `pub struct XActivity` (plain data, no heap: it lives inside the
//!    stage, which must not allocate in a tick), a constructor taking what the command
//!    carries, `advance(&mut self, ctx: &mut Ctx) -> Step`, and unit tests driving `advance`
//!    tick by tick against `testkit::TestPlant` (this module's test plant).
//! 2. A variant of [`Activity`] and of [`ActivityKind`] (its wire name, kebab-case), and the
//!    arms of the `match`es below (the compiler lists them).
//! 3. Its command (a [`super::Command`] variant and [`super::CommandKind`]), its arm in
//!    [`super::command::busy`] and its parameter check in [`super::Stage::validate`], and
//!    the line in [`super::Stage::apply`] that starts it.
//! 4. Its events in [`super::StageEvent`].
//!
//! An activity that starts from a point approaches it with an [`approach::Approach`] (the
//! shaped move track uses) before running.

pub mod approach;
pub mod calibrating;
pub mod identifying;
pub mod learning;
pub mod moving;
pub mod referencing;
pub mod scan_learning;
pub mod scanning;
pub mod sweeping;
pub mod tracking;
pub mod training;
pub mod waving;

#[cfg(test)]
pub(crate) mod testkit;

use super::config::StageConfig;
use super::report::StageEvent;
use crate::compensator::Compensator;
use crate::lffc::LffcConfig;
use crate::types::{Axes, Mode, AXES};
use serde::{Deserialize, Serialize};

pub use approach::Approach;
pub use calibrating::CalibrateActivity;
pub use identifying::{IdentifyActivity, IdentifyConfig, IdentifyConfigError, IdentifyStop};
pub use learning::{LearnActivity, LearnedCorrection};
pub use moving::MoveActivity;
pub use referencing::{ReferenceActivity, ReferenceConfig, ReferenceConfigError};
pub use scan_learning::{LearnedScan, ScanLearnActivity, MAX_SCAN_FRAMES};
pub use scanning::ScanActivity;
pub use sweeping::{SweepActivity, SweepConfig};
pub use tracking::TrackActivity;
pub use training::TrainActivity;
pub use waving::WaveActivity;

/// What the stage is doing, as reported in the status and on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActivityKind {
    /// Holding the reference (or a duty, servo off).
    Idle,
    /// A shaped move.
    Moving,
    /// A trajectory.
    Tracking,
    /// Training the NN.
    Training,
    /// Calibrating the LFFC.
    Calibrating,
    /// Identifying the axes' dynamics.
    Identifying,
    /// Referencing axes (finding the zero of incremental encoders).
    Referencing,
    /// Running a wave.
    Waving,
    /// A raster scan.
    Scanning,
}

impl ActivityKind {
    /// The wire name (as serialized).
    pub const fn as_str(self) -> &'static str {
        match self {
            ActivityKind::Idle => "idle",
            ActivityKind::Moving => "moving",
            ActivityKind::Tracking => "tracking",
            ActivityKind::Training => "training",
            ActivityKind::Calibrating => "calibrating",
            ActivityKind::Identifying => "identifying",
            ActivityKind::Referencing => "referencing",
            ActivityKind::Waving => "waving",
            ActivityKind::Scanning => "scanning",
        }
    }
}

impl std::fmt::Display for ActivityKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What an activity sees in a tick.
#[derive(Debug)]
pub struct Ctx<'a> {
    /// The stage configuration.
    pub cfg: &'a StageConfig,
    /// The settle clock per axis, updated this tick with the position and the previous
    /// tick's target (the on-target rule; a move's settle time).
    pub settle: Axes<super::settle::SettleClock>,
    /// The plant's position resolution, µm per count.
    pub resolution_um: f64,
    /// Tick period, s.
    pub dt_s: f64,
    /// Position measured this tick, µm.
    pub position_um: Axes<f64>,
    /// The reference of the previous tick, µm.
    pub reference_um: Axes<f64>,
    /// The target of the previous tick, µm.
    pub target_um: Axes<f64>,
    /// Normalized turning values fed to the NN.
    pub turning_n: Axes<f64>,
    /// The duty written on the previous tick.
    pub duty: Axes<f64>,
    /// The feedback (PI output after the notch) of the previous tick, duty.
    pub feedback_duty: Axes<f64>,
    /// The PI's integral term after the previous tick, duty (what it holds at rest).
    pub integral_duty: Axes<f64>,
    /// The LFFC in use.
    pub lffc: Axes<LffcConfig>,
    /// The plant's safe duty per axis.
    pub safe_duty: Axes<f64>,
    /// The NN compensator (the training updates it).
    pub comp: &'a mut Compensator,
    /// The hysteresis sweep's record (the sweep fills it).
    pub sweep: &'a mut crate::hysteresis::SweepRecord,
}

/// What an activity asks of the stage this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// Reference per axis, µm.
    pub reference_um: Axes<f64>,
    /// Velocity of the reference per axis, µm/s: the stage leads the feedforward by
    /// `driver_lag_s · velocity` (0 from [`Step::follow`]: no lead).
    pub velocity_um_per_s: Axes<f64>,
    /// Final target per axis, µm (status and on-target).
    pub target_um: Axes<f64>,
    /// Per-axis mode overriding the user's (`None`: the user's mode).
    pub modes: Option<Axes<Mode>>,
    /// An event to report.
    pub event: Option<StageEvent>,
    /// An LFFC to use from now on (calibration).
    pub lffc: Option<Axes<LffcConfig>>,
    /// Duty added to the controller's output before the limiter, per axis (identification's
    /// excitation; 0 otherwise).
    pub excitation_duty: Axes<f64>,
    /// Duty added to the PI's integral this tick, per axis (0: none): a learned correction
    /// that just took over part of what the integral held moves it out, so the duty does not
    /// step.
    pub integral_shift_duty: Axes<f64>,
    /// Per axis, a duty to write open loop this tick instead of the controller's output
    /// (referencing; `None`: the controller runs). The duty still passes the limiter, and the
    /// controller engages bumplessly when the axis goes back to closed loop.
    pub duty: Axes<Option<f64>>,
    /// Per axis, a shift added to the measured position from this tick on (referencing: the
    /// encoder zeroed); the axis then counts as referenced.
    pub reference_shift_um: Axes<Option<f64>>,
    /// The activity is over: its final event. The stage is idle from the next tick.
    pub end: Option<StageEvent>,
}

impl Step {
    /// Follow `reference_um` towards `target_um` in the user's mode, nothing to report.
    pub fn follow(reference_um: Axes<f64>, target_um: Axes<f64>) -> Step {
        Step {
            reference_um,
            velocity_um_per_s: [0.0; crate::types::AXES],
            target_um,
            modes: None,
            event: None,
            lffc: None,
            excitation_duty: [0.0; AXES],
            integral_shift_duty: [0.0; AXES],
            duty: [None; AXES],
            reference_shift_um: [None; AXES],
            end: None,
        }
    }
}

/// What ending an activity early leaves behind.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aborted {
    /// The event to report (a training reports `TrainDone` with `requested`).
    pub event: Option<StageEvent>,
    /// Hold the measured position rather than the last reference (an activity whose axes ran
    /// open loop: its reference may be far from where the stage is).
    pub hold_position: bool,
}

/// The activity in progress. Each variant owns all of its state.
// The training carries its fixed training set inline: boxing it would allocate when a
// training starts inside a tick.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum Activity {
    /// Holding the reference.
    Idle,
    /// A shaped move.
    Move(MoveActivity),
    /// A trajectory.
    Track(TrackActivity),
    /// A trajectory with a learned correction (reported as tracking: it is busy and ends the
    /// same way).
    Learn(LearnActivity),
    /// NN training.
    Train(TrainActivity),
    /// LFFC calibration.
    Calibrate(CalibrateActivity),
    /// Identification.
    Identify(IdentifyActivity),
    /// Referencing.
    Reference(ReferenceActivity),
    /// A wave (its tables inline).
    Wave(WaveActivity),
    /// A raster scan.
    Scan(ScanActivity),
    /// A learning scan.
    LearnScan(ScanLearnActivity),
    /// The hysteresis sweep (reported as calibrating).
    Sweep(SweepActivity),
}

impl Activity {
    /// What it is.
    pub fn kind(&self) -> ActivityKind {
        match self {
            Activity::Idle => ActivityKind::Idle,
            Activity::Move(_) => ActivityKind::Moving,
            Activity::Track(_) | Activity::Learn(_) => ActivityKind::Tracking,
            Activity::Train(_) => ActivityKind::Training,
            Activity::Calibrate(_) | Activity::Sweep(_) => ActivityKind::Calibrating,
            Activity::Identify(_) => ActivityKind::Identifying,
            Activity::Reference(_) => ActivityKind::Referencing,
            Activity::Wave(_) => ActivityKind::Waving,
            Activity::Scan(_) | Activity::LearnScan(_) => ActivityKind::Scanning,
        }
    }

    /// One tick (servo on, no fault).
    pub fn advance(&mut self, ctx: &mut Ctx) -> Step {
        match self {
            Activity::Idle => Step::follow(ctx.reference_um, ctx.target_um),
            Activity::Move(a) => a.advance(ctx),
            Activity::Track(a) => a.advance(ctx),
            Activity::Learn(a) => a.advance(ctx),
            Activity::Train(a) => a.advance(ctx),
            Activity::Calibrate(a) => a.advance(ctx),
            Activity::Identify(a) => a.advance(ctx),
            Activity::Reference(a) => a.advance(ctx),
            Activity::Wave(a) => a.advance(ctx),
            Activity::Scan(a) => a.advance(ctx),
            Activity::LearnScan(a) => a.advance(ctx),
            Activity::Sweep(a) => a.advance(ctx),
        }
    }

    /// Whether the reference of `axis` has come to rest (a move's profile is done; every
    /// other activity counts as at rest, so that on-target is judged on the position alone).
    pub fn at_rest(&self, axis: usize) -> bool {
        match self {
            Activity::Move(a) => a.at_rest(axis),
            _ => true,
        }
    }

    /// Ends the activity now.
    pub fn abort(&self) -> Aborted {
        match self {
            Activity::Train(a) => a.abort(),
            Activity::Reference(a) => a.abort(),
            Activity::Wave(a) => a.abort(),
            Activity::Scan(a) => a.abort(),
            Activity::LearnScan(a) => a.abort(),
            Activity::Idle
            | Activity::Move(_)
            | Activity::Track(_)
            | Activity::Learn(_)
            | Activity::Calibrate(_)
            | Activity::Identify(_)
            | Activity::Sweep(_) => Aborted {
                event: None,
                hold_position: false,
            },
        }
    }
}
