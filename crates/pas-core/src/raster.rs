//! Raster scans: the definition of a scan ([`Raster`]), its validation ([`RasterError`],
//! whose message names the numbers and what would pass) and its timing and path
//! ([`RasterRun`]): position and velocity of both axes at a time `t`, which line `t` belongs
//! to and whether it lies in that line's useful part. Pure and allocation-free (plain data,
//! sampled from tick time); the scan activity (`stage::activity::scanning`) runs it.
//!
//! # The path
//! The fast axis x traces lines between `x_um[0]` (A) and `x_um[1]` (B); the slow axis y
//! steps from `y_um[0]` (C, the first line) to `y_um[1]` (D, the last) over `lines` lines,
//! evenly spaced (one line: C = D).
//!
//! - **Passes.** x moves in *passes*: a constant-velocity traversal of [A, B] — the *useful
//!   part* — followed by a turnaround. Passes alternate in direction (A→B, B→A, ...).
//! - **Serpentine** (`serpentine = true`): every pass is a line, traced alternately A→B and
//!   B→A; a pass takes `1 / line_rate_hz`.
//! - **Not serpentine**: every line is traced A→B; the pass back B→A between two lines is
//!   the retrace (same shape and speed as the trace, not measured). A line (trace + retrace)
//!   takes `1 / line_rate_hz`, so a pass takes half of that and x moves twice as fast as in
//!   a serpentine scan at the same line rate.
//! - **Line rate** is therefore *lines traced per second* in both cases.
//! - **Turnarounds overscan.** A pass's last `turnaround_fraction` (default
//!   [`DEFAULT_TURNAROUND_FRACTION`]) is its turnaround, entirely outside [A, B]: the
//!   velocity goes from +v to −v as `v·(1 − 2σ(s))`, σ the quintic smoothstep
//!   `10s³ − 15s⁴ + 6s⁵` (s from 0 to 1 over the turnaround), so velocity, acceleration and
//!   jerk are continuous and the acceleration peaks at `3.75·v/T_turn`. It overshoots the
//!   line's end by `0.34375·v·T_turn` ([`RasterRun::overscan_um`]), which must fit inside the
//!   limits. The useful part is the whole constant-velocity part, exactly [A, B] — the
//!   reversal never eats into the line.
//! - **The slow axis** steps between two lines over the whole gap between their useful
//!   parts (serpentine: the turnaround; otherwise the turnaround, the retrace and the next
//!   turnaround), as `Δy·σ(s)`: y is constant along every useful part, and its velocity and
//!   acceleration are continuous and zero at both ends of the step.
//! - **Lead-in and lead-out.** The scan starts at rest `0.25·v·T_turn` before A (inside the
//!   overscan) and accelerates to v over `T_turn / 2` with velocity `v·σ(s)` (the same peak
//!   acceleration as a turnaround), so the first line is already at constant velocity at A;
//!   after the last line it brakes the same way to rest. This, not a rate ramp over the
//!   whole frame (which would distort the lines), is how the scan starts and ends smoothly.
//!   The stage approaches the start point with a shaped move before the scan's time 0.
//!
//! # Timing
//! `T_pass = 1/line_rate_hz` (serpentine) or `1/(2·line_rate_hz)`; `T_turn =
//! turnaround_fraction·T_pass`; `T_useful = T_pass − T_turn`; `v = |B − A| / T_useful`. Line
//! `k`'s useful part starts at `T_turn/2 + k·T_pass` (serpentine) or `T_turn/2 + 2k·T_pass`.
//! A time belongs to line `k` from the start of line `k`'s useful part to the start of line
//! `k + 1`'s (the lead-in belongs to line 0, the lead-out to the last line).
//!
//! # Validation
//! Finite numbers, a line of non-zero length, 1 ≤ `lines` ≤ [`MAX_SCAN_LINES`],
//! 0 < `line_rate_hz` ≤ [`MAX_LINE_RATE_HZ`], `turnaround_fraction` in
//! [[`MIN_TURNAROUND_FRACTION`], [`MAX_TURNAROUND_FRACTION`]]; the whole path — overscan
//! included — inside the limits; each axis's peak speed at most half the encoder's maximum
//! speed (as [`crate::setpoint::Trajectory::validate`]). A refusal carries its numbers: its
//! message says what was asked, the limit, and what would pass.

use crate::types::{Axes, Workspace, AXES};
use serde::{Deserialize, Serialize};

/// Most lines one scan may have (bounds the run time and the size of the per-line report,
/// which must fit in one protocol line).
pub const MAX_SCAN_LINES: u32 = 512;

/// Highest line rate, lines/s: a line (and its turnaround) must span many control ticks.
pub const MAX_LINE_RATE_HZ: f64 = 200.0;

/// Share of a pass spent in its turnaround, by default: on the default workspace (0.5–18 µm)
/// a 15 µm line then overscans by 0.91 µm at each end, which fits around a centred 15 µm
/// span.
pub const DEFAULT_TURNAROUND_FRACTION: f64 = 0.15;
/// Smallest turnaround fraction accepted (a shorter reversal needs a larger acceleration).
pub const MIN_TURNAROUND_FRACTION: f64 = 0.05;
/// Largest turnaround fraction accepted.
pub const MAX_TURNAROUND_FRACTION: f64 = 0.5;

