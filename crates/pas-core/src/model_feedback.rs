//! Feedback linearized by the identified hysteresis model: a PI that acts in position units
//! and whose output passes through the model's inverse ([`crate::hysteresis`]). This module
//! owns its settings ([`ModelFeedbackConfig`], `[stage.model_feedback]`) and the state and
//! math of one axis ([`ModelFeedback`]); the controller ([`crate::controller`]) composes it
//! with the feedforward, the notch and the limiter, and the stage's tick decides where it is
//! in use.
//!
//! # Why
//! The plant's local slope is ~200 µm/duty on the steep ridge of every ascending branch and
//! ~6 µm/duty elsewhere. A PI in duty (`duty = ff + Kp·e + Ki·∫e`) is tuned for the ridge,
//! so on the flat part its integrator has a time constant of ~160 ms, and the duty it holds
//! there (the model's residual at the old point, a few hundredths of duty) is carried into
//! the next move, where on the ridge it is many µm (FINDINGS, "Point-to-point moves"). The
//! gain schedule ([`crate::gain_schedule`]) scales the duty gains by the slope, but only up
//! to 8× and with the integral still held as duty.
//!
//! # The law
//! Per axis and tick, `Γ(state, u)` the model's output at duty `u` from the state it tracks:
//!
//! ```text
//! e   = r − y                                   µm
//! v   = notch(Kp·e + I)                         µm, a position correction
//! y_ff = r_ff                  in pi-pim        the feedforward's position
//! y_ff = Γ(state, u_ff)        otherwise        (u_ff = LFFC + NN, the mode's feedforward)
//! u   : Γ(state, u) + floor·(u − u_ff) = y_ff + v     duty, in [0, 1]
//! I  += Kp/Ti · e · dt                          µm (guarded, below)
//! ```
//!
//! By default ([`ModelFeedbackConfig::feedforward`] false) no mode carries its feedforward
//! here: `u_ff = 0` and `y_ff = Γ(state, 0)` in every mode, as in `pi`, and the integral
//! carries the whole move; with it, the law is as above.
//!
//! `floor` is [`ModelFeedbackConfig::slope_floor_um_per_duty`], `u_ff` the feedforward's
//! duty (in `pi-pim` the model's duty for `r_ff`, `Γ⁻¹(r_ff)`): the regularized inverse
//! ([`regularized_inverse`]) of a model whose slope is never below the floor, so a µm of
//! correction moves the duty by at most `1 / floor`.
//!
//! The loop the PI sees is `Γ_plant ∘ Γ⁻¹ ≈ 1 µm/µm` times the driver's lag and the flexure's
//! mode wherever the stage is on the curve, so one tuning ([`ModelFeedbackConfig::default`])
//! has the same bandwidth on the ridge and on the flat part; and the integrator holds a
//! *position* correction (the model's error, ~0.1–1 µm), which stays right when the next move
//! crosses the curve, instead of a duty that is wrong by 30× on the ridge (without the
//! feedforward, the default, it holds the whole position above `Γ(state, 0)` and the floor's
//! `floor·u`). With the feedforward and `v = 0` the duty is the feedforward's, `u = u_ff`,
//! in every mode. Otherwise `u` is `Γ⁻¹(y_ff + v)`
//! (in `pi-pim` `Γ⁻¹(r_ff + v)`, in the other modes `Γ⁻¹(Γ(u_ff) + v)`) only where the
//! model's slope between `u_ff` and `u` is well above the floor (the ridge, 200 µm/duty
//! against the default floor's 20); on the flat part (~6 µm/duty) the floor dominates and
//! the duty moves by about `v / (slope + floor)`, less than the exact inverse would.
//!
//! # State of the model
//! Where this feedback is in use, the stage advances the model's state with the duty
//! actually written (after the limiter), so the model follows the plant's real input history
//! and `Γ(state, ·)` is the model's prediction of the plant from where it is. (Plain `pi-pim`
//! advances it with the feedforward's duty alone; see [`crate::hysteresis`] for why.)
//!
//! # Anti-windup
//! The inverse saturates at duty 0 and 1 (a position beyond the model's reach), and the
//! limiter clamps. In a saturated tick the correction that was achieved is computed,
//! `v_ach = Γ(state, d) − y_ff` for the duty `d` written (one more evaluation, only in those
//! ticks), and, as the duty PI's two guards do ([`crate::pi`]): the integral is frozen while
//! the error pushes further into the saturation (conditional integration), and it is
//! back-calculated to at most `v_ach` on the saturated side, so that after a long saturation
//! it unwinds from what the plant could do, not from beyond it.
//!
//! # What the breakdown reports
//! Recordings and status keep duty units: `nn` (or `lffc` + `nn`) is the feedforward's duty
//! (in `pi-pim` the model's duty for `r_ff`, `Γ⁻¹(r_ff)`, as without this feedback; 0
//! without the feedforward, the default); the feedback's duty `u − u_ff` is split into
//! `p = Kp·e · (u − u_ff)/v`, the proportional term times the inverse's duty per µm over
//! this tick's correction, and `i`, the rest (the integral's share, and the notch's effect
//! when one is on). Without a feedforward (`u_ff = 0`, `v` the whole position) that ratio
//! would be the mean slope from duty 0: there `p = Kp·e / s`, `s` the regularized model's
//! local secant slope of the last inverse ([`ModelFeedback::split_local`]). So `lffc + nn + p + i` is the
//! duty before the limiter, as in every mode. The position terms themselves are
//! [`ModelFeedback::integral_um`] and `Kp·e`.
//!
//! # Bumpless engage and switch
//! On engage (servo on, a mode switch, or this feedback switched on for the axis), the
//! integral is set so that the first output is the duty last written:
//! `I = Γ(state, d_last) + floor·(d_last − u_ff) − y_ff − Kp·e`, and the notch settles at
//! `v`. Switching back to the
//! duty PI uses its own bumpless engage ([`crate::pi::Pi::engage`]).
//!
//! # Where it is used, and without a model
//! Enabled, in `pi-pim` (and, with [`ModelFeedbackConfig::other_modes`], in `pi`, `pi-lffc`
//! and `pi-nn`) on an axis that holds a model, while the stage holds or moves (idle or a
//! move): trajectories, scans, waves, training, calibration and identification keep the duty
//! PI, whose learned corrections (duty added before the limiter, shifted out of the duty
//! integral) and identified gains are in duty. Without a model it is the plain duty PI, as
//! before. The gain schedule scales the duty PI only; where this feedback is in use it has
//! nothing to scale (the model already makes the loop gain the same everywhere). The two are
//! separate options: the schedule approximates by a bounded scale what this does exactly.
//!
//! # Cost
//! One regularized inverse per axis and tick more than plain `pi-pim`, warm-started at the
//! last tick's solution and secant slope; when the state was last advanced with that duty
//! (not clipped, the state fed the duty written) its output is known and not evaluated again,
//! so holding and slow motion cost one evaluation of the model, and a start that is not known
//! one more; at most [`INVERSE_EVALUATIONS`]. In the other modes, and in every mode
//! without the feedforward (the default: `Γ(state, 0)`, while `pi-pim`'s inverse of the
//! reference is then not computed), one forward evaluation more; in a saturated tick one
//! more for the correction achieved. Measured with the feedforward kept
//! (`cargo bench --bench core -- 'stage_tick_2axis_pi$|stage_tick_2axis_pi_pim'
//! --warm-up-time 1 --measurement-time 3`, load average 6.8–8.5, criterion medians, two axes):
//! `pi-pim` moves 784 ns, with this feedback 2769 ns before the known start, 2026 ns with it
//! (at a 5e-3 µm tolerance; the 1e-3 µm kept was not measured again); `pi` 302–318 ns.
//! Again (`cargo bench --bench core -- 'stage_tick_2axis_pi$|stage_tick_2axis_pi_pim_moves'
//! --warm-up-time 1 --measurement-time 3`, load average 1.4–2.5): `pi` 173 ns, `pi-pim`
//! moves 405 ns, with this feedback and the feedforward kept 986 ns, without it (the default)
//! 431 ns.

