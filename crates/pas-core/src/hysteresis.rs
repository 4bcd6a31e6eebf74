//! The identified hysteresis model of mode `pi-pim`: a modified Prandtl–Ishlinskii model per
//! axis (duty → position), its inverse as the feedforward, the fixed-capacity record of the
//! sweep that measures it ([`SweepRecord`], filled on the control thread by
//! [`crate::stage::activity::sweeping`]) and the constrained least-squares fit ([`fit_axis`],
//! off the control thread: it allocates). [`sweep`] is the one "sweep → fitted model"
//! procedure everything that runs a stage in-process shares ([`sweep_and_fit`], [`fit_sweep`]).
//!
//! # The model
//! A classical Prandtl–Ishlinskii (PI) model sums play operators `F_r` of the input with
//! non-negative weights. Its loops are point-symmetric by construction, and this stage's are
//! not: every upward branch climbs steeply at about the same duty (0.75–0.79 on the default
//! stage) wherever it started, while the downward branches fall gradually
//! (a symmetric PI fits such a plant with about 3.3 µm RMS on a reference model of the stage). So here each
//! play's output passes through one-sided ramps (saturated dead zones) before it is weighted:
//!
//! ```text
//! y = b + w_lin·u + Σ_cells w_c · h · clamp((F_{r_c}[u] − c_c)/h + ½, 0, 1)
//! F_r[u](t) = max(u(t) − r, min(u(t) + r, F_r[u](t−1)))        (the play operator)
//! ```
//!
//! `u` the duty, `y` the position in µm, `h` the grid step in duty. A cell's term rises by
//! `w_c·h` while its play's output crosses `[c − h/2, c + h/2]`: upwards when the input
//! passes `c + r`, downwards when it falls through `c − r`. That is a ramp-smoothed relay with
//! switching thresholds `α = c + r`, `β = c − r`, so the model is a Preisach model discretized
//! on the grid `α_p = u_min + p·h`, `β_q = u_min + q·h`, `q ≤ p`, of the measured duty range
//! (`r = 0`, the diagonal, is the reversible part: a static monotone map of the duty), written
//! with play operators so that its state is a handful of numbers. Asymmetric loops are
//! represented because the weights of the cells are independent.
//!
//! # Invertibility (the constraints of the fit)
//! Every play output is non-decreasing in the input and every ramp non-decreasing in its play,
//! so with `w_c ≥ 0` and `w_lin ≥` [`FitConfig::min_slope_um_per_duty`] `> 0` the output is,
//! at any state, a strictly increasing piecewise-linear function of the next duty. The inverse
//! ([`AxisModel::inverse`]) is therefore unique: the duty `u` with `G(u) = y_ref`, found by a
//! safeguarded Newton iteration (exact on each linear piece, bisection as the fallback),
//! starting from the last duty. Each evaluation also says how far the duty can move either
//! way before any play changes cell or starts or stops following (the extent of the linear
//! piece); a Newton step that stays within it lands on the root, which is then returned
//! without evaluating there again. On a slow reference (the 2 Hz circle moves the duty by
//! ~3e-4 per tick, a cell is ~0.034 wide) a tick therefore costs one evaluation: 1.02 on
//! average on the unit test's fine random sweeps, 2.02 when every step was evaluated.
//!
//! # Evaluation
//! Play `k`'s cells cover `[u_min + r_k + q·h, u_min + r_k + (q+1)·h]`, `q = 0..M−k`, edge to
//! edge, so its output lies in one of them, every cell below it full and every one above it
//! empty. With the running sums of each play's weights (computed once, in
//! [`AxisModel::new`]) a play's term is one sum plus the part of one cell: `M` steps per
//! evaluation instead of a clamp for each of the `M·(M+1)/2` cells (16 instead of 136 on the
//! default grid). The unit tests keep the cell-by-cell sum as the reference. What does not
//! change per tick is tabled in [`AxisModel::new`] (each play's radius and lower edge, its
//! sums beside its weights), and the evaluation takes its inputs as finite (plain comparisons
//! for the play operator and the clamps, the cell index through `u32`): it costs about a
//! third less than before, to the same bits (the unit tests keep that version as a reference
//! too; figures in `benches/core.rs`).
//!
//! # State
//! The model's state ([`ModelState`]) is its play outputs. While a model is held the stage
//! advances it every tick: in the other closed-loop modes with the duty actually written, so
//! that when `pi-pim` engages the model already carries the input history the plant's own
//! hysteresis remembers; in `pi-pim` with the inverse's own output, the feedforward without
//! the PI's share (fed the total duty, the feedforward flipped between branches on the steep
//! part of the loop: circle max error 3.4 µm instead of 0.6 µm).
//!
//! # Fit ([`fit_axis`])
//! The output is linear in `(b, w_lin, w_c)`: the plays are run over the recorded duty (from
//! the first sample, the state centred there), the rows from [`SweepRecord::fit_from`] on (after
//! a full-range excursion has wiped out the unknown history before the sweep) are stacked, and
//! `min ‖A·x − y‖` subject to `w_lin ≥ min_slope`, `w_c ≥ 0` is solved by
//! [`crate::lsq::solve_lower_bounded`] (Lawson–Hanson) on the QR-reduced system (the same minimizer, a
//! `cells × cells` problem instead of `samples × cells`). A small ridge keeps cells the sweep
//! barely visits near zero: per cell, the base ridge divided by the share of the cell's ramp
//! the fitted rows cross (at least [`MIN_EXERCISE`]). A cell whose ramp the rows cross fully
//! keeps the base ridge; one they cross by 2% has 50× it. Why: the grid reaches half a step
//! beyond the measured duty at each end, and the sweep turns at its ends, so the outermost
//! cells (the major loop's corner, `α` at the top, `β` at the bottom) move only a few
//! percent of their ramp in the fitted rows, at the turning points. With one ridge for all,
//! the fit gave such a cell hundreds of µm per duty to explain what the turning points'
//! creep left, at no cost in the residual (default stage, seed 7: 1126 µm/duty on y's
//! corner cell, the model's steepest ascending slope 1282 µm/duty where the plant's ridge
//! is ~200; with the scaled ridge 0 and 157, the residual RMS 0.179 µm either way), and a
//! move that took the duty below the swept range met a descending slope of ~1200 µm/duty
//! there: the model-linearized feedback then moved the duty by a thousandth per µm of
//! correction and that move took 186 ms to settle instead of ~30. The residual (RMS and
//! max, µm) is the fitted model's own output against the recorded positions.