/// Fraction of the encoder's maximum speed a scan may reach on either axis.
pub const SPEED_MARGIN: f64 = 0.5;

/// Overshoot of a turnaround beyond the line's end, in `v·T_turn`: `∫₀^½ (1 − 2σ(u)) du`.
const TURN_OVERSCAN: f64 = 0.34375;
/// Run-up of the lead-in before A, in `v·T_turn` (`T_turn/2 · ∫₀¹ σ`).
const LEAD_RUN_UP: f64 = 0.25;
/// Largest slope of the smoothstep σ (at s = ½).
const SIGMA_PEAK_SLOPE: f64 = 1.875;

/// Largest |σ''| (at s = ½ ∓ √3/6).
const SIGMA_PEAK_CURVATURE: f64 = 5.773_502_691_896_258;

/// The quintic smoothstep σ(s) on [0, 1] (0 before, 1 after).
#[inline]
fn sigma(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 + s * (-15.0 + 6.0 * s))
}

/// σ'(s) on [0, 1] (0 outside).
#[inline]
fn sigma_slope(s: f64) -> f64 {
    if !(0.0..=1.0).contains(&s) {
        return 0.0;
    }
    30.0 * s * s * (1.0 - s) * (1.0 - s)
}

/// ∫₀^s σ on [0, 1] (½ at 1).
#[inline]
fn sigma_integral(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * s * (2.5 + s * (-3.0 + s))
}

/// A raster scan, as the `scan` command asks for it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Raster {
    /// The fast axis's line: from `x_um[0]` (where the first line starts) to `x_um[1]`, µm.
    pub x_um: [f64; 2],
    /// The slow axis: the first line at `y_um[0]`, the last at `y_um[1]`, µm.
    pub y_um: [f64; 2],
    /// Number of lines.
    pub lines: u32,
    /// Lines traced per second.
    pub line_rate_hz: f64,
    /// Trace every other line backwards (no retrace).
    #[serde(default)]
    pub serpentine: bool,
    /// Share of each pass spent in its turnaround.
    #[serde(default = "default_turnaround_fraction")]
    pub turnaround_fraction: f64,
}

fn default_turnaround_fraction() -> f64 {
    DEFAULT_TURNAROUND_FRACTION
}

/// Why a [`Raster`] was refused. Plain data; the message (formatted off the control thread)
/// names the numbers and what would pass.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum RasterError {
    /// A parameter is not finite or out of its range (the text says which and why).
    #[error("{0}")]
    Bad(&'static str),
    /// The path, overscan included, leaves the limits on an axis.
    #[error(
        "the scan's path spans {} [{lo_um:.3}, {hi_um:.3}] µm{}, outside the {} [{min_um}, {max_um}] µm{}; {}",
        AXIS[*axis],
        if *axis == 0 { format!(" (its lines plus {overscan_um:.3} µm of overscan at each end for the turnarounds)") } else { String::new() },
        if *soft { "soft limits" } else { "workspace" },
        if *soft { format!(" ({}.soft.min_um, {}.soft.max_um)", AXIS[*axis], AXIS[*axis]) } else { String::new() },
        fits(*axis, *hi_um - *lo_um, *min_um, *max_um, *overscan_um)
    )]
    OutOfRange {
        /// 0 = x, 1 = y.
        axis: usize,
        /// Lowest point of the path, µm.
        lo_um: f64,
        /// Highest point of the path, µm.
        hi_um: f64,
        /// The overscan at each end of a line (x), µm.
        overscan_um: f64,
        /// The limits' lower bound, µm.
        min_um: f64,
        /// The limits' upper bound, µm.
        max_um: f64,
        /// The limits are the soft limits (else the workspace).
        soft: bool,
    },
    /// An axis would move faster than half the encoder's maximum speed.
    #[error(
        "the scan moves {} at up to {peak_um_per_s:.0} µm/s{}; scans are limited to \
         {limit_um_per_s:.0} µm/s (half the encoder's maximum speed): at most \
         {max_line_rate_hz:.1} lines/s at this size",
        AXIS[*axis],
        if *axis == 0 { " along its lines" } else { " stepping between lines" }
    )]
    TooFast {
        /// 0 = x, 1 = y.
        axis: usize,
        /// Its peak speed, µm/s.
        peak_um_per_s: f64,
        /// The limit, µm/s.
        limit_um_per_s: f64,
        /// The highest line rate that passes (rounded down to 0.1 lines/s), lines/s.
        max_line_rate_hz: f64,
    },
    /// Faster along the lines than a mode with a feedforward allows
    /// ([`FEEDFORWARD_SPEED_FRACTION`] of the encoder's speed).
    #[error(
        "the scan moves x at {speed_um_per_s:.0} µm/s along its lines; in mode {mode} scans \
         are limited to {limit_um_per_s:.0} µm/s along the lines (faster, its feedforward \
         drives the stage past the encoder's speed on the steep part of the hysteresis): at \
         most {max_line_rate_hz:.1} lines/s at this size in {mode}, or scan in mode pi"
    )]
    TooFastForFeedforward {
        /// The mode.
        mode: crate::types::Mode,
        /// Speed along the lines, µm/s.
        speed_um_per_s: f64,
        /// The limit, µm/s.
        limit_um_per_s: f64,
        /// The highest line rate that passes in this mode (rounded down to 0.1 lines/s).
        max_line_rate_hz: f64,
    },
}

