//! Identification of one axis from what the `identify` activity measured on the live plant
//! ([`crate::stage::activity::identifying`]): the model, its uncertainties, the PI gains and
//! whether the result is plausible enough to apply.
//!
//! # What is measured (by the activity, O(1) per tick, no buffers)
//! - The frequency response duty → position at a set of frequencies (a stepped sine added to
//!   the duty of the PI that holds the operating point): each [`ResponsePoint`] is the ratio of
//!   two least-squares sine fits ([`SineFit`]: offset, drift, sine and cosine) of the position
//!   measured and the duty written over one window, the window repeated until two in a row
//!   agree (the transient of the last frequency change has died out).
//! - A relay experiment's limit cycle ([`RelayMeasurement`]): a relay of ±h duty on the
//!   position error, in parallel with the PI that keeps the cycle centred.
//!
//! # What is fitted (here; it allocates, so it runs off the control thread)
//! The model of one axis, duty → position, is
//!
//! ```text
//! G(s) = K · e^(−sθ) / (1 + sτ) · ωn² / (s² + 2ζωn·s + ωn²)
//! ```
//!
//! `K` the small-signal gain at the operating point (µm per duty), `τ` the driver's lag,
//! `ωn = 2π·fn` and `ζ` the lowest lightly damped mode, `θ` the loop's known sample-and-hold
//! delay (half a tick, given, not fitted: a delay and a lag are nearly collinear in phase).
//! [`fit_model`] minimises the log of the complex ratio measured / model (nepers and radians,
//! each point weighted by its standard error) by Levenberg–Marquardt on
//! `(ln K, τ, ln fn, ln ζ)` (τ ≥ 0), each step a linear least-squares problem solved by
//! [`crate::lsq::solve`], started from three guesses of ζ around the resonance peak's height
//! and keeping the best. Uncertainties are 1σ from the Jacobian at the optimum, scaled by the
//! residual.
//!
//! The hysteresis is rate independent: for a small sine it adds a gain and a phase that do
//! not depend on the frequency, which `K` absorbs (its phase is a few degrees and stays in
//! the residual). So the mode and the lag are measured as well on a hysteretic plant as on a
//! linear one, and `K` is the gain for excitations of the size used.
//!
//! # PI gains
//! The relay gives the ultimate gain `Ku = 4h/(π·a) + Kp` (the relay's describing function
//! plus the PI's proportional gain in parallel with it; `a` the position amplitude) and period
//! `Tu`. Two rules are reported: Ziegler–Nichols' PI (`Kp = 0.45·Ku`, `Ti = Tu/1.2`), which is
//! unstable on this stage's steps (the steep part of the hysteresis has several times the
//! gain of the operating point), and the rule tempered for no overshoot that is applied:
//! `Kp = 0.1 · 0.45·Ku`, `Ti = 2.8 · Tu/1.2` — the factors of the search that found the
//! default gains ([`crate::pi::PiConfig::default`]).
//!
//! # Plausibility ([`Problem`])
//! A result is applied only if the fit converged with a small residual, the mode lies inside
//! the measured band with its frequency known to 5 % and its damping to 50 %, the damping is
//! that of a lightly damped mode (ζ < 0.3), the gain and the lag are in range, and the relay
//! (if it ran) oscillated near the model's own phase crossover. Otherwise the
//! [`Identification`] lists what is wrong and nothing is changed.

use crate::lsq;
use crate::pi::PiConfig;
use crate::stage::{IdentifyStop, StageEvent};
use crate::types::{Axes, AXES};
use nalgebra::{Complex, DMatrix, DVector, Matrix4, Vector4};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Ziegler–Nichols' PI rule from the ultimate point: `Kp = ZN_KP · Ku`.
pub const ZN_KP: f64 = 0.45;
/// Ziegler–Nichols' PI rule: `Ti = Tu / ZN_TI_DIV`.
pub const ZN_TI_DIV: f64 = 1.2;
/// The tempering of `Kp` for no overshoot (see [`crate::pi::PiConfig::default`]).
pub const TEMPER_KP: f64 = 0.1;
/// The tempering of `Ti` for no overshoot (see [`crate::pi::PiConfig::default`]).
pub const TEMPER_TI: f64 = 2.8;

