//! The wave generator's waveforms: what each axis runs ([`AxisWave`]: a sine, a triangle, a
//! square with shaped edges, or a table of points at a point rate; each with its offset and
//! phase), the wave of both axes ([`Wave`]: started together, for a count of cycles or
//! continuously), its check against the soft limits and the stage's speed
//! ([`Wave::validate`], refusals that carry their numbers: [`WaveError`]), and its timing
//! ([`WaveRun`]: a raised-cosine ramp of the wave's time in and out). Pure and
//! allocation-free: everything here is plain data, sampled from tick time.
//!
//! # Shapes (per axis, at wave time τ, with `u = frac(f·τ + φ/2π)`)
//! Every shape starts at its offset, rising, at phase 0 (as a sine does): 90° starts a sine
//! or a triangle at its top.
//!
//! | shape | position − offset | peak speed |
//! | --- | --- | --- |
//! | `sine` | `A·sin(2πfτ + φ)` | `2πf·A` |
//! | `triangle` | `A·tri(u)`: `4u` up to ¼, `2 − 4u` to ¾, `4u − 4` after | `4f·A` |
//! | `square` | `±A`, the edges (rising at u = 0, falling at ½) minimum-jerk transitions of `rise_s` | `3.75·A/rise_s` |
//! | `table` | the points (µm), periodic, interpolated by a monotone cubic | the steepest point of the interpolant |
//!
//! **Square edges.** Each edge is the minimum-jerk transition `q(s) = 10s³ − 15s⁴ + 6s⁵`
//! over `rise_s` (default a tenth of the period, [`DEFAULT_RISE_FRACTION`]; refused when it
//! does not fit in half a period): velocity and acceleration are continuous, the peak
//! velocity is `15/8 · 2A/rise_s`. An edge is a change of the reference's acceleration, and
//! every such change rings the flexure's lightly damped mode; a minimum-jerk edge several
//! mode periods long already puts little energy there, and the axis's configured input
//! shaper (the one moves pass through, [`crate::shaper`]) cancels what is left: the stage
//! passes **square, triangle and table** waves through it (their corners and edges reach
//! the mode's frequency), at the cost of its delay (about half the mode's period, under 1 ms
//! by default). Sines are not shaped (smooth, with nothing near the mode: the shaper's delay
//! would be all it adds), as trajectories are not.
//!
//! **Tables.** Up to [`MAX_TABLE_POINTS`] points per axis (as the NV200's generator), at
//! least 2, played at `rate_hz` points per second and repeated (its period is
//! `points / rate_hz`; the wrap from the last point back to the first is a segment like the
//! others). Between points a monotone piecewise-cubic Hermite interpolant (PCHIP,
//! Fritsch–Carlson, with harmonic-mean slopes on the periodic sequence): it passes through
//! every point, its velocity is continuous, and it never overshoots — between two points it
//! stays between them, and at a local extremum its slope is 0 — so the points' range is the
//! path's range (the soft-limit check is exact). The peak speed is computed exactly per
//! segment (the cubic's derivative is a quadratic). The phase shifts the table by
//! `φ/2π` of its period; the offset is added to every point. A table travels inline
//! ([`Table`] is a fixed-capacity array), so a [`Wave`] is plain data, copied by value to
//! the control thread, never allocated there.
//!
//! # The rule of speed
//! As for trajectories ([`crate::setpoint::Trajectory::validate`]): a wave may peak at
//! [`VELOCITY_MARGIN`] (half) of the encoder's maximum speed. A refusal names the peak, the
//! limit, and what would pass at that size (the highest frequency, the shortest edge, the
//! highest point rate), rounded so that the figure named passes.
//!
//! # Timing ([`WaveRun`])
//! Both axes run on one clock, so both start on the same tick and a Lissajous figure follows
//! from different frequencies and phases. The wave's period is the longest of its axes'
//! periods; `cycles` counts those. Like a trajectory, a wave starts and ends at rest: its time
//! τ runs at a rate that ramps from 0 to 1 with a raised cosine over `ramp_cycles` periods
//! (the path is the same, slower: no step of the velocity, and so of the feedforward's lead,
//! when it starts), runs `cycles` periods at full rate — the measured window whose errors are
//! reported — and ramps down the same way. A continuous wave never ramps down: `stop` ends
//! it (the reference holds where it is, as `stop` does for any motion).

use crate::setpoint::VELOCITY_MARGIN;
use crate::types::{Axes, Workspace, AXES};
use std::f64::consts::PI;

/// Most points a table holds per axis.
pub const MAX_TABLE_POINTS: usize = 1024;

/// Fewest points a table holds.
pub const MIN_TABLE_POINTS: usize = 2;

/// A square's default rise time, as a fraction of its period.
pub const DEFAULT_RISE_FRACTION: f64 = 0.1;

/// Most periods a finite wave may run (bounds its run time, as for trajectories).
pub const MAX_WAVE_CYCLES: f64 = crate::setpoint::MAX_TRACK_CYCLES;

const AXIS_NAMES: [&str; AXES] = ["x", "y"];

/// Points of a table, µm, played at a point rate. Fixed capacity: plain data.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Table {
    len: usize,
    rate_hz: f64,
    points_um: [f64; MAX_TABLE_POINTS],
}

impl Table {
    /// A table of `points_um` played at `rate_hz` points per second; refused (naming the
    /// numbers) with fewer than [`MIN_TABLE_POINTS`] or more than [`MAX_TABLE_POINTS`]
    /// points. `axis` only names the axis in the error.
    pub fn new(axis: usize, points_um: &[f64], rate_hz: f64) -> Result<Table, WaveError> {
        let len = points_um.len();
        if !(MIN_TABLE_POINTS..=MAX_TABLE_POINTS).contains(&len) {
            return Err(WaveError::TableLength { axis, len });
        }
        let mut t = Table {
            len,
            rate_hz,
            points_um: [0.0; MAX_TABLE_POINTS],
        };
        t.points_um[..len].copy_from_slice(points_um);
        Ok(t)
    }

