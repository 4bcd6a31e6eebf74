//! The stage's configuration ([`StageConfig`], [`CalibrateConfig`]) and its typed validation
//! error ([`ConfigError`]).

use super::activity::{IdentifyConfig, IdentifyConfigError, ReferenceConfig, ReferenceConfigError};
use super::settle::SettleConfig;
use crate::compensator::{NnConfig, NnConfigError};
use crate::gain_schedule::{GainScheduleConfig, GainScheduleError};
use crate::ilc::{IlcConfig, IlcConfigError};
use crate::lffc::{LffcConfig, LffcError};
use crate::limiter::{LimiterConfig, LimiterError};
use crate::model_feedback::{ModelFeedbackConfig, ModelFeedbackError};
use crate::pi::{PiConfig, PiError};
use crate::setpoint::{ProfileConfig, ProfileError};
use crate::shaper::{ShapingConfig, ShapingError};
use crate::train::{TrainConfig, TrainConfigError};
use crate::turning::{TurningConfig, TurningError};
use crate::types::{Axes, Mode, Workspace, AXES};
use serde::{Deserialize, Serialize};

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
///
/// What belongs to the plant is not here: its safe duty and its position resolution come
/// from the plant backend ([`super::PlantFacts`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StageConfig {
    /// Positions `Move` and `Track` accept.
    pub workspace: Workspace,
    /// Soft limits of `Move`, relative moves and `Track`, inside the workspace (default: the
    /// workspace itself); the runtime parameters `x.soft.min_um` etc. change them
    /// ([`super::params`]).
    pub soft_limits: Option<Workspace>,
    /// LFFC boundary pairs per axis (eqs 1–2).
    pub lffc: Axes<LffcConfig>,
    /// PI gains per axis (the same gains serve `pi`, `pi-lffc` and `pi-nn`).
    pub pi: Axes<PiConfig>,
    /// The PI's gains scaled by the plant's local slope while a hysteresis model is held
    /// (`[stage.gain_schedule]`, [`crate::gain_schedule`]).
    pub gain_schedule: GainScheduleConfig,
    /// The PI in position units through the hysteresis model's inverse while a model is held
    /// (`[stage.model_feedback]`, [`crate::model_feedback`]).
    pub model_feedback: ModelFeedbackConfig,
    /// Output limiter.
    pub limiter: LimiterConfig,
    /// Shaping of moves and trajectories.
    pub profile: ProfileConfig,
    /// Input shaper, modes, driver lag and notch per axis (replaced per axis at run time by
    /// [`super::Stage::apply_tuning`]).
    pub shaping: ShapingConfig,
    /// Turning-value tracker.
    pub turning: TurningConfig,
    /// NN feedforward.
    pub nn: NnConfig,
    /// Training procedure.
    pub train: TrainConfig,
    /// LFFC calibration procedure.
    pub calibrate: CalibrateConfig,
    /// Identification procedure.
    pub identify: IdentifyConfig,
    /// Reference procedure (the zero of incremental encoders).
    pub reference: ReferenceConfig,
    /// Mode at start. `lffc-nn` / `pi-nn` start as `lffc` / `pi-lffc` (the NN is untrained
    /// until weights are loaded).
    pub mode: Mode,
    /// Duty the plant is assumed to hold at start (the simulator starts at duty 0).
    pub initial_duty: f64,
    /// At start, ramp from `initial_duty` to the plant's safe duty at `safe_ramp_duty_per_s`
    /// (servo off). Default true: duty 0 is the actuator's negative limit (−100 V); from there
    /// the first closed-loop move has to climb the flat start of the hysteresis branch, winds
    /// up the integral and overshoots by µm. `false` holds `initial_duty`.
    pub start_in_safe_state: bool,
    /// Fastest motion the encoder can follow, µm/s (the paper: 6.1 mm/s at 100 kHz
    /// sampling); a faster apparent jump between two ticks is an encoder fault.
    pub encoder_max_speed_um_per_s: f64,
    /// Rate of the ramp to the plant's safe duty after a fault and at shutdown, duty per
    /// second.
    pub safe_ramp_duty_per_s: f64,
    /// Rate at which a `Drive` duty is approached, duty per second (a duty step rings the
    /// flexure and on the steep part moves the stage faster than the encoder follows).
    pub drive_ramp_duty_per_s: f64,
    /// Blend time of a switch from closed loop to an open-loop feedforward mode, s.
    pub mode_blend_s: f64,
    /// The on-target rule per axis: a settle window around the target and how long the
    /// position must stay inside it (`status.on_target`, `MoveSettled`, a move's settle
    /// time; see [`super::settle`]).
    pub settle: Axes<SettleConfig>,
    /// Iterative learning on repeated trajectories (`track --learn`, [`crate::ilc`]).
    pub learn: IlcConfig,
}

impl Default for StageConfig {
    fn default() -> Self {
        StageConfig {
            workspace: Workspace::default(),
            soft_limits: None,
            lffc: crate::lffc::DEFAULT_AXES,
            pi: [PiConfig::default(); AXES],
            gain_schedule: GainScheduleConfig::default(),
            model_feedback: ModelFeedbackConfig::default(),
            limiter: LimiterConfig::default(),
            profile: ProfileConfig::default(),
            shaping: ShapingConfig::default(),
            turning: TurningConfig::default(),
            nn: NnConfig::default(),
            train: TrainConfig::default(),
            calibrate: CalibrateConfig::default(),
            identify: IdentifyConfig::default(),
            reference: ReferenceConfig::default(),
            mode: Mode::PiLffc,
            initial_duty: 0.0,
            start_in_safe_state: true,
            encoder_max_speed_um_per_s: 6100.0,
            safe_ramp_duty_per_s: 0.5,
            drive_ramp_duty_per_s: 2.0,
            mode_blend_s: 0.02,
            settle: [SettleConfig::default(); AXES],
            learn: IlcConfig::default(),
        }
    }
}

