//! The wire types of `reference`: its parameters ([`ReferenceParams`]), its result
//! ([`ReferenceResult`]) and its event ([`ReferenceDone`]).

use crate::params::{some_axes, wait_limit, ParamError, Validate, MAX_WAIT_S};
use crate::values::{Axes, AxisName};
use serde::{Deserialize, Serialize};

/// Least default time limit of `reference`, s (the default procedure takes about 32 s: a
/// ramp of a second down, 30 s at the stop, a ramp back). Without `timeout_s` the daemon
/// waits the larger of this and twice its configured procedure's longest run plus 30 s
/// ([`default_reference_timeout_s`]), so a longer `creep_wait_s` needs no argument.
pub const DEFAULT_REFERENCE_TIMEOUT_S: f64 = 120.0;

/// The daemon's time limit of a `reference` without `timeout_s`, for a procedure whose
/// longest run is `longest_run_s`.
pub fn default_reference_timeout_s(longest_run_s: f64) -> f64 {
    DEFAULT_REFERENCE_TIMEOUT_S
        .max(2.0 * longest_run_s + 30.0)
        .min(MAX_WAIT_S)
}

/// `reference` parameters.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceParams {
    /// Axes to reference (default both).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axes: Option<Vec<AxisName>>,
    /// Time limit, s (default [`default_reference_timeout_s`] of the daemon's procedure).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timeout_s: Option<f64>,
}

impl Validate for ReferenceParams {
    fn validate(&self) -> Result<(), ParamError> {
        some_axes(&self.axes)?;
        wait_limit(self.timeout_s)?;
        Ok(())
    }
}

/// Result of `reference` (answered when the run has ended).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReferenceResult {
    /// The axes referenced.
    pub axes: Axes<bool>,
    /// The shift added to each referenced axis's reading, µm (0 for the others): minus the
    /// encoder's offset from the stage's coordinates.
    pub shift_um: Axes<f64>,
    /// Measured position when answering (back at the safe duty), µm.
    pub position_um: Axes<f64>,
    /// Per axis, whether the position is now absolute (the status's `referenced`).
    pub referenced: Axes<bool>,
}

/// `reference_done`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReferenceDone {
    /// Loop time, s.
    pub t_s: f64,
    /// The axes referenced.
    pub axes: Axes<bool>,
    /// The shift added to each referenced axis's reading, µm.
    pub shift_um: Axes<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_time_limit_grows_with_the_procedure() {
        // The default procedure (34.2 s at most) keeps the 120 s floor.
        assert_eq!(
            default_reference_timeout_s(34.2),
            DEFAULT_REFERENCE_TIMEOUT_S
        );
        // A 5 min creep wait: twice the run plus 30 s.
        assert!((default_reference_timeout_s(304.2) - 638.4).abs() < 1e-9);
        assert_eq!(default_reference_timeout_s(1e6), MAX_WAIT_S);
    }
}
