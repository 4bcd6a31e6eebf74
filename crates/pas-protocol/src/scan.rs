//! The wire types of `scan` (a raster scan): its parameters ([`ScanParams`]), its result
//! ([`ScanResult`], with a row per line, [`ScanLineResult`]; or [`ScanStarted`]) and its
//! events ([`ScanLineStart`], [`ScanLineEnd`] — the `scan_line` event — [`ScanFrame`] of a
//! learning scan, and [`ScanDone`]).

use crate::params::{ParamError, Validate};
use crate::values::Axes;
use serde::{Deserialize, Serialize};

/// Most lines one scan may have (the daemon's limit: the per-line table must fit in one
/// protocol line).
pub const MAX_SCAN_LINES: u32 = 512;

/// Most frames of one learning scan (`learn`).
pub const MAX_SCAN_FRAMES: u32 = 100;

/// `scan` parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanParams {
    /// The fast axis's line `[A, B]`: every line (the first at least) starts at A, µm.
    pub x_um: [f64; 2],
    /// The slow axis `[C, D]`: the first line at C, the last at D, µm.
    pub y_um: [f64; 2],
    /// Number of lines (1 to [`MAX_SCAN_LINES`]; one line needs C = D).
    pub lines: u32,
    /// Lines traced per second.
    pub line_rate_hz: f64,
    /// Trace every other line backwards (B → A) instead of retracing (default false).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub serpentine: bool,
    /// Share of each pass spent in its turnaround (default 0.15; 0.05 to 0.5).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub turnaround_fraction: Option<f64>,
    /// Run the raster this many times (frames, 1 to [`MAX_SCAN_FRAMES`]) with a duty
    /// correction learned frame by frame, continuing from the one the daemon holds for this
    /// raster and mode (iterative learning; needs a mode with the PI). The answer is the last
    /// frame's, with a row per frame in `frames`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learn: Option<u32>,
    /// `true` (default): answer at the end with the errors; `false`: answer at once,
    /// `scan_line_start`, `scan_line` and `scan_done` events follow.
    #[serde(default = "default_true")]
    pub wait: bool,
}

fn default_true() -> bool {
    true
}

impl Validate for ScanParams {
    fn validate(&self) -> Result<(), ParamError> {
        for (field, v) in [
            ("x_um", self.x_um[0]),
            ("x_um", self.x_um[1]),
            ("y_um", self.y_um[0]),
            ("y_um", self.y_um[1]),
            ("line_rate_hz", self.line_rate_hz),
        ] {
            if !v.is_finite() {
                return Err(ParamError::NotFinite(field));
            }
        }
        if self.lines == 0 {
            return Err(ParamError::NotPositive {
                field: "lines",
                value: 0.0,
            });
        }
        if self.lines > MAX_SCAN_LINES {
            return Err(ParamError::AboveMax {
                field: "lines",
                max: f64::from(MAX_SCAN_LINES),
            });
        }
        if self.line_rate_hz <= 0.0 {
            return Err(ParamError::NotPositive {
                field: "line_rate_hz",
                value: self.line_rate_hz,
            });
        }
        // As a trajectory's: a scan is bounded in time (and its wait with it).
        if f64::from(self.lines) / self.line_rate_hz > crate::params::MAX_TRACK_S {
            return Err(ParamError::ScanTooLong {
                lines: self.lines,
                line_rate_hz: self.line_rate_hz,
            });
        }
        if let Some(f) = self.turnaround_fraction {
            if !f.is_finite() {
                return Err(ParamError::NotFinite("turnaround_fraction"));
            }
        }
        if let Some(frames) = self.learn {
            if frames == 0 {
                return Err(ParamError::NotPositive {
                    field: "learn",
                    value: 0.0,
                });
            }
            if frames > MAX_SCAN_FRAMES {
                return Err(ParamError::AboveMax {
                    field: "learn",
                    max: f64::from(MAX_SCAN_FRAMES),
                });
            }
            // All the frames together are bounded in time as one scan is.
            let lines = f64::from(self.lines) * f64::from(frames);
            if lines / self.line_rate_hz > crate::params::MAX_TRACK_S {
                return Err(ParamError::ScanFramesTooLong {
                    frames,
                    lines: self.lines,
                    line_rate_hz: self.line_rate_hz,
                });
            }
        }
        Ok(())
    }
}

/// The errors over one line's useful part.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScanLineResult {
    /// The line, from 0.
    pub line: u32,
    /// Largest |reference − position| per axis along the line, µm.
    pub max_error_um: Axes<f64>,
    /// RMS error per axis along the line, µm.
    pub rms_error_um: Axes<f64>,
}

/// The errors over one frame of a learning scan.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScanFrameResult {
    /// The frame, from 1.
    pub frame: u32,
    /// Largest |reference − position| per axis over the frame's lines, µm.
    pub max_error_um: Axes<f64>,
    /// RMS error per axis over the frame's lines, µm.
    pub rms_error_um: Axes<f64>,
    /// Largest |correction| per axis after learning from the frame, duty.
    pub peak_correction_duty: Axes<f64>,
}

