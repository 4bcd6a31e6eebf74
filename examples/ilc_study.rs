//! Iterative learning on a repeated trajectory on the simulated stage, in simulated time:
//! the max and RMS error of every measured period (from the encoder, as `TrackDone` reports
//! them) while the correction is learned.
//!
//! Run: `cargo run --release --example ilc_study -- [circle|sine] [freq_hz] [periods] [mode]`
//! (defaults: circle, 2 Hz, 20 periods, pi-lffc; the circle is r = 7.5 µm, the sine 5 µm on
//! both axes, both centred in the workspace; `pi-pim` runs the stage's hysteresis sweep and
//! the fit first, as `calibrate --hysteresis` does). Settings by environment: `ILC_GAIN`,
//! `ILC_LEAD_S`, `ILC_FILTER_S`, `ILC_TRAIN_S` (training time for pi-nn, default 60),
//! `ILC_SEED`, `ILC_QUIET=1` (no line per period), `ILC_RAMP_CYCLES` (the trajectory's
//! rate ramps, periods). The learning's last line is a summary: the first
//! period whose max error (worst axis) is within `ILC_GOAL_UM` (default 0.25 µm on the
//! circle, 0.5 µm on the sine), the first period from which every later one is within it,
//! the first, best and last period's max (and RMS), worst axis.
//!
//! `ILC_APPLY=N` then runs the trajectory again for N periods with the learned correction
//! applied unchanged (`track --learned`), a line per period and an "applied summary"
//! (`ILC_APPLY_DUMP=1`: every 10th tick of its ramp-in and first periods: y's reference,
//! the error, the PI's output and the duty per axis). With it (seed 1, `pi-pim`, sine
//! 20 Hz, 50 periods learned, last learned periods 0.43–0.49 µm max), the first applied
//! period had 0.63 / 0.75 µm max (x / y), the rest ≤ 0.49: the PI's integral started at its
//! rest value (−0.016 / −0.018 duty) and the motion needs +0.002, which the PI does not
//! reach within the one-period (50 ms) ramp-in (with `ILC_RAMP_CYCLES=4` the first period
//! was 0.43 / 0.50 µm). The correction now keeps the integral of its last learned period
//! and the ramp-in carries the integral there ([`pas::core::stage::LearnedCorrection`]):
//! the first applied period 0.49 / 0.44 µm, all 30 within 0.49 / 0.50 µm.
//! `ILC_TABLE=1` prints the learned table (every 50th of its bins, its peak and its largest
//! step between neighbouring bins).
//! `ILC_FRESH=1` applies it on another stage instead, started as the daemon starts (servo on
//! where the plant rests, no calibration: compare modes without one), the correction loaded
//! with its integral (`ILC_NO_HOLD=1`: without, as a weights file loads it);
//! `ILC_AMPLITUDE_UM` sets the sine's amplitude; `ILC_MODE_HZ` and `ILC_ZETA` the flexure's
//! mode on both axes (the stage's shaping modes follow, as `experiment`'s comparison sets
//! them).

use pas::core::hysteresis::{sweep_and_fit, FitConfig};
use pas::core::runner;
use pas::core::stage::{Command, Stage, StageConfig, StageEvent, Trajectory};
use pas::core::{Mode, AXES};
use pas::plant::sim::{SimConfig, SimPlant};
use pas::plant::Plant;

const DT: f64 = 1e-4;

fn env<T: std::str::FromStr>(name: &str) -> Option<T> {
    std::env::var(name).ok().and_then(|v| v.parse().ok())
}

fn tick(stage: &mut Stage, plant: &mut SimPlant) -> Option<StageEvent> {
    let step = runner::step(stage, plant, DT);
    if let Some(StageEvent::Fault(f)) = step.tick.event {
        panic!("fault {f} at {:.4} s", plant.time_s());
    }
    step.tick.event
}

