//! The stage's own tests: commands, faults, modes and activities driven through
//! [`Stage::tick`] against a small test plant.

use super::*;
use crate::compensator::NnConfig;
use crate::pi::PiConfig;
use crate::train::TrainStopReason;

/// The facts of the test plant.
const FACTS: PlantFacts = PlantFacts {
    safe_duty: [0.5; AXES],
    resolution_um: 0.061,
};

const DT: f64 = 1e-4;

/// A test plant per axis: position relaxes to `gain · duty` with a 1 ms lag, plus a
/// monotone nonlinearity so that LFFC alone is not exact.
#[derive(Clone, Copy)]
struct TestPlant {
    position_um: Axes<f64>,
}

impl TestPlant {
    fn new() -> TestPlant {
        TestPlant {
            position_um: [0.0; AXES],
        }
    }
    fn static_um(duty: f64) -> f64 {
        30.0 * duty * duty
    }
    fn step(&mut self, duty: Axes<f64>) {
        for a in 0..AXES {
            let target = Self::static_um(duty[a]);
            self.position_um[a] += (target - self.position_um[a]) * DT / 1e-3;
        }
    }
}

fn cfg() -> StageConfig {
    StageConfig {
        pi: [PiConfig {
            kp_duty_per_um: 0.005,
            ti_s: 0.004,
        }; AXES],
        ..StageConfig::default()
    }
}

/// Runs `n` ticks, returning the events seen.
fn run(stage: &mut Stage, plant: &mut TestPlant, n: usize, events: &mut Vec<StageEvent>) {
    for _ in 0..n {
        let t = stage.tick(Some(plant.position_um), DT);
        for d in t.duty {
            assert!(d.is_finite() && (0.0..=1.0).contains(&d));
        }
        if let Some(e) = t.event {
            events.push(e);
        }
        plant.step(t.duty);
    }
}

fn started() -> (Stage, TestPlant) {
    let mut s = Stage::new(&cfg(), FACTS, 1);
    let mut p = TestPlant::new();
    run(&mut s, &mut p, 10, &mut Vec::new());
    (s, p)
}

/// Started, with the servo switched on.
fn servoed() -> (Stage, TestPlant) {
    let (mut s, mut p) = started();
    s.apply(Command::Servo(true)).unwrap();
    run(&mut s, &mut p, 1, &mut Vec::new());
    (s, p)
}

#[test]
fn out_of_range_and_nan_moves_are_refused_and_nothing_moves() {
    let (mut s, mut p) = servoed();
    let before = s.status();
    let e = s
        .apply(Command::Move {
            target_um: [Some(30.0), Some(5.0)],
        })
        .unwrap_err();
    assert!(matches!(e, CommandError::OutOfRange(_)));
    let e = s
        .apply(Command::Move {
            target_um: [Some(f64::NAN), None],
        })
        .unwrap_err();
    assert!(matches!(e, CommandError::BadRequest(_)));
    let e = s.apply(Command::Drive { duty: [0.5, 1.5] }).unwrap_err();
    assert!(matches!(e, CommandError::OutOfRange(_)));
    let e = s
        .apply(Command::Drive {
            duty: [f64::INFINITY, 0.5],
        })
        .unwrap_err();
    assert!(matches!(e, CommandError::BadRequest(_)));
    run(&mut s, &mut p, 100, &mut Vec::new());
    let after = s.status();
    assert_eq!(before.servo, after.servo);
    assert_eq!(after.activity, ActivityKind::Idle);
    // Same duty as a twin stage that got no command (both hold with the servo).
    let (mut twin, mut tp) = servoed();
    run(&mut twin, &mut tp, 100, &mut Vec::new());
    assert_eq!(twin.status().duty, after.duty);
    assert_eq!(twin.status().reference_um, after.reference_um);
}

#[test]
fn relative_moves_add_to_the_target_and_are_refused_with_the_absolute_target() {
    let (mut s, mut p) = servoed();
    s.apply(Command::Move {
        target_um: [Some(5.0), Some(6.0)],
    })
    .unwrap();
    // Relative to the target of the move in progress, not to where the reference is yet:
    // two relative moves in a row add up.
    s.apply(Command::MoveBy {
        delta_um: [Some(2.5), None],
    })
    .unwrap();
    s.apply(Command::MoveBy {
        delta_um: [Some(-1.0), Some(3.0)],
    })
    .unwrap();
    assert_eq!(s.status().target_um, [6.5, 9.0]);
    let mut ev = Vec::new();
    run(&mut s, &mut p, 20_000, &mut ev);
    let st = s.status();
    assert!((st.position_um[0] - 6.5).abs() < 0.05, "{st:?}");
    assert!((st.position_um[1] - 9.0).abs() < 0.05, "{st:?}");
    assert!(ev
        .iter()
        .any(|e| matches!(e, StageEvent::MoveSettled { .. })));
    // 9 + 10 = 19 leaves the default workspace [0.5, 18]: refused, naming the target.
    let before = s.status();
    let e = s
        .apply(Command::MoveBy {
            delta_um: [None, Some(10.0)],
        })
        .unwrap_err();
    assert_eq!(
        e,
        CommandError::RelativeOutOfRange {
            axis: 1,
            from_um: 9.0,
            delta_um: 10.0,
            target_um: 19.0,
            min_um: 0.5,
            max_um: 18.0,
            soft: false,
        }
    );
    assert_eq!(
        e.to_string(),
        "y target 19 µm (9 +10 µm) is outside the workspace [0.5, 18] µm; nothing moved"
    );
    for bad in [[None, None], [Some(f64::NAN), None]] {
        let e = s.apply(Command::MoveBy { delta_um: bad }).unwrap_err();
        assert!(matches!(e, CommandError::BadRequest(_)), "{e:?}");
    }
    assert_eq!(s.status().target_um, before.target_um);
    assert_eq!(s.status().activity, ActivityKind::Idle);
}