/// Fraction of the encoder's maximum speed a scan may reach along its lines in a mode with a
/// feedforward (`lffc`, `lffc-nn`, `pi-lffc`, `pi-nn`, `pi-pim`). Measured on the simulated
/// stage (`pas-cli experiment`, the 15 × 15 µm raster): at 705 µm/s along the lines (40
/// lines/s) `pi-lffc` and `pi-pim` drive the stage past the encoder's speed (an
/// `encoder_read` fault mid-scan), `pi-nn` at 882 µm/s (50 lines/s); at 617 µm/s (35 lines/s)
/// all three pass, and `pi` passes at every rate the encoder allows. The feedforward drives
/// the duty at the reference's pace on the steep part of the hysteresis, where the PI's
/// correction of its residual then overshoots; the feedback alone is too slow to do so.
pub const FEEDFORWARD_SPEED_FRACTION: f64 = 0.1;

const AXIS: [&str; AXES] = ["x", "y"];

/// What would fit inside `[min, max]` on `axis` (the path spans `extent_um`).
fn fits(axis: usize, extent_um: f64, min_um: f64, max_um: f64, overscan_um: f64) -> String {
    if axis == 0 {
        let (lo, hi) = (min_um + overscan_um, max_um - overscan_um);
        if extent_um <= max_um - min_um {
            format!("lines within [{lo:.3}, {hi:.3}] µm fit with this overscan")
        } else {
            format!(
                "the lines are too long for the limits with their overscan; shorten them or \
                 lower turnaround_fraction (the overscan is {TURN_OVERSCAN}·v·T_turn)"
            )
        }
    } else {
        format!("lines within [{min_um}, {max_um}] µm fit")
    }
}

impl Raster {
    /// Checks the numbers, the path against `limits` (`soft`: they are the soft limits, for
    /// the message) and the speeds against half of `encoder_max_speed_um_per_s`.
    pub fn validate_within(
        &self,
        limits: &Workspace,
        soft: bool,
        encoder_max_speed_um_per_s: f64,
    ) -> Result<(), RasterError> {
        if self.x_um.iter().any(|v| !v.is_finite()) {
            return Err(RasterError::Bad("scan x_um must be finite"));
        }
        if self.y_um.iter().any(|v| !v.is_finite()) {
            return Err(RasterError::Bad("scan y_um must be finite"));
        }
        if self.x_um[0] == self.x_um[1] {
            return Err(RasterError::Bad(
                "scan lines need a length: x_um's two ends must differ",
            ));
        }
        if self.lines == 0 || self.lines > MAX_SCAN_LINES {
            return Err(RasterError::Bad("scan lines must be 1 to 512"));
        }
        if self.lines == 1 && self.y_um[0] != self.y_um[1] {
            return Err(RasterError::Bad(
                "a scan of one line has one y: give y_um's two ends equal, or more lines",
            ));
        }
        if !(self.line_rate_hz.is_finite()
            && self.line_rate_hz > 0.0
            && self.line_rate_hz <= MAX_LINE_RATE_HZ)
        {
            return Err(RasterError::Bad(
                "scan line_rate_hz must be finite, > 0 and at most 200 lines/s",
            ));
        }
        let f = self.turnaround_fraction;
        if !(f.is_finite() && (MIN_TURNAROUND_FRACTION..=MAX_TURNAROUND_FRACTION).contains(&f)) {
            return Err(RasterError::Bad(
                "scan turnaround_fraction must be in [0.05, 0.5]",
            ));
        }
        let run = RasterRun::new(*self);
        let bounds = run.bounds();
        for (axis, (lo, hi)) in bounds.iter().enumerate() {
            if !(limits.contains(axis, *lo) && limits.contains(axis, *hi)) {
                return Err(RasterError::OutOfRange {
                    axis,
                    lo_um: *lo,
                    hi_um: *hi,
                    overscan_um: run.overscan_um(),
                    min_um: limits.min_um[axis],
                    max_um: limits.max_um[axis],
                    soft,
                });
            }
        }
        let limit = SPEED_MARGIN * encoder_max_speed_um_per_s;
        let peak = run.peak_speed_um_per_s();
        // The faster axis is named; both speeds scale with the line rate at a fixed size.
        let axis = if peak[1] > peak[0] { 1 } else { 0 };
        if peak[axis] > limit {
            let max_rate = (self.line_rate_hz * limit / peak[axis] * 10.0).floor() / 10.0;
            return Err(RasterError::TooFast {
                axis,
                peak_um_per_s: peak[axis],
                limit_um_per_s: limit,
                max_line_rate_hz: max_rate,
            });
        }
        Ok(())
    }

