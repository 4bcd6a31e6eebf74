//! The two-axis stage controller that the daemon's control thread and the experiments run.
//!
//! [`Stage`] owns everything the control thread does between "read plant" and "write plant":
//! command validation and handling, encoder-fault detection, setpoints (shaped moves,
//! trajectories), the turning-value trackers, the NN compensator, the controllers of both
//! axes and the output limiter, the training and the LFFC calibration procedures. It is plain
//! data and math: no I/O, no clock (time comes in as `dt_s`), no allocation in
//! [`Stage::tick`] (except handing out a weights snapshot, see below).
//!
//! # Tick
//! 1. Check the measurement: a read failure (`None`), a non-finite value, or a jump faster
//!    than `encoder_max_speed_um_per_s` (plus two counts for quantization and noise) latches a
//!    [`FaultKind`].
//! 2. Update the turning-value trackers with the valid position.
//! 3. Reference and per-axis mode from the activity: hold, shaped move, trajectory,
//!    training ([`Trainer`] decides: `Approach` = mode `pi`, `Step` = mode `lffc-nn`) or
//!    calibration (mode `pi`).
//! 4. NN feedforward (both axes, one call) when a mode uses it.
//! 5. Per axis [`AxisController`]: LFFC + NN + PI, limiter. A mode switch engages the PI
//!    bumplessly; a switch from closed loop to an open-loop feedforward mode blends the
//!    duty over `mode_blend_s` (a raised cosine) instead of stepping it.
//!
//! # Commands and validation
//! [`Stage::validate`] is a pure check; [`Stage::apply`] re-checks and then acts. The rules:
//! - A latched fault refuses everything (`fault`) but `Reset`, `Stop`, `Servo(false)`,
//!   `StopTraining`, `SnapshotWeights` and `Fault`.
//! - While training or calibrating the stage is `busy` for everything but those same
//!   commands; while a trajectory runs, `Move`, `Drive`, `Track`, `SetMode`, `Calibrate`,
//!   `StartTraining` and `LoadWeights` are `busy` (stop it first).
//! - `Move`/`Track` outside the workspace → `out_of_range`, nothing moves; non-finite
//!   numbers → `bad_request`. `Drive` duties must be finite (`bad_request`) and in [0, 1]
//!   (`out_of_range`).
//! - `SetMode(lffc-nn | pi-nn)` while the compensator is untrained → `not_trained` (an
//!   untrained NN outputs 0, so such a mode would silently be `lffc` / `pi-lffc`).
//! - `Move`, `Track`, `StartTraining` and `Calibrate` switch the servo on (bumpless) if it is
//!   off; `Move` and `Track` are refused in mode `open` (no reference to follow).
//! - A `Move` during a move re-plans from the current reference at rest (the profile is
//!   rest-to-rest; the velocity jumps to 0 there). `Stop` freezes the reference where it is.
//!
//! # Faults and the safe state
//! A fault switches the servo off, aborts the activity (training ends with `requested`)
//! and then ramps the duty from its last value to `safe_duty` (default 0.5 = 0 V on the
//! bridge driver) at `safe_ramp_duty_per_s` (default 0.5 duty/s): the actuator is relieved
//! without the violent jump a direct write of the safe duty would be (on the steep part of
//! the hysteresis 0.1 duty is ~20 µm, and a step rings the flexure). The fault stays latched,
//! reported in every [`Sample`] and in [`StageStatus`], until `Reset`; after `Reset` the
//! servo is still off, a ramp to the safe duty still under way goes on, and the duty then
//! holds.
//!
//! # Weights
//! `LoadWeights(box)` swaps the boxed compensator in; the old one leaves in that same box in
//! the next [`Tick::weights`], so the caller frees it outside the control thread.
//! `SnapshotWeights` copies the compensator into the stage's spare box (allocated in
//! [`Stage::new`]), so the tick does not allocate; the caller gives a box back with
//! `SpareWeights` once it has used the snapshot (or freed an old compensator's box). Only
//! a snapshot while the stage holds no spare allocates a box.
//!
//! # Calibration (the LFFC boundary pairs, paper section 2)
//! Both axes at once, mode `pi`, each leg a shaped move. The LFFC is the chord of the minor
//! loop between the two boundaries (the paper's Fig. 5 loop, 2 ↔ 16 µm): first to `b_max`
//! (this makes `b_max` the upper turning value), then down to `b_min` — approached from
//! above, on the branch that comes from `b_max` — settle `settle_s`, average the duty over
//! `average_s` → `dv_min`; then up to `b_max` — approached from below, on the branch from
//! `b_min` — settle, average → `dv_max`. By return-point memory the loop closes, so the pair
//! is the same whatever the history before the procedure. The new LFFC is used from then on
//! and reported in [`StageEvent::CalibrationDone`]. A result is reported but not used
//! (`applied: false`) when a boundary was not held within `calibrate.reach_tolerance_um`
//! while averaging (a stroke too short or a saturated driver would otherwise measure the
//! duty limit) or a line is invalid.
//!
//! # Default PI gains
//! See [`crate::pi::PiConfig::default`].

// Per-axis index loops read like the paper's per-DOF equations.
#![allow(clippy::needless_range_loop)]

use crate::compensator::{Compensator, NnConfig};
use crate::controller::AxisController;
use crate::lffc::LffcConfig;
use crate::limiter::LimiterConfig;
use crate::pi::PiConfig;
use crate::setpoint::{ErrorStats, MovePlan, ProfileConfig, TrajectoryError, TrajectoryRun};
use crate::train::{TrainConfig, TrainPhase, TrainProgress, TrainStopReason, Trainer};
use crate::turning::{TurningConfig, TurningTracker, ENCODER_COUNT_UM};
use crate::types::{Axes, Mode, Workspace, AXES};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

pub use crate::setpoint::Trajectory;

/// Settings of the LFFC calibration procedure.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrateConfig {
    /// Settle time at each boundary before averaging, s.
    pub settle_s: f64,
    /// Averaging window of the duty at each boundary, s.
    pub average_s: f64,
    /// Largest |reference − position| allowed during the averaging window, µm. A boundary
    /// the servo did not hold (a stroke too short, a saturated driver) would measure the
    /// duty limit instead of the boundary's duty; such a calibration is not applied.
    pub reach_tolerance_um: f64,
}

impl Default for CalibrateConfig {
    /// 0.5 s settle (the PI settles in ~0.1–0.2 s; creep is then slow), 0.2 s average (2000
    /// samples at 10 kHz).
    fn default() -> Self {
        CalibrateConfig {
            settle_s: 0.5,
            average_s: 0.2,
            // Eight encoder counts: well above noise, far below a missed boundary.
            reach_tolerance_um: 0.5,
        }
    }
}

/// Configuration of the stage. Every field has a default, so an empty TOML table is valid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StageConfig {
    /// Positions `Move` and `Track` accept.
    pub workspace: Workspace,
    /// LFFC boundary pairs per axis (eqs 1–2).
    pub lffc: Axes<LffcConfig>,
    /// PI gains per axis (the same gains serve `pi`, `pi-lffc` and `pi-nn`).
    pub pi: Axes<PiConfig>,
    /// Output limiter.
    pub limiter: LimiterConfig,
    /// Shaping of moves and trajectories.
    pub profile: ProfileConfig,
    /// Turning-value tracker.
    pub turning: TurningConfig,
    /// NN feedforward.
    pub nn: NnConfig,
    /// Training procedure.
    pub train: TrainConfig,
    /// LFFC calibration procedure.
    pub calibrate: CalibrateConfig,
    /// Mode at start. `lffc-nn` / `pi-nn` start as `lffc` / `pi-lffc` (the NN is untrained
    /// until weights are loaded).
    pub mode: Mode,
    /// Duty the plant is assumed to hold at start (the simulator starts at duty 0).
    pub initial_duty: f64,
    /// At start, ramp from `initial_duty` to `safe_duty` at `safe_ramp_duty_per_s` (servo
    /// off). Default true: duty 0 is the actuator's negative limit (−100 V); from there the
    /// first closed-loop move has to climb the flat start of the hysteresis branch, winds up
    /// the integral and overshoots by µm. `false` holds `initial_duty`.
    pub start_in_safe_state: bool,
    /// Fastest motion the encoder can follow, µm/s (the paper: 6.1 mm/s at 100 kHz
    /// sampling); a faster apparent jump between two ticks is an encoder fault.
    pub encoder_max_speed_um_per_s: f64,
    /// Duty of the safe state (0.5 = 0 V on the bridge driver).
    pub safe_duty: f64,
    /// Rate of the ramp to `safe_duty` after a fault, duty per second.
    pub safe_ramp_duty_per_s: f64,
    /// Rate at which a `Drive` duty is approached, duty per second (a duty step rings the
    /// flexure and on the steep part moves the stage faster than the encoder follows).
    pub drive_ramp_duty_per_s: f64,
    /// Blend time of a switch from closed loop to an open-loop feedforward mode, s.
    pub mode_blend_s: f64,
    /// |target − act| within which an axis is on target, µm.
    pub on_target_tolerance_um: f64,
    /// How long all axes must stay on target after a move for `MoveSettled`, s.
    pub settle_hold_s: f64,
}