#[test]
fn start_ramps_gently_to_the_safe_duty() {
    let mut s = Stage::new(&cfg(), FACTS, 1);
    let mut p = TestPlant::new();
    let mut last = 0.0;
    for _ in 0..20_000 {
        let t = s.tick(Some(p.position_um), DT);
        assert!(t.duty[0] - last <= cfg().safe_ramp_duty_per_s * DT + 1e-12);
        last = t.duty[0];
        p.step(t.duty);
    }
    assert_eq!(s.status().duty, FACTS.safe_duty);
    assert!(!s.status().servo);
    let held = StageConfig {
        start_in_safe_state: false,
        ..cfg()
    };
    let mut s = Stage::new(&held, FACTS, 1);
    s.tick(Some([0.0; AXES]), DT);
    assert_eq!(s.status().duty, [0.0; AXES]);
}

#[test]
fn nn_modes_need_a_trained_compensator() {
    let (mut s, _) = started();
    let e = s.apply(Command::SetMode(Mode::PiNn)).unwrap_err();
    assert!(matches!(e, CommandError::NotTrained(_)));
    assert_eq!(s.status().mode, Mode::PiLffc);
    assert!(s.apply(Command::SetMode(Mode::Pi)).is_ok());
}

#[test]
fn move_reaches_target_and_settles_in_every_pi_mode() {
    for mode in [Mode::Pi, Mode::PiLffc] {
        let (mut s, mut p) = servoed();
        s.apply(Command::SetMode(mode)).unwrap();
        s.apply(Command::Move {
            target_um: [Some(10.0), Some(5.0)],
        })
        .unwrap();
        assert!(s.status().servo);
        let mut ev = Vec::new();
        run(&mut s, &mut p, 20_000, &mut ev);
        assert!(
            ev.iter()
                .any(|e| matches!(e, StageEvent::MoveSettled { .. })),
            "{mode}: {ev:?}"
        );
        let st = s.status();
        assert!((st.position_um[0] - 10.0).abs() < 0.05, "{mode} {st:?}");
        assert!((st.position_um[1] - 5.0).abs() < 0.05, "{mode} {st:?}");
        assert_eq!(st.on_target, [true, true]);
        assert_eq!(st.activity, ActivityKind::Idle);
    }
}

#[test]
fn stop_freezes_a_move_and_servo_off_ends_training() {
    let (mut s, mut p) = servoed();
    s.apply(Command::Move {
        target_um: [Some(15.0), None],
    })
    .unwrap();
    run(&mut s, &mut p, 1_500, &mut Vec::new());
    let mid = s.status().reference_um[0];
    assert!(mid > 1.0 && mid < 15.0, "{mid}");
    s.apply(Command::Stop).unwrap();
    run(&mut s, &mut p, 5_000, &mut Vec::new());
    let st = s.status();
    assert_eq!(st.activity, ActivityKind::Idle);
    assert_eq!(st.reference_um[0], mid);
    assert!((st.position_um[0] - mid).abs() < 0.1);

    s.apply(Command::StartTraining {
        axes: [true, false],
        budget_s: 10.0,
    })
    .unwrap();
    run(&mut s, &mut p, 100, &mut Vec::new());
    s.apply(Command::Servo(false)).unwrap();
    let mut ev = Vec::new();
    run(&mut s, &mut p, 10, &mut ev);
    assert!(matches!(
        ev.as_slice(),
        [StageEvent::TrainDone {
            reason: TrainStopReason::Requested,
            ..
        }]
    ));
    let st = s.status();
    assert!(st.activity == ActivityKind::Idle && !st.servo);
}

#[test]
fn servo_on_is_bumpless() {
    let (mut s, mut p) = started();
    s.apply(Command::Drive { duty: [0.6, 0.4] }).unwrap();
    run(&mut s, &mut p, 5_000, &mut Vec::new());
    assert_eq!(s.status().duty, [0.6, 0.4]);
    s.apply(Command::Servo(true)).unwrap();
    let t = s.tick(Some(p.position_um), DT);
    for a in 0..AXES {
        assert!((t.duty[a] - s.status().duty[a]).abs() < 1e-3);
        assert!((t.duty[a] - [0.6, 0.4][a]).abs() < 2e-3, "{:?}", t.duty);
    }
}

/// Regression: switching to mode `open` with the servo on used to ramp the duty to the
/// stale open-loop target (the safe duty from start), moving the stage.
#[test]
fn mode_open_holds_the_last_duty() {
    let (mut s, mut p) = servoed();
    s.apply(Command::Move {
        target_um: [Some(15.0), Some(4.0)],
    })
    .unwrap();
    run(&mut s, &mut p, 20_000, &mut Vec::new());
    let held = s.status().duty;
    assert!((held[0] - 0.5).abs() > 0.1, "{held:?}");
    s.apply(Command::SetMode(Mode::Open)).unwrap();
    run(&mut s, &mut p, 5_000, &mut Vec::new());
    for a in 0..AXES {
        assert!(
            (s.status().duty[a] - held[a]).abs() < 1e-9,
            "{:?}",
            s.status()
        );
    }
}

#[test]
fn drive_ramps_instead_of_stepping() {
    let (mut s, mut p) = started();
    let before = s.status().duty;
    s.apply(Command::Drive { duty: [1.0, 0.0] }).unwrap();
    let t = s.tick(Some(p.position_um), DT);
    assert!(t.duty[0] - before[0] <= cfg().drive_ramp_duty_per_s * DT + 1e-12);
    assert!(t.duty[0] > before[0]);
    run(&mut s, &mut p, 6_000, &mut Vec::new());
    assert_eq!(s.status().duty, [1.0, 0.0]);
}

