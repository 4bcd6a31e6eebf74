//! Proof that the control loop body does not allocate: a counting global allocator, the real
//! `ControlLoop` with the simulated plant, commands arriving through the ring, recording on,
//! a move and a trajectory in progress, training, calibration, referencing, parameter sets, a
//! wave (with a full table) through the wave ring — and zero allocations (or frees) after
//! warm-up.
//!
//! Only allocations made on the thread under test are counted (`pas_testkit`'s per-thread
//! counters), so the other tests of this file, running in parallel, cannot disturb the count.

use pas_core::stage::{
    ActivityKind, Command, FaultKind, Param, ParamValue, Stage, StageConfig, StageEvent, Trajectory,
};
use pas_core::wave::{AxisWave, Shape, Table, Wave, MAX_TABLE_POINTS};
use pas_daemon::control::{ControlCmd, ControlEnds, ControlLoop, ControlMsg, LoopConfig, Outgoing};
use pas_plant::sim::{SimConfig, SimPlant};
use pas_plant::Plant;
use std::sync::atomic::Ordering;

#[global_allocator]
static GLOBAL: pas_testkit::CountingAlloc = pas_testkit::CountingAlloc;

/// Runs `f`; its result and the allocations and frees it made on this thread.
fn measure<R>(f: impl FnOnce() -> R) -> (R, u64, u64) {
    let (r, c) = pas_testkit::count(f);
    (r, c.allocs, c.frees)
}

/// The real control loop at 10 kHz on the default simulator and stage.
fn control_loop(seed: u64, sample_ring: usize) -> (ControlLoop, ControlEnds) {
    control_loop_with(&StageConfig::default(), seed, sample_ring)
}

/// [`control_loop`] with the stage configured by `cfg`.
fn control_loop_with(
    cfg: &StageConfig,
    seed: u64,
    sample_ring: usize,
) -> (ControlLoop, ControlEnds) {
    let period_ns = 100_000;
    let plant = SimPlant::new(&SimConfig::default(), period_ns as f64 * 1e-9, seed);
    let stage = Stage::new(cfg, plant.facts(), seed);
    ControlLoop::new(
        Box::new(plant),
        stage,
        LoopConfig {
            period_ns,
            stall_fault_ns: None,
            sample_ring,
        },
    )
}

#[test]
fn control_loop_body_does_not_allocate() {
    // The counter works (so a zero below means something).
    pas_testkit::assert_counts();

    let (mut lp, mut ends) = control_loop(11, 1 << 16);
    ends.shared
        .recording
        .store(true, std::sync::atomic::Ordering::Relaxed);
    // A client streams samples too.
    ends.shared
        .streaming
        .store(true, std::sync::atomic::Ordering::Relaxed);
    // Warm-up: first ticks may initialise lazily.
    lp.run_ticks(100);
    while ends.samples.pop().is_some() {}
    while ends.stream.pop().is_some() {}

    let mut send = |seq, cmd: ControlCmd| {
        ends.commands
            .push(ControlMsg { seq, cmd })
            .expect("command ring has room");
    };
    send(1, Command::Servo(true).into());
    send(
        2,
        Command::Move {
            target_um: [Some(10.0), Some(6.0)],
        }
        .into(),
    );
    let (_, allocs, frees) = measure(|| lp.run_ticks(3000));
    assert_eq!(
        (allocs, frees),
        (0, 0),
        "servo on + move: allocations in the tick"
    );

    send(
        3,
        Command::Track(Trajectory::Circle {
            radius_um: 3.0,
            freq_hz: 5.0,
            center_um: [9.0, 9.0],
            cycles: 1.0,
        })
        .into(),
    );
    // An out-of-range move is refused inside the loop: still no allocation.
    send(
        4,
        Command::Move {
            target_um: [Some(500.0), None],
        }
        .into(),
    );
    // Weights by value while the trajectory runs, in the same tick: a snapshot (a copy into
    // the weights-out ring) and a load that is refused (busy tracking; the compensator it
    // took from the weights-in ring is dropped, which frees nothing).
    ends.weights_in
        .push(lp.stage().weights())
        .expect("weights ring has room");
    send(5, ControlCmd::SnapshotWeights);
    send(6, ControlCmd::LoadWeights);
    let (_, allocs, frees) = measure(|| lp.run_ticks(5000));
    assert_eq!(
        (allocs, frees),
        (0, 0),
        "trajectory: allocations in the tick"
    );

    // Everything came out: a reply for each command, the snapshot, the samples.
    let mut replies = 0;
    let mut refused = Vec::new();
    while let Some(o) = ends.out.pop() {
        if let Outgoing::Reply { seq, result, .. } = o {
            replies += 1;
            if result.is_err() {
                refused.push(seq);
            }
        }
    }
    assert_eq!((replies, refused), (6, vec![4, 6]));
    assert!(ends.weights_out.pop().is_some(), "the snapshot came out");
    assert!(
        ends.weights_in.is_empty(),
        "the refused load took its weights"
    );
    assert_eq!(ends.samples.len(), 8000);
    assert_eq!(
        ends.stream.len(),
        8000,
        "every tick went to the stream ring too"
    );
    assert!(lp.stage().status().servo);
}