impl Default for StageConfig {
    fn default() -> Self {
        StageConfig {
            workspace: Workspace::default(),
            lffc: crate::lffc::DEFAULT_AXES,
            pi: [PiConfig::default(); AXES],
            limiter: LimiterConfig::default(),
            profile: ProfileConfig::default(),
            turning: TurningConfig::default(),
            nn: NnConfig::default(),
            train: TrainConfig::default(),
            calibrate: CalibrateConfig::default(),
            mode: Mode::PiLffc,
            initial_duty: 0.0,
            start_in_safe_state: true,
            encoder_max_speed_um_per_s: 6100.0,
            safe_duty: 0.5,
            safe_ramp_duty_per_s: 0.5,
            drive_ramp_duty_per_s: 2.0,
            mode_blend_s: 0.02,
            on_target_tolerance_um: 2.0 * ENCODER_COUNT_UM,
            settle_hold_s: 0.01,
        }
    }
}

impl StageConfig {
    /// Checks every field; `Err` names the offending one.
    pub fn validate(&self) -> Result<(), String> {
        for axis in 0..AXES {
            let (lo, hi) = (self.workspace.min_um[axis], self.workspace.max_um[axis]);
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(format!(
                    "workspace axis {axis}: need finite min_um < max_um"
                ));
            }
            self.lffc[axis]
                .validate()
                .map_err(|e| format!("lffc axis {axis}: {e}"))?;
            self.pi[axis]
                .validate()
                .map_err(|e| format!("pi axis {axis}: {e}"))?;
        }
        self.limiter
            .validate()
            .map_err(|e| format!("limiter: {e}"))?;
        self.profile
            .validate()
            .map_err(|e| format!("profile: {e}"))?;
        self.turning
            .validate()
            .map_err(|e| format!("turning: {e}"))?;
        self.nn.validate()?;
        self.train.validate()?;
        let c = &self.calibrate;
        for (name, v) in [
            ("calibrate.settle_s", c.settle_s),
            ("calibrate.average_s", c.average_s),
            ("calibrate.reach_tolerance_um", c.reach_tolerance_um),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("{name} must be finite and >= 0, got {v}"));
            }
        }
        for (name, v) in [
            ("initial_duty", self.initial_duty),
            ("safe_duty", self.safe_duty),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(format!("{name} must be in [0, 1], got {v}"));
            }
        }
        for (name, v) in [
            (
                "encoder_max_speed_um_per_s",
                self.encoder_max_speed_um_per_s,
            ),
            ("safe_ramp_duty_per_s", self.safe_ramp_duty_per_s),
            ("drive_ramp_duty_per_s", self.drive_ramp_duty_per_s),
            ("on_target_tolerance_um", self.on_target_tolerance_um),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} must be finite and > 0, got {v}"));
            }
        }
        for (name, v) in [
            ("mode_blend_s", self.mode_blend_s),
            ("settle_hold_s", self.settle_hold_s),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("{name} must be finite and >= 0, got {v}"));
            }
        }
        Ok(())
    }
}

/// A command to the stage. No heap except the compensator a `LoadWeights` carries.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// Shaped move to an absolute target; `None` leaves that axis where it is.
    Move {
        /// Target per axis, µm.
        target_um: Axes<Option<f64>>,
    },
    /// Open-loop duties (approached at `drive_ramp_duty_per_s`); switches the servo off.
    Drive {
        /// Duty per axis, 0..1.
        duty: Axes<f64>,
    },
    /// Controller mode of both axes.
    SetMode(Mode),
    /// Servo on (closed loop in the current mode, bumpless) or off (hold the last duty).
    Servo(bool),
    /// Abort any move, trajectory or calibration, stop a training, hold where the stage is.
    Stop,
    /// Clear a latched fault (the servo stays off).
    Reset,
    /// Run a trajectory; `TrackDone` reports its errors.
    Track(Trajectory),
    /// Train the NN on the given axes for at most `budget_s` seconds of tick time.
    StartTraining {
        /// Axes to train.
        axes: Axes<bool>,
        /// Time budget, s.
        budget_s: f64,
    },
    /// Stop a training (the weights learned so far stay).
    StopTraining,
    /// Measure the LFFC boundary pairs on the plant.
    Calibrate,
    /// Use these weights; the old compensator comes back in [`Tick::weights`].
    LoadWeights(Box<Compensator>),
    /// Hand a copy of the compensator out in [`Tick::weights`].
    SnapshotWeights,
    /// Give the stage a box for its next `SnapshotWeights` (typically the box a snapshot or
    /// a `LoadWeights` handed out), so that snapshots never allocate. Refused, and handed
    /// back whole, while the stage already holds one.
    SpareWeights(Box<Compensator>),
    /// Fault reported by the caller (e.g. missed deadlines).
    Fault(FaultKind),
}

/// Why a command was refused. [`CommandError::code`] gives the protocol's error code.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum CommandError {
    /// A target outside the workspace (or a duty outside [0, 1]).
    #[error("{0}")]
    OutOfRange(&'static str),
    /// A malformed parameter (non-finite number, nothing to do, wrong mode, ...).
    #[error("{0}")]
    BadRequest(&'static str),
    /// The stage is busy (training, calibrating, tracking).
    #[error("{0}")]
    Busy(&'static str),
    /// A fault is latched; `Reset` first.
    #[error("fault latched ({0}); send reset first")]
    Fault(FaultKind),
    /// The NN is untrained.
    #[error("{0}")]
    NotTrained(&'static str),
}

impl CommandError {
    /// The protocol's stable error code.
    pub const fn code(&self) -> &'static str {
        match self {
            CommandError::OutOfRange(_) => "out_of_range",
            CommandError::BadRequest(_) => "bad_request",
            CommandError::Busy(_) => "busy",
            CommandError::Fault(_) => "fault",
            CommandError::NotTrained(_) => "not_trained",
        }
    }
}

/// A latched fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FaultKind {
    /// The plant could not read the encoders.
    EncoderRead,
    /// An encoder reported a non-finite position.
    EncoderNonFinite,
    /// An encoder jumped faster than `encoder_max_speed_um_per_s`.
    EncoderJump,
    /// The controller computed a non-finite duty.
    OutputNonFinite,
    /// The control loop missed too many deadlines.
    MissedDeadlines,
    /// Writing the duties failed.
    PlantWrite,
}

impl FaultKind {
    /// Stable name (as serialized).
    pub const fn as_str(self) -> &'static str {
        match self {
            FaultKind::EncoderRead => "encoder_read",
            FaultKind::EncoderNonFinite => "encoder_non_finite",
            FaultKind::EncoderJump => "encoder_jump",
            FaultKind::OutputNonFinite => "output_non_finite",
            FaultKind::MissedDeadlines => "missed_deadlines",
            FaultKind::PlantWrite => "plant_write",
        }
    }
}

impl std::fmt::Display for FaultKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Something that happened in a tick.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StageEvent {
    /// All axes of the last `Move` are on target (for `settle_hold_s`).
    MoveSettled,
    /// A trajectory finished (errors over its measured window).
    TrackDone {
        /// Max |ref − act| per axis, µm.
        max_error_um: Axes<f64>,
        /// RMS of ref − act per axis, µm.
        rms_error_um: Axes<f64>,
    },
    /// An SSE report of the training (eqs 18–19).
    TrainProgress(TrainProgress),
    /// Training ended.
    TrainDone {
        /// Why.
        reason: TrainStopReason,
        /// The last reported SSE per axis.
        sse: Axes<f64>,
    },
    /// Calibration finished; the LFFC was updated if `applied`.
    CalibrationDone {
        /// The measured boundary pairs.
        lffc: Axes<LffcConfig>,
        /// Whether the measurement was used: every boundary held within
        /// `calibrate.reach_tolerance_um` and both lines valid. Otherwise the LFFC in use
        /// stays.
        applied: bool,
        /// Largest |reference − position| while averaging at the boundaries, per axis, µm.
        max_error_um: Axes<f64>,
    },
    /// A fault was latched.
    Fault(FaultKind),
    /// The mode changed.
    ModeChanged(Mode),
}