// Index loops over plays and cells mirror the model's subscripts.
#![allow(clippy::needless_range_loop)]

use crate::lsq;
use crate::types::{Axes, AXES};

pub mod sweep;
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};
pub use sweep::{fit_sweep, sweep_and_fit, SweepError, SweepFit, SweepFitError, Swept};

/// Most distinct play radii of a model (the grid's size `M`).
pub const MAX_GRID: usize = 16;
/// Most cells of a model (`M·(M+1)/2` for the largest grid).
pub const MAX_CELLS: usize = MAX_GRID * (MAX_GRID + 1) / 2;
/// Samples per axis the sweep record holds.
pub const SWEEP_CAPACITY: usize = 4096;
/// Iterations of the inverse's Newton / bisection search (bisection alone halves `[0, 1]`
/// below 1e-12 in 40).
pub const INVERSE_ITERATIONS: usize = 48;
/// The inverse stops when the model's output is this close to the reference, µm.
pub const INVERSE_TOLERANCE_UM: f64 = 1e-6;

/// The least share of a cell's ramp the fit counts as exercised: a cell whose ramp the
/// fitted rows cross by a fraction `x` of it gets the ridge divided by `max(x, MIN_EXERCISE)`
/// (see the module docs, "Fit").
pub const MIN_EXERCISE: f64 = 0.01;

/// The span of the slopes the gain schedule uses ([`AxisModel::secant_slopes`]), grid steps.
pub const SLOPE_SPAN_STEPS: f64 = 0.5;

/// The play operator `F_r`: the new output for input `u` from the previous output `z`.
#[inline]
pub fn play(z: f64, u: f64, r: f64) -> f64 {
    (u - r).max((u + r).min(z))
}

/// [`play`] for a finite input `u` (and radius), as the evaluation and
/// [`AxisModel::observe`] use it: the same value, with plain comparisons where `f64::max` and
/// `f64::min` add a NaN fix-up each (four instructions a play on the tick's path). A NaN
/// output `z` gives `u + r`, as [`play`] does.
#[inline(always)]
fn play_finite(z: f64, u: f64, r: f64) -> f64 {
    let (lo, hi) = (u - r, u + r);
    let m = if z < hi { z } else { hi };
    if m > lo {
        m
    } else {
        lo
    }
}

/// Settings of the fit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FitConfig {
    /// Grid size `M`: the duty range is cut into `M` steps; `M` play radii `0, h/2, …`.
    pub grid: usize,
    /// Lower bound of the linear weight `w_lin`, µm per duty: the model's smallest slope, so
    /// its inverse's largest gain is `1 / min_slope` duty per µm.
    pub min_slope_um_per_duty: f64,
    /// Ridge (Tikhonov) weight on the cell weights, relative to the data's scale.
    pub ridge: f64,
    /// Fewest samples a fit needs.
    pub min_samples: usize,
}

