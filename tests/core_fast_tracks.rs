//! Faster trajectories in every mode that follows a reference (`pi`, `pi-lffc`, `pi-nn`,
//! `lffc`, `lffc-nn`; `open` has no reference) on the default simulated stage, calibrated and
//! trained for 30 s, in simulated time:
//! - circle and sine of 5 µm around the centre at 2, 10 and 20 Hz, four periods each, run to
//!   `track_done` with no fault (an encoder jump, a non-finite duty) and finite errors;
//! - at 10 and 20 Hz no mode's RMS error is more than three times its own at 2 Hz (the loop
//!   neither rings up nor falls apart at speed; measured at 20 Hz: `pi` 2.0×, `pi-lffc` 1.7×,
//!   `pi-nn` 2.9×, the open-loop modes 1.0×), and in the modes with the
//!   PI it stays below the amplitude;
//! - a circle whose peak speed passes half the encoder's maximum (5 µm at 100 Hz: 3142 µm/s
//!   against 3050 µm/s) is refused `out_of_range` and changes nothing.
//!
//! - on a lightly damped stage (both axes' flexure at 400 Hz, ζ 0.02, the stage's modes set
//!   to match: the comparison's "other resonance") the model-based feedforwards track a 20 Hz
//!   sine without ringing the mode: `pi-pim` within 1.5 µm, the state NN just fitted to the
//!   model to the end without a fault (the notch a mode damped below 0.03 gets,
//!   `NotchConfig::below_damping`).
//!
//! The errors of every run are printed (`--nocapture`).

mod common;

use common::sim::{calibrated, tick, DT};
use pas::core::compensator::NnVariant;
use pas::core::runner::ClosedLoop;
use pas::core::shaper::ModeParams;
use pas::core::stage::{Command, CommandError, Stage, StageConfig, StageEvent, Trajectory};
use pas::core::{Mode, AXES};
use pas::plant::sim::{SimConfig, SimPlant};
use pas::plant::Plant;

const AMPLITUDE_UM: f64 = 5.0;
const CENTRE_UM: [f64; AXES] = [9.25; AXES];

/// Ticks until `done` says an event ended it, at most `max_ticks`.
fn until(
    stage: &mut Stage,
    plant: &mut SimPlant,
    max_ticks: usize,
    what: &str,
    mut done: impl FnMut(&StageEvent) -> bool,
) -> StageEvent {
    for _ in 0..max_ticks {
        if let Some(e) = tick(stage, plant) {
            if done(&e) {
                return e;
            }
        }
    }
    panic!("{what} did not end in {max_ticks} ticks");
}

/// The default stage, calibrated, its NN trained for 30 s on the paper's circle.
fn prepared() -> (Stage, SimPlant) {
    let (mut stage, mut plant) = calibrated(5);
    stage
        .apply(Command::StartTraining {
            axes: [true; AXES],
            budget_s: 30.0,
        })
        .unwrap();
    until(&mut stage, &mut plant, 400_000, "training", |e| {
        matches!(e, StageEvent::TrainDone { .. })
    });
    (stage, plant)
}

fn trajectory(circle: bool, freq_hz: f64) -> Trajectory {
    if circle {
        Trajectory::Circle {
            radius_um: AMPLITUDE_UM,
            freq_hz,
            center_um: CENTRE_UM,
            cycles: 4.0,
        }
    } else {
        Trajectory::Sine {
            amplitude_um: [AMPLITUDE_UM; AXES],
            freq_hz,
            center_um: CENTRE_UM,
            phase_rad: [0.0; AXES],
            cycles: 4.0,
        }
    }
}