    /// The points, µm.
    pub fn points_um(&self) -> &[f64] {
        &self.points_um[..self.len]
    }

    /// Points per second.
    pub fn rate_hz(&self) -> f64 {
        self.rate_hz
    }

    /// Period, s.
    pub fn period_s(&self) -> f64 {
        self.len as f64 / self.rate_hz
    }

    fn point(&self, k: isize) -> f64 {
        self.points_um[k.rem_euclid(self.len as isize) as usize]
    }

    /// The interpolant's slope at point `k`, µm per point (PCHIP on the periodic sequence:
    /// 0 at an extremum or a flat neighbour, else the harmonic mean of the two secants).
    fn slope(&self, k: isize) -> f64 {
        let d0 = self.point(k) - self.point(k - 1);
        let d1 = self.point(k + 1) - self.point(k);
        if d0 * d1 <= 0.0 {
            0.0
        } else {
            2.0 * d0 * d1 / (d0 + d1)
        }
    }

    /// The Hermite cubic of segment `k` (from point `k` to `k + 1`) at `s` in [0, 1]:
    /// position (µm) and its derivative (µm per point).
    fn segment(&self, k: isize, s: f64) -> (f64, f64) {
        let (p0, p1) = (self.point(k), self.point(k + 1));
        let (m0, m1) = (self.slope(k), self.slope(k + 1));
        let (s2, s3) = (s * s, s * s * s);
        let p = (2.0 * s3 - 3.0 * s2 + 1.0) * p0
            + (s3 - 2.0 * s2 + s) * m0
            + (-2.0 * s3 + 3.0 * s2) * p1
            + (s3 - s2) * m1;
        let (a, b, c) = Self::derivative_coefficients(p1 - p0, m0, m1);
        (p, (a * s + b) * s + c)
    }

    /// The derivative of a segment as `a·s² + b·s + c` (µm per point), for a rise `d` and
    /// end slopes `m0`, `m1`.
    fn derivative_coefficients(d: f64, m0: f64, m1: f64) -> (f64, f64, f64) {
        (
            -6.0 * d + 3.0 * m0 + 3.0 * m1,
            6.0 * d - 4.0 * m0 - 2.0 * m1,
            m0,
        )
    }

    /// Position (µm, offset not added) and velocity (µm/s) at `x` points from the start.
    fn sample(&self, x: f64) -> (f64, f64) {
        let n = self.len as f64;
        let x = x.rem_euclid(n);
        let k = (x.floor() as isize).min(self.len as isize - 1);
        let (p, dp) = self.segment(k, x - k as f64);
        (p, dp * self.rate_hz)
    }

    /// The steepest point of the interpolant: (segment, peak |slope| µm per point).
    fn steepest(&self) -> (usize, f64) {
        let mut best = (0, 0.0f64);
        for k in 0..self.len {
            let ki = k as isize;
            let (m0, m1) = (self.slope(ki), self.slope(ki + 1));
            let (a, b, c) =
                Self::derivative_coefficients(self.point(ki + 1) - self.point(ki), m0, m1);
            let mut peak = m0.abs().max(m1.abs());
            if a != 0.0 {
                let s = -b / (2.0 * a);
                if s > 0.0 && s < 1.0 {
                    peak = peak.max(((a * s + b) * s + c).abs());
                }
            }
            if peak > best.1 {
                best = (k, peak);
            }
        }
        best
    }

    fn range(&self) -> (f64, f64) {
        self.points_um()
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &p| {
                (lo.min(p), hi.max(p))
            })
    }
}

/// What an axis's waveform is.
// The table is inline (fixed capacity) so that a wave is plain data that reaches the control
// thread by value: boxing it would allocate.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// `A·sin(2πfτ + φ)`.
    Sine {
        /// Amplitude, µm (≥ 0).
        amplitude_um: f64,
        /// Frequency, Hz.
        freq_hz: f64,
    },
    /// A symmetric triangle between `−A` and `A`.
    Triangle {
        /// Amplitude, µm (≥ 0).
        amplitude_um: f64,
        /// Frequency, Hz.
        freq_hz: f64,
    },
    /// A square between `−A` and `A` with minimum-jerk edges.
    Square {
        /// Amplitude, µm (≥ 0).
        amplitude_um: f64,
        /// Frequency, Hz.
        freq_hz: f64,
        /// Duration of each edge, s (`None`: [`DEFAULT_RISE_FRACTION`] of the period).
        rise_s: Option<f64>,
    },
    /// A table of points at a point rate.
    Table(Table),
}

impl Shape {
    /// The name on the wire.
    pub const fn name(&self) -> &'static str {
        match self {
            Shape::Sine { .. } => "sine",
            Shape::Triangle { .. } => "triangle",
            Shape::Square { .. } => "square",
            Shape::Table(_) => "table",
        }
    }
}

/// One axis's waveform: a shape, an offset added to it and a phase.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisWave {
    /// The shape.
    pub shape: Shape,
    /// Added to the shape, µm (the centre of a sine, triangle or square).
    pub offset_um: f64,
    /// Phase, rad (a table: shifted by `φ/2π` of its period).
    pub phase_rad: f64,
}

/// The minimum-jerk transition from 0 to 1 and its derivative, `s` in [0, 1].
fn min_jerk(s: f64) -> (f64, f64) {
    let s2 = s * s;
    (
        s2 * s * (10.0 - 15.0 * s + 6.0 * s2),
        30.0 * s2 * (1.0 - 2.0 * s + s2),
    )
}

/// Peak of the minimum-jerk transition's derivative (at s = ½).
const MIN_JERK_PEAK_SLOPE: f64 = 1.875;

