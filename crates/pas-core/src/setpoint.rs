//! Setpoint generators: shaped point-to-point moves, circle and sine trajectories.
//!
//! Everything here is sampled from *tick time* (the sum of the `dt_s` the stage was given),
//! never from a clock.
//!
//! # Point-to-point moves
//! A [`Profile`] is a rest-to-rest, jerk-limited ("S-curve", seven-phase) profile limited in
//! velocity, acceleration and jerk ([`ProfileConfig`]). The flexure's mode is lightly damped
//! (some hundreds of Hz, ζ of a few %): any feedforward that steps with the reference rings
//! it, and with LFFC on the steep part of the hysteresis the PI has to cancel the feedforward's
//! excess while the reference moves. A slow, jerk-limited profile keeps the feedforward smooth;
//! a [`MovePlan`] (what `Move` runs) ends it 2 µm short of the target and finishes with a
//! critically damped approach, which gives the PI time to remove the lead the LFFC builds, so
//! moves in `pi-lffc` / `pi-nn` settle without overshoot beyond one encoder count.
//! When the distance is too short to reach the velocity (or acceleration) limit, the peak
//! velocity is lowered (found by bisection when the move is planned — once per move, no
//! allocation) so the profile stays time-optimal under the limits.
//!
//! The stage passes every move's plan through the axis's input shaper
//! ([`crate::shaper`]) and leads the feedforward by the driver lag. The limits are the
//! configured ones (the gentle default) or, with `derive_from_stage`, derived from the
//! encoder's maximum speed and the driver lag ([`ProfileConfig::limits`]); the
//! [`ProfileConfig`] docs say why the gentle profile is still the default.
//!
//! # Trajectories
//! [`Trajectory::Circle`] (the paper's TT experiment: r = 7.5 µm at 2 Hz) and
//! [`Trajectory::Sine`] (per axis amplitude and phase, common frequency) are functions of a
//! phase θ(t). A trajectory starts at rest: the stage first makes a shaped move to its start
//! point, then θ's rate ramps from 0 to 2πf with a raised-cosine over `ramp_cycles` periods
//! (so velocity is continuous and acceleration starts at 0), runs `cycles` full periods at
//! 2πf — the *measured* window whose errors `TrackDone` reports — and ramps down the same way.
//! Excluding the ramps from the statistics keeps the figures those of the steady trajectory.

use crate::types::{Axes, Workspace, AXES};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Fraction of the encoder's maximum speed a derived profile may reach
/// ([`ProfileConfig::limits`]): the stage's true velocity runs ahead of the reference while
/// the feedforward leads the driver and the mode's residual swings, and a reading past the
/// encoder's speed is a fault.
pub const VELOCITY_MARGIN: f64 = 0.5;

/// Time over which a derived profile's velocity ramps up (and down), in driver lags: the
/// feedforward's lead `lag·ṙ` then grows over a lag instead of jumping.
pub const ACCEL_TIME_LAGS: f64 = 1.0;
/// Floor of the derived acceleration time, s (a plant without a lag still gets a smooth
/// profile that the shaper can shape).
pub const MIN_ACCEL_TIME_S: f64 = 0.5e-3;

/// Limits of point-to-point moves (one set for both axes).
///
/// Two kinds of profile:
/// - the default, **gentle**: the configured limits (default 50 µm/s, 500 µm/s², 10⁴ µm/s³)
///   and a 2 µm critically damped final approach (T = 0.1 s): a 14 µm move settles in
///   ~0.9–1.1 s without overshoot beyond about one count in `pi`, `pi-lffc` and `pi-nn`;
/// - **derived** (`derive_from_stage = true`): velocity [`VELOCITY_MARGIN`] of the encoder's
///   maximum speed, reached in one driver lag ([`ProfileConfig::limits`]), and the
///   configured final approach (0 for none): a 14 µm reference takes ~6 ms (7.5 ms shaped).
///
/// Why the gentle one is the default: a fast move is only as good as the feedforward on its
/// path. On the default simulated stage the LFFC (a chord of the hysteresis loop) has ~7× the
/// plant's slope on the ridge of the upward branches (10 → 15 µm within 0.04 duty), so in
/// `pi-lffc` (and in `pi-nn` after 60 s of training) a fast reference drives the stage across
/// the ridge 7–20× faster than itself — past the encoder's 6.1 mm/s (a fault) at 1000 µm/s,
/// and overshooting by µm at 300 µm/s — while the default PI takes hundreds of ms to remove
/// the feedforward's error. See `examples/ptp_fast.rs` for the figures.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProfileConfig {
    /// Derive the velocity, acceleration and jerk limits from the stage (the encoder's speed
    /// and the axis's driver lag) instead of the three limits below.
    pub derive_from_stage: bool,
    /// Velocity limit, µm/s.
    pub max_velocity_um_per_s: f64,
    /// Acceleration limit, µm/s².
    pub max_accel_um_per_s2: f64,
    /// Jerk limit, µm/s³.
    pub max_jerk_um_per_s3: f64,
    /// Raised-cosine ramp of a trajectory's rate at its start and end, in periods.
    pub track_ramp_cycles: f64,
    /// Length of the final approach of a move, µm (0 = none); see [`MovePlan`].
    pub final_approach_um: f64,
    /// Time constant of the critically damped final approach, s.
    pub final_time_constant_s: f64,
}

