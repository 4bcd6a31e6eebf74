//! What the stage reports: latched faults ([`FaultKind`]), events ([`StageEvent`]), the
//! per-tick record ([`Sample`], [`Tick`]), the state snapshot ([`StageStatus`]) and the small
//! fixed-capacity event queue the tick drains.

use super::activity::ActivityKind;
use super::activity::IdentifyStop;
use crate::identify::{RelayMeasurement, ResponsePoint};
use crate::lffc::LffcConfig;
use crate::train::{TrainProgress, TrainStopReason};
use crate::types::{Axes, Mode};

use serde::{Deserialize, Serialize};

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
    /// All axes of the last `Move` are on target: inside their settle window for their
    /// settle time (see [`super::settle`]).
    MoveSettled {
        /// Per axis, from the tick that applied the move to the tick the position entered
        /// the window and stayed, s of loop time.
        settle_s: Axes<f64>,
    },
    /// A trajectory finished (errors over its measured window).
    TrackDone {
        /// Max |ref − act| per axis, µm.
        max_error_um: Axes<f64>,
        /// RMS of ref − act per axis, µm.
        rms_error_um: Axes<f64>,
    },
    /// A wave ended ([`super::activity::waving`]): at the end of its cycles, or ended early
    /// (`stopped`: a `stop`, `servo off` or fault; how a continuous wave ends).
    WaveDone {
        /// Max |ref − act| per axis over the measured cycles, µm.
        max_error_um: Axes<f64>,
        /// RMS of ref − act per axis over the measured cycles, µm.
        rms_error_um: Axes<f64>,
        /// Periods of the wave measured.
        cycles: f64,
        /// Ended early.
        stopped: bool,
    },
    /// A measured period of a learning trajectory ended (its errors; the correction it ran
    /// with).
    LearnCycle {
        /// The period, from 1.
        cycle: u64,
        /// Max |ref − act| per axis over the period, µm.
        max_error_um: Axes<f64>,
        /// RMS of ref − act per axis over the period, µm.
        rms_error_um: Axes<f64>,
        /// Largest |correction| per axis during the period, duty.
        peak_correction_duty: Axes<f64>,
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
    /// Identification measured a point of an axis's frequency response.
    IdentifyPoint {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// The point.
        point: ResponsePoint,
    },
    /// Identification measured an axis's relay limit cycle.
    IdentifyRelay {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// The cycle.
        relay: RelayMeasurement,
    },
    /// Identification ended (its points and relays came before, as events).
    IdentifyDone {
        /// The axes asked for.
        axes: Axes<bool>,
        /// The operating point held, µm.
        operating_point_um: Axes<f64>,
        /// Why it ended early (`None`: complete).
        stopped: Option<IdentifyStop>,
    },
    /// The hysteresis sweep ended; its samples are in the stage's record
    /// ([`super::Stage::sweep`]), to be fitted off the control thread.
    HysteresisSwept {
        /// The axes swept.
        axes: Axes<bool>,
        /// Samples recorded.
        samples: u32,
    },
    /// A reference run ended: the selected axes' zero was taken at the negative stop.
    ReferenceDone {
        /// The axes referenced.
        axes: Axes<bool>,
        /// The shift added to each referenced axis's measured position, µm (0 for the
        /// others).
        shift_um: Axes<f64>,
    },
    /// A line of a raster scan starts: the first tick of its useful part
    /// ([`super::activity::scanning`]).
    ScanLineStart {
        /// The line, from 0.
        line: u32,
    },
    /// A line of a raster scan ended: the errors over its useful part.
    ScanLine {
        /// The line, from 0.
        line: u32,
        /// Max |ref − act| per axis, µm.
        max_error_um: Axes<f64>,
        /// RMS of ref − act per axis, µm.
        rms_error_um: Axes<f64>,
    },
    /// A frame of a learning scan ended ([`super::activity::scan_learning`]): the errors over
    /// the useful parts of its lines and the correction's peak after learning from it.
    ScanFrame {
        /// The frame, from 1.
        frame: u32,
        /// Max |ref − act| per axis, µm.
        max_error_um: Axes<f64>,
        /// RMS of ref − act per axis, µm.
        rms_error_um: Axes<f64>,
        /// Largest |correction| per axis after the frame's update, duty.
        peak_correction_duty: Axes<f64>,
    },
    /// A raster scan finished, or — `stopped` — was ended early (`stop`, `servo off`, a
    /// fault): the errors over the useful parts of the lines measured to their end.
    ScanDone {
        /// Lines measured to their end.
        lines: u32,
        /// Max |ref − act| per axis, µm.
        max_error_um: Axes<f64>,
        /// RMS of ref − act per axis, µm.
        rms_error_um: Axes<f64>,
        /// Ended early (a line cut short is not counted).
        stopped: bool,
    },
    /// A fault was latched.
    Fault(FaultKind),
    /// The mode changed.
    ModeChanged(Mode),
    /// A runtime parameter was set ([`super::params`]).
    ParamChanged {
        /// The parameter.
        param: super::params::Param,
        /// Its value before.
        old: super::params::ParamValue,
        /// Its value now.
        new: super::params::ParamValue,
    },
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
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tick {
    /// Duties to write, finite and in [0, 1].
    pub duty: Axes<f64>,
    /// The recording record.
    pub sample: Sample,
    /// The tick's first event, if one happened. The others of the same tick (at most
    /// [`MAX_TICK_EVENTS`] in all) stay queued: [`super::Stage::pop_event`] takes them
    /// before the next tick (the daemon's control thread does, so that every event leaves
    /// with its tick), or they come out one per tick on the following ticks.
    pub event: Option<StageEvent>,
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
    /// Per axis: servo on, motion finished and the position inside the settle window for
    /// the settle time (see [`super::settle`]).
    pub on_target: Axes<bool>,
    /// The NN compensator is trained.
    pub trained: bool,
    /// What the stage is doing.
    pub activity: ActivityKind,
    /// Turning value per axis, µm.
    pub turning_um: Axes<f64>,
    /// LFFC in use per axis.
    pub lffc: Axes<LffcConfig>,
    /// Per axis: the position is absolute — referenced, or read by a sensor that needs no
    /// referencing ([`super::Stage::require_reference`]).
    pub referenced: Axes<bool>,
    /// Per axis: a hysteresis model for `pi-pim` is held.
    pub hysteresis_model: Axes<bool>,
    /// Per axis: the notch is in the servo path now (it filters the feedback whenever the
    /// axis runs closed loop) — `x.notch.enabled`, the mode's
    /// damping below `notch.below_damping`, or a learning trajectory's `learn.notch`
    /// (the controller's notch is present, whatever switched it on).
    pub notch_on: Axes<bool>,
}

/// The most events the stage holds between two takes: a tick's events beyond it push out
/// the oldest. A tick makes a few at most (its commands' and its activity's, a fault).
pub const MAX_TICK_EVENTS: usize = 8;

/// Small fixed-capacity event queue (no heap).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Events {
    buf: [Option<StageEvent>; MAX_TICK_EVENTS],
    head: usize,
    len: usize,
}

impl Events {
    pub(crate) fn new() -> Events {
        Events {
            buf: [None; MAX_TICK_EVENTS],
            head: 0,
            len: 0,
        }
    }

    pub(crate) fn push(&mut self, e: StageEvent) {
        if self.len == self.buf.len() {
            // Full: drop the oldest (events are also reflected in the status).
            self.head = (self.head + 1) % self.buf.len();
            self.len -= 1;
        }
        let idx = (self.head + self.len) % self.buf.len();
        self.buf[idx] = Some(e);
        self.len += 1;
    }

    pub(crate) fn pop(&mut self) -> Option<StageEvent> {
        if self.len == 0 {
            return None;
        }
        let e = self.buf[self.head].take();
        self.head = (self.head + 1) % self.buf.len();
        self.len -= 1;
        e
    }
}
