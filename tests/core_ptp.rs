//! Point-to-point moves through the stage on the simulated plant settle without overshoot
//! beyond one encoder count (0.061 µm): the default move profile (jerk-limited, ending in a
//! critically damped approach) does not ring the flexure's lightly damped mode and lets the
//! PI remove the lead the LFFC builds on the steep part of the hysteresis. Checked on the
//! simulator's true (noise-free) position, both axes, in `pi-lffc` (PI + feedforward, the
//! hard case) and `pi` with the same default gains.

use pas::core::runner;
use pas::core::stage::{Command, Stage, StageConfig, StageEvent};
use pas::core::{Mode, AXES};
use pas::plant::sim::{SimConfig, SimPlant};
use pas::plant::Plant;

const DT: f64 = 1e-4;
/// One encoder count, µm.
const COUNT_UM: f64 = 0.061;
/// Targets across the workspace: long and short moves, up and down, across the steep part.
const TARGETS_UM: [f64; 10] = [2.0, 16.0, 5.0, 10.0, 17.5, 1.0, 9.0, 12.0, 3.0, 15.0];
/// Ticks per move (1.5 s; a move settles in about 1.2 s).
const TICKS_PER_MOVE: usize = 15_000;

/// Runs the moves in `mode`; returns (worst overshoot µm, number of moves that settled).
fn moves(mode: Mode) -> (f64, usize) {
    let mut plant = SimPlant::new(&SimConfig::default(), DT, 21);
    let mut stage = Stage::new(&StageConfig::default(), plant.facts(), 21);
    let step = |stage: &mut Stage, plant: &mut SimPlant| {
        let step = runner::step(stage, plant, DT);
        assert!(!step.write_failed);
        let t = step.tick;
        if let Some(StageEvent::Fault(f)) = t.event {
            panic!("{mode}: fault {f}");
        }
        t.event
    };
    // The simulator starts in negative saturation (duty 0, 0 µm): first go to the safe duty
    // open loop, as a start-up would.
    stage.apply(Command::Drive { duty: [0.5; AXES] }).unwrap();
    for _ in 0..10_000 {
        step(&mut stage, &mut plant);
    }
    stage.apply(Command::SetMode(mode)).unwrap();
    stage.apply(Command::Servo(true)).unwrap();
    let mut worst: f64 = 0.0;
    let mut settled = 0;
    let mut here = plant.true_position_um();
    for target in TARGETS_UM {
        stage
            .apply(Command::Move {
                target_um: [Some(target); AXES],
            })
            .unwrap();
        let mut over = [0.0f64; AXES];
        let mut done = false;
        for _ in 0..TICKS_PER_MOVE {
            done |= matches!(
                step(&mut stage, &mut plant),
                Some(StageEvent::MoveSettled { .. })
            );
            let p = plant.true_position_um();
            for a in 0..AXES {
                let beyond = if target > here[a] {
                    p[a] - target
                } else {
                    target - p[a]
                };
                over[a] = over[a].max(beyond);
            }
        }
        println!(
            "{mode}: {:.2} -> {target}: overshoot x {:.4} y {:.4} µm, settled {done}",
            here[0], over[0], over[1]
        );
        worst = worst.max(over[0]).max(over[1]);
        settled += usize::from(done);
        here = [target; AXES];
    }
    (worst, settled)
}

#[test]
fn pi_lffc_moves_do_not_overshoot() {
    let (worst, settled) = moves(Mode::PiLffc);
    assert_eq!(settled, TARGETS_UM.len(), "every move settles");
    assert!(worst <= COUNT_UM, "worst overshoot {worst:.4} µm");
}

#[test]
fn pi_moves_do_not_overshoot() {
    let (worst, settled) = moves(Mode::Pi);
    assert_eq!(settled, TARGETS_UM.len(), "every move settles");
    assert!(worst <= COUNT_UM, "worst overshoot {worst:.4} µm");
}
