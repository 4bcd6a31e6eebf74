//! Runtime parameters: the settings a user may change while the daemon runs, each with a
//! dotted name, a unit, a range and a one-line doc ([`Param`], [`ParamSpec`]), their values
//! ([`ParamValue`]), the ranges a value is checked against ([`ParamRange`]) and why a set is
//! refused ([`ParamError`]).
//!
//! A set travels to the stage as [`super::Command::SetParam`], like every other command: the
//! control thread applies it between two ticks (at a tick boundary), after
//! [`super::Stage::validate`] has checked it, so a refused set changes nothing. Everything
//! here is plain data; checking and applying a set allocates nothing.
//!
//! # What a set does, and when
//! | parameters | takes effect | refused (`busy`) while |
//! | --- | --- | --- |
//! | `move.*`, `track.ramp_cycles`, `shaper.kind` | moves, trajectories, waves and scans started from now on (a move in progress keeps its plan: a speed change never re-plans it) | — |
//! | `x.pi.kp`, `x.pi.ti_s` | the next tick, bumplessly (below) | tracking, waving, scanning, training, calibrating, identifying, referencing |
//! | `x.shaper.frequency_hz`, `x.shaper.damping`, `x.notch.*`, `x.driver_lag_s` | the next tick (notch, lead) and moves planned from now on (shaper) | as the PI gains |
//! | `x.settle.*` | the next tick's on-target judgement (a move in progress is judged by the new rule from then on) | — |
//! | `x.soft.*` | moves, relative moves, trajectories, waves and scans from now on | moving, tracking, waving, scanning |
//! | `nn.learning_rate` | the next BPG update | training |
//!
//! Bumpless gain changes: the PI keeps its integral as its duty contribution, so a change of
//! `ti_s` leaves the output as it was; a change of `kp` moves the integral by
//! `(kp_old − kp_new) · e` (`e` the error of the last tick), so `p + i` is the same at the
//! switch and the duty moves on only with the error ([`crate::pi::Pi::set_config_bumpless`]).
//! A notch switched on starts settled at the feedback it filters.
//!
//! # Soft limits
//! `x.soft.min_um`/`x.soft.max_um` narrow the workspace for motion commands: a `Move`, a
//! `MoveBy`, a `Track`, a wave and a `Scan` that leave them are refused ([`super::CommandError::SoftLimit`],
//! [`super::CommandError::TrackSoftLimit`]: `out_of_range`, the limits named). They never
//! exceed the workspace (their ranges end at it) and `min < max`. They start at the
//! configured `soft_limits` (default: the workspace). Training, calibration and
//! identification keep to the workspace as before.

use super::activity::ActivityKind;
use super::command::CommandError;
use super::report::StageEvent;
use super::Stage;
use crate::pi::PiConfig;
use crate::setpoint::VELOCITY_MARGIN;
use crate::shaper::{Shaper, ShaperKind};
use crate::types::{Workspace, AXES};
use serde::Serialize;

/// Every runtime parameter. Per-axis ones carry the axis (0 = X, 1 = Y).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Param {
    /// `move.speed_um_s`: velocity limit of moves.
    MoveSpeed,
    /// `move.accel_um_s2`: acceleration limit of moves.
    MoveAccel,
    /// `move.jerk_um_s3`: jerk limit of moves.
    MoveJerk,
    /// `move.approach_um`: length of the final approach.
    MoveApproach,
    /// `move.approach_tau_s`: time constant of the final approach.
    MoveApproachTau,
    /// `move.derived`: limits derived from the stage instead of the three above.
    MoveDerived,
    /// `track.ramp_cycles`: a trajectory's rate ramp, periods.
    TrackRampCycles,
    /// `shaper.kind`: the input shaper of moves.
    ShaperKind,
    /// `nn.learning_rate`: ε of the BPG updates.
    NnLearningRate,
    /// `x.pi.kp`: proportional gain.
    Kp(usize),
    /// `x.pi.ti_s`: integral time.
    Ti(usize),
    /// `x.settle.window_um`: on-target window.
    SettleWindow(usize),
    /// `x.settle.time_s`: settle time.
    SettleTime(usize),
    /// `x.soft.min_um`: lower soft limit.
    SoftMin(usize),
    /// `x.soft.max_um`: upper soft limit.
    SoftMax(usize),
    /// `x.shaper.frequency_hz`: the mode the shaper cancels.
    ModeFrequency(usize),
    /// `x.shaper.damping`: its damping ratio.
    ModeDamping(usize),
    /// `x.driver_lag_s`: the feedforward's lead.
    DriverLag(usize),
    /// `x.notch.enabled`: the notch on the servo output.
    NotchEnabled(usize),
    /// `x.notch.width_hz`: its width.
    NotchWidth(usize),
}

impl Serialize for Param {
    /// As its dotted name.
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(self.name())
    }
}

/// How many parameters there are.
pub const PARAM_COUNT: usize = 31;

/// The current value of every parameter, in [`Param::ALL`]'s order (plain data: the daemon's
/// control thread publishes it with its snapshot).
pub type ParamValues = [ParamValue; PARAM_COUNT];

/// A parameter's value (serialized as a JSON number, boolean or the shaper's name).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(untagged)]
pub enum ParamValue {
    /// A number in the parameter's unit.
    Number(f64),
    /// A switch.
    Bool(bool),
    /// An input shaper.
    Shaper(ShaperKind),
}

impl std::fmt::Display for ParamValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ParamValue::Number(v) => write!(f, "{v}"),
            ParamValue::Bool(b) => write!(f, "{b}"),
            ParamValue::Shaper(k) => f.write_str(k.as_str()),
        }
    }
}

