//! The NN training of section 3 as a tick-driven state machine.
//!
//! [`Trainer`] schedules what the stage does while training and learns from what it measures;
//! the stage runs the actual controllers. Every tick the stage calls
//! [`Trainer::tick`] with the measured position and the current turning values, and gets a
//! [`TrainStep`]: the reference per axis and the phase per axis —
//! [`TrainPhase::Approach`] (servo to `reference_um` with PI, mode `pi`) or
//! [`TrainPhase::Step`] (apply LFFC + NN open loop for `reference_um`, mode `lffc-nn`, the
//! configuration of Fig. 6). The trainer never allocates in a tick.
//!
//! # One repetition
//! For a training pair `(ref, TV)` (per axis) a repetition is:
//! 1. **Pre-approach** (optional, [`TrainConfig::pre_approach`]): servo to a point on the
//!    reference's side of `TV`, so that arriving at `TV` reverses the motion and `TV` really
//!    is the turning value the network is told about (the paper's pair names a turning value;
//!    approaching it from the wrong side would make it none).
//! 2. **Approach**: servo to `TV` with PI. Arrival = every training axis within
//!    [`TrainConfig::approach_tolerance_um`] for [`TrainConfig::approach_hold_s`]; after
//!    [`TrainConfig::approach_timeout_s`] the trainer proceeds anyway (and counts it). The
//!    reference steps to `TV` (and to the pre-approach point), or with
//!    [`TrainConfig::approach_ramp_s`] > 0 moves there along a half-cosine of that length
//!    (arrival counts from its end): on the comparison's 400 Hz, ζ 0.02 flexure a step from
//!    the steep part of the hysteresis (y at 10.5 µm, duty 0.77, to 17.7 µm) gave the PI a
//!    0.03 duty proportional kick that rang the mode to an encoder fault within 4 ms (both
//!    NN variants' trainings faulted so after 140–150 s; measured with
//!    `examples/train_study.rs --resonance 400,0.02 --prefit --budgets 150 --set
//!    nn.variant="state"`, fault at 141 s of training; with `--set train.approach_ramp_s=0.1`
//!    the 150 s ran without a fault). Off by default: the paper's figures are trained with
//!    steps. What rang the mode was the PI's feedback on the ridge more than the step: the
//!    notch such a lightly damped mode now gets ([`crate::shaper::NotchConfig::below_damping`])
//!    is on during the approaches too, and with it 300 s trainings with steps (plateau stop
//!    off, seeds 1–4, both NN layouts, `examples/plant_study.rs`) peaked at 2.0–3.8 mm/s true
//!    speed without a fault, where ramps of 0.01–0.1 s without the notch still peaked at
//!    4.0–5.6 mm/s (the encoder's limit is 6.1 mm/s; the default stage's trainings peak at
//!    4.1–4.7 mm/s). So the ramp stays off by default there too; with the notch a 0.025 s ramp
//!    lowers the peaks to 1.3–2.1 mm/s.
//! 3. **Step**: LFFC + NN open loop towards `ref`. With [`TrainConfig::step_ramp_s`] = 0 it is
//!    the paper's pure step; with a ramp the reference moves from `TV` to `ref` along a
//!    half-cosine (the shape of a sine trajectory between two extremes), which does not ring
//!    the flexure's lightly damped mode (a pure step can overshoot by tens of µm and so leave
//!    a different hysteresis state than the pair names). If
//!    [`TrainConfig::ramp_learn_interval_s`] > 0, a BPG update is also made every that many
//!    seconds along the ramp, with the error at the current reference.
//! 4. **Settle** for [`TrainConfig::settle_s`] at `ref`, then measure `e = ref_n − act_n`
//!    (eqs 16–17), make one BPG update ([`Compensator::learn`]).
//!
//! Every BPG update uses the inputs the networks actually saw when they produced the duty
//! being judged ([`Compensator::last_inputs`], the stage's `output` call of the previous tick,
//! whose position this tick's measurement is) and the reference applied then. While the stage
//! servos with PI the trainer feeds the reference to [`Compensator::observe_reference`], so
//! reference turning values ([`crate::compensator::TurningSource`]) follow the whole motion.
//!
//! **Sweeps** ([`TrainConfig::sweep_cycles`], trajectory pairs only): before the final ramp
//! to `ref`, the axis swings between `TV` and the other extreme that many full cycles, one
//! half-cosine ramp per half-cycle — the motion of a sine trajectory — learning along the way.
//!
//! A repetition re-executes the whole sequence (approach, step, settle): repeating only the
//! BPG update on a held step would learn from a plant state that the previous updates have
//! already moved along a minor loop. After [`TrainConfig::repetitions`] repetitions (the paper:
//! 100) the next pair is drawn.
//!
//! # Progress and stopping
//! Every measurement (one BPG update) adds `e²` per axis; every [`TrainConfig::sse_window`]
//! (500, eqs 18–19) measurements a [`TrainProgress`] is reported. Training stops when
//! [`Trainer::request_stop`] was called, when the time budget (tick time, the sum of `dt_s`)
//! is spent, or when the SSE plateaus: [`TrainConfig::plateau_reports`] reports in a row without
//! improving the best *smoothed* SSE by [`TrainConfig::plateau_rel`]. The SSE of one window
//! depends on which pairs fell into it, so the plateau test runs on an exponential moving
//! average of the reports (weight [`PLATEAU_EMA_WEIGHT`] for the newest).
//!
//! # Training pairs
//! - [`PairDistribution::Uniform`] — the paper: `ref` and `TV` independently uniform over the
//!   workspace (pairs closer than [`TrainConfig::min_step_um`] are redrawn).
//! - [`PairDistribution::Trajectory`] — pairs shaped like the sine/circle trajectories users
//!   track: a random centre and amplitude, `TV` one extreme, the pre-approach at the other
//!   extreme (so the hysteresis state is the one a periodic trajectory has), `ref` uniform
//!   between them.
//!
//! The paper draws pairs from a fixed training set; [`TrainConfig::set_size`] > 0 does that
//! (the set is drawn once, up to [`MAX_SET_SIZE`] pairs), 0 draws a fresh pair every time.
//!
//! # Defaults (and why)
//! Measured with `examples/train_study.rs` (circle r = 7.5 µm, 2 Hz, `pi-nn` against `pi` and
//! `pi-lffc` on the simulated stage): the paper's procedure ([`TrainConfig::paper`]) spends
//! almost all its time approaching and gets one measurement per repetition; what works is
//! - trajectory-shaped pairs with a pre-approach at the opposite extreme, so the hysteresis
//!   state is the one periodic motion has;
//! - one repetition per pair (100 re-fit one pair and forget the others), 2 sweep cycles;
//! - half-cosine ramps of 0.25 s (half a period at 2 Hz) with a BPG update every 2 ms along
//!   them (125 measurements per ramp instead of one), immediate updates;
//! - 50 ms settle (≈ 9 time constants of the 600 Hz, ζ = 0.05 mode);
//! - approach: 0.1 µm tolerance (≈ 1.6 encoder counts, above PI jitter) held 5 ms, 1 s
//!   timeout (the PI settles in 0.1–0.2 s);
//! - plateau: 100 reports (≈ 2 min of training) without a 2% gain of the smoothed SSE.
//!
//! With the NN defaults (bias, reference turning values, reversal blend, ε = 0.6), at the
//! time of writing and over three seeds, this gives −53 to −64% maximum error against `pi`
//! after 60 s and −62 to −70% after 300 s of training (RMS −70 to −83%), where `pi-lffc`
//! alone gives −35 to −40%; the paper's procedure gives little over `pi-lffc` in the same
//! time. Annealing of the learning rate and deferred updates (the BPG updates made on a copy
//! of the networks and handed over at the end of each ramp) were tried and did not help there;
//! they were removed.