/// The per-tick recording record. Field names are a contract with the recorder and the plot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Sample {
    /// Stage time, s (sum of the `dt_s` of all ticks).
    pub t_s: f64,
    /// Reference per axis, µm.
    pub reference_um: Axes<f64>,
    /// Measured position per axis, µm (the last valid one after a read failure).
    pub position_um: Axes<f64>,
    /// Duty written per axis.
    pub duty: Axes<f64>,
    /// LFFC term per axis.
    pub lffc: Axes<f64>,
    /// NN term per axis.
    pub nn: Axes<f64>,
    /// P term per axis.
    pub p: Axes<f64>,
    /// I term per axis.
    pub i: Axes<f64>,
    /// Current turning value per axis, µm.
    pub turning_um: Axes<f64>,
    /// Mode selected by the user.
    pub mode: Mode,
    /// Servo on.
    pub servo: bool,
    /// Training running.
    pub training: bool,
    /// Latched fault, if any.
    pub fault: Option<FaultKind>,
}

/// What one tick produced.
#[derive(Debug)]
pub struct Tick {
    /// Duties to write, finite and in [0, 1].
    pub duty: Axes<f64>,
    /// The recording record.
    pub sample: Sample,
    /// An event, if one happened (several in one tick come out on consecutive ticks).
    pub event: Option<StageEvent>,
    /// A compensator leaving the stage: the one replaced by `LoadWeights`, or a snapshot.
    pub weights: Option<Box<Compensator>>,
}

/// What the stage is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Activity {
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
}

/// A snapshot of the stage state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StageStatus {
    /// Last measured position, µm.
    pub position_um: Axes<f64>,
    /// Reference, µm.
    pub reference_um: Axes<f64>,
    /// Final target of the current move (the reference when holding), µm.
    pub target_um: Axes<f64>,
    /// Last duty written.
    pub duty: Axes<f64>,
    /// Mode selected by the user.
    pub mode: Mode,
    /// Servo on.
    pub servo: bool,
    /// Latched fault.
    pub fault: Option<FaultKind>,
    /// Training running.
    pub training: bool,
    /// Servo on, motion finished and |target − act| within tolerance, per axis.
    pub on_target: Axes<bool>,
    /// The NN compensator is trained.
    pub trained: bool,
    /// What the stage is doing.
    pub activity: Activity,
    /// Turning value per axis, µm.
    pub turning_um: Axes<f64>,
    /// LFFC in use per axis.
    pub lffc: Axes<LffcConfig>,
}

/// Small fixed-capacity event queue (no heap).
#[derive(Debug, Clone, Copy)]
struct Events {
    buf: [Option<StageEvent>; 8],
    head: usize,
    len: usize,
}

impl Events {
    fn new() -> Events {
        Events {
            buf: [None; 8],
            head: 0,
            len: 0,
        }
    }

    fn push(&mut self, e: StageEvent) {
        if self.len == self.buf.len() {
            // Full: drop the oldest (events are also reflected in the status).
            self.head = (self.head + 1) % self.buf.len();
            self.len -= 1;
        }
        let idx = (self.head + self.len) % self.buf.len();
        self.buf[idx] = Some(e);
        self.len += 1;
    }

    fn pop(&mut self) -> Option<StageEvent> {
        if self.len == 0 {
            return None;
        }
        let e = self.buf[self.head].take();
        self.head = (self.head + 1) % self.buf.len();
        self.len -= 1;
        e
    }
}

/// Legs of the calibration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum CalLeg {
    ToMax,
    AtMin,
    AtMax,
}

#[derive(Debug, Clone, Copy)]
struct Calibration {
    leg: CalLeg,
    profiles: Axes<MovePlan>,
    t_s: f64,
    duty_sum: Axes<f64>,
    samples: u64,
    dv_min: Axes<f64>,
    /// Largest |reference − position| seen while averaging, per axis, over both boundaries.
    max_error_um: Axes<f64>,
}

#[derive(Debug, Clone, Copy)]
struct Tracking {
    run: TrajectoryRun,
    /// Shaped move to the start point still running.
    approaching: bool,
    profiles: Axes<MovePlan>,
    t_s: f64,
    stats: ErrorStats,
}

/// Effective per-axis control this tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum AxisMode {
    /// Servo off (or faulted): hold / ramp the open-loop duty.
    Hold,
    /// Servo on in a mode.
    Run(Mode),
}

/// The two-axis stage controller. See the [module docs](self).
#[derive(Debug, Clone)]
pub struct Stage {
    cfg: StageConfig,
    seed: u64,
    trainings: u64,
    mode: Mode,
    servo: bool,
    fault: Option<FaultKind>,
    activity: Activity,
    reference_um: Axes<f64>,
    target_um: Axes<f64>,
    position_um: Axes<f64>,
    have_position: bool,
    ctrl: Axes<AxisController>,
    turning: Axes<TurningTracker>,
    comp: Compensator,
    spare: Option<Box<Compensator>>,
    outgoing: Option<Box<Compensator>>,
    /// Open-loop duty target (servo off) and where a fault ramps to.
    open_target: Axes<f64>,
    open_rate_duty_per_s: f64,
    prev_mode: Axes<AxisMode>,
    /// Raised-cosine blend per axis: (from duty, elapsed s), active while elapsed < blend.
    blend: Axes<Option<(f64, f64)>>,
    t_s: f64,
    events: Events,
    // Move.
    profiles: Axes<MovePlan>,
    move_t_s: f64,
    settled_s: f64,
    // Trajectory, training, calibration.
    tracking: Option<Tracking>,
    trainer: Option<Trainer>,
    calibration: Option<Calibration>,
    last_sse: Axes<f64>,
}

const X_OUT_OF_RANGE: [&str; AXES] = [
    "x target is outside the workspace",
    "y target is outside the workspace",
];

impl Stage {
    /// A stage with the servo off, at `cfg.initial_duty` (ramping to `cfg.safe_duty` if
    /// `cfg.start_in_safe_state`). `seed` seeds the NN's initial
    /// weights and the training pairs. `cfg` should have passed [`StageConfig::validate`].
    pub fn new(cfg: &StageConfig, seed: u64) -> Stage {
        let comp = Compensator::new(&cfg.nn, seed);
        let mode = match cfg.mode {
            Mode::LffcNn => Mode::Lffc,
            Mode::PiNn => Mode::PiLffc,
            m => m,
        };
        let d0 = if cfg.initial_duty.is_finite() {
            cfg.initial_duty.clamp(0.0, 1.0)
        } else {
            cfg.safe_duty
        };
        let mk = |a: usize| AxisController::new(cfg.lffc[a], cfg.pi[a], cfg.limiter, d0);
        let centre = |a: usize| 0.5 * (cfg.workspace.min_um[a] + cfg.workspace.max_um[a]);
        Stage {
            cfg: cfg.clone(),
            seed,
            trainings: 0,
            mode,
            servo: false,
            fault: None,
            activity: Activity::Idle,
            reference_um: [centre(0), centre(1)],
            target_um: [centre(0), centre(1)],
            position_um: [0.0; AXES],
            have_position: false,
            ctrl: [mk(0), mk(1)],
            turning: [TurningTracker::new(cfg.turning, 0.0); AXES],
            spare: Some(Box::new(comp.clone())),
            comp,
            outgoing: None,
            open_target: [if cfg.start_in_safe_state {
                cfg.safe_duty
            } else {
                d0
            }; AXES],
            open_rate_duty_per_s: cfg.safe_ramp_duty_per_s,
            prev_mode: [AxisMode::Hold; AXES],
            blend: [None; AXES],
            t_s: 0.0,
            events: Events::new(),
            profiles: [MovePlan::hold(0.0); AXES],
            move_t_s: 0.0,
            settled_s: 0.0,
            tracking: None,
            trainer: None,
            calibration: None,
            last_sse: [0.0; AXES],
        }
    }

    /// The configuration in use (the LFFC in it is the one from start; see
    /// [`StageStatus::lffc`] for the one in use after a calibration).
    pub fn config(&self) -> &StageConfig {
        &self.cfg
    }

    /// The compensator in use.
    pub fn compensator(&self) -> &Compensator {
        &self.comp
    }

    /// Whether the stage holds a spare box, i.e. the next `SnapshotWeights` allocates
    /// nothing.
    pub fn holds_spare_weights(&self) -> bool {
        self.spare.is_some()
    }

