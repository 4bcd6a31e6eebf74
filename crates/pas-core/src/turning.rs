//! Turning-value tracker: the last upper and lower reversal points of an axis.
//!
//! The paper (section 2) describes the hysteresis state by the *turning values* — the
//! position extremes where the motion last reversed: the upper turning value `X_TU` (where a
//! rise turned into a fall) and the lower one `X_TL`. The NN gets the one that started the
//! current monotone segment: while rising, the lower turning value; while falling, the upper.
//!
//! # Robustness
//! The measured position is quantized (the paper's encoders: 0.061 µm per count; the plant
//! backend says its resolution) and jitters by a few counts when the stage holds still under
//! PI. A reversal is therefore *confirmed* only when the motion has come back from its running
//! extreme by more than the reversal threshold (a hysteresis band, default 5 counts of the
//! plant's resolution): jitter inside the band never creates a turning value, and a confirmed
//! reversal records the extreme itself (not the point of confirmation) as the turning value.
//! Until the first confirmed motion the direction is unknown and the turning value is the
//! starting position.

use crate::types::Workspace;
use serde::{Deserialize, Serialize};

/// Encoder counts in the default reversal threshold.
pub const DEFAULT_THRESHOLD_COUNTS: f64 = 5.0;

/// Tracker settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct TurningConfig {
    /// The motion must come back by more than this from its extreme before a reversal is
    /// confirmed, µm. `None` (the default): [`DEFAULT_THRESHOLD_COUNTS`] counts of the plant's
    /// position resolution (0.305 µm for the paper's encoders): above the few counts of jitter
    /// of a held position, far below the µm scale on which the hysteresis branches differ.
    pub reversal_threshold_um: Option<f64>,
}

/// Why a [`TurningConfig`] was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("reversal_threshold_um must be finite and >= 0 (got {0})")]
pub struct TurningError(pub f64);

impl TurningConfig {
    /// Checks the settings.
    pub fn validate(&self) -> Result<(), TurningError> {
        match self.reversal_threshold_um {
            Some(t) if !(t.is_finite() && t >= 0.0) => Err(TurningError(t)),
            _ => Ok(()),
        }
    }

    /// The reversal threshold for a plant of resolution `resolution_um` (µm per count), µm.
    pub fn threshold_um(&self, resolution_um: f64) -> f64 {
        self.reversal_threshold_um
            .unwrap_or(DEFAULT_THRESHOLD_COUNTS * resolution_um)
    }
}

/// Direction of the current monotone segment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    /// Not yet moved beyond the band.
    Unknown,
    /// Rising.
    Up,
    /// Falling.
    Down,
}

/// Turning-value state of one axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TurningTracker {
    threshold_um: f64,
    direction: Direction,
    /// Running max while rising, running min while falling.
    extreme_um: f64,
    /// Range seen while the direction is unknown.
    seen_min_um: f64,
    seen_max_um: f64,
    upper_um: f64,
    lower_um: f64,
}

impl TurningTracker {
    /// A tracker with reversal threshold `threshold_um` (see
    /// [`TurningConfig::threshold_um`]) that starts at `position_um` with unknown direction.
    pub fn new(threshold_um: f64, position_um: f64) -> TurningTracker {
        let mut t = TurningTracker {
            threshold_um: if threshold_um.is_finite() {
                threshold_um.max(0.0)
            } else {
                0.0
            },
            direction: Direction::Unknown,
            extreme_um: 0.0,
            seen_min_um: 0.0,
            seen_max_um: 0.0,
            upper_um: 0.0,
            lower_um: 0.0,
        };
        t.reset(position_um);
        t
    }

    /// Forgets the history: starts again at `position_um`.
    pub fn reset(&mut self, position_um: f64) {
        let p = if position_um.is_finite() {
            position_um
        } else {
            0.0
        };
        self.direction = Direction::Unknown;
        self.extreme_um = p;
        self.seen_min_um = p;
        self.seen_max_um = p;
        self.upper_um = p;
        self.lower_um = p;
    }

    /// Feeds one measured position (non-finite values are ignored).
    #[inline]
    pub fn update(&mut self, position_um: f64) {
        if !position_um.is_finite() {
            return;
        }
        let p = position_um;
        match self.direction {
            Direction::Unknown => {
                self.seen_min_um = self.seen_min_um.min(p);
                self.seen_max_um = self.seen_max_um.max(p);
                if p - self.seen_min_um > self.threshold_um {
                    self.direction = Direction::Up;
                    self.lower_um = self.seen_min_um;
                    self.extreme_um = p;
                } else if self.seen_max_um - p > self.threshold_um {
                    self.direction = Direction::Down;
                    self.upper_um = self.seen_max_um;
                    self.extreme_um = p;
                }
            }
            Direction::Up => {
                if p > self.extreme_um {
                    self.extreme_um = p;
                } else if self.extreme_um - p > self.threshold_um {
                    self.upper_um = self.extreme_um;
                    self.direction = Direction::Down;
                    self.extreme_um = p;
                }
            }
            Direction::Down => {
                if p < self.extreme_um {
                    self.extreme_um = p;
                } else if p - self.extreme_um > self.threshold_um {
                    self.lower_um = self.extreme_um;
                    self.direction = Direction::Up;
                    self.extreme_um = p;
                }
            }
        }
    }

