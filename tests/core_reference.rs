//! Referencing recovers the true position on the simulated stage whose encoder starts at an
//! arbitrary offset, whatever happened before.
//!
//! - `referencing_recovers_the_true_zero_from_any_history` — 10 runs, each with its own
//!   random encoder offset (±500 µm, not a whole number of counts) and its own history
//!   (open-loop drives and relative moves of random sizes in both directions, in random
//!   modes). Before referencing, absolute moves, trajectories and training are refused and
//!   relative moves are accepted. After `Reference`: the shift is minus the offset within
//!   one count, and the stage's position (a 0.1 s mean, to see past the read noise) is the
//!   simulator's true position within one count — at the safe duty where the run ends, and
//!   after absolute moves to random targets. The worst figures are printed.
//! - `a_stop_during_referencing_leaves_the_axis_unreferenced` — stopped at the stop, the
//!   axis is still unreferenced and absolute moves are still refused.

use pas::core::rng::Rng;
use pas::core::runner;
use pas::core::stage::{Command, CommandError, Stage, StageConfig, StageEvent};
use pas::core::stage::{ReferenceConfig, Trajectory};
use pas::core::{Axes, Mode, AXES};
use pas::plant::sim::{SimConfig, SimPlant};
use pas::plant::Plant;

const DT: f64 = 1e-4;
/// One encoder count, µm.
const COUNT_UM: f64 = 0.061;

fn sim_with_offset(offset_um: Axes<f64>, seed: u64) -> SimPlant {
    let mut sim = SimConfig::default();
    sim.x.encoder.offset_um = offset_um[0];
    sim.y.encoder.offset_um = offset_um[1];
    SimPlant::new(&sim, DT, seed)
}

fn step(stage: &mut Stage, plant: &mut SimPlant) -> Option<StageEvent> {
    let s = runner::step(stage, plant, DT);
    assert!(!s.write_failed);
    if let Some(StageEvent::Fault(f)) = s.tick.event {
        panic!("fault {f}");
    }
    s.tick.event
}

fn run(stage: &mut Stage, plant: &mut SimPlant, seconds: f64) {
    for _ in 0..(seconds / DT).round() as usize {
        step(stage, plant);
    }
}

/// Mean of (stage position − true position) over 0.1 s, µm.
fn mean_error(stage: &mut Stage, plant: &mut SimPlant) -> Axes<f64> {
    let n = 1000;
    let mut sum = [0.0; AXES];
    for _ in 0..n {
        step(stage, plant);
        let (p, t) = (stage.status().position_um, plant.true_position_um());
        for a in 0..AXES {
            sum[a] += p[a] - t[a];
        }
    }
    sum.map(|s| s / n as f64)
}

fn is_not_referenced(e: CommandError) -> bool {
    matches!(e, CommandError::BadRequest(m) if m.contains("not referenced"))
}

