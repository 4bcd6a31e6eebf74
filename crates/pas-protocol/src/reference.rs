//! The wire types of `reference`: its parameters ([`ReferenceParams`]), its result
//! ([`ReferenceResult`]) and its event ([`ReferenceDone`]).

use crate::params::{at_most, positive, ParamError, Validate, MAX_WAIT_S};
use crate::values::{Axes, AxisName};
use serde::{Deserialize, Serialize};

/// Default time limit of `reference`, s (the default procedure takes about 32 s: a ramp of
/// a second down, 30 s at the stop, a ramp back).
pub const DEFAULT_REFERENCE_TIMEOUT_S: f64 = 120.0;

/// `reference` parameters.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceParams {
    /// Axes to reference (default both).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axes: Option<Vec<AxisName>>,
    /// Time limit, s (default [`DEFAULT_REFERENCE_TIMEOUT_S`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timeout_s: Option<f64>,
}

impl Validate for ReferenceParams {
    fn validate(&self) -> Result<(), ParamError> {
        if self.axes.as_ref().is_some_and(|list| list.is_empty()) {
            return Err(ParamError::NoAxes);
        }
        if let Some(t) = self.timeout_s {
            positive("timeout_s", t)?;
            at_most("timeout_s", t, MAX_WAIT_S)?;
        }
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