/// Result of a waiting `scan`: at its end, or — `stopped` — when a `stop` or `servo off`
/// ended it, with the lines measured to their end by then.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScanResult {
    /// One row per line measured, in order (errors rounded to 0.1 nm); of the last frame
    /// when learning (the frame in progress when stopped).
    pub lines: Vec<ScanLineResult>,
    /// A learning scan's frames, in order (empty without `learn`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub frames: Vec<ScanFrameResult>,
    /// Largest |reference − position| per axis over the useful parts of the lines
    /// measured, µm.
    pub max_error_um: Axes<f64>,
    /// RMS error per axis over the useful parts of the lines measured, µm.
    pub rms_error_um: Axes<f64>,
    /// Ended early by `stop` (or `servo off`): `lines` holds the lines measured to their end
    /// before it (a line cut short is in no figure).
    pub stopped: bool,
    /// Lines the scan measured whose row is missing because their `scan_line` event did not
    /// reach this wait (the daemon's event path overflowed); the overall figures still cover
    /// them. Absent when every row is there.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub missing_lines: Vec<u32>,
    /// Speed along a line, µm/s.
    pub line_speed_um_per_s: f64,
    /// How long the raster takes (after the approach to its start), s; a learning scan's
    /// frames together (without the approaches between them); a stopped scan ran for less.
    pub duration_s: f64,
}

/// Result of `scan` with `wait: false`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScanStarted {
    /// Always `true`.
    pub started: bool,
    /// How long the raster lasts after the approach to its start, s.
    pub duration_s: f64,
}

/// Result of `scan`: the errors at the end (`wait: true`, the default) or the start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ScanReply {
    /// The scan is done.
    Done(ScanResult),
    /// The scan started.
    Started(ScanStarted),
}

/// `scan_line_start`: a line's useful part starts (the recording's mark of each line).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScanLineStart {
    /// Loop time, s.
    pub t_s: f64,
    /// The line, from 0.
    pub line: u32,
}

/// `scan_line`: a line ended; the errors along its useful part.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScanLineEnd {
    /// Loop time, s.
    pub t_s: f64,
    /// The line, from 0.
    pub line: u32,
    /// Largest |reference − position| per axis along the line, µm.
    pub max_error_um: Axes<f64>,
    /// RMS error per axis along the line, µm.
    pub rms_error_um: Axes<f64>,
}

/// `scan_frame`: a frame of a learning scan ended.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScanFrame {
    /// Loop time, s.
    pub t_s: f64,
    /// The frame, from 1.
    pub frame: u32,
    /// Largest |reference − position| per axis over the frame's lines, µm.
    pub max_error_um: Axes<f64>,
    /// RMS error per axis over the frame's lines, µm.
    pub rms_error_um: Axes<f64>,
    /// Largest |correction| per axis after learning from the frame, duty.
    pub peak_correction_duty: Axes<f64>,
}

/// `scan_done`: the scan finished, or was ended early (`stopped`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScanDone {
    /// Loop time, s.
    pub t_s: f64,
    /// Lines measured to their end.
    pub lines: u32,
    /// Largest |reference − position| per axis over those lines, µm.
    pub max_error_um: Axes<f64>,
    /// RMS error per axis over those lines, µm.
    pub rms_error_um: Axes<f64>,
    /// Ended early by `stop`, `servo off` or a fault (absent in recordings made before it
    /// was reported: false).
    #[serde(default)]
    pub stopped: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn params_parse_with_defaults_and_refuse_nonsense() {
        let p: ScanParams =
            serde_json::from_str(r#"{"x_um":[2,16],"y_um":[2,16],"lines":16,"line_rate_hz":10}"#)
                .unwrap();
        assert!(!p.serpentine && p.wait && p.turnaround_fraction.is_none());
        assert!(p.validate().is_ok());
        let zero = ScanParams { lines: 0, ..p };
        assert!(zero.validate().unwrap_err().to_string().contains("lines"));
        let many = ScanParams { lines: 513, ..p };
        assert!(many.validate().is_err());
        let nan = ScanParams {
            line_rate_hz: f64::NAN,
            ..p
        };
        assert!(nan.validate().is_err());
        // Bounded in time like a trajectory: 600 s of lines at most, whatever the rate.
        for rate in [1e-300, 0.01] {
            let slow = ScanParams {
                line_rate_hz: rate,
                ..p
            };
            let e = slow.validate().unwrap_err().to_string();
            assert!(
                e.contains("at most 600 s") && e.contains("at least 0.02666"),
                "{e}"
            );
        }
        let just = ScanParams {
            line_rate_hz: 16.0 / 600.0,
            ..p
        };
        assert!(just.validate().is_ok());
        // Learning: 1 to 100 frames, all of them within 600 s.
        let learn = |frames, line_rate_hz| ScanParams {
            learn: Some(frames),
            line_rate_hz,
            ..p
        };
        assert!(learn(100, 10.0).validate().is_ok());
        assert!(learn(0, 10.0)
            .validate()
            .unwrap_err()
            .to_string()
            .contains("learn"));
        assert!(learn(101, 10.0)
            .validate()
            .unwrap_err()
            .to_string()
            .contains("100"));
        let e = learn(40, 1.0).validate().unwrap_err().to_string();
        assert!(
            e.contains("40 frames") && e.contains("at most 600 s") && e.contains("at most 37"),
            "{e}"
        );
        assert!(learn(37, 1.0).validate().is_ok());
        assert!(serde_json::from_str::<ScanParams>(
            r#"{"x_um":[2,16],"y_um":[2,16],"lines":16,"line_rate_hz":10,"speed":3}"#
        )
        .is_err());
    }
}
