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
//!    [`TrainConfig::approach_timeout_s`] the trainer proceeds anyway (and counts it).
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
//! **Deferred updates** ([`TrainConfig::deferred_updates`], off by default): the BPG updates
//! go to a copy of the networks (the learner) with the learning rate scaled by
//! `ramp_learn_interval_s / step_ramp_s`, and the learner is copied into the compensator the
//! stage uses at the end of each ramp (at a turning point of the motion) and after each settled
//! measurement, so that the open-loop step never sees its own corrections (which on a
//! hysteretic plant can create minor loops). On the toy play-operator plant of the tests it
//! generalizes better than immediate updates; on the simulated Preisach stage it is clearly
//! worse (each ramp is only one averaged step, and the steep part of the loop needs many), so
//! immediate updates are the default and this stays an option. The copy is a plain copy of
//! fixed-size arrays (no allocation).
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
//! time. Annealing ([`TrainConfig::learning_rate_decay_s`]) and deferred updates did not help
//! there and are off.

// Index loops over axes, inputs and nodes mirror the paper's subscripts (eqs 9-19).
#![allow(clippy::needless_range_loop)]

use crate::compensator::Compensator;
use crate::rng::Rng;
use crate::types::{Axes, Workspace, AXES};
use serde::{Deserialize, Serialize};

/// Largest fixed training set ([`TrainConfig::set_size`]).
pub const MAX_SET_SIZE: usize = 256;
/// Number of measurements per SSE value, eqs (18)–(19).
pub const PAPER_SSE_WINDOW: u32 = 500;
/// Repetitions of the BPG on one training pair, section 3.
pub const PAPER_REPETITIONS: u32 = 100;
/// Weight of the newest SSE report in the moving average the plateau test uses.
pub const PLATEAU_EMA_WEIGHT: f64 = 0.1;

/// What the stage does with an axis this tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrainPhase {
    /// Servo the axis to `reference_um` with PI (mode `pi`).
    Approach,
    /// Apply LFFC + NN open loop for `reference_um` (mode `lffc-nn`, Fig. 6).
    Step,
}

/// Why training ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrainStopReason {
    /// [`Trainer::request_stop`] was called.
    Requested,
    /// The time budget is spent.
    Budget,
    /// The SSE stopped improving.
    Plateau,
}

impl TrainStopReason {
    /// The wire name.
    pub const fn as_str(self) -> &'static str {
        match self {
            TrainStopReason::Requested => "requested",
            TrainStopReason::Budget => "budget",
            TrainStopReason::Plateau => "plateau",
        }
    }
}

/// One SSE report (eqs 18–19).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct TrainProgress {
    /// Sum of squared normalized errors over the last window, per axis (0 for axes not
    /// trained).
    pub sse: Axes<f64>,
    /// Measurements (BPG updates) since training started.
    pub measurements: u64,
    /// Tick time since training started, s.
    pub elapsed_s: f64,
}

/// What the trainer asks of the stage this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrainStep {
    /// Reference per axis, µm (always inside the workspace).
    pub reference_um: Axes<f64>,
    /// Phase per axis.
    pub phase: Axes<TrainPhase>,
    /// An SSE report, every [`TrainConfig::sse_window`] measurements.
    pub progress: Option<TrainProgress>,
    /// Set once when training ends (and on every tick after).
    pub done: Option<TrainStopReason>,
}

/// How training pairs are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum PairDistribution {
    /// `ref` and `TV` uniform over the workspace (the paper).
    Uniform,
    /// Pairs shaped like sine / circle trajectories (see the module docs).
    #[default]
    Trajectory,
}