/// Largest damping ratio that counts as a lightly damped mode.
pub const MAX_DAMPING: f64 = 0.3;
/// Largest relative 1σ uncertainty of the mode's frequency for a plausible result.
pub const MAX_FREQUENCY_REL_SIGMA: f64 = 0.05;
/// Largest relative 1σ uncertainty of the damping ratio for a plausible result.
pub const MAX_DAMPING_REL_SIGMA: f64 = 0.5;
/// Largest RMS of the weighted log residual (nepers / radians per unit weight) of a good fit.
pub const MAX_FIT_RMS: f64 = 4.0;
/// Fewest response points a fit needs.
pub const MIN_POINTS: usize = 8;
/// Largest plausible driver lag, s.
pub const MAX_LAG_S: f64 = 0.02;
/// How far the relay's period may be from the model's phase crossover (ratio).
pub const RELAY_PERIOD_TOLERANCE: f64 = 0.3;
/// The smallest relative standard error a point is credited with (model error, rounding).
const REL_ERR_FLOOR: f64 = 0.01;

/// One measured point of an axis's frequency response, duty → position.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ResponsePoint {
    /// Excitation frequency, Hz.
    pub frequency_hz: f64,
    /// Complex gain, real part, µm per duty.
    pub gain_re: f64,
    /// Complex gain, imaginary part, µm per duty.
    pub gain_im: f64,
    /// Standard error of the complex gain (its modulus), µm per duty.
    pub std_err: f64,
    /// Amplitude of the duty's sine, duty.
    pub excitation_duty: f64,
    /// Amplitude of the position's sine, µm.
    pub amplitude_um: f64,
    /// Two windows in a row agreed (otherwise the last window after the most allowed).
    pub converged: bool,
}

impl ResponsePoint {
    /// The complex gain, µm per duty.
    pub fn gain(&self) -> Complex<f64> {
        Complex::new(self.gain_re, self.gain_im)
    }

    /// |G|, µm per duty.
    pub fn magnitude(&self) -> f64 {
        self.gain().norm()
    }

    /// arg G, degrees.
    pub fn phase_deg(&self) -> f64 {
        self.gain().arg().to_degrees()
    }
}

/// A relay experiment's limit cycle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RelayMeasurement {
    /// The relay's amplitude h, duty.
    pub relay_duty: f64,
    /// The PI's proportional gain in parallel with the relay, duty per µm.
    pub kp_in_loop: f64,
    /// Mean period of the cycles averaged, s.
    pub period_s: f64,
    /// Standard deviation of one cycle's period, s.
    pub period_sd_s: f64,
    /// Mean half peak-to-peak of the position per cycle, µm.
    pub amplitude_um: f64,
    /// Standard deviation of one cycle's amplitude, µm.
    pub amplitude_sd_um: f64,
    /// Cycles averaged.
    pub cycles: u32,
}

/// A value with its 1σ uncertainty.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// The value.
    pub value: f64,
    /// Its standard uncertainty (1σ).
    pub sigma: f64,
}

impl Estimate {
    /// `sigma / |value|`.
    pub fn relative(&self) -> f64 {
        self.sigma / self.value.abs()
    }
}

/// The fitted model of one axis (see the [module docs](self)).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ModelFit {
    /// Small-signal gain K, µm per duty.
    pub gain_um_per_duty: Estimate,
    /// Driver lag τ, s.
    pub driver_lag_s: Estimate,
    /// The mode's natural frequency fn, Hz.
    pub frequency_hz: Estimate,
    /// The mode's damping ratio ζ.
    pub damping_ratio: Estimate,
    /// The loop delay θ, s (given: σ 0, or fitted).
    pub delay_s: Estimate,
    /// The gain's constant phase φ₀ (the hysteresis's loss angle at the excitation's size),
    /// rad.
    pub phase_rad: Estimate,
    /// RMS of the weighted log residual per real residual (about 1 when the points' errors
    /// explain the misfit).
    pub rms: f64,
    /// Points used.
    pub points: usize,
    /// Levenberg–Marquardt iterations of the best start.
    pub iterations: u32,
}

impl ModelFit {
    /// The model's complex gain at `frequency_hz`, µm per duty.
    pub fn response(&self, frequency_hz: f64) -> Complex<f64> {
        model(
            [
                self.gain_um_per_duty.value,
                self.driver_lag_s.value,
                self.frequency_hz.value,
                self.damping_ratio.value,
            ],
            self.delay_s.value,
            frequency_hz,
        ) * Complex::from_polar(1.0, self.phase_rad.value)
    }

