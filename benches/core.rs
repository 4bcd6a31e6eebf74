//! Benchmarks of the control math: the whole 2-axis stage tick in each mode and during each
//! activity (`pi-nn` goal ≤ 1 µs, ~1 % of a 10 kHz period; each compensator ≤ 1 µs more than
//! `pi`) and one per-axis controller update.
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

//!
//! Mode `pi-pim`, waves and scans (issue 11), the loaded shared host (load average 7, other
//! engineers building), `cargo bench --bench core -- stage_tick --warm-up-time 1
//! --measurement-time 3`, criterion medians of one run; every figure the whole 2-axis tick:
//!
//! | benchmark | figure |
//! | --- | --- |
//! | `stage_tick_2axis_pi` (circle, no feedforward) | 214 ns |
//! | `stage_tick_2axis_pi_lffc` | 216 ns |
//! | `stage_tick_2axis_pi_nn` | 846 ns |
//! | `stage_tick_2axis_pi_pim` (the model of the simulated plant's sweep) | 2149 ns |
//! | `stage_tick_2axis_pi_nn_learning` (ILC) | 1028 ns |
//! | `stage_tick_2axis_pi_nn_wave` (a continuous Lissajous) | 956 ns |
//! | `stage_tick_2axis_pi_nn_scan` (200-line serpentine raster) | 924 ns |
//! | `stage_tick_2axis_pi_nn_shaped_moves_notch` | 1177 ns |
//!
//! So the compensators add to `pi`'s tick: LFFC ~0, NN 632 ns, ILC on the NN 182 ns, the
//! inverse hysteresis model 1935 ns — beyond the 1 µs per compensator. Per axis and
//! tick the inverse evaluates the model at least twice (the guess, then the Newton step that
//! lands on the root), each a pass over all 78 cells of the 12-step grid with a division per
//! cell, and advances the plays once more.

//!
//! The inverse hysteresis model per play instead of per cell (issue 11): the evaluation one
//! step per play (running sums of each play's cell weights, 12 steps instead of 78 clamps and
//! divisions), and a Newton step that stays on the linear piece it started on returned
//! without a second evaluation (1 evaluation per axis and tick instead of 2, counted with a
//! uprobe on the evaluation in this bench). The two builds' binaries alternately three
//! times, back to back, on the shared host at load average 9.6–10.8 (other engineers
//! building; the same binaries' `pi` ran 1.3–1.7× slower than in the table above),
//! `core --bench 'stage_tick_2axis_pi$|stage_tick_2axis_pi_pim' --warm-up-time 1
//! --measurement-time 3`, criterion medians (median of the three runs):
//!
//! | benchmark | before | after |
//! | --- | --- | --- |
//! | `stage_tick_2axis_pi` | 277 / 364 / 355 ns (355) | 349 / 319 / 423 ns (349) |
//! | `stage_tick_2axis_pi_pim` | 3198 / 3673 / 3339 ns (3339) | 1399 / 1455 / 1337 ns (1399) |
//!
//! The inverse model's share of the tick fell from +2.98 µs to +1.05 µs above `pi` on this
//! loaded host (2.8× less).
//!
//! The state NN variant and shaped moves with the notch, the same binary (the one with the
//! inverse above), run twice back to back at load average 10.1–10.2, `core --bench
//! 'stage_tick_2axis_pi$|stage_tick_2axis_pi_nn$|stage_tick_2axis_pi_nn_state|stage_tick_2axis_pi_nn_shaped_moves_notch'
//! --warm-up-time 1 --measurement-time 3`, criterion medians:
//!
//! | benchmark | run 1 | run 2 |
//! | --- | --- | --- |
//! | `stage_tick_2axis_pi` | 264 ns | 261 ns |
//! | `stage_tick_2axis_pi_nn` (circle) | 1076 ns | 1081 ns |
//! | `stage_tick_2axis_pi_nn_state` (circle, `--variant state`) | 1082 ns | 1097 ns |
//! | `stage_tick_2axis_pi_nn_shaped_moves_notch` | 1193 ns | 1201 ns |
//!
//! The state variant adds 0.82–0.84 µs to `pi` (one 4-input net per axis and three plays,
//! where the paper's `two` evaluates its net twice near a reversal): within the 1 µs. The
//! shaped moves' tick is the `pi-nn` tick plus 110–120 ns for the shaper's three samples of
//! the plan per axis and the notch; it is over 1 µs here because the NN's own tick is
//! (1.08 µs on this host; the first table's fastest sample was 356 ns, where the same
//! difference would give ~0.47 µs, not measured). No quiet moment came to measure it on.

