//! Re-runs the calibration of the simulated X axis to the paper's section 2 and prints the
//! table (paper vs fit) and the fitted components.
//!
//! ```text
//! cargo run --release -p pas-plant --example calibrate [restarts] [evals-per-run] [seed] [refine]
//! ```
//!
//! It starts from the hand-made [`pas_plant::calibration::initial_guess`] (or, with `seed`
//! followed by `refine`, from the current default) and, with the default arguments, ends at
//! the default X axis ([`pas_plant::sim::x_axis_hysteresis`]); paste the printed components
//! there to adopt another fit.

use pas_plant::calibration::{
    fit, hysteresis_cost, initial_guess, reversible_share, FitOptions, Quantity, StaticAxis,
    PAPER_TARGETS,
};
use pas_plant::sim::preisach::Density;
use pas_plant::sim::{x_axis_hysteresis, DriverParams, HysteresisParams};

fn main() {
    let mut args = std::env::args().skip(1);
    let restarts: usize = args.next().and_then(|a| a.parse().ok()).unwrap_or(40);
    let evals: usize = args.next().and_then(|a| a.parse().ok()).unwrap_or(4000);
    let seed: u64 = args.next().and_then(|a| a.parse().ok()).unwrap_or(1);
    let driver = DriverParams::default();
    let start = if args.next().as_deref() == Some("refine") {
        x_axis_hysteresis()
    } else {
        initial_guess()
    };
    let (c0, _) = hysteresis_cost(&start, &driver);
    println!("start cost {c0:.4}");
    let r = fit(
        &start,
        &driver,
        &FitOptions {
            restarts,
            evals_per_run: evals,
            seed,
        },
    );
    println!(
        "fit cost {:.4} after {} evaluations\n",
        r.cost, r.evaluations
    );
    println!("| quantity | paper | fit |");
    println!("| --- | --- | --- |");
    for (t, v) in PAPER_TARGETS.iter().zip(r.values) {
        match t.quantity {
            Quantity::Duty => println!("| {} | {:.2} | {:.3} |", t.description, t.paper, v),
            Quantity::PositionUm => {
                println!("| {} | {:.1} µm | {:.2} µm |", t.description, t.paper, v)
            }
        }
    }
    println!(
        "\nreversible share of the stroke: {:.3}",
        reversible_share(&r.hysteresis, &driver)
    );
    println!("\n{:#?}", r.hysteresis.components);
    print_branches(&r.hysteresis, &driver);
}

/// Prints the major loop and the Fig. 5 loop sampled every 0.05 duty, and the steepest
/// slope of the virgin curve, to check the shape between the fitted points.
fn print_branches(h: &HysteresisParams, driver: &DriverParams) {
    let density = Density::new(
        &h.components,
        driver.voltage_min_v,
        driver.voltage_max_v,
        h.stroke_um,
    )
    .expect("fitted density builds");
    let fresh = StaticAxis::new(density, driver);
    let mut up = fresh;
    let mut top = fresh;
    top.apply(1.0);
    let mut lo = fresh;
    lo.move_to(16.0);
    lo.move_to(2.0);
    let mut hi = lo;
    hi.move_to(16.0);
    println!("\nduty | major up | major down | fig5 traj1 | fig5 traj2");
    let mut max_slope = 0.0f64;
    let mut last = 0.0;
    for i in 0..=200 {
        let d = i as f64 / 200.0;
        let y = up.apply(d);
        if i > 0 {
            max_slope = max_slope.max((y - last) * 200.0);
        }
        last = y;
        if i % 10 == 0 {
            println!(
                "{d:.2} | {y:6.2} | {:6.2} | {:6.2} | {:6.2}",
                top.peek(d),
                lo.peek(d),
                hi.peek(d)
            );
        }
    }
    println!("steepest virgin slope: {max_slope:.0} µm per unit duty");
}