    /// The ultimate point predicted by the model for a loop with an extra delay `loop_delay_s`
    /// (the tick's own): the lowest frequency where the phase reaches −180°, and `1/|G|` there.
    /// `None` if the phase does not reach −180° below 10·fn.
    pub fn ultimate(&self, loop_delay_s: f64) -> Option<(f64, f64)> {
        let f_hi = 10.0 * self.frequency_hz.value;
        let n = 4000;
        let mut prev = (0.0, 0.0);
        for k in 1..=n {
            let f = f_hi * k as f64 / n as f64;
            let p = self.phase_rad(f, loop_delay_s);
            if p <= -PI {
                let (f0, p0) = prev;
                let fu = f0 + (-PI - p0) / (p - p0) * (f - f0);
                return Some((1.0 / self.response(fu).norm(), 1.0 / fu));
            }
            prev = (f, p);
        }
        None
    }

    /// The model's phase at `frequency_hz` with an extra delay `extra_delay_s`, continued from
    /// 0 at DC (the sum of the lag's, the mode's and the delays' own phases), rad.
    pub fn phase_rad(&self, frequency_hz: f64, extra_delay_s: f64) -> f64 {
        let w = 2.0 * PI * frequency_hz;
        let wn = 2.0 * PI * self.frequency_hz.value;
        let z = self.damping_ratio.value;
        self.phase_rad.value
            - (w * self.driver_lag_s.value).atan()
            - (2.0 * z * wn * w).atan2(wn * wn - w * w)
            - w * (self.delay_s.value + extra_delay_s)
    }
}

/// The model at `f` for parameters `[K, τ, fn, ζ]` and delay `delay_s`.
fn model(p: [f64; 4], delay_s: f64, f: f64) -> Complex<f64> {
    let w = 2.0 * PI * f;
    let wn = 2.0 * PI * p[2];
    let lag = Complex::new(1.0, w * p[1]);
    let mode = Complex::new(wn * wn - w * w, 2.0 * p[3] * wn * w);
    Complex::from_polar(p[0], -w * delay_s) * (wn * wn) / (lag * mode)
}

/// Why no model could be fitted.
#[derive(Debug, Clone, PartialEq, thiserror::Error, Serialize, Deserialize)]
pub enum FitError {
    /// Too few usable points.
    #[error("only {0} usable response points (at least {MIN_POINTS} needed)")]
    TooFewPoints(usize),
    /// The response shows no resonance to start from.
    #[error("the response shows no resonance peak")]
    NoPeak,
    /// The fit did not produce finite parameters.
    #[error("the model fit did not converge")]
    NoConvergence,
}

/// Wraps an angle into (−π, π].
fn wrap(a: f64) -> f64 {
    let mut a = a % (2.0 * PI);
    if a <= -PI {
        a += 2.0 * PI;
    } else if a > PI {
        a -= 2.0 * PI;
    }
    a
}

struct Data {
    f: Vec<f64>,
    g: Vec<Complex<f64>>,
    /// 1 / (relative standard error).
    w: Vec<f64>,
}

/// Parameters of the fit: `[ln K, τ/ms, ln fn, ln ζ, θ/ms, φ₀]` (τ and θ linear: they may be
/// 0, a bound of the fit; K, fn and ζ are positive and span decades; φ₀ the hysteresis's
/// constant phase, rad).
const NP: usize = 6;

/// Weight of a point's log-magnitude residual relative to its phase residual.
const MAGNITUDE_WEIGHT: f64 = 0.3;

/// The unit of the lag and the delay parameters, s (keeps the parameters of similar scale).
const TIME_UNIT_S: f64 = 1e-3;

/// `x` → `[K, τ, fn, ζ]`, θ and φ₀.
fn params(x: &[f64; NP]) -> ([f64; 4], f64, f64) {
    (
        [x[0].exp(), x[1] * TIME_UNIT_S, x[2].exp(), x[3].exp()],
        x[4] * TIME_UNIT_S,
        x[5],
    )
}

impl Data {
    fn residuals(&self, x: &[f64; NP]) -> DVector<f64> {
        let (p, delay_s, phase) = params(x);
        let mut r = DVector::zeros(2 * self.f.len());
        for i in 0..self.f.len() {
            let ratio =
                self.g[i] / (model(p, delay_s, self.f[i]) * Complex::from_polar(1.0, phase));
            r[2 * i] = MAGNITUDE_WEIGHT * self.w[i] * ratio.norm().ln();
            r[2 * i + 1] = self.w[i] * wrap(ratio.arg());
        }
        r
    }

    /// The Jacobian's columns of the free parameters.
    fn jacobian(&self, x: &[f64; NP], free: &[usize]) -> DMatrix<f64> {
        let n = 2 * self.f.len();
        let mut j = DMatrix::zeros(n, free.len());
        for (col, &k) in free.iter().enumerate() {
            let h = 1e-6;
            let mut xp = *x;
            let mut xm = *x;
            xp[k] += h;
            xm[k] -= h;
            let rp = self.residuals(&xp);
            let rm = self.residuals(&xm);
            for i in 0..n {
                let mut d = rp[i] - rm[i];
                if i % 2 == 1 {
                    d = wrap(d);
                }
                j[(i, col)] = d / (2.0 * h);
            }
        }
        j
    }
}

