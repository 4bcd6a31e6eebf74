//! Linear least squares, `min ‖A·x − b‖₂`, on nalgebra's decompositions — for the offline fits
//! of plant identification and hysteresis models (not for the control thread: it allocates).
//!
//! - [`solve`]: the unconstrained problem by the singular value decomposition, so a
//!   rank-deficient `A` (a parameter the data does not determine) gives the minimum-norm
//!   solution instead of a blow-up; singular values below `rcond · σ_max` count as zero
//!   ([`DEFAULT_RCOND`]).
//! - [`solve_bounded`]: the same with box bounds `lo ≤ x ≤ hi` (a gain that must be positive, a
//!   share in [0, 1]). Started from the clamped unconstrained solution, it runs cyclic
//!   coordinate descent on the convex quadratic, each step the exact minimizer along one
//!   coordinate clamped into its bounds; this converges to the constrained optimum, and the
//!   result is accepted only when it satisfies the optimality (KKT) conditions within
//!   tolerance: the gradient `Aᵀ(A·x − b)` vanishes on free coordinates and points outward at
//!   the active bounds.

use nalgebra::{DMatrix, DVector};

/// Default relative cut-off for small singular values.
pub const DEFAULT_RCOND: f64 = 1e-12;
/// Maximum sweeps of the coordinate descent of [`solve_bounded`].
pub const MAX_SWEEPS: usize = 10_000;

/// Why a fit was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LsqError {
    /// The dimensions of `A`, `b` and the bounds disagree, or `A` is empty.
    #[error("least squares: {0}")]
    Dimensions(String),
    /// An entry of `A`, `b` or the bounds is NaN (or a bound is +∞ below / −∞ above).
    #[error("least squares: non-finite input in {0}")]
    NonFinite(&'static str),
    /// A lower bound is above its upper bound.
    #[error("least squares: bound {index} is empty (lo {lo} > hi {hi})")]
    EmptyBound {
        /// The coordinate.
        index: usize,
        /// Its lower bound.
        lo: f64,
        /// Its upper bound.
        hi: f64,
    },
    /// The bounded problem did not meet its optimality conditions within [`MAX_SWEEPS`].
    #[error("least squares: bounded fit did not converge in {MAX_SWEEPS} sweeps")]
    NoConvergence,
}

/// A least-squares solution.
#[derive(Debug, Clone, PartialEq)]
pub struct LsqFit {
    /// The parameters.
    pub x: DVector<f64>,
    /// `‖A·x − b‖₂`.
    pub residual_norm: f64,
    /// Numerical rank of `A` (singular values above `rcond · σ_max`).
    pub rank: usize,
}

fn check(a: &DMatrix<f64>, b: &DVector<f64>) -> Result<(), LsqError> {
    if a.nrows() == 0 || a.ncols() == 0 {
        return Err(LsqError::Dimensions("A is empty".into()));
    }
    if a.nrows() != b.len() {
        return Err(LsqError::Dimensions(format!(
            "A has {} rows but b has {} entries",
            a.nrows(),
            b.len()
        )));
    }
    if !a.iter().all(|v| v.is_finite()) {
        return Err(LsqError::NonFinite("A"));
    }
    if !b.iter().all(|v| v.is_finite()) {
        return Err(LsqError::NonFinite("b"));
    }
    Ok(())
}

/// `min ‖A·x − b‖₂` by SVD (minimum-norm if `A` is rank-deficient), singular values below
/// `rcond · σ_max` treated as zero.
pub fn solve_rcond(a: &DMatrix<f64>, b: &DVector<f64>, rcond: f64) -> Result<LsqFit, LsqError> {
    check(a, b)?;
    let svd = a.clone().svd(true, true);
    let s_max = svd.singular_values.max();
    let eps = (rcond.max(0.0) * s_max).max(f64::MIN_POSITIVE);
    let rank = svd.singular_values.iter().filter(|&&s| s > eps).count();
    let x = svd
        .solve(b, eps)
        .map_err(|e| LsqError::Dimensions(e.to_string()))?;
    let residual_norm = (a * &x - b).norm();
    Ok(LsqFit {
        x,
        residual_norm,
        rank,
    })
}

/// `min ‖A·x − b‖₂` with the [`DEFAULT_RCOND`] cut-off.
pub fn solve(a: &DMatrix<f64>, b: &DVector<f64>) -> Result<LsqFit, LsqError> {
    solve_rcond(a, b, DEFAULT_RCOND)
}