    fn busy_training(&self) -> Option<CommandError> {
        match self.activity {
            Activity::Training => Some(CommandError::Busy("training is running; stop it first")),
            Activity::Calibrating => {
                Some(CommandError::Busy("calibration is running; stop it first"))
            }
            _ => None,
        }
    }

    /// Checks a command without changing anything.
    pub fn validate(&self, cmd: &Command) -> Result<(), CommandError> {
        // Always allowed: they only make things safer or read state.
        match cmd {
            Command::Fault(_)
            | Command::Reset
            | Command::Stop
            | Command::Servo(false)
            | Command::StopTraining
            | Command::SnapshotWeights => return Ok(()),
            Command::SpareWeights(_) => {
                return match self.spare {
                    Some(_) => Err(CommandError::BadRequest(
                        "the stage already holds a spare weights box",
                    )),
                    None => Ok(()),
                }
            }
            _ => {}
        }
        if let Some(f) = self.fault {
            return Err(CommandError::Fault(f));
        }
        if let Some(e) = self.busy_training() {
            return Err(e);
        }
        let tracking = self.activity == Activity::Tracking;
        let busy_tracking = CommandError::Busy("a trajectory is running; stop it first");
        match cmd {
            Command::Move { target_um } => {
                if tracking {
                    return Err(busy_tracking);
                }
                if target_um.iter().all(|t| t.is_none()) {
                    return Err(CommandError::BadRequest("move names no axis"));
                }
                for t in target_um.iter().flatten() {
                    if !t.is_finite() {
                        return Err(CommandError::BadRequest("move target is not finite"));
                    }
                }
                for (axis, t) in target_um.iter().enumerate() {
                    if let Some(t) = t {
                        if !self.cfg.workspace.contains(axis, *t) {
                            return Err(CommandError::OutOfRange(X_OUT_OF_RANGE[axis]));
                        }
                    }
                }
                if self.mode == Mode::Open {
                    return Err(CommandError::BadRequest(
                        "mode open has no reference to follow; set another mode first",
                    ));
                }
                Ok(())
            }
            Command::Drive { duty } => {
                if tracking {
                    return Err(busy_tracking);
                }
                if duty.iter().any(|d| !d.is_finite()) {
                    return Err(CommandError::BadRequest("drive duty is not finite"));
                }
                if duty.iter().any(|d| !(0.0..=1.0).contains(d)) {
                    return Err(CommandError::OutOfRange("drive duty must be in [0, 1]"));
                }
                Ok(())
            }
            Command::SetMode(m) => {
                if tracking {
                    return Err(busy_tracking);
                }
                if m.uses_nn() && !self.comp.is_trained() {
                    return Err(CommandError::NotTrained(
                        "the NN is untrained; train or load weights first",
                    ));
                }
                Ok(())
            }
            Command::Servo(_) => Ok(()),
            Command::Track(traj) => {
                if tracking {
                    return Err(busy_tracking);
                }
                if self.mode == Mode::Open {
                    return Err(CommandError::BadRequest(
                        "mode open has no reference to follow; set another mode first",
                    ));
                }
                traj.validate(&self.cfg.workspace, self.cfg.encoder_max_speed_um_per_s)
                    .map_err(|e| match e {
                        TrajectoryError::OutOfRange { .. } => {
                            CommandError::OutOfRange("trajectory leaves the workspace")
                        }
                        TrajectoryError::TooFast(_) => CommandError::OutOfRange(
                            "trajectory is faster than half the encoder's maximum speed",
                        ),
                        TrajectoryError::Bad(_) => CommandError::BadRequest(
                            "trajectory parameters must be finite, frequency and cycles > 0",
                        ),
                    })
            }
            Command::StartTraining { axes, budget_s } => {
                if tracking {
                    return Err(busy_tracking);
                }
                if !(budget_s.is_finite() && *budget_s > 0.0) {
                    return Err(CommandError::BadRequest(
                        "training budget must be finite and > 0",
                    ));
                }
                if !axes.iter().any(|&a| a) {
                    return Err(CommandError::BadRequest("training names no axis"));
                }
                Ok(())
            }
            Command::Calibrate => {
                if tracking {
                    return Err(busy_tracking);
                }
                let ws = &self.cfg.workspace;
                for axis in 0..AXES {
                    let l = &self.ctrl[axis].lffc();
                    if !(ws.contains(axis, l.b_min_um) && ws.contains(axis, l.b_max_um)) {
                        return Err(CommandError::OutOfRange(
                            "LFFC boundaries leave the workspace",
                        ));
                    }
                }
                Ok(())
            }
            Command::LoadWeights(_) => {
                if tracking {
                    return Err(busy_tracking);
                }
                Ok(())
            }
            Command::Fault(_)
            | Command::Reset
            | Command::Stop
            | Command::StopTraining
            | Command::SnapshotWeights
            | Command::SpareWeights(_) => Ok(()),
        }
    }

    /// Applies a command (re-checks it first; a refused command changes nothing).
    pub fn apply(&mut self, cmd: Command) -> Result<(), CommandError> {
        self.validate(&cmd)?;
        match cmd {
            Command::Move { target_um } => {
                self.servo_on();
                for axis in 0..AXES {
                    let from = self.reference_um[axis];
                    let to = target_um[axis].unwrap_or(from);
                    self.profiles[axis] = MovePlan::plan(from, to, &self.cfg.profile);
                    self.target_um[axis] = to;
                }
                self.move_t_s = 0.0;
                self.settled_s = 0.0;
                self.activity = Activity::Moving;
            }
            Command::Drive { duty } => {
                self.abort_activity();
                self.servo = false;
                self.open_target = duty;
                self.open_rate_duty_per_s = self.cfg.drive_ramp_duty_per_s;
            }
            Command::SetMode(m) => {
                if m != self.mode {
                    if m == Mode::Open && self.servo {
                        // Open loop from a running servo holds the duty it ends with;
                        // the open-loop target may be stale (a drive or the start ramp).
                        for axis in 0..AXES {
                            self.open_target[axis] = self.ctrl[axis].last_duty();
                        }
                    }
                    self.mode = m;
                    self.events.push(StageEvent::ModeChanged(m));
                }
            }
            Command::Servo(on) => {
                if on {
                    self.servo_on();
                } else {
                    self.abort_activity();
                    self.servo_off();
                }
            }
            Command::Stop => {
                if self.activity == Activity::Training {
                    if let Some(t) = self.trainer.as_mut() {
                        t.request_stop();
                    }
                } else {
                    self.abort_activity();
                }
            }
            Command::Reset => {
                if self.fault.take().is_some() {
                    self.have_position = false;
                }
            }
            Command::Track(traj) => {
                self.servo_on();
                let run = TrajectoryRun::new(traj, self.cfg.profile.track_ramp_cycles);
                let start = run.start_um();
                let mut profiles = [MovePlan::hold(0.0); AXES];
                for axis in 0..AXES {
                    profiles[axis] =
                        MovePlan::plan(self.reference_um[axis], start[axis], &self.cfg.profile);
                }
                self.target_um = start;
                self.tracking = Some(Tracking {
                    run,
                    approaching: true,
                    profiles,
                    t_s: 0.0,
                    stats: ErrorStats::default(),
                });
                self.activity = Activity::Tracking;
            }
            Command::StartTraining { axes, budget_s } => {
                self.servo_on();
                let mut tc = self.cfg.train;
                tc.budget_s = budget_s;
                self.trainings += 1;
                let seed = self
                    .seed
                    .wrapping_add(self.trainings.wrapping_mul(0x9E37_79B9_7F4A_7C15));
                self.trainer = Some(Trainer::new(&tc, &self.cfg.workspace, axes, seed));
                self.activity = Activity::Training;
            }
            Command::StopTraining => {
                if let Some(t) = self.trainer.as_mut() {
                    t.request_stop();
                }
            }
            Command::Calibrate => {
                self.servo_on();
                self.calibration = Some(Calibration {
                    leg: CalLeg::ToMax,
                    profiles: [MovePlan::hold(0.0); AXES],
                    t_s: 0.0,
                    duty_sum: [0.0; AXES],
                    samples: 0,
                    dv_min: [0.0; AXES],
                    max_error_um: [0.0; AXES],
                });
                self.plan_cal_leg(CalLeg::ToMax);
                self.activity = Activity::Calibrating;
            }
            Command::LoadWeights(mut comp) => {
                std::mem::swap(&mut self.comp, &mut *comp);
                self.outgoing = Some(comp);
            }
            Command::SnapshotWeights => {
                let b = match self.spare.take() {
                    Some(mut b) => {
                        b.as_mut().clone_from(&self.comp);
                        b
                    }
                    None => Box::new(self.comp.clone()),
                };
                self.outgoing = Some(b);
            }
            Command::SpareWeights(b) => self.spare = Some(b),
            Command::Fault(kind) => self.latch(kind),
        }
        Ok(())
    }