//!
//! The inverse model's evaluation tabled (issue 11's "each compensator ≤ 1 µs"): each play's
//! radius and lower edge computed once ([`AxisModel::new`], they cost a conversion and two
//! products per play and tick), its running sums and weights side by side in one table, the
//! cell index through `u32` (one instruction each way where `usize` ↔ `f64` was a sequence on
//! the critical path) and the play operator and clamps without `f64::max`/`min`'s NaN
//! fix-ups (the inputs are finite); outputs equal to the bit (unit test
//! `the_tabled_evaluation_equals_the_one_before`). A profile of the old tick (`perf record`
//! on this bench): the evaluation 51 % of the samples, `Stage::tick` 16 %, `observe` 3.6 %;
//! the gain schedule's `secant_slopes` does not run when the schedule is off (the default).
//! The two builds' binaries alternately, twice, back to back at load average 6.0–6.6, `core
//! --bench 'stage_tick_2axis_pi$|stage_tick_2axis_pi_pim' --warm-up-time 1
//! --measurement-time 3`, criterion medians:
//!
//! | benchmark | before | after |
//! | --- | --- | --- |
//! | `stage_tick_2axis_pi` | 164 / 159 ns | 181 / 177 ns |
//! | `stage_tick_2axis_pi_pim` | 680 / 674 ns | 509 / 510 ns |
//!
//! The inverse model's share above `pi`: +516 / +515 ns before, +327 / +332 ns after (−36 %).
//!
//! The whole `stage_tick` group, the same two binaries alternately twice (before, after,
//! before, after) at load average 5.5–6.4, `cargo bench --bench core -- stage_tick
//! --warm-up-time 1 --measurement-time 3` (the binary run directly with those arguments),
//! criterion medians; the host's noise moved the figures the change cannot touch (the NN
//! ticks) by up to ±40 % between runs:
//!
//! | benchmark | before, run 1 / 2 | after, run 1 / 2 |
//! | --- | --- | --- |
//! | `stage_tick_2axis_pi` | 215 / 215 ns | 208 / 178 ns |
//! | `stage_tick_2axis_pi_lffc` | 241 / 224 ns | 185 / 207 ns |
//! | `stage_tick_2axis_pi_pim` | 922 / 893 ns | 511 / 678 ns |
//! | `stage_tick_2axis_pi_nn` | 855 / 868 ns | 648 / 929 ns |
//! | `stage_tick_2axis_pi_nn_state` | 453 / 881 ns | 668 / 929 ns |
//! | `stage_tick_2axis_pi_nn_shaped_moves_notch` | 731 / 959 ns | 925 / 1030 ns |
//!
//! `pi-pim` above `pi`: +707 / +678 ns before, +303 / +500 ns after. The shaped moves with
//! the notch are the `pi-nn` tick plus the shaper and the notch; the change does not reach
//! them (no model is held there), and their figure follows the `pi-nn` one with the noise.
//! A profile of that tick (`perf record` on this bench): `Net::forward` 23 % of the samples
//! and `exp` 24 % (the NN's 16 sigmoids per net and tick, and the gentle profile's final
//! approach, one `exp` per plan sample, three per axis with ZVD), `Stage::tick` 12 %,
//! `MoveActivity::advance` 5 %: under 1 µs it needs a cheaper sigmoid, which changes the
//! NN's outputs (not done here).
//!
//! The hysteresis fit's grid from 12 to 16 steps (`FitConfig::default`, 78 → 136 cells;
//! the evaluation one step per play, 12 → 16): the two builds' binaries alternately, two
//! rounds of 12, 16, 12, 16 (the second with `pi` as well) at load average 1.0–1.6, `core --bench
//! 'stage_tick_2axis_pi$|stage_tick_2axis_pi_pim' --warm-up-time 1 --measurement-time 3`,
//! criterion medians (this host ran `pi` at 244–269 ns, against 164–215 ns in the runs
//! above):
//!
//! | benchmark | 12 steps | 16 steps |
//! | --- | --- | --- |
//! | `stage_tick_2axis_pi` | 248 / 244 ns | 269 / 265 ns |
//! | `stage_tick_2axis_pi_pim` | 690 / 607 / 604 / 598 ns | 751 / 728 / 827 / 742 ns |
//! | `stage_tick_2axis_pi_pim_moves` | 713 / 691 / 701 / 687 ns | 835 / 831 / 816 / 775 ns |
//! | `stage_tick_2axis_pi_pim_moves_model_feedback` | 776 / 769 / 770 / 812 ns | 933 / 891 / 1132 / 839 ns |
//! | `stage_tick_2axis_pi_pim_moves_model_feedback_feedforward` | 1726 / 1792 / 1866 / 1799 ns | 2163 / 2082 / 2243 / 2214 ns |
//!
//! On the medians of the four runs +18–23 % on the ticks that evaluate the model (`pi-pim`
//! 606 → 747 ns, its moves 696 → 824, with the model feedback 773 → 912, with its
//! feedforward too 1796 → 2189); `pi-pim` stays under 1 µs. The
//! fit's gain for it: residual RMS 0.16–0.18 → 0.07–0.09 µm, the 2 Hz circle's max error
//! 0.57–0.64 → 0.39–0.48 µm (`pas_core::hysteresis::FitConfig`).
//!
//! [`AxisModel::new`]: pas::core::hysteresis::AxisModel::new

