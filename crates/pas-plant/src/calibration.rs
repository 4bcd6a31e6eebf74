//! Calibration of the simulated hysteresis to the paper's section 2: the measured numbers
//! ([`PAPER_TARGETS`]), the quasi-static procedures that reproduce them on a Preisach
//! operator ([`evaluate`]), and the fit of the density's parameters ([`fit`], an in-house
//! Nelder–Mead with restarts). `examples/calibrate.rs` re-runs the fit and prints the table.
//!
//! # Procedures (quasi-static: the hysteresis is rate independent, creep and the mode are
//! settled)
//! - **PTP sequence** (Fig. 4): from negative saturation, up to 15 µm (duty → `ptp_up_15`),
//!   up to duty 1 (30 µm), down to 15 µm (`ptp_down_15`), down to 10 µm, up to 15 µm
//!   (`ptp_from_10_15`).
//! - **Fig. 5 loop**: from negative saturation up to 16 µm, down to 2 µm, then trajectory 1
//!   up to 16 µm and trajectory 2 down to 2 µm (a closed minor loop by return-point memory).
//!   Read on it: the positions at the LFFC's duty 0.59 (`traj1_at_059`, `traj2_at_059`), the
//!   duties that hold 10 µm (`traj1_10`, `traj2_10`), and the LFFC line through the duty at
//!   2 µm reached from above and at 16 µm reached from below, evaluated at 10 µm
//!   (`lffc_10`).

use crate::sim::preisach::{Anchor, Component, Density, Preisach};
use crate::sim::{DriverParams, HysteresisParams};
use pas_core::rng::Rng;

/// What a target measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quantity {
    /// A duty (0..1).
    Duty,
    /// A position, µm.
    PositionUm,
}

/// One number of the paper's section 2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Target {
    /// Short key (see the module docs for the procedure).
    pub key: &'static str,
    /// What the paper says it is.
    pub description: &'static str,
    /// Duty or position.
    pub quantity: Quantity,
    /// The paper's value.
    pub paper: f64,
}

/// The paper's section-2 numbers, in the order [`evaluate`] returns them.
pub const PAPER_TARGETS: [Target; 8] = [
    Target {
        key: "ptp_up_15",
        description: "duty reaching 15 µm from below (Fig. 4, 0 → 15 µm)",
        quantity: Quantity::Duty,
        paper: 0.79,
    },
    Target {
        key: "ptp_down_15",
        description: "duty reaching 15 µm from the top (Fig. 4, 30 → 15 µm)",
        quantity: Quantity::Duty,
        paper: 0.55,
    },
    Target {
        key: "ptp_from_10_15",
        description: "duty reaching 15 µm from 10 µm (Fig. 4, 15 → 10 → 15 µm)",
        quantity: Quantity::Duty,
        paper: 0.65,
    },
    Target {
        key: "traj1_at_059",
        description: "position at LFFC duty 0.59 on trajectory 1 (Fig. 5, 2 → 16 µm)",
        quantity: Quantity::PositionUm,
        paper: 6.4,
    },
    Target {
        key: "traj2_at_059",
        description: "position at LFFC duty 0.59 on trajectory 2 (Fig. 5, 16 → 2 µm)",
        quantity: Quantity::PositionUm,
        paper: 13.8,
    },
    Target {
        key: "traj1_10",
        description: "duty holding 10 µm on trajectory 1",
        quantity: Quantity::Duty,
        paper: 0.75,
    },
    Target {
        key: "traj2_10",
        description: "duty holding 10 µm on trajectory 2",
        quantity: Quantity::Duty,
        paper: 0.48,
    },
    Target {
        key: "lffc_10",
        description: "LFFC line through (2 µm from above, 16 µm from below) at 10 µm",
        quantity: Quantity::Duty,
        paper: 0.59,
    },
];

/// Fig. 5's turning points, µm.
pub const FIG5_LOW_UM: f64 = 2.0;
/// Fig. 5's upper turning point, µm.
pub const FIG5_HIGH_UM: f64 = 16.0;
/// The LFFC duty of the paper's Fig. 5 example at 10 µm.
pub const LFFC_DUTY_AT_10: f64 = 0.59;

/// A quasi-static model of one axis: the Preisach operator seen through the driver's static
/// duty → voltage map.
#[derive(Debug, Clone, Copy)]
pub struct StaticAxis {
    op: Preisach,
    voltage_min_v: f64,
    voltage_span_v: f64,
}

