//! Shared vocabulary of the workspace: the number of axes, the controller modes, the per-tick
//! breakdown of the controller output and the workspace limits.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Number of axes of the stage (X and Y DOF of the paper).
pub const AXES: usize = 2;

/// One value per axis, index 0 = X, 1 = Y.
pub type Axes<T> = [T; AXES];

/// Controller mode of an axis. Names on the wire and in config are the kebab-case strings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// Fixed duty set by `drive`; no feedforward, no feedback.
    Open,
    /// Linear feedforward only (eqs 1–2).
    Lffc,
    /// LFFC + NN feedforward (eqs 3–4), open loop.
    LffcNn,
    /// PI feedback only.
    Pi,
    /// PI feedback + LFFC feedforward (the NN's baseline).
    PiLffc,
    /// PI feedback + LFFC + NN feedforward (the paper's Fig. 8).
    #[default]
    PiNn,
    /// PI feedback + the inverse of the identified hysteresis model as the whole feedforward
    /// (no LFFC; [`crate::hysteresis`]).
    PiPim,
}

impl Mode {
    /// All modes, in the order of the documentation.
    pub const ALL: [Mode; 7] = [
        Mode::Open,
        Mode::Lffc,
        Mode::LffcNn,
        Mode::Pi,
        Mode::PiLffc,
        Mode::PiNn,
        Mode::PiPim,
    ];

    /// The wire / config name of the mode.
    pub const fn as_str(self) -> &'static str {
        match self {
            Mode::Open => "open",
            Mode::Lffc => "lffc",
            Mode::LffcNn => "lffc-nn",
            Mode::Pi => "pi",
            Mode::PiLffc => "pi-lffc",
            Mode::PiNn => "pi-nn",
            Mode::PiPim => "pi-pim",
        }
    }

    /// Whether the PI feedback is active in this mode.
    pub const fn uses_pi(self) -> bool {
        matches!(self, Mode::Pi | Mode::PiLffc | Mode::PiNn | Mode::PiPim)
    }

    /// Whether the LFFC feedforward is active in this mode.
    pub const fn uses_lffc(self) -> bool {
        matches!(self, Mode::Lffc | Mode::LffcNn | Mode::PiLffc | Mode::PiNn)
    }

    /// Whether the NN feedforward is active in this mode.
    pub const fn uses_nn(self) -> bool {
        matches!(self, Mode::LffcNn | Mode::PiNn)
    }

    /// Whether the inverse hysteresis model is the feedforward in this mode.
    pub const fn uses_pim(self) -> bool {
        matches!(self, Mode::PiPim)
    }

    /// Whether this mode has a feedforward (LFFC, NN or the inverse hysteresis model).
    pub const fn uses_feedforward(self) -> bool {
        self.uses_lffc() || self.uses_nn() || self.uses_pim()
    }
}

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Error of [`Mode::from_str`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown mode `{0}`; expected one of open, lffc, lffc-nn, pi, pi-lffc, pi-nn, pi-pim")]
pub struct UnknownMode(pub String);

impl FromStr for Mode {
    type Err = UnknownMode;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Mode::ALL
            .iter()
            .copied()
            .find(|m| m.as_str() == s)
            .ok_or_else(|| UnknownMode(s.to_string()))
    }
}

/// What the controller of one axis did in one tick, every term in duty units (0..1 scale).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Breakdown {
    /// LFFC feedforward term (eqs 1–2).
    pub lffc: f64,
    /// NN feedforward term (eqs 10–11).
    pub nn: f64,
    /// Proportional feedback term.
    pub p: f64,
    /// Integral feedback term.
    pub i: f64,
    /// Duty sent to the plant after the output limiter, always in [0, 1].
    pub total: f64,
}

/// The rectangle of positions `move` accepts, per axis, in µm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Workspace {
    /// Lower bound per axis, µm.
    pub min_um: Axes<f64>,
    /// Upper bound per axis, µm.
    pub max_um: Axes<f64>,
}

impl Default for Workspace {
    /// 0.5–18 µm on both axes: inside the 30 µm theoretical stroke, covering the paper's moves.
    fn default() -> Self {
        Workspace {
            min_um: [0.5; AXES],
            max_um: [18.0; AXES],
        }
    }
}

impl Workspace {
    /// Whether `position_um` lies inside the workspace on `axis` (finite and within bounds).
    pub fn contains(&self, axis: usize, position_um: f64) -> bool {
        position_um.is_finite()
            && position_um >= self.min_um[axis]
            && position_um <= self.max_um[axis]
    }

    /// Normalizes a position to [0, 1] over the workspace of `axis` (the paper's `X^n`).
    pub fn normalize(&self, axis: usize, position_um: f64) -> f64 {
        (position_um - self.min_um[axis]) / (self.max_um[axis] - self.min_um[axis])
    }

    /// Inverse of [`Workspace::normalize`].
    pub fn denormalize(&self, axis: usize, normalized: f64) -> f64 {
        self.min_um[axis] + normalized * (self.max_um[axis] - self.min_um[axis])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mode_names_round_trip() {
        for m in Mode::ALL {
            assert_eq!(m.as_str().parse::<Mode>().unwrap(), m);
            assert_eq!(
                serde_json::to_string(&m).unwrap(),
                format!("\"{}\"", m.as_str())
            );
        }
        assert!("pi_nn".parse::<Mode>().is_err());
    }

    #[test]
    fn workspace_normalization_round_trips() {
        let ws = Workspace::default();
        for x in [0.5, 3.0, 18.0] {
            let n = ws.normalize(0, x);
            assert!((ws.denormalize(0, n) - x).abs() < 1e-12);
        }
        assert!(!ws.contains(1, f64::NAN));
        assert!(!ws.contains(1, 18.5));
    }
}
