use super::*;
use crate::rng::Rng;

/// A duty sequence of ramps between random turning points in `[lo, hi]`, `per` samples per
/// unit duty, after one full-range excursion (lo → hi → lo).
fn random_sweep(rng: &mut Rng, lo: f64, hi: f64, turns: usize) -> Vec<f64> {
    let mut points = vec![0.5 * (lo + hi), lo, hi, lo];
    for _ in 0..turns {
        points.push(lo + (hi - lo) * rng.uniform());
    }
    let mut u = Vec::new();
    for w in points.windows(2) {
        let n = ((w[1] - w[0]).abs() * 400.0).ceil().max(1.0) as usize;
        for i in 1..=n {
            u.push(w[0] + (w[1] - w[0]) * i as f64 / n as f64);
        }
    }
    u
}

/// A model of grid `m` over the range of `duty` (as the fit lays its grid), random weights.
fn random_model(rng: &mut Rng, duty: &[f64], m: usize) -> AxisModel {
    let lo = duty.iter().cloned().fold(f64::INFINITY, f64::min);
    let hi = duty.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let step = (hi - lo) / (m as f64 - 1.0);
    let weights: Vec<f64> = (0..cell_count(m))
        .map(|_| {
            if rng.uniform() < 0.3 {
                0.0
            } else {
                40.0 * rng.uniform()
            }
        })
        .collect();
    AxisModel::new(lo - step / 2.0, step, m, 1.5, 3.0, &weights).unwrap()
}

#[test]
fn the_play_operator_follows_only_beyond_its_radius() {
    // Up from 0 with r = 0.1: stays until the input passes 0.1, then lags it by 0.1.
    let mut z = 0.0;
    for (u, expect) in [
        (0.05, 0.0),
        (0.3, 0.2),
        (0.25, 0.2),
        (0.05, 0.15),
        (0.2, 0.15),
    ] {
        z = play(z, u, 0.1);
        assert!((z - expect).abs() < 1e-12, "u {u}: {z} vs {expect}");
    }
}

#[test]
fn the_inverse_undoes_the_model_on_random_sweeps() {
    let mut rng = Rng::new(11);
    for trial in 0..20 {
        let duty = random_sweep(&mut rng, 0.15, 0.85, 30);
        let model = random_model(&mut rng, &duty, 4 + trial % 9);
        let y = model.simulate(&duty);
        // The inverse, fed the model's output, with its own state advanced by its answers.
        let mut s = model.state_at(duty[0]);
        let mut guess = duty[0];
        let mut worst = 0.0_f64;
        for (i, &target) in y.iter().enumerate() {
            let u = model.inverse(&s, target, guess);
            model.observe(&mut s, u);
            guess = u;
            worst = worst.max((u - duty[i]).abs());
        }
        assert!(worst < 1e-6, "trial {trial}: P⁻¹(P(u)) off by {worst} duty");
    }
}

#[test]
fn the_inverse_saturates_at_the_ends_of_the_duty_range() {
    let mut rng = Rng::new(12);
    let duty = random_sweep(&mut rng, 0.2, 0.8, 5);
    let model = random_model(&mut rng, &duty, 6);
    let s = model.state_at(0.5);
    assert_eq!(model.inverse(&s, 1e6, 0.5), 1.0);
    assert_eq!(model.inverse(&s, -1e6, 0.5), 0.0);
    assert_eq!(model.inverse(&s, f64::NAN, 0.4), 0.4);
}

#[test]
fn the_fit_recovers_a_known_model_from_its_own_data() {
    let mut rng = Rng::new(13);
    let duty = random_sweep(&mut rng, 0.2, 0.8, 60);
    let truth = random_model(&mut rng, &duty, 6);
    let y = truth.simulate(&duty);
    let cfg = FitConfig {
        grid: 6,
        ridge: 0.0,
        min_slope_um_per_duty: 1.0,
        ..FitConfig::default()
    };
    let fit = fit_axis(&duty, &y, 0, &cfg).unwrap();
    let m = fit.model;
    assert!((m.u_min() - truth.u_min()).abs() < 1e-12);
    assert!((m.step() - truth.step()).abs() < 1e-12);
    assert!(
        (m.linear() - truth.linear()).abs() < 1e-6,
        "{} vs {}",
        m.linear(),
        truth.linear()
    );
    assert!((m.offset_um() - truth.offset_um()).abs() < 1e-6);
    for (c, (a, b)) in m.weights().iter().zip(truth.weights()).enumerate() {
        assert!((a - b).abs() < 1e-5, "cell {c}: {a} vs {b}");
    }
    assert!(fit.rms_um < 1e-6 && fit.max_um < 1e-5, "{fit:?}");
}