/// `min ‖A·x − b‖₂` subject to `lo ≤ x ≤ hi` (infinite bounds allowed).
pub fn solve_bounded(
    a: &DMatrix<f64>,
    b: &DVector<f64>,
    lo: &DVector<f64>,
    hi: &DVector<f64>,
) -> Result<LsqFit, LsqError> {
    check(a, b)?;
    let n = a.ncols();
    if lo.len() != n || hi.len() != n {
        return Err(LsqError::Dimensions(format!(
            "A has {n} columns but the bounds have {} and {} entries",
            lo.len(),
            hi.len()
        )));
    }
    for i in 0..n {
        if lo[i].is_nan() || lo[i] == f64::INFINITY {
            return Err(LsqError::NonFinite("lo"));
        }
        if hi[i].is_nan() || hi[i] == f64::NEG_INFINITY {
            return Err(LsqError::NonFinite("hi"));
        }
        if lo[i] > hi[i] {
            return Err(LsqError::EmptyBound {
                index: i,
                lo: lo[i],
                hi: hi[i],
            });
        }
    }
    let free = solve(a, b)?;
    let rank = free.rank;
    let mut x = free.x;
    for i in 0..n {
        x[i] = x[i].clamp(lo[i], hi[i]);
    }
    let col_norm2: Vec<f64> = a.column_iter().map(|c| c.norm_squared()).collect();
    let scale = a.norm().max(f64::MIN_POSITIVE) * b.norm().max(1.0);
    let tol = 1e-10 * scale;
    let mut r = a * &x - b;
    for _ in 0..MAX_SWEEPS {
        for j in 0..n {
            if col_norm2[j] == 0.0 {
                continue;
            }
            let g = a.column(j).dot(&r);
            let new = (x[j] - g / col_norm2[j]).clamp(lo[j], hi[j]);
            let d = new - x[j];
            if d != 0.0 {
                r.axpy(d, &a.column(j), 1.0);
                x[j] = new;
            }
        }
        if kkt_holds(a, &r, &x, lo, hi, tol) {
            // Recompute the residual from scratch (the running one accumulates rounding).
            let residual_norm = (a * &x - b).norm();
            return Ok(LsqFit {
                x,
                residual_norm,
                rank,
            });
        }
    }
    Err(LsqError::NoConvergence)
}

/// Most passive-set changes of [`solve_lower_bounded`] (per coordinate).
pub const MAX_ACTIVE_SET_STEPS: usize = 20;

/// `min ‖A·x − b‖₂` subject to `x ≥ lo` (`lo_j = −∞`: free), by the active-set method of
/// Lawson and Hanson (non-negative least squares, shifted to the bounds): it terminates in
/// finitely many steps however ill-conditioned `A` is, where the coordinate descent of
/// [`solve_bounded`] can crawl. Each step solves the unconstrained problem on the passive
/// (free or off-bound) columns by [`solve`].
pub fn solve_lower_bounded(
    a: &DMatrix<f64>,
    b: &DVector<f64>,
    lo: &DVector<f64>,
) -> Result<LsqFit, LsqError> {
    check(a, b)?;
    let n = a.ncols();
    if lo.len() != n {
        return Err(LsqError::Dimensions(format!(
            "A has {n} columns but the bounds have {} entries",
            lo.len()
        )));
    }
    if lo.iter().any(|l| l.is_nan() || *l == f64::INFINITY) {
        return Err(LsqError::NonFinite("lo"));
    }
    let bounded: Vec<bool> = lo.iter().map(|l| l.is_finite()).collect();
    // Shift the bounded coordinates to 0: x = y + lo, y ≥ 0.
    let shift = DVector::from_fn(n, |j, _| if bounded[j] { lo[j] } else { 0.0 });
    let b1 = b - a * &shift;
    let mut passive: Vec<bool> = bounded.iter().map(|&bd| !bd).collect();
    let mut y = DVector::<f64>::zeros(n);
    let sub_solve = |passive: &[bool]| -> Result<DVector<f64>, LsqError> {
        let cols: Vec<usize> = (0..n).filter(|&j| passive[j]).collect();
        let mut full = DVector::<f64>::zeros(n);
        if cols.is_empty() {
            return Ok(full);
        }
        let sub = a.select_columns(&cols);
        let s = solve(&sub, &b1)?;
        for (k, &j) in cols.iter().enumerate() {
            full[j] = s.x[k];
        }
        Ok(full)
    };
    if passive.iter().any(|&p| p) {
        y = sub_solve(&passive)?;
    }
    let scale = a.norm().max(f64::MIN_POSITIVE) * b1.norm().max(1.0);
    let tol = 1e-10 * scale;
    let mut steps = 0;
    loop {
        let w = a.transpose() * (&b1 - a * &y);
        let candidate = (0..n)
            .filter(|&j| bounded[j] && !passive[j] && w[j] > tol)
            .max_by(|&i, &j| w[i].total_cmp(&w[j]));
        let Some(j) = candidate else { break };
        passive[j] = true;
        loop {
            steps += 1;
            if steps > MAX_ACTIVE_SET_STEPS * n.max(1) {
                return Err(LsqError::NoConvergence);
            }
            let s = sub_solve(&passive)?;
            let blocking: Vec<usize> = (0..n)
                .filter(|&k| bounded[k] && passive[k] && s[k] <= 0.0)
                .collect();
            if blocking.is_empty() {
                y = s;
                break;
            }
            let alpha = blocking
                .iter()
                .map(|&k| {
                    let d = y[k] - s[k];
                    if d > 0.0 {
                        y[k] / d
                    } else {
                        0.0
                    }
                })
                .fold(1.0_f64, f64::min)
                .clamp(0.0, 1.0);
            y += (&s - &y) * alpha;
            for k in 0..n {
                if bounded[k] && passive[k] && y[k] <= 1e-15 * (1.0 + y.amax()) {
                    y[k] = 0.0;
                    passive[k] = false;
                }
            }
        }
    }
    let x = &y + &shift;
    let residual_norm = (a * &x - b).norm();
    let rank = solve(a, b)?.rank;
    Ok(LsqFit {
        x,
        residual_norm,
        rank,
    })
}

