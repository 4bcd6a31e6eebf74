//! The `hysteresis` section of a weights file (version 4): the identified hysteresis model of
//! mode `pi-pim` ([`crate::hysteresis`]), saved beside the networks so that `pi-pim` works
//! after a restart or on another daemon of the same stage.
//!
//! ```json
//! "hysteresis": {
//!   "model": "pi-ramp-cells",
//!   "x": {"u_min": 0.27, "step": 0.05, "grid": 12, "offset_um": -3.1,
//!         "linear_um_per_duty": 2.0, "weights": [0.0, 14.2, ...],
//!         "residual_rms_um": 0.12, "residual_max_um": 0.5},
//!   "y": null
//! }
//! ```
//!
//! - `model` names the model ([`MODEL_NAME`]: play operators through ramp cells, see
//!   [`crate::hysteresis`]); another name is refused.
//! - per axis (`null`: no model of that axis): the grid (`u_min`, `step` in duty, `grid`
//!   steps), the offset and the linear weight, the [`cell_count`]`(grid)` cell weights in
//!   µm per duty and the fit's residual (both `null` when it is not known — a model not made
//!   by a fit that reported one; never `0`, which would read back as a perfect fit). The
//!   model must be invertible: `linear_um_per_duty > 0`, every weight `≥ 0`; and physical:
//!   every number finite, `u_min` in [−1, 1], `step · grid ≤ 2`, |offset| ≤
//!   [`MAX_OFFSET_UM`], weights and the linear weight ≤ [`MAX_WEIGHT_UM_PER_DUTY`],
//!   residuals ≥ 0 and given together or not at all. Anything else is refused and the model
//!   held stays.
//!
//! The checksum (version 4) covers the section after version 3's `learned`: a presence word,
//! the model's name, then per axis a presence word and every number in the order above
//! (IEEE-754 bits; `grid` and the weight count as integers; a residual that is `null` as the
//! bits of `f64::NAN`, which no file can hold, so files with numbers verify as before).

use super::{Fnv1a64, WeightsError};
use crate::hysteresis::{cell_count, AxisModel, HysteresisModel, ModelError};
use crate::types::AXES;
use serde::{Deserialize, Serialize};

/// The `model` field of the section.
pub const MODEL_NAME: &str = "pi-ramp-cells";
/// Largest |offset| a file may hold, µm.
pub const MAX_OFFSET_UM: f64 = 1e4;
/// Largest weight (cell or linear) a file may hold, µm per duty: a thousand strokes of the
/// stage per unit duty.
pub const MAX_WEIGHT_UM_PER_DUTY: f64 = 3e4;

/// One axis's model as a weights file holds it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxisModelDoc {
    /// Lowest duty of the grid.
    pub u_min: f64,
    /// Grid step, duty.
    pub step: f64,
    /// Grid size.
    pub grid: usize,
    /// Offset, µm.
    pub offset_um: f64,
    /// Linear weight, µm per duty.
    pub linear_um_per_duty: f64,
    /// Cell weights, µm per duty.
    pub weights: Vec<f64>,
    /// The fit's RMS residual, µm (`None`, `null` in the file: not known).
    pub residual_rms_um: Option<f64>,
    /// The fit's largest residual, µm (`None`, `null` in the file: not known).
    pub residual_max_um: Option<f64>,
}

/// The section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HysteresisDoc {
    /// Always [`MODEL_NAME`].
    pub model: String,
    /// X's model.
    pub x: Option<AxisModelDoc>,
    /// Y's model.
    pub y: Option<AxisModelDoc>,
}

fn model_error(axis: &str, e: ModelError) -> WeightsError {
    match e {
        ModelError::NonFinite(what) => {
            WeightsError::NonFinite(format!("hysteresis model {axis}: {what}"))
        }
        ModelError::Shape(m) => WeightsError::Shape(format!("hysteresis model {axis}: {m}")),
        ModelError::NotInvertible(m) => {
            WeightsError::OutOfBounds(format!("hysteresis model {axis} is not invertible: {m}"))
        }
    }
}

impl AxisModelDoc {
    fn from_model(m: &AxisModel, residual: Option<(f64, f64)>) -> AxisModelDoc {
        AxisModelDoc {
            u_min: m.u_min(),
            step: m.step(),
            grid: m.grid(),
            offset_um: m.offset_um(),
            linear_um_per_duty: m.linear(),
            weights: m.weights().to_vec(),
            residual_rms_um: residual.map(|r| r.0),
            residual_max_um: residual.map(|r| r.1),
        }
    }