fn wait_for(stage: &mut Stage, plant: &mut SimPlant, max_s: f64, done: fn(&StageEvent) -> bool) {
    for _ in 0..(max_s / DT) as usize {
        if tick(stage, plant).is_some_and(|e| done(&e)) {
            return;
        }
    }
    panic!("not done in {max_s} s");
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let shape = args.first().map_or("circle", |s| s.as_str());
    let freq_hz: f64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(2.0);
    let periods: f64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(20.0);
    let mode: Mode = args
        .get(3)
        .map(|s| s.parse().expect("a mode"))
        .unwrap_or(Mode::PiLffc);
    let mut cfg = StageConfig::default();
    if let Some(g) = env("ILC_GAIN") {
        cfg.learn.track_gain = g;
    }
    if let Some(z) = env::<u8>("ILC_ZERO_MEAN") {
        cfg.learn.zero_mean = z == 1;
    }
    if let Some(n) = env::<u8>("ILC_LEARN_NOTCH") {
        cfg.learn.notch = n == 1;
    }
    if let Some(s) = env("ILC_MAX_STEP") {
        cfg.learn.max_step_duty = s;
    }
    if let Some(g) = env::<u8>("ILC_GUARD") {
        cfg.learn.guard = g == 1;
    }
    if let Some(l) = env("ILC_LEAD_S") {
        cfg.learn.track_lead_s = Some(l);
    }
    if let Some(f) = env("ILC_FILTER_S") {
        cfg.learn.filter_s = Some(f);
    }
    if env::<u8>("ILC_NOTCH") == Some(1) {
        for n in cfg.shaping.notch.iter_mut() {
            n.enabled = true;
        }
    }
    if let Some(k) = env::<f64>("ILC_KP_SCALE") {
        for p in cfg.pi.iter_mut() {
            p.kp_duty_per_um *= k;
        }
    }
    if let Some(r) = env("ILC_RAMP_CYCLES") {
        cfg.profile.track_ramp_cycles = r;
    }
    // Another flexure (as the comparison's "other resonance" plant), the stage's shaping
    // modes set to match.
    let mut sim = SimConfig::default();
    for (axis, m) in [&mut sim.x, &mut sim.y].into_iter().enumerate() {
        if let Some(f) = env("ILC_MODE_HZ") {
            m.mechanics.natural_frequency_hz = f;
        }
        if let Some(z) = env("ILC_ZETA") {
            m.mechanics.damping_ratio = z;
        }
        if env::<f64>("ILC_MODE_HZ").is_some() || env::<f64>("ILC_ZETA").is_some() {
            cfg.shaping.mode[axis].frequency_hz = m.mechanics.natural_frequency_hz;
            cfg.shaping.mode[axis].damping_ratio = m.mechanics.damping_ratio;
        }
    }
    let seed = env("ILC_SEED").unwrap_or(1);
    let mut plant = SimPlant::new(&sim, DT, seed);
    let mut stage = Stage::new(&cfg, plant.facts(), seed);
    stage.apply(Command::Drive { duty: [0.5; AXES] }).unwrap();
    for _ in 0..10_000 {
        tick(&mut stage, &mut plant);
    }
    stage.apply(Command::SetMode(Mode::Pi)).unwrap();
    stage.apply(Command::Servo(true)).unwrap();
    if mode.uses_lffc() {
        stage.apply(Command::Calibrate).unwrap();
        wait_for(&mut stage, &mut plant, 40.0, |e| {
            matches!(e, StageEvent::CalibrationDone { applied: true, .. })
        });
    }
    if mode.uses_nn() {
        let budget_s = env("ILC_TRAIN_S").unwrap_or(60.0);
        stage
            .apply(Command::StartTraining {
                axes: [true; AXES],
                budget_s,
            })
            .unwrap();
        wait_for(&mut stage, &mut plant, budget_s + 10.0, |e| {
            matches!(e, StageEvent::TrainDone { .. })
        });
    }
    if mode.uses_pim() {
        let max_ticks = (60.0 / DT) as u64;
        sweep_and_fit(&mut stage, max_ticks, &FitConfig::default(), |s| {
            tick(s, &mut plant)
        })
        .expect("the sweep ends in 60 s and fits");
    }
    stage.apply(Command::SetMode(mode)).unwrap();
    let ws = cfg.workspace;
    let c = [0, 1].map(|a| 0.5 * (ws.min_um[a] + ws.max_um[a]));
    let traj = match shape {
        "circle" => Trajectory::Circle {
            radius_um: 7.5,
            freq_hz,
            center_um: c,
            cycles: periods,
        },
        _ => Trajectory::Sine {
            amplitude_um: [env("ILC_AMPLITUDE_UM").unwrap_or(5.0); AXES],
            freq_hz,
            center_um: c,
            phase_rad: [0.0; AXES],
            cycles: periods,
        },
    };
    let t0 = plant.time_s();
    stage
        .apply(Command::LearnTrack { traj, learn: true })
        .unwrap();
    let max_s = 60.0 + (periods + 4.0) / freq_hz;
    let dump = env::<u64>("ILC_DUMP");
    let dump_axis = env::<usize>("ILC_DUMP_AXIS").unwrap_or(0).min(AXES - 1);
    let quiet = env::<u8>("ILC_QUIET") == Some(1);
    let goal_um = env("ILC_GOAL_UM").unwrap_or(if shape == "circle" { 0.25 } else { 0.5 });
    let mut reached: Option<u64> = None;
    // The first period from which every later one is within the goal.
    let mut held: Option<u64> = None;
    let mut last = (0.0f64, 0.0f64);
    let mut first: Option<(f64, f64)> = None;
    let mut best = f64::INFINITY;
    let mut seen = 0u64;
    let mut rows: Vec<(f64, f64, f64, f64, f64)> = Vec::new();
    for _ in 0..(max_s / DT) as usize {
        let step = runner::step(&mut stage, &mut plant, DT);
        if let Some(StageEvent::Fault(f)) = step.tick.event {
            let n = rows.len();
            for (k, r) in rows.iter().enumerate().skip(n.saturating_sub(300)) {
                println!(
                    "fault dump {k}/{n}: t {:.4} e {:.3} e_true {:.3} fb {:.4} duty {:.4}",
                    r.0, r.1, r.2, r.3, r.4
                );
            }
            println!("summary {shape} {freq_hz} Hz {mode}: fault {f} after period {seen}");
            return;
        }
        let s = step.tick.sample;
        if dump == Some(seen + 1) {
            let a = dump_axis;
            let tp = plant.true_position_um()[a];
            rows.push((
                s.t_s,
                s.reference_um[a] - s.position_um[a],
                s.reference_um[a] - tp,
                s.p[a] + s.i[a],
                s.duty[a],
            ));
        }
        if let Some(StageEvent::LearnCycle { cycle, .. }) = step.tick.event {
            seen = cycle;
            if dump == Some(cycle) {
                let n = rows.len();
                for (k, r) in rows.iter().enumerate() {
                    if k % 50 == 0 || r.1.abs() > 0.2 {
                        println!(
                            "dump {k}/{n}: t {:.4} e {:.3} e_true {:.3} fb {:.4} duty {:.4}",
                            r.0, r.1, r.2, r.3, r.4
                        );
                    }
                }
            }
        }
        match step.tick.event {
            Some(StageEvent::LearnCycle {
                cycle,
                max_error_um: m,
                rms_error_um: r,
                peak_correction_duty: p,
            }) => {
                last = (m[0].max(m[1]), r[0].max(r[1]));
                first.get_or_insert(last);
                best = best.min(last.0);
                if reached.is_none() && last.0 <= goal_um {
                    reached = Some(cycle);
                }
                if last.0 > goal_um {
                    held = None;
                } else if held.is_none() {
                    held = Some(cycle);
                }
                if !quiet {
                    println!(
                        "{shape} {freq_hz} Hz {mode} period {cycle:3}: max {:.3} / {:.3} µm, rms {:.3} / {:.3} µm, peak correction {:.3} / {:.3} duty",
                        m[0], m[1], r[0], r[1], p[0], p[1]
                    );
                }
            }
            Some(StageEvent::TrackDone {
                max_error_um: m,
                rms_error_um: r,
            }) => {
                println!(
                    "done after {:.1} s of simulated time: all periods max {:.3} / {:.3} µm, rms {:.3} / {:.3} µm",
                    plant.time_s() - t0,
                    m[0], m[1], r[0], r[1]
                );
                println!(
                    "summary {shape} {freq_hz} Hz {mode}: goal {goal_um} µm reached at period {}, held from {}, first max {:.3} µm rms {:.3} µm, best max {best:.3} µm, last max {:.3} µm rms {:.3} µm",
                    reached.map_or("-".to_string(), |k| k.to_string()),
                    held.map_or("-".to_string(), |k| k.to_string()),
                    first.map_or(f64::NAN, |f| f.0),
                    first.map_or(f64::NAN, |f| f.1),
                    last.0,
                    last.1
                );
                if env::<u8>("ILC_TABLE") == Some(1) {
                    let c = stage.learned().expect("a correction").correction;
                    for a in 0..AXES {
                        let v = c.values(a);
                        let n = v.len();
                        let (k, jump) =
                            (0..n)
                                .map(|i| (i, v[(i + 1) % n] - v[i]))
                                .fold(
                                    (0, 0.0f64),
                                    |b, x| if x.1.abs() > b.1.abs() { x } else { b },
                                );
                        println!("table axis {a}: {n} bins, peak {:.4}, largest step between bins {jump:+.5} at bin {k}", c.peak(a));
                        for i in (0..n).step_by(n / 50) {
                            println!("table axis {a} bin {i:4}: {:+.5}", v[i]);
                        }
                    }
                }
                if let Some(n) = env::<f64>("ILC_APPLY") {
                    if env::<u8>("ILC_FRESH") == Some(1) {
                        // Another stage, started as the daemon starts (servo on where it
                        // is), with the correction loaded.
                        let mut learned = *stage.learned().expect("a correction");
                        if env::<u8>("ILC_NO_HOLD") == Some(1) {
                            learned.integral_duty = None;
                        }
                        let mut plant = SimPlant::new(&sim, DT, seed);
                        let mut stage = Stage::new(&cfg, plant.facts(), seed);
                        stage.apply(Command::Servo(true)).unwrap();
                        for _ in 0..10_000 {
                            tick(&mut stage, &mut plant);
                        }
                        stage.load_learned(Some(learned)).unwrap();
                        stage.apply(Command::SetMode(mode)).unwrap();
                        apply(&mut stage, &mut plant, traj, n, quiet);
                        return;
                    }
                    apply(&mut stage, &mut plant, traj, n, quiet);
                }
                return;
            }
            _ => {}
        }
    }
    panic!("the trajectory did not end");
}