impl StaticAxis {
    /// From negative saturation (duty 0, 0 µm).
    pub fn new(density: Density, driver: &DriverParams) -> StaticAxis {
        StaticAxis {
            op: Preisach::new(density),
            voltage_min_v: driver.voltage_min_v,
            voltage_span_v: driver.voltage_max_v - driver.voltage_min_v,
        }
    }

    /// Applies `duty` (the branch from the current state to it) and returns the position, µm.
    pub fn apply(&mut self, duty: f64) -> f64 {
        self.op
            .apply(self.voltage_min_v + duty * self.voltage_span_v)
    }

    /// Current duty.
    pub fn duty(&self) -> f64 {
        (self.op.input_v() - self.voltage_min_v) / self.voltage_span_v
    }

    /// Current position, µm.
    pub fn position_um(&self) -> f64 {
        self.op.output_um()
    }

    /// Position the branch from the current state reaches at `duty`, without moving.
    pub fn peek(&self, duty: f64) -> f64 {
        let mut c = *self;
        c.apply(duty)
    }

    /// Moves monotonically from the current duty until the position is `target_um` (by
    /// bisection on the branch); returns the duty. If the target is beyond the end of the
    /// range the duty saturates at 0 or 1.
    pub fn move_to(&mut self, target_um: f64) -> f64 {
        let here = self.position_um();
        let d0 = self.duty();
        let (mut lo, mut hi) = if target_um >= here {
            (d0, 1.0)
        } else {
            (0.0, d0)
        };
        let up = target_um >= here;
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            let y = self.peek(mid);
            // Along either branch the position grows with the duty.
            if y < target_um {
                lo = mid
            } else {
                hi = mid
            }
        }
        let d = if up { hi } else { lo };
        self.apply(d);
        d
    }
}

/// Runs the section-2 procedures on a static model; returns the values in the order of
/// [`PAPER_TARGETS`].
pub fn evaluate(density: Density, driver: &DriverParams) -> [f64; 8] {
    let fresh = StaticAxis::new(density, driver);
    // PTP sequence.
    let mut a = fresh;
    let ptp_up_15 = a.move_to(15.0);
    a.apply(1.0);
    let ptp_down_15 = a.move_to(15.0);
    a.move_to(10.0);
    let ptp_from_10_15 = a.move_to(15.0);
    // Fig. 5 loop.
    let mut b = fresh;
    b.move_to(FIG5_HIGH_UM);
    let d_low = b.move_to(FIG5_LOW_UM);
    let traj1_at_059 = b.peek(LFFC_DUTY_AT_10);
    let traj1_10 = {
        let mut c = b;
        c.move_to(10.0)
    };
    let d_high = b.move_to(FIG5_HIGH_UM);
    let traj2_at_059 = b.peek(LFFC_DUTY_AT_10);
    let traj2_10 = {
        let mut c = b;
        c.move_to(10.0)
    };
    let lffc_10 = d_low + (d_high - d_low) * (10.0 - FIG5_LOW_UM) / (FIG5_HIGH_UM - FIG5_LOW_UM);
    [
        ptp_up_15,
        ptp_down_15,
        ptp_from_10_15,
        traj1_at_059,
        traj2_at_059,
        traj1_10,
        traj2_10,
        lffc_10,
    ]
}

/// The fit's error scale per quantity: a duty error of 0.01 weighs as much as a position
/// error of 0.2 µm (on the steep part of the loop 0.01 duty is about 2 µm, elsewhere 0.1 µm).
const DUTY_SCALE: f64 = 0.01;
const POSITION_SCALE_UM: f64 = 0.2;

/// Weighted squared error of `values` against the paper.
pub fn cost(values: &[f64; 8]) -> f64 {
    PAPER_TARGETS
        .iter()
        .zip(values)
        .map(|(t, v)| {
            let s = match t.quantity {
                Quantity::Duty => DUTY_SCALE,
                Quantity::PositionUm => POSITION_SCALE_UM,
            };
            ((v - t.paper) / s).powi(2)
        })
        .sum()
}

