//! The two-axis stage controller that the daemon's control thread and the experiments run.
//!
//! [`Stage`] owns what the control thread does between "read plant" and "write plant". It is
//! plain data and math: no I/O, no clock (time comes in as `dt_s`), no allocation in
//! [`Stage::tick`]. Its parts:
//! - [`config`] — [`StageConfig`] and its typed validation error;
//! - [`command`] — [`Command`], [`CommandError`] and the admission rules (busy is decided
//!   there, in one place; nothing switches the servo on implicitly);
//! - [`activity`] — what the stage is doing: exactly one [`Activity`] (idle, move, track,
//!   train, calibrate, identify, reference, scan, wave), each a self-contained state machine
//!   in its own module;
//! - [`report`] — faults, events, the per-tick [`Sample`] and the [`StageStatus`];
//! - [`tuning`] — [`Stage::apply_tuning`]: an axis's PI gains, shaping mode and driver lag
//!   replaced at run time;
//! - [`params`] — runtime parameters ([`Param`]): names, units, ranges, docs, and what a
//!   [`Command::SetParam`] changes (bumplessly, at a tick boundary); the soft limits;
//! - [`settle`] — the on-target rule (a window held for a settle time, per axis) and the
//!   clock that measures a move's settle time;
//! - this module — the tick, the fault latch, the encoder check and the axis control.
//!
//! # Facts from the plant
//! The plant backend owns its safe duty and its position resolution ([`PlantFacts`]); the
//! stage takes them at construction. Faults and shutdown ramp to that safe duty; the encoder
//! jump allowance and the default settle window are two counts of that resolution.
//!
//! # Tick
//! 1. Check the measurement: a read failure (`None`), a non-finite value, or a jump faster
//!    than `encoder_max_speed_um_per_s` (plus two counts for quantization and noise) latches a
//!    [`FaultKind`].
//! 2. Update the turning-value trackers with the valid position.
//! 3. With the servo on and no fault, update each axis's settle clock (the position against
//!    the target), then advance the activity: it sets the reference, the target
//!    and optionally per-axis modes (training: `pi` / `lffc-nn`; calibration: `pi`).
//! 4. NN feedforward (both axes, one call) when a mode uses it.
//! 5. Per axis [`AxisController`]: LFFC + NN + PI, limiter. A mode switch engages the PI
//!    bumplessly; a switch from closed loop to an open-loop feedforward mode blends the
//!    duty over `mode_blend_s` (a raised cosine) instead of stepping it. With
//!    `[stage.model_feedback]` on and a model held, `pi-pim` (and optionally the other PI
//!    modes) holds and moves with the PI in position units through the model's inverse
//!    ([`crate::model_feedback`]; by default without the mode's feedforward); the model's
//!    state then advances with the duty written.
//!
//! # Stop
//! `Stop` ends any activity in the tick it is applied — a training too — and holds: the
//! reference stays where it is (a move or trajectory freezes), or, after a training whose
//! axes may have run open loop, it becomes the measured position. `Servo(false)` ends the
//! activity the same way and holds the last duty.
//!
//! # Faults and the safe state
//! A fault switches the servo off, aborts the activity (training ends with `requested`)
//! and then ramps the duty from its last value to the plant's safe duty at
//! `safe_ramp_duty_per_s` (default 0.5 duty/s): the actuator is relieved without the violent
//! jump a direct write of the safe duty would be (on the steep part of the hysteresis 0.1
//! duty is ~20 µm, and a step rings the flexure). The fault stays latched, reported in every
//! [`Sample`] and in [`StageStatus`], until `Reset`; after `Reset` the servo is still off, a
//! ramp to the safe duty still under way goes on, and the duty then holds.
//! [`Stage::enter_safe_state`] makes the same ramp at shutdown, without a fault.
//!
//! # Weights
//! The compensator is fixed-size data: [`Stage::load_weights`] takes one by value (the old
//! one is dropped, which frees nothing), [`Stage::compensator`] lends the one in use (a
//! `clone` of it is a plain copy, no heap).
//!
//! # Default PI gains
//! See [`crate::pi::PiConfig::default`].

// Per-axis index loops read like the paper's per-DOF equations.
#![allow(clippy::needless_range_loop)]

pub mod activity;
pub mod command;
pub mod config;
pub mod params;
pub mod report;
pub mod settle;
pub mod tuning;

#[cfg(test)]
mod tests;

use crate::compensator::{Compensator, NnVariant};
use crate::controller::AxisController;
use crate::gain_schedule::{GainSchedule, DEFAULT_REFERENCE_SLOPE_UM_PER_DUTY};
use crate::hysteresis::{HysteresisModel, ModelState, SweepRecord};
use crate::lffc::LffcConfig;
use crate::model_feedback::StateInput;
use crate::setpoint::MoveLimits;
use crate::shaper::Shaper;
use crate::turning::TurningTracker;
use crate::types::{Axes, Mode, AXES};
use std::f64::consts::PI;

pub use crate::setpoint::Trajectory;
pub use activity::{
    Activity, ActivityKind, CalibrateActivity, IdentifyActivity, IdentifyConfig, IdentifyStop,
    LearnActivity, LearnedCorrection, LearnedScan, MoveActivity, ReferenceActivity,
    ReferenceConfig, ScanActivity, ScanLearnActivity, TrackActivity, TrainActivity, WaveActivity,
};
pub use command::{Command, CommandError, CommandKind, SERVO_OFF};