fn levenberg_marquardt(
    data: &Data,
    x0: [f64; NP],
    free: &[usize],
) -> Option<([f64; NP], f64, u32)> {
    let m = free.len();
    let mut x = x0;
    let mut r = data.residuals(&x);
    let mut cost = r.norm_squared();
    let mut lambda = 1e-3;
    let mut iterations = 0;
    for _ in 0..200 {
        iterations += 1;
        let j = data.jacobian(&x, free);
        let jtj = j.transpose() * &j;
        let mut improved = false;
        for _ in 0..20 {
            // The damped step: min ‖J·δ + r‖² + λ·‖D·δ‖², D² = diag(JᵀJ).
            let rows = j.nrows();
            let mut a = DMatrix::zeros(rows + m, m);
            a.view_mut((0, 0), (rows, m)).copy_from(&j);
            let mut b = DVector::zeros(rows + m);
            for i in 0..rows {
                b[i] = -r[i];
            }
            for k in 0..m {
                a[(rows + k, k)] = (lambda * jtj[(k, k)].max(1e-12)).sqrt();
            }
            let step = lsq::solve(&a, &b).ok()?.x;
            let mut xn = x;
            for (col, &k) in free.iter().enumerate() {
                xn[k] += step[col];
            }
            // τ and θ are not negative.
            xn[1] = xn[1].max(0.0);
            xn[4] = xn[4].max(0.0);
            let rn = data.residuals(&xn);
            let cn = rn.norm_squared();
            if cn.is_finite() && cn < cost {
                let rel = (cost - cn) / cost.max(1e-300);
                x = xn;
                r = rn;
                cost = cn;
                lambda = (lambda * 0.3).max(1e-12);
                improved = true;
                if rel < 1e-12 || step.norm() < 1e-10 {
                    return Some((x, cost, iterations));
                }
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    x.iter()
        .all(|v| v.is_finite())
        .then_some((x, cost, iterations))
}

/// The loop delay θ of the model: known, or fitted from a first guess.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Delay {
    /// θ is known, s.
    Given(f64),
    /// θ is fitted (≥ 0), starting from this guess, s.
    Fitted(f64),
}

/// Fits the model of the [module docs](self) to `points` (those with a finite, non-zero gain
/// and a finite error).
pub fn fit_model(points: &[ResponsePoint], delay: Delay) -> Result<ModelFit, FitError> {
    let mut data = Data {
        f: Vec::new(),
        g: Vec::new(),
        w: Vec::new(),
    };
    let mut sorted: Vec<&ResponsePoint> = points
        .iter()
        .filter(|p| {
            p.frequency_hz.is_finite()
                && p.frequency_hz > 0.0
                && p.magnitude().is_finite()
                && p.magnitude() > 0.0
                && p.std_err.is_finite()
        })
        .collect();
    sorted.sort_by(|a, b| a.frequency_hz.total_cmp(&b.frequency_hz));
    for p in &sorted {
        let rel = (p.std_err / p.magnitude()).max(REL_ERR_FLOOR);
        data.f.push(p.frequency_hz);
        data.g.push(p.gain());
        data.w.push(1.0 / rel);
    }
    let n = data.f.len();
    if n < MIN_POINTS {
        return Err(FitError::TooFewPoints(n));
    }
    let (delay_s, free): (f64, &[usize]) = match delay {
        Delay::Given(d) => (d, &[0, 1, 2, 3, 5]),
        Delay::Fitted(d) => (d, &[0, 1, 2, 3, 4, 5]),
    };
    // Guesses: K from the lowest frequency, τ from the phase well below the peak, fn at the
    // largest |G|·|1 + jωτ|, ζ from that peak's height over K.
    let k0 = data.g[0].norm();
    let peak_raw = (0..n)
        .max_by(|&a, &b| data.g[a].norm().total_cmp(&data.g[b].norm()))
        .unwrap_or(0);
    let f_peak_raw = data.f[peak_raw];
    let mut taus: Vec<f64> = (0..n)
        .filter(|&i| data.f[i] < f_peak_raw / 3.0)
        .map(|i| {
            let w = 2.0 * PI * data.f[i];
            let phi = -(data.g[i].arg()) - w * delay_s;
            phi.clamp(0.0, 1.5).tan() / w
        })
        .collect();
    taus.sort_by(f64::total_cmp);
    let tau0 = taus.get(taus.len() / 2).copied().unwrap_or(1e-3);
    let corrected = |i: usize| {
        let w = 2.0 * PI * data.f[i];
        data.g[i].norm() * (1.0 + (w * tau0).powi(2)).sqrt()
    };
    let peak = (0..n)
        .max_by(|&a, &b| corrected(a).total_cmp(&corrected(b)))
        .unwrap_or(0);
    if peak == 0 || peak == n - 1 {
        return Err(FitError::NoPeak);
    }
    let q = corrected(peak) / k0;
    let z0 = (0.5 / q.max(1.0)).clamp(0.003, 0.5);
    let mut best: Option<([f64; NP], f64, u32)> = None;
    for zs in [z0, z0 / 3.0, z0 * 3.0] {
        let x0 = [
            k0.ln(),
            tau0 / TIME_UNIT_S,
            data.f[peak].ln(),
            zs.clamp(0.002, 0.7).ln(),
            delay_s / TIME_UNIT_S,
            0.0,
        ];
        if let Some(fit) = levenberg_marquardt(&data, x0, free) {
            if best.as_ref().is_none_or(|b| fit.1 < b.1) {
                best = Some(fit);
            }
        }
    }
    let (x, cost, iterations) = best.ok_or(FitError::NoConvergence)?;
    let (p, delay_fit, phase) = params(&x);
    if p.iter().any(|v| !v.is_finite()) || !delay_fit.is_finite() || !phase.is_finite() {
        return Err(FitError::NoConvergence);
    }
    // 1σ: s²·(JᵀJ)⁻¹ on the free parameters; σ(v) = v·σ(ln v) for the log ones.
    let j = data.jacobian(&x, free);
    let dof = (2 * n).saturating_sub(free.len()).max(1) as f64;
    let s2 = cost / dof;
    let cov = (j.transpose() * &j).try_inverse().map(|m| m * s2);
    let sig = |k: usize| {
        let Some(col) = free.iter().position(|&f| f == k) else {
            return 0.0;
        };
        let scale = match k {
            1 | 4 => TIME_UNIT_S,
            5 => 1.0,
            _ => p[k],
        };
        cov.as_ref()
            .map(|c| c[(col, col)].max(0.0).sqrt() * scale)
            .unwrap_or(f64::INFINITY)
    };
    Ok(ModelFit {
        gain_um_per_duty: Estimate {
            value: p[0],
            sigma: sig(0),
        },
        driver_lag_s: Estimate {
            value: p[1],
            sigma: sig(1),
        },
        frequency_hz: Estimate {
            value: p[2],
            sigma: sig(2),
        },
        damping_ratio: Estimate {
            value: p[3],
            sigma: sig(3),
        },
        delay_s: Estimate {
            value: delay_fit,
            sigma: sig(4),
        },
        phase_rad: Estimate {
            value: phase,
            sigma: sig(5),
        },
        rms: (cost / (2 * n) as f64).sqrt(),
        points: n,
        iterations,
    })
}

/// The ultimate gain and period from a relay experiment: `Ku = 4h/(π·a) + Kp`, `Tu`, each
/// with its 1σ (from the spread of the cycles).
pub fn ultimate_from_relay(r: &RelayMeasurement) -> Option<(Estimate, Estimate)> {
    if !(r.amplitude_um > 0.0 && r.period_s > 0.0 && r.cycles > 0) {
        return None;
    }
    let n = f64::from(r.cycles).sqrt();
    let relay = 4.0 * r.relay_duty / (PI * r.amplitude_um);
    let ku = Estimate {
        value: relay + r.kp_in_loop,
        sigma: relay * (r.amplitude_sd_um / n) / r.amplitude_um,
    };
    let tu = Estimate {
        value: r.period_s,
        sigma: r.period_sd_s / n,
    };
    Some((ku, tu))
}

/// Ziegler–Nichols' PI from the ultimate point.
pub fn ziegler_nichols_pi(ku: f64, tu_s: f64) -> PiConfig {
    PiConfig {
        kp_duty_per_um: ZN_KP * ku,
        ti_s: tu_s / ZN_TI_DIV,
    }
}

/// The PI tempered for no overshoot (see the [module docs](self)).
pub fn tempered_pi(ku: f64, tu_s: f64) -> PiConfig {
    let zn = ziegler_nichols_pi(ku, tu_s);
    PiConfig {
        kp_duty_per_um: TEMPER_KP * zn.kp_duty_per_um,
        ti_s: TEMPER_TI * zn.ti_s,
    }
}

/// Why an identification is not applied.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, thiserror::Error)]
#[serde(rename_all = "snake_case", tag = "problem")]
pub enum Problem {
    /// No model could be fitted.
    #[error("no model: {0}")]
    Fit(FitError),
    /// The fitted damping is too high for a lightly damped mode.
    #[error(
        "no lightly damped mode: the fitted damping ratio {damping:.3} is above {MAX_DAMPING}"
    )]
    NoLightMode {
        /// The fitted ζ.
        damping: f64,
    },
    /// The mode lies outside the measured band.
    #[error(
        "the mode at {frequency_hz:.1} Hz lies outside the measured band {lo_hz:.0}–{hi_hz:.0} Hz"
    )]
    OutsideBand {
        /// fn, Hz.
        frequency_hz: f64,
        /// Lowest measured frequency, Hz.
        lo_hz: f64,
        /// Highest measured frequency, Hz.
        hi_hz: f64,
    },
    /// A parameter is too uncertain.
    #[error("the {what} is uncertain: 1σ {relative:.1}% (at most {limit:.0}%)")]
    Uncertain {
        /// Which parameter.
        what: String,
        /// Its relative 1σ, %.
        relative: f64,
        /// The limit, %.
        limit: f64,
    },
    /// The model does not describe the points.
    #[error("the model does not fit the response (weighted RMS {rms:.2}, at most {MAX_FIT_RMS})")]
    BadFit {
        /// The fit's weighted RMS.
        rms: f64,
    },
    /// A parameter is out of its physical range.
    #[error("implausible {what}: {value}")]
    OutOfRange {
        /// Which parameter.
        what: String,
        /// Its value.
        value: f64,
    },
    /// The identification stopped before it was complete.
    #[error("the identification stopped early: {0:?}")]
    Stopped(IdentifyStop),
    /// The relay did not oscillate (or measured nothing).
    #[error("the relay experiment measured no limit cycle")]
    NoRelayCycle,
    /// The relay's period disagrees with the model's phase crossover.
    #[error("the relay's period {relay_s:.5} s disagrees with the model's phase crossover {model_s:.5} s")]
    RelayDisagrees {
        /// Tu from the relay, s.
        relay_s: f64,
        /// The period of the model's −180° crossover, s.
        model_s: f64,
    },
}