/// Drains the out ring; returns the events seen and the replies that were refusals.
fn drain(ends: &mut ControlEnds) -> (Vec<StageEvent>, usize) {
    let mut events = Vec::new();
    let mut refused = 0;
    while let Some(o) = ends.out.pop() {
        match o {
            Outgoing::Event { event, .. } => events.push(event),
            Outgoing::Reply { result, .. } => refused += usize::from(result.is_err()),
        }
    }
    while ends.samples.pop().is_some() {}
    (events, refused)
}

#[test]
fn training_calibration_and_fault_ticks_do_not_allocate() {
    let (mut lp, mut ends) = control_loop(13, 1 << 16);
    ends.shared.recording.store(true, Ordering::Relaxed);
    // Streaming with nobody draining the stream ring: it fills, and the drops are counted
    // without allocating.
    ends.shared.streaming.store(true, Ordering::Relaxed);
    lp.run_ticks(100);
    drain(&mut ends);
    let mut seq = 0;
    let mut send = |ends: &mut ControlEnds, cmd: Command| {
        seq += 1;
        let cmd = cmd.into();
        ends.commands
            .push(ControlMsg { seq, cmd })
            .expect("command ring has room");
    };

    // Training started through the ring (the trainer is built inside the tick), with BPG
    // updates and progress events.
    send(&mut ends, Command::Servo(true));
    send(
        &mut ends,
        Command::StartTraining {
            axes: [true, true],
            budget_s: 1e6,
        },
    );
    let (_, allocs, frees) = measure(|| lp.run_ticks(30_000));
    assert_eq!((allocs, frees), (0, 0), "training: allocations in the tick");
    assert_eq!(
        lp.stage().status().activity,
        ActivityKind::Training,
        "training ended early"
    );
    assert!(
        lp.stage().compensator().stats().updates[0] > 0,
        "no BPG update"
    );
    let (events, refused) = drain(&mut ends);
    assert_eq!(refused, 0);
    assert!(events
        .iter()
        .any(|e| matches!(e, StageEvent::TrainProgress(_))));

    // Stop the training, then a calibration run to its end.
    send(&mut ends, Command::StopTraining);
    let (_, allocs, frees) = measure(|| lp.run_ticks(1_000));
    assert_eq!((allocs, frees), (0, 0), "stop training: allocations");
    let (events, _) = drain(&mut ends);
    assert!(events
        .iter()
        .any(|e| matches!(e, StageEvent::TrainDone { .. })));
    send(&mut ends, Command::Calibrate);
    let (_, allocs, frees) = measure(|| lp.run_ticks(60_000));
    assert_eq!((allocs, frees), (0, 0), "calibration: allocations");
    let (events, refused) = drain(&mut ends);
    assert_eq!(refused, 0);
    assert!(
        events
            .iter()
            .any(|e| matches!(e, StageEvent::CalibrationDone { .. })),
        "calibration did not finish: {events:?}"
    );

    // A relative move, then a reference run of both axes to its end (ramp down, 30 s at
    // the stop, the zero taken, ramp back), its event through the ring.
    send(
        &mut ends,
        Command::MoveBy {
            delta_um: [Some(1.0), Some(-1.0)],
        },
    );
    send(&mut ends, Command::Reference { axes: [true, true] });
    let (_, allocs, frees) = measure(|| lp.run_ticks(340_000));
    assert_eq!((allocs, frees), (0, 0), "referencing: allocations");
    let (events, refused) = drain(&mut ends);
    assert_eq!(refused, 0);
    assert!(
        events
            .iter()
            .any(|e| matches!(e, StageEvent::ReferenceDone { .. })),
        "the reference run did not finish: {events:?}"
    );

    // A raster scan to its end at 50 lines/s (one refused first, for its speed): every line's
    // start and end events leave through the out ring, none lost, in order. Short lines keep
    // the stage well below the encoder's speed in the uncorrected pi-lffc.
    let raster = pas_core::raster::Raster {
        x_um: [8.0, 11.0],
        y_um: [6.0, 12.0],
        lines: 16,
        line_rate_hz: 50.0,
        serpentine: true,
        turnaround_fraction: 0.15,
    };
    send(
        &mut ends,
        Command::Scan(pas_core::raster::Raster {
            x_um: [2.0, 17.0],
            line_rate_hz: 200.0,
            ..raster
        }),
    );
    send(&mut ends, Command::Scan(raster));
    let (_, allocs, frees) = measure(|| lp.run_ticks(100_000));
    assert_eq!((allocs, frees), (0, 0), "scan: allocations");
    let (events, refused) = drain(&mut ends);
    assert_eq!(refused, 1, "the scan at 200 lines/s is refused");
    let starts: Vec<u32> = events
        .iter()
        .filter_map(|e| match e {
            StageEvent::ScanLineStart { line } => Some(*line),
            _ => None,
        })
        .collect();
    let ends_seen: Vec<u32> = events
        .iter()
        .filter_map(|e| match e {
            StageEvent::ScanLine { line, .. } => Some(*line),
            _ => None,
        })
        .collect();
    assert_eq!(starts, (0..16).collect::<Vec<_>>(), "{events:?}");
    assert_eq!(ends_seen, starts);
    assert!(
        events
            .iter()
            .any(|e| matches!(e, StageEvent::ScanDone { lines: 16, .. })),
        "the scan did not finish: {events:?}"
    );
    // The same raster learned over two frames: each frame's lines and its frame event out
    // through the ring, in order.
    send(&mut ends, Command::LearnScan { raster, frames: 2 });
    let (_, allocs, frees) = measure(|| lp.run_ticks(100_000));
    assert_eq!((allocs, frees), (0, 0), "learning scan: allocations");
    let (events, refused) = drain(&mut ends);
    assert_eq!(refused, 0);
    let order: Vec<String> = events
        .iter()
        .filter_map(|e| match e {
            StageEvent::ScanLine { line: 15, .. } => Some("last line".to_string()),
            StageEvent::ScanFrame { frame, .. } => Some(format!("frame {frame}")),
            StageEvent::ScanDone { lines: 16, .. } => Some("done".to_string()),
            _ => None,
        })
        .collect();
    assert_eq!(
        order,
        ["last line", "frame 1", "last line", "frame 2", "done"],
        "{events:?}"
    );

    // Runtime parameters through the ring while holding: a gain (bumpless), the speed, a
    // notch switched on, a soft limit; one refused for its range; their events out.
    for (param, value) in [
        (Param::Kp(0), ParamValue::Number(6e-3)),
        (Param::MoveSpeed, ParamValue::Number(200.0)),
        (Param::NotchEnabled(1), ParamValue::Bool(true)),
        (Param::SoftMax(0), ParamValue::Number(15.0)),
        (Param::Kp(1), ParamValue::Number(f64::NAN)),
    ] {
        send(&mut ends, Command::SetParam { param, value });
    }
    let (_, allocs, frees) = measure(|| lp.run_ticks(1_000));
    assert_eq!((allocs, frees), (0, 0), "param sets: allocations");
    let (events, refused) = drain(&mut ends);
    assert_eq!(refused, 1, "the NaN gain is refused");
    assert_eq!(
        events
            .iter()
            .filter(|e| matches!(e, StageEvent::ParamChanged { .. }))
            .count(),
        4,
        "{events:?}"
    );
    assert_eq!(lp.stage().param(Param::Kp(0)), ParamValue::Number(6e-3));

    // A wave through the wave ring (a sine on x, a full 1024-point table on y) run to its
    // end, and one refused (too fast): taken from the ring by value, no heap.
    let mut points = [0.0; MAX_TABLE_POINTS];
    for (k, p) in points.iter_mut().enumerate() {
        *p = 9.0 + 1.5 * (2.0 * std::f64::consts::PI * k as f64 / 1024.0).cos();
    }
    let wave = Wave {
        axes: [
            Some(AxisWave {
                shape: Shape::Sine {
                    amplitude_um: 2.0,
                    freq_hz: 10.0,
                },
                offset_um: 9.0,
                phase_rad: 0.0,
            }),
            Some(AxisWave {
                shape: Shape::Table(Table::new(1, &points, 10_240.0).unwrap()),
                offset_um: 0.0,
                phase_rad: 0.0,
            }),
        ],
        cycles: Some(2.0),
    };
    let mut fast = wave;
    fast.axes[0] = Some(AxisWave {
        shape: Shape::Sine {
            amplitude_um: 2.0,
            freq_hz: 1000.0,
        },
        offset_um: 9.0,
        phase_rad: 0.0,
    });
    for (w, seq) in [(fast, 1000), (wave, 1001)] {
        assert!(ends.waves_in.push(w).is_ok(), "the wave ring has room");
        ends.commands
            .push(ControlMsg {
                seq,
                cmd: ControlCmd::Wave,
            })
            .expect("command ring has room");
    }
    let (_, allocs, frees) = measure(|| lp.run_ticks(20_000));
    assert_eq!((allocs, frees), (0, 0), "wave: allocations");
    let (events, refused) = drain(&mut ends);
    assert_eq!(refused, 1, "the fast wave is refused");
    assert!(
        events
            .iter()
            .any(|e| matches!(e, StageEvent::WaveDone { stopped: false, .. })),
        "the wave did not finish: {events:?}"
    );
    assert!(ends.waves_in.is_empty());

    // Fault path: a latched fault, a command refused because of it, the ramp to the safe
    // duty, then reset and servo on again.
    send(&mut ends, Command::Fault(FaultKind::MissedDeadlines));
    send(
        &mut ends,
        Command::Move {
            target_um: [Some(10.0), None],
        },
    );
    let (_, allocs, frees) = measure(|| lp.run_ticks(5_000));
    assert_eq!((allocs, frees), (0, 0), "fault: allocations");
    assert_eq!(lp.stage().status().fault, Some(FaultKind::MissedDeadlines));
    assert!(!lp.stage().status().servo);
    let (events, refused) = drain(&mut ends);
    assert_eq!(refused, 1, "the move while faulted is refused");
    assert!(events.contains(&StageEvent::Fault(FaultKind::MissedDeadlines)));
    send(&mut ends, Command::Reset);
    send(&mut ends, Command::Servo(true));
    let (_, allocs, frees) = measure(|| lp.run_ticks(1_000));
    assert_eq!((allocs, frees), (0, 0), "reset: allocations");
    assert!(lp.stage().status().fault.is_none());
    assert!(lp.stage().status().servo);
}