    /// In `mode`: a mode with a feedforward bounds the speed along the lines to
    /// [`FEEDFORWARD_SPEED_FRACTION`] of `encoder_max_speed_um_per_s` (the raster otherwise
    /// validated).
    pub fn validate_for_mode(
        &self,
        mode: crate::types::Mode,
        encoder_max_speed_um_per_s: f64,
    ) -> Result<(), RasterError> {
        if !(mode.uses_lffc() || mode.uses_nn() || mode.uses_pim()) {
            return Ok(());
        }
        let limit = FEEDFORWARD_SPEED_FRACTION * encoder_max_speed_um_per_s;
        let speed = RasterRun::new(*self).line_speed_um_per_s();
        if speed > limit {
            let max_rate = (self.line_rate_hz * limit / speed * 10.0).floor() / 10.0;
            return Err(RasterError::TooFastForFeedforward {
                mode,
                speed_um_per_s: speed,
                limit_um_per_s: limit,
                max_line_rate_hz: max_rate,
            });
        }
        Ok(())
    }

    /// [`Raster::validate_within`] the workspace.
    pub fn validate(
        &self,
        workspace: &Workspace,
        encoder_max_speed_um_per_s: f64,
    ) -> Result<(), RasterError> {
        self.validate_within(workspace, false, encoder_max_speed_um_per_s)
    }
}

/// Where a scan is at one time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RasterPoint {
    /// Position per axis, µm.
    pub position_um: Axes<f64>,
    /// Velocity per axis, µm/s.
    pub velocity_um_per_s: Axes<f64>,
    /// The line this time belongs to (0 = the first; see the [module docs](self)).
    pub line: u32,
    /// In that line's useful (constant-velocity) part.
    pub useful: bool,
}

/// A (validated) raster prepared for sampling: its timing and path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RasterRun {
    raster: Raster,
    /// Duration of a pass, s.
    pass_s: f64,
    /// Duration of a turnaround, s.
    turn_s: f64,
    /// Duration of a useful part, s.
    useful_s: f64,
    /// Duration of the lead-in (and the lead-out), s.
    lead_s: f64,
    /// Speed along a line, µm/s.
    speed_um_per_s: f64,
    /// Sign of B − A.
    sign: f64,
    /// Passes in the scan.
    passes: u32,
    /// Time between the starts of two lines, s.
    line_spacing_s: f64,
    /// y from one line to the next, µm.
    pitch_um: f64,
}

impl RasterRun {
    /// Prepares `raster` (validated: [`Raster::validate`]).
    pub fn new(raster: Raster) -> RasterRun {
        let pass_s = if raster.serpentine {
            1.0 / raster.line_rate_hz
        } else {
            0.5 / raster.line_rate_hz
        };
        let turn_s = raster.turnaround_fraction * pass_s;
        let useful_s = pass_s - turn_s;
        let length = raster.x_um[1] - raster.x_um[0];
        let passes = if raster.serpentine {
            raster.lines
        } else {
            2 * raster.lines - 1
        };
        let pitch_um = if raster.lines > 1 {
            (raster.y_um[1] - raster.y_um[0]) / f64::from(raster.lines - 1)
        } else {
            0.0
        };
        RasterRun {
            raster,
            pass_s,
            turn_s,
            useful_s,
            lead_s: 0.5 * turn_s,
            speed_um_per_s: length.abs() / useful_s,
            sign: length.signum(),
            passes,
            line_spacing_s: if raster.serpentine {
                pass_s
            } else {
                2.0 * pass_s
            },
            pitch_um,
        }
    }

    /// The raster.
    pub fn raster(&self) -> &Raster {
        &self.raster
    }

    /// Total duration (lead-in to the end of the lead-out), s.
    pub fn duration_s(&self) -> f64 {
        2.0 * self.lead_s + f64::from(self.passes - 1) * self.pass_s + self.useful_s
    }

    /// Whether the scan is over at `t_s`.
    pub fn done(&self, t_s: f64) -> bool {
        t_s >= self.duration_s()
    }

    /// Speed along a line, µm/s.
    pub fn line_speed_um_per_s(&self) -> f64 {
        self.speed_um_per_s
    }

    /// Duration of a line's useful part, s.
    pub fn useful_s(&self) -> f64 {
        self.useful_s
    }

    /// When line `line`'s useful part starts, s after the scan's start.
    pub fn line_start_s(&self, line: u32) -> f64 {
        self.lead_s + f64::from(line) * self.line_spacing_s
    }

    /// y of line `line`, µm.
    pub fn line_y_um(&self, line: u32) -> f64 {
        self.raster.y_um[0] + f64::from(line) * self.pitch_um
    }

    /// How far a turnaround (or the lead-in and lead-out of a one-line scan) goes beyond the
    /// line's ends, µm.
    pub fn overscan_um(&self) -> f64 {
        let k = if self.passes > 1 {
            TURN_OVERSCAN
        } else {
            LEAD_RUN_UP
        };
        k * self.speed_um_per_s * self.turn_s
    }

    /// The path's extent per axis (min, max), µm.
    pub fn bounds(&self) -> Axes<(f64, f64)> {
        let [a, b] = self.raster.x_um;
        let [c, d] = self.raster.y_um;
        let o = self.overscan_um();
        [(a.min(b) - o, a.max(b) + o), (c.min(d), c.max(d))]
    }