impl Default for FitConfig {
    /// A 16-step grid ([`MAX_GRID`], 136 cells); a slope of at least 2 µm per duty (the
    /// plant's flattest parts, just after a reversal, are near 0, but an inverse gain above
    /// 0.5 duty/µm would make the feedforward jump on every encoder count); a ridge of 1e-4.
    ///
    /// Why 16 steps: the ridge of the upward branches is about 0.04 duty wide (10 → 15 µm
    /// between duty 0.75 and 0.79 on the default stage), narrower than a step of the 12-step
    /// grid used before (0.046 duty over the swept range; 0.034 with 16), which smeared it over
    /// two cells.
    /// Measured on the default simulated stage (the sweep of `calibrate --hysteresis`, seeds
    /// 1, 2 and 7): the residual RMS 0.159–0.181 µm with 12 steps, 0.065–0.091 µm with 16; the
    /// steepest ascending slope 157–162 µm/duty, 194–203 (the plant's ~200); `pi-pim`'s 2 Hz
    /// circle (`examples/train_study.rs --pim`, seeds 1–6) 0.57–0.64 µm max error, 0.39–0.48
    /// µm. The price is the evaluation's length, one step per play: the `pi-pim` ticks of
    /// `benches/core.rs` 18–23 % longer (medians of four runs; figures there). Finer grids fit closer still (32
    /// steps: 0.044 µm RMS) but cost more per tick, and did not make fast moves with the
    /// feedforward any better (see `examples/ptp_fast.rs`).
    fn default() -> Self {
        FitConfig {
            grid: 16,
            min_slope_um_per_duty: 2.0,
            ridge: 1e-4,
            min_samples: 200,
        }
    }
}

/// Why a fit was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    /// Too few samples after the warm-up.
    #[error("hysteresis fit: {0} samples after the warm-up, at least {1} needed")]
    TooFewSamples(usize, usize),
    /// The duty hardly moved.
    #[error("hysteresis fit: the duty spans only {0:.4}; the sweep did not move the axis")]
    NoRange(f64),
    /// A sample is not finite.
    #[error("hysteresis fit: a recorded sample is not finite")]
    NonFinite,
    /// The grid size is outside `2..=MAX_GRID`, or a bound is not finite and positive.
    #[error("hysteresis fit: bad settings ({0})")]
    Config(&'static str),
    /// The least-squares solver failed.
    #[error("hysteresis fit: {0}")]
    Lsq(#[from] lsq::LsqError),
}

/// One cell of the grid: its play (index into the radii) and its ramp's centre.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
struct Cell {
    play: usize,
    centre: f64,
}

/// The fitted model of one axis (see the [module docs](self)). Fixed-size, `Copy`: the stage
/// holds it without heap. Two models are equal when their parameters are (the steepest slope
/// the fit found is not a parameter: a model read back from a file has none).
#[derive(Debug, Clone, Copy)]
pub struct AxisModel {
    /// Lowest duty of the grid.
    u_min: f64,
    /// Grid step `h`, duty.
    step: f64,
    /// Grid size `M` (plays `0..M`, radius `k·h/2`).
    grid: usize,
    /// Offset `b`, µm.
    offset_um: f64,
    /// Linear weight `w_lin`, µm per duty.
    linear: f64,
    /// Cell weights `w_c ≥ 0`, µm per duty, in the order of [`AxisModel::cells`].
    weights: [f64; MAX_CELLS],
    /// `1 / h`.
    inv_step: f64,
    /// Per play `k`, what its evaluation needs that does not change ([`Play`]).
    plays: [Play; MAX_GRID],
    /// Per play `k`, for `j = 0..=M−k`: the running sum `h·Σ_{q<j} w_{k,q}` of its cells'
    /// weights, µm, beside the weight `w_{k,j}` of cell `j` (0 past the last), µm per duty,
    /// side by side because the evaluation reads both ([`Play::first`] is where play `k`'s
    /// `M−k+1` entries start): a play's ramps tile its range edge to edge, so its whole term
    /// is one of these sums plus the part of the one cell it is in.
    ramps: [[f64; 2]; MAX_CELLS + MAX_GRID],
    /// The steepest upward slope on the paths the model was fitted on, µm per duty (0: not
    /// known; [`AxisModel::steepest_ascending_slope`]).
    steepest_up: f64,
}

impl PartialEq for AxisModel {
    fn eq(&self, other: &AxisModel) -> bool {
        self.u_min == other.u_min
            && self.step == other.step
            && self.grid == other.grid
            && self.offset_um == other.offset_um
            && self.linear == other.linear
            && self.weights == other.weights
    }
}

/// One play of a model as [`AxisModel::evaluate`] reads it, computed once in
/// [`AxisModel::new`] (per tick it cost a conversion and two products per play).
#[derive(Debug, Clone, Copy, Default)]
struct Play {
    /// Radius `r = k·h/2`, duty.
    radius: f64,
    /// Lower edge of the play's first cell, `u_min + r`, duty.
    lo: f64,
    /// Cells of the play, `M − k`, the same as a float, and the index of its last cell.
    n: usize,
    n_f: f64,
    last: u32,
    /// Index of the play's first entry in [`AxisModel::ramps`].
    first: usize,
}

/// What [`AxisModel::evaluate`] finds at one duty: the output, its one-sided slopes as the
/// inverse uses them, and how far the duty can move each way before any play changes cell or
/// starts or stops following (the output is linear with that slope up to there).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Evaluation {
    /// Output, µm.
    y: f64,
    /// Slope upwards, µm per duty: the linear weight and the cells of the plays the input
    /// pushes up (`u − r ≥ z`).
    up: f64,
    /// Slope downwards, µm per duty: the plays the input pushes down (`u + r ≤ z`).
    down: f64,
    /// Duty the input can rise by on which `y + up·Δu` is the output.
    room_up: f64,
    /// Duty the input can fall by on which `y − down·Δu` is the output.
    room_down: f64,
}

