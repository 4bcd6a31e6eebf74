//! Benchmarks of the NN feedforward and its training: one forward pass (one net and the
//! two-axis compensator), one BPG step on both axes, and one trainer tick.
//!
//! NN layers on nalgebra, before / after (see `benches/core.rs` for the method: fastest
//! criterion sample over two alternating runs on the loaded shared host):
//!
//! | benchmark | before | after |
//! | --- | --- | --- |
//! | `net_forward (2-16-1, bias)` | 148 ns | 147 ns |
//! | `compensator_output_2axes (two)` | 299 ns | 316 ns |
//! | `compensator_output_2axes (two, blending after a reversal)` | 700 ns | 545 ns |
//! | `compensator_output_2axes (one)` | 222 ns | 198 ns |
//! | `compensator_output_2axes (one, blending after a reversal)` | 674 ns | 691 ns |
//! | `bpg_step_2axes (two)` | 527 ns | 534 ns |
//! | `bpg_step_2axes (one)` | 415 ns | 339 ns |
//! | `trainer_tick` | 377 ns | 386 ns |

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use pas::core::compensator::{Compensator, NnConfig, NnVariant};
use pas::core::nn::{Net, NetShape};
use pas::core::rng::Rng;
use pas::core::train::{TrainConfig, Trainer};
use pas::core::{Workspace, AXES};

/// A compensator with non-zero output weights (as after training).
fn trained(variant: NnVariant) -> Compensator {
    let cfg = NnConfig {
        variant,
        ..NnConfig::default()
    };
    let mut c = Compensator::new(&cfg, 1);
    let mut rng = Rng::new(2);
    for _ in 0..1000 {
        let r = [rng.uniform(), rng.uniform()];
        let t = [rng.uniform(), rng.uniform()];
        c.output(r, t);
        c.learn(
            r,
            t,
            [0.05 * rng.normal(), 0.05 * rng.normal()],
            [true; AXES],
        );
    }
    // End on a long falling segment from 0.9: the turning value is far from the references
    // the benchmarks use, so the output is not blended (the steady case).
    for k in 0..=60 {
        let r = 0.9 - 0.01 * k as f64;
        c.output([r, r], [0.9, 0.9]);
    }
    c
}

fn bench_nn(c: &mut Criterion) {
    let shape = NetShape {
        inputs: 2,
        hidden: NnConfig::default().hidden,
        outputs: 1,
        bias: true,
    };
    let net = Net::new(shape, &mut Rng::new(3));
    c.bench_function("nn/net_forward (2-16-1, bias)", |b| {
        b.iter(|| black_box(net.forward(black_box(&[0.3, 0.7]))))
    });

    for (name, variant) in [("two", NnVariant::Two), ("one", NnVariant::One)] {
        let mut comp = trained(variant);
        c.bench_function(&format!("nn/compensator_output_2axes ({name})"), |b| {
            b.iter(|| black_box(comp.output(black_box([0.3, 0.6]), black_box([0.1, 0.9]))))
        });
        // Just after a reversal at 0.3 (reference 0.31): both evaluations of the blend.
        let mut comp = trained(variant);
        comp.output([0.31, 0.31], [0.3, 0.3]);
        assert!(comp.last_inputs().blend.iter().all(|&w| w < 1.0));
        c.bench_function(
            &format!("nn/compensator_output_2axes ({name}, blending after a reversal)"),
            |b| b.iter(|| black_box(comp.output(black_box([0.31, 0.31]), black_box([0.3, 0.3])))),
        );
        let mut comp = trained(variant);
        c.bench_function(&format!("nn/bpg_step_2axes ({name})"), |b| {
            b.iter(|| {
                black_box(comp.learn(
                    black_box([0.3, 0.6]),
                    black_box([0.1, 0.9]),
                    black_box([1e-4, -1e-4]),
                    [true; AXES],
                ))
            })
        });
    }

    // One trainer tick in the middle of a ramp (a BPG update every 20th tick at 10 kHz, as
    // in the default configuration), against a position that follows the reference.
    let ws = Workspace::default();
    let mut comp = trained(NnVariant::Two);
    let mut trainer = Trainer::new(
        &TrainConfig {
            plateau_stop: false,
            ..TrainConfig::default()
        },
        &ws,
        [true; AXES],
        1e9,
        4,
    );
    let mut pos = [9.0; AXES];
    c.bench_function("nn/trainer_tick (with the stage's NN output)", |b| {
        b.iter(|| {
            let step = trainer.tick(black_box(pos), [0.5; AXES], &mut comp, 1e-4);
            let mut r = [0.0; AXES];
            for a in 0..AXES {
                r[a] = ws.normalize(a, step.reference_um[a]);
                pos[a] += 0.2 * (step.reference_um[a] - pos[a]);
            }
            black_box(comp.output(r, [0.5; AXES]))
        })
    });
}

criterion_group!(benches, bench_nn);
criterion_main!(benches);