impl Default for ProfileConfig {
    /// The gentle profile ([`MoveLimits::GENTLE`]); a trajectory's rate ramps over one period.
    fn default() -> Self {
        let g = MoveLimits::GENTLE;
        ProfileConfig {
            derive_from_stage: false,
            max_velocity_um_per_s: g.max_velocity_um_per_s,
            max_accel_um_per_s2: g.max_accel_um_per_s2,
            max_jerk_um_per_s3: g.max_jerk_um_per_s3,
            track_ramp_cycles: 1.0,
            final_approach_um: g.final_approach_um,
            final_time_constant_s: g.final_time_constant_s,
        }
    }
}

/// Why a [`ProfileConfig`] was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("profile limit `{0}` must be finite and > 0")]
pub struct ProfileError(pub &'static str);

impl ProfileConfig {
    /// The derived profile: limits from the stage, no final approach.
    pub fn derived() -> ProfileConfig {
        ProfileConfig {
            derive_from_stage: true,
            final_approach_um: 0.0,
            ..ProfileConfig::default()
        }
    }

    /// Checks the limits.
    pub fn validate(&self) -> Result<(), ProfileError> {
        let ok = |v: f64| v.is_finite() && v > 0.0;
        if !ok(self.max_velocity_um_per_s) {
            return Err(ProfileError("max_velocity_um_per_s"));
        }
        if !ok(self.max_accel_um_per_s2) {
            return Err(ProfileError("max_accel_um_per_s2"));
        }
        if !ok(self.max_jerk_um_per_s3) {
            return Err(ProfileError("max_jerk_um_per_s3"));
        }
        if !(self.track_ramp_cycles.is_finite() && self.track_ramp_cycles >= 0.0) {
            return Err(ProfileError("track_ramp_cycles"));
        }
        if !(self.final_approach_um.is_finite() && self.final_approach_um >= 0.0) {
            return Err(ProfileError("final_approach_um"));
        }
        if !ok(self.final_time_constant_s) {
            return Err(ProfileError("final_time_constant_s"));
        }
        Ok(())
    }

    /// The limits of a move on an axis whose encoder follows at most
    /// `encoder_max_speed_um_per_s` and whose driver lags by `driver_lag_s`: the configured
    /// ones, or with `derive_from_stage`
    /// - velocity `v`: [`VELOCITY_MARGIN`] × the encoder's maximum speed;
    /// - `v` reached from rest in `t = max(ACCEL_TIME_LAGS·lag, MIN_ACCEL_TIME_S)`, all of it
    ///   in the two jerk phases: acceleration `2v/t`, jerk `4v/t²`.
    pub fn limits(&self, encoder_max_speed_um_per_s: f64, driver_lag_s: f64) -> MoveLimits {
        let (v, a, j) = if self.derive_from_stage {
            let v = VELOCITY_MARGIN * encoder_max_speed_um_per_s;
            let t = (ACCEL_TIME_LAGS * driver_lag_s).max(MIN_ACCEL_TIME_S);
            (v, 2.0 * v / t, 4.0 * v / (t * t))
        } else {
            (
                self.max_velocity_um_per_s,
                self.max_accel_um_per_s2,
                self.max_jerk_um_per_s3,
            )
        };
        MoveLimits {
            max_velocity_um_per_s: v,
            max_accel_um_per_s2: a,
            max_jerk_um_per_s3: j,
            final_approach_um: self.final_approach_um,
            final_time_constant_s: self.final_time_constant_s,
        }
    }
}

/// The limits a move is planned with (what [`ProfileConfig::limits`] resolves).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MoveLimits {
    /// Velocity limit, µm/s.
    pub max_velocity_um_per_s: f64,
    /// Acceleration limit, µm/s².
    pub max_accel_um_per_s2: f64,
    /// Jerk limit, µm/s³.
    pub max_jerk_um_per_s3: f64,
    /// Length of the final approach, µm (0 = none); see [`MovePlan`].
    pub final_approach_um: f64,
    /// Time constant of the critically damped final approach, s.
    pub final_time_constant_s: f64,
}

impl MoveLimits {
    /// Gentle, slow moves: 50 µm/s, 500 µm/s², 10⁴ µm/s³, then a 2 µm critically damped
    /// approach with T = 0.1 s (a 14 µm move reaches its target in ~1.15 s): the default
    /// [`ProfileConfig`], and how the LFFC calibration moves (unshaped, in `pi`, approaching
    /// each boundary from one side).
    pub const GENTLE: MoveLimits = MoveLimits {
        max_velocity_um_per_s: 50.0,
        max_accel_um_per_s2: 500.0,
        max_jerk_um_per_s3: 10_000.0,
        final_approach_um: 2.0,
        final_time_constant_s: 0.1,
    };
}

/// Kinematic state at a phase boundary (distance along the move, from the start).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Knot {
    s: f64,
    v: f64,
    a: f64,
}

/// A planned rest-to-rest jerk-limited move of one axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Profile {
    start_um: f64,
    target_um: f64,
    sign: f64,
    /// Start time of each of the seven phases, then the end time.
    t: [f64; 8],
    jerk: [f64; 7],
    knots: [Knot; 8],
}

/// Distance covered while accelerating from rest to `v` (and the same braking), µm.
fn accel_distance(v: f64, a: f64, j: f64) -> f64 {
    let ta = if v * j <= a * a {
        2.0 * (v / j).sqrt()
    } else {
        v / a + a / j
    };
    v * ta / 2.0
}