/// The cells of a grid of size `m`, in a fixed order: for each play radius `k = p − q`
/// (`0..m`), the centres `u_min + (p + q)·h/2` for `q = 0..m−k`... with `p = q + k`.
fn cell_of(grid: usize, u_min: f64, step: f64, index: usize) -> Cell {
    let mut i = index;
    for k in 0..grid {
        let n = grid - k;
        if i < n {
            let q = i;
            let p = q + k;
            return Cell {
                play: k,
                centre: u_min + (p + q) as f64 * step / 2.0 + step / 2.0,
            };
        }
        i -= n;
    }
    Cell::default()
}

/// Number of cells of a grid of size `m`.
pub const fn cell_count(grid: usize) -> usize {
    grid * (grid + 1) / 2
}

/// Why a model's parameters were refused (a weights file's `hysteresis` section).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    /// A parameter is NaN or infinite.
    #[error("non-finite {0}")]
    NonFinite(&'static str),
    /// The grid or the weights have the wrong size.
    #[error("{0}")]
    Shape(String),
    /// A constraint of invertibility is violated.
    #[error("{0}")]
    NotInvertible(String),
}

/// The play outputs of one axis's model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelState {
    z: [f64; MAX_GRID],
    started: bool,
    /// The last input observed.
    last: f64,
}

impl Default for ModelState {
    fn default() -> Self {
        ModelState {
            z: [0.0; MAX_GRID],
            started: false,
            last: 0.0,
        }
    }
}

impl ModelState {
    /// Whether the state has seen an input.
    pub fn started(&self) -> bool {
        self.started
    }

    /// The last input observed, if any.
    pub fn last_input(&self) -> Option<f64> {
        self.started.then_some(self.last)
    }
}

impl AxisModel {
    /// A model from its parameters, checked: `grid` in `2..=MAX_GRID`, `weights` of
    /// [`cell_count`]`(grid)` entries, each finite and `≥ 0`, `linear > 0`, `step > 0`.
    pub fn new(
        u_min: f64,
        step: f64,
        grid: usize,
        offset_um: f64,
        linear: f64,
        weights: &[f64],
    ) -> Result<AxisModel, ModelError> {
        if !(2..=MAX_GRID).contains(&grid) {
            return Err(ModelError::Shape(format!(
                "grid = {grid} is outside 2..={MAX_GRID}"
            )));
        }
        if weights.len() != cell_count(grid) {
            return Err(ModelError::Shape(format!(
                "a grid of {grid} has {} cells, the model has {} weights",
                cell_count(grid),
                weights.len()
            )));
        }
        for (what, v) in [
            ("u_min", u_min),
            ("step", step),
            ("offset_um", offset_um),
            ("linear", linear),
        ] {
            if !v.is_finite() {
                return Err(ModelError::NonFinite(what));
            }
        }
        if weights.iter().any(|w| !w.is_finite()) {
            return Err(ModelError::NonFinite("weights"));
        }
        if step <= 0.0 || step * grid as f64 > 2.0 {
            return Err(ModelError::Shape(format!(
                "step = {step} duty must be > 0 and the grid within two duty ranges"
            )));
        }
        if linear <= 0.0 {
            return Err(ModelError::NotInvertible(format!(
                "the linear weight {linear} µm/duty must be > 0 (the model's least slope)"
            )));
        }
        if let Some(i) = weights.iter().position(|w| *w < 0.0) {
            return Err(ModelError::NotInvertible(format!(
                "cell weight {i} = {} is negative",
                weights[i]
            )));
        }
        let mut w = [0.0; MAX_CELLS];
        w[..weights.len()].copy_from_slice(weights);
        let mut plays = [Play::default(); MAX_GRID];
        let mut ramps = [[0.0; 2]; MAX_CELLS + MAX_GRID];
        let mut cell = 0;
        for k in 0..grid {
            let n = grid - k;
            let first = cell + k;
            let radius = k as f64 * step / 2.0;
            plays[k] = Play {
                radius,
                lo: u_min + radius,
                n,
                n_f: n as f64,
                last: n as u32 - 1,
                first,
            };
            for q in 0..n {
                ramps[first + q][1] = w[cell + q];
                ramps[first + q + 1][0] = ramps[first + q][0] + w[cell + q] * step;
            }
            cell += n;
        }
        Ok(AxisModel {
            u_min,
            step,
            grid,
            offset_um,
            linear,
            weights: w,
            inv_step: 1.0 / step,
            plays,
            ramps,
            steepest_up: 0.0,
        })
    }