/// Configuration of the training. Every field has a default; [`TrainConfig::paper`] is the
/// paper's procedure as closely as it is described.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Time budget, s of tick time (the paper stopped by hand after ~60 s).
    pub budget_s: f64,
    /// How pairs are drawn.
    pub pairs: PairDistribution,
    /// Fixed training set size (0 = a fresh random pair every time), at most 256.
    pub set_size: usize,
    /// Repetitions per pair (the paper: 100).
    pub repetitions: u32,
    /// Margin kept from the workspace bounds when drawing pairs, µm.
    pub margin_um: f64,
    /// Smallest |ref − TV| of a uniform pair, µm.
    pub min_step_um: f64,
    /// Trajectory pairs: smallest amplitude, µm.
    pub min_amplitude_um: f64,
    /// Trajectory pairs: largest amplitude, µm (clipped to what fits in the workspace).
    pub max_amplitude_um: f64,
    /// Approach `TV` from the reference's side (see the module docs).
    pub pre_approach: bool,
    /// Uniform pairs: distance of the pre-approach point from `TV`, µm.
    pub pre_approach_um: f64,
    /// Arrival tolerance of an approach, µm.
    pub approach_tolerance_um: f64,
    /// How long the axis must stay within tolerance to count as arrived, s.
    pub approach_hold_s: f64,
    /// After this long an approach is given up and the trainer proceeds, s.
    pub approach_timeout_s: f64,
    /// Duration of the half-cosine ramp from `TV` to `ref`, s (0 = the paper's pure step).
    pub step_ramp_s: f64,
    /// Interval of BPG updates along the ramp, s (0 = none, only the settled one).
    pub ramp_learn_interval_s: f64,
    /// Settle time at `ref` before the measurement, s.
    pub settle_s: f64,
    /// Measurements per SSE report (eqs 18–19: 500).
    pub sse_window: u32,
    /// Stop when the SSE plateaus.
    pub plateau_stop: bool,
    /// Reports in a row without relative improvement `plateau_rel` that count as a plateau.
    pub plateau_reports: u32,
    /// Relative improvement of the best SSE that resets the plateau count.
    pub plateau_rel: f64,
    /// Apply the BPG updates (`false` = an evaluation run: the same schedule and SSE reports,
    /// weights unchanged).
    pub learn: bool,
    /// Trajectory pairs: full cycles swept between the two extremes (tv → other → tv, each
    /// half-cycle one ramp of `step_ramp_s`) before the final ramp to `ref` (0 = none).
    pub sweep_cycles: u32,
    /// Make the BPG updates on a copy of the networks and hand them to the compensator the
    /// stage uses only at the end of each ramp (see the module docs).
    pub deferred_updates: bool,
    /// Annealing of the learning rate: ε_eff = ε / (1 + t / learning_rate_decay_s), t the
    /// training time, s (0 = constant ε, the paper).
    pub learning_rate_decay_s: f64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            budget_s: 60.0,
            pairs: PairDistribution::Trajectory,
            set_size: 0,
            repetitions: 1,
            margin_um: 0.25,
            min_step_um: 0.5,
            min_amplitude_um: 1.0,
            max_amplitude_um: 8.75,
            pre_approach: true,
            pre_approach_um: 1.0,
            approach_tolerance_um: 0.1,
            approach_hold_s: 0.005,
            approach_timeout_s: 1.0,
            step_ramp_s: 0.25,
            ramp_learn_interval_s: 0.002,
            settle_s: 0.05,
            sse_window: PAPER_SSE_WINDOW,
            plateau_stop: true,
            plateau_reports: 100,
            plateau_rel: 0.02,
            learn: true,
            sweep_cycles: 2,
            deferred_updates: false,
            learning_rate_decay_s: 0.0,
        }
    }
}

impl TrainConfig {
    /// The paper's procedure: uniform pairs from a fixed set, 100 repetitions per pair, a pure
    /// step, one BPG update per repetition after settling. On the simulated stage it makes
    /// about two measurements per second and gave no gain over `pi-lffc` within 300 s; with a
    /// large ε (≥ 20) the pure open-loop steps plus a large NN term rang the flexure hard
    /// enough to trip the encoder-overspeed fault.
    pub fn paper() -> Self {
        TrainConfig {
            pairs: PairDistribution::Uniform,
            set_size: 50,
            repetitions: PAPER_REPETITIONS,
            step_ramp_s: 0.0,
            ramp_learn_interval_s: 0.0,
            sweep_cycles: 0,
            deferred_updates: false,
            ..TrainConfig::default()
        }
    }