impl Profile {
    /// A profile that stays at `position_um`.
    pub fn hold(position_um: f64) -> Profile {
        Profile {
            start_um: position_um,
            target_um: position_um,
            sign: 1.0,
            t: [0.0; 8],
            jerk: [0.0; 7],
            knots: [Knot::default(); 8],
        }
    }

    /// Plans the move from `start_um` to `target_um` (both finite; limits finite and > 0).
    pub fn plan(start_um: f64, target_um: f64, cfg: &MoveLimits) -> Profile {
        let dist = (target_um - start_um).abs();
        if !(dist.is_finite() && dist > 0.0) {
            return Profile::hold(target_um);
        }
        let (vmax, a, j) = (
            cfg.max_velocity_um_per_s,
            cfg.max_accel_um_per_s2,
            cfg.max_jerk_um_per_s3,
        );
        // Peak velocity: the limit if the move is long enough, else the largest v whose
        // acceleration and braking fit in the distance.
        let v = if 2.0 * accel_distance(vmax, a, j) <= dist {
            vmax
        } else {
            let (mut lo, mut hi) = (0.0, vmax);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if 2.0 * accel_distance(mid, a, j) <= dist {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            lo
        };
        let tj = (a / j).min((v / j).sqrt());
        let ap = j * tj;
        let tca = (v / ap - tj).max(0.0);
        let tv = ((dist - 2.0 * accel_distance(v, a, j)) / v).max(0.0);
        let dur = [tj, tca, tj, tv, tj, tca, tj];
        let jerk = [j, 0.0, -j, 0.0, -j, 0.0, j];
        let mut t = [0.0; 8];
        let mut knots = [Knot::default(); 8];
        for k in 0..7 {
            let (d, jk, q) = (dur[k], jerk[k], knots[k]);
            t[k + 1] = t[k] + d;
            knots[k + 1] = Knot {
                s: q.s + q.v * d + q.a * d * d / 2.0 + jk * d * d * d / 6.0,
                v: q.v + q.a * d + jk * d * d / 2.0,
                a: q.a + jk * d,
            };
        }
        Profile {
            start_um,
            target_um,
            sign: (target_um - start_um).signum(),
            t,
            jerk,
            knots,
        }
    }

    /// Duration of the move, s.
    pub fn duration_s(&self) -> f64 {
        self.t[7]
    }

    /// Target of the move, µm.
    pub fn target_um(&self) -> f64 {
        self.target_um
    }

    /// Whether the move is over at `t_s` after its start.
    pub fn done(&self, t_s: f64) -> bool {
        t_s >= self.t[7]
    }

    /// Position and velocity at `t_s` after the start (µm, µm/s).
    #[inline]
    pub fn sample(&self, t_s: f64) -> (f64, f64) {
        if t_s >= self.t[7] {
            return (self.target_um, 0.0);
        }
        if t_s <= 0.0 {
            return (self.start_um, 0.0);
        }
        let mut k = 0;
        while k < 6 && t_s >= self.t[k + 1] {
            k += 1;
        }
        let q = self.knots[k];
        let tau = t_s - self.t[k];
        let jk = self.jerk[k];
        let s = q.s + q.v * tau + q.a * tau * tau / 2.0 + jk * tau * tau * tau / 6.0;
        let v = q.v + q.a * tau + jk * tau * tau / 2.0;
        (self.start_um + self.sign * s, self.sign * v)
    }
}

/// Remaining fraction of a critically damped approach ends the approach (the last 1/200 of
/// it, at most 0.01 µm for the default 2 µm, is then a step far below a count).
const APPROACH_END_FRACTION: f64 = 0.005;

/// A point-to-point move: a jerk-limited [`Profile`] to `final_approach_um` short of the
/// target, then a *critically damped* approach over the rest:
///
/// ```text
/// r(t) = target − δ·(1 + t/T)·e^(−t/T),   δ = final_approach_um, T = final_time_constant_s
/// ```
///
/// which starts at rest, and whose velocity is at most the remaining distance over `T`.
///
/// Why: with the LFFC in the loop, the feedforward's slope is the chord of the hysteresis
/// loop, several times too steep on the steep part of the branch, so while the reference
/// moves at `v` the position runs ahead of it by `k·v` (the integral has to cancel the
/// excess slope: `k` ≈ (LFFC slope − branch slope)/Ki, some 0.04 s with the default gains),
/// and after the steep part the PI, slow where the branch is flat, pulls a lead back only over
/// a few hundred ms. Arriving at any constant speed, that lead becomes overshoot. On the
/// critically damped approach the lead `k·v ≤ k·d/T` stays below the remaining distance `d`
/// as long as `T > k`, so the target is approached from one side (precision stages approach
/// a target slowly from one side for the same reason). Moves shorter than the final approach
/// are made entirely this way. The approach ends (and the reference snaps to the target) when
/// less than 0.5 % of it is left.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MovePlan {
    first: Profile,
    via_um: f64,
    target_um: f64,
    tau_s: f64,
    approach_s: f64,
}

impl MovePlan {
    /// A plan that stays at `position_um`.
    pub fn hold(position_um: f64) -> MovePlan {
        MovePlan {
            first: Profile::hold(position_um),
            via_um: position_um,
            target_um: position_um,
            tau_s: 1.0,
            approach_s: 0.0,
        }
    }

