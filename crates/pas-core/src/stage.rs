//! The two-axis stage controller that the daemon's control thread and the experiments run.
//!
//! [`Stage`] owns everything the control thread does between "read plant" and "write plant":
//! command handling and validation, encoder-fault detection, setpoints, the controllers of
//! both axes and the output limiter. It is plain data and math: no I/O, no clock (time comes
//! in as `dt_s`), no allocation in [`Stage::tick`].

use crate::lffc::LffcConfig;
use crate::limiter::{Limiter, LimiterConfig};
use crate::pi::{Pi, PiConfig};
use crate::types::{Axes, Mode, Workspace, AXES};
use serde::{Deserialize, Serialize};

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
    /// Mode at start.
    pub mode: Mode,
    /// Fastest motion the encoder can follow, µm/s (the paper: 6.1 mm/s at 100 kHz sampling);
    /// a faster apparent jump between two ticks is an encoder fault.
    pub encoder_max_speed_um_per_s: f64,
    /// Duty the stage ramps to in its safe state (0.5 = 0 V on the bridge driver).
    pub safe_duty: f64,
    /// Rate of the ramp to `safe_duty`, duty per second.
    pub safe_ramp_duty_per_s: f64,
    /// |ref − act| within which an axis is on target, µm.
    pub on_target_tolerance_um: f64,
}

impl Default for StageConfig {
    fn default() -> Self {
        StageConfig {
            workspace: Workspace::default(),
            lffc: [LffcConfig::default(); AXES],
            pi: [PiConfig::default(); AXES],
            limiter: LimiterConfig::default(),
            mode: Mode::PiLffc,
            encoder_max_speed_um_per_s: 6100.0,
            safe_duty: 0.5,
            safe_ramp_duty_per_s: 1.0,
            on_target_tolerance_um: 0.1,
        }
    }
}

/// A shaped trajectory for `Track`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum Trajectory {
    /// Circle: x = cx + r·cos θ, y = cy + r·sin θ (the paper's TT: r = 7.5 µm, 2 Hz).
    Circle {
        /// Radius, µm.
        radius_um: f64,
        /// Revolutions per second, Hz.
        freq_hz: f64,
        /// Centre, µm.
        center_um: Axes<f64>,
        /// Number of revolutions measured.
        cycles: f64,
    },
    /// Sine per axis: p = c + A·sin(θ + φ).
    Sine {
        /// Amplitude per axis, µm (0 keeps the axis at its centre).
        amplitude_um: Axes<f64>,
        /// Frequency, Hz.
        freq_hz: f64,
        /// Centre per axis, µm.
        center_um: Axes<f64>,
        /// Phase per axis, radians.
        phase_rad: Axes<f64>,
        /// Number of periods measured.
        cycles: f64,
    },
}

/// A command to the stage. No heap except the compensator a `LoadWeights` carries.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// Shaped move to an absolute target; `None` leaves that axis where it is.
    Move {
        /// Target per axis, µm.
        target_um: Axes<Option<f64>>,
    },
    /// Open-loop duties; switches the servo off.
    Drive {
        /// Duty per axis, 0..1.
        duty: Axes<f64>,
    },
    /// Controller mode of both axes.
    SetMode(Mode),
    /// Servo on (closed loop in the current mode, bumpless) or off (hold the last duty).
    Servo(bool),
    /// Abort any move, trajectory, training or calibration and hold where the stage is.
    Stop,
    /// Clear a latched fault (the servo stays off).
    Reset,
    /// Run a trajectory.
    Track(Trajectory),
    /// Calibrate the LFFC boundary pairs on the plant.
    Calibrate,
    /// Fault reported by the caller (e.g. missed deadlines).
    Fault(FaultKind),
}