// Index loops over axes, inputs and nodes mirror the paper's subscripts (eqs 9-19).
#![allow(clippy::needless_range_loop)]

mod config;
#[cfg(test)]
mod tests;

pub use config::{
    PairDistribution, TrainConfig, TrainConfigError, TrainPhase, TrainProgress, TrainStep,
    TrainStopReason, MAX_SET_SIZE, PAPER_REPETITIONS, PAPER_SSE_WINDOW, PLATEAU_EMA_WEIGHT,
};

use crate::compensator::{Compensator, NnVariant};
use crate::lffc::LffcConfig;
use crate::rng::Rng;
use crate::state_nn::{error_scale, SlopeEstimate};
use crate::types::{Axes, Workspace, AXES};
/// One training pair, per axis, µm.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Pair {
    reference_um: Axes<f64>,
    turning_um: Axes<f64>,
    pre_um: Axes<f64>,
}

/// Where in a repetition the trainer is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    PreApproach,
    Approach,
    Ramp,
    Settle,
    Done(TrainStopReason),
}

/// The training state machine (see the module docs).
#[derive(Debug, Clone)]
pub struct Trainer {
    cfg: TrainConfig,
    workspace: Workspace,
    mask: Axes<bool>,
    rng: Rng,
    set: [Pair; MAX_SET_SIZE],
    set_len: usize,
    pair: Pair,
    hold_um: Axes<f64>,
    state: State,
    started: bool,
    /// Time in the current state, s.
    state_s: f64,
    /// Time within tolerance in the current approach, s.
    within_s: f64,
    /// Time since the last ramp update, s.
    since_learn_s: f64,
    repetition: u32,
    /// Where the current approach's reference ramps from, µm per axis
    /// ([`TrainConfig::approach_ramp_s`]).
    approach_from_um: Axes<f64>,
    /// Current ramp: from, to (µm per axis) and ramps left after it.
    seg_from_um: Axes<f64>,
    seg_to_um: Axes<f64>,
    segments_left: u32,
    /// Time budget, s of tick time.
    budget_s: f64,
    last_reference_um: Axes<f64>,
    elapsed_s: f64,
    measurements: u64,
    window_count: u32,
    sse_acc: Axes<f64>,
    best_sse: f64,
    sse_ema: f64,
    reports_without_improvement: u32,
    approach_timeouts: u64,
    stop_requested: bool,
    /// The plant's local slope per axis ([`NnVariant::State`]'s rule, [`crate::state_nn`]).
    slope: Axes<SlopeEstimate>,
    /// The LFFC line's slope per axis, µm per unit duty (the slope estimate's prior).
    lffc_slope_um_per_duty: Axes<f64>,
}

