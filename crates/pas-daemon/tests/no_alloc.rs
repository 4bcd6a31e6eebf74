//! Proof that the control loop body does not allocate: a counting global allocator, the real
//! `ControlLoop` with the simulated plant, commands arriving through the ring, recording on,
//! a move and a trajectory in progress — and zero allocations (or frees) after warm-up.
//!
//! Only allocations made on the thread under test are counted (`pas_testkit`'s per-thread
//! counters), so the other tests of this file, running in parallel, cannot disturb the count.

use pas_core::stage::{Command, FaultKind, Stage, StageConfig, StageEvent, Trajectory};
use pas_daemon::control::{ControlEnds, ControlLoop, ControlMsg, LoopConfig, Outgoing};
use pas_plant::sim::{SimConfig, SimPlant};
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
    let period_ns = 100_000;
    let plant = SimPlant::new(&SimConfig::default(), period_ns as f64 * 1e-9, seed);
    let stage = Stage::new(&StageConfig::default(), seed);
    ControlLoop::new(
        Box::new(plant),
        stage,
        LoopConfig {
            period_ns,
            missed_deadline_fault: 1000,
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
    // Warm-up: first ticks may initialise lazily.
    lp.run_ticks(100);
    while ends.samples.pop().is_some() {}

    let mut send = |seq, cmd| {
        ends.commands
            .push(ControlMsg { seq, cmd })
            .expect("command ring has room");
    };
    send(1, Command::Servo(true));
    send(
        2,
        Command::Move {
            target_um: [Some(10.0), Some(6.0)],
        },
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
        }),
    );
    // An out-of-range move is refused inside the loop: still no allocation.
    send(
        4,
        Command::Move {
            target_um: [Some(500.0), None],
        },
    );
    // Weights hand-off while the trajectory runs: a snapshot (the stage's spare box), and a
    // `LoadWeights` that is refused (busy tracking) and must come back whole, not be freed
    // on this thread. The box is allocated here, outside the measured region.
    let spare = Box::new(lp.stage().compensator().clone());
    send(5, Command::SnapshotWeights);
    send(6, Command::LoadWeights(spare));
    let (_, allocs, frees) = measure(|| lp.run_ticks(5000));
    assert_eq!(
        (allocs, frees),
        (0, 0),
        "trajectory: allocations in the tick"
    );

    // Everything came out: a reply for each command (the refused weights whole), the
    // snapshot, the samples.
    let mut replies = 0;
    let mut refused = 0;
    let mut returned = 0;
    let mut snapshots = 0;
    while let Some(o) = ends.out.pop() {
        match o {
            Outgoing::Reply {
                result, refused: r, ..
            } => {
                replies += 1;
                if result.is_err() {
                    refused += 1;
                }
                if matches!(r, Some(Command::LoadWeights(_))) {
                    returned += 1;
                }
            }
            Outgoing::Weights { seq: Some(5), .. } => snapshots += 1,
            _ => {}
        }
    }
    assert_eq!((replies, refused), (6, 2));
    assert_eq!((returned, snapshots), (1, 1));
    assert_eq!(ends.samples.len(), 8000);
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
            Outgoing::Weights { .. } => {}
        }
    }
    while ends.samples.pop().is_some() {}
    (events, refused)
}

#[test]
fn training_calibration_and_fault_ticks_do_not_allocate() {
    let (mut lp, mut ends) = control_loop(13, 1 << 16);
    ends.shared.recording.store(true, Ordering::Relaxed);
    lp.run_ticks(100);
    drain(&mut ends);
    let mut seq = 0;
    let mut send = |ends: &mut ControlEnds, cmd| {
        seq += 1;
        ends.commands
            .push(ControlMsg { seq, cmd })
            .expect("command ring has room");
    };

    // Training started through the ring (the trainer is built inside the tick), with BPG
    // updates and progress events.
    send(
        &mut ends,
        Command::StartTraining {
            axes: [true, true],
            budget_s: 1e6,
        },
    );
    let (_, allocs, frees) = measure(|| lp.run_ticks(30_000));
    assert_eq!((allocs, frees), (0, 0), "training: allocations in the tick");
    assert!(lp.stage().status().training, "training ended early");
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

/// Regression: the stage's spare weights box was used by the first `SnapshotWeights` only;
/// every later snapshot (each `weights_get`, each `save`) allocated a box on the control
/// thread. The non-real-time side now hands each box back with `SpareWeights`.
#[test]
fn repeated_weight_snapshots_do_not_allocate() {
    let (mut lp, mut ends) = control_loop(17, 1024);
    lp.run_ticks(100);
    drain(&mut ends);
    for seq in 0..3 {
        ends.commands
            .push(ControlMsg {
                seq,
                cmd: Command::SnapshotWeights,
            })
            .expect("command ring has room");
        let (_, allocs, frees) = measure(|| lp.run_ticks(10));
        assert_eq!((allocs, frees), (0, 0), "snapshot {seq}: allocations");
        let mut snapshot = None;
        while let Some(o) = ends.out.pop() {
            if let Outgoing::Weights { weights, .. } = o {
                snapshot = Some(weights);
            }
        }
        let snapshot = snapshot.expect("the snapshot came out");
        // What the bridge does: keep a copy, give the box back.
        let _copy = snapshot.clone();
        ends.commands
            .push(ControlMsg {
                seq: 100 + seq,
                cmd: Command::SpareWeights(snapshot),
            })
            .expect("command ring has room");
    }
}