/// The kind of value a parameter takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ParamType {
    /// A finite number within its range.
    Number,
    /// `true` or `false`.
    Bool,
    /// One of the input shapers (`off`, `zv`, `zvd`, `ei`).
    Shaper,
}

/// What a parameter accepts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ParamRange {
    /// A finite number between `min` and `max` (each bound included unless `open`).
    Number {
        /// Lower bound.
        min: f64,
        /// Whether the lower bound is excluded.
        min_open: bool,
        /// Upper bound.
        max: f64,
        /// Whether the upper bound is excluded.
        max_open: bool,
    },
    /// `true` or `false`.
    Bool,
    /// One of the input shapers.
    Shaper,
}

impl ParamRange {
    const fn closed(min: f64, max: f64) -> ParamRange {
        ParamRange::Number {
            min,
            min_open: false,
            max,
            max_open: false,
        }
    }

    /// Above `min`, at most `max`.
    const fn above(min: f64, max: f64) -> ParamRange {
        ParamRange::Number {
            min,
            min_open: true,
            max,
            max_open: false,
        }
    }

    /// Whether `v` is accepted (a number must be finite and inside; the type must match).
    pub fn accepts(&self, v: ParamValue) -> bool {
        match (*self, v) {
            (
                ParamRange::Number {
                    min,
                    min_open,
                    max,
                    max_open,
                },
                ParamValue::Number(x),
            ) => {
                x.is_finite()
                    && (if min_open { x > min } else { x >= min })
                    && (if max_open { x < max } else { x <= max })
            }
            (ParamRange::Bool, ParamValue::Bool(_)) => true,
            (ParamRange::Shaper, ParamValue::Shaper(_)) => true,
            _ => false,
        }
    }

    /// The choices of a non-numeric range (`None` for numbers).
    pub fn choices(&self) -> Option<&'static [&'static str]> {
        match self {
            ParamRange::Number { .. } => None,
            ParamRange::Bool => Some(&["false", "true"]),
            ParamRange::Shaper => Some(&SHAPER_NAMES),
        }
    }
}

const SHAPER_NAMES: [&str; 4] = ["off", "zv", "zvd", "ei"];

impl std::fmt::Display for ParamRange {
    /// `[0, 0.1]`, `(0, 3050]`, `false | true`, `off | zv | zvd | ei`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ParamRange::Number {
                min,
                min_open,
                max,
                max_open,
            } => write!(
                f,
                "{}{min}, {max}{}",
                if *min_open { '(' } else { '[' },
                if *max_open { ')' } else { ']' }
            ),
            other => f.write_str(&other.choices().unwrap_or_default().join(" | ")),
        }
    }
}

/// Which running activities a parameter depends on (those refuse a set as `busy`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ParamClass {
    /// Planned into moves and trajectories when they start: nothing running depends on it.
    Planning,
    /// The PI gains, in the feedback path every tick; set bumplessly, so a move may run.
    Feedback,
    /// The plant model the move's shaper, the notch and the feedforward's lead are built from
    /// (the mode, the driver lag, the notch): a change during a motion would step the
    /// reference's lead or the filtered duty, so moves refuse it too.
    Dynamics,
    /// The on-target rule.
    Settle,
    /// The soft limits a motion was checked against when it started.
    Limits,
    /// The NN's learning rate.
    Learning,
}

impl ParamClass {
    /// The activities during which a parameter of this class is `busy`.
    pub const fn blocked_by(self) -> &'static [ActivityKind] {
        match self {
            ParamClass::Planning | ParamClass::Settle => &[],
            ParamClass::Dynamics => &[
                ActivityKind::Moving,
                ActivityKind::Tracking,
                ActivityKind::Waving,
                ActivityKind::Scanning,
                ActivityKind::Training,
                ActivityKind::Calibrating,
                ActivityKind::Identifying,
                ActivityKind::Referencing,
            ],
            ParamClass::Feedback => &[
                ActivityKind::Tracking,
                ActivityKind::Waving,
                ActivityKind::Scanning,
                ActivityKind::Training,
                ActivityKind::Calibrating,
                ActivityKind::Identifying,
                ActivityKind::Referencing,
            ],
            ParamClass::Limits => &[
                ActivityKind::Moving,
                ActivityKind::Tracking,
                ActivityKind::Waving,
                ActivityKind::Scanning,
            ],
            ParamClass::Learning => &[ActivityKind::Training],
        }
    }

    /// Whether `activity` refuses a set of a parameter of this class.
    pub fn blocks(self, activity: ActivityKind) -> bool {
        self.blocked_by().contains(&activity)
    }
}

/// A parameter's fixed description.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamSpec {
    /// Dotted name (`x.pi.kp`).
    pub name: &'static str,
    /// Unit (`""` for switches and choices).
    pub unit: &'static str,
    /// The kind of value.
    pub ty: ParamType,
    /// One line on what it does.
    pub doc: &'static str,
    /// What it depends on.
    pub class: ParamClass,
}

/// Why a set was refused. Plain data; the message is formatted off the control thread.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ParamError {
    /// Not a value the parameter takes (outside its range, not finite, the wrong type).
    #[error(
        "{} = {value} refused: it takes {range}{}{}; nothing changed",
        param.name(),
        if param.spec().unit.is_empty() { "" } else { " " },
        param.spec().unit
    )]
    Refused {
        /// The parameter.
        param: Param,
        /// The value asked for.
        value: ParamValue,
        /// What it takes now.
        range: ParamRange,
    },
    /// An activity that depends on the parameter is running.
    #[error(
        "{} cannot change while {activity} runs (it depends on it); stop it first",
        param.name()
    )]
    Busy {
        /// The parameter.
        param: Param,
        /// The activity running.
        activity: ActivityKind,
    },
}