impl AxisWave {
    /// Period, s.
    pub fn period_s(&self) -> f64 {
        match &self.shape {
            Shape::Sine { freq_hz, .. }
            | Shape::Triangle { freq_hz, .. }
            | Shape::Square { freq_hz, .. } => 1.0 / freq_hz,
            Shape::Table(t) => t.period_s(),
        }
    }

    /// The square's rise time, s (the default when not given); 0 for other shapes.
    pub fn rise_s(&self) -> f64 {
        match self.shape {
            Shape::Square {
                freq_hz, rise_s, ..
            } => rise_s.unwrap_or(DEFAULT_RISE_FRACTION / freq_hz),
            _ => 0.0,
        }
    }

    /// Whether the stage passes this waveform through the axis's input shaper (see the
    /// [module docs](self)): every shape but the sine.
    pub fn shaped(&self) -> bool {
        !matches!(self.shape, Shape::Sine { .. })
    }

    /// Position (µm) and velocity (µm/s) at wave time `tau_s`.
    #[inline]
    pub fn sample(&self, tau_s: f64) -> (f64, f64) {
        let cycles = self.phase_rad / (2.0 * PI);
        let (p, v) = match self.shape {
            Shape::Sine {
                amplitude_um,
                freq_hz,
            } => {
                let w = 2.0 * PI * freq_hz;
                let (s, c) = (w * tau_s + self.phase_rad).sin_cos();
                (amplitude_um * s, amplitude_um * w * c)
            }
            Shape::Triangle {
                amplitude_um,
                freq_hz,
            } => {
                let u = (freq_hz * tau_s + cycles).rem_euclid(1.0);
                let (tri, slope) = if u < 0.25 {
                    (4.0 * u, 4.0)
                } else if u < 0.75 {
                    (2.0 - 4.0 * u, -4.0)
                } else {
                    (4.0 * u - 4.0, 4.0)
                };
                (amplitude_um * tri, amplitude_um * slope * freq_hz)
            }
            Shape::Square {
                amplitude_um,
                freq_hz,
                ..
            } => {
                let u = (freq_hz * tau_s + cycles).rem_euclid(1.0);
                let w = self.rise_s() * freq_hz;
                let h = 0.5 * w;
                // (level, ±1 for a rising/falling edge, where in the edge)
                let (level, dir, s) = if u < h {
                    (-1.0, 1.0, (u + h) / w)
                } else if u < 0.5 - h {
                    (1.0, 0.0, 0.0)
                } else if u < 0.5 + h {
                    (1.0, -1.0, (u - 0.5 + h) / w)
                } else if u < 1.0 - h {
                    (-1.0, 0.0, 0.0)
                } else {
                    (-1.0, 1.0, (u - 1.0 + h) / w)
                };
                if dir == 0.0 {
                    (amplitude_um * level, 0.0)
                } else {
                    let (q, dq) = min_jerk(s);
                    (
                        amplitude_um * (level + dir * 2.0 * q),
                        amplitude_um * dir * 2.0 * dq * freq_hz / w,
                    )
                }
            }
            Shape::Table(ref t) => t.sample(t.rate_hz * tau_s + cycles * t.len as f64),
        };
        (self.offset_um + p, v)
    }

    /// The range of positions, µm (exact: the table's interpolant does not overshoot).
    pub fn bounds_um(&self) -> (f64, f64) {
        match &self.shape {
            Shape::Sine { amplitude_um, .. }
            | Shape::Triangle { amplitude_um, .. }
            | Shape::Square { amplitude_um, .. } => {
                (self.offset_um - amplitude_um, self.offset_um + amplitude_um)
            }
            Shape::Table(t) => {
                let (lo, hi) = t.range();
                (self.offset_um + lo, self.offset_um + hi)
            }
        }
    }

    /// Peak speed, µm/s, and (for a table) the segment where it is.
    pub fn peak_speed(&self) -> (f64, usize) {
        match self.shape {
            Shape::Sine {
                amplitude_um,
                freq_hz,
            } => (2.0 * PI * freq_hz * amplitude_um, 0),
            Shape::Triangle {
                amplitude_um,
                freq_hz,
            } => (4.0 * freq_hz * amplitude_um, 0),
            Shape::Square { amplitude_um, .. } => {
                (MIN_JERK_PEAK_SLOPE * 2.0 * amplitude_um / self.rise_s(), 0)
            }
            Shape::Table(ref t) => {
                let (k, slope) = t.steepest();
                (slope * t.rate_hz, k)
            }
        }
    }

    /// Checks `axis`'s numbers (not the limits).
    fn check_numbers(&self, axis: usize) -> Result<(), WaveError> {
        let bad = |field| Err(WaveError::Bad { axis, field });
        if !self.offset_um.is_finite() {
            return bad("offset_um");
        }
        if !self.phase_rad.is_finite() {
            return bad("phase");
        }
        match self.shape {
            Shape::Sine {
                amplitude_um,
                freq_hz,
            }
            | Shape::Triangle {
                amplitude_um,
                freq_hz,
            }
            | Shape::Square {
                amplitude_um,
                freq_hz,
                ..
            } => {
                if !(amplitude_um.is_finite() && amplitude_um >= 0.0) {
                    return bad("amplitude_um");
                }
                if !(freq_hz.is_finite() && freq_hz > 0.0) {
                    return bad("frequency_hz");
                }
                if let Shape::Square {
                    rise_s: Some(r), ..
                } = self.shape
                {
                    if !(r.is_finite() && r > 0.0) {
                        return bad("rise_s");
                    }
                    let half = 0.5 / freq_hz;
                    if r > half {
                        return Err(WaveError::RiseTooLong {
                            axis,
                            rise_s: r,
                            freq_hz,
                        });
                    }
                }
            }
            Shape::Table(ref t) => {
                if !(MIN_TABLE_POINTS..=MAX_TABLE_POINTS).contains(&t.len) {
                    return Err(WaveError::TableLength { axis, len: t.len });
                }
                if !(t.rate_hz.is_finite() && t.rate_hz > 0.0) {
                    return bad("rate_hz");
                }
                if let Some(index) = t.points_um().iter().position(|p| !p.is_finite()) {
                    return Err(WaveError::TablePoint { axis, index });
                }
            }
        }
        Ok(())
    }
}

