//! Benchmarks of the control math: the whole 2-axis `pi-nn` stage tick (goal ≤ 1 µs, ~1 % of
//! a 10 kHz period) and one per-axis controller update.
//!
//! NN layers on nalgebra (`SMatrix` weights, issue 8 item 7), before / after on the shared
//! 2-core host (load ≈ 7–12 from parallel builds), `--warm-up-time 1 --measurement-time 3`,
//! the two builds' binaries run alternately twice; the figure is the fastest criterion sample
//! (time / iterations) over both runs, since medians moved by 2× with the host's load:
//!
//! | benchmark | before | after |
//! | --- | --- | --- |
//! | `stage_tick_2axis_pi_nn` | 396 ns | 356 ns |
//! | `stage_tick_2axis_pi_lffc` | 68.7 ns | 68.2 ns |
//! | `axis_controller_update_pi_nn` | 13.1 ns | 13.8 ns |
//!
//! An interleaved in-process comparison of the old and new `Compensator` (same binary,
//! fastest of 400 batches of 100 calls): output of both axes 320 ns vs 322 ns (old), BPG step
//! of both axes 577 ns vs 585 ns (old). The first nalgebra version (generic fixed-size dot
//! products and iterators) cost +12 % on the output and 2× on the BPG step; the forward pass
//! now sums over slices of the matrices' column storage.

//!
//! Shaped moves, the lag lead and the notch (issue 10), before / after on the same host under
//! load (load average 5–6 on 2 cores, other engineers building), `--warm-up-time 1
//! --measurement-time 3`, the two builds' binaries run alternately four times; the figure
//! is the median of the four criterion estimates (the loaded host runs the `pi-nn` circle
//! tick ~2.2× slower than the quiet-host figure above). Before, the moves bench ran the same
//! gentle moves unshaped (its notch setting did not exist yet):
//!
//! | benchmark | before | after |
//! | --- | --- | --- |
//! | `stage_tick_2axis_pi_nn` (circle) | 798 ns | 775 ns |
//! | `stage_tick_2axis_pi_lffc` (circle) | 196 ns | 202 ns |
//! | `stage_tick_2axis_pi_nn_shaped_moves_notch` | 885 ns | 1068 ns |
//! | `axis_controller_update_pi_nn` | 30 ns | 34 ns |
//!
//! A shaped move samples its plan three times per axis per tick (ZVD), each in the gentle
//! profile's final approach with an `exp`: about +180 ns for both axes here, +20 %.

//!
//! Iterative learning (issue 11), same loaded host (load 2.4–3.8), `--warm-up-time 1
//! --measurement-time 3`, criterion medians:
//!
//! | benchmark | figure |
//! | --- | --- |
//! | `stage_tick_2axis_pi_nn` (circle, this run) | 615 ns |
//! | `stage_tick_2axis_pi_nn_learning` (the same circle, learning) | 551 ns |
//! | `ilc_end_period_1024_bins` (the tick that ends a period, extra) | 11.7 µs → 8.0 µs |
//!
//! Learning adds nothing measurable to the average tick (observing is O(1); the two figures
//! differ by the host's noise). The tick that ends a period runs the table's update and
//! zero-phase filter, O(bins): 8.0 µs extra for a full 1024-bin table (a 2 Hz circle; a
//! 20 Hz sine has 500 bins), 8 % of a 10 kHz period, once per period — after replacing the
//! filter's two divisions per bin by wrapping indices (11.7 µs before).

// Per-axis index loops mirror the per-DOF equations.
#![allow(clippy::needless_range_loop)]

use criterion::{black_box, criterion_group, criterion_main, BatchSize, Criterion};
use pas::core::controller::AxisController;
use pas::core::ilc::{Correction, IlcConfig, Learner, MAX_BINS};
use pas::core::lffc::LffcConfig;
use pas::core::limiter::LimiterConfig;
use pas::core::pi::PiConfig;
use pas::core::stage::{ActivityKind, Command, PlantFacts, Stage, StageConfig, Trajectory};
use pas::core::{Mode, AXES};

const DT: f64 = 1e-4;

/// The benchmarked trajectory: a 7.5 µm circle at 2 Hz around the workspace centre, long
/// enough never to end during a run.
fn circle() -> Trajectory {
    Trajectory::Circle {
        radius_um: 7.5,
        freq_hz: 2.0,
        center_um: [9.25, 9.25],
        cycles: 1e5,
    }
}

/// A stage in `pi-nn` with a trained compensator, tracking a circle; the measurement follows
/// the reference with a small lag so every part (turning values, NN, PI) works.
fn trained_stage() -> Stage {
    trained_stage_with(&StageConfig::default())
}

/// [`trained_stage`] with `cfg`.
fn trained_stage_with(cfg: &StageConfig) -> Stage {
    let facts = PlantFacts {
        safe_duty: [0.5; AXES],
        resolution_um: 0.061,
    };
    let mut stage = Stage::new(cfg, facts, 1);
    stage.apply(Command::Servo(true)).unwrap();
    // Train briefly against a lagging linear plant so the compensator counts as trained.
    let mut pos = [0.0; AXES];
    let step = |stage: &mut Stage, pos: &mut [f64; AXES]| {
        let t = stage.tick(Some(*pos), DT);
        for a in 0..AXES {
            pos[a] += (30.0 * t.duty[a] - pos[a]) * 0.1;
        }
    };
    for _ in 0..10 {
        step(&mut stage, &mut pos);
    }
    stage
        .apply(Command::StartTraining {
            axes: [true, true],
            budget_s: 2.0,
        })
        .unwrap();
    for _ in 0..25_000 {
        step(&mut stage, &mut pos);
    }
    assert!(stage.status().trained);
    stage.apply(Command::SetMode(Mode::PiNn)).unwrap();
    stage.apply(Command::Track(circle())).unwrap();
    for _ in 0..20_000 {
        step(&mut stage, &mut pos);
    }
    stage
}