    /// The steepest upward slope ([`AxisModel::secant_slopes`]) the model has on the paths it
    /// was fitted on (every recorded sample's state, [`fit_axis`]), µm per duty: the slope of
    /// the plant's ridge, where its loop gain is highest. The gain schedule
    /// ([`crate::gain_schedule`]) scales the PI's gains by this over the local slope. `None`
    /// for a model made from its parameters (a file). Off the recorded paths the model
    /// extrapolates: on the default stage its major ascending branch from the bottom of the
    /// grid climbs 42 µm. On them, its steepest secants (586 / 786 µm/duty on x / y) are
    /// several times the plant's ridge, which is why the schedule's default reference is a
    /// configured slope ([`crate::gain_schedule::GainScheduleConfig::default`]).
    pub fn steepest_ascending_slope(&self) -> Option<f64> {
        (self.steepest_up > 0.0).then_some(self.steepest_up)
    }

    /// The model's slopes from `state` at duty `u` (the state is not advanced), µm per duty:
    /// `(up, down)`, the secants over [`SLOPE_SPAN_STEPS`] grid steps of duty above and below
    /// `u` (within `[0, 1]`), `(y(u + δ) − y(u))/δ` and `(y(u) − y(u − δ))/δ`, the plays of
    /// `state` moved there. A secant and not the local derivative: the model is piecewise
    /// linear with pieces a fraction of a step long, and its steepest pieces (where several
    /// ramps overlap) are several times steeper than the plant's ridge, which the secant
    /// over half a step (the ridge's width on the default stage) measures. After a reversal
    /// the secant back starts on the small elastic slope of the plays that follow at once.
    #[inline]
    pub fn secant_slopes(&self, state: &ModelState, u: f64) -> (f64, f64) {
        let delta = SLOPE_SPAN_STEPS * self.step;
        let y = self.output(state, u);
        let hi = (u + delta).min(1.0);
        let lo = (u - delta).max(0.0);
        let up = if hi - u > 1e-9 {
            (self.output(state, hi) - y) / (hi - u)
        } else {
            self.linear
        };
        let down = if u - lo > 1e-9 {
            (y - self.output(state, lo)) / (u - lo)
        } else {
            self.linear
        };
        (up, down)
    }

    /// Lowest duty of the grid.
    pub fn u_min(&self) -> f64 {
        self.u_min
    }
    /// Grid step, duty.
    pub fn step(&self) -> f64 {
        self.step
    }
    /// Grid size.
    pub fn grid(&self) -> usize {
        self.grid
    }
    /// Offset, µm.
    pub fn offset_um(&self) -> f64 {
        self.offset_um
    }
    /// Linear weight, µm per duty.
    pub fn linear(&self) -> f64 {
        self.linear
    }
    /// The cell weights, µm per duty.
    pub fn weights(&self) -> &[f64] {
        &self.weights[..cell_count(self.grid)]
    }

    /// Radius of play `k` (the evaluation reads it from [`Play::radius`]; the unit tests'
    /// references compute it).
    #[cfg(test)]
    fn radius(&self, k: usize) -> f64 {
        k as f64 * self.step / 2.0
    }

    /// A state at rest at duty `u` (every play centred there).
    pub fn state_at(&self, u: f64) -> ModelState {
        let mut s = ModelState {
            z: [0.0; MAX_GRID],
            started: true,
            last: u,
        };
        for k in 0..self.grid {
            s.z[k] = u;
        }
        s
    }