/// Runs `traj` to its end; its (max, RMS) error per axis.
fn track(stage: &mut Stage, plant: &mut SimPlant, traj: Trajectory) -> ([f64; 2], [f64; 2]) {
    stage.apply(Command::Track(traj)).unwrap();
    let max_ticks = ((traj.cycles() + 8.0) / traj.freq_hz() / DT) as usize + 100_000;
    match until(stage, plant, max_ticks, "the trajectory", |e| {
        matches!(e, StageEvent::TrackDone { .. })
    }) {
        StageEvent::TrackDone {
            max_error_um,
            rms_error_um,
        } => (max_error_um, rms_error_um),
        _ => unreachable!(),
    }
}

#[test]
fn circles_and_sines_at_10_and_20_hz_track_in_every_mode() {
    let (mut stage, mut plant) = prepared();
    let modes = [Mode::Pi, Mode::PiLffc, Mode::PiNn, Mode::Lffc, Mode::LffcNn];
    for mode in modes {
        stage.apply(Command::SetMode(mode)).unwrap();
        for circle in [true, false] {
            let shape = if circle { "circle" } else { "sine" };
            let mut rms_2hz = 0.0;
            for freq_hz in [2.0, 10.0, 20.0] {
                let (max, rms) = track(&mut stage, &mut plant, trajectory(circle, freq_hz));
                let worst_rms = rms[0].max(rms[1]);
                println!(
                    "{mode:>8} {shape:>6} {freq_hz:>4} Hz: max [{:.3}, {:.3}] µm, rms [{:.3}, \
                     {:.3}] µm",
                    max[0], max[1], rms[0], rms[1]
                );
                assert!(max.iter().chain(&rms).all(|v| v.is_finite()));
                if freq_hz == 2.0 {
                    rms_2hz = worst_rms;
                    continue;
                }
                assert!(
                    worst_rms <= 3.0 * rms_2hz,
                    "{mode} {shape} at {freq_hz} Hz: rms {worst_rms:.3} µm against {rms_2hz:.3} \
                     µm at 2 Hz"
                );
                if mode.uses_pi() {
                    assert!(
                        worst_rms < AMPLITUDE_UM,
                        "{mode} {shape} at {freq_hz} Hz: rms {worst_rms:.3} µm"
                    );
                }
            }
        }
    }
}

#[test]
fn a_circle_faster_than_the_encoder_allows_is_refused() {
    let (mut stage, mut plant) = prepared();
    let before = stage.status();
    let e = stage
        .apply(Command::Track(trajectory(true, 100.0)))
        .unwrap_err();
    assert!(matches!(e, CommandError::OutOfRange(_)), "{e:?}");
    tick(&mut stage, &mut plant);
    let after = stage.status();
    assert_eq!(after.reference_um, before.reference_um);
    assert_eq!(after.activity, before.activity);
    // Just below the limit (5 µm at 97 Hz peaks at 3047 µm/s) it is accepted.
    stage
        .apply(Command::Track(trajectory(true, 97.0)))
        .expect("a circle within the speed limit");
}

/// The comparison's "other resonance": both axes' flexure at 400 Hz, ζ 0.02, the stage's
/// modes set to match (what `identify --apply` finds), calibrated, swept and fitted (the
/// hysteresis model loaded), with the NN layout `variant`.
fn lightly_damped(variant: NnVariant, seed: u64) -> ClosedLoop<SimPlant> {
    let mode = ModeParams {
        frequency_hz: 400.0,
        damping_ratio: 0.02,
    };
    let mut sim = SimConfig::default();
    for axis in [&mut sim.x, &mut sim.y] {
        axis.mechanics.natural_frequency_hz = mode.frequency_hz;
        axis.mechanics.damping_ratio = mode.damping_ratio;
    }
    let mut cfg = StageConfig::default();
    cfg.shaping.mode = [mode; AXES];
    cfg.nn.variant = variant;
    let plant = SimPlant::new(&sim, DT, seed);
    let mut lp = ClosedLoop::new(Stage::new(&cfg, plant.facts(), seed), plant, DT);
    lp.stage_mut().apply(Command::Servo(true)).unwrap();
    lp.stage_mut().apply(Command::Calibrate).unwrap();
    let calibrated = lp.run_until(120.0, |t| match t.event {
        Some(StageEvent::CalibrationDone { applied, .. }) => Some(applied),
        Some(StageEvent::Fault(f)) => panic!("fault {f} while calibrating"),
        _ => None,
    });
    assert_eq!(calibrated, Some(true), "calibration");
    lp.sweep_and_fit(60.0, &pas::core::hysteresis::FitConfig::default())
        .expect("the hysteresis sweep and fit");
    lp
}