/// Everything found for one axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Identification {
    /// 0 = X, 1 = Y.
    pub axis: usize,
    /// The measured response.
    pub points: Vec<ResponsePoint>,
    /// The fitted model, if one could be fitted.
    pub model: Option<ModelFit>,
    /// The relay experiment, if it ran.
    pub relay: Option<RelayMeasurement>,
    /// Ultimate gain from the relay, duty per µm.
    pub ultimate_gain: Option<Estimate>,
    /// Ultimate period from the relay, s.
    pub ultimate_period_s: Option<Estimate>,
    /// Where the ultimate point comes from.
    pub ultimate_from: UltimateSource,
    /// Ziegler–Nichols' PI (reported, not applied).
    pub zn_pi: Option<PiConfig>,
    /// The PI tempered for no overshoot (applied).
    pub pi: Option<PiConfig>,
    /// Why the result must not be applied (empty: plausible).
    pub problems: Vec<Problem>,
    /// What is worth knowing but does not keep the result from being applied.
    pub notes: Vec<Problem>,
}

/// Where an identification's ultimate point (Ku, Tu) comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UltimateSource {
    /// The relay experiment's limit cycle.
    Relay,
    /// The fitted model's −180° crossover (the relay did not oscillate there).
    Model,
}

impl Identification {
    /// Whether the result may be applied.
    pub fn plausible(&self) -> bool {
        self.problems.is_empty() && self.model.is_some() && self.pi.is_some()
    }
}