/// What a weights file holds, as the stage uses it: the compensator (the NN) and the learned
/// correction of a repeated trajectory, which was learned on top of that compensator's
/// feedforward and is loaded and saved with it ([`crate::weights`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Weights {
    /// The NN compensator.
    pub compensator: Compensator,
    /// The learned correction, if one is held.
    pub learned: Option<LearnedCorrection>,
    /// The identified hysteresis model of `pi-pim`, if one is held (loading weights without
    /// one keeps the model held).
    pub hysteresis: Option<HysteresisModel>,
}

impl From<Compensator> for Weights {
    /// A compensator with no learned correction.
    fn from(compensator: Compensator) -> Weights {
        Weights {
            compensator,
            learned: None,
            hysteresis: None,
        }
    }
}

pub use config::{CalibrateConfig, ConfigError, StageConfig};
pub use params::{Param, ParamError, ParamRange, ParamValue, ParamValues, PARAM_COUNT};
pub use report::{FaultKind, Sample, StageEvent, StageStatus, Tick, MAX_TICK_EVENTS};
pub use settle::{SettleClock, SettleConfig, SettleRule, Settled};
pub use tuning::AxisTuning;

use report::Events;

/// What the stage takes from the plant backend, which owns these facts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantFacts {
    /// Duty of each axis's safe state (0 V on the driver): where faults and shutdown ramp
    /// the output to.
    pub safe_duty: Axes<f64>,
    /// Position resolution, µm per encoder count.
    pub resolution_um: f64,
}

/// Effective per-axis control this tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum AxisMode {
    /// Servo off (or faulted): hold / ramp the open-loop duty.
    Hold,
    /// Servo on in a mode.
    Run(Mode),
    /// Servo on in a mode with PI, the feedback linearized by the hysteresis model
    /// ([`crate::model_feedback`]).
    Linear(Mode),
}

/// The two-axis stage controller. See the [module docs](self).
#[derive(Debug, Clone)]
pub struct Stage {
    cfg: StageConfig,
    facts: PlantFacts,
    /// Per-axis on-target rule and the settle time of the last move.
    settle: Axes<SettleClock>,
    /// The tick period of the last tick (the settle clock's half-tick slack).
    dt_s: f64,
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
    /// The input shaper of each axis's moves (from `cfg.shaping`).
    shapers: Axes<Shaper>,
    /// The limits each axis's moves are planned with (`cfg.profile` resolved for the
    /// encoder's speed and the axis's driver lag).
    move_limits: Axes<MoveLimits>,
    /// Velocity of the reference this tick (from the activity), µm/s: the feedforward leads
    /// by `driver_lag_s` times it.
    velocity_um_per_s: Axes<f64>,
    turning: Axes<TurningTracker>,
    comp: Compensator,
    /// Open-loop duty target (servo off) and where a fault ramps to.
    open_target: Axes<f64>,
    open_rate_duty_per_s: f64,
    prev_mode: Axes<AxisMode>,
    /// Raised-cosine blend per axis: (from duty, elapsed s), active while elapsed < blend.
    blend: Axes<Option<(f64, f64)>>,
    /// The duty the activity drives open loop this tick, per axis (referencing).
    activity_duty: Axes<Option<f64>>,
    /// Added to the plant's reading per axis (the zero a reference run took), µm.
    position_offset_um: Axes<f64>,
    /// Per axis: the plant's reading is relative to an arbitrary zero until referenced.
    needs_reference: Axes<bool>,
    /// Per axis: referenced (or not needing it).
    referenced: Axes<bool>,
    /// The soft limits of motion commands, inside the workspace ([`params`]).
    soft: crate::types::Workspace,
    t_s: f64,
    events: Events,
    /// The correction of the last learning trajectory (kept when it ended or was stopped;
    /// replaced by the next learning, or by [`Stage::load_learned`]).
    learned: Option<LearnedCorrection>,
    /// The correction of the last learning scan (kept when it ended or was stopped; replaced
    /// by the next learning scan).
    learned_scan: Option<LearnedScan>,
    /// Per axis, the notch was switched on for a learning trajectory (`learn.notch`) and is
    /// switched off again when it ends.
    learn_notch: Axes<bool>,
    /// The identified hysteresis model of `pi-pim` ([`Stage::load_hysteresis`]).
    hysteresis: HysteresisModel,
    /// Per axis, the model's state: advanced with the duty written every tick while a model
    /// is held, so that `pi-pim` engages with the input history the plant remembers.
    pim_state: Axes<ModelState>,
    /// What the last hysteresis sweep recorded (allocated once, at construction).
    sweep: Box<SweepRecord>,
    /// Per axis, the smoothed scale of the PI's gains ([`crate::gain_schedule`]).
    gains: Axes<GainSchedule>,
}