    /// Peak speed per axis, µm/s.
    pub fn peak_speed_um_per_s(&self) -> Axes<f64> {
        let gap_s = self.line_spacing_s - self.useful_s;
        [
            self.speed_um_per_s,
            self.pitch_um.abs() * SIGMA_PEAK_SLOPE / gap_s,
        ]
    }

    /// Peak acceleration per axis, µm/s²: x in the turnarounds (and the lead-in and out,
    /// the same), `3.75·v/T_turn`; y stepping between lines, `|Δy|·(10/√3)/T_gap²`.
    pub fn peak_accel_um_per_s2(&self) -> Axes<f64> {
        let gap_s = self.line_spacing_s - self.useful_s;
        [
            2.0 * SIGMA_PEAK_SLOPE * self.speed_um_per_s / self.turn_s,
            self.pitch_um.abs() * SIGMA_PEAK_CURVATURE / (gap_s * gap_s),
        ]
    }

    /// Where the scan starts (at rest), µm.
    pub fn start_um(&self) -> Axes<f64> {
        self.sample(0.0).position_um
    }

    /// Where the scan ends (at rest), µm.
    pub fn end_um(&self) -> Axes<f64> {
        self.sample(self.duration_s()).position_um
    }

    /// The line `t_s` belongs to.
    fn line_at(&self, t_s: f64) -> u32 {
        let k = ((t_s - self.lead_s) / self.line_spacing_s).floor();
        k.clamp(0.0, f64::from(self.raster.lines - 1)) as u32
    }

    /// Where the slow axis is at `t_s` between two lines: the line `t_s` belongs to and how
    /// far y's step from it to the next line has gone, σ in [0, 1] (0 along the line, in the
    /// lead-in and after the last line): y is `line_y_um(line) + σ · pitch`.
    #[inline]
    pub fn slow_step(&self, t_s: f64) -> (u32, f64) {
        let t = t_s.clamp(0.0, self.duration_s());
        let line = self.line_at(t);
        let s = self.step_progress(line, t - self.line_start_s(line));
        (line, s.map_or(0.0, sigma))
    }

    /// The step's progress s in [0, 1] at `in_line` s after `line`'s useful part started,
    /// `None` along the line or after the last one.
    #[inline]
    fn step_progress(&self, line: u32, in_line: f64) -> Option<f64> {
        (line + 1 < self.raster.lines && in_line >= self.useful_s)
            .then(|| (in_line - self.useful_s) / (self.line_spacing_s - self.useful_s))
    }

    /// Position, velocity, line and whether useful at `t_s` after the scan's start (at rest
    /// at the start point before 0, at the end point after [`RasterRun::duration_s`]).
    #[inline]
    pub fn sample(&self, t_s: f64) -> RasterPoint {
        let t = t_s.clamp(0.0, self.duration_s());
        let (x, vx) = self.fast(t);
        let line = self.line_at(t);
        let start = self.line_start_s(line);
        let in_line = t - start;
        let useful =
            t_s >= 0.0 && in_line >= 0.0 && in_line < self.useful_s && t_s < self.duration_s();
        // The slow axis: at the line's y along its useful part, then the step to the next.
        let (mut y, mut vy) = (self.line_y_um(line), 0.0);
        if let Some(s) = self.step_progress(line, in_line) {
            let gap_s = self.line_spacing_s - self.useful_s;
            y += self.pitch_um * sigma(s);
            vy = self.pitch_um * sigma_slope(s) / gap_s;
        }
        RasterPoint {
            position_um: [x, y],
            velocity_um_per_s: [vx, vy],
            line,
            useful,
        }
    }