    /// The output at duty `u` from `prev` (the plays of `prev` moved to `u`, not stored),
    /// with the slopes and the room of [`Evaluation`]. One step per play: play `k`'s cells
    /// span `[u_min + r + q·h, u_min + r + (q+1)·h]`, `q = 0..M−k`, edge to edge, so its
    /// output `z` lies in one cell `j` (every cell below it full, every one above it empty)
    /// and its term is `h·Σ_{q<j} w_q + w_j·h·x`, `x` the fraction of cell `j` it covers.
    /// The plays' constants come from [`Play`] and the sums and weights from one table
    /// ([`AxisModel::ramps`]); `u` is finite (the inverse's iterates and the duties observed
    /// are), which lets [`play_finite`] and the clamps drop the NaN fix-ups.
    #[inline]
    fn evaluate(&self, prev: &ModelState, u: f64) -> Evaluation {
        let h = self.step;
        let mut e = Evaluation {
            y: self.offset_um + self.linear * u,
            up: self.linear,
            down: self.linear,
            room_up: f64::INFINITY,
            room_down: f64::INFINITY,
        };
        let g = self.grid;
        for (pl, &p) in self.plays[..g].iter().zip(&prev.z[..g]) {
            let (r, n, nf) = (pl.radius, pl.n, pl.n_f);
            // A play follows the input when the input pushes it.
            let moves_up = u - r >= p;
            let moves_down = u + r <= p;
            let z = play_finite(p, u, r);
            // Where `z` lies on the play's ramps, in cells from the lower edge of the first:
            // cell `j` holds it with the fraction `frac` covered (below the first edge: cell
            // 0, nothing covered; above the last: cell `n − 1`, all covered). `xc` is in
            // `[0, n]` (or NaN, which the conversion takes to 0, as `as usize` did): through
            // `u32` both conversions are single instructions, where `usize` ↔ `f64` took a
            // sequence each on the tick's critical path.
            let x = (z - pl.lo) * self.inv_step;
            let xc = if x > 0.0 { x } else { 0.0 };
            let xc = if xc < nf { xc } else { nf };
            let j32 = (xc as u32).min(pl.last);
            let frac = xc - f64::from(j32);
            let j = j32 as usize;
            let ramps = &self.ramps[pl.first..pl.first + n + 1];
            let [sum, w] = ramps[j];
            e.y += sum + w * h * frac;
            // Upwards the cell `z` is in counts (`x` in `[j, j+1)`); downwards the one below
            // `z` (cell `j − 1` when `z` is on the edge `j`).
            if moves_up && x >= 0.0 && x < nf {
                e.up += w;
            }
            if moves_down && x > 0.0 && x <= nf {
                e.down += if frac == 0.0 { ramps[j - 1][1] } else { w };
            }
            // Upwards: a pushed play moves with the input to its next edge; a play held
            // above `u − r` starts to follow where `u − r` reaches it; a play the input pulls
            // down (`u + r < p`) rises again at once, which `up` does not count: no room.
            let room_up = if moves_up {
                h * if x < 0.0 {
                    -x
                } else if x < nf {
                    1.0 - frac
                } else {
                    f64::INFINITY
                }
            } else if u + r < p {
                0.0
            } else {
                p + r - u
            };
            let room_down = if moves_down {
                h * if x <= 0.0 {
                    f64::INFINITY
                } else if x > nf {
                    x - nf
                } else if frac == 0.0 {
                    1.0
                } else {
                    frac
                }
            } else if u - r > p {
                0.0
            } else {
                u + r - p
            };
            if room_up < e.room_up {
                e.room_up = room_up;
            }
            if room_down < e.room_down {
                e.room_down = room_down;
            }
        }
        e
    }

    /// The output at duty `u` from `state` (the state is not advanced), µm.
    pub fn output(&self, state: &ModelState, u: f64) -> f64 {
        self.evaluate(state, u).y
    }

    /// Advances `state` to duty `u` and returns the output there, µm (the forward model).
    pub fn step_forward(&self, state: &mut ModelState, u: f64) -> f64 {
        if !state.started {
            *state = self.state_at(u);
        }
        let y = self.output(state, u);
        self.observe(state, u);
        y
    }

    /// Advances `state` to duty `u` (the duty written), without computing the output.
    #[inline]
    pub fn observe(&self, state: &mut ModelState, u: f64) {
        if !u.is_finite() {
            return;
        }
        if !state.started {
            *state = self.state_at(u);
            return;
        }
        let g = self.grid;
        for (z, pl) in state.z[..g].iter_mut().zip(&self.plays[..g]) {
            *z = play_finite(*z, u, pl.radius);
        }
        state.last = u;
    }

    /// The inverse: the duty in `[0, 1]` at which the model, from `state`, outputs
    /// `reference_um` (the end of the range if it cannot), starting the search at `guess`.
    /// The state is not advanced (the caller advances it with the duty it writes,
    /// [`AxisModel::observe`]). A non-finite reference returns `guess`.
    pub fn inverse(&self, state: &ModelState, reference_um: f64, guess: f64) -> f64 {
        let guess = if guess.is_finite() {
            guess.clamp(0.0, 1.0)
        } else {
            0.5
        };
        if !reference_um.is_finite() || !state.started {
            return guess;
        }
        let (mut lo, mut hi) = (0.0_f64, 1.0_f64);
        let mut u = guess;
        for _ in 0..INVERSE_ITERATIONS {
            #[cfg(test)]
            tests::count_evaluation();
            let e = self.evaluate(state, u);
            let g = e.y - reference_um;
            // The slope on the side the root lies, and how far it holds.
            let (slope, room) = if g < 0.0 {
                (e.up, e.room_up)
            } else {
                (e.down, e.room_down)
            };
            if g.abs() <= INVERSE_TOLERANCE_UM {
                return u;
            }
            if g < 0.0 {
                lo = u;
            } else {
                hi = u;
            }
            if hi - lo <= 1e-12 {
                break;
            }
            let newton = u - g / slope;
            if slope > 0.0 && newton > lo && newton < hi {
                // Within the room the output is linear with this slope: the Newton step
                // lands on the root itself, and evaluating there would only confirm it.
                if (newton - u).abs() < room {
                    return newton;
                }
                u = newton;
            } else {
                u = 0.5 * (lo + hi);
            }
        }
        // Beyond the model's reach the search closes on an end of the range.
        if u >= 1.0 - 1e-9 {
            1.0
        } else if u <= 1e-9 {
            0.0
        } else {
            u
        }
    }

