//! The wire types of `identify`: its parameters ([`IdentifyParams`]), its result
//! ([`IdentifyResult`], one [`AxisIdentification`] per axis), and the values its events carry
//! ([`ResponsePoint`], [`RelayCycle`], [`IdentifyStop`]). The daemon also keeps an applied
//! result in its state directory in this form ([`AppliedIdentification`]).

use crate::params::{some_axes, wait_limit, ParamError, Validate};
use crate::values::{Axes, AxisName};
use serde::{Deserialize, Serialize};

/// Default time limit of `identify`, s.
pub const DEFAULT_IDENTIFY_TIMEOUT_S: f64 = 180.0;

/// `identify` parameters.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IdentifyParams {
    /// Axes to identify (default both).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axes: Option<Vec<AxisName>>,
    /// Apply what was found (PI gains, mode, driver lag) if it is plausible, and keep it in
    /// the state directory so that a restart applies it again.
    #[serde(default)]
    pub apply: bool,
    /// Time limit, s (default [`DEFAULT_IDENTIFY_TIMEOUT_S`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timeout_s: Option<f64>,
}

impl Validate for IdentifyParams {
    fn validate(&self) -> Result<(), ParamError> {
        some_axes(&self.axes)?;
        wait_limit(self.timeout_s)?;
        Ok(())
    }
}

/// One measured point of the frequency response duty → position.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ResponsePoint {
    /// Excitation frequency, Hz.
    pub frequency_hz: f64,
    /// Complex gain, real part, µm per duty.
    pub gain_re: f64,
    /// Complex gain, imaginary part, µm per duty.
    pub gain_im: f64,
    /// Standard error of the complex gain, µm per duty.
    pub std_err: f64,
    /// Amplitude of the duty's sine.
    pub excitation_duty: f64,
    /// Amplitude of the position's sine, µm.
    pub amplitude_um: f64,
    /// Two windows in a row agreed.
    pub converged: bool,
}

/// A relay experiment's limit cycle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RelayCycle {
    /// Relay amplitude, duty.
    pub relay_duty: f64,
    /// The PI's Kp in parallel with the relay, duty per µm.
    pub kp_in_loop: f64,
    /// Mean period, s.
    pub period_s: f64,
    /// Standard deviation of one cycle's period, s.
    pub period_sd_s: f64,
    /// Mean half peak-to-peak of the position, µm.
    pub amplitude_um: f64,
    /// Standard deviation of one cycle's amplitude, µm.
    pub amplitude_sd_um: f64,
    /// Cycles averaged.
    pub cycles: u32,
}

/// Why an identification ended before it was complete.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IdentifyStop {
    /// The position left the allowed excursion around the operating point.
    Excursion,
    /// The duty reached 0 or 1.
    DutyLimit,
}

/// A value and its 1σ uncertainty.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// The value.
    pub value: f64,
    /// Its standard uncertainty (1σ).
    pub sigma: f64,
}

/// PI gains.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PiGains {
    /// Kp, duty per µm.
    pub kp_duty_per_um: f64,
    /// Ti, s.
    pub ti_s: f64,
}

/// The fitted model `K·e^(−sθ)/(1 + sτ) · ωn²/(s² + 2ζωn·s + ωn²)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IdentifiedModel {
    /// Small-signal gain K at the operating point, µm per duty.
    pub gain_um_per_duty: Estimate,
    /// Driver lag τ, s.
    pub driver_lag_s: Estimate,
    /// The lowest lightly damped mode's natural frequency, Hz.
    pub frequency_hz: Estimate,
    /// Its damping ratio.
    pub damping_ratio: Estimate,
    /// The loop's delay θ, s (fitted; σ 0 when it was given).
    pub delay_s: Estimate,
    /// The gain's constant phase (the hysteresis's loss angle at the excitation's size), rad.
    pub phase_rad: Estimate,
    /// Weighted RMS of the fit's residual (about 1: the points' errors explain the misfit).
    pub rms: f64,
}

/// What `identify` found for one axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AxisIdentification {
    /// The axis.
    pub axis: AxisName,
    /// The operating point, µm.
    pub operating_point_um: f64,
    /// The measured frequency response.
    pub points: Vec<ResponsePoint>,
    /// The fitted model, if one could be fitted.
    pub model: Option<IdentifiedModel>,
    /// The relay experiment.
    pub relay: Option<RelayCycle>,
    /// Ultimate gain Ku from the relay, duty per µm.
    pub ultimate_gain: Option<Estimate>,
    /// Ultimate period Tu from the relay, s.
    pub ultimate_period_s: Option<Estimate>,
    /// Ziegler–Nichols' PI (reported, never applied).
    pub zn_pi: Option<PiGains>,
    /// The PI tempered for no overshoot (what `--apply` sets).
    pub pi: Option<PiGains>,
    /// Why the result may not be applied (empty: plausible).
    pub problems: Vec<String>,
}

impl AxisIdentification {
    /// Whether the result may be applied.
    pub fn plausible(&self) -> bool {
        self.problems.is_empty() && self.model.is_some() && self.pi.is_some()
    }
}

/// Result of `identify`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IdentifyResult {
    /// Per axis identified, in axis order.
    pub axes: Vec<AxisIdentification>,
    /// Why the identification ended early, if it did.
    pub stopped: Option<IdentifyStop>,
    /// Whether the result was applied (asked for, and every axis plausible).
    pub applied: bool,
    /// Where the applied result is kept (with `applied`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state_file: Option<String>,
}

/// What the daemon applies and keeps for one axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxisTuningWire {
    /// PI gains.
    pub pi: PiGains,
    /// The mode's natural frequency, Hz.
    pub frequency_hz: f64,
    /// The mode's damping ratio.
    pub damping_ratio: f64,
    /// The driver lag, s.
    pub driver_lag_s: f64,
}

/// The applied identification as the daemon keeps it in its state directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AppliedIdentification {
    /// Format version ([`APPLIED_IDENTIFICATION_VERSION`]).
    pub version: u32,
    /// The tuning per axis (`None`: the configured one).
    pub axes: Axes<Option<AxisTuningWire>>,
}

/// The version of [`AppliedIdentification`].
pub const APPLIED_IDENTIFICATION_VERSION: u32 = 1;