fn half_cosine(s: f64) -> f64 {
    0.5 * (1.0 - (core::f64::consts::PI * s.clamp(0.0, 1.0)).cos())
}

impl Trainer {
    /// A trainer for the axes in `axes_mask` over `workspace` for at most `budget_s` s of
    /// tick time, drawing pairs from `seed`. An invalid configuration is used as given but
    /// clamped where a value would break the schedule (call [`TrainConfig::validate`] first
    /// to refuse it).
    pub fn new(
        cfg: &TrainConfig,
        workspace: &Workspace,
        axes_mask: Axes<bool>,
        budget_s: f64,
        seed: u64,
    ) -> Trainer {
        let mut cfg = *cfg;
        cfg.set_size = cfg.set_size.min(MAX_SET_SIZE);
        cfg.repetitions = cfg.repetitions.max(1);
        cfg.sse_window = cfg.sse_window.max(1);
        let mut t = Trainer {
            cfg,
            workspace: *workspace,
            mask: axes_mask,
            rng: Rng::new(seed),
            set: [Pair::default(); MAX_SET_SIZE],
            set_len: 0,
            pair: Pair::default(),
            hold_um: [0.0; AXES],
            state: State::PreApproach,
            started: false,
            state_s: 0.0,
            within_s: 0.0,
            since_learn_s: 0.0,
            repetition: 0,
            approach_from_um: [0.0; AXES],
            seg_from_um: [0.0; AXES],
            seg_to_um: [0.0; AXES],
            segments_left: 0,
            budget_s: if budget_s.is_finite() {
                budget_s.max(0.0)
            } else {
                0.0
            },
            last_reference_um: [0.0; AXES],
            elapsed_s: 0.0,
            measurements: 0,
            window_count: 0,
            sse_acc: [0.0; AXES],
            best_sse: f64::INFINITY,
            sse_ema: f64::NAN,
            reports_without_improvement: 0,
            approach_timeouts: 0,
            stop_requested: false,
            slope: [SlopeEstimate::default(); AXES],
            lffc_slope_um_per_duty: [f64::NAN; AXES],
        };
        for k in 0..t.cfg.set_size {
            t.set[k] = t.draw_pair();
        }
        t.set_len = t.cfg.set_size;
        t
    }

