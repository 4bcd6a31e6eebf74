//! Wire forms of the values the stage and the protocol share: axes, the controller mode, the
//! NN layout, a latched fault, the activity, why training ended, the workspace and an LFFC
//! boundary pair. Their serde names are the stable strings of the protocol; the daemon maps
//! its stage types onto them with exhaustive matches.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Number of axes of the stage.
pub const AXES: usize = 2;

/// One value per axis, index 0 = X, 1 = Y.
pub type Axes<T> = [T; AXES];

/// Axis names on the wire, index 0 = X, 1 = Y.
pub const AXIS_NAMES: [&str; AXES] = ["x", "y"];

/// Axis selection on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AxisName {
    /// X.
    X,
    /// Y.
    Y,
}

impl AxisName {
    /// Index, 0 = X.
    pub fn index(self) -> usize {
        match self {
            AxisName::X => 0,
            AxisName::Y => 1,
        }
    }
}

/// A list of axes as a mask, `None` = both.
pub fn axes_mask(axes: &Option<Vec<AxisName>>) -> Axes<bool> {
    match axes {
        None => [true, true],
        Some(list) => {
            let mut m = [false, false];
            for a in list {
                m[a.index()] = true;
            }
            m
        }
    }
}

/// A mask as a list of axes: `None` for both (the default on the wire).
pub fn axes_list(mask: Axes<bool>) -> Option<Vec<AxisName>> {
    match mask {
        [true, true] => None,
        [true, false] => Some(vec![AxisName::X]),
        [false, true] => Some(vec![AxisName::Y]),
        [false, false] => Some(vec![]),
    }
}

/// Implements `as_str`, `ALL`, `Display` and `FromStr` for a wire enum from one table.
macro_rules! wire_names {
    ($ty:ident { $($variant:ident => $name:literal),+ $(,)? }) => {
        impl $ty {
            /// Every value, in documentation order.
            pub const ALL: [$ty; [$($name),+].len()] = [$($ty::$variant),+];

            /// The wire string.
            pub const fn as_str(self) -> &'static str {
                match self {
                    $($ty::$variant => $name),+
                }
            }
        }

        impl fmt::Display for $ty {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.as_str())
            }
        }

        impl FromStr for $ty {
            type Err = String;

            fn from_str(s: &str) -> Result<Self, String> {
                $ty::ALL.into_iter().find(|v| v.as_str() == s).ok_or_else(|| {
                    let names: Vec<&str> = $ty::ALL.iter().map(|v| v.as_str()).collect();
                    format!("unknown {} `{s}`; one of {}", stringify!($ty), names.join(", "))
                })
            }
        }
    };
}

/// Controller mode of the stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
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
    /// PI feedback + LFFC feedforward.
    PiLffc,
    /// PI feedback + LFFC + NN feedforward (the paper's Fig. 8).
    PiNn,
    /// PI feedback + the inverse of the identified hysteresis model (no LFFC).
    PiPim,
}

wire_names!(Mode {
    Open => "open",
    Lffc => "lffc",
    LffcNn => "lffc-nn",
    Pi => "pi",
    PiLffc => "pi-lffc",
    PiNn => "pi-nn",
    PiPim => "pi-pim",
});

/// NN layout: one 2-input net per axis (eqs 6–7) or a single 4-input net (eq 5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NnVariant {
    /// Two 2-input, 1-output networks, one per axis.
    Two,
    /// One 4-input, 2-output network.
    One,
    /// Two networks whose inputs carry the hysteresis state (the reference and play
    /// offsets of it), not the paper's.
    State,
}

wire_names!(NnVariant {
    Two => "two",
    One => "one",
    State => "state",
});

/// A latched fault (`status.fault`, the `fault` event).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Fault {
    /// The plant could not read the encoders.
    EncoderRead,
    /// An encoder reported a non-finite position.
    EncoderNonFinite,
    /// An encoder jumped faster than physically possible.
    EncoderJump,
    /// The controller computed a non-finite duty.
    OutputNonFinite,
    /// The control loop missed too many deadlines.
    MissedDeadlines,
    /// Writing the duties failed.
    PlantWrite,
    /// A fault this client version does not know (a newer daemon). Never sent by this daemon.
    #[serde(other)]
    Unknown,
}

wire_names!(Fault {
    EncoderRead => "encoder_read",
    EncoderNonFinite => "encoder_non_finite",
    EncoderJump => "encoder_jump",
    OutputNonFinite => "output_non_finite",
    MissedDeadlines => "missed_deadlines",
    PlantWrite => "plant_write",
    Unknown => "unknown",
});