/// Analyses what the activity measured on one axis: fits the model (`delay` the loop's
/// delay, given or fitted; `tick_s` the tick period, the loop's own delay for the model's
/// phase crossover), derives the PI gains from the relay and checks plausibility.
pub fn analyse(
    axis: usize,
    points: &[ResponsePoint],
    relay: Option<RelayMeasurement>,
    delay: Delay,
    tick_s: f64,
) -> Identification {
    let mut problems = Vec::new();
    let model = match fit_model(points, delay) {
        Ok(m) => Some(m),
        Err(e) => {
            problems.push(Problem::Fit(e));
            None
        }
    };
    if let Some(m) = &model {
        let lo = points
            .iter()
            .map(|p| p.frequency_hz)
            .fold(f64::INFINITY, f64::min);
        let hi = points.iter().map(|p| p.frequency_hz).fold(0.0, f64::max);
        if m.damping_ratio.value >= MAX_DAMPING {
            problems.push(Problem::NoLightMode {
                damping: m.damping_ratio.value,
            });
        }
        if !(m.frequency_hz.value > lo * 1.05 && m.frequency_hz.value < hi / 1.05) {
            problems.push(Problem::OutsideBand {
                frequency_hz: m.frequency_hz.value,
                lo_hz: lo,
                hi_hz: hi,
            });
        }
        for (what, e, limit) in [
            ("mode frequency", m.frequency_hz, MAX_FREQUENCY_REL_SIGMA),
            ("damping ratio", m.damping_ratio, MAX_DAMPING_REL_SIGMA),
        ] {
            let rel = e.relative();
            if rel.is_nan() || rel > limit {
                problems.push(Problem::Uncertain {
                    what: what.into(),
                    relative: 100.0 * rel,
                    limit: 100.0 * limit,
                });
            }
        }
        if m.rms.is_nan() || m.rms > MAX_FIT_RMS {
            problems.push(Problem::BadFit { rms: m.rms });
        }
        if !(m.gain_um_per_duty.value > 0.0 && m.gain_um_per_duty.value < 1e4) {
            problems.push(Problem::OutOfRange {
                what: "gain (µm per duty)".into(),
                value: m.gain_um_per_duty.value,
            });
        }
        if !(m.driver_lag_s.value >= 0.0 && m.driver_lag_s.value <= MAX_LAG_S) {
            problems.push(Problem::OutOfRange {
                what: "driver lag (s)".into(),
                value: m.driver_lag_s.value,
            });
        }
    }
    // The ultimate point: the relay's where it oscillated at the model's phase crossover;
    // otherwise the model's own (a describing function assumes the plant filters the relay's
    // harmonics away, which a well damped mode behind a long lag does not: the relay then
    // chatters at a few ticks' period).
    let measured = relay.as_ref().and_then(ultimate_from_relay);
    let predicted = model.as_ref().and_then(|m| m.ultimate(1.5 * tick_s));
    let mut notes = Vec::new();
    let mut source = UltimateSource::Relay;
    let ultimate = match (measured, predicted) {
        (Some((ku, tu)), Some((ku_m, tu_m))) => {
            let ratio = tu.value / tu_m;
            if ratio > 1.0 - RELAY_PERIOD_TOLERANCE && ratio < 1.0 + RELAY_PERIOD_TOLERANCE {
                Some((ku, tu))
            } else {
                notes.push(Problem::RelayDisagrees {
                    relay_s: tu.value,
                    model_s: tu_m,
                });
                source = UltimateSource::Model;
                Some((
                    Estimate {
                        value: ku_m,
                        sigma: f64::NAN,
                    },
                    Estimate {
                        value: tu_m,
                        sigma: f64::NAN,
                    },
                ))
            }
        }
        (Some(u), None) => Some(u),
        (None, Some((ku_m, tu_m))) => {
            if relay.is_some() {
                notes.push(Problem::NoRelayCycle);
            }
            source = UltimateSource::Model;
            Some((
                Estimate {
                    value: ku_m,
                    sigma: f64::NAN,
                },
                Estimate {
                    value: tu_m,
                    sigma: f64::NAN,
                },
            ))
        }
        (None, None) => {
            problems.push(Problem::NoRelayCycle);
            None
        }
    };
    let (zn_pi, pi) = match ultimate {
        Some((ku, tu)) => (
            Some(ziegler_nichols_pi(ku.value, tu.value)),
            Some(tempered_pi(ku.value, tu.value)),
        ),
        None => (None, None),
    };
    if let Some(p) = &pi {
        if p.validate().is_err() {
            problems.push(Problem::OutOfRange {
                what: "PI gains".into(),
                value: p.kp_duty_per_um,
            });
        }
    }
    Identification {
        axis,
        points: points.to_vec(),
        model,
        relay,
        ultimate_gain: ultimate.map(|u| u.0),
        ultimate_period_s: ultimate.map(|u| u.1),
        ultimate_from: source,
        zn_pi,
        pi,
        problems,
        notes,
    }
}