/// Why a command was refused. [`CommandError::code`] gives the protocol's error code.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CommandError {
    /// A target outside the workspace.
    #[error("{0}")]
    OutOfRange(&'static str),
    /// A malformed parameter (non-finite number, bad duty, ...).
    #[error("{0}")]
    BadRequest(&'static str),
    /// The stage is busy (training, calibrating).
    #[error("{0}")]
    Busy(&'static str),
    /// A fault is latched; `Reset` first.
    #[error("fault latched: {0}; send reset first")]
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
#[serde(tag = "event", rename_all = "snake_case")]
pub enum StageEvent {
    /// All axes of the last `Move` are on target.
    MoveSettled,
    /// A trajectory finished.
    TrackDone {
        /// Max |ref − act| per axis, µm.
        max_error_um: Axes<f64>,
        /// RMS of ref − act per axis, µm.
        rms_error_um: Axes<f64>,
    },
    /// Calibration finished and the LFFC was updated.
    CalibrationDone {
        /// The measured boundary pairs.
        lffc: Axes<LffcConfig>,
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
    /// Measured position per axis, µm.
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
    /// Mode.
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
    /// An event, if one happened.
    pub event: Option<StageEvent>,
}

/// A snapshot of the stage state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StageStatus {
    /// Last measured position, µm.
    pub position_um: Axes<f64>,
    /// Reference, µm.
    pub reference_um: Axes<f64>,
    /// Last duty written.
    pub duty: Axes<f64>,
    /// Mode.
    pub mode: Mode,
    /// Servo on.
    pub servo: bool,
    /// Latched fault.
    pub fault: Option<FaultKind>,
    /// Training running.
    pub training: bool,
    /// |ref − act| within tolerance per axis.
    pub on_target: Axes<bool>,
    /// The NN compensator is trained.
    pub trained: bool,
}

/// The two-axis stage controller.
#[derive(Debug, Clone)]
pub struct Stage {
    cfg: StageConfig,
    mode: Mode,
    servo: bool,
    fault: Option<FaultKind>,
    reference_um: Axes<f64>,
    position_um: Axes<f64>,
    have_position: bool,
    pi: Axes<Pi>,
    limiter: Axes<Limiter>,
    open_duty: Axes<f64>,
    t_s: f64,
    pending: Option<StageEvent>,
    moving: bool,
}

impl Stage {
    /// A stage with the servo off, holding `cfg.safe_duty`.
    pub fn new(cfg: &StageConfig, _seed: u64) -> Stage {
        Stage {
            cfg: cfg.clone(),
            mode: cfg.mode,
            servo: false,
            fault: None,
            reference_um: [0.0; AXES],
            position_um: [0.0; AXES],
            have_position: false,
            pi: [Pi::new(cfg.pi[0]), Pi::new(cfg.pi[1])],
            limiter: [Limiter::new(cfg.limiter, cfg.safe_duty); AXES],
            open_duty: [cfg.safe_duty; AXES],
            t_s: 0.0,
            pending: None,
            moving: false,
        }
    }

    /// Checks a command without changing anything.
    pub fn validate(&self, cmd: &Command) -> Result<(), CommandError> {
        match cmd {
            Command::Fault(_) | Command::Reset | Command::Stop => Ok(()),
            _ if self.fault.is_some() => Err(CommandError::Fault(self.fault.unwrap())),
            Command::Move { target_um } => {
                for (axis, t) in target_um.iter().enumerate() {
                    if let Some(t) = t {
                        if !t.is_finite() {
                            return Err(CommandError::BadRequest("move target is not finite"));
                        }
                        if !self.cfg.workspace.contains(axis, *t) {
                            return Err(CommandError::OutOfRange(
                                "move target is outside the workspace",
                            ));
                        }
                    }
                }
                if self.mode == Mode::Open {
                    return Err(CommandError::BadRequest(
                        "mode open has no reference; set another mode first",
                    ));
                }
                Ok(())
            }
            Command::Drive { duty } => {
                if duty
                    .iter()
                    .all(|d| d.is_finite() && (0.0..=1.0).contains(d))
                {
                    Ok(())
                } else {
                    Err(CommandError::BadRequest(
                        "drive duty must be finite and in [0, 1]",
                    ))
                }
            }
            Command::SetMode(_) | Command::Servo(_) | Command::Calibrate | Command::Track(_) => {
                Ok(())
            }
        }
    }

    /// Applies a command (re-checks it first).
    pub fn apply(&mut self, cmd: Command) -> Result<(), CommandError> {
        self.validate(&cmd)?;
        match cmd {
            Command::Move { target_um } => {
                self.engage_if_off();
                for axis in 0..AXES {
                    if let Some(t) = target_um[axis] {
                        self.reference_um[axis] = t;
                    }
                }
                self.moving = true;
            }
            Command::Drive { duty } => {
                self.servo = false;
                self.open_duty = duty;
            }
            Command::SetMode(m) => {
                self.mode = m;
                self.pending = Some(StageEvent::ModeChanged(m));
                if self.servo {
                    self.servo = false;
                    self.engage_if_off();
                }
            }
            Command::Servo(on) => {
                if on {
                    self.engage_if_off();
                } else {
                    self.servo = false;
                    self.open_duty = self.last_duty();
                }
            }
            Command::Stop => {
                self.moving = false;
            }
            Command::Reset => {
                self.fault = None;
            }
            Command::Fault(kind) => self.latch(kind),
            Command::Track(_) | Command::Calibrate => {}
        }
        Ok(())
    }

    fn last_duty(&self) -> Axes<f64> {
        [self.limiter[0].last_duty(), self.limiter[1].last_duty()]
    }

    fn engage_if_off(&mut self) {
        if self.servo {
            return;
        }
        self.servo = true;
        let last = self.last_duty();
        for axis in 0..AXES {
            if self.have_position {
                self.reference_um[axis] = self.position_um[axis];
            }
            let ff = if self.mode.uses_lffc() {
                self.cfg.lffc[axis].output(self.reference_um[axis])
            } else {
                0.0
            };
            self.pi[axis].engage(0.0, last[axis] - ff, -ff, 1.0 - ff);
        }
    }

    fn latch(&mut self, kind: FaultKind) {
        if self.fault.is_none() {
            self.fault = Some(kind);
            self.pending = Some(StageEvent::Fault(kind));
        }
        self.servo = false;
        self.moving = false;
        self.open_duty = self.last_duty();
    }

    /// One control tick: `measured_um` is `None` when the plant read failed.
    pub fn tick(&mut self, measured_um: Option<Axes<f64>>, dt_s: f64) -> Tick {
        self.t_s += dt_s;
        match measured_um {
            None => self.latch(FaultKind::EncoderRead),
            Some(p) if p.iter().any(|v| !v.is_finite()) => self.latch(FaultKind::EncoderNonFinite),
            Some(p) => {
                if self.have_position {
                    let max_step = self.cfg.encoder_max_speed_um_per_s * dt_s;
                    if (0..AXES).any(|a| (p[a] - self.position_um[a]).abs() > max_step) {
                        self.latch(FaultKind::EncoderJump);
                    }
                }
                self.position_um = p;
                self.have_position = true;
            }
        }
        let mut lffc = [0.0; AXES];
        let mut pterm = [0.0; AXES];
        let mut iterm = [0.0; AXES];
        let mut duty = [0.0; AXES];
        for axis in 0..AXES {
            let raw = if self.fault.is_some() {
                let step = self.cfg.safe_ramp_duty_per_s * dt_s;
                let d = self.limiter[axis].last_duty();
                d + (self.cfg.safe_duty - d).clamp(-step, step)
            } else if self.servo && self.mode != Mode::Open {
                let ff = if self.mode.uses_lffc() {
                    self.cfg.lffc[axis].output(self.reference_um[axis])
                } else {
                    0.0
                };
                lffc[axis] = ff;
                if self.mode.uses_pi() {
                    let e = self.reference_um[axis] - self.position_um[axis];
                    let out = self.pi[axis].update(e, dt_s, -ff, 1.0 - ff);
                    pterm[axis] = out.p;
                    iterm[axis] = out.i;
                    ff + out.output
                } else {
                    ff
                }
            } else {
                self.open_duty[axis]
            };
            let l = self.limiter[axis].apply(raw, dt_s);
            if l.non_finite {
                self.latch(FaultKind::OutputNonFinite);
            }
            duty[axis] = l.duty;
        }
        let status = self.status();
        if self.moving && status.on_target.iter().all(|&b| b) {
            self.moving = false;
            if self.pending.is_none() {
                self.pending = Some(StageEvent::MoveSettled);
            }
        }
        Tick {
            duty,
            sample: Sample {
                t_s: self.t_s,
                reference_um: self.reference_um,
                position_um: self.position_um,
                duty,
                lffc,
                nn: [0.0; AXES],
                p: pterm,
                i: iterm,
                turning_um: self.position_um,
                mode: self.mode,
                servo: self.servo,
                training: false,
                fault: self.fault,
            },
            event: self.pending.take(),
        }
    }

    /// A snapshot of the stage state.
    pub fn status(&self) -> StageStatus {
        let mut on_target = [false; AXES];
        for (axis, on) in on_target.iter_mut().enumerate() {
            *on = self.servo
                && (self.reference_um[axis] - self.position_um[axis]).abs()
                    <= self.cfg.on_target_tolerance_um;
        }
        StageStatus {
            position_um: self.position_um,
            reference_um: self.reference_um,
            duty: self.last_duty(),
            mode: self.mode,
            servo: self.servo,
            fault: self.fault,
            training: false,
            on_target,
            trained: false,
        }
    }
}