/// Weights loads and snapshots, several in one tick and repeated (each `weights_get`, each
/// `save`, each `weights_put`): none allocates or frees on the control thread.
#[test]
fn repeated_weight_loads_and_snapshots_do_not_allocate() {
    let (mut lp, mut ends) = control_loop(17, 1024);
    lp.run_ticks(100);
    drain(&mut ends);
    for round in 0..3u64 {
        // A compensator and a learned correction, as a weights file with one carries them.
        let comp = pas_core::compensator::Compensator::new(&Default::default(), 40 + round);
        let bins = vec![0.001 * round as f64; 300];
        let learned = pas_core::stage::LearnedCorrection {
            trajectory: pas_core::stage::Trajectory::Circle {
                radius_um: 5.0,
                freq_hz: 2.0,
                center_um: [9.25, 9.25],
                cycles: 1.0,
            },
            mode: pas_core::Mode::PiLffc,
            periods: round,
            correction: pas_core::ilc::Correction::from_values([&bins, &bins]).unwrap(),
            integral_duty: Some([0.01, -0.01]),
        };
        let weights = pas_core::stage::Weights {
            compensator: comp,
            learned: Some(learned),
            hysteresis: None,
        };
        ends.weights_in
            .push(weights.clone())
            .expect("weights ring has room");
        for (k, cmd) in [ControlCmd::LoadWeights, ControlCmd::SnapshotWeights]
            .into_iter()
            .enumerate()
        {
            ends.commands
                .push(ControlMsg {
                    seq: 10 * round + k as u64,
                    cmd,
                })
                .expect("command ring has room");
        }
        let (_, allocs, frees) = measure(|| lp.run_ticks(10));
        assert_eq!((allocs, frees), (0, 0), "round {round}: allocations");
        let (_, refused) = drain(&mut ends);
        assert_eq!(refused, 0);
        let snapshot = ends.weights_out.pop().expect("the snapshot came out");
        assert_eq!(snapshot, weights, "the snapshot is the loaded one");
    }
}