use serde::{Deserialize, Serialize};

use crate::hysteresis::{AxisModel, ModelState};

/// Settings of the model-linearized feedback (`[stage.model_feedback]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelFeedbackConfig {
    /// Use the model-linearized PI in `pi-pim` while holding and moving (with a model held).
    pub enabled: bool,
    /// Also in `pi`, `pi-lffc` and `pi-nn`. Measured with the feedforward kept
    /// ([`ModelFeedbackConfig::feedforward`] true; tests/core_ptp.rs, 12 random 1–15 µm moves
    /// at 300 µm/s with ZVD and a swept and fitted model, simulated time): `pi` median settle
    /// 173 → 52 ms, max 234 → 75 ms, one unsettled → none; `pi-lffc` (the default LFFC line)
    /// 209 → 64 ms, 6 unsettled → none, overshoot 3.9 → 1.2 µm; no fault, the duty in [0, 1];
    /// `pi-nn` faulted. Without it (the default) every mode moves as `pi` does.
    pub other_modes: bool,
    /// Keep the mode's feedforward (LFFC, NN, or in `pi-pim` the model's inverse of the
    /// reference) under this feedback: the correction `v` is then made around it (the law
    /// above). `false` (the default): holds and moves under this feedback carry no
    /// feedforward in any mode,
    /// as in `pi` — the duty solves `Γ(state, u) + floor·u = Γ(state, 0) + v`, and the PI's
    /// integral, in µm through the model's inverse, carries the whole move. Trajectories
    /// keep the feedforward either way (they never run this feedback).
    ///
    /// Why one would leave it out: on a fast move the feedforward's duty error on the steep
    /// ridge of the ascending branch (~200 µm/duty) is many µm, and it arrives with the
    /// reference, before the feedback can act; the integral's command instead reaches the
    /// ridge as a low-passed (~3 ms) position, which the model's inverse turns into a duty
    /// whose error the loop sees at the ridge's slope. Measured with `examples/ptp_fast.rs`
    /// (20 random 1–15 µm moves, the derived profile of 3050 µm/s, ZVD, the notch on, watched
    /// 300 ms, seed 7; `pi-nn` after 60 s of training): with the feedforward `pi-lffc`,
    /// `pi-nn` and `pi-pim` fault (encoder overspeed) and at 1000 µm/s still do, at 300 µm/s
    /// `pi-nn` settles in a 43 ms median with 23 counts of overshoot; without it every mode
    /// settles as `pi` does: median 29 ms, p90 38 ms, overshoot 1.2 counts on a 1 ms mean,
    /// no fault (seeds 1–4: medians 27–30 ms, max 47–117 ms, 1.0–1.1 counts; since the fit's
    /// ridge is scaled by each cell's exercise, [`crate::hysteresis`], the long tails are gone:
    /// seeds 1–4 and 7, all four modes, medians 26.5–29.4 ms, max 37.6–49.8 ms; with the
    /// fit's 16-step grid, [`crate::hysteresis::FitConfig`], 26.1–29.7 / 34.9–45.5 ms). At 300 µm/s
    /// in `pi-pim` (no notch) the feedforward kept: median 53 ms, 1.98 counts, peak true
    /// speed 2.3 mm/s; left out: 52 ms, 1.18 counts, 1.25 mm/s. So it is left out by
    /// default. In `pi-pim` the model's inverse of the reference is then not computed while
    /// this feedback runs (with [`StateInput::Written`]).
    pub feedforward: bool,
    /// Proportional gain, µm of correction per µm of error.
    pub kp: f64,
    /// Integral time, s.
    pub ti_s: f64,
    /// The least slope the inverse assumes, µm per duty: the correction passes through the
    /// inverse of `Γ(u) + slope_floor·(u − u_ff)` (see the [module docs](self)), so a µm of
    /// correction never moves the duty by more than `1 / slope_floor`.
    pub slope_floor_um_per_duty: f64,
    /// What advances the model's state in `pi-pim` where this feedback is used.
    pub state_input: StateInput,
}