    /// Checks the ranges; `Err` names the offending field.
    pub fn validate(&self) -> Result<(), String> {
        let non_neg = [
            ("budget_s", self.budget_s),
            ("margin_um", self.margin_um),
            ("min_step_um", self.min_step_um),
            ("min_amplitude_um", self.min_amplitude_um),
            ("max_amplitude_um", self.max_amplitude_um),
            ("pre_approach_um", self.pre_approach_um),
            ("approach_tolerance_um", self.approach_tolerance_um),
            ("approach_hold_s", self.approach_hold_s),
            ("approach_timeout_s", self.approach_timeout_s),
            ("step_ramp_s", self.step_ramp_s),
            ("ramp_learn_interval_s", self.ramp_learn_interval_s),
            ("settle_s", self.settle_s),
            ("plateau_rel", self.plateau_rel),
            ("learning_rate_decay_s", self.learning_rate_decay_s),
        ];
        for (name, v) in non_neg {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("train.{name} must be finite and >= 0, got {v}"));
            }
        }
        if self.set_size > MAX_SET_SIZE {
            return Err(format!(
                "train.set_size must be at most {MAX_SET_SIZE}, got {}",
                self.set_size
            ));
        }
        if self.repetitions == 0 {
            return Err("train.repetitions must be at least 1".into());
        }
        if self.sse_window == 0 {
            return Err("train.sse_window must be at least 1".into());
        }
        if self.approach_tolerance_um == 0.0 {
            return Err("train.approach_tolerance_um must be > 0".into());
        }
        Ok(())
    }
}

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
    /// Current ramp: from, to (µm per axis) and ramps left after it.
    seg_from_um: Axes<f64>,
    seg_to_um: Axes<f64>,
    segments_left: u32,
    /// The copy the BPG updates go to when `deferred_updates` is set.
    learner: Option<Compensator>,
    /// Learning-rate factor of deferred updates: 1 / (updates per ramp), so that one ramp's
    /// batch moves the weights as far as one immediate update would.
    deferred_scale: f64,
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
}

fn half_cosine(s: f64) -> f64 {
    0.5 * (1.0 - (core::f64::consts::PI * s.clamp(0.0, 1.0)).cos())
}

impl Trainer {
    /// A trainer for the axes in `axes_mask` over `workspace`, drawing pairs from `seed`.
    /// An invalid configuration is used as given but clamped where a value would break the
    /// schedule (call [`TrainConfig::validate`] first to refuse it).
    pub fn new(
        cfg: &TrainConfig,
        workspace: &Workspace,
        axes_mask: Axes<bool>,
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
            seg_from_um: [0.0; AXES],
            seg_to_um: [0.0; AXES],
            segments_left: 0,
            learner: None,
            deferred_scale: 1.0,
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
        };
        for k in 0..t.cfg.set_size {
            t.set[k] = t.draw_pair();
        }
        t.set_len = t.cfg.set_size;
        if t.cfg.ramp_learn_interval_s > 0.0 && t.cfg.step_ramp_s > 0.0 {
            t.deferred_scale =
                (t.cfg.ramp_learn_interval_s / t.cfg.step_ramp_s).clamp(f64::MIN_POSITIVE, 1.0);
        }
        t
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

