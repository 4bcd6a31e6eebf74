//! The identify activity against the simulated stage: the default stage and variants of its
//! mechanics and driver, each axis's mode found within 3 % in frequency and 30 % in damping
//! (the simulator's true values), and the analysis's verdict plausible.

use pas::core::identify::Capture;
use pas::core::runner;
use pas::core::stage::{
    ActivityKind, Command, CommandError, FaultKind, Stage, StageConfig, StageEvent,
};
use pas::core::{Mode, AXES};
use pas::plant::sim::{SimConfig, SimPlant};
use pas::plant::Plant;

const DT: f64 = 1e-4;

/// Brings the stage to 9 µm in `pi` and identifies both axes; returns the identification and
/// the simulated seconds it took.
fn identify(sim: &SimConfig, seed: u64) -> (Capture, f64) {
    let mut plant = SimPlant::new(sim, DT, seed);
    let mut stage = Stage::new(&StageConfig::default(), plant.facts(), seed);
    let mut capture = Capture::default();
    let tick = |stage: &mut Stage, plant: &mut SimPlant, capture: &mut Capture| {
        let s = runner::step(stage, plant, DT);
        assert!(!s.write_failed);
        if let Some(StageEvent::Fault(f)) = s.tick.event {
            panic!("fault {f}");
        }
        s.tick.event.is_some_and(|e| capture.take(&e))
    };
    stage.apply(Command::Drive { duty: [0.5; AXES] }).unwrap();
    for _ in 0..10_000 {
        tick(&mut stage, &mut plant, &mut capture);
    }
    stage.apply(Command::SetMode(Mode::Pi)).unwrap();
    stage.apply(Command::Servo(true)).unwrap();
    stage
        .apply(Command::Move {
            target_um: [Some(9.0); AXES],
        })
        .unwrap();
    for _ in 0..15_000 {
        tick(&mut stage, &mut plant, &mut capture);
    }
    stage
        .apply(Command::Identify { axes: [true; AXES] })
        .unwrap();
    let mut ticks = 0u64;
    while !tick(&mut stage, &mut plant, &mut capture) {
        ticks += 1;
        assert!(ticks < 1_200_000, "identify did not end within 120 s");
    }
    (capture, ticks as f64 * DT)
}

/// The simulator's true (frequency, damping, lag) of `axis`.
fn truth(sim: &SimConfig, axis: usize) -> (f64, f64, f64) {
    let a = sim.axis(axis);
    (
        a.mechanics.natural_frequency_hz,
        a.mechanics.damping_ratio,
        a.driver.filter_time_constant_s,
    )
}

/// Identifies `sim` and checks every axis: plausible, mode within 3 % in frequency and 30 %
/// in damping of the truth. Prints the figures (`--nocapture`).
fn check(name: &str, sim: &SimConfig, seed: u64) {
    let (capture, took_s) = identify(sim, seed);
    let ids = capture.analyse(DT);
    assert_eq!(ids.len(), AXES, "{name}");
    let mut failed = Vec::new();
    for id in &ids {
        let (f, z, lag) = truth(sim, id.axis);
        let Some(m) = id.model.as_ref() else {
            failed.push(format!("{name} {}: no model: {:?}", id.axis, id.problems));
            continue;
        };
        let ef = m.frequency_hz.value / f - 1.0;
        let ez = m.damping_ratio.value / z - 1.0;
        let el = m.driver_lag_s.value - lag;
        println!(
            "| {name} | {} | {f:.0} | {:.1} ± {:.1} | {:+.2}% | {z:.3} | {:.4} ± {:.4} | {:+.1}% | {:.2} | {:.2} ± {:.2} | {:+.2} | {:.2} | {:.4} | {:.3} | {:.2} | {took_s:.1} |",
            ["x", "y"][id.axis],
            m.frequency_hz.value,
            m.frequency_hz.sigma,
            100.0 * ef,
            m.damping_ratio.value,
            m.damping_ratio.sigma,
            100.0 * ez,
            lag * 1e3,
            m.driver_lag_s.value * 1e3,
            m.driver_lag_s.sigma * 1e3,
            el * 1e3,
            m.gain_um_per_duty.value,
            id.ultimate_gain.map_or(f64::NAN, |k| k.value),
            id.ultimate_period_s.map_or(f64::NAN, |t| t.value * 1e3),
            m.rms,
        );
        if !(id.plausible() && ef.abs() <= 0.03 && ez.abs() <= 0.30) {
            failed.push(format!(
                "{name} {}: fn {ef:+.4}, zeta {ez:+.4}, problems {:?}",
                id.axis, id.problems
            ));
        }
    }
    assert!(failed.is_empty(), "{failed:#?}");
}

/// A variant of the default stage: both axes' mode and driver lag replaced.
fn variant(f: [f64; AXES], z: [f64; AXES], lag_s: [f64; AXES]) -> SimConfig {
    let mut sim = SimConfig::default();
    for (axis, a) in [&mut sim.x, &mut sim.y].into_iter().enumerate() {
        a.mechanics.natural_frequency_hz = f[axis];
        a.mechanics.damping_ratio = z[axis];
        a.driver.filter_time_constant_s = lag_s[axis];
    }
    sim
}

