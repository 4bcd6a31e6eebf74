//! Commands to the stage ([`Command`]), their kinds ([`CommandKind`]), why one is refused
//! ([`CommandError`]) and the one place that decides whether a command is admitted now
//! ([`Stage::validate`]).
//!
//! # The rules, in the order they are checked
//! 1. `Fault`, `Reset`, `Stop`, `Servo(false)` and `StopTraining` are always accepted: they
//!    only make things safer.
//! 2. A latched fault refuses everything else (`fault`).
//! 3. **Busy** ([`busy`], the only place it is decided): while training or calibrating every
//!    other command is `busy`; while a trajectory or a scan runs everything but `Servo(true)`
//!    is.
//!    A move is never busy: a `Move` re-plans it, a `Drive` or an activity replaces it.
//! 4. **No implicit servo**: `Move`, `Track`, `Scan`, `StartTraining` and `Calibrate` need the servo
//!    on; with it off they are refused (`bad_request`) with a message that says to switch it
//!    on (`pas-cli servo on`). Nothing switches the servo on but `Servo(true)`.
//! 5. The parameters: `Move`/`Track` outside the workspace → `out_of_range`; non-finite
//!    numbers → `bad_request`; `Drive` duties finite (`bad_request`) and in [0, 1]
//!    (`out_of_range`); `Move`/`Track` in mode `open` → `bad_request` (no reference to
//!    follow); `SetMode(lffc-nn | pi-nn)` with an untrained NN → `not_trained` (an untrained
//!    NN outputs 0, so such a mode would silently be `lffc` / `pi-lffc`); `SetMode(pi-pim)`
//!    without a hysteresis model of both axes → `not_trained` ([`NO_HYSTERESIS_MODEL`]).
//! 6. **Referencing** ([`Stage::require_reference`]): on an axis not yet referenced, an
//!    absolute `Move` naming it, `Track`, `Scan`, `StartTraining` and `Identify` of it and `Calibrate` are refused
//!    ([`NOT_REFERENCED`], `bad_request`); a `MoveBy` is bounded by the workspace's length
//!    instead of its place.
//! 7. **Soft limits** ([`super::params`]): a `Move`, `MoveBy`, `Track` or `Scan` inside the
//!    workspace but outside the soft limits → `out_of_range` naming them (a scan's path
//!    includes its turnarounds' overscan; [`crate::raster`]).
//! 8. **Waves** ([`Stage::validate_wave`], not a [`Command`]: they carry their tables):
//!    admitted as a track is (servo on, not busy, mode not `open`, the axes they move
//!    referenced), then checked against the workspace, the soft limits and half the
//!    encoder's speed ([`CommandError::Wave`], with the numbers and what would pass).
//! 9. A `SetParam` is busy only
//!    while an activity that depends on its parameter runs ([`super::params::ParamClass`]),
//!    and its value is checked against the parameter's range (`bad_request`).

use super::activity::ActivityKind;
use super::params::{Param, ParamError, ParamValue};
use super::report::FaultKind;
use super::Stage;
use crate::raster::{Raster, RasterError};
use crate::setpoint::{Trajectory, TrajectoryError};
use crate::types::{Axes, Mode, AXES};