// Per-axis index loops mirror the per-DOF equations.
#![allow(clippy::needless_range_loop)]

use criterion::{black_box, criterion_group, criterion_main, BatchSize, Criterion};
use pas::core::compensator::NnVariant;
use pas::core::controller::AxisController;
use pas::core::hysteresis::{sweep_and_fit, FitConfig};
use pas::core::ilc::{Correction, IlcConfig, Learner, MAX_BINS};
use pas::core::lffc::LffcConfig;
use pas::core::limiter::LimiterConfig;
use pas::core::pi::PiConfig;
use pas::core::raster::Raster;
use pas::core::runner;
use pas::core::stage::{ActivityKind, Command, PlantFacts, Stage, StageConfig, Trajectory};
use pas::core::wave::{AxisWave, Shape, Wave};
use pas::core::{Mode, AXES};
use pas::plant::sim::{SimConfig, SimPlant};
use pas::plant::Plant;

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

/// A stage on the default simulated plant (real hysteresis) whose model was swept and fitted
/// as `calibrate --hysteresis` does it, tracking the circle in `pi-pim`.
fn pim_stage() -> Stage {
    pim_stage_with(&StageConfig::default())
}

/// [`pim_stage`] with `cfg`.
fn pim_stage_with(cfg: &StageConfig) -> Stage {
    let mut plant = SimPlant::new(&SimConfig::default(), DT, 1);
    let mut stage = Stage::new(cfg, plant.facts(), 1);
    stage.apply(Command::Drive { duty: [0.5; AXES] }).unwrap();
    for _ in 0..10_000 {
        runner::step(&mut stage, &mut plant, DT);
    }
    stage.apply(Command::SetMode(Mode::Pi)).unwrap();
    stage.apply(Command::Servo(true)).unwrap();
    sweep_and_fit(&mut stage, 200_000, &FitConfig::default(), |s| {
        runner::step(s, &mut plant, DT).tick.event
    })
    .expect("the hysteresis sweep ends and fits");
    stage.apply(Command::SetMode(Mode::PiPim)).unwrap();
    stage.apply(Command::Track(circle())).unwrap();
    for _ in 0..20_000 {
        runner::step(&mut stage, &mut plant, DT);
    }
    stage
}

fn bench_stage_pi(c: &mut Criterion) {
    // The PI alone (no feedforward at all): the base the compensators add to.
    let mut stage = trained_stage();
    stage.apply(Command::Stop).unwrap();
    stage.apply(Command::SetMode(Mode::Pi)).unwrap();
    stage.apply(Command::Track(circle())).unwrap();
    bench_tick(c, "stage_tick_2axis_pi", stage);
}

fn bench_stage_pi_pim(c: &mut Criterion) {
    // PI + the inverse hysteresis model: per axis a Newton inverse of the model and the
    // model's state advanced with its output, every tick.
    bench_tick(c, "stage_tick_2axis_pi_pim", pim_stage());
}