/// A [`ParamSpec`] (a `const fn`, so [`Param::spec`] can be one).
const fn s(
    name: &'static str,
    unit: &'static str,
    ty: ParamType,
    doc: &'static str,
    class: ParamClass,
) -> ParamSpec {
    ParamSpec {
        name,
        unit,
        ty,
        doc,
        class,
    }
}

const X: usize = 0;
const Y: usize = 1;

/// Two names, one per axis.
const fn pair(x: &'static str, y: &'static str, axis: usize) -> &'static str {
    if axis == X {
        x
    } else {
        y
    }
}

impl Param {
    /// Every parameter, in the order `param_list` shows them.
    pub const ALL: [Param; PARAM_COUNT] = [
        Param::MoveSpeed,
        Param::MoveAccel,
        Param::MoveJerk,
        Param::MoveApproach,
        Param::MoveApproachTau,
        Param::MoveDerived,
        Param::TrackRampCycles,
        Param::ShaperKind,
        Param::NnLearningRate,
        Param::Kp(X),
        Param::Kp(Y),
        Param::Ti(X),
        Param::Ti(Y),
        Param::SettleWindow(X),
        Param::SettleWindow(Y),
        Param::SettleTime(X),
        Param::SettleTime(Y),
        Param::SoftMin(X),
        Param::SoftMin(Y),
        Param::SoftMax(X),
        Param::SoftMax(Y),
        Param::ModeFrequency(X),
        Param::ModeFrequency(Y),
        Param::ModeDamping(X),
        Param::ModeDamping(Y),
        Param::DriverLag(X),
        Param::DriverLag(Y),
        Param::NotchEnabled(X),
        Param::NotchEnabled(Y),
        Param::NotchWidth(X),
        Param::NotchWidth(Y),
    ];

    /// The dotted name.
    pub const fn name(self) -> &'static str {
        self.spec().name
    }

    /// The parameter of a dotted name.
    pub fn from_name(name: &str) -> Option<Param> {
        Param::ALL.into_iter().find(|p| p.name() == name)
    }

    /// Its place in [`Param::ALL`] (and in [`ParamValues`]).
    pub fn index(self) -> usize {
        Param::ALL
            .iter()
            .position(|p| *p == self)
            .unwrap_or(PARAM_COUNT)
    }

    /// The axis of a per-axis parameter.
    pub const fn axis(self) -> Option<usize> {
        match self {
            Param::Kp(a)
            | Param::Ti(a)
            | Param::SettleWindow(a)
            | Param::SettleTime(a)
            | Param::SoftMin(a)
            | Param::SoftMax(a)
            | Param::ModeFrequency(a)
            | Param::ModeDamping(a)
            | Param::DriverLag(a)
            | Param::NotchEnabled(a)
            | Param::NotchWidth(a) => Some(a),
            _ => None,
        }
    }

    /// Name, unit, type, doc and class.
    pub const fn spec(self) -> ParamSpec {
        use ParamClass::*;
        use ParamType::*;
        match self {
            Param::MoveSpeed => s(
                "move.speed_um_s",
                "µm/s",
                Number,
                "velocity limit of moves (ignored while move.derived)",
                Planning,
            ),
            Param::MoveAccel => s(
                "move.accel_um_s2",
                "µm/s²",
                Number,
                "acceleration limit of moves (ignored while move.derived)",
                Planning,
            ),
            Param::MoveJerk => s(
                "move.jerk_um_s3",
                "µm/s³",
                Number,
                "jerk limit of moves (ignored while move.derived)",
                Planning,
            ),
            Param::MoveApproach => s(
                "move.approach_um",
                "µm",
                Number,
                "length of a move's critically damped final approach (0: none)",
                Planning,
            ),
            Param::MoveApproachTau => s(
                "move.approach_tau_s",
                "s",
                Number,
                "time constant of the final approach",
                Planning,
            ),
            Param::MoveDerived => s(
                "move.derived",
                "",
                Bool,
                "derive speed, acceleration and jerk from the encoder's speed and the driver lag",
                Planning,
            ),
            Param::TrackRampCycles => s(
                "track.ramp_cycles",
                "periods",
                Number,
                "raised-cosine ramp of a trajectory's rate at its start and end",
                Planning,
            ),
            Param::ShaperKind => s(
                "shaper.kind",
                "",
                Shaper,
                "input shaper of moves: off, zv, zvd (±15 % robust) or ei (±20 %)",
                Planning,
            ),
            Param::NnLearningRate => s(
                "nn.learning_rate",
                "",
                Number,
                "learning rate ε of the NN's BPG updates (a weights load brings its own)",
                Learning,
            ),
            Param::Kp(a) => s(
                pair("x.pi.kp", "y.pi.kp", a),
                "duty/µm",
                Number,
                "PI proportional gain Kp (pi, pi-lffc, pi-nn); changes bumplessly",
                Feedback,
            ),
            Param::Ti(a) => s(
                pair("x.pi.ti_s", "y.pi.ti_s", a),
                "s",
                Number,
                "PI integral time Ti (Ki = Kp/Ti); changes bumplessly",
                Feedback,
            ),
            Param::SettleWindow(a) => s(
                pair("x.settle.window_um", "y.settle.window_um", a),
                "µm",
                Number,
                "on-target window: half-width around the target",
                Settle,
            ),
            Param::SettleTime(a) => s(
                pair("x.settle.time_s", "y.settle.time_s", a),
                "s",
                Number,
                "settle time: how long the position stays in the window to be on target",
                Settle,
            ),
            Param::SoftMin(a) => s(
                pair("x.soft.min_um", "y.soft.min_um", a),
                "µm",
                Number,
                "lower soft limit of moves and trajectories (inside the workspace)",
                Limits,
            ),
            Param::SoftMax(a) => s(
                pair("x.soft.max_um", "y.soft.max_um", a),
                "µm",
                Number,
                "upper soft limit of moves and trajectories (inside the workspace)",
                Limits,
            ),
            Param::ModeFrequency(a) => s(
                pair("x.shaper.frequency_hz", "y.shaper.frequency_hz", a),
                "Hz",
                Number,
                "frequency of the lightly damped mode the shaper (and a following notch) cancels",
                Dynamics,
            ),
            Param::ModeDamping(a) => s(
                pair("x.shaper.damping", "y.shaper.damping", a),
                "",
                Number,
                "damping ratio of that mode (below notch.below_damping, default 0.03, it switches the notch on)",
                Dynamics,
            ),
            Param::DriverLag(a) => s(
                pair("x.driver_lag_s", "y.driver_lag_s", a),
                "s",
                Number,
                "driver lag the feedforward leads by (0: no lead)",
                Dynamics,
            ),
            Param::NotchEnabled(a) => s(
                pair("x.notch.enabled", "y.notch.enabled", a),
                "",
                Bool,
                "notch filter on the servo output forced on (also on while the mode's damping is below notch.below_damping, default 0.03; status notch_on says whether it runs)",
                Dynamics,
            ),
            Param::NotchWidth(a) => s(
                pair("x.notch.width_hz", "y.notch.width_hz", a),
                "Hz",
                Number,
                "width of the notch between its -3 dB points",
                Dynamics,
            ),
        }
    }
}

