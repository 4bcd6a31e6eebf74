//! The wire types of `calibrate` with `hysteresis: true` (the sweep and fit of the inverse
//! hysteresis model of mode `pi-pim`): its result ([`HysteresisResult`]) and its event
//! ([`HysteresisSwept`]). The parameters are [`crate::CalibrateParams`]'s.

use crate::values::Axes;
use serde::{Deserialize, Serialize};

/// How well one axis's model fits the sweep it was fitted to.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HysteresisFit {
    /// RMS of measured − model position over the fitted samples, µm.
    pub rms_um: f64,
    /// Largest |measured − model position| over the fitted samples, µm.
    pub max_um: f64,
    /// Samples fitted (after the sweep's warm-up).
    pub samples: u32,
    /// Grid size of the model (its play radii; `grid·(grid+1)/2` cells).
    pub grid: u32,
}

/// Result of `calibrate` with `hysteresis: true` (answered when the fit is done).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HysteresisResult {
    /// Per axis, the fit of the model made now (`null`: that axis was not swept).
    pub hysteresis: Axes<Option<HysteresisFit>>,
    /// Samples the sweep recorded (both axes at once).
    pub sweep_samples: u32,
    /// Always `true` in a result: the new models are held (a fit that fails is refused
    /// with `out_of_range` and nothing changes).
    pub applied: bool,
    /// Per axis, whether a model is held now (`pi-pim` needs both).
    pub held: Axes<bool>,
}

/// `hysteresis_swept`: the sweep ended (the fit follows, off the control thread).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HysteresisSwept {
    /// Loop time, s.
    pub t_s: f64,
    /// The axes swept.
    pub axes: Axes<bool>,
    /// Samples recorded.
    pub samples: u32,
}