/// What an identification handed out, collected from the stage's events in order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Capture {
    /// The response points per axis.
    pub points: [Vec<ResponsePoint>; AXES],
    /// The relay per axis.
    pub relay: [Option<RelayMeasurement>; AXES],
    /// The end: the axes asked for, the operating point and why it stopped early, if it did.
    pub done: Option<(Axes<bool>, Axes<f64>, Option<IdentifyStop>)>,
}

impl Capture {
    /// Takes one event of the stage; `true` when it ends the identification.
    pub fn take(&mut self, event: &StageEvent) -> bool {
        match *event {
            StageEvent::IdentifyPoint { axis, point } if axis < AXES => {
                self.points[axis].push(point);
                false
            }
            StageEvent::IdentifyRelay { axis, relay } if axis < AXES => {
                self.relay[axis] = Some(relay);
                false
            }
            StageEvent::IdentifyDone {
                axes,
                operating_point_um,
                stopped,
            } => {
                self.done = Some((axes, operating_point_um, stopped));
                true
            }
            _ => false,
        }
    }

    /// Analyses each axis asked for (tick period `tick_s`: the model's delay is fitted, from
    /// half of it, the sample-and-hold's). An identification stopped early is analysed too,
    /// from what it measured, with the stop among its problems.
    pub fn analyse(&self, tick_s: f64) -> Vec<Identification> {
        self.analyse_with(tick_s, Delay::Fitted(0.5 * tick_s))
    }