/// Minimises `f` from `x0` by the Nelder–Mead simplex method (standard coefficients:
/// reflection 1, expansion 2, contraction ½, shrink ½), with initial steps `step`, for at
/// most `max_evals` evaluations. Returns the best point and its value.
pub fn nelder_mead(
    f: &mut dyn FnMut(&[f64]) -> f64,
    x0: &[f64],
    step: &[f64],
    max_evals: usize,
) -> (Vec<f64>, f64) {
    let n = x0.len();
    let mut simplex: Vec<Vec<f64>> = Vec::with_capacity(n + 1);
    simplex.push(x0.to_vec());
    for i in 0..n {
        let mut x = x0.to_vec();
        x[i] += step[i];
        simplex.push(x);
    }
    let mut values: Vec<f64> = simplex.iter().map(|x| f(x)).collect();
    let mut evals = n + 1;
    while evals < max_evals {
        // Order.
        let mut idx: Vec<usize> = (0..=n).collect();
        idx.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
        simplex = idx.iter().map(|&i| simplex[i].clone()).collect();
        values = idx.iter().map(|&i| values[i]).collect();
        if (values[n] - values[0]).abs() <= 1e-12 * (1.0 + values[0].abs()) {
            break;
        }
        let centroid: Vec<f64> = (0..n)
            .map(|j| simplex[..n].iter().map(|x| x[j]).sum::<f64>() / n as f64)
            .collect();
        let along = |t: f64| -> Vec<f64> {
            (0..n)
                .map(|j| centroid[j] + t * (simplex[n][j] - centroid[j]))
                .collect()
        };
        let xr = along(-1.0);
        let fr = f(&xr);
        evals += 1;
        if fr < values[0] {
            let xe = along(-2.0);
            let fe = f(&xe);
            evals += 1;
            if fe < fr {
                simplex[n] = xe;
                values[n] = fe;
            } else {
                simplex[n] = xr;
                values[n] = fr;
            }
        } else if fr < values[n - 1] {
            simplex[n] = xr;
            values[n] = fr;
        } else {
            let (xc, fc) = if fr < values[n] {
                let xc = along(-0.5);
                let fc = f(&xc);
                (xc, fc)
            } else {
                let xc = along(0.5);
                let fc = f(&xc);
                (xc, fc)
            };
            evals += 1;
            if fc < values[n].min(fr) {
                simplex[n] = xc;
                values[n] = fc;
            } else {
                let best = simplex[0].clone();
                for i in 1..=n {
                    for (x, b) in simplex[i].iter_mut().zip(&best) {
                        *x = b + 0.5 * (*x - b);
                    }
                    values[i] = f(&simplex[i]);
                }
                evals += n;
            }
        }
    }
    let best = (0..=n)
        .min_by(|&a, &b| values[a].total_cmp(&values[b]))
        .unwrap_or(0);
    (simplex[best].clone(), values[best])
}

/// Number of fit-vector entries per band: log weight, location (duty), log excess scale,
/// smallest width (duty), log excess width spread.
const PARAMS_PER_BAND: usize = 5;

/// One band of the fitted shape: its anchor and the floors the fit respects.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BandShape {
    /// The coordinate its bump lies on.
    pub anchor: Anchor,
    /// Smallest logistic scale, V.
    pub scale_min_v: f64,
    /// Smallest spread of loop widths, V.
    pub width_span_min_v: f64,
}

/// The shape the fit adjusts: the bands of [`FIT_BANDS`] followed by a reversible
/// (zero-width, diagonal) part. Why these floors: without them the fit collapses a band into
/// a single relay of huge weight — a cliff in every branch that matches the paper's sparse
/// numbers exactly and no real actuator does. A scale of 2 V (0.01 duty) still allows a
/// slope of about 200 µm per unit duty, what the paper's 10 → 15 µm between duty 0.75 and
/// 0.79 implies; the α band's switch-down thresholds must spread over tens of volts (the
/// downward branches have no cliffs either); reversible strain is smooth and nearly linear.
pub const FIT_BANDS: [BandShape; 3] = [
    // Concentrated switch-up thresholds: the steep part of every upward branch.
    BandShape {
        anchor: Anchor::Alpha,
        scale_min_v: 2.0,
        width_span_min_v: 30.0,
    },
    // Narrow loops around mid-range: how fast a branch leaves a turning point.
    BandShape {
        anchor: Anchor::Center,
        scale_min_v: 8.0,
        width_span_min_v: 10.0,
    },
    // Wide loops near the top of the range: the upper part of the major loop.
    BandShape {
        anchor: Anchor::Center,
        scale_min_v: 8.0,
        width_span_min_v: 10.0,
    },
];