/// Highest proportional gain accepted, duty/µm (about the ultimate gain of the default
/// stage, 8.9e-2: anything above is unstable on it).
pub const MAX_KP_DUTY_PER_UM: f64 = 0.1;
/// Integral times accepted, s.
const TI_RANGE_S: (f64, f64) = (1e-4, 10.0);
/// Largest settle window, µm.
const MAX_WINDOW_UM: f64 = 100.0;
/// Longest settle time and approach time constant, s.
const MAX_TIME_S: f64 = 10.0;

impl Stage {
    /// The soft limits in use (inside the workspace).
    pub fn soft_limits(&self) -> Workspace {
        self.soft
    }

    /// The current value of `param`.
    pub fn param(&self, param: Param) -> ParamValue {
        use ParamValue::{Bool, Number};
        let c = &self.cfg;
        match param {
            Param::MoveSpeed => Number(c.profile.max_velocity_um_per_s),
            Param::MoveAccel => Number(c.profile.max_accel_um_per_s2),
            Param::MoveJerk => Number(c.profile.max_jerk_um_per_s3),
            Param::MoveApproach => Number(c.profile.final_approach_um),
            Param::MoveApproachTau => Number(c.profile.final_time_constant_s),
            Param::MoveDerived => Bool(c.profile.derive_from_stage),
            Param::TrackRampCycles => Number(c.profile.track_ramp_cycles),
            Param::ShaperKind => ParamValue::Shaper(c.shaping.shaper),
            Param::NnLearningRate => Number(self.comp.config().learning_rate),
            Param::Kp(a) => Number(self.ctrl[a].pi().kp_duty_per_um),
            Param::Ti(a) => Number(self.ctrl[a].pi().ti_s),
            Param::SettleWindow(a) => Number(self.settle[a].rule().window_um),
            Param::SettleTime(a) => Number(self.settle[a].rule().time_s),
            Param::SoftMin(a) => Number(self.soft.min_um[a]),
            Param::SoftMax(a) => Number(self.soft.max_um[a]),
            Param::ModeFrequency(a) => Number(c.shaping.mode[a].frequency_hz),
            Param::ModeDamping(a) => Number(c.shaping.mode[a].damping_ratio),
            Param::DriverLag(a) => Number(c.shaping.driver_lag_s[a]),
            Param::NotchEnabled(a) => Bool(c.shaping.notch[a].enabled),
            Param::NotchWidth(a) => Number(c.shaping.notch[a].width_hz),
        }
    }

    /// Every parameter's current value, in [`Param::ALL`]'s order.
    pub fn params(&self) -> ParamValues {
        Param::ALL.map(|p| self.param(p))
    }

    /// What `param` accepts now (the soft limits' ranges follow the workspace and each
    /// other; the speed's follows the encoder).
    pub fn param_range(&self, param: Param) -> ParamRange {
        range(param, &self.range_facts(), &self.soft)
    }

    /// The facts the ranges are computed from.
    pub fn range_facts(&self) -> RangeFacts {
        RangeFacts {
            workspace: self.cfg.workspace,
            encoder_max_speed_um_per_s: self.cfg.encoder_max_speed_um_per_s,
            resolution_um: self.facts.resolution_um,
        }
    }

    /// Checks a set (the value; busy is [`super::command::busy`]'s).
    pub(super) fn check_param(&self, param: Param, value: ParamValue) -> Result<(), CommandError> {
        if param.axis().is_some_and(|a| a >= AXES) {
            return Err(CommandError::BadRequest("no such axis"));
        }
        let range = self.param_range(param);
        if !range.accepts(value) {
            return Err(CommandError::Param(ParamError::Refused {
                param,
                value,
                range,
            }));
        }
        Ok(())
    }