    /// What the loop did before this tick: `position_um` measured now, `duty` written on the
    /// previous tick, `lffc` the line in use. Feeds the local-slope estimate of the `state`
    /// variant's learning rule (along a ramp, in its direction); call before
    /// [`Trainer::tick`]. No allocation.
    pub fn observe_loop(
        &mut self,
        position_um: Axes<f64>,
        duty: Axes<f64>,
        lffc: &Axes<LffcConfig>,
        dt_s: f64,
    ) {
        for axis in 0..AXES {
            let direction = match self.state {
                State::Ramp => self.seg_to_um[axis] - self.seg_from_um[axis],
                _ => 0.0,
            };
            self.slope[axis].update(position_um[axis], duty[axis], direction, dt_s);
            self.lffc_slope_um_per_duty[axis] = 1.0 / lffc[axis].slope_duty_per_um();
        }
    }

    /// The local slope per axis the `state` rule uses now, µm per unit duty.
    pub fn slope_um_per_duty(&self) -> Axes<f64> {
        [0, 1].map(|a| self.slope[a].slope(self.lffc_slope_um_per_duty[a]))
    }

    /// Asks the trainer to stop; the next tick reports [`TrainStopReason::Requested`].
    pub fn request_stop(&mut self) {
        self.stop_requested = true;
    }

    /// The configuration in use.
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// The axes being trained.
    pub fn axes_mask(&self) -> Axes<bool> {
        self.mask
    }

    /// Measurements (BPG updates) so far.
    pub fn measurements(&self) -> u64 {
        self.measurements
    }

    /// Tick time since training started, s.
    pub fn elapsed_s(&self) -> f64 {
        self.elapsed_s
    }

    /// Approaches given up after the timeout so far.
    pub fn approach_timeouts(&self) -> u64 {
        self.approach_timeouts
    }

    /// Why training ended, once it has.
    pub fn done(&self) -> Option<TrainStopReason> {
        match self.state {
            State::Done(r) => Some(r),
            _ => None,
        }
    }

    fn lo(&self, axis: usize) -> f64 {
        self.workspace.min_um[axis] + self.cfg.margin_um
    }

    fn hi(&self, axis: usize) -> f64 {
        (self.workspace.max_um[axis] - self.cfg.margin_um).max(self.lo(axis))
    }

    fn clamp_ws(&self, axis: usize, v: f64) -> f64 {
        v.clamp(self.workspace.min_um[axis], self.workspace.max_um[axis])
    }