/// The hysteresis sweep of `calibrate --hysteresis` (its samples go into the stage's
/// fixed-capacity record), the record's copy out through its ring, the model's load with the
/// weights, a circle in `pi-pim` (the inverse model per tick) and moves in `pi-pim` with the
/// model-linearized feedback (`[stage.model_feedback]`: its regularized inverse per tick):
/// none allocates or frees on the control thread. The fit itself runs here, outside the
/// measured ticks, as the daemon runs it off the control thread.
#[test]
fn the_hysteresis_sweep_and_pi_pim_do_not_allocate() {
    let mut cfg = StageConfig::default();
    cfg.model_feedback.enabled = true;
    let (mut lp, mut ends) = control_loop_with(&cfg, 19, 1 << 16);
    ends.shared.recording.store(true, Ordering::Relaxed);
    lp.run_ticks(100);
    drain(&mut ends);
    let mut seq = 0;
    let mut send = |ends: &mut ControlEnds, cmd: ControlCmd| {
        seq += 1;
        ends.commands
            .push(ControlMsg { seq, cmd })
            .expect("command ring has room");
    };
    send(&mut ends, Command::Servo(true).into());
    send(
        &mut ends,
        Command::CalibrateHysteresis { axes: [true; 2] }.into(),
    );
    let (_, allocs, frees) = measure(|| lp.run_ticks(1_000));
    assert_eq!((allocs, frees), (0, 0), "sweep start: allocations");
    assert_eq!(lp.stage().status().activity, ActivityKind::Calibrating);
    // The sweep (about 6.3 s of loop time on the default stage), drained as it goes.
    let mut swept = None;
    for _ in 0..100 {
        let (_, allocs, frees) = measure(|| lp.run_ticks(1_000));
        assert_eq!((allocs, frees), (0, 0), "sweep: allocations");
        let (events, refused) = drain(&mut ends);
        assert_eq!(refused, 0);
        swept = swept.or(events.iter().find_map(|e| match e {
            StageEvent::HysteresisSwept { samples, .. } => Some(*samples),
            _ => None,
        }));
        if swept.is_some() {
            break;
        }
    }
    let samples = swept.expect("the sweep ended");
    send(&mut ends, ControlCmd::SnapshotSweep);
    let (_, allocs, frees) = measure(|| lp.run_ticks(10));
    assert_eq!((allocs, frees), (0, 0), "sweep snapshot: allocations");
    let record = ends.sweep_out.pop().expect("the record came out");
    assert_eq!(record.len(), samples as usize);
    // The fit, off the control thread.
    let cfg = pas_core::hysteresis::FitConfig::default();
    let mut model = pas_core::hysteresis::HysteresisModel::default();
    for axis in 0..2 {
        let f = pas_core::hysteresis::fit_record(&record, axis, &cfg).unwrap();
        model.axes[axis] = Some(f.model);
    }
    let weights = pas_core::stage::Weights {
        compensator: lp.stage().compensator().clone(),
        learned: None,
        hysteresis: Some(model),
    };
    ends.weights_in
        .push(weights)
        .expect("weights ring has room");
    send(&mut ends, ControlCmd::LoadWeights);
    send(&mut ends, Command::SetMode(pas_core::Mode::PiPim).into());
    send(
        &mut ends,
        Command::Track(Trajectory::Circle {
            radius_um: 7.5,
            freq_hz: 2.0,
            center_um: [9.25, 9.25],
            cycles: 1.0,
        })
        .into(),
    );
    let (_, allocs, frees) = measure(|| lp.run_ticks(40_000));
    assert_eq!((allocs, frees), (0, 0), "pi-pim circle: allocations");
    let (events, refused) = drain(&mut ends);
    assert_eq!(refused, 0, "{events:?}");
    assert_eq!(lp.stage().status().mode, pas_core::Mode::PiPim);
    assert!(events
        .iter()
        .any(|e| matches!(e, StageEvent::TrackDone { .. })));
    // Moves with the model-linearized feedback.
    for target in [4.0, 15.0, 8.0] {
        send(
            &mut ends,
            Command::Move {
                target_um: [Some(target); 2],
            }
            .into(),
        );
        let (_, allocs, frees) = measure(|| lp.run_ticks(12_000));
        assert_eq!((allocs, frees), (0, 0), "pi-pim moves: allocations");
        // The ticks measured ran the model-linearized feedback.
        assert_eq!(lp.stage().model_feedback_in_use(), [true; 2]);
        let (events, refused) = drain(&mut ends);
        assert_eq!(refused, 0, "{events:?}");
        assert!(
            events
                .iter()
                .any(|e| matches!(e, StageEvent::MoveSettled { .. })),
            "{events:?}"
        );
    }
    assert_eq!(lp.stage().status().fault, None);
}