/// What advances the model's state in `pi-pim` where the model-linearized feedback is used
/// (in the other modes it is always the duty written).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StateInput {
    /// The duty written (after the limiter): the plant's real input history.
    Written,
    /// The feedforward's duty `Γ⁻¹(r_ff)`, as plain `pi-pim` does.
    Feedforward,
}

/// Default proportional gain, µm per µm (see [`ModelFeedbackConfig::default`]).
pub const DEFAULT_KP: f64 = 0.3;
/// Default integral time, s (see [`ModelFeedbackConfig::default`]).
pub const DEFAULT_TI_S: f64 = 1.0e-3;
/// Default least slope of the inverse, µm per duty (see [`ModelFeedbackConfig::default`]).
pub const DEFAULT_SLOPE_FLOOR_UM_PER_DUTY: f64 = 20.0;
/// Most evaluations of the model per regularized inverse ([`regularized_inverse`]).
pub const INVERSE_EVALUATIONS: usize = 16;
/// Tolerance of the regularized inverse, µm (a sixtieth of an encoder count).
pub const INVERSE_TOLERANCE_UM: f64 = 1e-3;

impl Default for ModelFeedbackConfig {
    /// Off. Gains for a loop of ~1 µm/µm through the driver's lag (1.25 ms) and the 600 Hz,
    /// ζ 0.05 mode: at 600 Hz the lag leaves 0.21 and the mode's peak adds 10×, so `Kp`
    /// must stay well below 0.5 without a notch; the integral sets the bandwidth.
    fn default() -> Self {
        ModelFeedbackConfig {
            enabled: false,
            other_modes: false,
            feedforward: false,
            kp: DEFAULT_KP,
            ti_s: DEFAULT_TI_S,
            slope_floor_um_per_duty: DEFAULT_SLOPE_FLOOR_UM_PER_DUTY,
            state_input: StateInput::Written,
        }
    }
}