    /// [`Capture::analyse`] with the delay given or fitted from a guess.
    pub fn analyse_with(&self, tick_s: f64, delay: Delay) -> Vec<Identification> {
        let Some((axes, _, stopped)) = self.done else {
            return Vec::new();
        };
        (0..AXES)
            .filter(|&a| axes[a])
            .map(|a| {
                let mut id = analyse(a, &self.points[a], self.relay[a], delay, tick_s);
                if let Some(why) = stopped {
                    id.problems.insert(0, Problem::Stopped(why));
                }
                id
            })
            .collect()
    }
}

/// A least-squares fit of `x(t) = a + b·t + s·sin(θ) + c·cos(θ)` over a window, from running
/// sums (O(1) per sample, no buffer): the phasor of the sine is `s + j·c`. Offset and drift are
/// fitted so that a window that is not a whole number of periods, or a slow drift of the
/// operating point, does not leak into the phasor.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SineFit {
    /// Σ φφᵀ over the regressors φ = (1, t, sin θ, cos θ), upper triangle row-major.
    m: [f64; 10],
    /// Σ φ·x.
    v: [f64; 4],
    /// Samples.
    n: u32,
}

impl SineFit {
    /// Adds a sample `x` at window time `t_s` and excitation phase `theta`.
    #[inline]
    pub fn add(&mut self, t_s: f64, theta: f64, x: f64) {
        let (s, c) = theta.sin_cos();
        self.add_sc(t_s, s, c, x);
    }

    /// [`SineFit::add`] with `sin θ`, `cos θ` given (so several signals share one sin_cos).
    #[inline]
    pub fn add_sc(&mut self, t_s: f64, s: f64, c: f64, x: f64) {
        let phi = [1.0, t_s, s, c];
        let mut k = 0;
        for i in 0..4 {
            for j in i..4 {
                self.m[k] += phi[i] * phi[j];
                k += 1;
            }
            self.v[i] += phi[i] * x;
        }
        self.n += 1;
    }

    /// Samples added.
    pub fn len(&self) -> u32 {
        self.n
    }

    /// Whether no sample was added.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The phasor `s + j·c` and the RMS of the fit's residual (`None` if singular).
    pub fn phasor(&self, sum_x2: f64) -> Option<(Complex<f64>, f64)> {
        let mut a = Matrix4::zeros();
        let mut k = 0;
        for i in 0..4 {
            for j in i..4 {
                a[(i, j)] = self.m[k];
                a[(j, i)] = self.m[k];
                k += 1;
            }
        }
        let b = Vector4::from_column_slice(&self.v);
        let x = a.cholesky()?.solve(&b);
        // Residual sum of squares: Σx² − xᵀb for the normal equations' solution.
        let rss = (sum_x2 - x.dot(&b)).max(0.0);
        let rms = (rss / f64::from(self.n.max(1))).sqrt();
        Some((Complex::new(x[2], x[3]), rms))
    }
}

/// The phasor of the signal of a [`SineFit`] together with its sum of squares (for the
/// residual), as the activity keeps them.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SignalFit {
    /// The fit.
    pub fit: SineFit,
    /// Σ x².
    pub sum_x2: f64,
}

impl SignalFit {
    /// Adds a sample.
    #[inline]
    pub fn add_sc(&mut self, t_s: f64, s: f64, c: f64, x: f64) {
        self.fit.add_sc(t_s, s, c, x);
        self.sum_x2 += x * x;
    }

    /// The phasor and the residual RMS.
    pub fn phasor(&self) -> Option<(Complex<f64>, f64)> {
        self.fit.phasor(self.sum_x2)
    }
}

#[cfg(test)]
mod tests;