/// A 5 µm sine at `freq_hz` in `mode`: its (max, RMS) error per axis, or the fault that
/// ended it.
fn sine_on(
    lp: &mut ClosedLoop<SimPlant>,
    mode: Mode,
    freq_hz: f64,
) -> Result<([f64; 2], [f64; 2]), String> {
    let traj = Trajectory::Sine {
        amplitude_um: [AMPLITUDE_UM; AXES],
        freq_hz,
        center_um: CENTRE_UM,
        phase_rad: [0.0; AXES],
        cycles: 30.0,
    };
    lp.stage_mut().apply(Command::SetMode(mode)).unwrap();
    lp.stage_mut().apply(Command::Track(traj)).unwrap();
    let max_s = (traj.cycles() + 8.0) / freq_hz + 10.0;
    lp.run_until(max_s, |t| match t.event {
        Some(StageEvent::TrackDone {
            max_error_um,
            rms_error_um,
        }) => Some(Ok((max_error_um, rms_error_um))),
        Some(StageEvent::Fault(f)) => Some(Err(format!("fault {f}"))),
        _ => None,
    })
    .unwrap_or_else(|| Err(format!("no track_done within {max_s} s")))
}

/// Regression: on this stage the duty PI rang the 400 Hz, ζ 0.02 mode on the steep ridge of
/// the hysteresis at 20 Hz: without the notch `pi-pim`'s sine here ended in an encoder jump
/// (2.710 / 2.342 µm max error in `pas-cli experiment`'s comparison, docs/results.md, where
/// other tracks ran before it; 0.893 / 0.875 there with the notch) and the state NN's, just fitted to the model, in an encoder overspeed
/// (`encoder_read`). With the notch the lightly damped mode gets, both end.
#[test]
fn on_a_lightly_damped_stage_the_model_feedforwards_track_20_hz_without_ringing() {
    let mut lp = lightly_damped(NnVariant::Two, 1);
    assert!(
        (0..AXES).all(|a| lp.stage().config().shaping.notch_on(a)),
        "a mode damped 0.02 gets the notch"
    );
    let (max, rms) = sine_on(&mut lp, Mode::PiPim, 20.0).expect("pi-pim's 20 Hz sine");
    println!("pi-pim sine 20 Hz: max {max:.3?} µm, rms {rms:.3?} µm");
    assert!(
        max.iter().all(|&m| m < 1.5),
        "pi-pim at 20 Hz: max {max:.3?} µm"
    );

    let mut lp = lightly_damped(NnVariant::State, 3);
    let mut comp = lp.stage().compensator().clone();
    let model = *lp.stage().hysteresis().expect("the fitted model");
    let lffc = lp.stage().status().lffc;
    let ws = lp.stage().config().workspace;
    pas::core::state_nn::prefit(&mut comp, &model, &lffc, &ws, &Default::default(), 3)
        .expect("the state NN's first fit");
    lp.stage_mut().load_weights(comp).unwrap();
    let (max, rms) = sine_on(&mut lp, Mode::PiNn, 20.0).expect("the state NN's 20 Hz sine");
    println!("state NN sine 20 Hz: max {max:.3?} µm, rms {rms:.3?} µm");
    assert!(
        max.iter().all(|&m| m < AMPLITUDE_UM),
        "state NN at 20 Hz: max {max:.3?} µm"
    );
}