#[test]
fn referencing_recovers_the_true_zero_from_any_history() {
    let mut worst_shift: f64 = 0.0;
    let mut worst_position: f64 = 0.0;
    for run_i in 0..10u64 {
        let mut rng = Rng::new(1000 + run_i);
        let offset = [rng.uniform_in(-500.0, 500.0), rng.uniform_in(-500.0, 500.0)];
        let mut plant = sim_with_offset(offset, run_i);
        assert_eq!(plant.needs_reference(), [true, true]);
        let mut stage = Stage::new(&StageConfig::default(), plant.facts(), run_i);
        stage.require_reference(plant.needs_reference());
        assert_eq!(stage.status().referenced, [false, false]);
        stage.apply(Command::Drive { duty: [0.5; AXES] }).unwrap();
        run(&mut stage, &mut plant, 1.0);
        stage.apply(Command::Servo(true)).unwrap();
        run(&mut stage, &mut plant, 0.1);

        // Unreferenced: nothing that needs absolute positions.
        let refused = [
            Command::Move {
                target_um: [Some(5.0), None],
            },
            Command::Track(Trajectory::Circle {
                radius_um: 2.0,
                freq_hz: 1.0,
                center_um: [9.0; AXES],
                cycles: 1.0,
            }),
            Command::StartTraining {
                axes: [true, false],
                budget_s: 1.0,
            },
            Command::Calibrate,
            Command::Identify {
                axes: [true, false],
            },
        ];
        for cmd in refused {
            let e = stage.apply(cmd).unwrap_err();
            assert!(is_not_referenced(e), "{cmd:?}: {e:?}");
            // The refusal names the axis to reference (x here: every command names it).
            assert!(
                format!("{e}").starts_with("x is not referenced"),
                "{cmd:?}: {e}"
            );
        }

        // A history of its own: drives and relative moves, in random modes.
        for _ in 0..(2 + rng.below(4)) {
            if rng.uniform() < 0.4 {
                let duty = [rng.uniform_in(0.2, 0.95), rng.uniform_in(0.2, 0.95)];
                stage.apply(Command::Drive { duty }).unwrap();
                run(&mut stage, &mut plant, 1.0);
                stage.apply(Command::Servo(true)).unwrap();
            } else {
                let mode = [Mode::Pi, Mode::PiLffc][rng.below(2) as usize];
                stage.apply(Command::SetMode(mode)).unwrap();
                let delta = [rng.uniform_in(-6.0, 6.0), rng.uniform_in(-6.0, 6.0)];
                stage
                    .apply(Command::MoveBy {
                        delta_um: delta.map(Some),
                    })
                    .unwrap();
                run(&mut stage, &mut plant, 0.5 + rng.uniform());
            }
        }

        stage
            .apply(Command::Reference { axes: [true; AXES] })
            .unwrap();
        let mut done = None;
        for _ in 0..(60.0 / DT) as usize {
            if let Some(StageEvent::ReferenceDone { axes, shift_um }) = step(&mut stage, &mut plant)
            {
                assert_eq!(axes, [true; AXES]);
                done = Some(shift_um);
                break;
            }
        }
        let shift = done.expect("the reference run ended within 60 s");
        assert_eq!(stage.status().referenced, [true; AXES]);
        for a in 0..AXES {
            let e = shift[a] + offset[a];
            worst_shift = worst_shift.max(e.abs());
            assert!(
                e.abs() <= COUNT_UM,
                "run {run_i} axis {a}: shift {} vs offset {}",
                shift[a],
                offset[a]
            );
        }
        let mut check = |stage: &mut Stage, plant: &mut SimPlant, at: &str| {
            let e = mean_error(stage, plant);
            for (a, e) in e.iter().enumerate() {
                worst_position = worst_position.max(e.abs());
                assert!(e.abs() <= COUNT_UM, "run {run_i} axis {a} {at}: {e} µm");
            }
        };
        check(&mut stage, &mut plant, "after the run");
        for _ in 0..2 {
            let target = [rng.uniform_in(2.0, 16.0), rng.uniform_in(2.0, 16.0)];
            stage
                .apply(Command::Move {
                    target_um: target.map(Some),
                })
                .unwrap();
            run(&mut stage, &mut plant, 1.5);
            check(&mut stage, &mut plant, "after a move");
            let p = stage.status().position_um;
            assert!(
                (p[0] - target[0]).abs() < 3.0 * COUNT_UM,
                "{p:?} vs {target:?}"
            );
        }
    }
    eprintln!(
        "10 runs: worst |shift + offset| {worst_shift:.4} µm, worst |position − true| \
         {worst_position:.4} µm (one count {COUNT_UM} µm)"
    );
}

#[test]
fn a_stop_during_referencing_leaves_the_axis_unreferenced() {
    let mut plant = sim_with_offset([123.4, 0.0], 3);
    assert_eq!(plant.needs_reference(), [true, false]);
    let cfg = StageConfig {
        reference: ReferenceConfig {
            creep_wait_s: 1.0,
            ..ReferenceConfig::default()
        },
        ..StageConfig::default()
    };
    let mut stage = Stage::new(&cfg, plant.facts(), 3);
    stage.require_reference(plant.needs_reference());
    assert_eq!(stage.status().referenced, [false, true]);
    stage.apply(Command::Drive { duty: [0.5; AXES] }).unwrap();
    run(&mut stage, &mut plant, 1.0);
    stage.apply(Command::Servo(true)).unwrap();
    // Y reads absolute positions: its absolute moves are accepted.
    stage
        .apply(Command::Move {
            target_um: [None, Some(6.0)],
        })
        .unwrap();
    stage
        .apply(Command::Reference {
            axes: [true, false],
        })
        .unwrap();
    // The ramp down takes about a second; stop while waiting at the stop.
    run(&mut stage, &mut plant, 1.5);
    assert_eq!(stage.status().duty[0], 0.0, "at the stop");
    stage.apply(Command::Stop).unwrap();
    run(&mut stage, &mut plant, 0.1);
    assert_eq!(stage.status().referenced, [false, true]);
    let e = stage
        .apply(Command::Move {
            target_um: [Some(5.0), None],
        })
        .unwrap_err();
    assert!(is_not_referenced(e), "{e:?}");
}
