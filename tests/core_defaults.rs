//! The stage's default LFFC boundary pairs agree with what the `Calibrate` procedure measures
//! on the default simulated stage, and give the paper's duty at 10 µm (Fig. 5: 0.59).

use pas::core::runner;
use pas::core::stage::{Command, Stage, StageConfig, StageEvent};
use pas::plant::sim::{SimConfig, SimPlant};
use pas::plant::Plant;

const DT: f64 = 1e-4;
/// Agreement required between the defaults and a fresh measurement, duty.
const DUTY_TOL: f64 = 0.01;

#[test]
fn default_lffc_matches_calibration_on_the_default_simulator() {
    let cfg = StageConfig::default();
    let mut plant = SimPlant::new(&SimConfig::default(), DT, 11);
    let mut stage = Stage::new(&cfg, plant.facts(), 11);
    stage.apply(Command::Servo(true)).unwrap();
    stage.apply(Command::Calibrate).unwrap();
    let mut measured = None;
    // Bounded: the procedure takes ~4 s of simulated time.
    for _ in 0..100_000 {
        let step = runner::step(&mut stage, &mut plant, DT);
        assert!(!step.write_failed);
        let t = step.tick;
        match t.event {
            Some(StageEvent::CalibrationDone {
                lffc,
                applied,
                max_error_um,
            }) => {
                assert!(applied, "not applied: servo error {max_error_um:?} µm");
                measured = Some(lffc);
                break;
            }
            Some(StageEvent::Fault(f)) => panic!("fault during calibration: {f}"),
            _ => {}
        }
    }
    let measured = measured.expect("calibration finished");
    for (axis, (m, d)) in measured.iter().zip(cfg.lffc.iter()).enumerate() {
        println!("axis {axis}: measured {m:?}, default {d:?}");
        assert_eq!(m.b_min_um, d.b_min_um);
        assert_eq!(m.b_max_um, d.b_max_um);
        assert!(
            (m.dv_min - d.dv_min).abs() <= DUTY_TOL,
            "axis {axis} dv_min"
        );
        assert!(
            (m.dv_max - d.dv_max).abs() <= DUTY_TOL,
            "axis {axis} dv_max"
        );
        // The paper's Fig. 5: the LFFC gives 0.59 at 10 µm.
        assert!(
            (d.output(10.0) - 0.59).abs() <= 0.02,
            "axis {axis}: {}",
            d.output(10.0)
        );
    }
    assert_eq!(stage.status().lffc, measured);
}
