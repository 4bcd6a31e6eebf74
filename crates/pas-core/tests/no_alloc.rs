//! Proves that the control tick allocates nothing: a counting global allocator counts the
//! allocations made on this thread while a 2-axis `pi-nn` stage ticks through the closed-loop
//! runner (`pas_core::runner::step`), while the stage
//! trains (a training tick: trainer schedule + BPG + controllers), while it identifies (the
//! identify activity's sweep), while it learns a trajectory's correction and applies it,
//! through a relative move and a reference run, a wave (a sine and a full table) and a
//! refused one, a raster scan to its end, and through an encoder fault and its reset.

// Per-axis index loops mirror the per-DOF equations.
#![allow(clippy::needless_range_loop)]

use pas_core::raster::Raster;
use pas_core::runner::{self, LoopIo};
use pas_core::shaper::ShaperKind;
use pas_core::stage::{
    ActivityKind, Command, FaultKind, Param, ParamValue, PlantFacts, Stage, StageConfig,
    StageEvent, Trajectory,
};
use pas_core::wave::{AxisWave, Shape, Table, Wave};
use pas_core::{Axes, Mode, AXES};
#[global_allocator]
static GLOBAL: pas_testkit::CountingAlloc = pas_testkit::CountingAlloc;

/// Counts the allocations (and frees) `f` makes on this thread.
fn count<F: FnOnce()>(f: F) -> u64 {
    let ((), c) = pas_testkit::count(f);
    c.allocs + c.frees
}

const DT: f64 = 1e-4;

/// A small plant with memory (a play operator, i.e. backlash hysteresis, then a lag) so the
/// trainer and the turning values see real reversals.
struct Plant {
    play_um: Axes<f64>,
    position_um: Axes<f64>,
}

impl Plant {
    fn step(&mut self, duty: Axes<f64>) {
        for a in 0..AXES {
            let x = 30.0 * duty[a];
            let half_width = 2.0;
            self.play_um[a] = self.play_um[a].clamp(x - half_width, x + half_width);
            self.position_um[a] += (self.play_um[a] - self.position_um[a]) * DT / 1e-3;
        }
    }
    fn measured(&self) -> Axes<f64> {
        let q = 0.061;
        [
            (self.position_um[0] / q).round() * q,
            (self.position_um[1] / q).round() * q,
        ]
    }
}

impl LoopIo for Plant {
    fn read_um(&mut self) -> Option<Axes<f64>> {
        Some(self.measured())
    }
    fn write_duty(&mut self, duty: Axes<f64>) -> bool {
        self.step(duty);
        true
    }
}

/// One period through pas-core's closed-loop runner (read → tick → write), as every user of
/// the stage runs it.
fn tick(stage: &mut Stage, plant: &mut Plant) {
    let s = runner::step(stage, plant, DT);
    // Keep the event (Copy) and drop the tick; no weights are handed out here.
    std::hint::black_box(s.tick.event);
}