/// Why a [`ModelFeedbackConfig`] was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelFeedbackError {
    /// Kp must be finite and ≥ 0.
    #[error("model_feedback.kp must be finite and >= 0 (µm per µm), got {0}")]
    Kp(f64),
    /// Ti must be finite and > 0.
    #[error("model_feedback.ti_s must be finite and > 0, got {0}")]
    Ti(f64),
    /// The slope floor must be finite and > 0.
    #[error("model_feedback.slope_floor_um_per_duty must be finite and > 0, got {0}")]
    SlopeFloor(f64),
}

impl ModelFeedbackConfig {
    /// Checks the gains.
    pub fn validate(&self) -> Result<(), ModelFeedbackError> {
        if !(self.kp.is_finite() && self.kp >= 0.0) {
            return Err(ModelFeedbackError::Kp(self.kp));
        }
        if !(self.ti_s.is_finite() && self.ti_s > 0.0) {
            return Err(ModelFeedbackError::Ti(self.ti_s));
        }
        let f = self.slope_floor_um_per_duty;
        if !(f.is_finite() && f > 0.0) {
            return Err(ModelFeedbackError::SlopeFloor(f));
        }
        Ok(())
    }

    /// Integral gain, µm per (µm·s).
    pub fn ki_per_s(&self) -> f64 {
        self.kp / self.ti_s
    }
}

/// The position terms of one update, µm.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Correction {
    /// `Kp · e`.
    pub p_um: f64,
    /// The integral.
    pub i_um: f64,
}

impl Correction {
    /// `p + i`.
    pub fn total_um(&self) -> f64 {
        self.p_um + self.i_um
    }
}

/// Below this correction, µm, the breakdown's duty per µm is not recomputed: the inverse
/// lands within [`INVERSE_TOLERANCE_UM`] of its target, so for a correction near that the
/// ratio of feedback duty to correction is the inverse's error, not its slope.
const MIN_SPLIT_UM: f64 = 10.0 * INVERSE_TOLERANCE_UM;