/// Why a [`StageConfig`] is invalid; the message names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// A workspace axis is not a finite, non-empty interval.
    #[error("workspace axis {axis}: need finite min_um < max_um")]
    Workspace {
        /// 0 = X, 1 = Y.
        axis: usize,
    },
    /// Soft limits that are not a non-empty interval inside the workspace.
    #[error(
        "soft_limits axis {axis}: need workspace.min_um <= min_um < max_um <= workspace.max_um"
    )]
    SoftLimits {
        /// 0 = X, 1 = Y.
        axis: usize,
    },
    /// An LFFC boundary pair is invalid.
    #[error("lffc axis {axis}: {error}")]
    Lffc {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// What is wrong with it.
        error: LffcError,
    },
    /// PI gains are invalid.
    #[error("pi axis {axis}: {error}")]
    Pi {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// What is wrong with them.
        error: PiError,
    },
    /// The gain schedule is invalid.
    #[error("{0}")]
    GainSchedule(GainScheduleError),
    /// The model-linearized feedback is invalid.
    #[error("{0}")]
    ModelFeedback(ModelFeedbackError),
    /// The limiter is invalid.
    #[error("limiter: {0}")]
    Limiter(LimiterError),
    /// The motion profile is invalid.
    #[error("profile: {0}")]
    Profile(ProfileError),
    /// The shaping is invalid.
    #[error("{0}")]
    Shaping(ShapingError),
    /// The turning-value tracker is invalid.
    #[error("turning: {0}")]
    Turning(TurningError),
    /// The NN configuration is invalid.
    #[error("{0}")]
    Nn(NnConfigError),
    /// The training configuration is invalid.
    #[error("{0}")]
    Train(TrainConfigError),
    /// The identification configuration is invalid.
    #[error("{0}")]
    Identify(IdentifyConfigError),
    /// The learning configuration is invalid.
    #[error("{0}")]
    Learn(IlcConfigError),
    /// The reference configuration is invalid.
    #[error("{0}")]
    Reference(ReferenceConfigError),
    /// A number outside its domain.
    #[error("{field} must be {domain}, got {value}")]
    Range {
        /// The field, as in the TOML file.
        field: &'static str,
        /// The domain it must be in.
        domain: &'static str,
        /// The value found.
        value: f64,
    },
}

impl StageConfig {
    /// Checks every field; the error names the offending one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for axis in 0..AXES {
            let (lo, hi) = (self.workspace.min_um[axis], self.workspace.max_um[axis]);
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(ConfigError::Workspace { axis });
            }
            if let Some(s) = &self.soft_limits {
                let (slo, shi) = (s.min_um[axis], s.max_um[axis]);
                if !(slo.is_finite() && shi.is_finite() && lo <= slo && slo < shi && shi <= hi) {
                    return Err(ConfigError::SoftLimits { axis });
                }
            }
            self.lffc[axis]
                .validate()
                .map_err(|error| ConfigError::Lffc { axis, error })?;
            self.pi[axis]
                .validate()
                .map_err(|error| ConfigError::Pi { axis, error })?;
        }
        self.gain_schedule
            .validate()
            .map_err(ConfigError::GainSchedule)?;
        self.model_feedback
            .validate()
            .map_err(ConfigError::ModelFeedback)?;
        self.limiter.validate().map_err(ConfigError::Limiter)?;
        self.profile.validate().map_err(ConfigError::Profile)?;
        self.shaping.validate().map_err(ConfigError::Shaping)?;
        self.turning.validate().map_err(ConfigError::Turning)?;
        self.nn.validate().map_err(ConfigError::Nn)?;
        self.train.validate().map_err(ConfigError::Train)?;
        self.identify.validate().map_err(ConfigError::Identify)?;
        self.learn.validate().map_err(ConfigError::Learn)?;
        self.reference.validate().map_err(ConfigError::Reference)?;
        let range = |field, domain, value| ConfigError::Range {
            field,
            domain,
            value,
        };
        let c = &self.calibrate;
        let at_least_0 = "finite and >= 0";
        let above_0 = "finite and > 0";
        for (name, v) in [
            ("calibrate.settle_s", c.settle_s),
            ("calibrate.average_s", c.average_s),
            ("calibrate.reach_tolerance_um", c.reach_tolerance_um),
            ("mode_blend_s", self.mode_blend_s),
            ("settle[0].time_s", self.settle[0].time_s),
            ("settle[1].time_s", self.settle[1].time_s),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(range(name, at_least_0, v));
            }
        }
        if !(self.initial_duty.is_finite() && (0.0..=1.0).contains(&self.initial_duty)) {
            return Err(range("initial_duty", "in [0, 1]", self.initial_duty));
        }
        for (name, v) in [
            (
                "encoder_max_speed_um_per_s",
                self.encoder_max_speed_um_per_s,
            ),
            ("safe_ramp_duty_per_s", self.safe_ramp_duty_per_s),
            ("drive_ramp_duty_per_s", self.drive_ramp_duty_per_s),
            (
                "settle[0].window_um",
                self.settle[0].window_um.unwrap_or(1.0),
            ),
            (
                "settle[1].window_um",
                self.settle[1].window_um.unwrap_or(1.0),
            ),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(range(name, above_0, v));
            }
        }
        Ok(())
    }
}