/// Smallest logistic scale of the reversible part, V.
pub const REVERSIBLE_SCALE_MIN_V: f64 = 30.0;

/// A list of bands + a reversible part, encoded as a free vector (duty units for locations,
/// logs of the excess over the floors for positive quantities), so the simplex moves freely.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitShape {
    /// The bands, in the order of the hysteresis components; the reversible part follows.
    pub bands: &'static [BandShape],
}

impl FitShape {
    /// The shape of the default stage: [`FIT_BANDS`] + reversible.
    pub const STANDARD: FitShape = FitShape { bands: &FIT_BANDS };

    /// Length of the fit vector.
    pub fn len(&self) -> usize {
        self.bands.len() * PARAMS_PER_BAND + 3
    }

    /// Whether the vector is empty (never: the reversible part is always there).
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Encodes `h`: its first components in the order of the bands, its last component as
    /// the reversible part.
    pub fn encode(&self, h: &HysteresisParams, driver: &DriverParams) -> Vec<f64> {
        let span = driver.voltage_max_v - driver.voltage_min_v;
        let to_duty = |v: f64| (v - driver.voltage_min_v) / span;
        let above = |v: f64, floor: f64| ((v - floor) / span).max(1e-6).ln();
        let mut x = Vec::with_capacity(self.len());
        for (k, band) in self.bands.iter().enumerate() {
            let c = h.components.get(k).copied().unwrap_or_default();
            x.push(c.weight.max(1e-9).ln());
            x.push(to_duty(c.center_v));
            x.push(above(c.scale_v, band.scale_min_v));
            x.push(c.width_min_v / span);
            x.push(above(c.width_max_v - c.width_min_v, band.width_span_min_v));
        }
        let r = h.components.last().copied().unwrap_or_default();
        x.push(r.weight.max(1e-9).ln());
        x.push(to_duty(r.center_v));
        x.push(above(r.scale_v, REVERSIBLE_SCALE_MIN_V));
        x
    }

    /// Decodes a fit vector into hysteresis parameters with the given stroke; the weights
    /// are rescaled to sum to 1 (only their ratios matter).
    pub fn decode(&self, x: &[f64], driver: &DriverParams, stroke_um: f64) -> HysteresisParams {
        let span = driver.voltage_max_v - driver.voltage_min_v;
        let to_v = |d: f64| driver.voltage_min_v + d * span;
        let mut components: Vec<Component> = self
            .bands
            .iter()
            .enumerate()
            .map(|(k, band)| {
                let b = &x[k * PARAMS_PER_BAND..(k + 1) * PARAMS_PER_BAND];
                let width_min_v = b[3].max(0.0) * span;
                Component {
                    weight: b[0].exp(),
                    anchor: band.anchor,
                    center_v: to_v(b[1]),
                    scale_v: band.scale_min_v + b[2].exp() * span,
                    width_min_v,
                    width_max_v: width_min_v + band.width_span_min_v + b[4].exp() * span,
                }
            })
            .collect();
        let r = &x[self.bands.len() * PARAMS_PER_BAND..];
        components.push(Component {
            weight: r[0].exp(),
            anchor: Anchor::Center,
            center_v: to_v(r[1]),
            scale_v: REVERSIBLE_SCALE_MIN_V + r[2].exp() * span,
            width_min_v: 0.0,
            width_max_v: 0.0,
        });
        let total: f64 = components.iter().map(|c| c.weight).sum();
        if total.is_finite() && total > 0.0 {
            for c in &mut components {
                c.weight /= total;
            }
        }
        HysteresisParams {
            stroke_um,
            components,
        }
    }

    /// Penalty keeping the bumps' locations on the driver's range, where the data can say
    /// something about them (a bump centred outside would put most of its weight on relays
    /// that never switch), the reversible share above [`REVERSIBLE_SHARE_MIN`], and the log
    /// weights from drifting off together.
    pub fn penalty(&self, x: &[f64], h: &HysteresisParams, driver: &DriverParams) -> f64 {
        let margin = 0.0;
        let location: f64 = h
            .components
            .iter()
            .map(|c| {
                let out = (driver.voltage_min_v - margin - c.center_v)
                    .max(c.center_v - driver.voltage_max_v - margin)
                    .max(0.0);
                (out / 5.0).powi(2)
            })
            .sum();
        let mean_log_weight = (0..=self.bands.len())
            .map(|k| x[k * PARAMS_PER_BAND])
            .sum::<f64>()
            / (self.bands.len() + 1) as f64;
        let share = reversible_share(h, driver);
        let reversible = ((REVERSIBLE_SHARE_MIN - share).max(0.0) / 0.01).powi(2);
        location + reversible + 1e-4 * mean_log_weight.powi(2)
    }
}