/// The duty `u` in `[0, 1]` at which `Γ(state, u) + floor·(u − origin)` is `target_um`
/// (an end of the range if it is beyond reach), `Γ` the model's output from `state` (not
/// advanced); the search starts at `guess` with the slope `slope_guess` (µm per duty), and
/// `guess_output_um`, if given, is `Γ(state, guess)` (not evaluated again).
/// Returns the duty, the secant slope of the last step (the next tick's `slope_guess`) and
/// `Γ(state, u)` at the duty returned (NaN if not evaluated).
///
/// The function is strictly increasing (the model's slope is ≥ 0, the floor's > 0), so a
/// bracket and regula falsi (the Illinois variant) converge; the first step is Newton's with
/// the slope guess. Evaluations of the model: none for the start when its output is given
/// (the caller passes the last tick's solution and its output: a state advanced with a duty
/// `u` has the same output at `u` as before, the plays are where `u` put them), so one when
/// holding (the target moved by the encoder's noise) or on slow motion (the Newton step lands
/// within [`INVERSE_TOLERANCE_UM`]); one more without the known output; at most
/// [`INVERSE_EVALUATIONS`].
#[allow(clippy::too_many_arguments)]
pub fn regularized_inverse(
    model: &AxisModel,
    state: &ModelState,
    target_um: f64,
    origin: f64,
    floor: f64,
    guess: f64,
    guess_output_um: Option<f64>,
    slope_guess: f64,
) -> (f64, f64, f64) {
    let f = |u: f64| model.output(state, u) + floor * (u - origin) - target_um;
    let mut u = if guess.is_finite() {
        guess.clamp(0.0, 1.0)
    } else {
        0.5
    };
    let mut slope = if slope_guess.is_finite() && slope_guess >= floor {
        slope_guess
    } else {
        floor
    };
    if !target_um.is_finite() || !state.started() {
        return (u, slope, f64::NAN);
    }
    // Γ(state, u) from the residual at u.
    let output = |u: f64, fu: f64| fu + target_um - floor * (u - origin);
    let mut fu = match guess_output_um {
        Some(y) if y.is_finite() && guess.is_finite() && guess == u => {
            y + floor * (u - origin) - target_um
        }
        _ => f(u),
    };
    // Bracket [lo, hi] with f(lo) < 0 < f(hi), found by Newton steps from the guess.
    let (mut lo, mut flo, mut hi, mut fhi) = (0.0, f64::NAN, 1.0, f64::NAN);
    let mut evaluations = 1;
    loop {
        if fu.abs() <= INVERSE_TOLERANCE_UM {
            return (u, slope, output(u, fu));
        }
        if fu < 0.0 {
            (lo, flo) = (u, fu);
        } else {
            (hi, fhi) = (u, fu);
        }
        if !flo.is_nan() && !fhi.is_nan() {
            break;
        }
        if evaluations >= INVERSE_EVALUATIONS {
            return (u, slope, output(u, fu));
        }
        // Beyond the range's end: saturated there.
        if (fu < 0.0 && u >= 1.0) || (fu > 0.0 && u <= 0.0) {
            return (u, slope, output(u, fu));
        }
        let next = (u - fu / slope).clamp(0.0, 1.0);
        let fnext = f(next);
        evaluations += 1;
        if next != u {
            let s = (fnext - fu) / (next - u);
            if s.is_finite() && s >= floor {
                slope = s;
            }
        }
        u = next;
        fu = fnext;
    }
    // Illinois: regula falsi, halving the weight of an end kept twice.
    let mut side = 0i8;
    while evaluations < INVERSE_EVALUATIONS {
        u = (lo * fhi - hi * flo) / (fhi - flo);
        if !(u > lo && u < hi) {
            u = 0.5 * (lo + hi);
        }
        fu = f(u);
        evaluations += 1;
        if fu.abs() <= INVERSE_TOLERANCE_UM {
            break;
        }
        if fu < 0.0 {
            (lo, flo) = (u, fu);
            if side == -1 {
                fhi *= 0.5;
            }
            side = -1;
        } else {
            (hi, fhi) = (u, fu);
            if side == 1 {
                flo *= 0.5;
            }
            side = 1;
        }
    }
    (u, slope, output(u, fu))
}

/// The model-linearized PI of one axis. See the [module docs](self).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelFeedback {
    integral_um: f64,
    /// The inverse's duty per µm over the last correction large enough to measure it (the
    /// breakdown's split).
    duty_per_um: f64,
    /// The secant slope of the last regularized inverse, µm per duty (its next guess).
    slope_um_per_duty: f64,
    /// The last regularized inverse's duty and the model's output there, µm.
    solved: Option<(f64, f64)>,
}

impl Default for ModelFeedback {
    fn default() -> Self {
        ModelFeedback {
            integral_um: 0.0,
            duty_per_um: 0.0,
            slope_um_per_duty: 0.0,
            solved: None,
        }
    }
}

/// How a tick's output met the duty limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Saturation {
    /// Not saturated.
    None,
    /// Clipped at the top; the correction achieved, µm.
    High(f64),
    /// Clipped at the bottom; the correction achieved, µm.
    Low(f64),
}

impl ModelFeedback {
    /// The integral, µm.
    pub fn integral_um(&self) -> f64 {
        self.integral_um
    }

    /// Clears the integral.
    pub fn reset(&mut self) {
        self.integral_um = 0.0;
    }