    /// Runs the forward model over `duty` from a state centred at its first sample.
    pub fn simulate(&self, duty: &[f64]) -> Vec<f64> {
        let mut s = ModelState::default();
        duty.iter().map(|&u| self.step_forward(&mut s, u)).collect()
    }
}

/// The models of both axes (an axis without one is `None`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct HysteresisModel {
    /// Per axis.
    pub axes: Axes<Option<AxisModel>>,
    /// The fit's residual per axis, µm (RMS, max), as reported when it was made.
    pub residual_um: Axes<Option<(f64, f64)>>,
    /// Per axis, the state at the end of the sweep the model was just fitted to
    /// ([`AxisFit::end_state`]; `None` for a model from a file). The stage starts the new
    /// model's state there: a state at rest at the duty held forgets the sweep's history,
    /// which the plant remembers, and the first `pi-pim` circle after a sweep then overshot
    /// (3.2–4.0 µm max error on y instead of 0.6 µm) until a large excursion brought the two
    /// back in step.
    pub swept_state: Axes<Option<ModelState>>,
}

impl HysteresisModel {
    /// Whether every axis has a model (what `pi-pim` needs).
    pub fn complete(&self) -> bool {
        self.axes.iter().all(|a| a.is_some())
    }

    /// `self` with the axes `other` has replaced.
    pub fn merged(&self, other: &HysteresisModel) -> HysteresisModel {
        let mut m = *self;
        for axis in 0..AXES {
            if other.axes[axis].is_some() {
                m.axes[axis] = other.axes[axis];
                m.residual_um[axis] = other.residual_um[axis];
                m.swept_state[axis] = other.swept_state[axis];
            }
        }
        m
    }
}

/// What a sweep recorded: per axis, the duty written and the position measured the tick
/// after, decimated; filled on the control thread (fixed capacity, no heap).
#[derive(Debug, Clone, PartialEq)]
pub struct SweepRecord {
    len: usize,
    fit_from: Axes<usize>,
    duty: [[f32; SWEEP_CAPACITY]; AXES],
    position_um: [[f32; SWEEP_CAPACITY]; AXES],
}

impl Default for SweepRecord {
    fn default() -> Self {
        SweepRecord {
            len: 0,
            fit_from: [0; AXES],
            duty: [[0.0; SWEEP_CAPACITY]; AXES],
            position_um: [[0.0; SWEEP_CAPACITY]; AXES],
        }
    }
}

impl SweepRecord {
    /// Empties the record (keeps its storage).
    pub fn clear(&mut self) {
        self.len = 0;
        self.fit_from = [0; AXES];
    }

    /// Samples recorded.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether nothing is recorded.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Whether the record is full.
    pub fn is_full(&self) -> bool {
        self.len >= SWEEP_CAPACITY
    }

    /// Appends a sample of both axes; returns false (and drops it) when full.
    pub fn push(&mut self, duty: Axes<f64>, position_um: Axes<f64>) -> bool {
        if self.is_full() {
            return false;
        }
        for axis in 0..AXES {
            self.duty[axis][self.len] = duty[axis] as f32;
            self.position_um[axis][self.len] = position_um[axis] as f32;
        }
        self.len += 1;
        true
    }

    /// Marks the current length as where the fit of `axis` starts (after the warm-up).
    pub fn mark_fit_from(&mut self, axis: usize) {
        self.fit_from[axis] = self.len;
    }

    /// The first sample the fit of `axis` uses.
    pub fn fit_from(&self, axis: usize) -> usize {
        self.fit_from[axis]
    }

    /// The recorded duty of `axis`.
    pub fn duty(&self, axis: usize) -> &[f32] {
        &self.duty[axis][..self.len]
    }

    /// The recorded position of `axis`, µm.
    pub fn position_um(&self, axis: usize) -> &[f32] {
        &self.position_um[axis][..self.len]
    }
}

/// A fitted model and how well it fits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisFit {
    /// The model.
    pub model: AxisModel,
    /// RMS of recorded − model position over the fitted samples, µm.
    pub rms_um: f64,
    /// Largest |recorded − model position| over the fitted samples, µm.
    pub max_um: f64,
    /// Samples fitted.
    pub samples: usize,
    /// The model's state after the record's last sample (the plays run over the whole
    /// record): the input history the plant's hysteresis remembers when the sweep ends.
    pub end_state: ModelState,
}