fn expect_fault(s: &mut Stage, p: &mut TestPlant, measured: Option<Axes<f64>>, kind: FaultKind) {
    s.apply(Command::Servo(true)).unwrap();
    s.apply(Command::Move {
        target_um: [Some(12.0), Some(12.0)],
    })
    .unwrap();
    run(s, p, 3_000, &mut Vec::new());
    let duty_before = s.status().duty;
    let t = s.tick(measured, DT);
    assert_eq!(t.sample.fault, Some(kind));
    assert!(!t.sample.servo);
    // No violent jump: at most one ramp step towards the safe duty.
    let step = cfg().safe_ramp_duty_per_s * DT + 1e-12;
    for a in 0..AXES {
        assert!((t.duty[a] - duty_before[a]).abs() <= step);
    }
    let mut ev = vec![t.event.unwrap()];
    run(s, p, 100, &mut ev);
    assert!(ev.contains(&StageEvent::Fault(kind)), "{ev:?}");
    // Latched: motion refused until reset; the duty keeps ramping to the safe duty.
    let e = s
        .apply(Command::Move {
            target_um: [Some(5.0), None],
        })
        .unwrap_err();
    assert!(matches!(e, CommandError::Fault(_)));
    assert!(matches!(
        s.apply(Command::Servo(true)).unwrap_err(),
        CommandError::Fault(_)
    ));
    run(s, p, 20_000, &mut Vec::new());
    assert_eq!(s.status().duty, FACTS.safe_duty);
    assert_eq!(s.status().fault, Some(kind));
    s.apply(Command::Reset).unwrap();
    run(s, p, 10, &mut Vec::new());
    assert_eq!(s.status().fault, None);
    assert!(!s.status().servo);
    // Regression (no implicit servo): a move after the reset used to switch the servo on and
    // start moving at once. It is refused until the servo is switched on.
    let e = s
        .apply(Command::Move {
            target_um: [Some(5.0), None],
        })
        .unwrap_err();
    assert_eq!(e, SERVO_OFF);
    assert!(!s.status().servo);
    s.apply(Command::Servo(true)).unwrap();
    s.apply(Command::Move {
        target_um: [Some(5.0), None],
    })
    .unwrap();
}

#[test]
fn encoder_faults_latch_until_reset() {
    let (mut s, mut p) = started();
    expect_fault(&mut s, &mut p, None, FaultKind::EncoderRead);
    let (mut s, mut p) = started();
    expect_fault(
        &mut s,
        &mut p,
        Some([f64::NAN, 1.0]),
        FaultKind::EncoderNonFinite,
    );
    let (mut s, mut p) = started();
    let mut far = p.position_um;
    far[1] += 2.0; // 2 µm in 0.1 ms = 20 mm/s > 6.1 mm/s
    expect_fault(&mut s, &mut p, Some(far), FaultKind::EncoderJump);
}

#[test]
fn a_legal_fast_motion_is_no_jump() {
    let (mut s, p) = started();
    let mut pos = p.position_um;
    for _ in 0..100 {
        pos[0] += 0.5; // 5 mm/s
        s.tick(Some(pos), DT);
    }
    assert_eq!(s.status().fault, None);
}

#[test]
fn daemon_faults_latch() {
    let (mut s, mut p) = started();
    s.apply(Command::Fault(FaultKind::MissedDeadlines)).unwrap();
    let mut ev = Vec::new();
    run(&mut s, &mut p, 10, &mut ev);
    assert_eq!(ev, vec![StageEvent::Fault(FaultKind::MissedDeadlines)]);
    assert_eq!(s.status().fault, Some(FaultKind::MissedDeadlines));
}

#[test]
fn circle_track_reports_errors() {
    let (mut s, mut p) = servoed();
    let traj = Trajectory::Circle {
        radius_um: 5.0,
        freq_hz: 2.0,
        center_um: [9.0, 9.0],
        cycles: 1.0,
    };
    s.apply(Command::Track(traj)).unwrap();
    assert!(matches!(
        s.apply(Command::Move {
            target_um: [Some(5.0), None]
        })
        .unwrap_err(),
        CommandError::Busy(_)
    ));
    let mut ev = Vec::new();
    run(&mut s, &mut p, 40_000, &mut ev);
    let done = ev
        .iter()
        .find_map(|e| match e {
            StageEvent::TrackDone {
                max_error_um,
                rms_error_um,
            } => Some((*max_error_um, *rms_error_um)),
            _ => None,
        })
        .expect("TrackDone");
    for a in 0..AXES {
        assert!(done.0[a] > 0.0 && done.0[a] < 2.0, "{done:?}");
        assert!(done.1[a] > 0.0 && done.1[a] <= done.0[a]);
    }
    let bad = Trajectory::Circle {
        radius_um: 9.0,
        freq_hz: 2.0,
        center_um: [9.0, 9.0],
        cycles: 1.0,
    };
    assert!(matches!(
        s.apply(Command::Track(bad)).unwrap_err(),
        CommandError::OutOfRange(_)
    ));
}

#[test]
fn calibration_measures_the_plant() {
    let (mut s, mut p) = servoed();
    s.apply(Command::Calibrate).unwrap();
    let mut ev = Vec::new();
    run(&mut s, &mut p, 60_000, &mut ev);
    let lffc = ev
        .iter()
        .find_map(|e| match e {
            StageEvent::CalibrationDone { lffc, applied, .. } => {
                assert!(*applied);
                Some(*lffc)
            }
            _ => None,
        })
        .expect("CalibrationDone");
    for l in lffc {
        // The test plant: duty = sqrt(pos / 30).
        assert!(
            (l.dv_min - (l.b_min_um / 30.0).sqrt()).abs() < 2e-3,
            "{l:?}"
        );
        assert!(
            (l.dv_max - (l.b_max_um / 30.0).sqrt()).abs() < 2e-3,
            "{l:?}"
        );
    }
    assert_eq!(s.status().lffc, lffc);
}

#[test]
fn calibration_that_cannot_reach_a_boundary_is_not_applied() {
    let (mut s, mut p) = servoed();
    let before = s.status().lffc;
    s.apply(Command::Calibrate).unwrap();
    let mut done = None;
    for _ in 0..60_000 {
        let t = s.tick(Some(p.position_um), DT);
        if let Some(StageEvent::CalibrationDone {
            applied,
            max_error_um,
            ..
        }) = t.event
        {
            done = Some((applied, max_error_um));
        }
        p.step(t.duty);
        // X's stroke ends at 12 µm: the upper boundary (16 µm) cannot be held.
        p.position_um[0] = p.position_um[0].min(12.0);
    }
    let (applied, max_error_um) = done.expect("CalibrationDone");
    assert!(!applied);
    assert!(max_error_um[0] > 3.0, "{max_error_um:?}");
    assert!(max_error_um[1] < 0.5, "{max_error_um:?}");
    assert_eq!(s.status().lffc, before, "the LFFC in use stays");
    assert_eq!(s.status().activity, ActivityKind::Idle);
}