    /// Bumpless engage: the integral such that the correction for `error_um` moves the
    /// regularized model from the feedforward's position `y_ff_um` (at its duty `ff_duty`)
    /// to its output at the duty last written, `last_duty`. Returns the correction, µm
    /// (where the notch settles).
    #[allow(clippy::too_many_arguments)]
    pub fn engage(
        &mut self,
        cfg: &ModelFeedbackConfig,
        model: &AxisModel,
        state: &ModelState,
        y_ff_um: f64,
        ff_duty: f64,
        error_um: f64,
        last_duty: f64,
    ) -> f64 {
        let y = if state.started() {
            model.output(state, last_duty)
        } else {
            model.output(&model.state_at(last_duty), last_duty)
        } + cfg.slope_floor_um_per_duty * (last_duty - ff_duty);
        let i = y - y_ff_um - cfg.kp * error_um;
        self.integral_um = if i.is_finite() { i } else { 0.0 };
        self.duty_per_um = 0.0;
        self.slope_um_per_duty = 0.0;
        self.solved = None;
        cfg.kp * error_um + self.integral_um
    }

    /// The duty at which the regularized model (origin `ff_duty`) outputs `target_um`
    /// ([`regularized_inverse`], warm-started at `guess` and the last slope).
    #[inline]
    pub fn inverse(
        &mut self,
        cfg: &ModelFeedbackConfig,
        model: &AxisModel,
        state: &ModelState,
        target_um: f64,
        ff_duty: f64,
        guess: f64,
    ) -> f64 {
        // The last solution, if the state was last advanced with it: its output is known.
        let (guess, known) = match self.solved {
            Some((u, y)) if state.last_input() == Some(u) => (u, Some(y)),
            _ => (guess, None),
        };
        let (u, slope, y) = regularized_inverse(
            model,
            state,
            target_um,
            ff_duty,
            cfg.slope_floor_um_per_duty,
            guess,
            known,
            self.slope_um_per_duty,
        );
        self.slope_um_per_duty = slope;
        self.solved = y.is_finite().then_some((u, y));
        u
    }

    /// The position terms for `error_um` before this tick's integration.
    #[inline]
    pub fn correction(&self, cfg: &ModelFeedbackConfig, error_um: f64) -> Correction {
        Correction {
            p_um: cfg.kp * error_um,
            i_um: self.integral_um,
        }
    }

    /// Integrates `error_um` over `dt_s` with the anti-windup of the [module docs](self):
    /// frozen while saturated and the error pushes further out, back-calculated to the
    /// correction achieved on the saturated side.
    #[inline]
    pub fn integrate(
        &mut self,
        cfg: &ModelFeedbackConfig,
        error_um: f64,
        dt_s: f64,
        saturation: Saturation,
    ) {
        let pushing_out = match saturation {
            Saturation::None => false,
            Saturation::High(_) => error_um > 0.0,
            Saturation::Low(_) => error_um < 0.0,
        };
        if !pushing_out {
            self.integral_um += cfg.ki_per_s() * error_um * dt_s;
        }
        match saturation {
            Saturation::High(achieved) if self.integral_um > achieved => {
                self.integral_um = achieved;
            }
            Saturation::Low(achieved) if self.integral_um < achieved => {
                self.integral_um = achieved;
            }
            _ => {}
        }
        if !self.integral_um.is_finite() {
            self.integral_um = 0.0;
        }
    }

    /// The breakdown's duty terms `(p, i)` of a feedback duty `feedback_duty` (`u − u_ff`)
    /// that realizes the correction `correction_um` (after the notch), `c` the position terms:
    /// `p = c.p_um · duty per µm`, `i` the rest (see the [module docs](self)).
    #[inline]
    pub fn split(&mut self, c: Correction, correction_um: f64, feedback_duty: f64) -> (f64, f64) {
        if correction_um.abs() >= MIN_SPLIT_UM {
            let r = feedback_duty / correction_um;
            if r.is_finite() && r >= 0.0 {
                self.duty_per_um = r;
            }
        }
        let p = c.p_um * self.duty_per_um;
        (p, feedback_duty - p)
    }

