//! LFFC: the linear feedforward of eqs (1)–(2).
//!
//! Per axis, the straight line through two *boundary pairs* `P_min = (b_min, dv_min)` and
//! `P_max = (b_max, dv_max)`: a boundary position in µm and the duty (the paper's "driving
//! value") measured there.
//!
//! Eq. (1) as printed reads `LFFC = dv_min + (dv_max − dv_min)/(b_max − b_min) · X_ref`, which
//! drops `b_min` and so does not pass through `P_min` unless `b_min = 0`. The text says the LFFC
//! is "a straight line through two points (boundary pairs)", so this module implements that
//! line:
//!
//! ```text
//! LFFC(ref) = dv_min + (dv_max − dv_min) / (b_max − b_min) · (ref − b_min)
//! ```
//!
//! The output is *not* clamped here; the controller's output limiter keeps the final duty in
//! [0, 1].
//!
//! # Defaults
//! The paper's LFFC (Fig. 5) is the line through the duties measured at 2 µm and 16 µm and gives
//! 0.59 at 10 µm. [`LffcConfig::default`] is that line with the boundary duties measured by
//! the stage's `Calibrate` procedure on the default simulated stage (the root test
//! `tests/core_defaults.rs` re-measures them and checks that they agree).

use crate::types::AXES;
use serde::{Deserialize, Serialize};

/// Lower LFFC boundary of the paper's Fig. 5, µm.
pub const PAPER_B_MIN_UM: f64 = 2.0;
/// Upper LFFC boundary of the paper's Fig. 5, µm.
pub const PAPER_B_MAX_UM: f64 = 16.0;

/// The two boundary pairs of one axis (eqs 1–2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LffcConfig {
    /// Lower boundary `b_min`, µm.
    pub b_min_um: f64,
    /// Duty measured at the lower boundary, `dv_min` (0..1).
    pub dv_min: f64,
    /// Upper boundary `b_max`, µm.
    pub b_max_um: f64,
    /// Duty measured at the upper boundary, `dv_max` (0..1).
    pub dv_max: f64,
}

impl Default for LffcConfig {
    /// The X axis's default, [`DEFAULT_AXES`]`[0]`.
    fn default() -> Self {
        DEFAULT_AXES[0]
    }
}

/// Default boundary pairs per axis (X, Y): the duties the stage's `Calibrate` procedure
/// measures at 2 µm (approached from 16 µm above) and 16 µm (approached from 2 µm below) on
/// the default simulated stage (X: 0.317 / 0.792, Y: 0.326 / 0.798). They give 0.588 (X)
/// and 0.596 (Y) at 10 µm, the paper's 0.59 of Fig. 5.
pub const DEFAULT_AXES: [LffcConfig; AXES] = [
    LffcConfig {
        b_min_um: PAPER_B_MIN_UM,
        dv_min: 0.317,
        b_max_um: PAPER_B_MAX_UM,
        dv_max: 0.792,
    },
    LffcConfig {
        b_min_um: PAPER_B_MIN_UM,
        dv_min: 0.326,
        b_max_um: PAPER_B_MAX_UM,
        dv_max: 0.798,
    },
];

/// Why an [`LffcConfig`] was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LffcError {
    /// A field is NaN or infinite.
    #[error("LFFC boundary pair is not finite")]
    NonFinite,
    /// The two boundaries coincide or are in the wrong order.
    #[error("LFFC boundaries must satisfy b_min_um < b_max_um (got {b_min_um} and {b_max_um})")]
    Order {
        /// The lower boundary given.
        b_min_um: f64,
        /// The upper boundary given.
        b_max_um: f64,
    },
    /// A boundary duty is outside [0, 1].
    #[error("LFFC boundary duty {0} is outside [0, 1]")]
    Duty(f64),
}

impl LffcConfig {
    /// Checks that the two pairs define a line with duties in [0, 1].
    pub fn validate(&self) -> Result<(), LffcError> {
        let all = [self.b_min_um, self.dv_min, self.b_max_um, self.dv_max];
        if all.iter().any(|v| !v.is_finite()) {
            return Err(LffcError::NonFinite);
        }
        if self.b_min_um >= self.b_max_um {
            return Err(LffcError::Order {
                b_min_um: self.b_min_um,
                b_max_um: self.b_max_um,
            });
        }
        for dv in [self.dv_min, self.dv_max] {
            if !(0.0..=1.0).contains(&dv) {
                return Err(LffcError::Duty(dv));
            }
        }
        Ok(())
    }

    /// Slope of the line, duty per µm.
    pub fn slope_duty_per_um(&self) -> f64 {
        (self.dv_max - self.dv_min) / (self.b_max_um - self.b_min_um)
    }

    /// The LFFC output (duty, unclamped) for a reference in µm: the line through both pairs.
    #[inline]
    pub fn output(&self, reference_um: f64) -> f64 {
        self.dv_min + self.slope_duty_per_um() * (reference_um - self.b_min_um)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passes_through_both_boundary_pairs() {
        let c = LffcConfig {
            b_min_um: 2.0,
            dv_min: 0.3,
            b_max_um: 16.0,
            dv_max: 0.8,
        };
        assert!((c.output(2.0) - 0.3).abs() < 1e-12);
        assert!((c.output(16.0) - 0.8).abs() < 1e-12);
        assert!((c.output(9.0) - 0.55).abs() < 1e-12);
    }

    #[test]
    fn default_gives_the_papers_duty_at_10_um() {
        for c in DEFAULT_AXES {
            assert!(c.validate().is_ok());
            assert!((c.output(10.0) - 0.59).abs() < 0.01, "{}", c.output(10.0));
        }
    }

    #[test]
    fn bad_pairs_are_refused() {
        let mut c = LffcConfig::default();
        c.b_max_um = c.b_min_um;
        assert!(matches!(c.validate(), Err(LffcError::Order { .. })));
        let c = LffcConfig {
            dv_min: f64::NAN,
            ..LffcConfig::default()
        };
        assert_eq!(c.validate(), Err(LffcError::NonFinite));
        let c = LffcConfig {
            dv_max: 1.2,
            ..LffcConfig::default()
        };
        assert_eq!(c.validate(), Err(LffcError::Duty(1.2)));
    }
}