impl Stage {
    /// A stage with the servo off, at `cfg.initial_duty` (ramping to the plant's safe duty
    /// if `cfg.start_in_safe_state`). `seed` seeds the NN's initial weights and the training
    /// pairs. `cfg` should have passed [`StageConfig::validate`].
    pub fn new(cfg: &StageConfig, facts: PlantFacts, seed: u64) -> Stage {
        let comp = Compensator::new(&cfg.nn, seed);
        let mode = match cfg.mode {
            Mode::LffcNn => Mode::Lffc,
            // Neither the NN nor a hysteresis model is held yet.
            Mode::PiNn | Mode::PiPim => Mode::PiLffc,
            m => m,
        };
        let mut safe = facts.safe_duty;
        for d in safe.iter_mut() {
            *d = if d.is_finite() {
                d.clamp(0.0, 1.0)
            } else {
                0.5
            };
        }
        let facts = PlantFacts {
            safe_duty: safe,
            ..facts
        };
        let d0 = if cfg.initial_duty.is_finite() {
            cfg.initial_duty.clamp(0.0, 1.0)
        } else {
            0.0
        };
        let mk = |a: usize| {
            let mut c = AxisController::new(cfg.lffc[a], cfg.pi[a], cfg.limiter, d0);
            let n = cfg.shaping.notch[a];
            if cfg.shaping.notch_on(a) {
                c.set_notch(Some(cfg.shaping.notch_frequency_hz(a)), n.width_hz);
            }
            c
        };
        let limits = |a: usize| {
            cfg.profile
                .limits(cfg.encoder_max_speed_um_per_s, cfg.shaping.driver_lag_s[a])
        };
        let centre = |a: usize| 0.5 * (cfg.workspace.min_um[a] + cfg.workspace.max_um[a]);
        Stage {
            cfg: cfg.clone(),
            facts,
            settle: [0, 1].map(|a| SettleClock::new(cfg.settle[a].rule(facts.resolution_um))),
            dt_s: 0.0,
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
            shapers: [0, 1].map(|a| Shaper::new(cfg.shaping.shaper, cfg.shaping.mode[a])),
            move_limits: [limits(0), limits(1)],
            velocity_um_per_s: [0.0; AXES],
            turning: [TurningTracker::new(cfg.turning.threshold_um(facts.resolution_um), 0.0);
                AXES],
            comp,
            open_target: if cfg.start_in_safe_state {
                safe
            } else {
                [d0; AXES]
            },
            open_rate_duty_per_s: cfg.safe_ramp_duty_per_s,
            prev_mode: [AxisMode::Hold; AXES],
            blend: [None; AXES],
            activity_duty: [None; AXES],
            position_offset_um: [0.0; AXES],
            needs_reference: [false; AXES],
            referenced: [true; AXES],
            soft: params::initial_soft_limits(cfg),
            t_s: 0.0,
            events: Events::new(),
            learned: None,
            learned_scan: None,
            learn_notch: [false; AXES],
            hysteresis: HysteresisModel::default(),
            pim_state: [ModelState::default(); AXES],
            sweep: Box::default(),
            gains: [GainSchedule::default(); AXES],
        }
    }

    /// The configuration in use (the LFFC in it is the one from start; see
    /// [`StageStatus::lffc`] for the one in use after a calibration).
    pub fn config(&self) -> &StageConfig {
        &self.cfg
    }

    /// The facts taken from the plant.
    pub fn plant_facts(&self) -> PlantFacts {
        self.facts
    }

    /// The on-target rule per axis (the configured window, or two counts of the plant's
    /// resolution, held for the settle time).
    pub fn settle_rule(&self) -> Axes<SettleRule> {
        [self.settle[0].rule(), self.settle[1].rule()]
    }

    /// Declares which axes read an arbitrary zero until referenced (a plant with incremental
    /// encoders: [`Command::Reference`]); until then absolute moves, trajectories, training
    /// and calibration are refused on them. Call before the first tick.
    pub fn require_reference(&mut self, axes: Axes<bool>) {
        self.needs_reference = axes;
        self.referenced = axes.map(|n| !n);
    }

    /// Drops the events queued so far (those of the start-up settings, applied before the
    /// first tick, when no one listens yet); returns how many there were.
    pub fn discard_events(&mut self) -> usize {
        let mut n = 0;
        while self.events.pop().is_some() {
            n += 1;
        }
        n
    }

    /// The next event still queued after [`Stage::tick`] handed out its first
    /// ([`Tick::event`]), in the order they happened; `None` when every one has been taken.
    /// Allocation-free.
    #[inline]
    pub fn pop_event(&mut self) -> Option<StageEvent> {
        self.events.pop()
    }

    /// Per axis: whether the position is absolute (referenced, or not needing it).
    pub fn referenced(&self) -> Axes<bool> {
        self.referenced
    }

    /// The compensator in use.
    pub fn compensator(&self) -> &Compensator {
        &self.comp
    }

    /// The activity in progress.
    pub fn activity(&self) -> &Activity {
        &self.activity
    }

    /// Uses `comp` from now on (admitted as [`CommandKind::LoadWeights`]: refused while
    /// faulted, tracking, training or calibrating). The compensator in use is replaced by
    /// value; nothing is allocated or freed.
    pub fn load_weights(&mut self, comp: Compensator) -> Result<(), CommandError> {
        self.admit(CommandKind::LoadWeights)?;
        self.comp = comp;
        self.feedforward_changed();
        Ok(())
    }

    /// Uses `weights` (the compensator and the learned correction, which a weights file
    /// carries together) from now on; admitted as [`Stage::load_weights`]. By value: nothing
    /// is allocated or freed.
    pub fn load_all_weights(&mut self, weights: Weights) -> Result<(), CommandError> {
        self.admit(CommandKind::LoadWeights)?;
        self.comp = weights.compensator;
        self.learned = weights.learned;
        self.learned_scan = None;
        if let Some(h) = weights.hysteresis {
            self.set_hysteresis(h);
        }
        Ok(())
    }

    /// A copy of what a weights file holds: the compensator, the learned correction and the
    /// hysteresis model.
    pub fn weights(&self) -> Weights {
        Weights {
            compensator: self.comp.clone(),
            learned: self.learned,
            hysteresis: self.hysteresis().copied(),
        }
    }

