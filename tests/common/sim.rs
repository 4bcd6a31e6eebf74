//! The default simulated stage driven in simulated time, for the `core_*` tests: one tick
//! that panics on a fault, and a stage calibrated at the workspace's centre.

use pas::core::runner;
use pas::core::stage::{Command, Stage, StageConfig, StageEvent};
use pas::core::{Mode, AXES};
use pas::plant::sim::{SimConfig, SimPlant};
use pas::plant::Plant;

/// The loop period, s (10 kHz).
pub const DT: f64 = 1e-4;

/// One loop period: read, tick, write; panics on a failed write or a fault. The tick's event.
pub fn tick(stage: &mut Stage, plant: &mut SimPlant) -> Option<StageEvent> {
    let step = runner::step(stage, plant, DT);
    assert!(!step.write_failed);
    if let Some(StageEvent::Fault(f)) = step.tick.event {
        panic!("fault {f} at {:.4} s", plant.time_s());
    }
    step.tick.event
}

/// The default stage and plant seeded with `seed`, settled at duty 0.5 for 1 s, servo on,
/// calibrated (the LFFC applied), in `pi-lffc`.
pub fn calibrated(seed: u64) -> (Stage, SimPlant) {
    let mut plant = SimPlant::new(&SimConfig::default(), DT, seed);
    let mut stage = Stage::new(&StageConfig::default(), plant.facts(), seed);
    stage.apply(Command::Drive { duty: [0.5; AXES] }).unwrap();
    for _ in 0..10_000 {
        tick(&mut stage, &mut plant);
    }
    stage.apply(Command::SetMode(Mode::Pi)).unwrap();
    stage.apply(Command::Servo(true)).unwrap();
    stage.apply(Command::Calibrate).unwrap();
    let mut done = false;
    for _ in 0..400_000 {
        if let Some(StageEvent::CalibrationDone { applied, .. }) = tick(&mut stage, &mut plant) {
            assert!(applied);
            done = true;
            break;
        }
    }
    assert!(done, "calibration did not end");
    stage.apply(Command::SetMode(Mode::PiLffc)).unwrap();
    (stage, plant)
}