#[test]
fn finds_the_default_stages_modes() {
    check("default", &SimConfig::default(), 3);
}

#[test]
fn finds_the_modes_of_stiff_and_soft_variants() {
    // The band's ends: a soft, very lightly damped flexure and a stiff, well damped one.
    check(
        "300/0.01 1200/0.1",
        &variant([300.0, 1200.0], [0.01, 0.1], [1.25e-3; AXES]),
        5,
    );
}

#[test]
fn finds_the_modes_with_other_driver_lags() {
    check(
        "450/0.02 lag 0.5 | 900/0.07 lag 2.5",
        &variant([450.0, 900.0], [0.02, 0.07], [0.5e-3, 2.5e-3]),
        7,
    );
}

/// A stage at 9 µm in `pi` on the default simulated stage, servo on.
fn ready(seed: u64) -> (Stage, SimPlant) {
    let mut plant = SimPlant::new(&SimConfig::default(), DT, seed);
    let mut stage = Stage::new(&StageConfig::default(), plant.facts(), seed);
    stage.apply(Command::Drive { duty: [0.5; AXES] }).unwrap();
    for _ in 0..10_000 {
        runner::step(&mut stage, &mut plant, DT);
    }
    stage.apply(Command::SetMode(Mode::Pi)).unwrap();
    stage.apply(Command::Servo(true)).unwrap();
    stage
        .apply(Command::Move {
            target_um: [Some(9.0); AXES],
        })
        .unwrap();
    for _ in 0..15_000 {
        runner::step(&mut stage, &mut plant, DT);
    }
    (stage, plant)
}

#[test]
fn identify_is_refused_while_another_activity_runs_and_refuses_others() {
    let (mut stage, mut plant) = ready(11);
    stage.apply(Command::Calibrate).unwrap();
    runner::step(&mut stage, &mut plant, DT);
    let e = stage
        .apply(Command::Identify { axes: [true; AXES] })
        .unwrap_err();
    assert!(matches!(e, CommandError::Busy(_)), "{e:?}");
    assert_eq!(stage.status().activity, ActivityKind::Calibrating);
    stage.apply(Command::Stop).unwrap();
    stage
        .apply(Command::Identify {
            axes: [false, true],
        })
        .unwrap();
    runner::step(&mut stage, &mut plant, DT);
    assert_eq!(stage.status().activity, ActivityKind::Identifying);
    for cmd in [
        Command::Move {
            target_um: [Some(5.0); AXES],
        },
        Command::Calibrate,
        Command::Identify { axes: [true; AXES] },
        Command::SetMode(Mode::PiLffc),
    ] {
        let e = stage.apply(cmd).unwrap_err();
        assert!(matches!(e, CommandError::Busy(_)), "{cmd:?}: {e:?}");
    }
    // Stop ends it within the tick and the stage holds the operating point.
    let held = stage.status().reference_um;
    assert!(held.iter().all(|r| (r - 9.0).abs() < 1e-6), "{held:?}");
    stage.apply(Command::Stop).unwrap();
    assert_eq!(stage.status().activity, ActivityKind::Idle);
    assert_eq!(stage.status().reference_um, held);
    // Nothing to identify, or too near the workspace's end, is refused.
    let e = stage
        .apply(Command::Identify {
            axes: [false; AXES],
        })
        .unwrap_err();
    assert!(matches!(e, CommandError::BadRequest(_)), "{e:?}");
    stage
        .apply(Command::Move {
            target_um: [Some(1.0), None],
        })
        .unwrap();
    for _ in 0..15_000 {
        runner::step(&mut stage, &mut plant, DT);
    }
    let e = stage
        .apply(Command::Identify {
            axes: [true, false],
        })
        .unwrap_err();
    assert!(matches!(e, CommandError::OutOfRange(_)), "{e:?}");
}

#[test]
fn an_encoder_fault_during_identify_stops_it_into_the_safe_state() {
    let (mut stage, mut plant) = ready(12);
    stage
        .apply(Command::Identify { axes: [true; AXES] })
        .unwrap();
    // Into the sweep (after the hold).
    for _ in 0..5_000 {
        let s = runner::step(&mut stage, &mut plant, DT);
        assert!(s.tick.sample.fault.is_none());
    }
    assert_eq!(stage.status().activity, ActivityKind::Identifying);
    // The encoder jumps by 50 µm in one tick: faster than it can count.
    let mut jumped = plant.read_positions().unwrap();
    jumped[0] += 50.0;
    let tick = stage.tick(Some(jumped), DT);
    assert_eq!(tick.sample.fault, Some(FaultKind::EncoderJump));
    let st = stage.status();
    assert_eq!(st.activity, ActivityKind::Idle);
    assert!(!st.servo);
    // The duty ramps from where it was to the plant's safe duty, and stays there.
    let safe = plant.facts().safe_duty;
    let mut reached = false;
    for _ in 0..20_000 {
        let s = runner::step(&mut stage, &mut plant, DT);
        assert!(s.tick.duty.iter().all(|d| (0.0..=1.0).contains(d)));
        if stage.at_safe_duty() {
            reached = true;
            break;
        }
    }
    assert!(reached, "never reached the safe duty {safe:?}");
    assert_eq!(stage.status().activity, ActivityKind::Idle);
}