    /// Per axis, whether its last update was the model-linearized feedback's
    /// ([`crate::model_feedback`]).
    pub fn model_feedback_in_use(&self) -> Axes<bool> {
        self.prev_mode.map(|m| matches!(m, AxisMode::Linear(_)))
    }

    /// The hysteresis model held, if any axis has one.
    pub fn hysteresis(&self) -> Option<&HysteresisModel> {
        self.hysteresis
            .axes
            .iter()
            .any(|a| a.is_some())
            .then_some(&self.hysteresis)
    }

    /// Holds `model` from now on: the axes it has replace those held, the others stay
    /// (admitted as [`CommandKind::LoadWeights`]: refused while faulted, tracking, training or
    /// calibrating). A plain copy: nothing is allocated.
    pub fn load_hysteresis(&mut self, model: HysteresisModel) -> Result<(), CommandError> {
        self.admit(CommandKind::LoadWeights)?;
        self.set_hysteresis(self.hysteresis.merged(&model));
        Ok(())
    }

    fn set_hysteresis(&mut self, model: HysteresisModel) {
        for axis in 0..AXES {
            if model.axes[axis] != self.hysteresis.axes[axis] {
                // A new model's state starts where its sweep left it, or (a model from a
                // file) at rest at the duty held.
                self.pim_state[axis] = model.swept_state[axis].unwrap_or_default();
                self.feedforward_changed();
            }
        }
        self.hysteresis = model;
    }

    /// Per axis, the scale of the PI's gains in use ([`crate::gain_schedule`]; 1 without a
    /// model, or with the schedule off).
    pub fn gain_scale(&self) -> Axes<f64> {
        [self.ctrl[0].gain_scale(), self.ctrl[1].gain_scale()]
    }

    /// What the last hysteresis sweep recorded ([`Command::CalibrateHysteresis`]).
    pub fn sweep(&self) -> &SweepRecord {
        &self.sweep
    }

    /// The learned scan correction held (see [`Command::LearnScan`]).
    pub fn learned_scan(&self) -> Option<&LearnedScan> {
        self.learned_scan.as_ref()
    }

    /// The learned correction held (see [`Command::LearnTrack`]).
    pub fn learned(&self) -> Option<&LearnedCorrection> {
        self.learned.as_ref()
    }

    /// Holds `learned` from now on (admitted as [`CommandKind::LoadWeights`]; `None` drops
    /// the one held). A plain copy: nothing is allocated.
    pub fn load_learned(&mut self, learned: Option<LearnedCorrection>) -> Result<(), CommandError> {
        self.admit(CommandKind::LoadWeights)?;
        self.learned = learned;
        Ok(())
    }

