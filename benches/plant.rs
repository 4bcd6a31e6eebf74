//! Benchmarks of the simulated stage: one tick for both axes (read positions + write duties,
//! i.e. driver, Preisach hysteresis, creep, mode and encoder on each axis) with a typical
//! hysteresis memory (goal < 0.5 µs), and the Everett function of the calibrated density.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use pas::plant::sim::{SimConfig, SimPlant};
use pas::plant::Plant;

const PERIOD_S: f64 = 1e-4;

/// A plant ramped through a few nested reversals (a memory of several extrema, as after a
/// servoed move sequence; ramps, not steps, so the encoder keeps up).
fn plant_with_memory() -> SimPlant {
    let mut p = SimPlant::new(&SimConfig::default(), PERIOD_S, 1);
    let mut d = 0.0;
    for &to in &[0.95, 0.2, 0.85, 0.35, 0.75, 0.5, 0.65] {
        let from = d;
        for k in 1..=5000 {
            d = from + (to - from) * f64::from(k) / 5000.0;
            p.write_duties([d, d]).unwrap();
        }
    }
    p.read_positions().expect("no overspeed while ramping");
    p
}

fn tick(c: &mut Criterion) {
    let mut p = plant_with_memory();
    println!(
        "hysteresis memory: x {} extrema, y {} extrema",
        p.hysteresis(0).memory_len(),
        p.hysteresis(1).memory_len()
    );
    let mut k = 0u64;
    c.bench_function("sim tick, 2 axes (read + write)", |b| {
        b.iter(|| {
            k += 1;
            // A small oscillation inside the innermost loop: every few ticks a reversal.
            let d = 0.58 + 0.004 * ((k % 16) as f64 - 8.0).abs();
            let pos = p.read_positions().unwrap();
            p.write_duties(black_box([d, d])).unwrap();
            black_box(pos)
        })
    });
}

fn everett(c: &mut Criterion) {
    let p = plant_with_memory();
    let density = *p.hysteresis(0).density();
    c.bench_function("everett function, calibrated mixture", |b| {
        b.iter(|| density.everett_um(black_box(40.0), black_box(-20.0)))
    });
}

criterion_group!(benches, tick, everett);
criterion_main!(benches);
