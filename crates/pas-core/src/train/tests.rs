//! Unit tests of the trainer: configuration, pair shapes, the repetition schedule.

use super::*;
use crate::compensator::NnConfig;

#[test]
fn config_defaults_validate_and_serde_refuses_unknown_fields() {
    assert!(TrainConfig::default().validate().is_ok());
    assert!(TrainConfig::paper().validate().is_ok());
    let c: TrainConfig = serde_json::from_str(r#"{"settle_s": 0.1, "pairs": "uniform"}"#).unwrap();
    assert_eq!(c.settle_s, 0.1);
    assert_eq!(c.pairs, PairDistribution::Uniform);
    assert_eq!(c.repetitions, TrainConfig::default().repetitions);
    assert!(serde_json::from_str::<TrainConfig>(r#"{"settle": 5}"#).is_err());
    // The budget is the command's, not the configuration's.
    assert!(serde_json::from_str::<TrainConfig>(r#"{"budget_s": 5}"#).is_err());
    let with = |f: fn(&mut TrainConfig)| {
        let mut c = TrainConfig::default();
        f(&mut c);
        c.validate()
    };
    assert!(matches!(
        with(|c| c.step_ramp_s = f64::NAN),
        Err(TrainConfigError::Negative {
            field: "step_ramp_s",
            ..
        })
    ));
    assert_eq!(
        with(|c| c.settle_s = -1.0),
        Err(TrainConfigError::Negative {
            field: "settle_s",
            value: -1.0
        })
    );
    assert_eq!(
        with(|c| c.repetitions = 0),
        Err(TrainConfigError::NoRepetitions)
    );
    assert_eq!(
        with(|c| c.sse_window = 0),
        Err(TrainConfigError::EmptySseWindow)
    );
    assert_eq!(
        with(|c| c.set_size = MAX_SET_SIZE + 1),
        Err(TrainConfigError::SetSize(MAX_SET_SIZE + 1))
    );
    assert_eq!(
        with(|c| c.approach_tolerance_um = 0.0),
        Err(TrainConfigError::ZeroApproachTolerance)
    );
    assert_eq!(
        with(|c| c.settle_s = -1.0).unwrap_err().to_string(),
        "train.settle_s must be finite and >= 0, got -1"
    );
}

#[test]
fn pairs_stay_in_the_workspace_and_trajectory_pairs_have_the_right_shape() {
    let ws = Workspace::default();
    for pairs in [PairDistribution::Uniform, PairDistribution::Trajectory] {
        let cfg = TrainConfig {
            pairs,
            ..TrainConfig::default()
        };
        let mut t = Trainer::new(&cfg, &ws, [true, true], 1.0, 9);
        for _ in 0..1000 {
            let p = t.draw_pair();
            for a in 0..AXES {
                for v in [p.reference_um[a], p.turning_um[a], p.pre_um[a]] {
                    assert!(ws.contains(a, v), "{pairs:?}: {v}");
                }
                let (r, tv, pre) = (p.reference_um[a], p.turning_um[a], p.pre_um[a]);
                // The pre-approach point lies on the reference's side of TV, so TV is a
                // reversal of the motion.
                assert!((pre - tv) * (r - tv) >= 0.0, "{pairs:?}: {r} {tv} {pre}");
                if pairs == PairDistribution::Trajectory {
                    // ref lies between the two extremes.
                    assert!(r >= tv.min(pre) - 1e-9 && r <= tv.max(pre) + 1e-9);
                }
            }
        }
    }
}

/// Drives the trainer against an ideal plant (position = reference, one tick late) and
/// records the phase sequence of axis X.
#[test]
fn a_repetition_is_approach_then_step_and_budget_stops_it() {
    let ws = Workspace::default();
    let cfg = TrainConfig {
        plateau_stop: false,
        ..TrainConfig::default()
    };
    let mut comp = Compensator::new(&NnConfig::default(), 1);
    let mut t = Trainer::new(&cfg, &ws, [true, false], 3.0, 2);
    let mut pos = [5.0, 7.0];
    let mut phases = Vec::new();
    let mut done = None;
    let mut ticks = 0;
    while done.is_none() && ticks < 40_000 {
        let s = t.tick(pos, [0.5, 0.5], &mut comp, 1e-4);
        ticks += 1;
        if phases.last() != Some(&s.phase[0]) {
            phases.push(s.phase[0]);
        }
        assert_eq!(s.phase[1], TrainPhase::Approach);
        assert_eq!(s.reference_um[1], 7.0, "the untrained axis holds its start");
        let mut r = [0.0; AXES];
        for a in 0..AXES {
            r[a] = ws.normalize(a, s.reference_um[a]);
        }
        if s.phase[0] == TrainPhase::Step {
            comp.output(r, [0.5, 0.5]);
        }
        pos = s.reference_um;
        done = s.done;
    }
    assert_eq!(done, Some(TrainStopReason::Budget));
    assert!((t.elapsed_s() - 3.0).abs() < 1e-3);
    assert_eq!(phases[0], TrainPhase::Approach);
    assert!(phases.len() >= 4, "several repetitions: {phases:?}");
    assert!(phases.windows(2).all(|w| w[0] != w[1]));
    assert!(t.measurements() > 100);
    assert_eq!(t.approach_timeouts(), 0);
    // After the end: Approach (hold) with the same reason on every tick.
    let s = t.tick(pos, [0.5, 0.5], &mut comp, 1e-4);
    assert_eq!(s.done, Some(TrainStopReason::Budget));
    assert_eq!(s.phase, [TrainPhase::Approach; AXES]);
}

/// With `approach_ramp_s` the approaches' reference moves along a half-cosine (no tick moves
/// it more than the ramp's peak rate allows) and every approach still arrives at its target;
/// with 0 (the default, the paper's) it steps.
#[test]
fn approach_ramps_move_the_reference_smoothly_and_still_arrive() {
    let ws = Workspace::default();
    let dt = 1e-4;
    let span = ws.max_um[0] - ws.min_um[0];
    let mut largest = [0.0f64; 2];
    for (i, ramp_s) in [0.0, 0.05].into_iter().enumerate() {
        let cfg = TrainConfig {
            plateau_stop: false,
            approach_ramp_s: ramp_s,
            ..TrainConfig::default()
        };
        let mut comp = Compensator::new(&NnConfig::default(), 1);
        let mut t = Trainer::new(&cfg, &ws, [true, true], 5.0, 4);
        let mut pos = [5.0, 7.0];
        let mut last: Option<Axes<f64>> = None;
        for _ in 0..60_000 {
            let s = t.tick(pos, [0.5, 0.5], &mut comp, dt);
            if s.done.is_some() {
                break;
            }
            if let Some(l) = last {
                for a in 0..AXES {
                    if s.phase[a] == TrainPhase::Approach {
                        largest[i] = largest[i].max((s.reference_um[a] - l[a]).abs());
                    }
                }
            }
            last = Some(s.reference_um);
            pos = s.reference_um;
        }
        assert_eq!(
            t.approach_timeouts(),
            0,
            "ramp {ramp_s} s: every approach arrived"
        );
        assert!(t.measurements() > 100, "ramp {ramp_s} s");
    }
    // A half-cosine over T moves at most π/2 · Δ / T, Δ ≤ the span.
    let bound = core::f64::consts::FRAC_PI_2 * span * dt / 0.05;
    assert!(
        largest[1] <= bound + 1e-9,
        "ramped: {} µm per tick",
        largest[1]
    );
    assert!(largest[0] > 1.0, "stepped: {} µm per tick", largest[0]);
    assert!(TrainConfig {
        approach_ramp_s: -1.0,
        ..TrainConfig::default()
    }
    .validate()
    .is_err());
}