/// `pi-pim` moves (the targets of [`bench_stage_moves_shaped_notch`]), a new one applied
/// when the last has settled; with `model_feedback`, the PI in µm through the model's
/// inverse (`[stage.model_feedback]`): per axis and tick the regularized inverse besides the
/// feedforward's (one or two model evaluations when warm-started on slow motion, see
/// `pas_core::model_feedback`'s cost); with `feedforward`, around the reference's inverse
/// (`[stage.model_feedback] feedforward`; without it, the default, the reference's inverse
/// is not computed and the base is the model's output at duty 0).
fn bench_pim_moves(c: &mut Criterion, name: &str, model_feedback: bool, feedforward: bool) {
    let mut cfg = StageConfig::default();
    cfg.model_feedback.enabled = model_feedback;
    cfg.model_feedback.feedforward = feedforward;
    let mut stage = pim_stage_with(&cfg);
    stage.apply(Command::Stop).unwrap();
    let mut pos = stage.status().position_um;
    let mut k = 0;
    c.bench_function(name, |b| {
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

fn bench_stage_pi_pim_moves(c: &mut Criterion) {
    bench_pim_moves(c, "stage_tick_2axis_pi_pim_moves", false, false);
    bench_pim_moves(
        c,
        "stage_tick_2axis_pi_pim_moves_model_feedback",
        true,
        false,
    );
    bench_pim_moves(
        c,
        "stage_tick_2axis_pi_pim_moves_model_feedback_feedforward",
        true,
        true,
    );
}

fn bench_stage_wave(c: &mut Criterion) {
    // `pi-nn` during a continuous Lissajous wave (a sine per axis, one clock): the wave's
    // sampling every tick instead of the trajectory's.
    let mut stage = trained_stage();
    stage.apply(Command::Stop).unwrap();
    let sine = |amplitude_um: f64, freq_hz: f64| AxisWave {
        shape: Shape::Sine {
            amplitude_um,
            freq_hz,
        },
        offset_um: 9.25,
        phase_rad: 0.0,
    };
    let wave = Wave {
        axes: [Some(sine(5.0, 2.0)), Some(sine(4.0, 3.0))],
        cycles: None,
    };
    stage.start_wave(&wave).unwrap();
    bench_tick(c, "stage_tick_2axis_pi_nn_wave", stage);
}

fn bench_stage_scan(c: &mut Criterion) {
    // `pi-nn` during a serpentine raster scan (200 lines of 12 µm at 20 lines/s, 10 s of
    // loop time), started again when it ends: the raster's sampling and its per-line errors;
    // a restart's approach is a few hundred of the 100 000 ticks of a scan.
    let mut stage = trained_stage();
    stage.apply(Command::Stop).unwrap();
    let raster = Raster {
        x_um: [3.0, 15.0],
        y_um: [4.0, 14.0],
        lines: 200,
        line_rate_hz: 20.0,
        serpentine: true,
        turnaround_fraction: 0.15,
    };
    stage.apply(Command::Scan(raster)).unwrap();
    let mut pos = stage.status().position_um;
    c.bench_function("stage_tick_2axis_pi_nn_scan", |b| {
        b.iter(|| {
            if stage.activity().kind() == ActivityKind::Idle {
                stage.apply(Command::Scan(raster)).unwrap();
            }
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

fn bench_stage_state_nn(c: &mut Criterion) {
    // `pi-nn` with the state-aware variant (`train --variant state`): one 4-input net per
    // axis on the reference and three play offsets of it, the plays advanced every tick.
    let mut cfg = StageConfig::default();
    cfg.nn.variant = NnVariant::State;
    let stage = trained_stage_with(&cfg);
    assert_eq!(stage.compensator().config().variant, NnVariant::State);
    bench_tick(c, "stage_tick_2axis_pi_nn_state", stage);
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
    bench_stage_state_nn,
    bench_stage_pi,
    bench_stage_pi_lffc,
    bench_stage_pi_pim,
    bench_stage_pi_pim_moves,
    bench_stage_wave,
    bench_stage_scan,
    bench_stage_moves_shaped_notch,
    bench_stage_learning,
    bench_ilc_period_end,
    bench_controller
);
criterion_main!(benches);