    /// Plans the move from `start_um` to `target_um` (both finite; limits finite and > 0).
    pub fn plan(start_um: f64, target_um: f64, cfg: &MoveLimits) -> MovePlan {
        let dist = target_um - start_um;
        let (first, via_um) = if dist.abs() <= cfg.final_approach_um {
            (Profile::hold(start_um), start_um)
        } else {
            let via = target_um - dist.signum() * cfg.final_approach_um;
            (Profile::plan(start_um, via, cfg), via)
        };
        let tau_s = cfg.final_time_constant_s;
        // Solve (1 + x)·e^(−x) = APPROACH_END_FRACTION for x by bisection (once per move).
        let approach_s = if via_um == target_um {
            0.0
        } else {
            let (mut lo, mut hi) = (0.0f64, 50.0f64);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if (1.0 + mid) * (-mid).exp() > APPROACH_END_FRACTION {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            hi * tau_s
        };
        MovePlan {
            first,
            via_um,
            target_um,
            tau_s,
            approach_s,
        }
    }

    /// Duration, s.
    pub fn duration_s(&self) -> f64 {
        self.first.duration_s() + self.approach_s
    }

    /// Target, µm.
    pub fn target_um(&self) -> f64 {
        self.target_um
    }

    /// Whether the move is over at `t_s` after its start.
    pub fn done(&self, t_s: f64) -> bool {
        t_s >= self.duration_s()
    }

    /// Position and velocity at `t_s` after the start (µm, µm/s).
    #[inline]
    pub fn sample(&self, t_s: f64) -> (f64, f64) {
        let t1 = self.first.duration_s();
        if t_s < t1 {
            return self.first.sample(t_s);
        }
        let s = t_s - t1;
        if s >= self.approach_s {
            return (self.target_um, 0.0);
        }
        let x = s / self.tau_s;
        let e = (-x).exp();
        let delta = self.target_um - self.via_um;
        (
            self.target_um - delta * (1.0 + x) * e,
            delta * x / self.tau_s * e,
        )
    }
}

/// A trajectory for `Track`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum Trajectory {
    /// Circle: x = cx + r·cos θ, y = cy + r·sin θ (the paper's TT: r = 7.5 µm at 2 Hz).
    Circle {
        /// Radius, µm.
        radius_um: f64,
        /// Revolutions per second, Hz.
        freq_hz: f64,
        /// Centre, µm.
        center_um: Axes<f64>,
        /// Number of revolutions measured.
        cycles: f64,
    },
    /// Sine per axis: p = c + A·sin(θ + φ); an axis with A = 0 stays at its centre.
    Sine {
        /// Amplitude per axis, µm.
        amplitude_um: Axes<f64>,
        /// Frequency, Hz (common to both axes).
        freq_hz: f64,
        /// Centre per axis, µm.
        center_um: Axes<f64>,
        /// Phase per axis, radians.
        #[serde(default)]
        phase_rad: Axes<f64>,
        /// Number of periods measured.
        cycles: f64,
    },
}

/// Why a trajectory was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrajectoryError {
    /// A parameter is not finite or not positive.
    #[error("trajectory parameter `{0}` must be finite and in range")]
    Bad(&'static str),
    /// The trajectory leaves the workspace.
    #[error("trajectory leaves the workspace on axis {axis}")]
    OutOfRange {
        /// The axis that leaves.
        axis: usize,
    },
    /// The trajectory is faster than the encoder can follow.
    #[error("trajectory peak speed {0} µm/s exceeds half the encoder's maximum speed")]
    TooFast(f64),
}

/// Most periods one `Track` may run (bounds the run time).
pub const MAX_TRACK_CYCLES: f64 = 100_000.0;

impl Trajectory {
    /// Frequency, Hz.
    pub fn freq_hz(&self) -> f64 {
        match *self {
            Trajectory::Circle { freq_hz, .. } | Trajectory::Sine { freq_hz, .. } => freq_hz,
        }
    }

    /// Measured periods.
    pub fn cycles(&self) -> f64 {
        match *self {
            Trajectory::Circle { cycles, .. } | Trajectory::Sine { cycles, .. } => cycles,
        }
    }

    /// Position at phase `theta_rad`.
    #[inline]
    pub fn at_phase(&self, theta_rad: f64) -> Axes<f64> {
        match *self {
            Trajectory::Circle {
                radius_um,
                center_um,
                ..
            } => [
                center_um[0] + radius_um * theta_rad.cos(),
                center_um[1] + radius_um * theta_rad.sin(),
            ],
            Trajectory::Sine {
                amplitude_um,
                center_um,
                phase_rad,
                ..
            } => {
                let mut p = [0.0; AXES];
                for a in 0..AXES {
                    p[a] = center_um[a] + amplitude_um[a] * (theta_rad + phase_rad[a]).sin();
                }
                p
            }
        }
    }

    /// Bounding box per axis (min, max), µm.
    pub fn bounds(&self) -> Axes<(f64, f64)> {
        match *self {
            Trajectory::Circle {
                radius_um,
                center_um,
                ..
            } => [
                (center_um[0] - radius_um, center_um[0] + radius_um),
                (center_um[1] - radius_um, center_um[1] + radius_um),
            ],
            Trajectory::Sine {
                amplitude_um,
                center_um,
                ..
            } => [
                (
                    center_um[0] - amplitude_um[0].abs(),
                    center_um[0] + amplitude_um[0].abs(),
                ),
                (
                    center_um[1] - amplitude_um[1].abs(),
                    center_um[1] + amplitude_um[1].abs(),
                ),
            ],
        }
    }

