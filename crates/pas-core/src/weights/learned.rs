//! The `learned` section of a weights file (version 3): a learned duty correction of a
//! repeated trajectory ([`crate::ilc`]) saved beside the networks, so that `--learned` works
//! after a restart or on another daemon of the same stage.
//!
//! ```json
//! "learned": {
//!   "trajectory": {"kind": "circle", "radius_um": 7.5, "freq_hz": 2.0,
//!                  "center_um": [9.25, 9.25], "cycles": 1.0},
//!   "mode": "pi-nn",
//!   "periods": 20,
//!   "x": [0.0012, ...],
//!   "y": [-0.0031, ...]
//! }
//! ```
//!
//! - `trajectory` is what the correction is valid for: shape, amplitude, frequency, centre
//!   and phase exactly as the trajectory was asked for, with `cycles` 1
//!   ([`LearnedCorrection::key`]); a `track … --learned` of any other trajectory is refused.
//! - `mode` is the feedforward it corrects (a correction learned on `pi-lffc` is wrong on
//!   `pi-nn`).
//! - `x`, `y`: the duty correction per phase bin over one period, the same number of bins on
//!   both axes (1 to [`MAX_BINS`]), each finite and within ±[`MAX_LEARNED_DUTY`].
//!
//! The correction is learned on top of the feedforward in use, so it belongs with these
//! networks: loading a weights file replaces both (a file without `learned` leaves no
//! correction held).
//!
//! The checksum (version 3) covers the section after every version 2 field: a presence word,
//! then the trajectory's kind and each of its numbers in declaration order (IEEE-754 bits),
//! the mode's name, `periods`, the bin count and every value, so that one changed digit is
//! refused like anywhere else.

use super::{Fnv1a64, WeightsError};
use crate::ilc::{Correction, MAX_BINS};
use crate::setpoint::Trajectory;
use crate::stage::LearnedCorrection;
use crate::types::{Mode, AXES};
use serde::{Deserialize, Serialize};

/// Largest |correction| a file may hold, duty: the whole duty range. The learning clamps its
/// table to `[stage.learn] max_correction_duty` (default 0.5, at most 1), so no learned table
/// exceeds it.
pub const MAX_LEARNED_DUTY: f64 = 1.0;

/// A learned correction as a weights file holds it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LearnedDoc {
    /// The trajectory it serves, `cycles` = 1.
    pub trajectory: Trajectory,
    /// The mode it was learned in.
    pub mode: Mode,
    /// Periods learned in total.
    pub periods: u64,
    /// X's duty correction per phase bin.
    pub x: Vec<f64>,
    /// Y's duty correction per phase bin.
    pub y: Vec<f64>,
}

impl LearnedDoc {
    /// The section describing `l`.
    pub fn from_learned(l: &LearnedCorrection) -> LearnedDoc {
        let c = &l.correction;
        LearnedDoc {
            trajectory: LearnedCorrection::key(&l.trajectory),
            mode: l.mode,
            periods: l.periods,
            x: c.values(0).to_vec(),
            y: c.values(1).to_vec(),
        }
    }

    /// Checks the bins and the values (not the checksum: the file does that).
    pub fn validate(&self) -> Result<(), WeightsError> {
        let n = self.x.len();
        if n == 0 || n > MAX_BINS || self.y.len() != n {
            return Err(WeightsError::Shape(format!(
                "learned correction: x has {} bins and y {}; both need the same number, \
                 1 to {MAX_BINS}",
                n,
                self.y.len()
            )));
        }
        if LearnedCorrection::key(&self.trajectory) != self.trajectory {
            return Err(WeightsError::Shape(
                "learned correction: its trajectory's cycles must be 1".into(),
            ));
        }
        if !self.trajectory.freq_hz().is_finite() || self.trajectory.freq_hz() <= 0.0 {
            return Err(WeightsError::NonFinite(
                "learned correction: trajectory frequency".into(),
            ));
        }
        for (name, values) in [("x", &self.x), ("y", &self.y)] {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(WeightsError::NonFinite(format!(
                    "learned correction {name}[{i}]"
                )));
            }
            if let Some(i) = values.iter().position(|v| v.abs() > MAX_LEARNED_DUTY) {
                return Err(WeightsError::OutOfBounds(format!(
                    "learned correction {name}[{i}] = {} is beyond ±{MAX_LEARNED_DUTY} duty",
                    values[i]
                )));
            }
        }
        Ok(())
    }

    /// The correction the section describes (validates first).
    pub fn to_learned(&self) -> Result<LearnedCorrection, WeightsError> {
        self.validate()?;
        let values: [&[f64]; AXES] = [&self.x, &self.y];
        let correction = Correction::from_values(values)
            .ok_or_else(|| WeightsError::Shape("learned correction does not fit".into()))?;
        Ok(LearnedCorrection {
            trajectory: self.trajectory,
            mode: self.mode,
            periods: self.periods,
            correction,
            // Not saved: it fits the stage's hysteresis memory of the session it was learned
            // in (see `LearnedCorrection::integral_duty`).
            integral_duty: None,
        })
    }

    /// Feeds the section into a version 3 checksum (see the module docs).
    pub(super) fn hash_into(section: Option<&LearnedDoc>, h: &mut Fnv1a64) {
        let Some(l) = section else {
            h.u64(0);
            return;
        };
        h.u64(1);
        match l.trajectory {
            Trajectory::Circle {
                radius_um,
                freq_hz,
                center_um,
                cycles,
            } => {
                h.str("circle");
                for v in [radius_um, freq_hz, center_um[0], center_um[1], cycles] {
                    h.f64(v);
                }
            }
            Trajectory::Sine {
                amplitude_um,
                freq_hz,
                center_um,
                phase_rad,
                cycles,
            } => {
                h.str("sine");
                for v in [
                    amplitude_um[0],
                    amplitude_um[1],
                    freq_hz,
                    center_um[0],
                    center_um[1],
                    phase_rad[0],
                    phase_rad[1],
                    cycles,
                ] {
                    h.f64(v);
                }
            }
        }
        h.str(l.mode.as_str());
        h.u64(l.periods);
        for values in [&l.x, &l.y] {
            h.u64(values.len() as u64);
            for &v in values.iter() {
                h.f64(v);
            }
        }
    }
}
