//! Re-runs the calibration of the simulated X axis to the paper's section 2 and prints the
//! table (paper vs fit), the fitted components and the loops sampled between the points.
//!
//! ```text
//! cargo run --release -p pas-plant --example calibrate -- [--restarts N] [--evals N]
//!     [--seed N] [--refine] [--ablation]
//! ```
//!
//! By default it starts from the hand-made [`pas_plant::calibration::initial_guess`] and, with
//! the default options (40 restarts × 4000 evaluations, seed 1, about 30 s), ends at the
//! default X axis ([`pas_plant::sim::x_axis_hysteresis`]); paste the printed components there
//! to adopt another fit. `--refine` starts from the current default instead. `--ablation`
//! also fits shapes with fewer bands (one α band; α band + narrow loops) to show what each
//! band buys.

use pas_plant::calibration::{
    fit, hysteresis_cost, initial_guess, reversible_share, BandShape, FitOptions, FitResult,
    FitShape, Quantity, StaticAxis, FIT_BANDS, PAPER_TARGETS,
};
use pas_plant::sim::preisach::Density;
use pas_plant::sim::{x_axis_hysteresis, DriverParams, HysteresisParams};

const ONE_BAND: [BandShape; 1] = [FIT_BANDS[0]];
const TWO_BANDS: [BandShape; 2] = [FIT_BANDS[0], FIT_BANDS[1]];

fn main() {
    let mut opt = FitOptions::default();
    let (mut refine, mut ablation) = (false, false);
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut number = |name: &str| -> u64 {
            match args.next().and_then(|v| v.parse().ok()) {
                Some(v) => v,
                None => {
                    eprintln!("{name} needs a number");
                    std::process::exit(2)
                }
            }
        };
        match a.as_str() {
            "--restarts" => opt.restarts = number("--restarts") as usize,
            "--evals" => opt.evals_per_run = number("--evals") as usize,
            "--seed" => opt.seed = number("--seed"),
            "--refine" => refine = true,
            "--ablation" => ablation = true,
            other => {
                eprintln!("unknown argument {other}");
                std::process::exit(2)
            }
        }
    }
    let driver = DriverParams::default();
    let start = if refine {
        x_axis_hysteresis()
    } else {
        initial_guess()
    };
    if ablation {
        for (name, bands) in [
            ("one α band + reversible", &ONE_BAND[..]),
            ("α band + narrow loops + reversible", &TWO_BANDS[..]),
        ] {
            let mut s = start.clone();
            let reversible = s.components.pop();
            s.components.truncate(bands.len());
            s.components.extend(reversible);
            let r = fit(
                &s,
                &driver,
                &FitOptions {
                    shape: FitShape { bands },
                    ..opt
                },
            );
            let (duty, pos) = worst(&r);
            println!(
                "{name}: cost {:.3}, worst duty error {duty:.3}, worst position error \
                 {pos:.2} µm",
                r.cost
            );
        }
    }
    let (c0, _) = hysteresis_cost(&start, &driver);
    println!("start cost {c0:.4}");
    let r = fit(&start, &driver, &opt);
    let (duty, pos) = worst(&r);
    println!(
        "fit cost {:.4} after {} evaluations (worst duty error {duty:.4}, worst position \
         error {pos:.3} µm)\n",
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

/// Worst duty error and worst position error of a fit against the paper.
fn worst(r: &FitResult) -> (f64, f64) {
    let (mut duty, mut pos) = (0.0f64, 0.0f64);
    for (t, v) in PAPER_TARGETS.iter().zip(r.values) {
        match t.quantity {
            Quantity::Duty => duty = duty.max((v - t.paper).abs()),
            Quantity::PositionUm => pos = pos.max((v - t.paper).abs()),
        }
    }
    (duty, pos)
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