    fn servo_on(&mut self) {
        if self.servo {
            return;
        }
        self.servo = true;
        if self.have_position {
            self.reference_um = self.position_um;
        }
        self.target_um = self.reference_um;
        // The next tick sees a switch from Hold and engages bumplessly.
        self.prev_mode = [AxisMode::Hold; AXES];
    }

    fn servo_off(&mut self) {
        self.servo = false;
        for axis in 0..AXES {
            self.open_target[axis] = self.ctrl[axis].last_duty();
        }
    }

    /// Ends the current activity now, holding the reference where it is.
    fn abort_activity(&mut self) {
        if self.trainer.take().is_some() {
            self.events.push(StageEvent::TrainDone {
                reason: TrainStopReason::Requested,
                sse: self.last_sse,
            });
        }
        self.tracking = None;
        self.calibration = None;
        self.activity = Activity::Idle;
        self.target_um = self.reference_um;
    }

    fn latch(&mut self, kind: FaultKind) {
        if self.fault.is_none() {
            self.fault = Some(kind);
            self.events.push(StageEvent::Fault(kind));
        }
        self.abort_activity();
        self.servo = false;
        self.open_target = [self.cfg.safe_duty; AXES];
        self.open_rate_duty_per_s = self.cfg.safe_ramp_duty_per_s;
    }

    fn plan_cal_leg(&mut self, leg: CalLeg) {
        let Some(cal) = self.calibration.as_mut() else {
            return;
        };
        cal.leg = leg;
        cal.t_s = 0.0;
        cal.duty_sum = [0.0; AXES];
        cal.samples = 0;
        for axis in 0..AXES {
            let l = self.ctrl[axis].lffc();
            let to = match leg {
                CalLeg::ToMax | CalLeg::AtMax => l.b_max_um,
                CalLeg::AtMin => l.b_min_um,
            };
            cal.profiles[axis] = MovePlan::plan(self.reference_um[axis], to, &self.cfg.profile);
            self.target_um[axis] = to;
        }
    }

    /// Checks the measurement; returns the position to control with.
    fn check_encoder(&mut self, measured_um: Option<Axes<f64>>, dt_s: f64) {
        match measured_um {
            None => self.latch(FaultKind::EncoderRead),
            Some(p) if p.iter().any(|v| !v.is_finite()) => self.latch(FaultKind::EncoderNonFinite),
            Some(p) => {
                if self.have_position {
                    // Two counts of allowance for quantization and read noise.
                    let max_step =
                        self.cfg.encoder_max_speed_um_per_s * dt_s + 2.0 * ENCODER_COUNT_UM;
                    if (0..AXES).any(|a| (p[a] - self.position_um[a]).abs() > max_step) {
                        self.latch(FaultKind::EncoderJump);
                    }
                } else {
                    for (axis, t) in self.turning.iter_mut().enumerate() {
                        t.reset(p[axis]);
                    }
                }
                self.position_um = p;
                self.have_position = true;
            }
        }
    }

    /// Advances the activity; sets the reference and returns the per-axis mode.
    fn advance_activity(&mut self, dt_s: f64, turning_n: Axes<f64>) -> Axes<Mode> {
        let mut modes = [self.mode; AXES];
        match self.activity {
            Activity::Idle => {}
            Activity::Moving => {
                self.move_t_s += dt_s;
                let mut done = true;
                for axis in 0..AXES {
                    self.reference_um[axis] = self.profiles[axis].sample(self.move_t_s).0;
                    done &= self.profiles[axis].done(self.move_t_s);
                }
                if done {
                    if self.on_target().iter().all(|&b| b) {
                        self.settled_s += dt_s;
                    } else {
                        self.settled_s = 0.0;
                    }
                    if self.settled_s >= self.cfg.settle_hold_s {
                        self.activity = Activity::Idle;
                        self.events.push(StageEvent::MoveSettled);
                    }
                }
            }
            Activity::Tracking => {
                if let Some(tr) = self.tracking.as_mut() {
                    tr.t_s += dt_s;
                    if tr.approaching {
                        let mut done = true;
                        for axis in 0..AXES {
                            self.reference_um[axis] = tr.profiles[axis].sample(tr.t_s).0;
                            done &= tr.profiles[axis].done(tr.t_s);
                        }
                        if done {
                            tr.approaching = false;
                            tr.t_s = 0.0;
                        }
                    } else {
                        let r = tr.run.reference_um(tr.t_s);
                        if tr.run.measuring(tr.t_s) {
                            // The same pairing as a recorded Sample: this tick's reference
                            // and this tick's measured position.
                            let mut e = [0.0; AXES];
                            for axis in 0..AXES {
                                e[axis] = r[axis] - self.position_um[axis];
                            }
                            tr.stats.add(e);
                        }
                        self.reference_um = r;
                        self.target_um = r;
                        if tr.run.done(tr.t_s) {
                            let ev = StageEvent::TrackDone {
                                max_error_um: tr.stats.max_um(),
                                rms_error_um: tr.stats.rms_um(),
                            };
                            self.events.push(ev);
                            self.tracking = None;
                            self.activity = Activity::Idle;
                        }
                    }
                }
            }
            Activity::Training => {
                if let Some(tr) = self.trainer.as_mut() {
                    let step = tr.tick(self.position_um, turning_n, &mut self.comp, dt_s);
                    self.reference_um = step.reference_um;
                    self.target_um = step.reference_um;
                    for axis in 0..AXES {
                        modes[axis] = match step.phase[axis] {
                            TrainPhase::Approach => Mode::Pi,
                            TrainPhase::Step => Mode::LffcNn,
                        };
                    }
                    if let Some(p) = step.progress {
                        self.last_sse = p.sse;
                        self.events.push(StageEvent::TrainProgress(p));
                    }
                    if let Some(reason) = step.done {
                        self.trainer = None;
                        self.activity = Activity::Idle;
                        self.events.push(StageEvent::TrainDone {
                            reason,
                            sse: self.last_sse,
                        });
                    }
                }
            }
            Activity::Calibrating => {
                modes = [Mode::Pi; AXES];
                let cal_cfg = self.cfg.calibrate;
                let mut next = None;
                let mut finished = None;
                if let Some(cal) = self.calibration.as_mut() {
                    cal.t_s += dt_s;
                    let mut done = true;
                    let mut end_s: f64 = 0.0;
                    for axis in 0..AXES {
                        self.reference_um[axis] = cal.profiles[axis].sample(cal.t_s).0;
                        done &= cal.profiles[axis].done(cal.t_s);
                        end_s = end_s.max(cal.profiles[axis].duration_s());
                    }
                    let measuring = matches!(cal.leg, CalLeg::AtMin | CalLeg::AtMax);
                    let settled_at = end_s + if measuring { cal_cfg.settle_s } else { 0.0 };
                    if done && cal.t_s >= settled_at {
                        if measuring && cal.t_s < settled_at + cal_cfg.average_s {
                            for axis in 0..AXES {
                                cal.duty_sum[axis] += self.ctrl[axis].last_duty();
                                let e = (self.reference_um[axis] - self.position_um[axis]).abs();
                                cal.max_error_um[axis] = cal.max_error_um[axis].max(e);
                            }
                            cal.samples += 1;
                        } else {
                            let n = cal.samples.max(1) as f64;
                            match cal.leg {
                                CalLeg::ToMax => next = Some(CalLeg::AtMin),
                                CalLeg::AtMin => {
                                    for axis in 0..AXES {
                                        cal.dv_min[axis] = cal.duty_sum[axis] / n;
                                    }
                                    next = Some(CalLeg::AtMax);
                                }
                                CalLeg::AtMax => {
                                    let mut lffc = [LffcConfig::default(); AXES];
                                    for axis in 0..AXES {
                                        let old = self.ctrl[axis].lffc();
                                        lffc[axis] = LffcConfig {
                                            b_min_um: old.b_min_um,
                                            dv_min: cal.dv_min[axis],
                                            b_max_um: old.b_max_um,
                                            dv_max: cal.duty_sum[axis] / n,
                                        };
                                    }
                                    finished = Some((lffc, cal.max_error_um));
                                }
                            }
                        }
                    }
                }
                if let Some(leg) = next {
                    self.plan_cal_leg(leg);
                }
                if let Some((lffc, max_error_um)) = finished {
                    let reached = (0..AXES).all(|a| max_error_um[a] <= cal_cfg.reach_tolerance_um);
                    let valid = reached && lffc.iter().all(|l| l.validate().is_ok());
                    if valid {
                        for axis in 0..AXES {
                            self.ctrl[axis].set_lffc(lffc[axis]);
                        }
                    }
                    self.calibration = None;
                    self.activity = Activity::Idle;
                    self.events.push(StageEvent::CalibrationDone {
                        lffc,
                        applied: valid,
                        max_error_um,
                    });
                }
            }
        }
        modes
    }