/// A wave of both axes: what each runs (`None`: the axis holds where it is), and for how
/// long.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wave {
    /// The waveform per axis.
    pub axes: Axes<Option<AxisWave>>,
    /// Periods of the wave (the longest of its axes' periods) to run; `None`: continuous,
    /// until `stop`.
    pub cycles: Option<f64>,
}

/// What a too-fast wave is, for its refusal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FastShape {
    /// A sine or a triangle (`name`) of this amplitude and frequency.
    Periodic {
        /// `sine` or `triangle`.
        name: &'static str,
        /// Amplitude, µm.
        amplitude_um: f64,
        /// Frequency, Hz.
        freq_hz: f64,
    },
    /// A square of this amplitude and rise time.
    Square {
        /// Amplitude, µm.
        amplitude_um: f64,
        /// Rise time, s.
        rise_s: f64,
    },
    /// A table whose steepest segment runs from point `from` to the next (0 after the last).
    Table {
        /// The segment's first point (0-based).
        from: usize,
        /// Its points.
        len: usize,
        /// Points per second.
        rate_hz: f64,
    },
}

/// Why a wave was refused. Plain data (formatted off the control thread); the message names
/// the numbers and what would pass.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum WaveError {
    /// Neither axis has a waveform.
    NoAxis,
    /// A number that is not finite or not in range.
    Bad {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// The parameter.
        field: &'static str,
    },
    /// `cycles` not finite, not > 0 or above [`MAX_WAVE_CYCLES`].
    Cycles(f64),
    /// A square's edge longer than half its period.
    RiseTooLong {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// The rise time, s.
        rise_s: f64,
        /// The square's frequency, Hz.
        freq_hz: f64,
    },
    /// A table with too few or too many points.
    TableLength {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// Its points.
        len: usize,
    },
    /// A table point that is not finite.
    TablePoint {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// The point (0-based).
        index: usize,
    },
    /// The wave leaves the workspace or the soft limits.
    OutOfRange {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// The wave's range, µm.
        lo_um: f64,
        /// The wave's range, µm.
        hi_um: f64,
        /// The limits, µm.
        min_um: f64,
        /// The limits, µm.
        max_um: f64,
        /// The limits are the soft limits (else the workspace).
        soft: bool,
    },
    /// The wave is faster than the stage may go.
    TooFast {
        /// 0 = X, 1 = Y.
        axis: usize,
        /// Its peak speed, µm/s.
        peak_um_per_s: f64,
        /// The encoder's maximum speed, µm/s (waves may peak at half of it).
        encoder_um_per_s: f64,
        /// What it is.
        what: FastShape,
    },
}

impl WaveError {
    /// Whether the refusal is of a limit (out of range) rather than a malformed wave.
    pub fn is_limit(&self) -> bool {
        matches!(
            self,
            WaveError::OutOfRange { .. } | WaveError::TooFast { .. }
        )
    }
}

/// `x` rounded down (`up = false`) or up to 3 significant digits.
fn round_sig(x: f64, up: bool) -> f64 {
    if !(x.is_finite() && x > 0.0) {
        return x;
    }
    let scale = 10f64.powi(2 - x.log10().floor() as i32);
    let y = x * scale;
    (if up { y.ceil() } else { y.floor() }) / scale
}

impl std::fmt::Display for WaveError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            WaveError::NoAxis => f.write_str("the wave names no axis; give x, y or both"),
            WaveError::Bad { axis, field } => write!(
                f,
                "{}: wave parameter `{field}` must be finite and in range (amplitude >= 0, \
                 frequency and rate > 0)",
                AXIS_NAMES[axis]
            ),
            WaveError::Cycles(c) => write!(
                f,
                "cycles = {c} must be finite, > 0 and at most {MAX_WAVE_CYCLES} (or the wave \
                 continuous)"
            ),
            WaveError::RiseTooLong {
                axis,
                rise_s,
                freq_hz,
            } => write!(
                f,
                "{}: a square's rise time of {rise_s} s does not fit in half its period ({} s \
                 at {freq_hz} Hz); use at most {} s",
                AXIS_NAMES[axis],
                0.5 / freq_hz,
                0.5 / freq_hz
            ),
            WaveError::TableLength { axis, len } => write!(
                f,
                "{}: a table has {MIN_TABLE_POINTS} to {MAX_TABLE_POINTS} points; this one has \
                 {len}",
                AXIS_NAMES[axis]
            ),
            WaveError::TablePoint { axis, index } => write!(
                f,
                "{}: table point {index} (0-based) is not a finite number",
                AXIS_NAMES[axis]
            ),
            WaveError::OutOfRange {
                axis,
                lo_um,
                hi_um,
                min_um,
                max_um,
                soft,
            } => {
                let n = AXIS_NAMES[axis];
                write!(
                    f,
                    "{n}: the wave spans [{lo_um:.3}, {hi_um:.3}] µm, outside the {} \
                     [{min_um}, {max_um}] µm",
                    if soft { "soft limits" } else { "workspace" }
                )?;
                if soft {
                    write!(f, " ({n}.soft.min_um, {n}.soft.max_um)")?;
                }
                Ok(())
            }
            WaveError::TooFast {
                axis,
                peak_um_per_s: peak,
                encoder_um_per_s: enc,
                what,
            } => {
                let limit = VELOCITY_MARGIN * enc;
                let ratio = limit / peak;
                let n = AXIS_NAMES[axis];
                let rule = format!(
                    "waves are limited to {limit:.0} µm/s (half the encoder's maximum speed, \
                     {enc:.0} µm/s)"
                );
                match what {
                    FastShape::Periodic {
                        name,
                        amplitude_um,
                        freq_hz,
                    } => write!(
                        f,
                        "{n}: a {name} of amplitude {amplitude_um} µm at {freq_hz} Hz peaks at \
                         {peak:.0} µm/s; {rule}: at most {} Hz at this amplitude, or at most \
                         {} µm at this frequency",
                        round_sig(freq_hz * ratio, false),
                        round_sig(amplitude_um * ratio, false)
                    ),
                    FastShape::Square {
                        amplitude_um,
                        rise_s,
                    } => write!(
                        f,
                        "{n}: a square of amplitude {amplitude_um} µm with edges of {rise_s} s \
                         peaks at {peak:.0} µm/s in its edges; {rule}: edges of at least {} s \
                         at this amplitude (rise_s)",
                        round_sig(rise_s / ratio, true)
                    ),
                    FastShape::Table { from, len, rate_hz } => write!(
                        f,
                        "{n}: the table's steepest segment (point {from} to {}{}) at \
                         {rate_hz} points/s makes the interpolated path peak at {peak:.0} \
                         µm/s; {rule}: at most {} points/s",
                        (from + 1) % len,
                        if from + 1 == len {
                            ", the wrap back to the first"
                        } else {
                            ""
                        },
                        round_sig(rate_hz * ratio, false)
                    ),
                }
            }
        }
    }
}