    fn draw_pair(&mut self) -> Pair {
        let mut p = Pair::default();
        for axis in 0..AXES {
            let (lo, hi) = (self.lo(axis), self.hi(axis));
            let (r, tv, pre) = match self.cfg.pairs {
                PairDistribution::Uniform => {
                    let mut r = self.rng.uniform_in(lo, hi);
                    let mut tv = self.rng.uniform_in(lo, hi);
                    // Bounded redraw of pairs too close to teach anything.
                    for _ in 0..16 {
                        if (r - tv).abs() >= self.cfg.min_step_um {
                            break;
                        }
                        r = self.rng.uniform_in(lo, hi);
                        tv = self.rng.uniform_in(lo, hi);
                    }
                    let dir = if r >= tv { 1.0 } else { -1.0 };
                    let pre = tv + dir * self.cfg.pre_approach_um.min((r - tv).abs());
                    (r, tv, pre)
                }
                PairDistribution::Trajectory => {
                    let half = 0.5 * (hi - lo);
                    let a_max = self.cfg.max_amplitude_um.min(half);
                    let a_min = self.cfg.min_amplitude_um.min(a_max);
                    let a = self.rng.uniform_in(a_min, a_max);
                    let c = self.rng.uniform_in(lo + a, hi - a);
                    let up = self.rng.uniform() < 0.5;
                    let (tv, other) = if up { (c + a, c - a) } else { (c - a, c + a) };
                    let r = self.rng.uniform_in(c - a, c + a);
                    (r, tv, other)
                }
            };
            p.reference_um[axis] = self.clamp_ws(axis, r);
            p.turning_um[axis] = self.clamp_ws(axis, tv);
            p.pre_um[axis] = self.clamp_ws(axis, pre);
        }
        p
    }

    fn next_pair(&mut self) -> Pair {
        if self.set_len > 0 {
            let k = self.rng.below(self.set_len as u64) as usize;
            self.set[k]
        } else {
            self.draw_pair()
        }
    }

    fn enter(&mut self, state: State) {
        if matches!(state, State::PreApproach | State::Approach) {
            self.approach_from_um = self.last_reference_um;
        }
        self.state = state;
        self.state_s = 0.0;
        self.within_s = 0.0;
        self.since_learn_s = 0.0;
    }

    fn begin_repetition(&mut self) {
        if self.cfg.pre_approach {
            self.enter(State::PreApproach);
        } else {
            self.enter(State::Approach);
        }
    }

    /// Starts the ramps of a repetition at `TV`.
    fn begin_ramps(&mut self) {
        let sweeps = match self.cfg.pairs {
            PairDistribution::Trajectory => self.cfg.sweep_cycles,
            PairDistribution::Uniform => 0,
        };
        self.seg_from_um = self.pair.turning_um;
        if sweeps > 0 {
            self.seg_to_um = self.pair.pre_um;
            self.segments_left = 2 * sweeps;
        } else {
            self.seg_to_um = self.pair.reference_um;
            self.segments_left = 0;
        }
        self.enter(State::Ramp);
    }

    /// Moves to the next ramp of the sweep (the last one ends at `ref`).
    fn next_ramp(&mut self) {
        self.segments_left -= 1;
        self.seg_from_um = self.seg_to_um;
        self.seg_to_um = if self.segments_left == 0 {
            self.pair.reference_um
        } else if self.segments_left & 1 == 0 {
            self.pair.pre_um
        } else {
            self.pair.turning_um
        };
        self.enter(State::Ramp);
    }

    /// Reference and phase the current state asks for.
    fn command(&self) -> (Axes<f64>, Axes<TrainPhase>) {
        let mut r = self.hold_um;
        let mut ph = [TrainPhase::Approach; AXES];
        for axis in 0..AXES {
            if !self.mask[axis] {
                continue;
            }
            let p = &self.pair;
            let approach = |target: f64| {
                let ramp_s = self.cfg.approach_ramp_s;
                if ramp_s > 0.0 {
                    let from = self.approach_from_um[axis];
                    from + half_cosine(self.state_s / ramp_s) * (target - from)
                } else {
                    target
                }
            };
            r[axis] = match self.state {
                State::PreApproach => approach(p.pre_um[axis]),
                State::Approach => approach(p.turning_um[axis]),
                State::Ramp => {
                    ph[axis] = TrainPhase::Step;
                    let s = if self.cfg.step_ramp_s > 0.0 {
                        half_cosine(self.state_s / self.cfg.step_ramp_s)
                    } else {
                        1.0
                    };
                    self.seg_from_um[axis] + s * (self.seg_to_um[axis] - self.seg_from_um[axis])
                }
                State::Settle => {
                    ph[axis] = TrainPhase::Step;
                    p.reference_um[axis]
                }
                State::Done(_) => self.last_reference_um[axis],
            };
        }
        (r, ph)
    }