    /// The fast axis at `t` in [0, duration]: (position µm, velocity µm/s).
    #[inline]
    fn fast(&self, t: f64) -> (f64, f64) {
        let [a, b] = self.raster.x_um;
        let v = self.speed_um_per_s;
        if t < self.lead_s {
            // Lead-in: from rest, velocity v·σ, arriving at A at full speed.
            let d = self.sign * v;
            let s = t / self.lead_s;
            let x0 = a - d * self.lead_s * 0.5;
            return (x0 + d * self.lead_s * sigma_integral(s), d * sigma(s));
        }
        let tau = t - self.lead_s;
        let pass = ((tau / self.pass_s).floor().max(0.0) as u32).min(self.passes - 1);
        let u = tau - f64::from(pass) * self.pass_s;
        let forward = pass.is_multiple_of(2);
        let d = if forward {
            self.sign * v
        } else {
            -self.sign * v
        };
        let (from, to) = if forward { (a, b) } else { (b, a) };
        if u < self.useful_s {
            return (from + d * u, d);
        }
        let w = u - self.useful_s;
        if t >= self.duration_s() {
            // At rest at the end (exactly, whatever the rounding of `w`).
            return (to + d * self.lead_s * 0.5, 0.0);
        }
        if pass + 1 < self.passes {
            // Turnaround: velocity d·(1 − 2σ), back at the line's end after T_turn.
            let s = w / self.turn_s;
            (
                to + d * (w - 2.0 * self.turn_s * sigma_integral(s)),
                d * (1.0 - 2.0 * sigma(s)),
            )
        } else {
            // Lead-out: velocity d·(1 − σ), to rest.
            let s = w / self.lead_s;
            (
                to + d * (w.min(self.lead_s) - self.lead_s * sigma_integral(s)),
                d * (1.0 - sigma(s)),
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_mode_with_a_feedforward_bounds_the_line_speed_and_names_the_rate_that_passes() {
        use crate::types::Mode;
        // The experiment's raster: 15 µm lines at 50 lines/s, 882 µm/s along them.
        let r = Raster {
            x_um: [1.75, 16.75],
            y_um: [1.75, 16.75],
            lines: 16,
            line_rate_hz: 50.0,
            serpentine: true,
            turnaround_fraction: DEFAULT_TURNAROUND_FRACTION,
        };
        let enc = 6100.0;
        assert!(r.validate(&Workspace::default(), enc).is_ok());
        assert!(r.validate_for_mode(Mode::Pi, enc).is_ok());
        for mode in [
            Mode::PiLffc,
            Mode::PiNn,
            Mode::PiPim,
            Mode::Lffc,
            Mode::LffcNn,
        ] {
            let e = r.validate_for_mode(mode, enc).unwrap_err();
            let RasterError::TooFastForFeedforward {
                max_line_rate_hz, ..
            } = e
            else {
                panic!("{e:?}");
            };
            let msg = e.to_string();
            assert!(
                msg.contains("x at 882 µm/s along its lines")
                    && msg.contains(&format!("in mode {mode} scans are limited to 610 µm/s"))
                    && msg.contains(&format!("at most 34.5 lines/s at this size in {mode}")),
                "{msg}"
            );
            // What it names passes; a little faster does not.
            let named = Raster {
                line_rate_hz: max_line_rate_hz,
                ..r
            };
            assert!(named.validate_for_mode(mode, enc).is_ok());
            let above = Raster {
                line_rate_hz: max_line_rate_hz + 0.2,
                ..r
            };
            assert!(above.validate_for_mode(mode, enc).is_err());
        }
    }

    const ENC: f64 = 6100.0;

    fn raster(serpentine: bool) -> Raster {
        Raster {
            x_um: [1.75, 16.75],
            y_um: [1.75, 16.75],
            lines: 6,
            line_rate_hz: 10.0,
            serpentine,
            turnaround_fraction: DEFAULT_TURNAROUND_FRACTION,
        }
    }

    /// Walks the whole scan at `dt` and checks continuity, bounds and the useful parts.
    fn walk(r: Raster) -> Vec<(u32, f64, f64, f64)> {
        let run = RasterRun::new(r);
        let dt = 1e-5;
        let n = (run.duration_s() / dt).ceil() as usize + 10;
        let bounds = run.bounds();
        let v = run.line_speed_um_per_s();
        let a_peak = run.peak_accel_um_per_s2();
        assert!((a_peak[0] - 3.75 * v / (r.turnaround_fraction * run.pass_s)).abs() < 1e-6);
        let mut prev = run.sample(-dt);
        assert_eq!(
            prev.velocity_um_per_s,
            [0.0, 0.0],
            "at rest before the start"
        );
        assert_eq!(prev.position_um, run.start_um());
        // (line, start s, x at start, y) per useful part, in order.
        let mut lines = Vec::new();
        let mut prev_acc = [0.0; AXES];
        for k in 0..n {
            let t = k as f64 * dt;
            let p = run.sample(t);
            for axis in 0..AXES {
                let x = p.position_um[axis];
                assert!(
                    x >= bounds[axis].0 - 1e-9 && x <= bounds[axis].1 + 1e-9,
                    "{t}: {x} outside {:?}",
                    bounds[axis]
                );
                // Position continuous: the step is what the velocity covers.
                let step = x - prev.position_um[axis];
                let mean_v = 0.5 * (p.velocity_um_per_s[axis] + prev.velocity_um_per_s[axis]);
                assert!(
                    (step - mean_v * dt).abs() < 1e-6,
                    "{t} axis {axis}: step {step} vs {}",
                    mean_v * dt
                );
                // Velocity continuous: its change is bounded by the peak acceleration.
                let acc = (p.velocity_um_per_s[axis] - prev.velocity_um_per_s[axis]) / dt;
                assert!(
                    acc.abs() <= a_peak[axis] * 1.001 + 1e-6,
                    "{t} axis {axis}: a = {acc}, peak {a_peak:?}"
                );
                // Acceleration continuous: its change in one step is small (jerk bounded).
                if k > 1 {
                    assert!(
                        (acc - prev_acc[axis]).abs() <= a_peak[axis] * 0.02 + 1.0,
                        "{t} axis {axis}: a jumps {} → {acc}",
                        prev_acc[axis]
                    );
                }
                prev_acc[axis] = acc;
                assert!(p.velocity_um_per_s[axis].abs() <= run.peak_speed_um_per_s()[axis] + 1e-9);
            }
            if p.useful {
                // Constant velocity along x, y still, on the line.
                assert!((p.velocity_um_per_s[0].abs() - v).abs() < 1e-9, "{t}");
                assert_eq!(p.velocity_um_per_s[1], 0.0, "{t}");
                assert!((p.position_um[1] - run.line_y_um(p.line)).abs() < 1e-12);
                let (lo, hi) = (r.x_um[0].min(r.x_um[1]), r.x_um[0].max(r.x_um[1]));
                assert!(p.position_um[0] >= lo - 1e-9 && p.position_um[0] <= hi + 1e-9);
                if !prev.useful || prev.line != p.line {
                    lines.push((p.line, t, p.position_um[0], p.position_um[1]));
                }
            }
            prev = p;
        }
        assert_eq!(prev.velocity_um_per_s, [0.0, 0.0], "at rest after the end");
        assert_eq!(prev.position_um, run.end_um());
        lines
    }

    #[test]
    fn serpentine_lines_alternate_and_come_in_order() {
        let r = raster(true);
        let run = RasterRun::new(r);
        let lines = walk(r);
        assert_eq!(lines.len(), 6, "{lines:?}");
        for (k, (line, t, x, y)) in lines.iter().enumerate() {
            assert_eq!(*line, k as u32);
            // Even lines start at A, odd ones at B, each a pass (0.1 s) after the last.
            let start = if k % 2 == 0 { 1.75 } else { 16.75 };
            assert!((x - start).abs() < 0.01, "line {k} starts at {x}");
            assert!((y - (1.75 + 3.0 * k as f64)).abs() < 1e-9, "{y}");
            assert!((t - run.line_start_s(k as u32)).abs() < 1e-5 + 1e-12);
            assert!((run.line_start_s(k as u32) - (0.0075 + 0.1 * k as f64)).abs() < 1e-12);
        }
        // 15 µm in 85 ms; the turnaround overscans by 0.34375·v·T_turn.
        assert!((run.line_speed_um_per_s() - 15.0 / 0.085).abs() < 1e-9);
        assert!((run.overscan_um() - 0.34375 * 15.0 / 0.085 * 0.015).abs() < 1e-12);
        assert!((run.duration_s() - (0.015 + 5.0 * 0.1 + 0.085)).abs() < 1e-12);
        // Ends at rest past B... of the last (odd) line, which runs B → A: past A.
        assert!(run.end_um()[0] < 1.75 && run.end_um()[1] == 16.75);
    }

    #[test]
    fn without_serpentine_every_line_runs_forward_and_retraces() {
        let r = raster(false);
        let run = RasterRun::new(r);
        let lines = walk(r);
        assert_eq!(lines.len(), 6, "{lines:?}");
        for (k, (line, _, x, _)) in lines.iter().enumerate() {
            assert_eq!(*line, k as u32);
            assert!((x - 1.75).abs() < 0.01, "line {k} starts at {x}");
        }
        // A line (trace + retrace) every 0.1 s: x moves twice as fast as serpentine.
        assert!((run.line_start_s(1) - run.line_start_s(0) - 0.1).abs() < 1e-12);
        assert!(
            (run.line_speed_um_per_s() - 2.0 * RasterRun::new(raster(true)).line_speed_um_per_s())
                .abs()
                < 1e-9
        );
        // The retrace is not useful: halfway through it, line 0 is still the line, not useful.
        let mid_retrace = run.line_start_s(0) + 0.05 + 0.5 * run.useful_s();
        let p = run.sample(mid_retrace);
        assert_eq!((p.line, p.useful), (0, false));
        assert!(p.velocity_um_per_s[0] < 0.0, "retracing: {p:?}");
        assert!(run.end_um()[0] > 16.75);
    }

    #[test]
    fn one_line_and_backwards_lines() {
        let r = Raster {
            x_um: [12.0, 4.0],
            y_um: [9.0, 9.0],
            lines: 1,
            line_rate_hz: 2.0,
            serpentine: false,
            turnaround_fraction: 0.2,
        };
        r.validate(&Workspace::default(), ENC).unwrap();
        let lines = walk(r);
        assert_eq!(lines.len(), 1);
        assert!((lines[0].2 - 12.0).abs() < 0.01);
        let run = RasterRun::new(r);
        assert!(run.start_um()[0] > 12.0 && run.end_um()[0] < 4.0);
        assert_eq!(run.peak_speed_um_per_s()[1], 0.0);
        // Before the first line and after the last: line 0, not useful.
        assert_eq!((run.sample(0.0).line, run.sample(0.0).useful), (0, false));
        let end = run.sample(run.duration_s());
        assert_eq!((end.line, end.useful), (0, false));
    }

    #[test]
    fn refusals_name_the_numbers_and_what_passes() {
        let ws = Workspace::default();
        assert!(raster(true).validate(&ws, ENC).is_ok());
        assert!(raster(false).validate(&ws, ENC).is_ok());
        // Off-centre with its overscan: x [0.7, 15.7] less 0.91 µm leaves [0.5, 18].
        let low = Raster {
            x_um: [0.7, 15.7],
            ..raster(true)
        };
        let e = low.validate(&ws, ENC).unwrap_err();
        let RasterError::OutOfRange {
            axis: 0,
            overscan_um,
            ..
        } = e
        else {
            panic!("{e:?}");
        };
        assert!((overscan_um - 0.34375 * 15.0 * 0.15 / 0.85).abs() < 1e-12);
        let m = e.to_string();
        assert!(
            m.starts_with("the scan's path spans x [-0.210, 16.610] µm"),
            "{m}"
        );
        assert!(m.contains("plus 0.910 µm of overscan at each end"), "{m}");
        assert!(m.contains("outside the workspace [0.5, 18] µm"), "{m}");
        // What it names passes.
        assert!(
            m.ends_with("lines within [1.410, 17.090] µm fit with this overscan"),
            "{m}"
        );
        let shifted = Raster {
            x_um: [1.411, 16.411],
            ..low
        };
        assert!(shifted.validate(&ws, ENC).is_ok());
        // Lines too long to fit at all say so.
        let long = Raster {
            x_um: [1.0, 17.5],
            ..low
        };
        let m = long.validate(&ws, ENC).unwrap_err().to_string();
        assert!(m.contains("too long for the limits"), "{m}");
        // The soft limits are named as such.
        let soft = Workspace {
            min_um: [5.0, 0.5],
            max_um: [18.0, 18.0],
        };
        let m = raster(true)
            .validate_within(&soft, true, ENC)
            .unwrap_err()
            .to_string();
        assert!(
            m.contains("soft limits [5, 18] µm (x.soft.min_um, x.soft.max_um)"),
            "{m}"
        );
        // y outside.
        let high = Raster {
            y_um: [2.0, 18.5],
            ..raster(true)
        };
        let e = high.validate(&ws, ENC).unwrap_err();
        assert!(
            matches!(e, RasterError::OutOfRange { axis: 1, .. }),
            "{e:?}"
        );
        // Too fast: 15 µm at 30 lines/s serpentine is 15/(0.85/30) = 529 µm/s; at a tenth
        // of the encoder's speed the limit is 305 µm/s: at most 17.2 lines/s.
        let sixteen = Raster {
            lines: 16,
            ..raster(true)
        };
        let e = Raster {
            line_rate_hz: 30.0,
            ..sixteen
        }
        .validate(&ws, 610.0)
        .unwrap_err();
        let RasterError::TooFast {
            axis: 0,
            max_line_rate_hz,
            ..
        } = e
        else {
            panic!("{e:?}");
        };
        assert_eq!(max_line_rate_hz, 17.2);
        let m = e.to_string();
        assert!(m.contains("x at up to 529 µm/s along its lines"), "{m}");
        assert!(m.contains("limited to 305 µm/s"), "{m}");
        assert!(m.ends_with("at most 17.2 lines/s at this size"), "{m}");
        let at_max = Raster {
            line_rate_hz: max_line_rate_hz,
            ..sixteen
        };
        assert!(at_max.validate(&ws, 610.0).is_ok());
        // Bad numbers.
        let bad = |r: Raster| matches!(r.validate(&ws, ENC), Err(RasterError::Bad(_)));
        assert!(bad(Raster {
            lines: 0,
            ..raster(true)
        }));
        assert!(bad(Raster {
            lines: MAX_SCAN_LINES + 1,
            ..raster(true)
        }));
        assert!(bad(Raster {
            line_rate_hz: f64::NAN,
            ..raster(true)
        }));
        assert!(bad(Raster {
            line_rate_hz: 0.0,
            ..raster(true)
        }));
        assert!(bad(Raster {
            line_rate_hz: 201.0,
            ..raster(true)
        }));
        assert!(bad(Raster {
            x_um: [f64::NAN, 3.0],
            ..raster(true)
        }));
        assert!(bad(Raster {
            y_um: [2.0, f64::INFINITY],
            ..raster(true)
        }));
        assert!(bad(Raster {
            x_um: [3.0, 3.0],
            ..raster(true)
        }));
        assert!(bad(Raster {
            lines: 1,
            ..raster(true)
        }));
        assert!(bad(Raster {
            turnaround_fraction: 0.01,
            ..raster(true)
        }));
        assert!(!bad(Raster {
            lines: MAX_SCAN_LINES,
            ..raster(true)
        }));
    }

    #[test]
    fn the_slow_axis_speed_is_checked_too() {
        // Two lines 17 µm apart at 40 lines/s serpentine: y steps 17 µm in 3.75 ms.
        let r = Raster {
            x_um: [8.0, 9.0],
            y_um: [0.75, 17.75],
            lines: 2,
            line_rate_hz: 40.0,
            serpentine: true,
            turnaround_fraction: 0.15,
        };
        let e = r.validate(&Workspace::default(), ENC).unwrap_err();
        assert!(matches!(e, RasterError::TooFast { axis: 1, .. }), "{e:?}");
        assert!(e.to_string().contains("stepping between lines"), "{e}");
    }

    #[test]
    fn smoothstep_pieces_agree() {
        let h = 1e-6;
        for k in 1..100 {
            let s = k as f64 / 100.0;
            assert!(((sigma(s + h) - sigma(s - h)) / (2.0 * h) - sigma_slope(s)).abs() < 1e-6);
            assert!(
                ((sigma_integral(s + h) - sigma_integral(s - h)) / (2.0 * h) - sigma(s)).abs()
                    < 1e-6
            );
        }
        assert_eq!(sigma_integral(1.0), 0.5);
        assert!((sigma_slope(0.5) - SIGMA_PEAK_SLOPE).abs() < 1e-12);
    }
}