    fn to_model(&self, axis: &str) -> Result<AxisModel, WeightsError> {
        if self.residual_rms_um.is_some() != self.residual_max_um.is_some() {
            return Err(WeightsError::Shape(format!(
                "hysteresis model {axis}: residual_rms_um and residual_max_um are both numbers \
                 or both null (not known)"
            )));
        }
        for (what, v) in [
            ("residual_rms_um", self.residual_rms_um),
            ("residual_max_um", self.residual_max_um),
        ] {
            let Some(v) = v else { continue };
            if !v.is_finite() {
                return Err(WeightsError::NonFinite(format!(
                    "hysteresis model {axis}: {what}"
                )));
            }
            if v < 0.0 {
                return Err(WeightsError::OutOfBounds(format!(
                    "hysteresis model {axis}: {what} = {v} is negative"
                )));
            }
        }
        if self.grid > 0 && self.weights.len() != cell_count(self.grid) {
            return Err(WeightsError::Shape(format!(
                "hysteresis model {axis}: a grid of {} needs {} weights, the file has {}",
                self.grid,
                cell_count(self.grid),
                self.weights.len()
            )));
        }
        let m = AxisModel::new(
            self.u_min,
            self.step,
            self.grid,
            self.offset_um,
            self.linear_um_per_duty,
            &self.weights,
        )
        .map_err(|e| model_error(axis, e))?;
        if !(-1.0..=1.0).contains(&self.u_min) {
            return Err(WeightsError::OutOfBounds(format!(
                "hysteresis model {axis}: u_min = {} is outside [-1, 1]",
                self.u_min
            )));
        }
        if self.offset_um.abs() > MAX_OFFSET_UM {
            return Err(WeightsError::OutOfBounds(format!(
                "hysteresis model {axis}: |offset_um| = {} exceeds {MAX_OFFSET_UM}",
                self.offset_um.abs()
            )));
        }
        let biggest = self
            .weights
            .iter()
            .copied()
            .fold(self.linear_um_per_duty, f64::max);
        if biggest > MAX_WEIGHT_UM_PER_DUTY {
            return Err(WeightsError::OutOfBounds(format!(
                "hysteresis model {axis}: a weight of {biggest} µm/duty exceeds \
                 {MAX_WEIGHT_UM_PER_DUTY}"
            )));
        }
        Ok(m)
    }
}

impl HysteresisDoc {
    /// The section describing `h`.
    pub fn from_model(h: &HysteresisModel) -> HysteresisDoc {
        let axis = |a: usize| {
            h.axes[a]
                .as_ref()
                .map(|m| AxisModelDoc::from_model(m, h.residual_um[a]))
        };
        HysteresisDoc {
            model: MODEL_NAME.to_string(),
            x: axis(0),
            y: axis(1),
        }
    }

    /// Checks the section (not the checksum: the file does that).
    pub fn validate(&self) -> Result<(), WeightsError> {
        self.to_model().map(|_| ())
    }

    /// The model the section describes (validates first).
    pub fn to_model(&self) -> Result<HysteresisModel, WeightsError> {
        if self.model != MODEL_NAME {
            return Err(WeightsError::Shape(format!(
                "hysteresis model `{}` is unknown; this build reads `{MODEL_NAME}`",
                self.model
            )));
        }
        let mut h = HysteresisModel::default();
        for (axis, (name, doc)) in [("x", &self.x), ("y", &self.y)].into_iter().enumerate() {
            if let Some(d) = doc {
                h.axes[axis] = Some(d.to_model(name)?);
                h.residual_um[axis] = d.residual_rms_um.zip(d.residual_max_um);
            }
        }
        if h.axes.iter().all(|a| a.is_none()) {
            return Err(WeightsError::Shape(
                "the hysteresis section holds no axis (omit it instead)".into(),
            ));
        }
        debug_assert_eq!(h.axes.len(), AXES);
        Ok(h)
    }

    /// Feeds the section into a version 4 checksum (see the module docs).
    pub(super) fn hash_into(section: Option<&HysteresisDoc>, h: &mut Fnv1a64) {
        let Some(s) = section else {
            h.u64(0);
            return;
        };
        h.u64(1);
        h.str(&s.model);
        for doc in [&s.x, &s.y] {
            let Some(d) = doc else {
                h.u64(0);
                continue;
            };
            h.u64(1);
            h.f64(d.u_min);
            h.f64(d.step);
            h.u64(d.grid as u64);
            h.f64(d.offset_um);
            h.f64(d.linear_um_per_duty);
            h.u64(d.weights.len() as u64);
            for &w in &d.weights {
                h.f64(w);
            }
            h.f64(d.residual_rms_um.unwrap_or(f64::NAN));
            h.f64(d.residual_max_um.unwrap_or(f64::NAN));
        }
    }
}