    /// Hands the learner's networks to the compensator the stage uses (deferred updates).
    fn commit(&self, comp: &mut Compensator) {
        if let Some(l) = &self.learner {
            // A plain copy of fixed-size arrays: no allocation.
            comp.copy_weights_from(l);
        }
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
            r[axis] = match self.state {
                State::PreApproach => p.pre_um[axis],
                State::Approach => p.turning_um[axis],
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
            let anneal = if self.cfg.learning_rate_decay_s > 0.0 {
                1.0 / (1.0 + self.elapsed_s / self.cfg.learning_rate_decay_s)
            } else {
                1.0
            };
            match self.learner.as_mut() {
                Some(l) => {
                    let lr = l.config().learning_rate * self.deferred_scale * anneal;
                    l.learn_inputs(&inputs, e, ok, lr)
                }
                None => {
                    let lr = comp.config().learning_rate * anneal;
                    comp.learn_inputs(&inputs, e, ok, lr)
                }
            };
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
        if let Some(l) = self.learner.as_mut() {
            l.stats_mut().last_sse = self.sse_acc;
        }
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
            if self.cfg.deferred_updates && self.cfg.learn {
                self.learner = Some(comp.clone());
            }
            self.pair = self.next_pair();
            self.begin_repetition();
        }
        let mut progress = None;
        if let State::Done(reason) = self.state {
            return self.finished(reason, None);
        }
        self.elapsed_s += dt_s;
        comp.stats_mut().elapsed_s += dt_s;
        if let Some(l) = self.learner.as_mut() {
            l.stats_mut().elapsed_s += dt_s;
        }
        self.state_s += dt_s;
        let (applied, _) = self.command();
        match self.state {
            State::PreApproach | State::Approach => {
                if self.within(position_um, applied) {
                    self.within_s += dt_s;
                } else {
                    self.within_s = 0.0;
                }
                let arrived = self.within_s >= self.cfg.approach_hold_s;
                let timed_out = self.state_s >= self.cfg.approach_timeout_s;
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
                    self.commit(comp);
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
                    self.commit(comp);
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
        } else if self.elapsed_s >= self.cfg.budget_s {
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
            self.commit(comp);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::compensator::NnConfig;

    #[test]
    fn config_defaults_validate_and_serde_refuses_unknown_fields() {
        assert!(TrainConfig::default().validate().is_ok());
        assert!(TrainConfig::paper().validate().is_ok());
        let c: TrainConfig =
            serde_json::from_str(r#"{"budget_s": 5, "pairs": "uniform"}"#).unwrap();
        assert_eq!(c.budget_s, 5.0);
        assert_eq!(c.pairs, PairDistribution::Uniform);
        assert_eq!(c.repetitions, TrainConfig::default().repetitions);
        assert!(serde_json::from_str::<TrainConfig>(r#"{"budget": 5}"#).is_err());
        for bad in [
            TrainConfig {
                budget_s: f64::NAN,
                ..TrainConfig::default()
            },
            TrainConfig {
                settle_s: -1.0,
                ..TrainConfig::default()
            },
            TrainConfig {
                repetitions: 0,
                ..TrainConfig::default()
            },
            TrainConfig {
                sse_window: 0,
                ..TrainConfig::default()
            },
            TrainConfig {
                set_size: MAX_SET_SIZE + 1,
                ..TrainConfig::default()
            },
            TrainConfig {
                approach_tolerance_um: 0.0,
                ..TrainConfig::default()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }

    #[test]
    fn pairs_stay_in_the_workspace_and_trajectory_pairs_have_the_right_shape() {
        let ws = Workspace::default();
        for pairs in [PairDistribution::Uniform, PairDistribution::Trajectory] {
            let cfg = TrainConfig {
                pairs,
                ..TrainConfig::default()
            };
            let mut t = Trainer::new(&cfg, &ws, [true, true], 9);
            for _ in 0..1000 {
                let p = t.draw_pair();
                for a in 0..AXES {
                    for v in [p.reference_um[a], p.turning_um[a], p.pre_um[a]] {
                        assert!(ws.contains(a, v), "{pairs:?}: {v}");
                    }
                    let (r, tv, pre) = (p.reference_um[a], p.turning_um[a], p.pre_um[a]);
                    // The pre-approach point lies on the reference's side of TV, so TV is a
                    // reversal of the motion.
                    assert!((pre - tv) * (r - tv) >= 0.0, "{pairs:?}: {r} {tv} {pre}");
                    if pairs == PairDistribution::Trajectory {
                        // ref lies between the two extremes.
                        assert!(r >= tv.min(pre) - 1e-9 && r <= tv.max(pre) + 1e-9);
                    }
                }
            }
        }
    }

    /// Drives the trainer against an ideal plant (position = reference, one tick late) and
    /// records the phase sequence of axis X.
    #[test]
    fn a_repetition_is_approach_then_step_and_budget_stops_it() {
        let ws = Workspace::default();
        let cfg = TrainConfig {
            budget_s: 3.0,
            plateau_stop: false,
            ..TrainConfig::default()
        };
        let mut comp = Compensator::new(&NnConfig::default(), 1);
        let mut t = Trainer::new(&cfg, &ws, [true, false], 2);
        let mut pos = [5.0, 7.0];
        let mut phases = Vec::new();
        let mut done = None;
        let mut ticks = 0;
        while done.is_none() && ticks < 40_000 {
            let s = t.tick(pos, [0.5, 0.5], &mut comp, 1e-4);
            ticks += 1;
            if phases.last() != Some(&s.phase[0]) {
                phases.push(s.phase[0]);
            }
            assert_eq!(s.phase[1], TrainPhase::Approach);
            assert_eq!(s.reference_um[1], 7.0, "the untrained axis holds its start");
            let mut r = [0.0; AXES];
            for a in 0..AXES {
                r[a] = ws.normalize(a, s.reference_um[a]);
            }
            if s.phase[0] == TrainPhase::Step {
                comp.output(r, [0.5, 0.5]);
            }
            pos = s.reference_um;
            done = s.done;
        }
        assert_eq!(done, Some(TrainStopReason::Budget));
        assert!((t.elapsed_s() - 3.0).abs() < 1e-3);
        assert_eq!(phases[0], TrainPhase::Approach);
        assert!(phases.len() >= 4, "several repetitions: {phases:?}");
        assert!(phases.windows(2).all(|w| w[0] != w[1]));
        assert!(t.measurements() > 100);
        assert_eq!(t.approach_timeouts(), 0);
        // After the end: Approach (hold) with the same reason on every tick.
        let s = t.tick(pos, [0.5, 0.5], &mut comp, 1e-4);
        assert_eq!(s.done, Some(TrainStopReason::Budget));
        assert_eq!(s.phase, [TrainPhase::Approach; AXES]);
    }
}