    /// Applies a checked set and reports it (`ParamChanged`).
    pub(super) fn set_param(&mut self, param: Param, value: ParamValue) {
        let old = self.param(param);
        let num = match value {
            ParamValue::Number(v) => v,
            _ => 0.0,
        };
        let flag = matches!(value, ParamValue::Bool(true));
        let resolution_um = self.facts.resolution_um;
        match param {
            Param::MoveSpeed => self.cfg.profile.max_velocity_um_per_s = num,
            Param::MoveAccel => self.cfg.profile.max_accel_um_per_s2 = num,
            Param::MoveJerk => self.cfg.profile.max_jerk_um_per_s3 = num,
            Param::MoveApproach => self.cfg.profile.final_approach_um = num,
            Param::MoveApproachTau => self.cfg.profile.final_time_constant_s = num,
            Param::MoveDerived => self.cfg.profile.derive_from_stage = flag,
            Param::TrackRampCycles => self.cfg.profile.track_ramp_cycles = num,
            Param::ShaperKind => {
                if let ParamValue::Shaper(k) = value {
                    self.cfg.shaping.shaper = k;
                }
            }
            Param::NnLearningRate => {
                self.cfg.nn.learning_rate = num;
                self.comp.set_learning_rate(num);
            }
            Param::Kp(a) => {
                let pi = PiConfig {
                    kp_duty_per_um: num,
                    ..self.ctrl[a].pi()
                };
                // The error of the last tick: what the PI's `p` was computed from.
                let error_um = self.reference_um[a] - self.position_um[a];
                self.ctrl[a].set_pi_bumpless(pi, error_um);
                self.cfg.pi[a] = pi;
            }
            Param::Ti(a) => {
                let pi = PiConfig {
                    ti_s: num,
                    ..self.ctrl[a].pi()
                };
                // The integral is kept as duty: nothing to recompute.
                self.ctrl[a].set_pi(pi);
                self.cfg.pi[a] = pi;
            }
            Param::SettleWindow(a) => {
                self.cfg.settle[a].window_um = Some(num);
                self.settle[a].set_rule(self.cfg.settle[a].rule(resolution_um));
            }
            Param::SettleTime(a) => {
                self.cfg.settle[a].time_s = num;
                self.settle[a].set_rule(self.cfg.settle[a].rule(resolution_um));
            }
            Param::SoftMin(a) => self.soft.min_um[a] = num,
            Param::SoftMax(a) => self.soft.max_um[a] = num,
            Param::ModeFrequency(a) => self.cfg.shaping.mode[a].frequency_hz = num,
            Param::ModeDamping(a) => self.cfg.shaping.mode[a].damping_ratio = num,
            Param::DriverLag(a) => self.cfg.shaping.driver_lag_s[a] = num,
            Param::NotchEnabled(a) => self.cfg.shaping.notch[a].enabled = flag,
            Param::NotchWidth(a) => self.cfg.shaping.notch[a].width_hz = num,
        }
        self.replan_from_config(param);
        self.events.push(StageEvent::ParamChanged {
            param,
            old,
            new: self.param(param),
        });
    }

    /// Rebuilds what is derived from the configuration a set changed: the move limits, the
    /// shapers, the notch.
    fn replan_from_config(&mut self, param: Param) {
        let cfg = &self.cfg;
        match param {
            Param::MoveSpeed
            | Param::MoveAccel
            | Param::MoveJerk
            | Param::MoveApproach
            | Param::MoveApproachTau
            | Param::MoveDerived
            | Param::DriverLag(_) => {
                for a in 0..AXES {
                    self.move_limits[a] = cfg
                        .profile
                        .limits(cfg.encoder_max_speed_um_per_s, cfg.shaping.driver_lag_s[a]);
                }
            }
            Param::ShaperKind | Param::ModeFrequency(_) | Param::ModeDamping(_) => {
                for a in 0..AXES {
                    self.shapers[a] = Shaper::new(cfg.shaping.shaper, cfg.shaping.mode[a]);
                }
            }
            _ => {}
        }
        if let Param::ModeFrequency(a)
        | Param::ModeDamping(a)
        | Param::NotchEnabled(a)
        | Param::NotchWidth(a) = param
        {
            let n = self.cfg.shaping.notch[a];
            let was_on = self.ctrl[a].notch().is_some();
            if self.cfg.shaping.notch_on(a) {
                let f = self.cfg.shaping.notch_frequency_hz(a);
                self.ctrl[a].set_notch(Some(f), n.width_hz);
                if !was_on {
                    // A new notch starts at rest at the feedback it now filters.
                    self.ctrl[a].settle_notch();
                }
            } else {
                self.ctrl[a].set_notch(None, n.width_hz);
            }
        }
    }

    /// The soft-limit check of a motion's absolute target on `axis`.
    pub(super) fn check_soft_limit(&self, axis: usize, target_um: f64) -> Result<(), CommandError> {
        let s = &self.soft;
        if s.contains(axis, target_um) {
            Ok(())
        } else {
            Err(CommandError::SoftLimit {
                axis,
                target_um,
                min_um: s.min_um[axis],
                max_um: s.max_um[axis],
            })
        }
    }
}

/// What the ranges depend on besides the soft limits (fixed from start).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeFacts {
    /// The hard workspace: the soft limits end at it.
    pub workspace: Workspace,
    /// The encoder's fastest speed, µm/s: the move speed ends at half of it.
    pub encoder_max_speed_um_per_s: f64,
    /// The position resolution, µm: the smallest settle window.
    pub resolution_um: f64,
}

/// The soft limits held in a table of values.
pub fn soft_limits_of(values: &ParamValues) -> Workspace {
    let num = |p: Param| match values[p.index()] {
        ParamValue::Number(v) => v,
        _ => f64::NAN,
    };
    Workspace {
        min_um: [num(Param::SoftMin(X)), num(Param::SoftMin(Y))],
        max_um: [num(Param::SoftMax(X)), num(Param::SoftMax(Y))],
    }
}