#[test]
fn stage_and_training_ticks_do_not_allocate() {
    let cfg = StageConfig::default();
    let facts = PlantFacts {
        safe_duty: [0.5; AXES],
        resolution_um: 0.061,
    };
    let mut stage = Stage::new(&cfg, facts, 5);
    let mut plant = Plant {
        play_um: [0.0; AXES],
        position_um: [0.0; AXES],
    };
    for _ in 0..100 {
        tick(&mut stage, &mut plant);
    }

    // Training ticks: starting the training (the trainer and its training set are built in
    // the stage), then many ticks (several repetitions of the approach / step / settle
    // cycle and several BPG updates).
    stage.apply(Command::Servo(true)).unwrap();
    let n = count(|| {
        stage
            .apply(Command::StartTraining {
                axes: [true, true],
                budget_s: 1e6,
            })
            .unwrap();
        for _ in 0..32_000 {
            tick(&mut stage, &mut plant);
        }
    });
    assert_eq!(
        stage.status().activity,
        ActivityKind::Training,
        "training ended early"
    );
    assert!(
        stage.compensator().stats().updates[0] > 0,
        "no BPG update made"
    );
    assert_eq!(n, 0, "training ticks allocated {n} times");
    stage.apply(Command::StopTraining).unwrap();
    for _ in 0..10 {
        tick(&mut stage, &mut plant);
    }
    assert!(stage.status().trained);

    // Weights by value: a snapshot is a copy, a load a move; neither allocates or frees.
    let copy = stage.compensator().clone();
    let n = count(|| {
        let snapshot = stage.compensator().clone();
        stage.load_weights(copy).unwrap();
        std::hint::black_box(snapshot);
    });
    assert_eq!(n, 0, "weights snapshot and load allocated {n} times");

    // pi-nn ticks: a move and a hold, counted over many ticks.
    stage.apply(Command::SetMode(Mode::PiNn)).unwrap();
    stage
        .apply(Command::Move {
            target_um: [Some(12.0), Some(6.0)],
        })
        .unwrap();
    for _ in 0..100 {
        tick(&mut stage, &mut plant);
    }
    let n = count(|| {
        for _ in 0..20_000 {
            tick(&mut stage, &mut plant);
        }
    });
    assert_eq!(stage.status().mode, Mode::PiNn);
    assert!(stage.status().servo);
    assert_eq!(n, 0, "pi-nn ticks allocated {n} times");

    // Identification ticks: the sweep's windows, the points and the relay leave as events;
    // the activity keeps running sums only. Counted from the start through the first points.
    stage.apply(Command::SetMode(Mode::Pi)).unwrap();
    stage
        .apply(Command::Move {
            target_um: [Some(9.0), Some(9.0)],
        })
        .unwrap();
    for _ in 0..5_000 {
        tick(&mut stage, &mut plant);
    }
    let (mut points, mut ended) = (0, false);
    let n = count(|| {
        stage
            .apply(Command::Identify { axes: [true, true] })
            .unwrap();
        for _ in 0..40_000 {
            let s = runner::step(&mut stage, &mut plant, DT);
            match s.tick.event {
                Some(StageEvent::IdentifyPoint { .. }) => points += 1,
                Some(StageEvent::IdentifyDone { .. }) => ended = true,
                _ => {}
            }
        }
    });
    // This plant's play hides small excitations; the sweep still measures and may end early
    // on the excursion guard, which is allocation-free too.
    assert!(points >= 3, "only {points} identify points");
    std::hint::black_box(ended);
    assert_eq!(n, 0, "identify ticks allocated {n} times");
    stage.apply(Command::Stop).unwrap();

    // Learning ticks: starting a learning trajectory (its table is built in the stage), the
    // periods it learns (each ends in an O(bins) update in one tick), its end (the stage
    // keeps the table), then the same trajectory with the table applied unchanged.
    let circle = Trajectory::Circle {
        radius_um: 3.0,
        freq_hz: 20.0,
        center_um: [9.0, 9.0],
        cycles: 6.0,
    };
    let mut periods = 0;
    let n = count(|| {
        for learn in [true, false] {
            stage
                .apply(Command::LearnTrack {
                    traj: circle,
                    learn,
                })
                .unwrap();
            for _ in 0..30_000 {
                let s = runner::step(&mut stage, &mut plant, DT);
                if let Some(StageEvent::LearnCycle { .. }) = s.tick.event {
                    periods += 1;
                }
            }
        }
    });
    assert_eq!(
        periods, 12,
        "the learning trajectories did not run their periods"
    );
    assert_eq!(stage.learned().map(|l| l.periods), Some(6));
    assert_eq!(n, 0, "learning ticks allocated {n} times");
    // A relative move (and one refused with its numbers), then a reference run to its end.
    let mut referenced = false;
    let n = count(|| {
        stage
            .apply(Command::MoveBy {
                delta_um: [Some(-1.0), None],
            })
            .unwrap();
        let refused = stage.apply(Command::MoveBy {
            delta_um: [Some(100.0), None],
        });
        std::hint::black_box(refused.unwrap_err());
        for _ in 0..5_000 {
            tick(&mut stage, &mut plant);
        }
        stage
            .apply(Command::Reference { axes: [true, true] })
            .unwrap();
        for _ in 0..340_000 {
            let s = runner::step(&mut stage, &mut plant, DT);
            referenced |= matches!(s.tick.event, Some(StageEvent::ReferenceDone { .. }));
        }
    });
    assert!(referenced, "the reference run did not end");
    assert_eq!(
        n, 0,
        "relative move and reference ticks allocated {n} times"
    );
    // A raster scan to its end: its line events and the overall figures, and one refused
    // with its numbers (the message is formatted only off the control thread).
    stage
        .apply(Command::Move {
            target_um: [Some(9.0), Some(9.0)],
        })
        .unwrap();
    for _ in 0..20_000 {
        tick(&mut stage, &mut plant);
    }
    let raster = Raster {
        x_um: [3.0, 15.0],
        y_um: [4.0, 14.0],
        lines: 8,
        line_rate_hz: 50.0,
        serpentine: true,
        turnaround_fraction: 0.15,
    };
    let (mut starts, mut lines, mut done) = (0, 0, false);
    let n = count(|| {
        let refused = stage.apply(Command::Scan(Raster {
            line_rate_hz: 200.0,
            ..raster
        }));
        std::hint::black_box(refused.unwrap_err());
        stage.apply(Command::Scan(raster)).unwrap();
        for _ in 0..60_000 {
            let s = runner::step(&mut stage, &mut plant, DT);
            match s.tick.event {
                Some(StageEvent::ScanLineStart { .. }) => starts += 1,
                Some(StageEvent::ScanLine { .. }) => lines += 1,
                Some(StageEvent::ScanDone { .. }) => done = true,
                _ => {}
            }
        }
    });
    assert!(done && starts == 8 && lines == 8, "{starts} {lines} {done}");
    assert_eq!(n, 0, "scan ticks allocated {n} times");
    // A learning scan of three frames: the correction's update at each frame's end and the
    // approach back to the start between frames, in the tick.
    let (mut frames, mut lines, mut done) = (0, 0, false);
    let n = count(|| {
        stage
            .apply(Command::LearnScan { raster, frames: 3 })
            .unwrap();
        for _ in 0..60_000 {
            let s = runner::step(&mut stage, &mut plant, DT);
            match s.tick.event {
                Some(StageEvent::ScanFrame { .. }) => frames += 1,
                Some(StageEvent::ScanLine { .. }) => lines += 1,
                Some(StageEvent::ScanDone { .. }) => done = true,
                _ => {}
            }
        }
    });
    assert!(
        done && frames == 3 && lines == 24,
        "{frames} {lines} {done}"
    );
    assert_eq!(stage.learned_scan().map(|l| l.frames), Some(3));
    assert_eq!(n, 0, "learning scan ticks allocated {n} times");
    // Runtime parameters while holding: a gain set bumplessly, the speed, the shaper, a
    // notch switched on, a refused value (its error built without allocating).
    let n = count(|| {
        for (param, value) in [
            (Param::Kp(0), ParamValue::Number(6e-3)),
            (Param::Ti(1), ParamValue::Number(3e-3)),
            (Param::MoveSpeed, ParamValue::Number(200.0)),
            (Param::ShaperKind, ParamValue::Shaper(ShaperKind::Ei)),
            (Param::NotchEnabled(0), ParamValue::Bool(true)),
        ] {
            stage.apply(Command::SetParam { param, value }).unwrap();
            tick(&mut stage, &mut plant);
        }
        let refused = stage.apply(Command::SetParam {
            param: Param::Kp(1),
            value: ParamValue::Number(f64::NAN),
        });
        std::hint::black_box(refused.unwrap_err());
        std::hint::black_box(stage.params());
        for _ in 0..1_000 {
            tick(&mut stage, &mut plant);
        }
        assert_eq!(stage.param(Param::Kp(0)), ParamValue::Number(6e-3));
        // Back to the defaults for what follows.
        for (param, value) in [
            (Param::Kp(0), ParamValue::Number(4e-3)),
            (Param::Ti(1), ParamValue::Number(3.8e-3)),
            (Param::ShaperKind, ParamValue::Shaper(ShaperKind::Zvd)),
            (Param::NotchEnabled(0), ParamValue::Bool(false)),
        ] {
            stage.apply(Command::SetParam { param, value }).unwrap();
            tick(&mut stage, &mut plant);
        }
    });
    assert_eq!(n, 0, "parameter sets allocated {n} times");
    // A wave (a sine on x, a full table of 1024 points on y) run to its end, and one refused
    // with its numbers: the wave is built before, the stage copies it.
    let mut points = [0.0; pas_core::wave::MAX_TABLE_POINTS];
    for (k, p) in points.iter_mut().enumerate() {
        *p = 9.0 + 2.0 * (2.0 * std::f64::consts::PI * k as f64 / 1024.0).sin();
    }
    let wave = Wave {
        axes: [
            Some(AxisWave {
                shape: Shape::Sine {
                    amplitude_um: 2.0,
                    freq_hz: 20.0,
                },
                offset_um: 9.0,
                phase_rad: 0.0,
            }),
            Some(AxisWave {
                shape: Shape::Table(Table::new(1, &points, 20_480.0).unwrap()),
                offset_um: 0.0,
                phase_rad: 1.0,
            }),
        ],
        cycles: Some(3.0),
    };
    let mut fast = wave;
    fast.axes[0] = Some(AxisWave {
        shape: Shape::Square {
            amplitude_um: 2.0,
            freq_hz: 20.0,
            rise_s: Some(1e-4),
        },
        offset_um: 9.0,
        phase_rad: 0.0,
    });
    let mut waved = false;
    let n = count(|| {
        let refused = stage.start_wave(&fast);
        std::hint::black_box(refused.unwrap_err());
        stage.start_wave(&wave).unwrap();
        for _ in 0..40_000 {
            let s = runner::step(&mut stage, &mut plant, DT);
            waved |= matches!(
                s.tick.event,
                Some(StageEvent::WaveDone { stopped: false, .. })
            );
        }
    });
    assert!(waved, "the wave did not end");
    assert_eq!(n, 0, "wave ticks allocated {n} times");
    stage.apply(Command::SetMode(Mode::PiNn)).unwrap();

    // Fault path: a non-finite reading latches a fault, the duty ramps to the safe duty,
    // refused commands build their errors without allocating, then a reset.
    let mut latched = None;
    let n = count(|| {
        let t = stage.tick(Some([f64::NAN, 5.0]), DT);
        latched = stage.status().fault;
        plant.step(t.duty);
        std::hint::black_box(t.event);
        for _ in 0..5_000 {
            tick(&mut stage, &mut plant);
        }
        let refused = stage.apply(Command::Move {
            target_um: [Some(5.0), None],
        });
        std::hint::black_box(refused.unwrap_err());
        stage.apply(Command::Reset).unwrap();
        for _ in 0..100 {
            tick(&mut stage, &mut plant);
        }
    });
    assert_eq!(latched, Some(FaultKind::EncoderNonFinite));
    assert!(stage.status().fault.is_none());
    assert!(!stage.status().servo);
    assert_eq!(n, 0, "fault ticks allocated {n} times");

    // The counter does count: one Box is one allocation and one free.
    pas_testkit::assert_counts();
}