/// Benchmarks `stage.tick` with a measurement that follows the reference with a lag.
fn bench_tick(c: &mut Criterion, name: &str, mut stage: Stage) {
    let mut pos = stage.status().position_um;
    c.bench_function(name, |b| {
        b.iter(|| {
            let t = stage.tick(Some(black_box(pos)), DT);
            for a in 0..AXES {
                pos[a] += (t.sample.reference_um[a] - pos[a]) * 0.2;
            }
            black_box(t.duty)
        })
    });
}

fn bench_stage(c: &mut Criterion) {
    let stage = trained_stage();
    bench_tick(c, "stage_tick_2axis_pi_nn", stage);
}

fn bench_stage_pi_lffc(c: &mut Criterion) {
    // The same tick without the NN, to show what the compensator costs.
    let mut stage = trained_stage();
    stage.apply(Command::Stop).unwrap();
    stage.apply(Command::SetMode(Mode::PiLffc)).unwrap();
    stage.apply(Command::Track(circle())).unwrap();
    bench_tick(c, "stage_tick_2axis_pi_lffc", stage);
}

/// Targets of the benchmarked moves: 1–15 µm long, up and down.
const MOVE_TARGETS_UM: [f64; 6] = [3.0, 15.0, 10.0, 16.0, 5.0, 12.0];

fn bench_stage_moves_shaped_notch(c: &mut Criterion) {
    // `pi-nn` moves with the input shaper (ZVD, the default) and the notch on both axes; a
    // new move is applied when the last one has settled, so the figure includes planning a
    // move once every few hundred ticks.
    let mut cfg = StageConfig::default();
    for n in cfg.shaping.notch.iter_mut() {
        n.enabled = true;
    }
    let mut stage = trained_stage_with(&cfg);
    stage.apply(Command::Stop).unwrap();
    let mut pos = stage.status().position_um;
    let mut k = 0;
    c.bench_function("stage_tick_2axis_pi_nn_shaped_moves_notch", |b| {
        b.iter(|| {
            if stage.activity().kind() == ActivityKind::Idle {
                k = (k + 1) % MOVE_TARGETS_UM.len();
                let target = MOVE_TARGETS_UM[k];
                stage
                    .apply(Command::Move {
                        target_um: [Some(target), Some(target + 1.0)],
                    })
                    .unwrap();
            }
            let t = stage.tick(Some(black_box(pos)), DT);
            for a in 0..AXES {
                pos[a] += (t.sample.reference_um[a] - pos[a]) * 0.2;
            }
            black_box(t.duty)
        })
    });
}

fn bench_stage_learning(c: &mut Criterion) {
    // `pi-nn` on the circle with iterative learning on: the per-tick observation and the
    // correction read every tick, and once per period (5000 ticks at 2 Hz) the table's
    // update and filter.
    let mut stage = trained_stage();
    stage.apply(Command::Stop).unwrap();
    stage
        .apply(Command::LearnTrack {
            traj: circle(),
            learn: true,
        })
        .unwrap();
    bench_tick(c, "stage_tick_2axis_pi_nn_learning", stage);
}

fn bench_ilc_period_end(c: &mut Criterion) {
    // The period-end update alone (a full table of MAX_BINS bins, the filter one period of
    // the 600 Hz mode wide), on a learner that observed a period: the extra cost of the one
    // tick in a period that runs it.
    let start = Correction::zero(MAX_BINS);
    let mut observed = Learner::new(
        &IlcConfig::default(),
        start,
        0.5,
        [1.25e-3; AXES],
        [600.0; AXES],
    );
    for i in 0..5000u64 {
        let theta = i as f64 / 5000.0 * std::f64::consts::TAU;
        observed.observe(theta, [1e-4 * (i % 7) as f64, -1e-4 * (i % 5) as f64]);
    }
    c.bench_function("ilc_end_period_1024_bins", |b| {
        b.iter_batched_ref(
            || observed,
            |learner| {
                learner.end_period();
                black_box(learner.correction().peak(0))
            },
            BatchSize::SmallInput,
        )
    });
}

fn bench_controller(c: &mut Criterion) {
    let mut ctrl = AxisController::new(
        LffcConfig::default(),
        PiConfig::default(),
        LimiterConfig::default(),
        0.5,
    );
    let mut k = 0u64;
    c.bench_function("axis_controller_update_pi_nn", |b| {
        b.iter(|| {
            k = k.wrapping_add(1);
            let r = 9.0 + (k % 1000) as f64 * 1e-3;
            black_box(ctrl.update(
                Mode::PiNn,
                black_box(r),
                black_box(r),
                black_box(r - 0.05),
                black_box(0.01),
                DT,
            ))
        })
    });
}

criterion_group!(
    benches,
    bench_stage,
    bench_stage_pi_lffc,
    bench_stage_moves_shaped_notch,
    bench_stage_learning,
    bench_ilc_period_end,
    bench_controller
);
criterion_main!(benches);