    /// Applies a command (checks it first with [`Stage::validate`]; a refused command changes
    /// nothing).
    pub fn apply(&mut self, cmd: Command) -> Result<(), CommandError> {
        self.validate(&cmd)?;
        match cmd {
            Command::Move { target_um } => {
                let m = MoveActivity::new(
                    self.reference_um,
                    target_um,
                    &self.move_limits,
                    &self.shapers,
                );
                self.start(Activity::Move(m));
            }
            Command::MoveBy { delta_um } => {
                let target_um = self.relative_target(&delta_um)?;
                let m = MoveActivity::new(
                    self.reference_um,
                    target_um,
                    &self.move_limits,
                    &self.shapers,
                );
                self.start(Activity::Move(m));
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
            Command::Servo(true) => self.servo_on(),
            Command::Servo(false) => {
                self.abort_activity();
                self.servo_off();
            }
            Command::Stop => self.abort_activity(),
            Command::StopTraining => {
                if self.activity.kind() == ActivityKind::Training {
                    self.abort_activity();
                }
            }
            Command::Reset => {
                if self.fault.take().is_some() {
                    self.have_position = false;
                }
            }
            Command::Track(traj) => {
                let t = TrackActivity::new(
                    traj,
                    self.reference_um,
                    &self.move_limits,
                    &self.shapers,
                    self.cfg.profile.track_ramp_cycles,
                );
                self.start(Activity::Track(t));
            }
            Command::Scan(raster) => {
                let s =
                    ScanActivity::new(raster, self.reference_um, &self.move_limits, &self.shapers);
                self.start(Activity::Scan(s));
            }
            Command::LearnScan { raster, frames } => {
                let start = match &self.learned_scan {
                    Some(l) if l.serves(&raster, self.mode) => *l,
                    _ => LearnedScan::zero(raster, self.mode, self.dt_s),
                };
                let shaping = &self.cfg.shaping;
                let s = ScanLearnActivity::new(
                    raster,
                    frames,
                    self.reference_um,
                    &self.move_limits,
                    &self.shapers,
                    &self.cfg.learn,
                    &start,
                    shaping.driver_lag_s,
                    [shaping.mode[0].frequency_hz, shaping.mode[1].frequency_hz],
                );
                self.start(Activity::LearnScan(s));
            }
            Command::LearnTrack { traj, learn } => {
                let start = match &self.learned {
                    Some(l) if l.serves(&traj, self.mode) => *l,
                    _ => LearnedCorrection {
                        trajectory: LearnedCorrection::key(&traj),
                        mode: self.mode,
                        periods: 0,
                        correction: crate::ilc::Correction::zero(crate::ilc::bins_for(
                            1.0 / traj.freq_hz(),
                            self.dt_s,
                        )),
                        integral_duty: None,
                    },
                };
                let shaping = &self.cfg.shaping;
                let l = LearnActivity::new(
                    traj,
                    self.reference_um,
                    &self.move_limits,
                    &self.shapers,
                    self.cfg.profile.track_ramp_cycles,
                    &self.cfg.learn,
                    &start,
                    learn,
                    shaping.driver_lag_s,
                    [shaping.mode[0].frequency_hz, shaping.mode[1].frequency_hz],
                );
                self.start(Activity::Learn(l));
                if self.cfg.learn.notch {
                    for axis in 0..AXES {
                        if self.ctrl[axis].notch().is_none() {
                            let f = self.cfg.shaping.notch_frequency_hz(axis);
                            let w = self.cfg.shaping.notch[axis].width_hz;
                            self.ctrl[axis].set_notch(Some(f), w);
                            // It starts at rest at the feedback it now filters: no bump.
                            self.ctrl[axis].settle_notch();
                            self.learn_notch[axis] = true;
                        }
                    }
                }
            }
            Command::StartTraining { axes, budget_s } => {
                self.trainings += 1;
                let seed = self
                    .seed
                    .wrapping_add(self.trainings.wrapping_mul(0x9E37_79B9_7F4A_7C15));
                let t =
                    TrainActivity::new(&self.cfg.train, &self.cfg.workspace, axes, budget_s, seed);
                self.start(Activity::Train(t));
            }
            Command::Calibrate => {
                let c = CalibrateActivity::new(self.lffc(), self.reference_um, &MoveLimits::GENTLE);
                self.start(Activity::Calibrate(c));
            }
            Command::CalibrateHysteresis { axes } => {
                let s = activity::SweepActivity::new(
                    axes,
                    self.reference_um,
                    &self.cfg.workspace,
                    &activity::SweepConfig::default(),
                );
                self.start(Activity::Sweep(s));
            }
            Command::Identify { axes } => {
                let i = IdentifyActivity::new(axes, self.reference_um);
                self.start(Activity::Identify(i));
            }
            Command::Reference { axes } => {
                let duty = [self.ctrl[0].last_duty(), self.ctrl[1].last_duty()];
                self.start(Activity::Reference(ReferenceActivity::new(axes, duty)));
            }
            Command::SetParam { param, value } => self.set_param(param, value),
            Command::Fault(kind) => self.latch(kind),
        }
        Ok(())
    }

    /// Starts `wave` from the reference now (checked first with [`Stage::validate_wave`]; a
    /// refused wave changes nothing): a shaped approach to its first point, then the wave
    /// ([`activity::waving`]). Not a [`Command`] because it carries its tables (up to
    /// [`crate::wave::MAX_TABLE_POINTS`] points per axis, inline); a copy, nothing allocated.
    pub fn start_wave(&mut self, wave: &crate::wave::Wave) -> Result<(), CommandError> {
        self.validate_wave(wave)?;
        let w = WaveActivity::new(
            wave,
            self.reference_um,
            &self.move_limits,
            &self.shapers,
            self.cfg.profile.track_ramp_cycles,
        );
        self.start(Activity::Wave(w));
        Ok(())
    }

    /// Replaces the activity in progress (a move being replaced reports nothing).
    fn start(&mut self, activity: Activity) {
        self.abort_activity();
        self.target_um = match &activity {
            Activity::Move(m) => m.target_um(),
            Activity::Track(t) => t.start_um(),
            Activity::Learn(l) => l.start_um(),
            Activity::Wave(w) => w.start_um(),
            Activity::Scan(s) => s.start_um(),
            Activity::LearnScan(s) => s.start_um(),
            _ => self.reference_um,
        };
        self.activity = activity;
        self.restart_settle();
    }

    /// The next tick is the applying tick of a new target: on target again only after the
    /// settle time inside the window.
    fn restart_settle(&mut self) {
        for c in self.settle.iter_mut() {
            c.restart();
        }
    }

    fn lffc(&self) -> Axes<LffcConfig> {
        [self.ctrl[0].lffc(), self.ctrl[1].lffc()]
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
        self.restart_settle();
        // The next tick sees a switch from Hold and engages bumplessly.
        self.prev_mode = [AxisMode::Hold; AXES];
    }

    fn servo_off(&mut self) {
        self.servo = false;
        for axis in 0..AXES {
            self.open_target[axis] = self.ctrl[axis].last_duty();
        }
    }

    /// Ends the current activity now and holds (see [`Activity::abort`]).
    fn abort_activity(&mut self) {
        self.keep_learned();
        if let Activity::LearnScan(s) = &self.activity {
            // A frame over but not yet reported: its row comes first (its correction is kept).
            if let Some(frame) = s.pending_frame() {
                self.events.push(frame);
            }
        }
        let aborted = self.activity.abort();
        self.activity = Activity::Idle;
        if let Some(e) = aborted.event {
            self.events.push(e);
        }
        if aborted.hold_position && self.have_position {
            for axis in 0..AXES {
                let ws = &self.cfg.workspace;
                self.reference_um[axis] =
                    self.position_um[axis].clamp(ws.min_um[axis], ws.max_um[axis]);
            }
        }
        if self.target_um != self.reference_um {
            self.restart_settle();
        }
        self.target_um = self.reference_um;
    }

    /// A feedforward changed (other NN weights, a new hysteresis model, a new LFFC line): a
    /// scan's correction was learned on top of the old one and no longer fits, so it is
    /// dropped; a track's learned correction stays (the guide: learn it again), but the PI
    /// integral it hands a run over to ([`LearnedCorrection::integral_duty`]) held the old
    /// feedforward's residual, so it is forgotten and a run starts from the integral as it is.
    fn feedforward_changed(&mut self) {
        self.learned_scan = None;
        if let Some(l) = &mut self.learned {
            l.integral_duty = None;
        }
    }

    /// A learning trajectory that ends leaves its correction with the stage.
    fn keep_learned(&mut self) {
        match &self.activity {
            Activity::Learn(l) if l.learning() => self.learned = Some(l.learned()),
            Activity::LearnScan(s) => self.learned_scan = Some(s.learned()),
            _ => {}
        }
        // A notch switched on for a learning trajectory goes off with it (unless the
        // configuration has since switched it on).
        for axis in 0..AXES {
            if std::mem::take(&mut self.learn_notch[axis]) && !self.cfg.shaping.notch_on(axis) {
                let w = self.cfg.shaping.notch[axis].width_hz;
                self.ctrl[axis].set_notch(None, w);
            }
        }
    }

    fn latch(&mut self, kind: FaultKind) {
        if matches!(kind, FaultKind::EncoderRead | FaultKind::EncoderJump) {
            // Counts may have been lost: the zero is no longer known.
            for axis in 0..AXES {
                self.referenced[axis] &= !self.needs_reference[axis];
            }
        }
        if self.fault.is_none() {
            self.fault = Some(kind);
            self.events.push(StageEvent::Fault(kind));
        }
        self.abort_activity();
        self.ramp_to_safe_duty();
    }

    fn ramp_to_safe_duty(&mut self) {
        self.servo = false;
        self.open_target = self.facts.safe_duty;
        self.open_rate_duty_per_s = self.cfg.safe_ramp_duty_per_s;
    }

    /// Checks the measurement, latching a fault if it is unusable, and keeps the valid one.
    fn check_encoder(&mut self, measured_um: Option<Axes<f64>>, dt_s: f64) {
        match measured_um {
            None => self.latch(FaultKind::EncoderRead),
            Some(p) if p.iter().any(|v| !v.is_finite()) => self.latch(FaultKind::EncoderNonFinite),
            Some(mut p) => {
                for axis in 0..AXES {
                    p[axis] += self.position_offset_um[axis];
                }
                if self.have_position {
                    // Two counts of allowance for quantization and read noise.
                    let max_step =
                        self.cfg.encoder_max_speed_um_per_s * dt_s + 2.0 * self.facts.resolution_um;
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
        let lffc = self.lffc();
        let duty = [self.ctrl[0].last_duty(), self.ctrl[1].last_duty()];
        let mut ctx = activity::Ctx {
            cfg: &self.cfg,
            settle: self.settle,
            resolution_um: self.facts.resolution_um,
            dt_s,
            position_um: self.position_um,
            reference_um: self.reference_um,
            target_um: self.target_um,
            turning_n,
            duty,
            feedback_duty: [self.ctrl[0].last_feedback(), self.ctrl[1].last_feedback()],
            integral_duty: [self.ctrl[0].integral(), self.ctrl[1].integral()],
            lffc,
            safe_duty: self.facts.safe_duty,
            comp: &mut self.comp,
            sweep: &mut self.sweep,
        };
        let step = self.activity.advance(&mut ctx);
        for axis in 0..AXES {
            self.ctrl[axis].set_excitation(step.excitation_duty[axis]);
            if step.integral_shift_duty[axis] != 0.0 {
                self.ctrl[axis].shift_integral(step.integral_shift_duty[axis]);
            }
            self.activity_duty[axis] = step.duty[axis];
            if let Some(shift) = step.reference_shift_um[axis] {
                // The reading is shifted from now on; the position kept for the jump check
                // and the turning values move with it.
                self.position_offset_um[axis] += shift;
                self.position_um[axis] += shift;
                self.turning[axis].reset(self.position_um[axis]);
                self.referenced[axis] = true;
            }
        }
        self.reference_um = step.reference_um;
        self.velocity_um_per_s = step.velocity_um_per_s;
        self.target_um = step.target_um;
        if let Some(e) = step.event {
            self.events.push(e);
        }
        if let Some(l) = step.lffc {
            for axis in 0..AXES {
                self.ctrl[axis].set_lffc(l[axis]);
            }
            self.feedforward_changed();
        }
        if let Some(e) = step.end {
            self.events.push(e);
            self.keep_learned();
            self.activity = Activity::Idle;
        }
        step.modes.unwrap_or([self.mode; AXES])
    }

    fn on_target(&self) -> Axes<bool> {
        let mut on = [false; AXES];
        for (axis, o) in on.iter_mut().enumerate() {
            *o = self.servo
                && self.fault.is_none()
                && self.have_position
                && self.settle[axis].on_target(self.dt_s)
                && self.activity.at_rest(axis);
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

        self.dt_s = dt_s;
        let closed = self.servo && self.fault.is_none();
        if closed {
            for axis in 0..AXES {
                self.settle[axis].update(self.target_um[axis], self.position_um[axis], dt_s);
            }
        }
        let modes = if closed {
            self.advance_activity(dt_s, turning_n)
        } else {
            for axis in 0..AXES {
                self.ctrl[axis].set_excitation(0.0);
                self.activity_duty[axis] = None;
            }
            self.velocity_um_per_s = [0.0; AXES];
            [self.mode; AXES]
        };
        // The feedforward's reference, led by the driver lag.
        let mut ff_reference_um = self.reference_um;
        for axis in 0..AXES {
            ff_reference_um[axis] +=
                self.cfg.shaping.driver_lag_s[axis] * self.velocity_um_per_s[axis];
        }

        let mut nn = [0.0; AXES];
        if closed && modes.iter().any(|m| m.uses_nn()) {
            let mut ref_n = [0.0; AXES];
            for axis in 0..AXES {
                ref_n[axis] = ws.normalize(axis, ff_reference_um[axis]);
            }
            nn = self.comp.output(ref_n, turning_n);
        } else if closed && self.comp.config().variant == NnVariant::State {
            // The state variant's plays follow the reference in every closed-loop mode, so
            // that a switch to pi-nn finds them in the state the plant's history left (the
            // paper's variants are fed only where they are used, as the paper does).
            let mut ref_n = [0.0; AXES];
            for axis in 0..AXES {
                ref_n[axis] = ws.normalize(axis, ff_reference_um[axis]);
            }
            self.comp.observe_reference(ref_n, turning_n);
        }
        // Where the feedback is linearized by the model this tick.
        let mut linear = [false; AXES];
        for axis in 0..AXES {
            linear[axis] = self.linearized(axis, closed, modes[axis]);
        }
        // pi-pim: the inverse hysteresis model's duty for the led reference, in the NN's slot.
        for axis in 0..AXES {
            if let (true, Some(m)) = (
                closed && modes[axis].uses_pim(),
                &self.hysteresis.axes[axis],
            ) {
                let last = self.ctrl[axis].last_duty();
                if !self.pim_state[axis].started() {
                    self.pim_state[axis] = m.state_at(last);
                }
                let ff_observed =
                    !linear[axis] || self.cfg.model_feedback.state_input == StateInput::Feedforward;
                // Under the model feedback without the feedforward its duty is not used (nor,
                // with the written duty advancing the state, observed).
                if ff_observed || self.cfg.model_feedback.feedforward {
                    let prev = self.pim_state[axis].last_input().unwrap_or(last);
                    nn[axis] = m.inverse(&self.pim_state[axis], ff_reference_um[axis], prev);
                }
                if ff_observed {
                    m.observe(&mut self.pim_state[axis], nn[axis]);
                }
            } else if let (true, Some(m)) = (linear[axis], &self.hysteresis.axes[axis]) {
                if !self.pim_state[axis].started() {
                    self.pim_state[axis] = m.state_at(self.ctrl[axis].last_duty());
                }
            }
        }

        self.schedule_gains(closed, &modes, dt_s);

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
            training: self.activity.kind() == ActivityKind::Training,
            fault: self.fault,
        };
        let mut non_finite = false;
        for axis in 0..AXES {
            let am = if linear[axis] {
                AxisMode::Linear(modes[axis])
            } else if closed && modes[axis] != Mode::Open && self.activity_duty[axis].is_none() {
                AxisMode::Run(modes[axis])
            } else {
                AxisMode::Hold
            };
            let u = self.control_axis(axis, am, ff_reference_um[axis], nn[axis], dt_s);
            non_finite |= u.non_finite;
            let b = u.breakdown;
            sample.duty[axis] = b.total;
            sample.lffc[axis] = b.lffc;
            sample.nn[axis] = b.nn;
            sample.p[axis] = b.p;
            sample.i[axis] = b.i;
            let ff_observed =
                !linear[axis] || self.cfg.model_feedback.state_input == StateInput::Feedforward;
            if let (false, Some(m)) = (
                closed && modes[axis].uses_pim() && ff_observed,
                &self.hysteresis.axes[axis],
            ) {
                m.observe(&mut self.pim_state[axis], b.total);
            }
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
        }
    }

    /// Whether `axis` runs the model-linearized feedback this tick
    /// ([`crate::model_feedback`]): enabled, closed loop in `pi-pim` (or, with
    /// `other_modes`, another mode with PI), a model held, no open-loop duty of the activity,
    /// and holding or moving (idle or a move).
    fn linearized(&self, axis: usize, closed: bool, mode: Mode) -> bool {
        let cfg = &self.cfg.model_feedback;
        cfg.enabled
            && closed
            && (mode.uses_pim() || (cfg.other_modes && mode.uses_pi()))
            && self.hysteresis.axes[axis].is_some()
            && self.activity_duty[axis].is_none()
            && matches!(
                self.activity.kind(),
                ActivityKind::Idle | ActivityKind::Moving
            )
    }

    /// The gain schedule ([`crate::gain_schedule`]): per axis in a mode with PI, while a
    /// hysteresis model is held and the schedule is enabled (and not while identifying), the
    /// PI's gains are scaled by the reference slope over the model's local one at the state
    /// it tracks (the duty written, or in `pi-pim` the feedforward's), in the direction of
    /// the error; otherwise by 1.
    fn schedule_gains(&mut self, closed: bool, modes: &Axes<Mode>, dt_s: f64) {
        let cfg = self.cfg.gain_schedule;
        let deadband_um = cfg.deadband_um.unwrap_or(2.0 * self.facts.resolution_um);
        for axis in 0..AXES {
            let state = &self.pim_state[axis];
            let scale = match (&self.hysteresis.axes[axis], state.last_input()) {
                // Not while identifying: it measures the plant around the configured PI.
                (Some(m), Some(u))
                    if cfg.enabled
                        && closed
                        && modes[axis].uses_pi()
                        && self.activity.kind() != ActivityKind::Identifying =>
                {
                    let reference = cfg
                        .reference_slope_um_per_duty
                        .or(m.steepest_ascending_slope())
                        .unwrap_or(DEFAULT_REFERENCE_SLOPE_UM_PER_DUTY);
                    let error_um = self.reference_um[axis] - self.position_um[axis];
                    let target =
                        cfg.target(reference, m.secant_slopes(state, u), error_um, deadband_um);
                    self.gains[axis].update(&cfg, target, dt_s)
                }
                _ => {
                    self.gains[axis].reset();
                    1.0
                }
            };
            self.ctrl[axis].set_gain_scale(scale);
        }
    }

    /// One axis's controller update in the effective mode `am` (engaging bumplessly or
    /// blending on a mode switch), the feedforward at `rf`.
    fn control_axis(
        &mut self,
        axis: usize,
        am: AxisMode,
        rf: f64,
        nn: f64,
        dt_s: f64,
    ) -> crate::controller::Update {
        let (r, p) = (self.reference_um[axis], self.position_um[axis]);
        // Under the model feedback without the mode's feedforward, every mode is `pi`'s
        // ([`crate::model_feedback::ModelFeedbackConfig::feedforward`]).
        let am = match am {
            AxisMode::Linear(_) if !self.cfg.model_feedback.feedforward => {
                AxisMode::Linear(Mode::Pi)
            }
            other => other,
        };
        if am != self.prev_mode[axis] {
            if let (AxisMode::Linear(m), Some(model)) = (am, &self.hysteresis.axes[axis]) {
                self.ctrl[axis].engage_linearized(
                    &self.cfg.model_feedback,
                    model,
                    &self.pim_state[axis],
                    m,
                    r,
                    rf,
                    p,
                    nn,
                );
                self.blend[axis] = None;
            } else if let AxisMode::Run(m) = am {
                if m.uses_pi() {
                    self.ctrl[axis].engage(m, r, rf, p, nn);
                    self.blend[axis] = None;
                } else if self.cfg.mode_blend_s > 0.0 {
                    self.blend[axis] = Some((self.ctrl[axis].last_duty(), 0.0));
                }
            } else {
                self.blend[axis] = None;
            }
            self.prev_mode[axis] = am;
        }
        match am {
            AxisMode::Linear(m) => match &self.hysteresis.axes[axis] {
                Some(model) => self.ctrl[axis].update_linearized(
                    &self.cfg.model_feedback,
                    model,
                    &self.pim_state[axis],
                    m,
                    r,
                    rf,
                    p,
                    nn,
                    dt_s,
                ),
                // Not reached: `linearized` asks for a model.
                None => self.ctrl[axis].update(m, r, rf, p, nn, dt_s),
            },
            AxisMode::Run(m) => match self.blend[axis] {
                // Open-loop modes only (engaging a PI mode clears the blend): blend from the
                // duty held before to the feedforward.
                Some((from, t)) => {
                    let t = t + dt_s;
                    let s = 0.5 * (1.0 - (PI * (t / self.cfg.mode_blend_s).min(1.0)).cos());
                    let (lffc, nn_term) = self.ctrl[axis].feedforward(m, rf, nn);
                    let mut u = self.ctrl[axis].hold(from + s * (lffc + nn_term - from), dt_s);
                    u.breakdown.lffc = lffc;
                    u.breakdown.nn = nn_term;
                    self.blend[axis] = (t < self.cfg.mode_blend_s).then_some((from, t));
                    u
                }
                None => self.ctrl[axis].update(m, r, rf, p, nn, dt_s),
            },
            AxisMode::Hold if self.activity_duty[axis].is_some() => {
                let d = self.activity_duty[axis].unwrap_or_default();
                self.ctrl[axis].hold(d, dt_s)
            }
            AxisMode::Hold => {
                let last = self.ctrl[axis].last_duty();
                let step = self.open_rate_duty_per_s * dt_s;
                let d = last + (self.open_target[axis] - last).clamp(-step, step);
                self.ctrl[axis].hold(d, dt_s)
            }
        }
    }

    /// Begins an orderly shutdown: ends any activity, switches the servo off and ramps the
    /// duty to the plant's safe duty at `safe_ramp_duty_per_s`, exactly as a fault does but
    /// without latching one. Keep ticking until [`Stage::at_safe_duty`]; the daemon does this
    /// on SIGTERM so that stopping does not step the actuator voltage (a step on the steep
    /// part of the hysteresis moves the stage by many µm and rings the flexure).
    pub fn enter_safe_state(&mut self) {
        self.abort_activity();
        self.ramp_to_safe_duty();
    }

    /// Whether both axes' last duty is at the plant's safe duty (within 1e-9).
    pub fn at_safe_duty(&self) -> bool {
        (0..AXES).all(|a| (self.ctrl[a].last_duty() - self.facts.safe_duty[a]).abs() <= 1e-9)
    }

    /// A snapshot of the stage state.
    pub fn status(&self) -> StageStatus {
        StageStatus {
            position_um: self.position_um,
            reference_um: self.reference_um,
            target_um: self.target_um,
            duty: [self.ctrl[0].last_duty(), self.ctrl[1].last_duty()],
            mode: self.mode,
            servo: self.servo,
            fault: self.fault,
            on_target: self.on_target(),
            trained: self.comp.is_trained(),
            activity: self.activity.kind(),
            turning_um: [self.turning[0].current_um(), self.turning[1].current_um()],
            lffc: self.lffc(),
            referenced: self.referenced,
            hysteresis_model: self.hysteresis.axes.map(|a| a.is_some()),
            notch_on: [
                self.ctrl[0].notch().is_some(),
                self.ctrl[1].notch().is_some(),
            ],
        }
    }
}