/// Runs `traj` again for `periods` with the learned correction applied unchanged (as
/// `track --learned` does), printing each period and the run's errors.
fn apply(stage: &mut Stage, plant: &mut SimPlant, traj: Trajectory, periods: f64, quiet: bool) {
    let mut traj = traj;
    match &mut traj {
        Trajectory::Circle { cycles, .. } | Trajectory::Sine { cycles, .. } => *cycles = periods,
    }
    stage
        .apply(Command::LearnTrack { traj, learn: false })
        .unwrap();
    let max_s = 10.0 + (periods + 4.0) / traj.freq_hz();
    let mut worst = 0.0f64;
    let dump = env::<u8>("ILC_APPLY_DUMP") == Some(1);
    let mut seen = 0;
    for k in 0..(max_s / DT) as usize {
        let step = runner::step(stage, plant, DT);
        if let Some(StageEvent::Fault(f)) = step.tick.event {
            panic!("fault {f} at {:.4} s", plant.time_s());
        }
        let s = step.tick.sample;
        if dump && seen < 3 && k % 10 == 0 {
            println!(
                "apply dump t {:.4} ref {:.3} e {:.3} / {:.3} fb {:.4} / {:.4} duty {:.4} / {:.4}",
                s.t_s,
                s.reference_um[1],
                s.reference_um[0] - s.position_um[0],
                s.reference_um[1] - s.position_um[1],
                s.p[0] + s.i[0],
                s.p[1] + s.i[1],
                s.duty[0],
                s.duty[1]
            );
        }
        if let Some(StageEvent::LearnCycle { cycle, .. }) = step.tick.event {
            seen = cycle;
        }
        match step.tick.event {
            Some(StageEvent::LearnCycle {
                cycle,
                max_error_um: m,
                rms_error_um: r,
                ..
            }) => {
                worst = worst.max(m[0].max(m[1]));
                if !quiet {
                    println!(
                        "applied period {cycle:3}: max {:.3} / {:.3} µm, rms {:.3} / {:.3} µm",
                        m[0], m[1], r[0], r[1]
                    );
                }
            }
            Some(StageEvent::TrackDone {
                max_error_um: m,
                rms_error_um: r,
            }) => {
                println!(
                    "applied summary: {periods} periods, max {:.3} / {:.3} µm, rms {:.3} / {:.3} µm, worst period {worst:.3} µm",
                    m[0], m[1], r[0], r[1]
                );
                return;
            }
            _ => {}
        }
    }
    panic!("the applied trajectory did not end");
}