/// What the stage is doing (`status.activity`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activity {
    /// Holding the reference (or a duty, servo off).
    Idle,
    /// A shaped point-to-point move.
    Moving,
    /// A trajectory.
    Tracking,
    /// Training the NN.
    Training,
    /// Calibrating the LFFC.
    Calibrating,
    /// Identifying the axes' dynamics.
    Identifying,
    /// Referencing axes (the zero of incremental encoders).
    Referencing,
    /// Running a wave.
    Waving,
    /// A raster scan.
    Scanning,
    /// An activity this client version does not know (a newer daemon). Never sent by this
    /// daemon.
    #[serde(other)]
    Unknown,
}

wire_names!(Activity {
    Idle => "idle",
    Moving => "moving",
    Tracking => "tracking",
    Training => "training",
    Calibrating => "calibrating",
    Identifying => "identifying",
    Referencing => "referencing",
    Waving => "waving",
    Scanning => "scanning",
    Unknown => "unknown",
});

/// Why training ended (`train_done.reason`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrainEndReason {
    /// `train_stop` (or `stop`) was asked for.
    Requested,
    /// The time budget is spent.
    Budget,
    /// The SSE stopped improving.
    Plateau,
    /// A reason this client version does not know (a newer daemon). Never sent by this
    /// daemon.
    #[serde(other)]
    Unknown,
}

wire_names!(TrainEndReason {
    Requested => "requested",
    Budget => "budget",
    Plateau => "plateau",
    Unknown => "unknown",
});

/// The rectangle of positions `move` accepts, per axis, in µm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Workspace {
    /// Lower bound per axis, µm.
    pub min_um: Axes<f64>,
    /// Upper bound per axis, µm.
    pub max_um: Axes<f64>,
}

impl Workspace {
    /// Whether `x_um` is inside the range of `axis` (bounds included).
    pub fn contains(&self, axis: usize, x_um: f64) -> bool {
        x_um >= self.min_um[axis] && x_um <= self.max_um[axis]
    }

    /// The center of the rectangle.
    pub fn center_um(&self) -> Axes<f64> {
        [
            0.5 * (self.min_um[0] + self.max_um[0]),
            0.5 * (self.min_um[1] + self.max_um[1]),
        ]
    }
}

/// The two LFFC boundary pairs of one axis (eqs 1–2), as `calibrate` reports them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LffcPair {
    /// Lower boundary `b_min`, µm.
    pub b_min_um: f64,
    /// Duty measured at the lower boundary, `dv_min` (0..1).
    pub dv_min: f64,
    /// Upper boundary `b_max`, µm.
    pub b_max_um: f64,
    /// Duty measured at the upper boundary, `dv_max` (0..1).
    pub dv_max: f64,
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn wire_names_match_serde() {
        for m in Mode::ALL {
            assert_eq!(serde_json::to_value(m).unwrap(), json!(m.as_str()));
            assert_eq!(m.as_str().parse::<Mode>().unwrap(), m);
        }
        for f in Fault::ALL {
            assert_eq!(serde_json::to_value(f).unwrap(), json!(f.as_str()));
        }
        for a in Activity::ALL {
            assert_eq!(serde_json::to_value(a).unwrap(), json!(a.as_str()));
        }
        for r in TrainEndReason::ALL {
            assert_eq!(serde_json::to_value(r).unwrap(), json!(r.as_str()));
        }
        for v in NnVariant::ALL {
            assert_eq!(serde_json::to_value(v).unwrap(), json!(v.as_str()));
        }
        let e = "pi_nn".parse::<Mode>().unwrap_err();
        assert!(e.contains("pi-nn"), "{e}");
    }

    #[test]
    fn values_from_a_newer_daemon_are_unknown() {
        let a: Activity = serde_json::from_value(json!("levitating")).unwrap();
        assert_eq!(a, Activity::Unknown);
        let f: Fault = serde_json::from_value(json!("overheat")).unwrap();
        assert_eq!(f, Fault::Unknown);
    }

    #[test]
    fn axes_masks_and_lists() {
        assert_eq!(axes_mask(&None), [true, true]);
        assert_eq!(axes_mask(&Some(vec![AxisName::Y])), [false, true]);
        for m in [[true, true], [true, false], [false, true]] {
            assert_eq!(axes_mask(&axes_list(m)), m);
        }
    }
}