#[test]
fn training_runs_reports_and_stops() {
    let mut c = cfg();
    c.train.sse_window = 20;
    c.train.plateau_stop = false;
    let mut s = Stage::new(&c, FACTS, 3);
    let mut p = TestPlant::new();
    run(&mut s, &mut p, 10, &mut Vec::new());
    s.apply(Command::Servo(true)).unwrap();
    s.apply(Command::StartTraining {
        axes: [true, true],
        budget_s: 100.0,
    })
    .unwrap();
    assert_eq!(s.status().activity, ActivityKind::Training);
    assert!(matches!(
        s.apply(Command::Calibrate).unwrap_err(),
        CommandError::Busy(_)
    ));
    let mut ev = Vec::new();
    run(&mut s, &mut p, 30_000, &mut ev);
    assert!(
        ev.iter().any(|e| matches!(e, StageEvent::TrainProgress(_))),
        "{ev:?}"
    );
    s.apply(Command::StopTraining).unwrap();
    run(&mut s, &mut p, 10, &mut ev);
    assert!(ev.iter().any(|e| matches!(
        e,
        StageEvent::TrainDone {
            reason: TrainStopReason::Requested,
            ..
        }
    )));
    let st = s.status();
    assert!(st.activity == ActivityKind::Idle && st.trained && st.servo);
    s.apply(Command::SetMode(Mode::PiNn)).unwrap();
}

#[test]
fn weights_are_loaded_by_value_and_refused_while_busy() {
    let (mut s, mut p) = servoed();
    let fresh = Compensator::new(&NnConfig::default(), 99);
    s.load_weights(fresh.clone()).unwrap();
    assert_eq!(*s.compensator(), fresh);
    // A snapshot is a plain copy.
    let snap = s.compensator().clone();
    assert_eq!(snap, fresh);
    s.apply(Command::Track(Trajectory::Circle {
        radius_um: 2.0,
        freq_hz: 2.0,
        center_um: [9.0, 9.0],
        cycles: 1.0,
    }))
    .unwrap();
    run(&mut s, &mut p, 10, &mut Vec::new());
    let other = Compensator::new(&NnConfig::default(), 5);
    assert!(matches!(
        s.load_weights(other).unwrap_err(),
        CommandError::Busy(_)
    ));
    assert_eq!(*s.compensator(), fresh, "the weights in use stay");
    s.apply(Command::Fault(FaultKind::MissedDeadlines)).unwrap();
    let other = Compensator::new(&NnConfig::default(), 5);
    assert!(matches!(
        s.load_weights(other).unwrap_err(),
        CommandError::Fault(_)
    ));
}