/// Fits the model to `duty` → `position_um` (see the [module docs](self)), the rows from
/// `fit_from` on; the plays run from the first sample.
pub fn fit_axis(
    duty: &[f64],
    position_um: &[f64],
    fit_from: usize,
    cfg: &FitConfig,
) -> Result<AxisFit, FitError> {
    let m = cfg.grid;
    if !(2..=MAX_GRID).contains(&m) {
        return Err(FitError::Config("grid must be in 2..=16"));
    }
    if !(cfg.min_slope_um_per_duty.is_finite() && cfg.min_slope_um_per_duty > 0.0) {
        return Err(FitError::Config(
            "min_slope_um_per_duty must be finite and > 0",
        ));
    }
    if !(cfg.ridge.is_finite() && cfg.ridge >= 0.0) {
        return Err(FitError::Config("ridge must be finite and ≥ 0"));
    }
    let n = duty.len().min(position_um.len());
    let rows = n.saturating_sub(fit_from);
    if rows < cfg.min_samples.max(1) {
        return Err(FitError::TooFewSamples(rows, cfg.min_samples.max(1)));
    }
    if duty[..n]
        .iter()
        .chain(&position_um[..n])
        .any(|v| !v.is_finite())
    {
        return Err(FitError::NonFinite);
    }
    let (u_lo, u_hi) = duty[..n]
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &u| {
            (a.min(u), b.max(u))
        });
    let span = u_hi - u_lo;
    if span < 1e-3 {
        return Err(FitError::NoRange(span));
    }
    // The grid covers the measured range with half a step to spare at each end.
    let step = span / (m as f64 - 1.0);
    let u_min = u_lo - step / 2.0;
    let cells = cell_count(m);
    let cols = 2 + cells;
    // A model with unit weights gives the basis functions: column j is cell j's ramp.
    let mut a = DMatrix::<f64>::zeros(rows + cells, cols);
    let mut b = DVector::<f64>::zeros(rows + cells);
    let probe = AxisModel::new(u_min, step, m, 0.0, 1.0, &vec![0.0; cells])
        .map_err(|_| FitError::Config("grid"))?;
    let mut z = probe.state_at(duty[0]);
    for i in 0..n {
        probe.observe(&mut z, duty[i]);
        if i < fit_from {
            continue;
        }
        let row = i - fit_from;
        a[(row, 0)] = 1.0;
        a[(row, 1)] = duty[i];
        for c in 0..cells {
            let cell = cell_of(m, u_min, step, c);
            let x = ((z.z[cell.play] - cell.centre) / step + 0.5).clamp(0.0, 1.0);
            a[(row, 2 + c)] = step * x;
        }
        b[row] = position_um[i];
    }
    // Ridge rows on the cell weights, scaled to the data: sqrt(rows) · ridge · step, and
    // divided by how much of its ramp the fitted rows exercise (see the module docs).
    let lambda = cfg.ridge * (rows as f64).sqrt() * step;
    for c in 0..cells {
        let (lo_x, hi_x) = (0..rows).fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), r| {
            let x = a[(r, 2 + c)];
            (l.min(x), h.max(x))
        });
        let exercised = ((hi_x - lo_x) / step).max(MIN_EXERCISE);
        a[(rows + c, 2 + c)] = lambda / exercised;
    }
    // Reduce by QR: ‖A·x − b‖² = ‖R·x − Qᵀb‖² + const.
    let qr = a.clone().qr();
    let r = qr.r();
    let qtb = qr.q().transpose() * &b;
    let mut lo = DVector::from_element(cols, 0.0);
    lo[0] = f64::NEG_INFINITY;
    lo[1] = cfg.min_slope_um_per_duty;
    let sol = lsq::solve_lower_bounded(&r, &qtb, &lo)?;
    let x = sol.x;
    let weights: Vec<f64> = (0..cells).map(|c| x[2 + c].max(0.0)).collect();
    let model = AxisModel::new(
        u_min,
        step,
        m,
        x[0],
        x[1].max(cfg.min_slope_um_per_duty),
        &weights,
    )
    .map_err(|_| FitError::Config("fitted parameters"))?;
    // The steepest upward slope along the recorded paths.
    let mut model = model;
    let mut state = model.state_at(duty[0]);
    let mut steepest = model.linear;
    for i in 0..n {
        model.observe(&mut state, duty[i]);
        if i >= fit_from {
            steepest = steepest.max(model.secant_slopes(&state, duty[i]).0);
        }
    }
    model.steepest_up = steepest;
    // The residual of the model itself, run from the first sample.
    let sim = model.simulate(&duty[..n]);
    let mut sum2 = 0.0;
    let mut max = 0.0_f64;
    for i in fit_from..n {
        let e = position_um[i] - sim[i];
        sum2 += e * e;
        max = max.max(e.abs());
    }
    Ok(AxisFit {
        model,
        rms_um: (sum2 / rows as f64).sqrt(),
        max_um: max,
        samples: rows,
        end_state: z,
    })
}

/// Fits `axis` of `record` (see [`fit_axis`]).
pub fn fit_record(record: &SweepRecord, axis: usize, cfg: &FitConfig) -> Result<AxisFit, FitError> {
    let duty: Vec<f64> = record.duty(axis).iter().map(|&v| f64::from(v)).collect();
    let pos: Vec<f64> = record
        .position_um(axis)
        .iter()
        .map(|&v| f64::from(v))
        .collect();
    fit_axis(&duty, &pos, record.fit_from(axis), cfg)
}

#[cfg(test)]
mod tests;