    /// Direction of the current segment.
    pub fn direction(&self) -> Direction {
        self.direction
    }

    /// Last upper turning value `X_TU`, µm.
    pub fn upper_um(&self) -> f64 {
        self.upper_um
    }

    /// Last lower turning value `X_TL`, µm.
    pub fn lower_um(&self) -> f64 {
        self.lower_um
    }

    /// The turning value that started the current segment, µm (the NN's input).
    pub fn current_um(&self) -> f64 {
        match self.direction {
            Direction::Up => self.lower_um,
            Direction::Down => self.upper_um,
            Direction::Unknown => self.extreme_um,
        }
    }

    /// [`TurningTracker::current_um`] normalized over the workspace of `axis` (`X_T^n`).
    pub fn current_n(&self, workspace: &Workspace, axis: usize) -> f64 {
        workspace.normalize(axis, self.current_um())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// One encoder count, µm (the paper's linear encoders).
    const ENCODER_COUNT_UM: f64 = 0.061;

    fn quantize(p: f64) -> f64 {
        (p / ENCODER_COUNT_UM).round() * ENCODER_COUNT_UM
    }

    #[test]
    fn the_default_threshold_is_five_counts_of_the_plants_resolution() {
        let c = TurningConfig::default();
        assert!((c.threshold_um(0.061) - 0.305).abs() < 1e-12);
        assert!((c.threshold_um(0.5) - 2.5).abs() < 1e-12);
        let fixed = TurningConfig {
            reversal_threshold_um: Some(0.2),
        };
        assert_eq!(fixed.threshold_um(0.5), 0.2);
        assert!(TurningConfig {
            reversal_threshold_um: Some(-1.0)
        }
        .validate()
        .is_err());
        // A coarse encoder's jitter of a few counts is no reversal.
        let res = 0.5;
        let mut t = TurningTracker::new(c.threshold_um(res), 5.0);
        for k in 0..100 {
            t.update(5.0 + res * [0.0, 2.0, -2.0, 1.0][k % 4]);
        }
        assert_eq!(t.direction(), Direction::Unknown);
    }

    #[test]
    fn noise_of_a_few_counts_makes_no_false_reversal() {
        let mut rng = Rng::new(7);
        let mut t =
            TurningTracker::new(TurningConfig::default().threshold_um(ENCODER_COUNT_UM), 5.0);
        // Ramp up 5 → 12 µm with ±2 counts of noise, then hold with the same noise.
        for k in 0..=7000 {
            let p = 5.0 + 7.0 * k as f64 / 7000.0;
            let noise = (rng.uniform() * 5.0 - 2.5).round() * ENCODER_COUNT_UM;
            t.update(quantize(p) + noise);
            assert_ne!(t.direction(), Direction::Down, "false reversal at {p}");
        }
        for _ in 0..20_000 {
            let noise = (rng.uniform() * 5.0 - 2.5).round() * ENCODER_COUNT_UM;
            t.update(quantize(12.0) + noise);
            assert_ne!(t.direction(), Direction::Down);
        }
        assert_eq!(t.direction(), Direction::Up);
        assert!((t.current_um() - 5.0).abs() <= 3.0 * ENCODER_COUNT_UM);
    }

    #[test]
    fn real_reversals_are_caught_at_their_extremes() {
        let mut rng = Rng::new(3);
        let mut t =
            TurningTracker::new(TurningConfig::default().threshold_um(ENCODER_COUNT_UM), 2.0);
        let mut path = |from: f64, to: f64, t: &mut TurningTracker| {
            for k in 0..=2000 {
                let p = from + (to - from) * k as f64 / 2000.0;
                let noise = (rng.uniform() * 3.0 - 1.5).round() * ENCODER_COUNT_UM;
                t.update(quantize(p) + noise);
            }
        };
        path(2.0, 16.0, &mut t);
        assert_eq!(t.direction(), Direction::Up);
        path(16.0, 8.0, &mut t);
        assert_eq!(t.direction(), Direction::Down);
        assert!(
            (t.upper_um() - 16.0).abs() <= 2.0 * ENCODER_COUNT_UM,
            "{}",
            t.upper_um()
        );
        assert_eq!(t.current_um(), t.upper_um());
        path(8.0, 12.0, &mut t);
        assert_eq!(t.direction(), Direction::Up);
        assert!(
            (t.lower_um() - 8.0).abs() <= 2.0 * ENCODER_COUNT_UM,
            "{}",
            t.lower_um()
        );
        assert_eq!(t.current_um(), t.lower_um());
        // A reversal of 1 µm (well above the band) is caught.
        path(12.0, 11.0, &mut t);
        assert_eq!(t.direction(), Direction::Down);
        assert!((t.upper_um() - 12.0).abs() <= 2.0 * ENCODER_COUNT_UM);
    }

    #[test]
    fn normalized_over_the_workspace() {
        let ws = Workspace::default();
        let t = TurningTracker::new(
            TurningConfig::default().threshold_um(ENCODER_COUNT_UM),
            ws.max_um[1],
        );
        assert!((t.current_n(&ws, 1) - 1.0).abs() < 1e-12);
    }
}