#[test]
fn config_is_strict_and_defaulted() {
    let c: StageConfig = serde_json::from_str("{}").unwrap();
    assert_eq!(c, StageConfig::default());
    assert!(c.validate().is_ok());
    assert!(serde_json::from_str::<StageConfig>(r#"{"safe_duty_typo": 0.5}"#).is_err());
    let c = StageConfig {
        initial_duty: 1.5,
        ..StageConfig::default()
    };
    assert_eq!(
        c.validate(),
        Err(ConfigError::Range {
            field: "initial_duty",
            domain: "in [0, 1]",
            value: 1.5
        })
    );
    // The NN's and the training's errors arrive typed, with their own messages.
    let mut c = StageConfig::default();
    c.nn.hidden = 0;
    let e = c.validate().unwrap_err();
    assert_eq!(
        e,
        ConfigError::Nn(crate::compensator::NnConfigError::Hidden(0))
    );
    assert!(
        e.to_string().starts_with("nn.hidden must be in 1..="),
        "{e}"
    );
    let mut c = StageConfig::default();
    c.train.repetitions = 0;
    assert_eq!(
        c.validate(),
        Err(ConfigError::Train(
            crate::train::TrainConfigError::NoRepetitions
        ))
    );
    // The safe duty is the plant's, not the stage's.
    assert!(serde_json::from_str::<StageConfig>(r#"{"safe_duty": 0.5}"#).is_err());
}

#[test]
fn sample_serializes_with_the_contract_names() {
    let (mut s, p) = started();
    let t = s.tick(Some(p.position_um), DT);
    let v = serde_json::to_value(t.sample).unwrap();
    for k in [
        "t_s",
        "reference_um",
        "position_um",
        "duty",
        "lffc",
        "nn",
        "p",
        "i",
        "turning_um",
        "mode",
        "servo",
        "training",
        "fault",
    ] {
        assert!(v.get(k).is_some(), "{k}");
    }
    assert_eq!(v["mode"], "pi-lffc");
    assert!(v["fault"].is_null());
}

/// Regression (no implicit servo): `Move`, `Track`, `Calibrate` and `StartTraining` used to
/// switch the servo on. With the servo off they are refused, saying how to switch it on,
/// and nothing changes.
#[test]
fn motion_commands_need_the_servo_on() {
    let (mut s, mut p) = started();
    let before = s.status();
    let circle = Trajectory::Circle {
        radius_um: 2.0,
        freq_hz: 2.0,
        center_um: [9.0, 9.0],
        cycles: 1.0,
    };
    for cmd in [
        Command::Move {
            target_um: [Some(8.0), Some(8.0)],
        },
        Command::Track(circle),
        Command::Calibrate,
        Command::StartTraining {
            axes: [true, true],
            budget_s: 10.0,
        },
    ] {
        let e = s.apply(cmd).unwrap_err();
        assert!(matches!(e, CommandError::BadRequest(_)), "{cmd:?}");
        assert!(e.to_string().contains("pas-cli servo on"), "{e}");
        let st = s.status();
        assert!(!st.servo, "{cmd:?} switched the servo on");
        assert_eq!(st.activity, ActivityKind::Idle);
        assert_eq!(st.target_um, before.target_um);
    }
    run(&mut s, &mut p, 100, &mut Vec::new());
    assert!(!s.status().servo);
    s.apply(Command::Servo(true)).unwrap();
    s.apply(Command::Move {
        target_um: [Some(8.0), Some(8.0)],
    })
    .unwrap();
    assert_eq!(s.status().activity, ActivityKind::Moving);
}

fn start_training(s: &mut Stage, p: &mut TestPlant) {
    s.apply(Command::StartTraining {
        axes: [true, true],
        budget_s: 100.0,
    })
    .unwrap();
    run(s, p, 3_000, &mut Vec::new());
    assert_eq!(s.status().activity, ActivityKind::Training);
}

/// Regression: `Stop` during a training only asked the trainer to stop; it now ends it in the
/// tick it is applied, like every other activity, and the stage holds where it is.
#[test]
fn stop_ends_every_activity_at_once_and_holds() {
    let circle = Trajectory::Circle {
        radius_um: 3.0,
        freq_hz: 1.0,
        center_um: [9.0, 9.0],
        cycles: 3.0,
    };
    for (name, cmd) in [
        (
            "move",
            Some(Command::Move {
                target_um: [Some(15.0), Some(3.0)],
            }),
        ),
        ("track", Some(Command::Track(circle))),
        ("calibrate", Some(Command::Calibrate)),
        ("train", None),
    ] {
        let (mut s, mut p) = servoed();
        match cmd {
            Some(c) => {
                s.apply(c).unwrap();
                run(&mut s, &mut p, 3_000, &mut Vec::new());
            }
            None => start_training(&mut s, &mut p),
        }
        assert_ne!(s.status().activity, ActivityKind::Idle, "{name}");
        s.apply(Command::Stop).unwrap();
        // Ended before the next tick runs.
        let st = s.status();
        assert_eq!(st.activity, ActivityKind::Idle, "{name}");
        assert_eq!(st.target_um, st.reference_um, "{name}");
        assert!(st.servo, "{name}: stop keeps the servo on");
        let t = s.tick(Some(p.position_um), DT);
        assert!(!t.sample.training, "{name}");
        if name == "train" {
            assert!(
                matches!(
                    t.event,
                    Some(StageEvent::TrainDone {
                        reason: TrainStopReason::Requested,
                        ..
                    })
                ),
                "{:?}",
                t.event
            );
            // It holds the measured position (the axes may have run open loop).
            for a in 0..AXES {
                assert!((st.reference_um[a] - st.position_um[a]).abs() < 1e-9);
            }
        }
        let held = s.status().reference_um;
        p.step(t.duty);
        run(&mut s, &mut p, 5_000, &mut Vec::new());
        let st = s.status();
        assert_eq!(st.reference_um, held, "{name}: the reference holds");
        for a in 0..AXES {
            assert!((st.position_um[a] - held[a]).abs() < 0.2, "{name}: {st:?}");
        }
    }
}

/// `Servo(false)` ends a training (or any activity) at once too; `StopTraining` ends only a
/// training.
#[test]
fn servo_off_and_stop_training_end_a_training_at_once() {
    let (mut s, mut p) = servoed();
    start_training(&mut s, &mut p);
    s.apply(Command::Servo(false)).unwrap();
    assert_eq!(s.status().activity, ActivityKind::Idle);
    assert!(!s.status().servo);
    let (mut s, mut p) = servoed();
    start_training(&mut s, &mut p);
    s.apply(Command::StopTraining).unwrap();
    assert_eq!(s.status().activity, ActivityKind::Idle);
    assert!(s.status().servo);
    s.apply(Command::Move {
        target_um: [Some(12.0), None],
    })
    .unwrap();
    s.apply(Command::StopTraining).unwrap();
    assert_eq!(s.status().activity, ActivityKind::Moving, "not a training");
}

/// The busy table: what each activity lets through.
#[test]
fn busy_is_decided_by_the_activity_kind() {
    use command::busy;
    for kind in [
        CommandKind::Stop,
        CommandKind::ServoOff,
        CommandKind::Reset,
        CommandKind::Fault,
        CommandKind::StopTraining,
    ] {
        for a in [
            ActivityKind::Idle,
            ActivityKind::Moving,
            ActivityKind::Tracking,
            ActivityKind::Training,
            ActivityKind::Calibrating,
        ] {
            assert_eq!(busy(a, kind), None, "{kind:?} in {a}");
        }
    }
    for kind in [
        CommandKind::Move,
        CommandKind::Drive,
        CommandKind::Track,
        CommandKind::LoadWeights,
    ] {
        assert_eq!(busy(ActivityKind::Moving, kind), None, "{kind:?}");
        for a in [
            ActivityKind::Tracking,
            ActivityKind::Training,
            ActivityKind::Calibrating,
        ] {
            assert!(
                matches!(busy(a, kind), Some(CommandError::Busy(_))),
                "{kind:?} in {a}"
            );
        }
    }
    assert_eq!(busy(ActivityKind::Tracking, CommandKind::ServoOn), None);
    assert!(busy(ActivityKind::Training, CommandKind::ServoOn).is_some());
}

/// One owner per fact: the encoder-jump allowance and the default on-target tolerance are two
/// counts of the plant's resolution, the safe duty is the plant's.
#[test]
fn the_plants_facts_set_the_allowances_and_the_safe_duty() {
    let coarse = PlantFacts {
        safe_duty: [0.3, 0.6],
        resolution_um: 1.0,
    };
    for (facts, faults) in [(FACTS, true), (coarse, false)] {
        let mut s = Stage::new(&cfg(), facts, 1);
        let mut pos = [5.0; AXES];
        s.tick(Some(pos), DT);
        // 2 µm in one tick: 20 mm/s, beyond 6.1 mm/s + two counts of 0.061 µm, within two
        // counts of 1 µm.
        pos[0] += 2.0;
        s.tick(Some(pos), DT);
        assert_eq!(s.status().fault.is_some(), faults, "{facts:?}");
    }
    let mut s = Stage::new(&cfg(), coarse, 1);
    let mut p = TestPlant::new();
    run(&mut s, &mut p, 20_000, &mut Vec::new());
    assert_eq!(
        s.status().duty,
        coarse.safe_duty,
        "the start ramp ends at the plant's"
    );
    assert!(s.at_safe_duty());
    s.apply(Command::Servo(true)).unwrap();
    run(&mut s, &mut p, 2_000, &mut Vec::new());
    // Held within 2 µm (two counts of 1 µm) of the target: on target.
    let st = s.status();
    for a in 0..AXES {
        assert!((st.position_um[a] - st.target_um[a]).abs() < 2.0, "{st:?}");
    }
    assert_eq!(st.on_target, [true, true]);
    assert_eq!(s.settle_rule()[0].window_um, 2.0);
}

/// Ticks until `status.on_target` is true on both axes (bounded by `max`).
fn ticks_until_on_target(s: &mut Stage, p: &mut TestPlant, max: usize) -> Option<usize> {
    for n in 0..max {
        if s.status().on_target == [true, true] {
            return Some(n);
        }
        run(s, p, 1, &mut Vec::new());
    }
    None
}

#[test]
fn on_target_is_the_window_held_for_the_settle_time() {
    let (mut s, mut p) = servoed();
    s.apply(Command::Move {
        target_um: [Some(10.0), Some(5.0)],
    })
    .unwrap();
    assert!(ticks_until_on_target(&mut s, &mut p, 40_000).is_some());
    let hold_ticks = (s.config().settle[0].time_s / DT).round() as usize;
    // A move to where the stage is: in the window from the applying tick, but on target (and
    // settled) only after the settle time.
    let here = s.status().target_um;
    s.apply(Command::Move {
        target_um: [Some(here[0]), Some(here[1])],
    })
    .unwrap();
    assert_eq!(
        s.status().on_target,
        [false, false],
        "a new move restarts it"
    );
    let mut ev = Vec::new();
    let mut on_at = None;
    for n in 0..2 * hold_ticks {
        run(&mut s, &mut p, 1, &mut ev);
        if on_at.is_none() && s.status().on_target == [true, true] {
            on_at = Some(n);
        }
    }
    // The applying tick is tick 0; the settle time has passed in tick `hold_ticks`.
    assert_eq!(on_at, Some(hold_ticks));
    assert!(
        ev.contains(&StageEvent::MoveSettled {
            settle_s: [0.0, 0.0]
        }),
        "{ev:?}"
    );
    // One tick outside X's window (a disturbance the encoder sees) restarts X's settle time
    // and leaves Y on target.
    p.position_um[0] += 3.0 * s.settle_rule()[0].window_um;
    run(&mut s, &mut p, 1, &mut Vec::new());
    assert_eq!(s.status().on_target, [false, true]);
    p.position_um[0] = s.status().target_um[0];
    let back = ticks_until_on_target(&mut s, &mut p, 20_000).expect("on target again");
    assert!(back >= hold_ticks, "{back} < {hold_ticks}");
}

#[test]
fn a_wave_is_checked_runs_and_stop_reports_it_stopped() {
    use crate::wave::{AxisWave, Shape, Wave, WaveError};
    let sine = |amplitude_um: f64, freq_hz: f64| AxisWave {
        shape: Shape::Sine {
            amplitude_um,
            freq_hz,
        },
        offset_um: 9.0,
        phase_rad: 0.0,
    };
    let wave = Wave {
        axes: [Some(sine(3.0, 5.0)), None],
        cycles: None,
    };
    // Servo off: refused, nothing changes.
    let (mut s, mut p) = started();
    assert_eq!(s.start_wave(&wave), Err(SERVO_OFF));
    let (mut s2, _) = servoed();
    s2.require_reference([true, false]);
    assert_eq!(
        s2.start_wave(&wave),
        Err(command::NOT_REFERENCED[0]),
        "an unreferenced axis with a waveform"
    );
    s.apply(Command::Servo(true)).unwrap();
    run(&mut s, &mut p, 1, &mut Vec::new());
    let before = s.status();
    // Too fast and outside the soft limits: refused with the numbers, nothing changes.
    let fast = Wave {
        axes: [Some(sine(3.0, 500.0)), None],
        cycles: Some(1.0),
    };
    assert!(matches!(
        s.start_wave(&fast),
        Err(CommandError::Wave(WaveError::TooFast { axis: 0, .. }))
    ));
    s.apply(Command::SetParam {
        param: Param::SoftMax(0),
        value: ParamValue::Number(11.0),
    })
    .unwrap();
    let e = s.start_wave(&wave).unwrap_err();
    assert!(
        matches!(
            e,
            CommandError::Wave(WaveError::OutOfRange { soft: true, .. })
        ),
        "{e}"
    );
    assert!(e.to_string().ends_with("; nothing moved"), "{e}");
    assert_eq!(s.status().activity, before.activity);
    assert_eq!(s.status().target_um, before.target_um);
    s.apply(Command::SetParam {
        param: Param::SoftMax(0),
        value: ParamValue::Number(18.0),
    })
    .unwrap();
    // Accepted: waving, busy, the soft limits busy; stop ends it with its errors.
    s.start_wave(&wave).unwrap();
    assert_eq!(s.status().activity, ActivityKind::Waving);
    assert!(matches!(
        s.apply(Command::Move {
            target_um: [Some(5.0), None]
        }),
        Err(CommandError::Busy(_))
    ));
    assert!(matches!(
        s.apply(Command::SetParam {
            param: Param::SoftMax(0),
            value: ParamValue::Number(17.0),
        }),
        Err(CommandError::Param(ParamError::Busy { .. }))
    ));
    assert!(matches!(s.start_wave(&wave), Err(CommandError::Busy(_))));
    let mut ev = Vec::new();
    run(&mut s, &mut p, 30_000, &mut ev);
    assert!(ev.iter().all(|e| !matches!(e, StageEvent::WaveDone { .. })));
    s.apply(Command::Stop).unwrap();
    run(&mut s, &mut p, 1, &mut ev);
    let done = ev
        .iter()
        .find_map(|e| match *e {
            StageEvent::WaveDone {
                rms_error_um,
                cycles,
                stopped,
                ..
            } => Some((rms_error_um, cycles, stopped)),
            _ => None,
        })
        .expect("WaveDone");
    assert!(done.2, "stopped");
    assert!(done.1 > 1.0, "{done:?}");
    assert!(done.0[0] > 0.0 && done.0[0] < 1.0, "{done:?}");
    assert_eq!(s.status().activity, ActivityKind::Idle);
}

/// Max error per axis of a 2 Hz circle in the stage's mode.
fn circle_max_error(s: &mut Stage, p: &mut TestPlant) -> Axes<f64> {
    s.apply(Command::Track(Trajectory::Circle {
        radius_um: 7.0,
        freq_hz: 2.0,
        center_um: [9.25, 9.25],
        cycles: 2.0,
    }))
    .unwrap();
    let mut ev = Vec::new();
    run(s, p, 60_000, &mut ev);
    ev.iter()
        .find_map(|e| match e {
            StageEvent::TrackDone { max_error_um, .. } => Some(*max_error_um),
            _ => None,
        })
        .expect("TrackDone")
}

/// `pi-pim` is refused until a hysteresis model of both axes is held; the stage's own sweep,
/// fitted off the tick, gives one, and its inverse as the feedforward cuts the PI's error.
#[test]
fn pi_pim_needs_a_model_and_its_inverse_feeds_forward() {
    let (mut s, mut p) = servoed();
    let e = s.apply(Command::SetMode(Mode::PiPim)).unwrap_err();
    assert_eq!(e, command::NO_HYSTERESIS_MODEL);
    assert!(
        e.to_string().contains("pas-cli calibrate --hysteresis"),
        "{e}"
    );
    assert_eq!(s.status().hysteresis_model, [false; AXES]);
    assert!(s.hysteresis().is_none());

    s.apply(Command::SetMode(Mode::Pi)).unwrap();
    let pi = circle_max_error(&mut s, &mut p);

    s.apply(Command::CalibrateHysteresis { axes: [true; AXES] })
        .unwrap();
    assert_eq!(s.status().activity, ActivityKind::Calibrating);
    let mut ev = Vec::new();
    run(&mut s, &mut p, 100_000, &mut ev);
    let samples = ev
        .iter()
        .find_map(|e| match e {
            StageEvent::HysteresisSwept { axes, samples } => Some((*axes, *samples)),
            _ => None,
        })
        .expect("HysteresisSwept");
    assert_eq!(samples.0, [true; AXES]);
    assert_eq!(samples.1 as usize, s.sweep().len());
    let cfg = crate::hysteresis::FitConfig::default();
    let fit_x = crate::hysteresis::fit_record(s.sweep(), 0, &cfg).unwrap();
    let fit_y = crate::hysteresis::fit_record(s.sweep(), 1, &cfg).unwrap();
    // The test plant has no hysteresis: a close fit.
    assert!(
        fit_x.rms_um < 0.1 && fit_y.rms_um < 0.1,
        "{fit_x:?} {fit_y:?}"
    );

    // One axis is not enough for the mode.
    let only_x = crate::hysteresis::HysteresisModel {
        axes: [Some(fit_x.model), None],
        residual_um: [Some((fit_x.rms_um, fit_x.max_um)), None],
        swept_state: [Some(fit_x.end_state), None],
    };
    s.load_hysteresis(only_x).unwrap();
    assert_eq!(s.status().hysteresis_model, [true, false]);
    assert_eq!(
        s.apply(Command::SetMode(Mode::PiPim)).unwrap_err(),
        command::NO_HYSTERESIS_MODEL
    );
    // Y added: both held, the mode is accepted.
    let only_y = crate::hysteresis::HysteresisModel {
        axes: [None, Some(fit_y.model)],
        residual_um: [None, Some((fit_y.rms_um, fit_y.max_um))],
        swept_state: [None, Some(fit_y.end_state)],
    };
    s.load_hysteresis(only_y).unwrap();
    assert_eq!(
        s.hysteresis().unwrap().axes,
        [Some(fit_x.model), Some(fit_y.model)]
    );
    s.apply(Command::SetMode(Mode::PiPim)).unwrap();
    let pim = circle_max_error(&mut s, &mut p);
    for a in 0..AXES {
        assert!(
            pim[a] < 0.5 * pi[a],
            "axis {a}: pi-pim {pim:?} vs pi {pi:?}"
        );
    }
    // The model travels with the weights.
    let w = s.weights();
    assert_eq!(w.hysteresis, s.hysteresis().copied());
}

#[test]
fn the_state_variants_plays_follow_the_reference_outside_the_nn_modes() {
    // A state compensator held while the stage servos in pi: the plays see the reference
    // fall from 15 to 8 µm, so on the switch to pi-nn the nets see the falling branch.
    let (mut s, mut p) = servoed();
    let nn = NnConfig {
        variant: NnVariant::State,
        ..NnConfig::default()
    };
    let fresh = Compensator::new(&nn, 3);
    let comp = Compensator::from_parts(nn, fresh.nets(), true, *fresh.stats()).unwrap();
    s.load_weights(comp).unwrap();
    s.apply(Command::SetMode(Mode::Pi)).unwrap();
    for target in [15.0, 8.0] {
        s.apply(Command::Move {
            target_um: [Some(target), Some(target)],
        })
        .unwrap();
        run(&mut s, &mut p, 20_000, &mut Vec::new());
    }
    s.apply(Command::SetMode(Mode::PiNn)).unwrap();
    run(&mut s, &mut p, 1, &mut Vec::new());
    let plays = s.compensator().last_inputs().plays;
    for axis in 0..AXES {
        // The 0.1 play is on its falling edge (offset -1); the widest (0.3 of the
        // workspace, wider than the 0.4 fall) still remembers the 15 µm peak: its edge
        // lies 0.3 below it, 0.1 above the reference (offset -1/3). Fed only from the
        // switch on, every play would be at rest (0).
        let [_, middle, widest] = plays[axis];
        assert!(
            (middle + 1.0).abs() < 1e-6,
            "axis {axis}: {:?}",
            plays[axis]
        );
        assert!(
            (widest + 1.0 / 3.0).abs() < 0.02,
            "axis {axis}: {:?}",
            plays[axis]
        );
    }
}

#[test]
fn a_learned_scan_is_dropped_when_the_feedforward_it_corrects_changes() {
    use crate::raster::{Raster, DEFAULT_TURNAROUND_FRACTION};
    let raster = Raster {
        x_um: [6.0, 12.0],
        y_um: [8.0, 10.0],
        lines: 2,
        line_rate_hz: 20.0,
        serpentine: true,
        turnaround_fraction: DEFAULT_TURNAROUND_FRACTION,
    };
    let learn = |s: &mut Stage, p: &mut TestPlant| {
        s.apply(Command::LearnScan { raster, frames: 1 }).unwrap();
        run(s, p, 40_000, &mut Vec::new());
        assert_eq!(s.status().activity, ActivityKind::Idle);
        assert!(s.learned_scan().is_some(), "one frame learned");
    };
    let (mut s, mut p) = servoed();
    learn(&mut s, &mut p);
    s.load_weights(Compensator::new(&NnConfig::default(), 4))
        .unwrap();
    assert!(s.learned_scan().is_none(), "other NN weights");
    learn(&mut s, &mut p);
    s.load_all_weights(s.weights()).unwrap();
    assert!(s.learned_scan().is_none(), "a weights document");
    learn(&mut s, &mut p);
    s.apply(Command::Calibrate).unwrap();
    run(&mut s, &mut p, 400_000, &mut Vec::new());
    assert_eq!(s.status().activity, ActivityKind::Idle);
    assert!(s.learned_scan().is_none(), "a new LFFC line");
}

#[test]
fn a_changed_feedforward_forgets_a_learned_tracks_integral_but_keeps_the_correction() {
    use crate::ilc::Correction;
    use crate::stage::activity::LearnedCorrection;
    let learned = LearnedCorrection {
        trajectory: Trajectory::Circle {
            radius_um: 5.0,
            freq_hz: 2.0,
            center_um: [9.0, 9.0],
            cycles: 1.0,
        },
        mode: Mode::PiLffc,
        periods: 20,
        correction: Correction::zero(64),
        integral_duty: Some([0.01, -0.02]),
    };
    let (mut s, mut p) = servoed();
    let forgotten = |s: &Stage| {
        let l = s.learned().expect("the correction stays");
        assert_eq!((l.periods, l.correction), (20, learned.correction));
        l.integral_duty.is_none()
    };
    s.load_learned(Some(learned)).unwrap();
    assert!(!forgotten(&s), "held as loaded");
    s.load_weights(Compensator::new(&NnConfig::default(), 4))
        .unwrap();
    assert!(forgotten(&s), "other NN weights");
    s.load_learned(Some(learned)).unwrap();
    s.apply(Command::Calibrate).unwrap();
    run(&mut s, &mut p, 400_000, &mut Vec::new());
    assert_eq!(s.status().activity, ActivityKind::Idle);
    assert!(forgotten(&s), "a new LFFC line");
}

#[test]
fn a_stop_in_the_hold_after_a_learning_scans_frame_reports_that_frames_row_first() {
    use crate::raster::Raster;
    // At a 1 kHz loop a 12.5 µs lead-out is shorter than a tick: a frame's last line and its
    // end fall in one tick, and the frame's row is reported in the tick that holds after it.
    let raster = Raster {
        x_um: [6.0, 7.0],
        y_um: [8.0, 8.2],
        lines: 2,
        line_rate_hz: 200.0,
        serpentine: true,
        turnaround_fraction: 0.05,
    };
    let dt = 1e-3;
    let (mut s, mut p) = servoed();
    s.apply(Command::LearnScan { raster, frames: 5 }).unwrap();
    let mut held = false;
    for _ in 0..20_000 {
        let t = s.tick(Some(p.position_um), dt);
        for _ in 0..10 {
            p.step(t.duty);
        }
        while s.pop_event().is_some() {}
        if let Activity::LearnScan(a) = &s.activity {
            if a.pending_frame().is_some() {
                held = true;
                break;
            }
        }
    }
    assert!(held, "no hold after a frame");
    let Some(StageEvent::ScanFrame { frame, .. }) = (match &s.activity {
        Activity::LearnScan(a) => a.pending_frame(),
        _ => None,
    }) else {
        unreachable!()
    };
    s.apply(Command::Stop).unwrap();
    let t = s.tick(Some(p.position_um), dt);
    let mut events: Vec<StageEvent> = t.event.into_iter().collect();
    while let Some(e) = s.pop_event() {
        events.push(e);
    }
    let scan: Vec<&StageEvent> = events
        .iter()
        .filter(|e| {
            matches!(
                e,
                StageEvent::ScanFrame { .. } | StageEvent::ScanDone { .. }
            )
        })
        .collect();
    assert!(
        matches!(scan[..], [StageEvent::ScanFrame { frame: f, .. }, StageEvent::ScanDone { lines: 0, stopped: true, .. }] if *f == frame),
        "{events:?}"
    );
    assert_eq!(s.status().activity, ActivityKind::Idle);
    assert_eq!(s.learned_scan().map(|l| l.frames), Some(u64::from(frame)));
}

#[test]
fn the_mode_cannot_change_while_a_scan_runs() {
    use crate::raster::{Raster, DEFAULT_TURNAROUND_FRACTION};
    // In pi a scan is not bound by a feedforward's speed limit: a switch to a mode with a
    // feedforward in the middle of it would bypass that check (Raster::validate_for_mode).
    let raster = Raster {
        x_um: [6.0, 12.0],
        y_um: [8.0, 10.0],
        lines: 2,
        line_rate_hz: 20.0,
        serpentine: true,
        turnaround_fraction: DEFAULT_TURNAROUND_FRACTION,
    };
    for learn in [false, true] {
        let (mut s, mut p) = servoed();
        s.apply(Command::SetMode(Mode::Pi)).unwrap();
        s.apply(if learn {
            Command::LearnScan { raster, frames: 2 }
        } else {
            Command::Scan(raster)
        })
        .unwrap();
        run(&mut s, &mut p, 2_000, &mut Vec::new());
        assert_eq!(s.status().activity, ActivityKind::Scanning);
        let e = s.apply(Command::SetMode(Mode::PiLffc)).unwrap_err();
        assert!(matches!(e, CommandError::Busy(_)), "{e:?}");
        assert_eq!(s.status().mode, Mode::Pi);
    }
}