    fn on_target(&self) -> Axes<bool> {
        let mut on = [false; AXES];
        for (axis, o) in on.iter_mut().enumerate() {
            *o = self.servo
                && self.fault.is_none()
                && self.have_position
                && (self.target_um[axis] - self.position_um[axis]).abs()
                    <= self.cfg.on_target_tolerance_um
                && (self.activity != Activity::Moving || self.profiles[axis].done(self.move_t_s));
        }
        on
    }

    /// One control tick: `measured_um` is `None` when the plant read failed; `dt_s` is the
    /// tick period. Returns the duties to write and what happened.
    pub fn tick(&mut self, measured_um: Option<Axes<f64>>, dt_s: f64) -> Tick {
        let dt_s = if dt_s.is_finite() && dt_s > 0.0 {
            dt_s
        } else {
            0.0
        };
        self.t_s += dt_s;
        self.check_encoder(measured_um, dt_s);
        if measured_um.is_some() && self.fault.is_none() {
            for axis in 0..AXES {
                self.turning[axis].update(self.position_um[axis]);
            }
        }
        let ws = self.cfg.workspace;
        let mut turning_n = [0.0; AXES];
        for axis in 0..AXES {
            turning_n[axis] = self.turning[axis].current_n(&ws, axis);
        }

        let closed = self.servo && self.fault.is_none();
        let modes = if closed {
            self.advance_activity(dt_s, turning_n)
        } else {
            [self.mode; AXES]
        };

        let mut nn = [0.0; AXES];
        if closed && modes.iter().any(|m| m.uses_nn()) {
            let mut ref_n = [0.0; AXES];
            for axis in 0..AXES {
                ref_n[axis] = ws.normalize(axis, self.reference_um[axis]);
            }
            nn = self.comp.output(ref_n, turning_n);
        }

        let mut sample = Sample {
            t_s: self.t_s,
            reference_um: self.reference_um,
            position_um: self.position_um,
            duty: [0.0; AXES],
            lffc: [0.0; AXES],
            nn: [0.0; AXES],
            p: [0.0; AXES],
            i: [0.0; AXES],
            turning_um: [self.turning[0].current_um(), self.turning[1].current_um()],
            mode: self.mode,
            servo: self.servo,
            training: self.activity == Activity::Training,
            fault: self.fault,
        };
        let mut non_finite = false;
        for axis in 0..AXES {
            let am = if closed && modes[axis] != Mode::Open {
                AxisMode::Run(modes[axis])
            } else {
                AxisMode::Hold
            };
            let (r, p) = (self.reference_um[axis], self.position_um[axis]);
            if am != self.prev_mode[axis] {
                if let AxisMode::Run(m) = am {
                    if m.uses_pi() {
                        self.ctrl[axis].engage(m, r, p, nn[axis]);
                        self.blend[axis] = None;
                    } else if self.cfg.mode_blend_s > 0.0 {
                        self.blend[axis] = Some((self.ctrl[axis].last_duty(), 0.0));
                    }
                } else {
                    self.blend[axis] = None;
                }
                self.prev_mode[axis] = am;
            }
            let u = match am {
                AxisMode::Run(m) => match self.blend[axis] {
                    // Open-loop modes only (engaging a PI mode clears the blend): blend
                    // from the duty held before to the feedforward.
                    Some((from, t)) => {
                        let t = t + dt_s;
                        let s = 0.5 * (1.0 - (PI * (t / self.cfg.mode_blend_s).min(1.0)).cos());
                        let (lffc, nn_term) = self.ctrl[axis].feedforward(m, r, nn[axis]);
                        let mut u = self.ctrl[axis].hold(from + s * (lffc + nn_term - from), dt_s);
                        u.breakdown.lffc = lffc;
                        u.breakdown.nn = nn_term;
                        self.blend[axis] = (t < self.cfg.mode_blend_s).then_some((from, t));
                        u
                    }
                    None => self.ctrl[axis].update(m, r, p, nn[axis], dt_s),
                },
                AxisMode::Hold => {
                    let last = self.ctrl[axis].last_duty();
                    let step = self.open_rate_duty_per_s * dt_s;
                    let d = last + (self.open_target[axis] - last).clamp(-step, step);
                    self.ctrl[axis].hold(d, dt_s)
                }
            };
            non_finite |= u.non_finite;
            let b = u.breakdown;
            sample.duty[axis] = b.total;
            sample.lffc[axis] = b.lffc;
            sample.nn[axis] = b.nn;
            sample.p[axis] = b.p;
            sample.i[axis] = b.i;
        }
        if non_finite {
            self.latch(FaultKind::OutputNonFinite);
            sample.servo = false;
            sample.fault = self.fault;
        }
        Tick {
            duty: sample.duty,
            sample,
            event: self.events.pop(),
            weights: self.outgoing.take(),
        }
    }

    /// A snapshot of the stage state.
    /// Begins an orderly shutdown: ends any activity, switches the servo off and ramps the
    /// duty to `safe_duty` at `safe_ramp_duty_per_s`, exactly as a fault does but without
    /// latching one. Keep ticking until [`Stage::at_safe_duty`]; the daemon does this on
    /// SIGTERM so that stopping does not step the actuator voltage (a step on the steep part
    /// of the hysteresis moves the stage by many µm and rings the flexure).
    pub fn enter_safe_state(&mut self) {
        self.abort_activity();
        self.servo = false;
        self.open_target = [self.cfg.safe_duty; AXES];
        self.open_rate_duty_per_s = self.cfg.safe_ramp_duty_per_s;
    }

    /// Whether both axes' last duty is at `safe_duty` (within 1e-9).
    pub fn at_safe_duty(&self) -> bool {
        (0..AXES).all(|a| (self.ctrl[a].last_duty() - self.cfg.safe_duty).abs() <= 1e-9)
    }