/// Smallest share of the stroke the fit leaves to the reversible part: the lattice's
/// intrinsic piezoelectric strain is linear and reversible, so a real actuator moves at once
/// (a few µm per unit duty) after every reversal; a purely hysteretic model would start every
/// branch with zero slope.
pub const REVERSIBLE_SHARE_MIN: f64 = 0.15;

/// Share of the major loop's stroke carried by the last (reversible) component.
pub fn reversible_share(h: &HysteresisParams, driver: &DriverParams) -> f64 {
    let full = |c: &Component| c.weight * c.everett(driver.voltage_max_v, driver.voltage_min_v);
    let total: f64 = h.components.iter().map(full).sum();
    match h.components.last() {
        Some(r) if total > 0.0 => full(r) / total,
        _ => 0.0,
    }
}

/// The hand-made starting point of the fit (shares and locations read off the paper's
/// numbers by eye: a steep switch-up band near duty 0.77, a broad background, wide loops near
/// the top, a reversible part). [`fit`] from here with [`FitOptions::default`] gives the
/// default X axis, [`crate::sim::x_axis_hysteresis`].
pub fn initial_guess() -> HysteresisParams {
    let c = |weight, anchor, center_v, scale_v, width_min_v, width_max_v| Component {
        weight,
        anchor,
        center_v,
        scale_v,
        width_min_v,
        width_max_v,
    };
    HysteresisParams {
        stroke_um: 30.0,
        components: vec![
            c(7.0, Anchor::Alpha, 54.0, 1.6, 20.0, 90.0),
            c(18.0, Anchor::Center, 40.0, 24.0, 0.0, 80.0),
            c(5.0, Anchor::Center, 80.0, 15.0, 40.0, 80.0),
            c(5.0, Anchor::Center, 0.0, 60.0, 0.0, 0.0),
        ],
    }
}

/// Result of [`fit`].
#[derive(Debug, Clone)]
pub struct FitResult {
    /// The fitted hysteresis.
    pub hysteresis: HysteresisParams,
    /// Its values, in the order of [`PAPER_TARGETS`].
    pub values: [f64; 8],
    /// Its cost ([`cost`]).
    pub cost: f64,
    /// Evaluations used.
    pub evaluations: usize,
}

/// Cost of a hysteresis (infinite if it does not build).
pub fn hysteresis_cost(h: &HysteresisParams, driver: &DriverParams) -> (f64, Option<[f64; 8]>) {
    match Density::new(
        &h.components,
        driver.voltage_min_v,
        driver.voltage_max_v,
        h.stroke_um,
    ) {
        Ok(d) => {
            let v = evaluate(d, driver);
            let c = cost(&v);
            (if c.is_finite() { c } else { f64::INFINITY }, Some(v))
        }
        Err(_) => (f64::INFINITY, None),
    }
}

/// Options of [`fit`].
#[derive(Debug, Clone, Copy)]
pub struct FitOptions {
    /// Nelder–Mead runs after the first; each starts from the best point so far, perturbed
    /// at random (seeded) by up to the initial step sizes.
    pub restarts: usize,
    /// Evaluations per run.
    pub evals_per_run: usize,
    /// Seed of the perturbations.
    pub seed: u64,
    /// The shape to fit.
    pub shape: FitShape,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            restarts: 40,
            evals_per_run: 4000,
            seed: 1,
            shape: FitShape::STANDARD,
        }
    }
}