/// What `param` accepts with the soft limits `soft` (the soft limits' ranges follow the
/// workspace and each other; the speed's follows the encoder).
pub fn range(param: Param, facts: &RangeFacts, soft: &Workspace) -> ParamRange {
    let ws = &facts.workspace;
    match param {
        Param::MoveSpeed => {
            ParamRange::above(0.0, VELOCITY_MARGIN * facts.encoder_max_speed_um_per_s)
        }
        Param::MoveAccel => ParamRange::above(0.0, 1e9),
        Param::MoveJerk => ParamRange::above(0.0, 1e13),
        Param::MoveApproach => ParamRange::closed(0.0, 10.0),
        Param::MoveApproachTau => ParamRange::above(0.0, MAX_TIME_S),
        Param::TrackRampCycles => ParamRange::closed(0.0, 100.0),
        Param::NnLearningRate => ParamRange::above(0.0, 10.0),
        Param::Kp(_) => ParamRange::closed(0.0, MAX_KP_DUTY_PER_UM),
        Param::Ti(_) => ParamRange::closed(TI_RANGE_S.0, TI_RANGE_S.1),
        Param::SettleWindow(_) => ParamRange::closed(facts.resolution_um, MAX_WINDOW_UM),
        Param::SettleTime(_) => ParamRange::closed(0.0, MAX_TIME_S),
        Param::SoftMin(a) => ParamRange::Number {
            min: ws.min_um[a],
            min_open: false,
            max: soft.max_um[a],
            max_open: true,
        },
        Param::SoftMax(a) => ParamRange::Number {
            min: soft.min_um[a],
            min_open: true,
            max: ws.max_um[a],
            max_open: false,
        },
        Param::ModeFrequency(_) => ParamRange::closed(1.0, 1e5),
        Param::ModeDamping(_) => ParamRange::Number {
            min: 0.0,
            min_open: false,
            max: 1.0,
            max_open: true,
        },
        Param::DriverLag(_) => ParamRange::closed(0.0, 0.1),
        Param::NotchWidth(_) => ParamRange::above(0.0, 1e5),
        Param::MoveDerived | Param::NotchEnabled(_) => ParamRange::Bool,
        Param::ShaperKind => ParamRange::Shaper,
    }
}