impl Wave {
    /// The wave's period (the longest of its axes'), s; 0 with no axis.
    pub fn period_s(&self) -> f64 {
        self.axes
            .iter()
            .flatten()
            .fold(0.0f64, |m, a| m.max(a.period_s()))
    }

    /// Checks the numbers, that every axis stays inside `workspace` and `soft` (the soft
    /// limits), and that no axis peaks above half of `encoder_max_speed_um_per_s`.
    /// Allocation-free (the control thread checks a wave before it starts it).
    pub fn validate(
        &self,
        workspace: &Workspace,
        soft: &Workspace,
        encoder_max_speed_um_per_s: f64,
    ) -> Result<(), WaveError> {
        if self.axes.iter().all(|a| a.is_none()) {
            return Err(WaveError::NoAxis);
        }
        if let Some(c) = self.cycles {
            if !(c.is_finite() && c > 0.0 && c <= MAX_WAVE_CYCLES) {
                return Err(WaveError::Cycles(c));
            }
        }
        for (axis, w) in self.axes.iter().enumerate() {
            let Some(w) = w else { continue };
            w.check_numbers(axis)?;
            let (lo, hi) = w.bounds_um();
            for (limits, is_soft) in [(workspace, false), (soft, true)] {
                if !(limits.contains(axis, lo) && limits.contains(axis, hi)) {
                    return Err(WaveError::OutOfRange {
                        axis,
                        lo_um: lo,
                        hi_um: hi,
                        min_um: limits.min_um[axis],
                        max_um: limits.max_um[axis],
                        soft: is_soft,
                    });
                }
            }
            let (peak, segment) = w.peak_speed();
            if peak.is_nan() || peak > VELOCITY_MARGIN * encoder_max_speed_um_per_s {
                let what = match w.shape {
                    Shape::Sine {
                        amplitude_um,
                        freq_hz,
                    }
                    | Shape::Triangle {
                        amplitude_um,
                        freq_hz,
                    } => FastShape::Periodic {
                        name: w.shape.name(),
                        amplitude_um,
                        freq_hz,
                    },
                    Shape::Square { amplitude_um, .. } => FastShape::Square {
                        amplitude_um,
                        rise_s: w.rise_s(),
                    },
                    Shape::Table(ref t) => FastShape::Table {
                        from: segment,
                        len: t.len,
                        rate_hz: t.rate_hz,
                    },
                };
                return Err(WaveError::TooFast {
                    axis,
                    peak_um_per_s: peak,
                    encoder_um_per_s: encoder_max_speed_um_per_s,
                    what,
                });
            }
        }
        Ok(())
    }
}

/// The timing of a (validated) wave: the ramp of its time in, its cycles, the ramp out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WaveRun {
    wave: Wave,
    period_s: f64,
    ramp_s: f64,
    /// The measured window, s (infinite: continuous).
    measured_s: f64,
}

impl WaveRun {
    /// Prepares `wave` with a raised-cosine ramp of `ramp_cycles` of its periods.
    pub fn new(wave: &Wave, ramp_cycles: f64) -> WaveRun {
        let period_s = wave.period_s();
        WaveRun {
            wave: *wave,
            period_s,
            ramp_s: ramp_cycles.max(0.0) * period_s,
            measured_s: wave.cycles.map_or(f64::INFINITY, |c| c * period_s),
        }
    }

    /// The wave.
    pub fn wave(&self) -> &Wave {
        &self.wave
    }

    /// The wave's period, s.
    pub fn period_s(&self) -> f64 {
        self.period_s
    }

    /// The ramp in (and out), s.
    pub fn ramp_s(&self) -> f64 {
        self.ramp_s
    }

    /// Total run time (ramps included), s; infinite when continuous.
    pub fn duration_s(&self) -> f64 {
        2.0 * self.ramp_s + self.measured_s
    }

    /// Whether `t_s` (since the wave started) lies in the measured window.
    pub fn measuring(&self, t_s: f64) -> bool {
        t_s >= self.ramp_s && t_s - self.ramp_s < self.measured_s
    }

    /// Periods of the measured window run by `t_s`.
    pub fn cycles_at(&self, t_s: f64) -> f64 {
        match self.wave.cycles {
            // Exactly the count once the window is over (not its period's rounding).
            Some(c) if t_s - self.ramp_s >= self.measured_s => c,
            _ => (t_s - self.ramp_s).max(0.0) / self.period_s,
        }
    }

    /// Whether the run is over (never when continuous).
    pub fn done(&self, t_s: f64) -> bool {
        t_s >= self.duration_s()
    }