    pub fn status(&self) -> StageStatus {
        StageStatus {
            position_um: self.position_um,
            reference_um: self.reference_um,
            target_um: self.target_um,
            duty: [self.ctrl[0].last_duty(), self.ctrl[1].last_duty()],
            mode: self.mode,
            servo: self.servo,
            fault: self.fault,
            training: self.activity == Activity::Training,
            on_target: self.on_target(),
            trained: self.comp.is_trained(),
            activity: self.activity,
            turning_um: [self.turning[0].current_um(), self.turning[1].current_um()],
            lffc: [self.ctrl[0].lffc(), self.ctrl[1].lffc()],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 1e-4;

    /// A test plant per axis: position relaxes to `gain · duty` with a 1 ms lag, plus a
    /// monotone nonlinearity so that LFFC alone is not exact.
    #[derive(Clone, Copy)]
    struct TestPlant {
        position_um: Axes<f64>,
    }

    impl TestPlant {
        fn new() -> TestPlant {
            TestPlant {
                position_um: [0.0; AXES],
            }
        }
        fn static_um(duty: f64) -> f64 {
            30.0 * duty * duty
        }
        fn step(&mut self, duty: Axes<f64>) {
            for a in 0..AXES {
                let target = Self::static_um(duty[a]);
                self.position_um[a] += (target - self.position_um[a]) * DT / 1e-3;
            }
        }
    }

    fn cfg() -> StageConfig {
        StageConfig {
            pi: [PiConfig {
                kp_duty_per_um: 0.005,
                ti_s: 0.004,
            }; AXES],
            ..StageConfig::default()
        }
    }

    /// Runs `n` ticks, returning the events seen.
    fn run(stage: &mut Stage, plant: &mut TestPlant, n: usize, events: &mut Vec<StageEvent>) {
        for _ in 0..n {
            let t = stage.tick(Some(plant.position_um), DT);
            for d in t.duty {
                assert!(d.is_finite() && (0.0..=1.0).contains(&d));
            }
            if let Some(e) = t.event {
                events.push(e);
            }
            plant.step(t.duty);
        }
    }

    fn started() -> (Stage, TestPlant) {
        let mut s = Stage::new(&cfg(), 1);
        let mut p = TestPlant::new();
        run(&mut s, &mut p, 10, &mut Vec::new());
        (s, p)
    }

    #[test]
    fn out_of_range_and_nan_moves_are_refused_and_nothing_moves() {
        let (mut s, mut p) = started();
        let before = s.status();
        let e = s
            .apply(Command::Move {
                target_um: [Some(30.0), Some(5.0)],
            })
            .unwrap_err();
        assert_eq!(e.code(), "out_of_range");
        let e = s
            .apply(Command::Move {
                target_um: [Some(f64::NAN), None],
            })
            .unwrap_err();
        assert_eq!(e.code(), "bad_request");
        let e = s.apply(Command::Drive { duty: [0.5, 1.5] }).unwrap_err();
        assert_eq!(e.code(), "out_of_range");
        let e = s
            .apply(Command::Drive {
                duty: [f64::INFINITY, 0.5],
            })
            .unwrap_err();
        assert_eq!(e.code(), "bad_request");
        run(&mut s, &mut p, 100, &mut Vec::new());
        let after = s.status();
        assert_eq!(before.servo, after.servo);
        assert_eq!(after.activity, Activity::Idle);
        // Same duty as a twin stage that got no command (both ramp to the safe duty).
        let (mut twin, mut tp) = started();
        run(&mut twin, &mut tp, 100, &mut Vec::new());
        assert_eq!(twin.status().duty, after.duty);
        assert_eq!(twin.status().reference_um, after.reference_um);
    }

    #[test]
    fn start_ramps_gently_to_the_safe_duty() {
        let mut s = Stage::new(&cfg(), 1);
        let mut p = TestPlant::new();
        let mut last = 0.0;
        for _ in 0..20_000 {
            let t = s.tick(Some(p.position_um), DT);
            assert!(t.duty[0] - last <= cfg().safe_ramp_duty_per_s * DT + 1e-12);
            last = t.duty[0];
            p.step(t.duty);
        }
        assert_eq!(s.status().duty, [cfg().safe_duty; AXES]);
        assert!(!s.status().servo);
        let held = StageConfig {
            start_in_safe_state: false,
            ..cfg()
        };
        let mut s = Stage::new(&held, 1);
        s.tick(Some([0.0; AXES]), DT);
        assert_eq!(s.status().duty, [0.0; AXES]);
    }

    #[test]
    fn nn_modes_need_a_trained_compensator() {
        let (mut s, _) = started();
        let e = s.apply(Command::SetMode(Mode::PiNn)).unwrap_err();
        assert_eq!(e.code(), "not_trained");
        assert_eq!(s.status().mode, Mode::PiLffc);
        assert!(s.apply(Command::SetMode(Mode::Pi)).is_ok());
    }

    #[test]
    fn move_reaches_target_and_settles_in_every_pi_mode() {
        for mode in [Mode::Pi, Mode::PiLffc] {
            let (mut s, mut p) = started();
            s.apply(Command::SetMode(mode)).unwrap();
            s.apply(Command::Move {
                target_um: [Some(10.0), Some(5.0)],
            })
            .unwrap();
            assert!(s.status().servo);
            let mut ev = Vec::new();
            run(&mut s, &mut p, 20_000, &mut ev);
            assert!(ev.contains(&StageEvent::MoveSettled), "{mode}: {ev:?}");
            let st = s.status();
            assert!((st.position_um[0] - 10.0).abs() < 0.05, "{mode} {st:?}");
            assert!((st.position_um[1] - 5.0).abs() < 0.05, "{mode} {st:?}");
            assert_eq!(st.on_target, [true, true]);
            assert_eq!(st.activity, Activity::Idle);
        }
    }

    #[test]
    fn stop_freezes_a_move_and_servo_off_ends_training() {
        let (mut s, mut p) = started();
        s.apply(Command::Move {
            target_um: [Some(15.0), None],
        })
        .unwrap();
        run(&mut s, &mut p, 1_500, &mut Vec::new());
        let mid = s.status().reference_um[0];
        assert!(mid > 1.0 && mid < 15.0, "{mid}");
        s.apply(Command::Stop).unwrap();
        run(&mut s, &mut p, 5_000, &mut Vec::new());
        let st = s.status();
        assert_eq!(st.activity, Activity::Idle);
        assert_eq!(st.reference_um[0], mid);
        assert!((st.position_um[0] - mid).abs() < 0.1);

        s.apply(Command::StartTraining {
            axes: [true, false],
            budget_s: 10.0,
        })
        .unwrap();
        run(&mut s, &mut p, 100, &mut Vec::new());
        s.apply(Command::Servo(false)).unwrap();
        let mut ev = Vec::new();
        run(&mut s, &mut p, 10, &mut ev);
        assert!(matches!(
            ev.as_slice(),
            [StageEvent::TrainDone {
                reason: TrainStopReason::Requested,
                ..
            }]
        ));
        let st = s.status();
        assert!(!st.training && !st.servo);
    }

    #[test]
    fn servo_on_is_bumpless() {
        let (mut s, mut p) = started();
        s.apply(Command::Drive { duty: [0.6, 0.4] }).unwrap();
        run(&mut s, &mut p, 5_000, &mut Vec::new());
        assert_eq!(s.status().duty, [0.6, 0.4]);
        s.apply(Command::Servo(true)).unwrap();
        let t = s.tick(Some(p.position_um), DT);
        for a in 0..AXES {
            assert!((t.duty[a] - s.status().duty[a]).abs() < 1e-3);
            assert!((t.duty[a] - [0.6, 0.4][a]).abs() < 2e-3, "{:?}", t.duty);
        }
    }

    /// Regression: switching to mode `open` with the servo on used to ramp the duty to the
    /// stale open-loop target (the safe duty from start), moving the stage.
    #[test]
    fn mode_open_holds_the_last_duty() {
        let (mut s, mut p) = started();
        s.apply(Command::Move {
            target_um: [Some(15.0), Some(4.0)],
        })
        .unwrap();
        run(&mut s, &mut p, 20_000, &mut Vec::new());
        let held = s.status().duty;
        assert!((held[0] - 0.5).abs() > 0.1, "{held:?}");
        s.apply(Command::SetMode(Mode::Open)).unwrap();
        run(&mut s, &mut p, 5_000, &mut Vec::new());
        for a in 0..AXES {
            assert!(
                (s.status().duty[a] - held[a]).abs() < 1e-9,
                "{:?}",
                s.status()
            );
        }
    }

    #[test]
    fn drive_ramps_instead_of_stepping() {
        let (mut s, mut p) = started();
        let before = s.status().duty;
        s.apply(Command::Drive { duty: [1.0, 0.0] }).unwrap();
        let t = s.tick(Some(p.position_um), DT);
        assert!(t.duty[0] - before[0] <= cfg().drive_ramp_duty_per_s * DT + 1e-12);
        assert!(t.duty[0] > before[0]);
        run(&mut s, &mut p, 6_000, &mut Vec::new());
        assert_eq!(s.status().duty, [1.0, 0.0]);
    }

    fn expect_fault(
        s: &mut Stage,
        p: &mut TestPlant,
        measured: Option<Axes<f64>>,
        kind: FaultKind,
    ) {
        s.apply(Command::Move {
            target_um: [Some(12.0), Some(12.0)],
        })
        .unwrap();
        run(s, p, 3_000, &mut Vec::new());
        let duty_before = s.status().duty;
        let t = s.tick(measured, DT);
        assert_eq!(t.sample.fault, Some(kind));
        assert!(!t.sample.servo);
        // No violent jump: at most one ramp step towards the safe duty.
        let step = cfg().safe_ramp_duty_per_s * DT + 1e-12;
        for a in 0..AXES {
            assert!((t.duty[a] - duty_before[a]).abs() <= step);
        }
        let mut ev = vec![t.event.unwrap()];
        run(s, p, 100, &mut ev);
        assert!(ev.contains(&StageEvent::Fault(kind)), "{ev:?}");
        // Latched: motion refused until reset; the duty keeps ramping to the safe duty.
        let e = s
            .apply(Command::Move {
                target_um: [Some(5.0), None],
            })
            .unwrap_err();
        assert_eq!(e.code(), "fault");
        assert_eq!(s.apply(Command::Servo(true)).unwrap_err().code(), "fault");
        run(s, p, 20_000, &mut Vec::new());
        assert_eq!(s.status().duty, [cfg().safe_duty; AXES]);
        assert_eq!(s.status().fault, Some(kind));
        s.apply(Command::Reset).unwrap();
        run(s, p, 10, &mut Vec::new());
        assert_eq!(s.status().fault, None);
        assert!(!s.status().servo);
        s.apply(Command::Move {
            target_um: [Some(5.0), None],
        })
        .unwrap();
    }

    #[test]
    fn encoder_faults_latch_until_reset() {
        let (mut s, mut p) = started();
        expect_fault(&mut s, &mut p, None, FaultKind::EncoderRead);
        let (mut s, mut p) = started();
        expect_fault(
            &mut s,
            &mut p,
            Some([f64::NAN, 1.0]),
            FaultKind::EncoderNonFinite,
        );
        let (mut s, mut p) = started();
        let mut far = p.position_um;
        far[1] += 2.0; // 2 µm in 0.1 ms = 20 mm/s > 6.1 mm/s
        expect_fault(&mut s, &mut p, Some(far), FaultKind::EncoderJump);
    }

    #[test]
    fn a_legal_fast_motion_is_no_jump() {
        let (mut s, p) = started();
        let mut pos = p.position_um;
        for _ in 0..100 {
            pos[0] += 0.5; // 5 mm/s
            s.tick(Some(pos), DT);
        }
        assert_eq!(s.status().fault, None);
    }

    #[test]
    fn daemon_faults_latch() {
        let (mut s, mut p) = started();
        s.apply(Command::Fault(FaultKind::MissedDeadlines)).unwrap();
        let mut ev = Vec::new();
        run(&mut s, &mut p, 10, &mut ev);
        assert_eq!(ev, vec![StageEvent::Fault(FaultKind::MissedDeadlines)]);
        assert_eq!(s.status().fault, Some(FaultKind::MissedDeadlines));
    }

    #[test]
    fn circle_track_reports_errors() {
        let (mut s, mut p) = started();
        let traj = Trajectory::Circle {
            radius_um: 5.0,
            freq_hz: 2.0,
            center_um: [9.0, 9.0],
            cycles: 1.0,
        };
        s.apply(Command::Track(traj)).unwrap();
        assert_eq!(
            s.apply(Command::Move {
                target_um: [Some(5.0), None]
            })
            .unwrap_err()
            .code(),
            "busy"
        );
        let mut ev = Vec::new();
        run(&mut s, &mut p, 40_000, &mut ev);
        let done = ev
            .iter()
            .find_map(|e| match e {
                StageEvent::TrackDone {
                    max_error_um,
                    rms_error_um,
                } => Some((*max_error_um, *rms_error_um)),
                _ => None,
            })
            .expect("TrackDone");
        for a in 0..AXES {
            assert!(done.0[a] > 0.0 && done.0[a] < 2.0, "{done:?}");
            assert!(done.1[a] > 0.0 && done.1[a] <= done.0[a]);
        }
        let bad = Trajectory::Circle {
            radius_um: 9.0,
            freq_hz: 2.0,
            center_um: [9.0, 9.0],
            cycles: 1.0,
        };
        assert_eq!(
            s.apply(Command::Track(bad)).unwrap_err().code(),
            "out_of_range"
        );
    }

    #[test]
    fn calibration_measures_the_plant() {
        let (mut s, mut p) = started();
        s.apply(Command::Calibrate).unwrap();
        let mut ev = Vec::new();
        run(&mut s, &mut p, 60_000, &mut ev);
        let lffc = ev
            .iter()
            .find_map(|e| match e {
                StageEvent::CalibrationDone { lffc, applied, .. } => {
                    assert!(*applied);
                    Some(*lffc)
                }
                _ => None,
            })
            .expect("CalibrationDone");
        for l in lffc {
            // The test plant: duty = sqrt(pos / 30).
            assert!(
                (l.dv_min - (l.b_min_um / 30.0).sqrt()).abs() < 2e-3,
                "{l:?}"
            );
            assert!(
                (l.dv_max - (l.b_max_um / 30.0).sqrt()).abs() < 2e-3,
                "{l:?}"
            );
        }
        assert_eq!(s.status().lffc, lffc);
    }

    #[test]
    fn calibration_that_cannot_reach_a_boundary_is_not_applied() {
        let (mut s, mut p) = started();
        let before = s.status().lffc;
        s.apply(Command::Calibrate).unwrap();
        let mut done = None;
        for _ in 0..60_000 {
            let t = s.tick(Some(p.position_um), DT);
            if let Some(StageEvent::CalibrationDone {
                applied,
                max_error_um,
                ..
            }) = t.event
            {
                done = Some((applied, max_error_um));
            }
            p.step(t.duty);
            // X's stroke ends at 12 µm: the upper boundary (16 µm) cannot be held.
            p.position_um[0] = p.position_um[0].min(12.0);
        }
        let (applied, max_error_um) = done.expect("CalibrationDone");
        assert!(!applied);
        assert!(max_error_um[0] > 3.0, "{max_error_um:?}");
        assert!(max_error_um[1] < 0.5, "{max_error_um:?}");
        assert_eq!(s.status().lffc, before, "the LFFC in use stays");
        assert_eq!(s.status().activity, Activity::Idle);
    }

    #[test]
    fn training_runs_reports_and_stops() {
        let mut c = cfg();
        c.train.sse_window = 20;
        c.train.plateau_stop = false;
        let mut s = Stage::new(&c, 3);
        let mut p = TestPlant::new();
        run(&mut s, &mut p, 10, &mut Vec::new());
        s.apply(Command::StartTraining {
            axes: [true, true],
            budget_s: 100.0,
        })
        .unwrap();
        assert!(s.status().training);
        assert_eq!(s.apply(Command::Calibrate).unwrap_err().code(), "busy");
        let mut ev = Vec::new();
        run(&mut s, &mut p, 30_000, &mut ev);
        assert!(
            ev.iter().any(|e| matches!(e, StageEvent::TrainProgress(_))),
            "{ev:?}"
        );
        s.apply(Command::StopTraining).unwrap();
        run(&mut s, &mut p, 10, &mut ev);
        assert!(ev.iter().any(|e| matches!(
            e,
            StageEvent::TrainDone {
                reason: TrainStopReason::Requested,
                ..
            }
        )));
        let st = s.status();
        assert!(!st.training && st.trained && st.servo);
        s.apply(Command::SetMode(Mode::PiNn)).unwrap();
    }

    #[test]
    fn weights_are_swapped_and_snapshot() {
        let (mut s, p) = started();
        let fresh = Compensator::new(&NnConfig::default(), 99);
        s.apply(Command::LoadWeights(Box::new(fresh.clone())))
            .unwrap();
        let t = s.tick(Some(p.position_um), DT);
        let old = t.weights.expect("old compensator handed back");
        assert_eq!(*old, Compensator::new(&NnConfig::default(), 1));
        assert_eq!(*s.compensator(), fresh);
        s.apply(Command::SnapshotWeights).unwrap();
        let snap = s.tick(Some(p.position_um), DT).weights.expect("snapshot");
        assert_eq!(*snap, fresh);
    }

    #[test]
    fn a_returned_spare_box_serves_the_next_snapshot() {
        let (mut s, p) = started();
        s.apply(Command::SnapshotWeights).unwrap();
        let first = s.tick(Some(p.position_um), DT).weights.expect("snapshot");
        let addr = &*first as *const Compensator;
        assert!(!s.holds_spare_weights());
        s.apply(Command::SpareWeights(first)).unwrap();
        assert!(s.holds_spare_weights());
        // The stage holds one spare at most; a second comes back in the error path.
        let extra = Box::new(s.compensator().clone());
        let e = s.validate(&Command::SpareWeights(extra)).unwrap_err();
        assert_eq!(e.code(), "bad_request");
        s.apply(Command::SnapshotWeights).unwrap();
        let second = s.tick(Some(p.position_um), DT).weights.expect("snapshot");
        assert_eq!(
            &*second as *const Compensator, addr,
            "the spare box is reused"
        );
        assert_eq!(*second, *s.compensator());
    }

    #[test]
    fn config_is_strict_and_defaulted() {
        let c: StageConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(c, StageConfig::default());
        assert!(c.validate().is_ok());
        assert!(serde_json::from_str::<StageConfig>(r#"{"safe_duty_typo": 0.5}"#).is_err());
        let c = StageConfig {
            safe_duty: 1.5,
            ..StageConfig::default()
        };
        assert!(c.validate().is_err());
    }

    #[test]
    fn sample_serializes_with_the_contract_names() {
        let (mut s, p) = started();
        let t = s.tick(Some(p.position_um), DT);
        let v = serde_json::to_value(t.sample).unwrap();
        for k in [
            "t_s",
            "reference_um",
            "position_um",
            "duty",
            "lffc",
            "nn",
            "p",
            "i",
            "turning_um",
            "mode",
            "servo",
            "training",
            "fault",
        ] {
            assert!(v.get(k).is_some(), "{k}");
        }
        assert_eq!(v["mode"], "pi-lffc");
        assert!(v["fault"].is_null());
    }
}