    /// One measurement: BPG on the trained axes with `e = ref_n − act_n` for the reference
    /// that was applied, SSE bookkeeping. Returns a progress report when a window completes.
    fn measure(
        &mut self,
        reference_um: Axes<f64>,
        position_um: Axes<f64>,
        turning_n: Axes<f64>,
        comp: &mut Compensator,
    ) -> Option<TrainProgress> {
        let mut ref_n = [0.0; AXES];
        let mut e = [0.0; AXES];
        let mut ok = self.mask;
        for axis in 0..AXES {
            ref_n[axis] = self.workspace.normalize(axis, reference_um[axis]);
            e[axis] = ref_n[axis] - self.workspace.normalize(axis, position_um[axis]);
            ok[axis] &= e[axis].is_finite();
        }
        // Learn at the inputs the networks saw when they produced the duty being judged: the
        // stage's last `output` call (its turning values may be the reference's own).
        let inputs = comp.last_inputs();
        for axis in 0..AXES {
            ok[axis] &= (inputs.reference_n[axis] - ref_n[axis]).abs() < 1e-9;
        }
        let _ = turning_n;
        if self.cfg.learn {
            let lr = comp.config().learning_rate;
            let mut e_learn = e;
            if comp.config().variant == NnVariant::State {
                // The duty the output lacks: the error over the local slope (crate::state_nn).
                let slope = self.slope_um_per_duty();
                for axis in 0..AXES {
                    let span = self.workspace.max_um[axis] - self.workspace.min_um[axis];
                    e_learn[axis] *= error_scale(span, slope[axis]);
                }
            }
            comp.learn_inputs(&inputs, e_learn, ok, lr);
        }
        for axis in 0..AXES {
            if ok[axis] {
                self.sse_acc[axis] += e[axis] * e[axis];
            }
        }
        self.measurements += 1;
        self.window_count += 1;
        if self.window_count < self.cfg.sse_window {
            return None;
        }
        let report = TrainProgress {
            sse: self.sse_acc,
            measurements: self.measurements,
            elapsed_s: self.elapsed_s,
        };
        let total: f64 = self.sse_acc.iter().sum();
        self.sse_ema = if self.sse_ema.is_finite() {
            self.sse_ema + PLATEAU_EMA_WEIGHT * (total - self.sse_ema)
        } else {
            total
        };
        if self.sse_ema < self.best_sse * (1.0 - self.cfg.plateau_rel) {
            self.best_sse = self.sse_ema;
            self.reports_without_improvement = 0;
        } else {
            self.reports_without_improvement += 1;
        }
        comp.stats_mut().last_sse = self.sse_acc;
        self.sse_acc = [0.0; AXES];
        self.window_count = 0;
        Some(report)
    }

    /// Whether every trained axis is within tolerance of `target`.
    fn within(&self, position_um: Axes<f64>, target: Axes<f64>) -> bool {
        (0..AXES).all(|a| {
            !self.mask[a] || (position_um[a] - target[a]).abs() <= self.cfg.approach_tolerance_um
        })
    }