/// The `state` NN variant (issue 11): its training ticks (plays, the local-slope estimate,
/// the slope-scaled BPG), its first fit to a hysteresis model's inverse, and a `pi-nn` circle
/// with it allocate nothing.
#[test]
fn state_variant_training_prefit_and_tracking_do_not_allocate() {
    use pas_core::compensator::NnVariant;
    use pas_core::hysteresis::{cell_count, AxisModel, HysteresisModel};
    use pas_core::state_nn::{prefit, PrefitConfig};
    let mut cfg = StageConfig::default();
    cfg.nn.variant = NnVariant::State;
    let facts = PlantFacts {
        safe_duty: [0.5; AXES],
        resolution_um: 0.061,
    };
    let mut stage = Stage::new(&cfg, facts, 5);
    let mut plant = Plant {
        play_um: [0.0; AXES],
        position_um: [0.0; AXES],
    };
    for _ in 0..100 {
        tick(&mut stage, &mut plant);
    }
    stage.apply(Command::Servo(true)).unwrap();
    let n = count(|| {
        stage
            .apply(Command::StartTraining {
                axes: [true, true],
                budget_s: 1e6,
            })
            .unwrap();
        for _ in 0..32_000 {
            tick(&mut stage, &mut plant);
        }
    });
    assert_eq!(stage.status().activity, ActivityKind::Training);
    assert!(stage.compensator().stats().updates[0] > 0, "no BPG update");
    assert_eq!(n, 0, "state training ticks allocated {n} times");
    stage.apply(Command::StopTraining).unwrap();
    for _ in 0..10 {
        tick(&mut stage, &mut plant);
    }

    // The first fit (a small model: 30 µm per unit duty and a few cells).
    let w: Vec<f64> = (0..cell_count(4)).map(|c| 0.5 + c as f64).collect();
    let m = AxisModel::new(0.1, 0.2, 4, 0.0, 10.0, &w).unwrap();
    let model = HysteresisModel {
        axes: [Some(m), Some(m)],
        ..HysteresisModel::default()
    };
    let mut comp = pas_core::compensator::Compensator::new(&cfg.nn, 3);
    let lffc = stage.status().lffc;
    let small = PrefitConfig {
        steps: 20_000,
        solve_steps: 20_000,
        ..PrefitConfig::default()
    };
    let mut report = None;
    let n = count(|| {
        report = prefit(&mut comp, &model, &lffc, &cfg.workspace, &small, 1);
    });
    assert!(report.is_some() && comp.is_trained(), "{report:?}");
    assert_eq!(n, 0, "the first fit allocated {n} times");

    stage.apply(Command::SetMode(Mode::PiNn)).unwrap();
    stage
        .apply(Command::Track(Trajectory::Circle {
            radius_um: 3.0,
            freq_hz: 2.0,
            center_um: [9.0, 9.0],
            cycles: 2.0,
        }))
        .unwrap();
    let n = count(|| {
        for _ in 0..20_000 {
            tick(&mut stage, &mut plant);
        }
    });
    assert_eq!(stage.status().mode, Mode::PiNn);
    assert_eq!(stage.compensator().config().variant, NnVariant::State);
    assert!(stage.compensator().last_output().iter().any(|&y| y != 0.0));
    assert_eq!(n, 0, "state pi-nn ticks allocated {n} times");
}