/// The optimality conditions of the bounded problem at `x` (residual `r = A·x − b`): with
/// `g = Aᵀ r`, `g_j ≈ 0` where `x_j` is strictly inside its bounds, `g_j ≥ 0` at a lower bound,
/// `g_j ≤ 0` at an upper bound (within `tol`).
fn kkt_holds(
    a: &DMatrix<f64>,
    r: &DVector<f64>,
    x: &DVector<f64>,
    lo: &DVector<f64>,
    hi: &DVector<f64>,
    tol: f64,
) -> bool {
    (0..x.len()).all(|j| {
        let g = a.column(j).dot(r);
        let at_lo = x[j] <= lo[j];
        let at_hi = x[j] >= hi[j];
        match (at_lo, at_hi) {
            (true, true) => true,
            (true, false) => g >= -tol,
            (false, true) => g <= tol,
            (false, false) => g.abs() <= tol,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn random(rows: usize, cols: usize, seed: u64) -> DMatrix<f64> {
        let mut rng = Rng::new(seed);
        DMatrix::from_fn(rows, cols, |_, _| rng.normal())
    }

    #[test]
    fn an_exact_system_is_recovered() {
        let a = random(12, 4, 1);
        let truth = DVector::from_vec(vec![1.5, -2.0, 0.25, 7.0]);
        let b = &a * &truth;
        let fit = solve(&a, &b).unwrap();
        assert_eq!(fit.rank, 4);
        assert!((fit.x - truth).amax() < 1e-12);
        assert!(fit.residual_norm < 1e-12);
    }

    #[test]
    fn a_noisy_line_matches_the_normal_equations() {
        // y = 3 + 0.5 t + noise: the SVD solution equals (AᵀA)⁻¹Aᵀb.
        let mut rng = Rng::new(2);
        let t: Vec<f64> = (0..50).map(|k| k as f64 * 0.1).collect();
        let a = DMatrix::from_fn(50, 2, |i, j| if j == 0 { 1.0 } else { t[i] });
        let b = DVector::from_fn(50, |i, _| 3.0 + 0.5 * t[i] + 0.1 * rng.normal());
        let fit = solve(&a, &b).unwrap();
        let ata = a.transpose() * &a;
        let normal = ata.try_inverse().unwrap() * a.transpose() * &b;
        assert!((&fit.x - normal).amax() < 1e-10, "{}", fit.x);
        assert!((fit.x[0] - 3.0).abs() < 0.1 && (fit.x[1] - 0.5).abs() < 0.05);
        // The residual is orthogonal to the columns.
        let r = &a * &fit.x - &b;
        assert!((a.transpose() * r).amax() < 1e-10);
    }

    #[test]
    fn a_rank_deficient_system_gives_the_minimum_norm_solution() {
        // Two identical columns: only their sum is determined; the minimum-norm solution splits
        // it equally.
        let a = DMatrix::from_row_slice(3, 2, &[1.0, 1.0, 2.0, 2.0, 3.0, 3.0]);
        let b = DVector::from_vec(vec![2.0, 4.0, 6.0]);
        let fit = solve(&a, &b).unwrap();
        assert_eq!(fit.rank, 1);
        assert!((fit.x[0] - 1.0).abs() < 1e-12 && (fit.x[1] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn bounds_that_do_not_bind_change_nothing() {
        let a = random(20, 3, 3);
        let b = DVector::from_fn(20, |i, _| (i as f64).sin());
        let free = solve(&a, &b).unwrap();
        let lo = free.x.map(|v| v - 1.0);
        let hi = free.x.map(|v| v + 1.0);
        let fit = solve_bounded(&a, &b, &lo, &hi).unwrap();
        assert!((fit.x - free.x).amax() < 1e-9);
    }

    #[test]
    fn binding_bounds_give_the_constrained_optimum() {
        let a = random(30, 3, 4);
        let truth = DVector::from_vec(vec![2.0, -1.0, 0.5]);
        let b = &a * &truth;
        // x0 ≤ 1 and x1 ≥ 0 both bind; x2 is free.
        let lo = DVector::from_vec(vec![f64::NEG_INFINITY, 0.0, f64::NEG_INFINITY]);
        let hi = DVector::from_vec(vec![1.0, f64::INFINITY, f64::INFINITY]);
        let fit = solve_bounded(&a, &b, &lo, &hi).unwrap();
        assert!((fit.x[0] - 1.0).abs() < 1e-12, "{}", fit.x);
        assert!(fit.x[1].abs() < 1e-12, "{}", fit.x);
        // Optimal over x2 given the active bounds: no feasible point nearby does better.
        let cost = |x: &DVector<f64>| (&a * x - &b).norm();
        let best = cost(&fit.x);
        assert!((best - fit.residual_norm).abs() < 1e-12);
        let mut rng = Rng::new(5);
        for _ in 0..500 {
            let mut p = fit.x.clone();
            for i in 0..3 {
                p[i] = (p[i] + 0.05 * rng.normal()).clamp(lo[i], hi[i]);
            }
            assert!(cost(&p) >= best - 1e-12);
        }
    }

    #[test]
    fn lower_bounds_give_the_same_optimum_as_the_box_solver() {
        let a = random(40, 5, 7);
        let truth = DVector::from_vec(vec![2.0, -1.0, 0.5, -0.3, 1.0]);
        let b = &a * &truth;
        // x1 ≥ 0 and x3 ≥ 0 bind, x0 ≥ 1 does not, x2 and x4 are free.
        let lo = DVector::from_vec(vec![1.0, 0.0, f64::NEG_INFINITY, 0.0, f64::NEG_INFINITY]);
        let hi = DVector::from_element(5, f64::INFINITY);
        let ls = solve_lower_bounded(&a, &b, &lo).unwrap();
        let cd = solve_bounded(&a, &b, &lo, &hi).unwrap();
        assert!((&ls.x - &cd.x).amax() < 1e-8, "{} vs {}", ls.x, cd.x);
        assert_eq!(ls.x[1], 0.0);
        assert_eq!(ls.x[3], 0.0);
        // Unbinding bounds give the free solution.
        let loose = DVector::from_element(5, -100.0);
        let ls = solve_lower_bounded(&a, &b, &loose).unwrap();
        assert!((ls.x - truth).amax() < 1e-10);
    }

    #[test]
    fn bad_inputs_are_refused() {
        let a = random(4, 2, 6);
        let b = DVector::from_vec(vec![1.0, 2.0, 3.0, 4.0]);
        assert!(matches!(
            solve(&a, &DVector::from_vec(vec![1.0, 2.0])),
            Err(LsqError::Dimensions(_))
        ));
        assert!(matches!(
            solve(&DMatrix::zeros(0, 0), &DVector::zeros(0)),
            Err(LsqError::Dimensions(_))
        ));
        let mut nan = a.clone();
        nan[(1, 1)] = f64::NAN;
        assert_eq!(solve(&nan, &b), Err(LsqError::NonFinite("A")));
        let lo = DVector::from_vec(vec![0.0, 2.0]);
        let hi = DVector::from_vec(vec![1.0, 1.0]);
        assert_eq!(
            solve_bounded(&a, &b, &lo, &hi),
            Err(LsqError::EmptyBound {
                index: 1,
                lo: 2.0,
                hi: 1.0
            })
        );
        let short = DVector::from_vec(vec![0.0]);
        assert!(matches!(
            solve_bounded(&a, &b, &short, &hi),
            Err(LsqError::Dimensions(_))
        ));
    }
}