#[test]
fn the_fit_keeps_the_model_invertible() {
    // A relation no increasing model can follow (the position falls as the duty rises,
    // plus noise): the constraints hold, so the fitted model is still invertible.
    let mut rng = Rng::new(14);
    let duty = random_sweep(&mut rng, 0.1, 0.9, 20);
    let y: Vec<f64> = duty
        .iter()
        .map(|u| 20.0 - 15.0 * u + 0.2 * rng.normal())
        .collect();
    let cfg = FitConfig::default();
    let fit = fit_axis(&duty, &y, 0, &cfg).unwrap();
    assert!(
        fit.model.linear() >= cfg.min_slope_um_per_duty - 1e-12,
        "{}",
        fit.model.linear()
    );
    assert!(fit.model.weights().iter().all(|w| *w >= 0.0));
    // Strictly increasing in the next duty at any state.
    let s = fit.model.state_at(0.5);
    let mut last = f64::NEG_INFINITY;
    for k in 0..=100 {
        let y = fit.model.output(&s, k as f64 / 100.0);
        assert!(y > last);
        last = y;
    }
    // And it is the constrained optimum, not an unconstrained fit clamped into the bounds
    // afterwards (which is invertible too): without the ridge the squared residual is the
    // objective, a convex quadratic, so no feasible step of one parameter lowers it.
    let cfg = FitConfig { ridge: 0.0, ..cfg };
    let m = fit_axis(&duty, &y, 0, &cfg).unwrap().model;
    let sse = |m: &AxisModel| -> f64 {
        m.simulate(&duty)
            .iter()
            .zip(&y)
            .map(|(a, b)| (a - b) * (a - b))
            .sum()
    };
    let best = sse(&m);
    let with = |offset: f64, linear: f64, w: &[f64]| {
        AxisModel::new(m.u_min(), m.step(), m.grid(), offset, linear, w).unwrap()
    };
    let d = 1e-3;
    let mut steps = vec![
        with(m.offset_um() + d, m.linear(), m.weights()),
        with(m.offset_um() - d, m.linear(), m.weights()),
        with(m.offset_um(), m.linear() + d, m.weights()),
    ];
    if m.linear() - d >= cfg.min_slope_um_per_duty {
        steps.push(with(m.offset_um(), m.linear() - d, m.weights()));
    }
    for c in 0..m.weights().len() {
        for sign in [1.0, -1.0] {
            let mut w = m.weights().to_vec();
            w[c] += sign * d;
            if w[c] >= 0.0 {
                steps.push(with(m.offset_um(), m.linear(), &w));
            }
        }
    }
    for (k, stepped) in steps.iter().enumerate() {
        let e = sse(stepped);
        assert!(
            e >= best * (1.0 - 1e-9),
            "step {k} lowers the residual: {e} < {best}"
        );
    }
}

#[test]
fn bad_fits_and_models_are_refused() {
    let flat = vec![0.5; 1000];
    let y = vec![3.0; 1000];
    assert!(matches!(
        fit_axis(&flat, &y, 0, &FitConfig::default()),
        Err(FitError::NoRange(_))
    ));
    assert!(matches!(
        fit_axis(&flat[..10], &y[..10], 0, &FitConfig::default()),
        Err(FitError::TooFewSamples(10, _))
    ));
    let mut nan = flat.clone();
    nan[3] = f64::NAN;
    assert_eq!(
        fit_axis(&nan, &y, 0, &FitConfig::default()),
        Err(FitError::NonFinite)
    );
    let w = vec![1.0; cell_count(4)];
    assert!(AxisModel::new(0.1, 0.2, 4, 0.0, 1.0, &w).is_ok());
    assert!(matches!(
        AxisModel::new(0.1, 0.2, 4, 0.0, 0.0, &w),
        Err(ModelError::NotInvertible(_))
    ));
    let mut neg = w.clone();
    neg[2] = -0.1;
    assert!(matches!(
        AxisModel::new(0.1, 0.2, 4, 0.0, 1.0, &neg),
        Err(ModelError::NotInvertible(_))
    ));
    assert!(matches!(
        AxisModel::new(0.1, 0.2, 4, 0.0, 1.0, &w[1..]),
        Err(ModelError::Shape(_))
    ));
    assert!(matches!(
        AxisModel::new(0.1, 0.2, 1, 0.0, 1.0, &w[..1]),
        Err(ModelError::Shape(_))
    ));
}