/// The soft limits a configuration starts with: its `soft_limits`, or the workspace.
pub(super) fn initial_soft_limits(cfg: &super::StageConfig) -> Workspace {
    cfg.soft_limits.unwrap_or(cfg.workspace)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::{Command, PlantFacts, StageConfig};
    use crate::types::Mode;

    const FACTS: PlantFacts = PlantFacts {
        safe_duty: [0.5; AXES],
        resolution_um: 0.061,
    };
    const DT: f64 = 1e-4;

    /// A stage holding 9 µm in `pi-lffc` with the servo on, its measured position 0.5 µm
    /// below (a constant error, so the integral ramps by Ki·e·dt per tick).
    fn holding() -> Stage {
        let cfg = StageConfig {
            mode: Mode::PiLffc,
            start_in_safe_state: false,
            initial_duty: 0.5,
            ..StageConfig::default()
        };
        let mut s = Stage::new(&cfg, FACTS, 1);
        s.tick(Some([9.0; AXES]), DT);
        s.apply(Command::Servo(true)).unwrap();
        for _ in 0..20 {
            s.tick(Some([8.5; AXES]), DT);
        }
        s
    }

    fn set(s: &mut Stage, param: Param, value: ParamValue) -> Result<(), CommandError> {
        s.apply(Command::SetParam { param, value })
    }

    #[test]
    fn names_are_unique_and_found_and_the_table_is_complete() {
        for (i, p) in Param::ALL.iter().enumerate() {
            assert_eq!(Param::from_name(p.name()), Some(*p));
            assert_eq!(p.index(), i);
            assert!(Param::ALL[..i].iter().all(|o| o.name() != p.name()));
            assert!(!p.spec().doc.is_empty());
        }
        assert_eq!(Param::from_name("x.pi.kd"), None);
        // Every default is a value its parameter accepts.
        let s = Stage::new(&StageConfig::default(), FACTS, 1);
        for p in Param::ALL {
            assert!(s.param_range(p).accepts(s.param(p)), "{}", p.name());
        }
    }

    #[test]
    fn a_kp_change_in_a_hold_keeps_the_duty_and_ti_too() {
        for (param, value) in [
            (Param::Kp(X), 8e-3),
            (Param::Kp(X), 0.0),
            (Param::Ti(X), 1e-3),
        ] {
            let mut s = holding();
            let ki_before = s.ctrl[0].pi().ki_duty_per_um_s();
            let before = s.tick(Some([8.5, 8.5]), DT).sample;
            set(&mut s, param, ParamValue::Number(value)).unwrap();
            let after = s.tick(Some([8.5, 8.5]), DT).sample;
            assert_eq!(s.param(param), ParamValue::Number(value));
            // One tick of the integral (Ki·e·dt, e = 0.5 µm) is all that may change; a Kp
            // step without the recomputed integral would move it by ΔKp·e = 2e-3.
            let ki = s.ctrl[0].pi().ki_duty_per_um_s().max(ki_before);
            let step = (after.duty[0] - before.duty[0]).abs();
            assert!(
                step <= ki * 0.5 * DT * 1.01,
                "{}: duty {} -> {} (step {step}, allowed {})",
                param.name(),
                before.duty[0],
                after.duty[0],
                0.5 * ki * DT
            );
            assert_eq!(after.p[0], s.ctrl[0].pi().kp_duty_per_um * 0.5);
        }
    }

    #[test]
    fn refused_sets_change_nothing() {
        let mut s = holding();
        let before = s.params();
        for (param, value) in [
            (Param::Kp(X), ParamValue::Number(f64::NAN)),
            (Param::Kp(X), ParamValue::Number(-1e-3)),
            (Param::Kp(Y), ParamValue::Number(0.2)),
            (Param::Ti(X), ParamValue::Number(0.0)),
            (Param::MoveSpeed, ParamValue::Number(f64::INFINITY)),
            (Param::MoveSpeed, ParamValue::Number(4000.0)),
            (Param::MoveSpeed, ParamValue::Bool(true)),
            (Param::MoveDerived, ParamValue::Number(1.0)),
            (Param::SoftMin(X), ParamValue::Number(0.0)),
            (Param::SoftMax(X), ParamValue::Number(18.5)),
            (Param::SoftMin(Y), ParamValue::Number(18.0)),
            (Param::SettleWindow(X), ParamValue::Number(0.01)),
            (Param::ModeDamping(X), ParamValue::Number(1.0)),
        ] {
            let e = set(&mut s, param, value).unwrap_err();
            assert!(
                matches!(e, CommandError::Param(ParamError::Refused { .. })),
                "{}: {e:?}",
                param.name()
            );
            assert!(
                e.to_string().contains(&s.param_range(param).to_string()),
                "{e}"
            );
        }
        assert_eq!(s.params(), before);
        assert!(s.tick(Some([8.5; AXES]), DT).event.is_none(), "no event");
        let e = set(&mut s, Param::Kp(X), ParamValue::Number(0.5)).unwrap_err();
        assert_eq!(
            e.to_string(),
            "x.pi.kp = 0.5 refused: it takes [0, 0.1] duty/µm; nothing changed"
        );
    }

    #[test]
    fn a_set_is_reported_and_busy_during_the_activities_that_depend_on_it() {
        let mut s = holding();
        set(&mut s, Param::MoveSpeed, ParamValue::Number(200.0)).unwrap();
        let ev = s.tick(Some([8.5; AXES]), DT).event;
        assert_eq!(
            ev,
            Some(StageEvent::ParamChanged {
                param: Param::MoveSpeed,
                old: ParamValue::Number(50.0),
                new: ParamValue::Number(200.0),
            })
        );
        assert_eq!(s.move_limits[0].max_velocity_um_per_s, 200.0);
        s.apply(Command::Move {
            target_um: [Some(10.0), None],
        })
        .unwrap();
        // Moving: the soft limits and the plant model are busy, the gains are not.
        assert_eq!(s.activity().kind(), ActivityKind::Moving);
        for p in [Param::DriverLag(X), Param::NotchWidth(Y)] {
            let e = set(&mut s, p, ParamValue::Number(1e-3)).unwrap_err();
            assert!(
                matches!(
                    e,
                    CommandError::Param(ParamError::Busy {
                        activity: ActivityKind::Moving,
                        ..
                    })
                ),
                "{p:?}: {e:?}"
            );
        }
        let e = set(&mut s, Param::SoftMax(X), ParamValue::Number(15.0)).unwrap_err();
        assert_eq!(
            e,
            CommandError::Param(ParamError::Busy {
                param: Param::SoftMax(X),
                activity: ActivityKind::Moving
            })
        );
        set(&mut s, Param::Kp(Y), ParamValue::Number(5e-3)).unwrap();
        // Training: the gains and the learning rate are busy, the speed is not.
        s.apply(Command::StartTraining {
            axes: [true; AXES],
            budget_s: 10.0,
        })
        .unwrap();
        for p in [
            Param::Kp(X),
            Param::Ti(Y),
            Param::NnLearningRate,
            Param::NotchEnabled(X),
        ] {
            let v = s.param(p);
            let e = set(&mut s, p, v).unwrap_err();
            assert!(
                matches!(e, CommandError::Param(ParamError::Busy { .. })),
                "{e:?}"
            );
            assert!(e.to_string().contains("training"), "{e}");
        }
        set(&mut s, Param::MoveSpeed, ParamValue::Number(100.0)).unwrap();
        set(&mut s, Param::SettleTime(X), ParamValue::Number(0.02)).unwrap();
    }

    /// Runs the stage on a plant that follows the reference exactly until the activity
    /// ends (bounded); calls `at(tick, stage)` each tick; the fastest reference, µm/s.
    fn run_move(s: &mut Stage, mut at: impl FnMut(usize, &mut Stage)) -> f64 {
        let mut fastest: f64 = 0.0;
        let mut last = s.status().reference_um;
        for k in 0..50_000 {
            at(k, s);
            let r = s.tick(Some(last), DT).sample.reference_um;
            fastest = fastest.max((r[0] - last[0]).abs() / DT);
            last = r;
            if s.activity().kind() == ActivityKind::Idle {
                break;
            }
        }
        assert_eq!(s.activity().kind(), ActivityKind::Idle, "the move ended");
        fastest
    }

    #[test]
    fn a_speed_change_applies_to_the_next_move_not_the_one_in_progress() {
        let mut s = holding();
        for (p, v) in [(Param::MoveAccel, 1e5), (Param::MoveJerk, 1e8)] {
            set(&mut s, p, ParamValue::Number(v)).unwrap();
        }
        s.apply(Command::Move {
            target_um: [Some(15.0), None],
        })
        .unwrap();
        // 10 ms into the move (cruising at 50 µm/s), the speed goes to 400 µm/s.
        let first = run_move(&mut s, |k, s| {
            if k == 100 {
                set(s, Param::MoveSpeed, ParamValue::Number(400.0)).unwrap();
            }
        });
        assert!(
            first <= 50.0 * 1.001,
            "the move in progress kept its plan: {first} µm/s"
        );
        assert!(first >= 45.0, "{first}");
        s.apply(Command::Move {
            target_um: [Some(9.0), None],
        })
        .unwrap();
        let second = run_move(&mut s, |_, _| {});
        assert!(
            (300.0..=400.0 * 1.001).contains(&second),
            "the next move: {second} µm/s"
        );
    }

    #[test]
    fn soft_limits_refuse_moves_relative_moves_and_tracks_outside_them() {
        let mut s = holding();
        set(&mut s, Param::SoftMin(X), ParamValue::Number(5.0)).unwrap();
        set(&mut s, Param::SoftMax(X), ParamValue::Number(12.0)).unwrap();
        let e = s
            .apply(Command::Move {
                target_um: [Some(13.0), None],
            })
            .unwrap_err();
        assert_eq!(
            e.to_string(),
            "x target 13 µm is outside the soft limits [5, 12] µm (x.soft.min_um, \
             x.soft.max_um); nothing moved"
        );
        let target = s.status().target_um;
        let e = s
            .apply(Command::MoveBy {
                delta_um: [Some(-(target[0] - 4.0)), None],
            })
            .unwrap_err();
        assert!(e.to_string().contains("soft limits [5, 12]"), "{e}");
        let e = s
            .apply(Command::Track(crate::setpoint::Trajectory::Circle {
                center_um: [9.0, 9.0],
                radius_um: 4.0,
                freq_hz: 1.0,
                cycles: 1.0,
            }))
            .unwrap_err();
        assert!(
            matches!(e, CommandError::TrackSoftLimit { axis: 0, .. }),
            "{e:?}"
        );
        assert!(e.to_string().contains("[5, 12]"), "{e}");
        // Never beyond the workspace, never crossing.
        for (p, v) in [(Param::SoftMax(Y), 18.01), (Param::SoftMin(X), 12.0)] {
            let e = set(&mut s, p, ParamValue::Number(v)).unwrap_err();
            assert!(
                matches!(e, CommandError::Param(ParamError::Refused { .. })),
                "{e:?}"
            );
        }
        s.apply(Command::Move {
            target_um: [Some(11.0), None],
        })
        .unwrap();
    }

    #[test]
    fn shaper_notch_settle_and_learning_rate_reach_what_uses_them() {
        let mut s = holding();
        set(
            &mut s,
            Param::ShaperKind,
            ParamValue::Shaper(ShaperKind::Off),
        )
        .unwrap();
        assert_eq!(s.shapers[1], Shaper::identity());
        set(&mut s, Param::ModeFrequency(X), ParamValue::Number(500.0)).unwrap();
        set(&mut s, Param::NotchEnabled(X), ParamValue::Bool(true)).unwrap();
        assert_eq!(s.ctrl[0].notch().map(|n| n.frequency_hz()), Some(500.0));
        set(&mut s, Param::NotchWidth(X), ParamValue::Number(200.0)).unwrap();
        assert_eq!(s.ctrl[0].notch().map(|n| n.width_hz()), Some(200.0));
        set(&mut s, Param::NotchEnabled(X), ParamValue::Bool(false)).unwrap();
        assert!(s.ctrl[0].notch().is_none());
        set(&mut s, Param::SettleWindow(Y), ParamValue::Number(0.5)).unwrap();
        assert_eq!(s.settle_rule()[1].window_um, 0.5);
        set(&mut s, Param::NnLearningRate, ParamValue::Number(0.3)).unwrap();
        assert_eq!(s.compensator().config().learning_rate, 0.3);
        set(&mut s, Param::DriverLag(Y), ParamValue::Number(0.0)).unwrap();
        assert_eq!(s.config().shaping.driver_lag_s[1], 0.0);
    }

    #[test]
    fn a_damping_set_below_the_notch_threshold_switches_the_notch_on_and_back_off() {
        let mut s = holding();
        assert!(s.ctrl[1].notch().is_none());
        set(&mut s, Param::ModeDamping(Y), ParamValue::Number(0.02)).unwrap();
        assert_eq!(s.ctrl[1].notch().map(|n| n.frequency_hz()), Some(640.0));
        assert!(s.ctrl[0].notch().is_none(), "x keeps its mode");
        set(&mut s, Param::ModeDamping(Y), ParamValue::Number(0.05)).unwrap();
        assert!(s.ctrl[1].notch().is_none());
    }

    /// The status says whether a notch runs, which `x.notch.enabled` (only the forced one)
    /// does not: on a ζ 0.02 stage the param reads false while the notch runs.
    #[test]
    fn the_status_says_whether_the_notch_runs_where_the_param_does_not() {
        let mut light = StageConfig::default();
        for m in &mut light.shaping.mode {
            m.damping_ratio = 0.02;
        }
        let s = Stage::new(&light, FACTS, 1);
        assert_eq!(s.status().notch_on, [true; AXES]);
        for a in [X, Y] {
            assert_eq!(s.param(Param::NotchEnabled(a)), ParamValue::Bool(false));
        }
        let mut s = holding();
        assert_eq!(
            s.status().notch_on,
            [false; AXES],
            "the default stage runs without"
        );
        set(&mut s, Param::ModeDamping(Y), ParamValue::Number(0.02)).unwrap();
        assert_eq!(s.status().notch_on, [false, true]);
        set(&mut s, Param::NotchEnabled(X), ParamValue::Bool(true)).unwrap();
        assert_eq!(s.status().notch_on, [true, true]);
    }
}