/// The `state` NN variant (issue 11): training it through the ring and a `pi-nn` circle with
/// it allocate nothing in the tick.
#[test]
fn the_state_variant_trains_and_tracks_without_allocating() {
    let period_ns = 100_000;
    let plant = SimPlant::new(&SimConfig::default(), period_ns as f64 * 1e-9, 17);
    let mut cfg = StageConfig::default();
    cfg.nn.variant = pas_core::compensator::NnVariant::State;
    let stage = Stage::new(&cfg, plant.facts(), 17);
    let (mut lp, mut ends) = ControlLoop::new(
        Box::new(plant),
        stage,
        LoopConfig {
            period_ns,
            stall_fault_ns: None,
            sample_ring: 1 << 16,
        },
    );
    ends.shared.recording.store(true, Ordering::Relaxed);
    lp.run_ticks(100);
    drain(&mut ends);
    let mut seq = 0;
    let mut send = |ends: &mut ControlEnds, cmd: Command| {
        seq += 1;
        ends.commands
            .push(ControlMsg {
                seq,
                cmd: cmd.into(),
            })
            .expect("command ring has room");
    };
    send(&mut ends, Command::Servo(true));
    send(
        &mut ends,
        Command::StartTraining {
            axes: [true, true],
            budget_s: 1e6,
        },
    );
    let (_, allocs, frees) = measure(|| lp.run_ticks(30_000));
    assert_eq!((allocs, frees), (0, 0), "state training: allocations");
    assert_eq!(lp.stage().status().activity, ActivityKind::Training);
    assert!(lp.stage().compensator().stats().updates[0] > 0, "no BPG");
    drain(&mut ends);
    send(&mut ends, Command::StopTraining);
    lp.run_ticks(100);
    send(&mut ends, Command::SetMode(pas_core::Mode::PiNn));
    send(
        &mut ends,
        Command::Track(Trajectory::Circle {
            radius_um: 3.0,
            freq_hz: 2.0,
            center_um: [9.0, 9.0],
            cycles: 2.0,
        }),
    );
    let (_, allocs, frees) = measure(|| lp.run_ticks(20_000));
    assert_eq!((allocs, frees), (0, 0), "state pi-nn circle: allocations");
    let (_, refused) = drain(&mut ends);
    assert_eq!(refused, 0);
    assert_eq!(lp.stage().status().mode, pas_core::Mode::PiNn);
    assert_eq!(lp.stage().status().activity, ActivityKind::Tracking);
}