/// A command to the stage. Plain data, no heap (weights go in by
/// [`Stage::load_weights`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// Shaped move to an absolute target; `None` leaves that axis where it is.
    Move {
        /// Target per axis, µm.
        target_um: Axes<Option<f64>>,
    },
    /// Shaped move by a displacement from the current target (the target of the move in
    /// progress, or the held reference); `None` keeps that axis's current target. Resolved
    /// to an absolute target in the tick that applies it, so two relative moves in a row add
    /// up. Refused with [`CommandError::RelativeOutOfRange`] when the target leaves the
    /// workspace.
    MoveBy {
        /// Displacement per axis, µm.
        delta_um: Axes<Option<f64>>,
    },
    /// Open-loop duties (approached at `drive_ramp_duty_per_s`); ends any activity and
    /// switches the servo off.
    Drive {
        /// Duty per axis, 0..1.
        duty: Axes<f64>,
    },
    /// Controller mode of both axes.
    SetMode(Mode),
    /// Servo on (closed loop in the current mode, bumpless) or off (ends any activity, holds
    /// the last duty).
    Servo(bool),
    /// Ends any activity in the tick it is applied (a training too) and holds the position.
    Stop,
    /// Clear a latched fault (the servo stays off).
    Reset,
    /// Run a trajectory; `TrackDone` reports its errors.
    Track(Trajectory),
    /// Run a trajectory with a learned duty correction ([`crate::ilc`]). With `learn` the
    /// correction is refined period by period, starting from the one the stage holds when
    /// that one serves this trajectory and mode ([`super::LearnedCorrection::serves`]), else
    /// from zero; without, the one held is applied unchanged (refused when it serves another
    /// trajectory or mode, or there is none). `LearnCycle` per measured period, then
    /// `TrackDone`. Admitted as a `Track`.
    LearnTrack {
        /// The trajectory.
        traj: Trajectory,
        /// Refine the correction (`false`: apply the one held).
        learn: bool,
    },
    /// Run a raster scan ([`crate::raster`]); `ScanLineStart` and `ScanLine` per line, then
    /// `ScanDone` (with `stopped` when it is ended early).
    Scan(Raster),
    /// Run a raster scan `frames` times with a learned duty correction
    /// ([`super::activity::scan_learning`]), refined after every frame, starting from the one
    /// the stage holds when that one serves this raster and mode
    /// ([`super::LearnedScan::serves`]), else from zero. The scan's events per line of every
    /// frame, `ScanFrame` per frame, then `ScanDone` with the last frame's errors. Admitted as
    /// a `Scan`; needs a mode with the PI.
    LearnScan {
        /// The raster.
        raster: Raster,
        /// Frames to run, 1 to [`super::activity::MAX_SCAN_FRAMES`].
        frames: u32,
    },
    /// Train the NN on the given axes for at most `budget_s` seconds of tick time.
    StartTraining {
        /// Axes to train.
        axes: Axes<bool>,
        /// Time budget, s.
        budget_s: f64,
    },
    /// End a training now (the weights learned so far stay); nothing else is stopped.
    StopTraining,
    /// Measure the LFFC boundary pairs on the plant.
    Calibrate,
    /// Sweep the given axes through nested loops for the inverse hysteresis model of
    /// `pi-pim` ([`super::activity::sweeping`]); admitted as a calibration.
    CalibrateHysteresis {
        /// Axes to sweep.
        axes: Axes<bool>,
    },
    /// Identify the dynamics of the given axes (gain, driver lag, lowest mode, relay).
    Identify {
        /// Axes to identify.
        axes: Axes<bool>,
    },
    /// Reference the given axes: find the zero of their encoders at the negative stop (see
    /// [`super::activity::referencing`]).
    Reference {
        /// Axes to reference.
        axes: Axes<bool>,
    },
    /// Set a runtime parameter ([`super::params`]); reported as `ParamChanged`.
    SetParam {
        /// The parameter.
        param: Param,
        /// Its new value.
        value: ParamValue,
    },
    /// Fault reported by the caller (e.g. missed deadlines).
    Fault(FaultKind),
}

/// What a command is, for the admission rules (also names [`Stage::load_weights`], which
/// is not a [`Command`] because it carries the compensator, and [`Stage::apply_tuning`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CommandKind {
    /// [`Command::Move`].
    Move,
    /// [`Command::Drive`].
    Drive,
    /// [`Command::SetMode`].
    SetMode,
    /// `Servo(true)`.
    ServoOn,
    /// `Servo(false)`.
    ServoOff,
    /// [`Command::Stop`].
    Stop,
    /// [`Command::Reset`].
    Reset,
    /// [`Command::Track`].
    Track,
    /// [`Command::Scan`].
    Scan,
    /// [`Command::StartTraining`].
    StartTraining,
    /// [`Command::StopTraining`].
    StopTraining,
    /// [`Command::Calibrate`].
    Calibrate,
    /// [`Command::Identify`].
    Identify,
    /// [`Command::Reference`].
    Reference,
    /// [`Command::SetParam`] of that parameter.
    SetParam(Param),
    /// [`Stage::load_weights`].
    LoadWeights,
    /// [`Stage::apply_tuning`].
    ApplyTuning,
    /// [`Stage::start_wave`].
    Wave,
    /// [`Command::Fault`].
    Fault,
}