    /// The wave's time τ(t) and its rate dτ/dt at `t_s` after the start.
    pub fn warp(&self, t_s: f64) -> (f64, f64) {
        let (tr, tm) = (self.ramp_s, self.measured_s);
        let t = t_s.max(0.0);
        if t < tr {
            let x = PI * t / tr;
            (0.5 * (t - tr / PI * x.sin()), 0.5 * (1.0 - x.cos()))
        } else if t - tr < tm {
            (t - 0.5 * tr, 1.0)
        } else if t - tr - tm < tr {
            let s = t - tr - tm;
            let x = PI * s / tr;
            (
                0.5 * tr + tm + 0.5 * (s + tr / PI * x.sin()),
                0.5 * (1.0 + x.cos()),
            )
        } else {
            (tr + tm, 0.0)
        }
    }

    /// Where `axis` starts (τ = 0), µm; `None` for an axis without a waveform.
    pub fn start_um(&self, axis: usize) -> Option<f64> {
        self.wave.axes[axis].map(|w| w.sample(0.0).0)
    }

    /// Position (µm) and velocity (µm/s) of `axis` at `t_s` after the start (unshaped);
    /// `None` for an axis without a waveform.
    #[inline]
    pub fn sample(&self, axis: usize, t_s: f64) -> Option<(f64, f64)> {
        let w = self.wave.axes[axis].as_ref()?;
        let (tau, rate) = self.warp(t_s);
        let (p, v) = w.sample(tau);
        Some((p, v * rate))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ENC: f64 = 6100.0;

    fn axis(shape: Shape, offset_um: f64, phase_rad: f64) -> AxisWave {
        AxisWave {
            shape,
            offset_um,
            phase_rad,
        }
    }

    fn sine(a: f64, f: f64) -> Shape {
        Shape::Sine {
            amplitude_um: a,
            freq_hz: f,
        }
    }

    fn table(points: &[f64], rate: f64) -> Shape {
        Shape::Table(Table::new(0, points, rate).unwrap())
    }

    fn shapes() -> [AxisWave; 5] {
        [
            axis(sine(4.0, 3.0), 9.0, 0.4),
            axis(
                Shape::Triangle {
                    amplitude_um: 3.0,
                    freq_hz: 2.0,
                },
                8.0,
                -1.0,
            ),
            axis(
                Shape::Square {
                    amplitude_um: 2.0,
                    freq_hz: 5.0,
                    rise_s: Some(0.02),
                },
                9.0,
                0.0,
            ),
            axis(
                Shape::Square {
                    amplitude_um: 2.0,
                    freq_hz: 5.0,
                    rise_s: None,
                },
                9.0,
                2.0,
            ),
            axis(table(&[1.0, 4.0, 4.5, 2.0, -1.0, 0.0], 40.0), 8.0, 1.0),
        ]
    }

    #[test]
    fn the_velocity_is_the_derivative_of_the_position_and_each_shape_is_periodic() {
        for w in shapes() {
            let period = w.period_s();
            let h = 1e-7;
            let (lo, hi) = w.bounds_um();
            let (peak, _) = w.peak_speed();
            let mut seen_peak = 0.0f64;
            for k in 0..4000 {
                let t = -0.3 * period + k as f64 * period * 1.7 / 4000.0;
                let (p, v) = w.sample(t);
                let numeric = (w.sample(t + h).0 - w.sample(t - h).0) / (2.0 * h);
                assert!(
                    (v - numeric).abs() <= 1e-5 * peak.max(1.0),
                    "{} at {t}: {v} vs {numeric}",
                    w.shape.name()
                );
                // Periodic: one period later it is the same.
                let (p1, v1) = w.sample(t + period);
                assert!((p - p1).abs() < 1e-9 && (v - v1).abs() < 1e-6 * peak);
                assert!(p >= lo - 1e-9 && p <= hi + 1e-9, "{} {p}", w.shape.name());
                assert!(
                    v.abs() <= peak * (1.0 + 1e-9),
                    "{} {v} > {peak}",
                    w.shape.name()
                );
                seen_peak = seen_peak.max(v.abs());
            }
            // The peak speed is reached, not only bounded.
            assert!(
                seen_peak > 0.98 * peak,
                "{} {seen_peak} {peak}",
                w.shape.name()
            );
            // Continuous across the period boundary.
            let (a, b) = (w.sample(period - 1e-9), w.sample(period + 1e-9));
            assert!((a.0 - b.0).abs() < 1e-6 && (a.1 - b.1).abs() < 1e-4 * peak.max(1.0));
        }
    }

    #[test]
    fn shapes_have_their_formulas_and_phase() {
        let s = axis(sine(4.0, 3.0), 9.0, 0.4);
        let t = 0.1234;
        let w = 2.0 * PI * 3.0;
        assert!((s.sample(t).0 - (9.0 + 4.0 * (w * t + 0.4).sin())).abs() < 1e-12);
        // Every shape starts at its offset, rising, at phase 0; at 90° at its top.
        for shape in [
            sine(2.0, 1.0),
            Shape::Triangle {
                amplitude_um: 2.0,
                freq_hz: 1.0,
            },
            Shape::Square {
                amplitude_um: 2.0,
                freq_hz: 1.0,
                rise_s: None,
            },
        ] {
            let a = axis(shape, 5.0, 0.0);
            let (p, v) = a.sample(0.0);
            assert!((p - 5.0).abs() < 1e-12 && v > 0.0, "{shape:?}");
            let top = axis(shape, 5.0, PI / 2.0).sample(0.0).0;
            assert!((top - 7.0).abs() < 1e-9, "{shape:?} {top}");
        }
        // The triangle: a quarter period up at 4Af.
        let tri = axis(
            Shape::Triangle {
                amplitude_um: 2.0,
                freq_hz: 1.0,
            },
            0.0,
            0.0,
        );
        assert!((tri.sample(0.125).0 - 1.0).abs() < 1e-12);
        assert!((tri.sample(0.5).0).abs() < 1e-12);
        assert!((tri.sample(0.625).0 + 1.0).abs() < 1e-12);
        // The square: flat at ±A between edges of rise_s, mid-edge at 0 and ½.
        let sq = axis(
            Shape::Square {
                amplitude_um: 2.0,
                freq_hz: 1.0,
                rise_s: Some(0.1),
            },
            0.0,
            0.0,
        );
        assert_eq!(sq.sample(0.05), (2.0, 0.0));
        assert_eq!(sq.sample(0.3), (2.0, 0.0));
        assert_eq!(sq.sample(0.7), (-2.0, 0.0));
        assert!(sq.sample(0.0).0.abs() < 1e-12);
        assert!(sq.sample(0.5).0.abs() < 1e-12 && sq.sample(0.5).1 < 0.0);
        assert!((sq.sample(0.0).1 - 3.75 * 2.0 / 0.1).abs() < 1e-9);
        // The default rise time: a tenth of the period.
        let d = axis(
            Shape::Square {
                amplitude_um: 2.0,
                freq_hz: 4.0,
                rise_s: None,
            },
            0.0,
            0.0,
        );
        assert!((d.rise_s() - 0.025).abs() < 1e-15);
    }

    #[test]
    fn a_table_passes_through_its_points_wraps_and_never_overshoots() {
        let pts = [1.0, 4.0, 4.5, 2.0, -1.0, 0.0];
        let t = axis(table(&pts, 40.0), 8.0, 0.0);
        assert!((t.period_s() - 6.0 / 40.0).abs() < 1e-15);
        for (k, p) in pts.iter().enumerate() {
            let (pos, _) = t.sample(k as f64 / 40.0);
            assert!((pos - (8.0 + p)).abs() < 1e-12, "point {k}: {pos}");
            // And again one period later.
            let (pos, _) = t.sample((k + 6) as f64 / 40.0);
            assert!((pos - (8.0 + p)).abs() < 1e-9, "point {k}: {pos}");
        }
        // Between two points it stays between them (monotone, no overshoot), also on the wrap
        // from the last point (0) to the first (1).
        for k in 0..6 {
            let (a, b) = (pts[k], pts[(k + 1) % 6]);
            for j in 1..100 {
                let pos = t.sample((k as f64 + j as f64 / 100.0) / 40.0).0 - 8.0;
                assert!(
                    pos >= a.min(b) - 1e-12 && pos <= a.max(b) + 1e-12,
                    "segment {k}: {pos}"
                );
            }
        }
        // At a local extremum (4.5) the slope is 0.
        assert!(t.sample(2.0 / 40.0).1.abs() < 1e-12);
        assert_eq!(t.bounds_um(), (7.0, 12.5));
        // Phase: a quarter turn shifts a 4-point table by one point.
        let q = axis(table(&[0.0, 1.0, 3.0, 2.0], 10.0), 0.0, PI / 2.0);
        assert!((q.sample(0.0).0 - 1.0).abs() < 1e-12);
    }

    #[test]
    fn limits_and_speeds_are_refused_with_their_numbers() {
        let ws = Workspace::default();
        let soft = Workspace {
            min_um: [3.0, 3.0],
            max_um: [15.0, 15.0],
        };
        let one = |a: AxisWave| Wave {
            axes: [Some(a), None],
            cycles: Some(1.0),
        };
        assert_eq!(
            one(axis(sine(5.0, 10.0), 9.0, 0.0)).validate(&ws, &soft, ENC),
            Ok(())
        );
        // Soft limits: a sine of 5 µm around 9 fits, one of 7 does not.
        let e = one(axis(sine(7.0, 10.0), 9.0, 0.0))
            .validate(&ws, &soft, ENC)
            .unwrap_err();
        assert_eq!(
            e.to_string(),
            "x: the wave spans [2.000, 16.000] µm, outside the soft limits [3, 15] µm \
             (x.soft.min_um, x.soft.max_um)"
        );
        let e = one(axis(sine(9.0, 10.0), 9.0, 0.0))
            .validate(&ws, &ws, ENC)
            .unwrap_err();
        assert!(
            matches!(e, WaveError::OutOfRange { soft: false, .. }),
            "{e}"
        );
        // Speed: 5 µm at 100 Hz peaks at 3142 µm/s > 3050.
        let e = one(axis(sine(5.0, 100.0), 9.0, 0.0))
            .validate(&ws, &soft, ENC)
            .unwrap_err();
        assert_eq!(
            e.to_string(),
            "x: a sine of amplitude 5 µm at 100 Hz peaks at 3142 µm/s; waves are limited to \
             3050 µm/s (half the encoder's maximum speed, 6100 µm/s): at most 97 Hz at this \
             amplitude, or at most 4.85 µm at this frequency"
        );
        // What it names passes.
        one(axis(sine(5.0, 97.0), 9.0, 0.0))
            .validate(&ws, &soft, ENC)
            .unwrap();
        one(axis(sine(4.85, 100.0), 9.0, 0.0))
            .validate(&ws, &soft, ENC)
            .unwrap();
        // A square's edges count: 5 µm in 5 ms peaks at 3750 µm/s.
        let sq = |rise| {
            one(axis(
                Shape::Square {
                    amplitude_um: 5.0,
                    freq_hz: 10.0,
                    rise_s: Some(rise),
                },
                9.0,
                0.0,
            ))
        };
        let e = sq(0.005).validate(&ws, &soft, ENC).unwrap_err();
        assert!(e.to_string().contains("edges of at least 0.00615 s"), "{e}");
        sq(0.00615).validate(&ws, &soft, ENC).unwrap();
        let e = sq(0.06).validate(&ws, &soft, ENC).unwrap_err();
        assert_eq!(
            e.to_string(),
            "x: a square's rise time of 0.06 s does not fit in half its period (0.05 s at 10 \
             Hz); use at most 0.05 s"
        );
        // A table's steepest segment is the wrap from the last point back to the first.
        let tab = |rate| {
            one(axis(
                table(&[5.0, 6.0, 7.0, 8.0, 9.0, 13.0], rate),
                0.0,
                0.0,
            ))
        };
        let e = tab(1000.0).validate(&ws, &soft, ENC).unwrap_err();
        let m = e.to_string();
        assert!(
            m.starts_with(
                "x: the table's steepest segment (point 5 to 0, the wrap back to the first) \
                 at 1000 points/s"
            ),
            "{m}"
        );
        let WaveError::TooFast { peak_um_per_s, .. } = e else {
            panic!("{e:?}")
        };
        // Its peak is at least the 8 µm drop of the wrap at 1000 points/s.
        assert!(peak_um_per_s >= 8000.0, "{peak_um_per_s}");
        let passes = round_sig(1000.0 * 3050.0 / peak_um_per_s, false);
        assert!(m.ends_with(&format!("at most {passes} points/s")), "{m}");
        tab(passes).validate(&ws, &soft, ENC).unwrap();
        // Malformed numbers.
        let nan = one(axis(sine(f64::NAN, 1.0), 9.0, 0.0));
        assert_eq!(
            nan.validate(&ws, &soft, ENC),
            Err(WaveError::Bad {
                axis: 0,
                field: "amplitude_um"
            })
        );
        let mut pts = [9.0; 4];
        pts[2] = f64::INFINITY;
        assert_eq!(
            one(axis(table(&pts, 10.0), 0.0, 0.0)).validate(&ws, &soft, ENC),
            Err(WaveError::TablePoint { axis: 0, index: 2 })
        );
        assert_eq!(
            Table::new(1, &[0.0; MAX_TABLE_POINTS + 1], 10.0),
            Err(WaveError::TableLength {
                axis: 1,
                len: MAX_TABLE_POINTS + 1
            })
        );
        assert!(Table::new(0, &[1.0], 10.0).is_err());
        assert_eq!(
            Wave {
                axes: [None, None],
                cycles: None
            }
            .validate(&ws, &soft, ENC),
            Err(WaveError::NoAxis)
        );
        let mut w = one(axis(sine(1.0, 1.0), 9.0, 0.0));
        w.cycles = Some(0.0);
        assert_eq!(w.validate(&ws, &soft, ENC), Err(WaveError::Cycles(0.0)));
    }

    #[test]
    fn the_run_ramps_in_runs_its_cycles_on_one_clock_and_ramps_out() {
        // Lissajous: x at 2 Hz, y at 3 Hz; the wave's period is x's.
        let wave = Wave {
            axes: [
                Some(axis(sine(3.0, 2.0), 9.0, 0.0)),
                Some(axis(sine(2.0, 3.0), 8.0, PI / 2.0)),
            ],
            cycles: Some(2.0),
        };
        let run = WaveRun::new(&wave, 1.0);
        assert!((run.period_s() - 0.5).abs() < 1e-15);
        assert!((run.duration_s() - 2.0).abs() < 1e-12);
        assert_eq!(run.start_um(0), Some(9.0));
        assert_eq!(run.start_um(1), Some(10.0));
        // At rest at the start and the end; full rate in the window, where each axis is its
        // formula at t − ramp/2 (both on one clock).
        assert_eq!(run.sample(0, 0.0), Some((9.0, 0.0)));
        assert!(run.sample(1, 2.0).unwrap().1.abs() < 1e-12);
        for t in [0.6, 0.77, 1.3] {
            let tau = t - 0.25;
            let x = run.sample(0, t).unwrap().0;
            let y = run.sample(1, t).unwrap().0;
            assert!((x - (9.0 + 3.0 * (4.0 * PI * tau).sin())).abs() < 1e-9);
            assert!((y - (8.0 + 2.0 * (6.0 * PI * tau + PI / 2.0).sin())).abs() < 1e-9);
        }
        assert!(run.measuring(0.5) && !run.measuring(0.49) && !run.measuring(1.5));
        assert!((run.cycles_at(1.0) - 1.0).abs() < 1e-12 && run.cycles_at(9.0) == 2.0);
        // Exactly the count at the end, whatever the period's rounding (5 points at 100/s).
        let table = Wave {
            axes: [
                Some(axis(table(&[8.0, 9.0, 10.0, 9.5, 8.5], 100.0), 0.0, 0.0)),
                None,
            ],
            cycles: Some(3.0),
        };
        let t = WaveRun::new(&table, 1.0);
        assert_eq!(t.cycles_at(t.duration_s()), 3.0);
        assert!(run.done(2.0) && !run.done(1.99));
        // The velocity is the derivative through the ramps too.
        let h = 1e-7;
        for k in 0..200 {
            let t = k as f64 * 0.011;
            for a in 0..AXES {
                let v = run.sample(a, t).unwrap().1;
                let num =
                    (run.sample(a, t + h).unwrap().0 - run.sample(a, t - h).unwrap().0) / (2.0 * h);
                assert!((v - num).abs() < 1e-4, "{a} {t}: {v} {num}");
            }
        }
        // Continuous: never done, always measuring after the ramp.
        let cont = WaveRun::new(
            &Wave {
                cycles: None,
                ..wave
            },
            1.0,
        );
        assert!(!cont.done(1e9) && cont.measuring(1e6));
        assert!(cont.sample(0, 1e3).is_some() && cont.sample(0, 1e3).unwrap().1 != 0.0);
        // An axis without a waveform has none.
        let one = WaveRun::new(
            &Wave {
                axes: [None, wave.axes[1]],
                cycles: Some(1.0),
            },
            0.0,
        );
        assert_eq!(one.sample(0, 0.3), None);
        assert_eq!(one.warp(0.3), (0.3, 1.0));
    }
}