#[test]
fn the_record_is_bounded() {
    let mut r = SweepRecord::default();
    for k in 0..SWEEP_CAPACITY {
        assert!(r.push([k as f64; 2], [1.0; 2]));
    }
    assert!(r.is_full());
    assert!(!r.push([0.0; 2], [0.0; 2]));
    assert_eq!(r.len(), SWEEP_CAPACITY);
    r.clear();
    assert!(r.is_empty());
}

thread_local! {
    /// Evaluations of the model made by [`AxisModel::inverse`] on this thread.
    static EVALUATIONS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

/// Counts one evaluation of the model in [`AxisModel::inverse`].
pub(super) fn count_evaluation() {
    EVALUATIONS.with(|c| c.set(c.get() + 1));
}

fn evaluations() -> usize {
    EVALUATIONS.with(|c| c.get())
}

/// The model's output and one-sided slopes at `u` from `prev` summed cell by cell, as the
/// module docs write it (one clamp per cell): the reference the one-step-per-play
/// [`AxisModel::evaluate`] is checked against.
fn direct_output_and_slopes(m: &AxisModel, prev: &ModelState, u: f64) -> (f64, f64, f64) {
    let h = m.step;
    let mut y = m.offset_um + m.linear * u;
    let (mut up, mut down) = (m.linear, m.linear);
    let mut index = 0;
    for k in 0..m.grid {
        let r = m.radius(k);
        let moves_up = u - r >= prev.z[k];
        let moves_down = u + r <= prev.z[k];
        let zk = play(prev.z[k], u, r);
        for q in 0..m.grid - k {
            let w = m.weights[index];
            index += 1;
            let c = m.u_min + (2 * q + k) as f64 * h / 2.0 + h / 2.0;
            let x = (zk - c) / h + 0.5;
            if x >= 1.0 {
                y += w * h;
                if x == 1.0 && moves_down {
                    down += w;
                }
            } else if x > 0.0 {
                y += w * h * x;
                if moves_up {
                    up += w;
                }
                if moves_down {
                    down += w;
                }
            } else if x == 0.0 && moves_up {
                up += w;
            }
        }
    }
    (y, up, down)
}

/// A state after a random history: random duties in `[0, 1]`, then a slow ramp to `end`
/// (so that some plays are pushed by the last input and some are held).
fn random_state(rng: &mut Rng, m: &AxisModel, end: f64) -> ModelState {
    let mut s = m.state_at(rng.uniform());
    for _ in 0..rng.below(12) {
        m.observe(&mut s, rng.uniform());
    }
    let from = s.last;
    for i in 1..=50 {
        m.observe(&mut s, from + (end - from) * i as f64 / 50.0);
    }
    s
}

#[test]
fn one_step_per_play_gives_the_direct_sum_over_the_cells() {
    let mut rng = Rng::new(21);
    let mut checked = 0;
    for trial in 0..300 {
        let grid = 2 + trial % (MAX_GRID - 1);
        let duty = random_sweep(&mut rng, 0.1, 0.9, 3);
        let m = random_model(&mut rng, &duty, grid);
        let end = rng.uniform();
        let s = random_state(&mut rng, &m, end);
        // The last input (where the inverse starts), next to it, anywhere, beyond the grid.
        let last = s.last;
        for u in [
            last,
            last + 1e-4,
            last - 1e-4,
            rng.uniform(),
            rng.uniform(),
            -0.2,
            1.3,
        ] {
            let e = m.evaluate(&s, u);
            let (y, up, down) = direct_output_and_slopes(&m, &s, u);
            assert!(
                (e.y - y).abs() < 1e-12,
                "trial {trial} u {u}: {} vs {y}",
                e.y
            );
            assert!(
                (e.up - up).abs() < 1e-12,
                "trial {trial} u {u}: up {} vs {up}",
                e.up
            );
            assert!(
                (e.down - down).abs() < 1e-12,
                "trial {trial} u {u}: down {} vs {down}",
                e.down
            );
            // Within its room the output is linear with the slope on that side.
            for (slope, room, sign) in [(e.up, e.room_up, 1.0), (e.down, e.room_down, -1.0)] {
                assert!(room >= 0.0, "trial {trial} u {u}: room {room}");
                for f in [0.5, 0.999] {
                    let du = sign * f * room.min(0.05);
                    let (y2, _, _) = direct_output_and_slopes(&m, &s, u + du);
                    let linear = e.y + sign * slope * du.abs();
                    assert!(
                        (y2 - linear).abs() < 1e-9,
                        "trial {trial} u {u} du {du}: {y2} vs {linear} (room {room})"
                    );
                }
            }
            checked += 1;
        }
    }
    assert_eq!(checked, 300 * 7);
}

/// The inverse as it was before the evaluation took one step per play: Newton / bisection on
/// the direct sum, each step evaluated (the count of evaluations the change saves).
fn direct_inverse(m: &AxisModel, state: &ModelState, reference_um: f64, guess: f64) -> f64 {
    let (mut lo, mut hi) = (0.0_f64, 1.0_f64);
    let mut u = guess;
    for _ in 0..INVERSE_ITERATIONS {
        count_evaluation();
        let (y, up, down) = direct_output_and_slopes(m, state, u);
        let g = y - reference_um;
        let slope = if g < 0.0 { up } else { down };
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
        u = if slope > 0.0 && newton > lo && newton < hi {
            newton
        } else {
            0.5 * (lo + hi)
        };
    }
    u
}

#[test]
fn the_inverse_meets_its_tolerance_and_usually_needs_one_evaluation() {
    // A slow reference as the stage's loop sees it (the circle moves the duty by ~3e-4 per
    // tick): the model's output along a fine random sweep, inverted tick by tick from the
    // last answer, the state advanced with it. Every answer inside the duty range meets the
    // tolerance; most ticks take one evaluation (the Newton step from the last duty stays
    // within the linear piece it starts on), the direct search took two.
    let mut rng = Rng::new(22);
    let (mut calls, mut fast, mut direct) = (0usize, 0usize, 0usize);
    for trial in 0..12 {
        let coarse = random_sweep(&mut rng, 0.15, 0.85, 20);
        let m = random_model(&mut rng, &coarse, 12);
        // 3e-4 duty per sample.
        let duty: Vec<f64> = coarse
            .windows(2)
            .flat_map(|w| (0..8).map(move |i| w[0] + (w[1] - w[0]) * i as f64 / 8.0))
            .collect();
        let y = m.simulate(&duty);
        let mut s = m.state_at(duty[0]);
        let mut worst = 0.0_f64;
        for &target in &y {
            let guess = s.last;
            let before = evaluations();
            let u = m.inverse(&s, target, guess);
            fast += evaluations() - before;
            let before = evaluations();
            direct_inverse(&m, &s, target, guess);
            direct += evaluations() - before;
            calls += 1;
            if u > 0.0 && u < 1.0 {
                worst = worst.max((direct_output_and_slopes(&m, &s, u).0 - target).abs());
            }
            m.observe(&mut s, u);
        }
        assert!(
            worst <= INVERSE_TOLERANCE_UM,
            "trial {trial}: the inverse misses the reference by {worst} µm"
        );
    }
    let (fast, direct) = (fast as f64 / calls as f64, direct as f64 / calls as f64);
    eprintln!("evaluations per inverse: {fast:.3} (direct search {direct:.3}), {calls} calls");
    assert!(
        fast < 1.2,
        "{fast} evaluations per inverse (direct search {direct})"
    );
}

/// [`fit_sweep`] (the one "sweep → model" of `sweep::sweep_and_fit` and the daemon's
/// `calibrate`): the chosen axes only, each as [`fit_record`] fits it with its residual and end
/// state in the model, and a failing axis named.
#[test]
fn fit_sweep_fits_the_chosen_axes_and_names_the_one_that_fails() {
    let mut rng = Rng::new(5);
    let duty = random_sweep(&mut rng, 0.2, 0.8, 20);
    let truth = random_model(&mut rng, &duty, 6);
    let y = truth.simulate(&duty);
    let mut record = SweepRecord::default();
    for (u, y) in duty.iter().zip(&y) {
        // y's duty never moves: its fit is refused.
        assert!(record.push([*u, 0.5], [*y, 3.0]));
    }
    let cfg = FitConfig::default();
    let only_x = fit_sweep(&record, [true, false], &cfg).unwrap();
    let x = fit_record(&record, 0, &cfg).unwrap();
    assert_eq!(only_x.fits, [Some(x), None]);
    assert_eq!(only_x.model.axes, [Some(x.model), None]);
    assert_eq!(only_x.model.residual_um, [Some((x.rms_um, x.max_um)), None]);
    assert_eq!(only_x.model.swept_state, [Some(x.end_state), None]);
    let e = fit_sweep(&record, [true, true], &cfg).unwrap_err();
    assert_eq!(e.axis, 1);
    assert!(matches!(e.error, FitError::NoRange(_)), "{e}");
}

/// The running sums of each play's cell weights as [`AxisModel::new`] computed them before
/// they moved into its per-play table (for [`old_evaluate`]).
fn old_ramp_sums(m: &AxisModel) -> [f64; MAX_CELLS + MAX_GRID] {
    let (grid, step, w) = (m.grid, m.step, &m.weights);
    let mut sums = [0.0; MAX_CELLS + MAX_GRID];
    let mut cell = 0;
    for k in 0..grid {
        let n = grid - k;
        let base = cell + k;
        for q in 0..n {
            sums[base + q + 1] = sums[base + q] + w[cell + q] * step;
        }
        cell += n;
    }
    sums
}

/// The evaluation as it was before its per-play table ([`AxisModel::evaluate`] was checked
/// against the direct sum in this form): the reference the table's evaluation must equal.
fn old_evaluate(m: &AxisModel, prev: &ModelState, u: f64) -> Evaluation {
    let ramp_sums_um = old_ramp_sums(m);
    let h = m.step;
    let mut e = Evaluation {
        y: m.offset_um + m.linear * u,
        up: m.linear,
        down: m.linear,
        room_up: f64::INFINITY,
        room_down: f64::INFINITY,
    };
    let mut cell = 0;
    for k in 0..m.grid {
        let n = m.grid - k;
        let nf = n as f64;
        let r = m.radius(k);
        let p = prev.z[k];
        // A play follows the input when the input pushes it.
        let moves_up = u - r >= p;
        let moves_down = u + r <= p;
        let z = play(p, u, r);
        // Where `z` lies on the play's ramps, in cells from the lower edge of the first:
        // cell `j` holds it with the fraction `frac` covered (below the first edge: cell
        // 0, nothing covered; above the last: cell `n − 1`, all covered).
        let x = (z - (m.u_min + r)) * m.inv_step;
        let xc = x.max(0.0).min(nf);
        let j = (xc as usize).min(n - 1);
        let frac = xc - j as f64;
        let w = &m.weights[cell..cell + n];
        let sums = &ramp_sums_um[cell + k..cell + k + n + 1];
        e.y += sums[j] + w[j] * h * frac;
        // Upwards the cell `z` is in counts (`x` in `[j, j+1)`); downwards the one below
        // `z` (cell `j − 1` when `z` is on the edge `j`).
        if moves_up && x >= 0.0 && x < nf {
            e.up += w[j];
        }
        if moves_down && x > 0.0 && x <= nf {
            e.down += w[if frac == 0.0 { j - 1 } else { j }];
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
        cell += n;
    }
    e
}

/// The evaluation with its per-play table ([`Play`], [`AxisModel::ramps`]) gives what it gave
/// before, to the bit: output, both slopes and both rooms, on random models of every grid
/// size, random states and duties at the last input, next to it, anywhere and beyond the
/// grid (and the inverse and observe, which read it, with it).
#[test]
fn the_tabled_evaluation_equals_the_one_before() {
    let mut rng = Rng::new(31);
    let mut checked = 0;
    for trial in 0..400 {
        let grid = 2 + trial % (MAX_GRID - 1);
        let duty = random_sweep(&mut rng, 0.1, 0.9, 3);
        let m = random_model(&mut rng, &duty, grid);
        let end = rng.uniform();
        let s = random_state(&mut rng, &m, end);
        let last = s.last;
        // A play's edge exactly (frac = 0 on the way down) and the ends of its range.
        let edge = m.plays[1].lo + m.step;
        for u in [
            last,
            last + 1e-4,
            last - 1e-4,
            rng.uniform(),
            rng.uniform(),
            edge,
            m.u_min,
            -0.2,
            1.3,
        ] {
            let new = m.evaluate(&s, u);
            let old = old_evaluate(&m, &s, u);
            assert_eq!(
                (new.y, new.up, new.down, new.room_up, new.room_down),
                (old.y, old.up, old.down, old.room_up, old.room_down),
                "trial {trial} u {u}"
            );
            let mut a = s;
            m.observe(&mut a, u);
            let mut b = s;
            for k in 0..m.grid {
                b.z[k] = play(b.z[k], u, m.radius(k));
            }
            b.last = u;
            assert_eq!(a, b, "trial {trial} u {u}: observe");
            checked += 1;
        }
    }
    assert_eq!(checked, 400 * 9);
}