/// Fits `opt.shape` from `start` (components in the shape's band order, the last one the
/// reversible part; missing ones start at defaults) to the paper's numbers by Nelder–Mead
/// with seeded random restarts.
pub fn fit(start: &HysteresisParams, driver: &DriverParams, opt: &FitOptions) -> FitResult {
    let stroke = start.stroke_um;
    let shape = opt.shape;
    let mut evaluations = 0usize;
    let mut objective = |v: &[f64]| {
        evaluations += 1;
        let h = shape.decode(v, driver, stroke);
        hysteresis_cost(&h, driver).0 + shape.penalty(v, &h, driver)
    };
    let step: Vec<f64> = (0..shape.len())
        .map(|i| match i % PARAMS_PER_BAND {
            1 | 3 => 0.04,
            _ => 0.5,
        })
        .collect();
    let mut rng = Rng::new(opt.seed);
    let (mut best_x, mut best) = nelder_mead(
        &mut objective,
        &shape.encode(start, driver),
        &step,
        opt.evals_per_run,
    );
    for run in 0..opt.restarts {
        // Alternate wide jumps (to leave a basin) and local re-opening of the simplex.
        let jump = if run % 2 == 0 { 1.0 } else { 0.2 };
        let x0: Vec<f64> = best_x
            .iter()
            .zip(&step)
            .map(|(x, s)| x + jump * s * rng.uniform_in(-1.0, 1.0))
            .collect();
        let (x, fx) = nelder_mead(&mut objective, &x0, &step, opt.evals_per_run);
        if fx < best {
            best = fx;
            best_x = x;
        }
    }
    let hysteresis = shape.decode(&best_x, driver, stroke);
    let (cost, values) = hysteresis_cost(&hysteresis, driver);
    FitResult {
        hysteresis,
        values: values.unwrap_or([f64::NAN; 8]),
        cost,
        evaluations,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::x_axis_hysteresis;

    fn density(h: &HysteresisParams, d: &DriverParams) -> Density {
        Density::new(&h.components, d.voltage_min_v, d.voltage_max_v, h.stroke_um).unwrap()
    }

    #[test]
    fn the_default_x_axis_is_the_fit_of_the_paper() {
        let d = DriverParams::default();
        let values = evaluate(density(&x_axis_hysteresis(), &d), &d);
        for (t, v) in PAPER_TARGETS.iter().zip(values) {
            let tol = match t.quantity {
                Quantity::Duty => 0.005,
                Quantity::PositionUm => 0.05,
            };
            assert!((v - t.paper).abs() < tol, "{}: {v} vs {}", t.key, t.paper);
        }
        assert!(reversible_share(&x_axis_hysteresis(), &d) >= REVERSIBLE_SHARE_MIN - 1e-3);
    }

    #[test]
    fn the_initial_guess_is_far_from_the_paper() {
        // So the fit, not the starting point, is what matches the paper.
        let d = DriverParams::default();
        assert!(hysteresis_cost(&initial_guess(), &d).0 > 50.0);
    }

    #[test]
    fn nelder_mead_finds_the_rosenbrock_minimum() {
        let mut f = |x: &[f64]| (1.0 - x[0]).powi(2) + 100.0 * (x[1] - x[0] * x[0]).powi(2);
        let (x, fx) = nelder_mead(&mut f, &[-1.2, 1.0], &[0.1, 0.1], 5000);
        assert!(fx < 1e-8, "{fx}");
        assert!(
            (x[0] - 1.0).abs() < 1e-3 && (x[1] - 1.0).abs() < 1e-3,
            "{x:?}"
        );
    }

    #[test]
    fn fit_shape_round_trips() {
        let d = DriverParams::default();
        let h = x_axis_hysteresis();
        let shape = FitShape::STANDARD;
        let back = shape.decode(&shape.encode(&h, &d), &d, h.stroke_um);
        for (a, b) in h.components.iter().zip(&back.components) {
            assert_eq!(a.anchor, b.anchor);
            for (x, y) in [
                (a.center_v, b.center_v),
                (a.scale_v, b.scale_v),
                (a.width_min_v, b.width_min_v),
                (a.width_max_v, b.width_max_v),
            ] {
                assert!((x - y).abs() < 1e-6, "{x} vs {y}");
            }
        }
    }

    /// Re-runs the whole calibration from the hand-made guess (slow in the debug profile:
    /// `cargo test --release -p pas-plant -- --ignored refit`).
    #[test]
    #[ignore]
    fn refit_from_the_initial_guess_reproduces_the_default() {
        let d = DriverParams::default();
        let r = fit(&initial_guess(), &d, &FitOptions::default());
        assert!(r.cost < 1e-3, "cost {}", r.cost);
        let ours = evaluate(density(&x_axis_hysteresis(), &d), &d);
        for (a, b) in r.values.iter().zip(ours) {
            assert!((a - b).abs() < 0.01, "{a} vs {b}");
        }
    }
}