    /// [`ModelFeedback::split`] without a feedforward (its duty 0, the correction the whole
    /// position): the proportional term's duty at the local slope of the regularized model,
    /// the last inverse's secant (`p = c.p_um / slope`, 0 before one is known), `i` the
    /// rest. The ratio of the whole duty to the whole correction would be the mean slope
    /// from duty 0, several times the local one's inverse on the ridge.
    #[inline]
    pub fn split_local(&self, c: Correction, feedback_duty: f64) -> (f64, f64) {
        let s = self.slope_um_per_duty;
        let p = if s.is_finite() && s > 0.0 {
            c.p_um / s
        } else {
            0.0
        };
        (p, feedback_duty - p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A model with a flat part (5 µm/duty) and a steep cell (200 µm/duty over 0.1 duty)
    /// on its diagonal, the shape of this stage's loop.
    fn model() -> AxisModel {
        let grid = 10;
        let mut w = vec![0.0; crate::hysteresis::cell_count(grid)];
        // Cell order: radius 0 first, centres u_min + (q + ½)·h; the eighth is 0.7–0.8.
        w[7] = 195.0;
        AxisModel::new(0.0, 0.1, grid, 0.0, 5.0, &w).unwrap()
    }

    /// The state of [`model`] come up from rest at 0.5 to 0.74: on its steep cell.
    fn on_the_steep_cell(m: &AxisModel) -> ModelState {
        let mut s = m.state_at(0.5);
        m.observe(&mut s, 0.74);
        s
    }

    #[test]
    fn the_defaults_are_valid_and_bad_gains_are_refused() {
        let cfg = ModelFeedbackConfig::default();
        assert!(!cfg.enabled);
        assert!(cfg.validate().is_ok());
        for (kp, ti) in [
            (-0.1, 1e-3),
            (f64::NAN, 1e-3),
            (0.3, 0.0),
            (0.3, f64::INFINITY),
        ] {
            let c = ModelFeedbackConfig {
                kp,
                ti_s: ti,
                ..cfg
            };
            let err = c.validate().unwrap_err().to_string();
            assert!(err.contains("model_feedback."), "{err}");
        }
        assert!((cfg.ki_per_s() - DEFAULT_KP / DEFAULT_TI_S).abs() < 1e-9);
    }

    #[test]
    fn engage_reproduces_the_last_duty() {
        let m = model();
        let cfg = ModelFeedbackConfig::default();
        let s = on_the_steep_cell(&m);
        let mut fb = ModelFeedback::default();
        let y_ff = 4.2;
        let u_ff = 0.6;
        let v = fb.engage(&cfg, &m, &s, y_ff, u_ff, 0.3, 0.74);
        let u = fb.inverse(&cfg, &m, &s, y_ff + v, u_ff, 0.5);
        assert!((u - 0.74).abs() < 1e-4, "{u}");
        assert_eq!(fb.correction(&cfg, 0.3).total_um(), v);
    }

    #[test]
    fn the_integral_is_frozen_and_back_calculated_when_saturated() {
        let cfg = ModelFeedbackConfig::default();
        let mut fb = ModelFeedback::default();
        fb.integrate(&cfg, 1.0, 1e-4, Saturation::None);
        let step = cfg.ki_per_s() * 1e-4;
        assert!((fb.integral_um() - step).abs() < 1e-12);
        // Saturated high with the error pushing up: frozen.
        fb.integrate(&cfg, 1.0, 1e-4, Saturation::High(10.0));
        assert!((fb.integral_um() - step).abs() < 1e-12);
        // Pulling back: integrates.
        fb.integrate(&cfg, -1.0, 1e-4, Saturation::High(10.0));
        assert!(fb.integral_um().abs() < 1e-12);
        // Back-calculated to what was achieved.
        fb.integral_um = 5.0;
        fb.integrate(&cfg, 1.0, 1e-4, Saturation::High(2.0));
        assert_eq!(fb.integral_um(), 2.0);
        fb.integral_um = -5.0;
        fb.integrate(&cfg, -1.0, 1e-4, Saturation::Low(-2.0));
        assert_eq!(fb.integral_um(), -2.0);
        fb.integral_um = f64::NAN;
        fb.integrate(&cfg, 0.0, 1e-4, Saturation::None);
        assert_eq!(fb.integral_um(), 0.0);
    }

    #[test]
    fn the_regularized_inverse_solves_within_tolerance_and_saturates_at_the_ends() {
        let m = model();
        let mut s = m.state_at(0.5);
        m.observe(&mut s, 0.6);
        let (origin, floor) = (0.6, 20.0);
        let g = |u: f64| m.output(&s, u) + floor * (u - origin);
        let mut last = 0.0;
        for k in 0..=40 {
            // Across the flat part and the steep cell.
            let target = g(0.0) + (g(1.0) - g(0.0)) * k as f64 / 40.0;
            let (u, _, y) = regularized_inverse(&m, &s, target, origin, floor, 0.6, None, 0.0);
            assert!((g(u) - target).abs() <= INVERSE_TOLERANCE_UM, "{k}: {u}");
            assert!((y - m.output(&s, u)).abs() < 1e-9);
            assert!(u >= last - 1e-9, "monotone");
            last = u;
            // Started at the answer with its output known: the same answer.
            let (u2, _, _) = regularized_inverse(&m, &s, target, origin, floor, u, Some(y), 30.0);
            assert!((u2 - u).abs() < 1e-6, "{u2} vs {u}");
        }
        let (u, _, _) = regularized_inverse(&m, &s, g(1.0) + 5.0, origin, floor, 0.5, None, 0.0);
        assert_eq!(u, 1.0);
        let (u, _, _) = regularized_inverse(&m, &s, g(0.0) - 5.0, origin, floor, 0.5, None, 0.0);
        assert_eq!(u, 0.0);
        // A correction of 1 µm moves the duty by at most 1 / floor.
        let y0 = g(origin);
        let (u, _, _) = regularized_inverse(&m, &s, y0 + 1.0, origin, floor, 0.6, None, 0.0);
        assert!(u - origin <= 1.0 / floor + 1e-9, "{u}");
    }

    /// Without a feedforward (origin 0, the correction the whole position) the P term's
    /// duty is taken at the local slope of the regularized model (on the steep cell, its
    /// secant plus the floor; within a factor of two), where the whole duty over the whole
    /// correction (the split around a feedforward) gives the mean slope from duty 0, several
    /// times more duty.
    #[test]
    fn without_a_feedforward_the_split_takes_the_local_slope() {
        let m = model();
        let cfg = ModelFeedbackConfig::default();
        let s = on_the_steep_cell(&m);
        let floor = cfg.slope_floor_um_per_duty;
        let target = m.output(&s, 0.75) + floor * 0.75;
        let mut fb = ModelFeedback::default();
        let u = fb.inverse(&cfg, &m, &s, target, 0.0, 0.74);
        assert!((u - 0.75).abs() < 1e-3, "{u}");
        let c = Correction {
            p_um: 0.3,
            i_um: target - 0.3,
        };
        let (p, i) = fb.split_local(c, u);
        assert!((p + i - u).abs() < 1e-12);
        // The regularized model's ascending secant from the state's input to the solution.
        let slope = (m.output(&s, 0.75) - m.output(&s, 0.74)) / 0.01 + floor;
        assert!(slope > 100.0, "on the steep cell: {slope}");
        let local = 0.3 / slope;
        // The last inverse's secant is the local slope only roughly (its last bracket's):
        // measured 131 against 220 µm/duty here.
        assert!((0.5..2.0).contains(&(p / local)), "p {p}, local {local}");
        let (whole, _) = ModelFeedback::default().split(c, target, u);
        assert!(whole > 3.0 * p, "mean slope {whole} against local {p}");
    }

    #[test]
    fn the_split_keeps_the_sum_and_holds_its_ratio_near_zero() {
        let mut fb = ModelFeedback::default();
        let c = Correction {
            p_um: 0.3,
            i_um: 0.1,
        };
        let (p, i) = fb.split(c, 0.4, 0.08);
        assert!((p - 0.06).abs() < 1e-12 && (p + i - 0.08).abs() < 1e-12);
        // A correction too small to measure the ratio keeps the last one.
        let c = Correction {
            p_um: 1e-5,
            i_um: 0.0,
        };
        let (p, i) = fb.split(c, 1e-5, 3e-6);
        assert!((p - 2e-6).abs() < 1e-15 && (p + i - 3e-6).abs() < 1e-15);
        // So does one a few times the inverse's tolerance, whose ratio is the inverse's
        // error (0.005 µm realized by 0.01 duty: 2 duty/µm, not the 0.2 measured above).
        let c = Correction {
            p_um: 5.0 * INVERSE_TOLERANCE_UM,
            i_um: 0.0,
        };
        let (p, _) = fb.split(c, 5.0 * INVERSE_TOLERANCE_UM, 1e-2);
        assert!((p - 0.2 * 5.0 * INVERSE_TOLERANCE_UM).abs() < 1e-15, "{p}");
    }
}