    /// Why [`Trajectory::validate`] refused this trajectory, with its numbers and what would
    /// pass (for people: the daemon's error message; allocates, never call it in a tick).
    pub fn explain(
        &self,
        e: &TrajectoryError,
        workspace: &Workspace,
        encoder_max_speed_um_per_s: f64,
    ) -> String {
        const AXIS: [&str; AXES] = ["x", "y"];
        let what = match *self {
            Trajectory::Circle {
                radius_um, freq_hz, ..
            } => format!("a circle of radius {radius_um} µm at {freq_hz} Hz"),
            Trajectory::Sine {
                amplitude_um,
                freq_hz,
                ..
            } => format!(
                "a sine of amplitude {} µm at {freq_hz} Hz",
                amplitude_um[0].abs().max(amplitude_um[1].abs())
            ),
        };
        match *e {
            TrajectoryError::TooFast(peak) => {
                let limit = 0.5 * encoder_max_speed_um_per_s;
                // Rounded down to the 0.1 Hz printed, so that the figure named passes.
                let f_max = (self.freq_hz() * limit / peak * 10.0).floor() / 10.0;
                format!(
                    "{what} peaks at {peak:.0} µm/s; trajectories are limited to {limit:.0} µm/s \
                     (half the encoder's maximum speed, {encoder_max_speed_um_per_s:.0} µm/s): \
                     at most {f_max:.1} Hz at this size"
                )
            }
            TrajectoryError::OutOfRange { axis } => {
                let (lo, hi) = self.bounds()[axis];
                format!(
                    "{what} spans {} [{lo:.3}, {hi:.3}] µm, outside the workspace [{}, {}] µm",
                    AXIS[axis], workspace.min_um[axis], workspace.max_um[axis]
                )
            }
            TrajectoryError::Bad(field) => {
                format!("trajectory parameter `{field}` must be finite and in range")
            }
        }
    }

    /// Checks parameters, the workspace, and that the peak speed stays below half of
    /// `encoder_max_speed_um_per_s`.
    pub fn validate(
        &self,
        workspace: &Workspace,
        encoder_max_speed_um_per_s: f64,
    ) -> Result<(), TrajectoryError> {
        let f = self.freq_hz();
        if !(f.is_finite() && f > 0.0) {
            return Err(TrajectoryError::Bad("freq_hz"));
        }
        let c = self.cycles();
        if !(c.is_finite() && c > 0.0 && c <= MAX_TRACK_CYCLES) {
            return Err(TrajectoryError::Bad("cycles"));
        }
        let peak = match *self {
            Trajectory::Circle {
                radius_um,
                center_um,
                ..
            } => {
                if !(radius_um.is_finite() && radius_um >= 0.0) {
                    return Err(TrajectoryError::Bad("radius_um"));
                }
                if center_um.iter().any(|v| !v.is_finite()) {
                    return Err(TrajectoryError::Bad("center_um"));
                }
                radius_um * 2.0 * PI * f
            }
            Trajectory::Sine {
                amplitude_um,
                center_um,
                phase_rad,
                ..
            } => {
                if amplitude_um.iter().any(|v| !v.is_finite()) {
                    return Err(TrajectoryError::Bad("amplitude_um"));
                }
                if center_um.iter().any(|v| !v.is_finite()) {
                    return Err(TrajectoryError::Bad("center_um"));
                }
                if phase_rad.iter().any(|v| !v.is_finite()) {
                    return Err(TrajectoryError::Bad("phase_rad"));
                }
                amplitude_um.iter().fold(0.0f64, |m, a| m.max(a.abs())) * 2.0 * PI * f
            }
        };
        for (axis, (lo, hi)) in self.bounds().iter().enumerate() {
            if !(workspace.contains(axis, *lo) && workspace.contains(axis, *hi)) {
                return Err(TrajectoryError::OutOfRange { axis });
            }
        }
        if peak > 0.5 * encoder_max_speed_um_per_s {
            return Err(TrajectoryError::TooFast(peak));
        }
        Ok(())
    }
}

/// Timing of a trajectory run: phase ramp-up, measured window, ramp-down.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryRun {
    traj: Trajectory,
    omega_rad_per_s: f64,
    ramp_s: f64,
    measured_s: f64,
}

impl TrajectoryRun {
    /// Prepares a (validated) trajectory with a raised-cosine ramp of `ramp_cycles` periods.
    pub fn new(traj: Trajectory, ramp_cycles: f64) -> TrajectoryRun {
        let f = traj.freq_hz();
        TrajectoryRun {
            traj,
            omega_rad_per_s: 2.0 * PI * f,
            ramp_s: ramp_cycles.max(0.0) / f,
            measured_s: traj.cycles() / f,
        }
    }

    /// The trajectory.
    pub fn trajectory(&self) -> Trajectory {
        self.traj
    }

    /// Where the trajectory starts (θ = 0), µm.
    pub fn start_um(&self) -> Axes<f64> {
        self.traj.at_phase(0.0)
    }

    /// Total run time (ramps included), s.
    pub fn duration_s(&self) -> f64 {
        2.0 * self.ramp_s + self.measured_s
    }

    /// Whether `t_s` lies in the measured window.
    pub fn measuring(&self, t_s: f64) -> bool {
        t_s >= self.ramp_s && t_s < self.ramp_s + self.measured_s
    }

