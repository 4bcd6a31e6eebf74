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
//! The errors of every run are printed (`--nocapture`).

mod common;

use common::sim::{calibrated, tick, DT};
use pas::core::stage::{Command, CommandError, Stage, StageEvent, Trajectory};
use pas::core::{Mode, AXES};
use pas::plant::sim::SimPlant;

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