impl CommandKind {
    /// Accepted in any state, faulted or busy: these only make things safer.
    pub const fn always_accepted(self) -> bool {
        matches!(
            self,
            CommandKind::Fault
                | CommandKind::Reset
                | CommandKind::Stop
                | CommandKind::ServoOff
                | CommandKind::StopTraining
        )
    }

    /// Needs the servo on (there is no implicit servo on).
    pub const fn needs_servo(self) -> bool {
        matches!(
            self,
            CommandKind::Move
                | CommandKind::Track
                | CommandKind::Scan
                | CommandKind::StartTraining
                | CommandKind::Calibrate
                | CommandKind::Identify
                | CommandKind::Reference
                | CommandKind::Wave
        )
    }
}

impl Command {
    /// What the command is.
    pub const fn kind(&self) -> CommandKind {
        match self {
            Command::Move { .. } | Command::MoveBy { .. } => CommandKind::Move,
            Command::Drive { .. } => CommandKind::Drive,
            Command::SetMode(_) => CommandKind::SetMode,
            Command::Servo(true) => CommandKind::ServoOn,
            Command::Servo(false) => CommandKind::ServoOff,
            Command::Stop => CommandKind::Stop,
            Command::Reset => CommandKind::Reset,
            Command::Track(_) | Command::LearnTrack { .. } => CommandKind::Track,
            Command::Scan(_) | Command::LearnScan { .. } => CommandKind::Scan,
            Command::StartTraining { .. } => CommandKind::StartTraining,
            Command::StopTraining => CommandKind::StopTraining,
            Command::Calibrate | Command::CalibrateHysteresis { .. } => CommandKind::Calibrate,
            Command::Identify { .. } => CommandKind::Identify,
            Command::Reference { .. } => CommandKind::Reference,
            Command::SetParam { param, .. } => CommandKind::SetParam(*param),
            Command::Fault(_) => CommandKind::Fault,
        }
    }
}