    /// One tick: `position_um` measured this tick, `turning_n` the normalized turning values
    /// the stage fed the NN, `comp` the compensator to train, `dt_s` the tick period.
    pub fn tick(
        &mut self,
        position_um: Axes<f64>,
        turning_n: Axes<f64>,
        comp: &mut Compensator,
        dt_s: f64,
    ) -> TrainStep {
        let dt_s = if dt_s.is_finite() && dt_s > 0.0 {
            dt_s
        } else {
            0.0
        };
        if !self.started {
            self.started = true;
            for axis in 0..AXES {
                let p = position_um[axis];
                let centre = 0.5 * (self.workspace.min_um[axis] + self.workspace.max_um[axis]);
                self.hold_um[axis] = if p.is_finite() {
                    self.clamp_ws(axis, p)
                } else {
                    centre
                };
            }
            self.last_reference_um = self.hold_um;
            self.pair = self.next_pair();
            self.begin_repetition();
        }
        let mut progress = None;
        if let State::Done(reason) = self.state {
            return self.finished(reason, None);
        }
        self.elapsed_s += dt_s;
        comp.stats_mut().elapsed_s += dt_s;
        self.state_s += dt_s;
        let (applied, _) = self.command();
        match self.state {
            State::PreApproach | State::Approach => {
                // Arrival counts once the reference has reached the target.
                let ramp_s = self.cfg.approach_ramp_s;
                if self.state_s >= ramp_s && self.within(position_um, applied) {
                    self.within_s += dt_s;
                } else {
                    self.within_s = 0.0;
                }
                let arrived = self.within_s >= self.cfg.approach_hold_s;
                let timed_out = self.state_s >= ramp_s + self.cfg.approach_timeout_s;
                if arrived || timed_out {
                    if timed_out && !arrived {
                        self.approach_timeouts += 1;
                    }
                    if self.state == State::PreApproach {
                        self.enter(State::Approach);
                    } else {
                        self.begin_ramps();
                    }
                }
            }
            State::Ramp => {
                // The position measured now answers the reference applied on the previous
                // tick.
                if self.cfg.ramp_learn_interval_s > 0.0 && self.state_s > dt_s {
                    self.since_learn_s += dt_s;
                    if self.since_learn_s >= self.cfg.ramp_learn_interval_s {
                        self.since_learn_s = 0.0;
                        let r = self.last_reference_um;
                        progress = self.measure(r, position_um, turning_n, comp);
                    }
                }
                if self.state_s >= self.cfg.step_ramp_s {
                    if self.segments_left > 0 {
                        self.next_ramp();
                    } else {
                        self.enter(State::Settle);
                    }
                }
            }
            State::Settle => {
                if self.state_s >= self.cfg.settle_s {
                    let r = self.pair.reference_um;
                    let p = self.measure(r, position_um, turning_n, comp);
                    progress = progress.or(p);
                    self.repetition += 1;
                    if self.repetition >= self.cfg.repetitions {
                        self.repetition = 0;
                        self.pair = self.next_pair();
                    }
                    self.begin_repetition();
                }
            }
            State::Done(_) => {}
        }
        let stop = if self.stop_requested {
            Some(TrainStopReason::Requested)
        } else if self.elapsed_s >= self.budget_s {
            Some(TrainStopReason::Budget)
        } else if self.cfg.plateau_stop
            && self.reports_without_improvement >= self.cfg.plateau_reports.max(1)
        {
            Some(TrainStopReason::Plateau)
        } else {
            None
        };
        if let Some(reason) = stop {
            // Hold where the axes are: the stage servos them there with PI.
            for axis in 0..AXES {
                let p = position_um[axis];
                if p.is_finite() {
                    self.last_reference_um[axis] = self.clamp_ws(axis, p);
                }
            }
            self.state = State::Done(reason);
            return self.finished(reason, progress);
        }
        let (reference_um, phase) = self.command();
        self.last_reference_um = reference_um;
        if phase.iter().all(|&p| p == TrainPhase::Approach) {
            // The stage will not evaluate the NN this tick; let its reference turning-value
            // trackers see the reference anyway.
            let mut ref_n = [0.0; AXES];
            for axis in 0..AXES {
                ref_n[axis] = self.workspace.normalize(axis, reference_um[axis]);
            }
            comp.observe_reference(ref_n, turning_n);
        }
        TrainStep {
            reference_um,
            phase,
            progress,
            done: None,
        }
    }

    fn finished(&self, reason: TrainStopReason, progress: Option<TrainProgress>) -> TrainStep {
        let mut r = self.last_reference_um;
        for axis in 0..AXES {
            if !self.mask[axis] {
                r[axis] = self.hold_um[axis];
            }
        }
        TrainStep {
            reference_um: r,
            phase: [TrainPhase::Approach; AXES],
            progress,
            done: Some(reason),
        }
    }
}