    /// The measured period `t_s` lies in (0 = the first), `None` outside the measured window.
    pub fn period_at(&self, t_s: f64) -> Option<u64> {
        self.measuring(t_s)
            .then(|| ((t_s - self.ramp_s) / self.measured_s * self.traj.cycles()).floor() as u64)
    }

    /// The phase's full rate 2πf, rad/s.
    pub fn full_rate_rad_per_s(&self) -> f64 {
        self.omega_rad_per_s
    }

    /// Whether the run is over.
    pub fn done(&self, t_s: f64) -> bool {
        t_s >= self.duration_s()
    }

    /// The phase θ(t), rad.
    pub fn phase(&self, t_s: f64) -> f64 {
        let (w, tr, tm) = (self.omega_rad_per_s, self.ramp_s, self.measured_s);
        let t = t_s.max(0.0);
        if t < tr {
            w / 2.0 * (t - tr / PI * (PI * t / tr).sin())
        } else if t < tr + tm {
            w * (t - tr / 2.0)
        } else if t < 2.0 * tr + tm {
            let s = t - tr - tm;
            w * (tr / 2.0 + tm) + w / 2.0 * (s + tr / PI * (PI * s / tr).sin())
        } else {
            w * (tr + tm)
        }
    }

    /// Reference at `t_s` after the trajectory's start, µm.
    #[inline]
    pub fn reference_um(&self, t_s: f64) -> Axes<f64> {
        self.traj.at_phase(self.phase(t_s))
    }

    /// The phase's rate θ̇(t), rad/s (the derivative of [`TrajectoryRun::phase`]).
    pub fn phase_rate(&self, t_s: f64) -> f64 {
        let (w, tr, tm) = (self.omega_rad_per_s, self.ramp_s, self.measured_s);
        let t = t_s.max(0.0);
        if t < tr {
            w / 2.0 * (1.0 - (PI * t / tr).cos())
        } else if t < tr + tm {
            w
        } else if t < 2.0 * tr + tm {
            w / 2.0 * (1.0 + (PI * (t - tr - tm) / tr).cos())
        } else {
            0.0
        }
    }

    /// Reference (µm) and its velocity (µm/s) at `t_s` after the trajectory's start, from
    /// one sine and cosine per axis.
    #[inline]
    pub fn reference_and_velocity(&self, t_s: f64) -> (Axes<f64>, Axes<f64>) {
        let theta = self.phase(t_s);
        let rate = self.phase_rate(t_s);
        match self.traj {
            Trajectory::Circle {
                radius_um,
                center_um,
                ..
            } => {
                let (s, c) = theta.sin_cos();
                (
                    [center_um[0] + radius_um * c, center_um[1] + radius_um * s],
                    [-radius_um * s * rate, radius_um * c * rate],
                )
            }
            Trajectory::Sine {
                amplitude_um,
                center_um,
                phase_rad,
                ..
            } => {
                let (mut p, mut v) = ([0.0; AXES], [0.0; AXES]);
                for a in 0..AXES {
                    let (s, c) = (theta + phase_rad[a]).sin_cos();
                    p[a] = center_um[a] + amplitude_um[a] * s;
                    v[a] = amplitude_um[a] * c * rate;
                }
                (p, v)
            }
        }
    }
}

/// Max and RMS of the tracking error per axis.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ErrorStats {
    max_um: Axes<f64>,
    sum_sq_um2: Axes<f64>,
    count: u64,
}

impl ErrorStats {
    /// Adds one sample of ref − act per axis.
    pub fn add(&mut self, error_um: Axes<f64>) {
        for (a, e) in error_um.iter().enumerate() {
            self.max_um[a] = self.max_um[a].max(e.abs());
            self.sum_sq_um2[a] += e * e;
        }
        self.count += 1;
    }

    /// Max |error| per axis, µm.
    pub fn max_um(&self) -> Axes<f64> {
        self.max_um
    }

    /// RMS error per axis, µm (0 with no samples).
    pub fn rms_um(&self) -> Axes<f64> {
        let n = self.count.max(1) as f64;
        [
            (self.sum_sq_um2[0] / n).sqrt(),
            (self.sum_sq_um2[1] / n).sqrt(),
        ]
    }