/// Why a command was refused. The variant is the kind of refusal (the daemon maps each to
/// its protocol error code, exhaustively, in `pas_daemon::wire`); the text says what to do.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum CommandError {
    /// A target outside the workspace (or a duty outside [0, 1]).
    #[error("{0}")]
    OutOfRange(&'static str),
    /// A relative move whose absolute target leaves the workspace: the numbers are carried
    /// (plain data, formatted only off the control thread) so the refusal names the target.
    #[error(
        "{} target {target_um} µm ({from_um} {delta_um:+} µm) is outside the {} \
         [{min_um}, {max_um}] µm; nothing moved",
        AXIS_NAMES[*axis],
        if *soft { "soft limits" } else { "workspace" }
    )]
    RelativeOutOfRange {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// The current target the move was relative to, µm.
        from_um: f64,
        /// The displacement asked for, µm.
        delta_um: f64,
        /// The absolute target it makes, µm.
        target_um: f64,
        /// The workspace's lower bound on that axis, µm.
        min_um: f64,
        /// The workspace's upper bound on that axis, µm.
        max_um: f64,
        /// The bounds are the soft limits, narrower than the workspace.
        soft: bool,
    },
    /// A move's target inside the workspace but outside the soft limits
    /// ([`super::params`]).
    #[error(
        "{} target {target_um} µm is outside the soft limits [{min_um}, {max_um}] µm \
         ({}.soft.min_um, {}.soft.max_um); nothing moved",
        AXIS_NAMES[*axis],
        AXIS_NAMES[*axis],
        AXIS_NAMES[*axis]
    )]
    SoftLimit {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// The target, µm.
        target_um: f64,
        /// The lower soft limit, µm.
        min_um: f64,
        /// The upper soft limit, µm.
        max_um: f64,
    },
    /// A trajectory inside the workspace that leaves the soft limits.
    #[error(
        "the trajectory leaves the soft limits of {} [{min_um}, {max_um}] µm \
         ({}.soft.min_um, {}.soft.max_um)",
        AXIS_NAMES[*axis],
        AXIS_NAMES[*axis],
        AXIS_NAMES[*axis]
    )]
    TrackSoftLimit {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// The lower soft limit, µm.
        min_um: f64,
        /// The upper soft limit, µm.
        max_um: f64,
    },
    /// A wave refused ([`crate::wave::WaveError`]: its numbers and what would pass).
    #[error("{0}; nothing moved")]
    Wave(crate::wave::WaveError),
    /// A scan refused: bad numbers (`bad_request`), a path outside the workspace or the soft
    /// limits, or too fast (`out_of_range`); the message names the numbers.
    #[error("{0}; nothing moved")]
    Scan(RasterError),
    /// A runtime parameter's set refused: a bad value (`bad_request`) or busy.
    #[error("{0}")]
    Param(ParamError),
    /// A malformed parameter (non-finite number, nothing to do, wrong mode, servo off...).
    #[error("{0}")]
    BadRequest(&'static str),
    /// The stage is busy (training, calibrating, tracking).
    #[error("{0}")]
    Busy(&'static str),
    /// A fault is latched; `Reset` first.
    #[error("fault latched ({0}); a reset clears it")]
    Fault(FaultKind),
    /// The NN is untrained.
    #[error("{0}")]
    NotTrained(&'static str),
}

/// The refusal of a motion command while the servo is off.
pub const SERVO_OFF: CommandError = CommandError::BadRequest(
    "the servo is off; switch it on first (pas-cli servo on, or the servo command)",
);

const AXIS_NAMES: [&str; AXES] = ["x", "y"];

const OUT_OF_RANGE: [&str; AXES] = [
    "x target is outside the workspace",
    "y target is outside the workspace",
];

/// The refusal of a command that needs absolute positions on an axis not yet referenced, per
/// axis.
pub const NOT_REFERENCED: [CommandError; AXES] = [
    CommandError::BadRequest(
        "x is not referenced: its encoder counts from an arbitrary zero; reference it first \
         (pas-cli reference --axis x, or the reference command)",
    ),
    CommandError::BadRequest(
        "y is not referenced: its encoder counts from an arbitrary zero; reference it first \
         (pas-cli reference --axis y, or the reference command)",
    ),
];

const MODE_OPEN: CommandError =
    CommandError::BadRequest("mode open has no reference to follow; set another mode first");

/// A learned correction is learned from the PI's effort.
pub const LEARN_NEEDS_PI: CommandError = CommandError::BadRequest(
    "learning a trajectory needs a mode with the PI (pi, pi-lffc or pi-nn); set one first",
);

/// A scan's correction is learned from the PI's effort.
pub const LEARN_SCAN_NEEDS_PI: CommandError = CommandError::BadRequest(
    "learning a scan needs a mode with the PI (pi, pi-lffc, pi-nn or pi-pim); set one first",
);

/// Applying a learned correction with none held.
/// `SetMode(pi-pim)` without a hysteresis model of every axis.
pub const NO_HYSTERESIS_MODEL: CommandError = CommandError::NotTrained(
    "mode pi-pim needs a hysteresis model of both axes; make one with `pas-cli calibrate \
     --hysteresis` (the calibrate command with hysteresis: true), or load weights that hold one",
);

pub const NO_LEARNED: CommandError = CommandError::BadRequest(
    "no learned correction is held; run the trajectory with --learn first, or load weights \
     that carry one",
);

/// Applying a learned correction to another trajectory or mode.
pub const LEARNED_OTHER: CommandError = CommandError::BadRequest(
    "the learned correction held was learned for another trajectory or mode (it needs the \
     same shape, size, centre, frequency and mode); learn this one with --learn",
);

/// Whether `activity` keeps `cmd` from running now: the one place "busy" is decided. A new
/// activity adds its arm here.
pub fn busy(activity: ActivityKind, cmd: CommandKind) -> Option<CommandError> {
    if cmd.always_accepted() {
        return None;
    }
    if let CommandKind::SetParam(param) = cmd {
        // Busy only while an activity that depends on the parameter runs.
        return param
            .spec()
            .class
            .blocks(activity)
            .then_some(CommandError::Param(ParamError::Busy { param, activity }));
    }
    match activity {
        ActivityKind::Idle | ActivityKind::Moving => None,
        ActivityKind::Tracking if cmd == CommandKind::ServoOn => None,
        ActivityKind::Tracking => {
            Some(CommandError::Busy("a trajectory is running; stop it first"))
        }
        ActivityKind::Scanning if cmd == CommandKind::ServoOn => None,
        ActivityKind::Scanning => Some(CommandError::Busy("a scan is running; stop it first")),
        ActivityKind::Training => Some(CommandError::Busy("training is running; stop it first")),
        ActivityKind::Calibrating => {
            Some(CommandError::Busy("calibration is running; stop it first"))
        }
        ActivityKind::Identifying => Some(CommandError::Busy(
            "identification is running; stop it first",
        )),
        ActivityKind::Referencing => {
            Some(CommandError::Busy("referencing is running; stop it first"))
        }
        ActivityKind::Waving if cmd == CommandKind::ServoOn => None,
        ActivityKind::Waving => Some(CommandError::Busy(
            "a wave is running; stop it first (pas-cli stop)",
        )),
    }
}

impl Stage {
    /// Checks a wave without changing anything: admitted as [`CommandKind::Wave`] (the servo
    /// on, not busy, no fault), a mode that follows a reference, every axis with a waveform
    /// referenced, and [`crate::wave::Wave::validate`] against the workspace, the soft limits
    /// and the encoder's speed. Allocation-free.
    pub fn validate_wave(&self, wave: &crate::wave::Wave) -> Result<(), CommandError> {
        self.admit(CommandKind::Wave)?;
        if self.mode == Mode::Open {
            return Err(MODE_OPEN);
        }
        if let Some(axis) = (0..AXES).find(|&a| wave.axes[a].is_some() && !self.referenced[a]) {
            return Err(NOT_REFERENCED[axis]);
        }
        wave.validate(
            &self.cfg.workspace,
            &self.soft,
            self.cfg.encoder_max_speed_um_per_s,
        )
        .map_err(CommandError::Wave)
    }

    /// The absolute target of a relative move by `delta_um` from the current target, checked
    /// against the workspace. An axis given `None` keeps its current target (a move in
    /// progress on it goes on to the same target).
    pub fn relative_target(
        &self,
        delta_um: &Axes<Option<f64>>,
    ) -> Result<Axes<Option<f64>>, CommandError> {
        if delta_um.iter().all(|d| d.is_none()) {
            return Err(CommandError::BadRequest("move names no axis"));
        }
        if delta_um.iter().flatten().any(|d| !d.is_finite()) {
            return Err(CommandError::BadRequest("move displacement is not finite"));
        }
        let ws = &self.cfg.workspace;
        let mut target = self.target_um.map(Some);
        for (axis, d) in delta_um.iter().enumerate() {
            if let Some(d) = *d {
                let from_um = self.target_um[axis];
                let t = from_um + d;
                // Unreferenced, the workspace's place is unknown: only its length bounds a
                // displacement.
                let inside = if self.referenced[axis] {
                    ws.contains(axis, t)
                } else {
                    d.abs() <= ws.max_um[axis] - ws.min_um[axis]
                };
                if !inside {
                    return Err(CommandError::RelativeOutOfRange {
                        axis,
                        from_um,
                        delta_um: d,
                        target_um: t,
                        min_um: ws.min_um[axis],
                        max_um: ws.max_um[axis],
                        soft: false,
                    });
                }
                if self.referenced[axis] && !self.soft.contains(axis, t) {
                    return Err(CommandError::RelativeOutOfRange {
                        axis,
                        from_um,
                        delta_um: d,
                        target_um: t,
                        min_um: self.soft.min_um[axis],
                        max_um: self.soft.max_um[axis],
                        soft: true,
                    });
                }
                target[axis] = Some(t);
            }
        }
        Ok(target)
    }

    /// Whether a command of this kind is admitted in the current state (rules 1–4 of the
    /// [module docs](self)); the parameters are not looked at.
    pub fn admit(&self, kind: CommandKind) -> Result<(), CommandError> {
        if kind.always_accepted() {
            return Ok(());
        }
        if let Some(f) = self.fault {
            return Err(CommandError::Fault(f));
        }
        if let Some(e) = busy(self.activity.kind(), kind) {
            return Err(e);
        }
        if kind.needs_servo() && !self.servo {
            return Err(SERVO_OFF);
        }
        Ok(())
    }

    /// Checks a command without changing anything (the rules of the [module docs](self)).
    pub fn validate(&self, cmd: &Command) -> Result<(), CommandError> {
        self.admit(cmd.kind())?;
        match cmd {
            Command::Move { target_um } => {
                if target_um.iter().all(|t| t.is_none()) {
                    return Err(CommandError::BadRequest("move names no axis"));
                }
                if target_um.iter().flatten().any(|t| !t.is_finite()) {
                    return Err(CommandError::BadRequest("move target is not finite"));
                }
                for (axis, t) in target_um.iter().enumerate() {
                    if let Some(t) = t {
                        if !self.referenced[axis] {
                            return Err(NOT_REFERENCED[axis]);
                        }
                        if !self.cfg.workspace.contains(axis, *t) {
                            return Err(CommandError::OutOfRange(OUT_OF_RANGE[axis]));
                        }
                        self.check_soft_limit(axis, *t)?;
                    }
                }
                if self.mode == Mode::Open {
                    return Err(MODE_OPEN);
                }
                Ok(())
            }
            Command::MoveBy { delta_um } => {
                self.relative_target(delta_um)?;
                if self.mode == Mode::Open {
                    return Err(MODE_OPEN);
                }
                Ok(())
            }
            Command::Drive { duty } => {
                if duty.iter().any(|d| !d.is_finite()) {
                    return Err(CommandError::BadRequest("drive duty is not finite"));
                }
                if duty.iter().any(|d| !(0.0..=1.0).contains(d)) {
                    return Err(CommandError::OutOfRange("drive duty must be in [0, 1]"));
                }
                Ok(())
            }
            Command::SetMode(m) => {
                if m.uses_nn() && !self.comp.is_trained() {
                    return Err(CommandError::NotTrained(
                        "the NN is untrained; train or load weights first",
                    ));
                }
                if m.uses_pim() && !self.hysteresis.complete() {
                    return Err(NO_HYSTERESIS_MODEL);
                }
                Ok(())
            }
            Command::LearnTrack { traj, learn } => {
                if !self.mode.uses_pi() {
                    return Err(LEARN_NEEDS_PI);
                }
                if let Some(axis) = self.referenced.iter().position(|r| !r) {
                    return Err(NOT_REFERENCED[axis]);
                }
                if !learn {
                    match &self.learned {
                        None => return Err(NO_LEARNED),
                        Some(l) if !l.serves(traj, self.mode) => return Err(LEARNED_OTHER),
                        Some(_) => {}
                    }
                }
                self.validate(&Command::Track(*traj))
            }
            Command::Track(traj) => {
                if self.mode == Mode::Open {
                    return Err(MODE_OPEN);
                }
                if let Some(axis) = self.referenced.iter().position(|r| !r) {
                    return Err(NOT_REFERENCED[axis]);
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
                    })?;
                let soft = self.soft;
                match traj.validate(&soft, self.cfg.encoder_max_speed_um_per_s) {
                    Err(TrajectoryError::OutOfRange { axis }) => {
                        Err(CommandError::TrackSoftLimit {
                            axis,
                            min_um: soft.min_um[axis],
                            max_um: soft.max_um[axis],
                        })
                    }
                    _ => Ok(()),
                }
            }
            Command::LearnScan { raster, frames } => {
                if !self.mode.uses_pi() {
                    return Err(LEARN_SCAN_NEEDS_PI);
                }
                if !(1..=super::activity::MAX_SCAN_FRAMES).contains(frames) {
                    return Err(CommandError::BadRequest(
                        "a learning scan runs 1 to 100 frames (learn)",
                    ));
                }
                self.validate(&Command::Scan(*raster))
            }
            Command::Scan(raster) => {
                if self.mode == Mode::Open {
                    return Err(MODE_OPEN);
                }
                if let Some(axis) = self.referenced.iter().position(|r| !r) {
                    return Err(NOT_REFERENCED[axis]);
                }
                let enc = self.cfg.encoder_max_speed_um_per_s;
                raster
                    .validate(&self.cfg.workspace, enc)
                    .map_err(CommandError::Scan)?;
                raster
                    .validate_within(&self.soft, true, enc)
                    .map_err(CommandError::Scan)?;
                raster
                    .validate_for_mode(self.mode, enc)
                    .map_err(CommandError::Scan)
            }
            Command::StartTraining { axes, budget_s } => {
                if !(budget_s.is_finite() && *budget_s > 0.0) {
                    return Err(CommandError::BadRequest(
                        "training budget must be finite and > 0",
                    ));
                }
                if !axes.iter().any(|&a| a) {
                    return Err(CommandError::BadRequest("training names no axis"));
                }
                if let Some(axis) = (0..AXES).find(|&a| axes[a] && !self.referenced[a]) {
                    return Err(NOT_REFERENCED[axis]);
                }
                Ok(())
            }
            Command::Calibrate => {
                if let Some(axis) = self.referenced.iter().position(|r| !r) {
                    return Err(NOT_REFERENCED[axis]);
                }
                let ws = &self.cfg.workspace;
                for axis in 0..AXES {
                    let l = self.ctrl[axis].lffc();
                    if !(ws.contains(axis, l.b_min_um) && ws.contains(axis, l.b_max_um)) {
                        return Err(CommandError::OutOfRange(
                            "LFFC boundaries leave the workspace",
                        ));
                    }
                }
                Ok(())
            }
            Command::CalibrateHysteresis { axes } => {
                if !axes.iter().any(|&a| a) {
                    return Err(CommandError::BadRequest(
                        "calibrate --hysteresis names no axis",
                    ));
                }
                if let Some(axis) = (0..AXES).find(|&a| axes[a] && !self.referenced[a]) {
                    return Err(NOT_REFERENCED[axis]);
                }
                Ok(())
            }
            Command::Identify { axes } => {
                if !axes.iter().any(|&a| a) {
                    return Err(CommandError::BadRequest("identify names no axis"));
                }
                if let Some(axis) = (0..AXES).find(|&a| axes[a] && !self.referenced[a]) {
                    return Err(NOT_REFERENCED[axis]);
                }
                let ws = &self.cfg.workspace;
                let room = self.cfg.identify.max_excursion_um;
                for axis in 0..AXES {
                    let r = self.reference_um[axis];
                    if axes[axis] && !(ws.contains(axis, r - room) && ws.contains(axis, r + room)) {
                        return Err(CommandError::OutOfRange(
                            "identify needs the stage at least identify.max_excursion_um \
                             inside the workspace; move there first",
                        ));
                    }
                }
                Ok(())
            }
            Command::Reference { axes } => {
                if !axes.iter().any(|&a| a) {
                    return Err(CommandError::BadRequest("reference names no axis"));
                }
                Ok(())
            }
            Command::SetParam { param, value } => self.check_param(*param, *value),
            Command::Servo(_)
            | Command::Stop
            | Command::Reset
            | Command::StopTraining
            | Command::Fault(_) => Ok(()),
        }
    }
}