    /// Samples added.
    pub fn count(&self) -> u64 {
        self.count
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refused_trajectories_are_explained_with_their_numbers() {
        let ws = Workspace::default();
        let centre = [
            0.5 * (ws.min_um[0] + ws.max_um[0]),
            0.5 * (ws.min_um[1] + ws.max_um[1]),
        ];
        let fast = Trajectory::Circle {
            radius_um: 7.5,
            freq_hz: 100.0,
            center_um: centre,
            cycles: 1.0,
        };
        let e = fast.validate(&ws, 6100.0).unwrap_err();
        assert_eq!(
            fast.explain(&e, &ws, 6100.0),
            "a circle of radius 7.5 µm at 100 Hz peaks at 4712 µm/s; trajectories are limited \
             to 3050 µm/s (half the encoder's maximum speed, 6100 µm/s): at most 64.7 Hz at \
             this size"
        );
        let wide = Trajectory::Sine {
            amplitude_um: [0.0, 9.0],
            freq_hz: 2.0,
            center_um: centre,
            phase_rad: [0.0; AXES],
            cycles: 1.0,
        };
        let e = wide.validate(&ws, 6100.0).unwrap_err();
        let m = wide.explain(&e, &ws, 6100.0);
        assert!(
            m.starts_with("a sine of amplitude 9 µm at 2 Hz spans y ["),
            "{m}"
        );
        assert!(
            m.ends_with(&format!(
                "outside the workspace [{}, {}] µm",
                ws.min_um[1], ws.max_um[1]
            )),
            "{m}"
        );
    }

    fn check_profile(start: f64, target: f64, cfg: &MoveLimits) {
        let p = Profile::plan(start, target, cfg);
        let dt = 1e-5;
        let n = (p.duration_s() / dt) as usize + 10;
        let (mut last_pos, mut last_v, mut last_a) = (start, 0.0, 0.0);
        let lo = start.min(target) - 1e-9;
        let hi = start.max(target) + 1e-9;
        for k in 1..=n {
            let (pos, v) = p.sample(k as f64 * dt);
            assert!(pos >= lo && pos <= hi, "{pos} outside [{lo}, {hi}]");
            // Monotone: no overshoot of the reference itself.
            assert!((pos - last_pos) * (target - start) >= -1e-12);
            assert!(v.abs() <= cfg.max_velocity_um_per_s * (1.0 + 1e-9));
            let a = (v - last_v) / dt;
            assert!(a.abs() <= cfg.max_accel_um_per_s2 * 1.01 + 1e-6, "a = {a}");
            if k > 1 {
                let j = (a - last_a) / dt;
                assert!(j.abs() <= cfg.max_jerk_um_per_s3 * 1.01 + 1.0, "j = {j}");
            }
            last_pos = pos;
            last_v = v;
            last_a = a;
        }
        assert_eq!(p.sample(p.duration_s() + 1.0), (target, 0.0));
        // Velocity continuous at the end: 1 µs before it, what the jerk builds in 1 µs.
        let v_end = p.sample(p.duration_s() - 1e-6).1.abs();
        assert!(v_end < cfg.max_jerk_um_per_s3 * 1e-12 + 1e-3, "{v_end}");
    }

    #[test]
    fn profiles_respect_limits_long_and_short() {
        let cfg = MoveLimits::GENTLE;
        check_profile(1.0, 17.0, &cfg); // reaches the velocity limit
        check_profile(10.0, 9.0, &cfg); // short, downward
        check_profile(5.0, 5.01, &cfg); // tiny
        let stiff = MoveLimits {
            max_jerk_um_per_s3: 1e7,
            ..cfg
        };
        check_profile(2.0, 16.0, &stiff);
    }

    #[test]
    fn long_move_reaches_the_velocity_limit_and_takes_the_expected_time() {
        let cfg = MoveLimits::GENTLE;
        let p = Profile::plan(0.0, 15.0, &cfg);
        let (_, v_mid) = p.sample(p.duration_s() / 2.0);
        assert!((v_mid - cfg.max_velocity_um_per_s).abs() < 1e-9);
        // Ta = v/a + a/j = 0.15 s; distance during accel = v·Ta/2 = 3.75 µm; cruise 7.5 µm.
        let expected = 2.0 * 0.15 + 7.5 / 50.0;
        assert!(
            (p.duration_s() - expected).abs() < 1e-9,
            "{}",
            p.duration_s()
        );
    }

    #[test]
    fn move_plan_creeps_in() {
        let cfg = MoveLimits::GENTLE;
        let m = MovePlan::plan(2.0, 16.0, &cfg);
        let mut last = 2.0;
        let dt = 1e-4;
        let mut t = 0.0;
        while !m.done(t) {
            let (p, v) = m.sample(t);
            assert!(p >= last - 1e-12 && p <= 16.0 + 1e-12);
            if p > 16.0 - cfg.final_approach_um + 1e-9 {
                // Critically damped: velocity below remaining distance / T.
                assert!(
                    v <= (16.0 - p) / cfg.final_time_constant_s + 1e-9,
                    "{p} {v}"
                );
            }
            last = p;
            t += dt;
        }
        assert_eq!(m.sample(t), (16.0, 0.0));
        assert_eq!(m.target_um(), 16.0);
        // Continuous where the approach ends: the last step is below 0.01 µm.
        let d = m.duration_s();
        assert!((m.sample(d - 1e-6).0 - 16.0).abs() < 0.011);
        // A short move is the approach alone, starting at rest.
        let m = MovePlan::plan(5.0, 4.0, &cfg);
        assert_eq!(m.sample(0.0), (5.0, 0.0));
        assert!(m.sample(0.05).0 < 5.0);
    }

    #[test]
    fn derived_limits_follow_the_encoder_and_the_driver_lag() {
        let l = ProfileConfig::derived().limits(6100.0, 1.25e-3);
        assert!((l.max_velocity_um_per_s - 3050.0).abs() < 1e-9);
        assert_eq!(l.final_approach_um, 0.0);
        // The velocity is reached in one lag, all of it under the jerk limit.
        let p = Profile::plan(2.0, 16.0, &l);
        let (_, v) = p.sample(1.25e-3);
        assert!((v - 3050.0).abs() < 1e-6, "{v}");
        assert!(p.sample(1.0e-3).1 < 3050.0);
        check_profile(2.0, 16.0, &l);
        check_profile(9.0, 8.0, &l);
        // 14 µm: 1.25 ms up, 1.25 ms down, the rest at 3050 µm/s.
        let expected = 1.25e-3 + (14.0 - 3050.0 * 1.25e-3) / 3050.0 + 1.25e-3;
        assert!(
            (p.duration_s() - expected).abs() < 1e-9,
            "{}",
            p.duration_s()
        );
        // No lag: the floor.
        let l0 = ProfileConfig::derived().limits(6100.0, 0.0);
        assert!((l0.max_accel_um_per_s2 - 2.0 * 3050.0 / MIN_ACCEL_TIME_S).abs() < 1e-6);
        // Not derived: the configured limits, whatever the stage.
        let g = ProfileConfig::default().limits(6100.0, 1.25e-3);
        assert_eq!(g, MoveLimits::GENTLE);
    }

    #[test]
    fn zero_move_holds() {
        let p = Profile::plan(3.0, 3.0, &MoveLimits::GENTLE);
        assert_eq!(p.duration_s(), 0.0);
        assert_eq!(p.sample(0.5).0, 3.0);
    }

    #[test]
    fn circle_ramps_in_and_runs_at_full_rate() {
        let traj = Trajectory::Circle {
            radius_um: 7.5,
            freq_hz: 2.0,
            center_um: [9.0, 9.0],
            cycles: 2.0,
        };
        traj.validate(&Workspace::default(), 6100.0).unwrap();
        let run = TrajectoryRun::new(traj, 1.0);
        assert_eq!(run.start_um(), [16.5, 9.0]);
        assert!((run.duration_s() - 2.0).abs() < 1e-12);
        // Zero rate at the start, full rate in the window, phase continuous at the joints.
        let h = 1e-6;
        assert!(run.phase(h) / h < 1e-3);
        let w = 4.0 * PI;
        assert!(((run.phase(0.7 + h) - run.phase(0.7)) / h - w).abs() < 1e-3);
        for joint in [0.5, 1.5] {
            assert!((run.phase(joint + h) - run.phase(joint - h)).abs() < 3.0 * w * h);
        }
        assert!(run.measuring(0.6) && !run.measuring(0.4) && !run.measuring(1.6));
        assert!(run.done(2.0));
        // A whole number of turns: ends where it started.
        let end = run.reference_um(2.5);
        assert!((end[0] - 16.5).abs() < 1e-9 && (end[1] - 9.0).abs() < 1e-9);
        // Radius is constant.
        let p = run.reference_um(0.9);
        assert!((((p[0] - 9.0).powi(2) + (p[1] - 9.0).powi(2)).sqrt() - 7.5).abs() < 1e-9);
    }

    #[test]
    fn a_trajectory_gives_its_velocity() {
        let circle = Trajectory::Circle {
            radius_um: 7.5,
            freq_hz: 2.0,
            center_um: [9.0, 9.0],
            cycles: 2.0,
        };
        let sine = Trajectory::Sine {
            amplitude_um: [5.0, -3.0],
            freq_hz: 3.0,
            center_um: [9.0, 8.0],
            phase_rad: [0.0, 1.0],
            cycles: 1.0,
        };
        for traj in [circle, sine] {
            let run = TrajectoryRun::new(traj, 1.0);
            let h = 1e-6;
            let mut t = 0.0;
            while t < run.duration_s() + 0.1 {
                let (p, v) = run.reference_and_velocity(t);
                assert_eq!(p, run.reference_um(t));
                let (ahead, behind) = (run.reference_um(t + h), run.reference_um(t - h));
                for a in 0..AXES {
                    let numeric = (ahead[a] - behind[a]) / (2.0 * h);
                    assert!(
                        (v[a] - numeric).abs() < 1e-3,
                        "{traj:?} {t}: {v:?} vs {numeric}"
                    );
                }
                t += 0.0137;
            }
        }
    }

    #[test]
    fn trajectories_are_validated() {
        let ws = Workspace::default();
        let ok = Trajectory::Sine {
            amplitude_um: [5.0, 0.0],
            freq_hz: 1.0,
            center_um: [9.0, 9.0],
            phase_rad: [0.0; 2],
            cycles: 1.0,
        };
        assert!(ok.validate(&ws, 6100.0).is_ok());
        let out = Trajectory::Circle {
            radius_um: 9.0,
            freq_hz: 2.0,
            center_um: [9.0, 9.0],
            cycles: 1.0,
        };
        assert_eq!(
            out.validate(&ws, 6100.0),
            Err(TrajectoryError::OutOfRange { axis: 0 })
        );
        let nan = Trajectory::Circle {
            radius_um: f64::NAN,
            freq_hz: 2.0,
            center_um: [9.0, 9.0],
            cycles: 1.0,
        };
        assert!(nan.validate(&ws, 6100.0).is_err());
        let fast = Trajectory::Circle {
            radius_um: 5.0,
            freq_hz: 200.0,
            center_um: [9.0, 9.0],
            cycles: 1.0,
        };
        assert!(matches!(
            fast.validate(&ws, 6100.0),
            Err(TrajectoryError::TooFast(_))
        ));
    }

    #[test]
    fn error_stats() {
        let mut s = ErrorStats::default();
        s.add([1.0, -2.0]);
        s.add([-1.0, 0.0]);
        assert_eq!(s.max_um(), [1.0, 2.0]);
        assert!((s.rms_um()[0] - 1.0).abs() < 1e-12);
        assert!((s.rms_um()[1] - 2.0f64.sqrt()).abs() < 1e-12);
    }
}
