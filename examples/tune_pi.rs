//! Tunes the PI as the paper did (section 4), on the simulated stage, in simulated time:
//!
//! 1. **Ziegler–Nichols closed loop.** P alone gives no clean stability limit on this plant
//!    (each reversal starts a flat Preisach branch, so small oscillations lose their gain and
//!    die out), so the ultimate point is measured with a relay in the loop — the
//!    Åström–Hägglund form of the ZN experiment: `Ku = 4·d/(π·a)` from the relay amplitude
//!    `d` and the limit cycle's amplitude `a`, `Tu` its period — then the ZN PI rule
//!    `Kp = 0.45·Ku`, `Ti = Tu/1.2`.
//! 2. **By hand / search.** The ZN gains are unstable on steps here (the hysteresis ridge has
//!    several times the local gain of the operating point), so a grid around them — `Kp`
//!    scaled down, `Ti` up — is searched for the fastest settling with overshoot ≤ 0.9
//!    encoder count on steps 2 → 5 → 10 → 5 µm (mode `pi`, both axes).
//!
//! It also measures the LFFC boundary pairs with the stage's `Calibrate` procedure, and with
//! `--ptp` runs shaped PTP moves across the workspace in `pi` and `pi-lffc` (overshoot per
//! move). The results are the defaults of `PiConfig` and `LffcConfig` (see their docs).
//!
//! Run: `cargo run --release --example tune_pi [-- --ptp]`.

use pas::core::controller::AxisController;
use pas::core::lffc::LffcConfig;
use pas::core::limiter::LimiterConfig;
use pas::core::pi::PiConfig;
use pas::core::runner;
use pas::core::stage::{Command, Stage, StageConfig, StageEvent};
use pas::core::{Axes, Mode, AXES};
use pas::plant::sim::{SimConfig, SimPlant};
use pas::plant::Plant;

const DT: f64 = 1e-4;
/// Overshoot allowed in the search, in encoder counts: a margin below the one-count goal.
const MAX_OVERSHOOT_COUNTS: f64 = 0.9;

fn sim(seed: u64) -> SimPlant {
    SimPlant::new(&SimConfig::default(), DT, seed)
}

fn controllers(pi: PiConfig) -> [AxisController; AXES] {
    let c = AxisController::new(LffcConfig::default(), pi, LimiterConfig::default(), 0.0);
    [c; AXES]
}

/// Runs both axes of `plant` for `ticks` ticks in `mode` at `reference_um`, calling `each`
/// with the true positions. Returns `false` if the encoder lost counts (motion faster than it
/// follows: the loop is violently unstable).
fn run(
    plant: &mut SimPlant,
    ctrl: &mut [AxisController; AXES],
    mode: Mode,
    reference_um: Axes<f64>,
    ticks: usize,
    mut each: impl FnMut(usize, Axes<f64>),
) -> bool {
    for k in 0..ticks {
        let Ok(pos) = plant.read_positions() else {
            return false;
        };
        let mut duty = [0.0; AXES];
        for a in 0..AXES {
            duty[a] = ctrl[a]
                .update(mode, reference_um[a], reference_um[a], pos[a], 0.0, DT)
                .breakdown
                .total;
        }
        plant.write_duties(duty).expect("sim write");
        each(k, plant.true_position_um());
    }
    true
}

/// Relay experiment at 9 µm (Åström–Hägglund's form of the ZN closed-loop test): the duty
/// that holds 9 µm (found with a slow PI) plus `±relay_duty` by the sign of the error. Returns
/// the limit cycle's amplitude (half peak-to-peak of the true position, µm) and period (s).
fn relay_cycle(relay_duty: f64) -> (f64, f64) {
    let slow = PiConfig {
        kp_duty_per_um: 1e-4,
        ti_s: 1e-4,
    };
    let mut plant = sim(1);
    let mut ctrl = controllers(slow);
    for c in ctrl.iter_mut() {
        c.engage(Mode::Pi, 0.0, 0.0, 0.0, 0.0);
    }
    let r = 9.0;
    assert!(run(
        &mut plant,
        &mut ctrl,
        Mode::Pi,
        [r; AXES],
        20_000,
        |_, _| {}
    ));
    let bias = ctrl[0].last_duty();
    let n = 5_000;
    let mut x = vec![0.0; n];
    for xk in x.iter_mut() {
        let y = plant
            .read_positions()
            .expect("relay cycle too fast for the encoder")[0];
        let u = bias
            + if r - y >= 0.0 {
                relay_duty
            } else {
                -relay_duty
            };
        plant
            .write_duties([u.clamp(0.0, 1.0), bias])
            .expect("sim write");
        *xk = plant.true_position_um()[0];
    }
    let w = &x[3000..];
    let (lo, hi) = w
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    let mean = 0.5 * (lo + hi);
    let ups: Vec<usize> = (1..w.len())
        .filter(|&k| w[k - 1] < mean && w[k] >= mean)
        .collect();
    let period = if ups.len() >= 2 {
        (ups[ups.len() - 1] - ups[0]) as f64 * DT / (ups.len() - 1) as f64
    } else {
        f64::NAN
    };
    (0.5 * (hi - lo), period)
}

/// Worst overshoot (true position, µm) and slowest settling time (within 2 counts and
/// staying there, s) of steps 2 → 5 → 10 → 5 µm in mode `pi`, both axes.
fn step_test(pi: PiConfig) -> (f64, f64) {
    let mut plant = sim(2);
    let mut ctrl = controllers(pi);
    // Start: servo to 2 µm and settle.
    for c in ctrl.iter_mut() {
        c.engage(Mode::Pi, 0.0, 0.0, 0.0, 0.0);
    }
    if !run(
        &mut plant,
        &mut ctrl,
        Mode::Pi,
        [2.0; AXES],
        15_000,
        |_, _| {},
    ) {
        return (f64::INFINITY, f64::INFINITY);
    }
    let mut worst_over: f64 = 0.0;
    let mut worst_settle: f64 = 0.0;
    let settle_band_um = 2.0 * plant.facts().resolution_um;
    let mut from = 2.0;
    for to in [5.0, 10.0, 5.0] {
        let n = 10_000;
        let up = to > from;
        let mut over = [0.0f64; AXES];
        let mut last_out = [0usize; AXES];
        let ok = run(&mut plant, &mut ctrl, Mode::Pi, [to; AXES], n, |k, p| {
            for a in 0..AXES {
                let beyond = if up { p[a] - to } else { to - p[a] };
                over[a] = over[a].max(beyond);
                if (p[a] - to).abs() > settle_band_um {
                    last_out[a] = k + 1;
                }
            }
        });
        if !ok {
            return (f64::INFINITY, f64::INFINITY);
        }
        for a in 0..AXES {
            worst_over = worst_over.max(over[a]);
            let settle = if last_out[a] >= n {
                f64::INFINITY
            } else {
                last_out[a] as f64 * DT
            };
            worst_settle = worst_settle.max(settle);
        }
        from = to;
    }
    (worst_over, worst_settle)
}

/// PTP moves across the workspace through the stage (shaped profile) in `mode`; returns the
/// worst overshoot of the true position beyond the target, µm.
fn ptp_moves(mode: Mode, cfg: &StageConfig, verbose: bool) -> f64 {
    let mut plant = sim(4);
    let mut stage = Stage::new(cfg, plant.facts(), 1);
    stage.apply(Command::SetMode(mode)).unwrap();
    // From the simulator's start (duty 0, negative saturation) to the safe duty first.
    stage.apply(Command::Drive { duty: [0.5; AXES] }).unwrap();
    for _ in 0..10_000 {
        runner::step(&mut stage, &mut plant, DT);
    }
    stage.apply(Command::Servo(true)).unwrap();
    let mut here = plant.true_position_um()[0];
    let mut worst: f64 = 0.0;
    for target in [2.0, 16.0, 5.0, 10.0, 17.5, 1.0, 9.0, 12.0, 3.0, 15.0] {
        stage
            .apply(Command::Move {
                target_um: [Some(target), Some(target)],
            })
            .unwrap();
        let up = target > here;
        let mut over = [0.0f64; AXES];
        let mut settled_at = None;
        for k in 0..15_000 {
            let t = runner::step(&mut stage, &mut plant, DT).tick;
            if let Some(StageEvent::Fault(f)) = t.event {
                panic!("fault {f}");
            }
            if matches!(t.event, Some(StageEvent::MoveSettled { .. })) && settled_at.is_none() {
                settled_at = Some(k as f64 * DT);
            }
            let p = plant.true_position_um();
            if verbose && std::env::var_os("PTP_TRACE").is_some() && k % 250 == 0 && k < 10_000 {
                println!(
                    "    t {:.3} ref {:.3} pos {:.3} err {:+.3} duty {:.4} lffc {:.4} i {:+.4}",
                    k as f64 * DT,
                    t.sample.reference_um[0],
                    p[0],
                    t.sample.reference_um[0] - p[0],
                    t.duty[0],
                    t.sample.lffc[0],
                    t.sample.i[0]
                );
            }
            for a in 0..AXES {
                let beyond = if up { p[a] - target } else { target - p[a] };
                over[a] = over[a].max(beyond);
            }
        }
        if verbose {
            println!(
                "  {mode} {here:>4} -> {target:>4}: overshoot x {:.4} y {:.4} um, settled {:?} s",
                over[0], over[1], settled_at
            );
        }
        worst = worst.max(over[0]).max(over[1]);
        here = target;
    }
    worst
}

fn calibrate_lffc() -> Axes<LffcConfig> {
    let mut plant = sim(3);
    let mut stage = Stage::new(&StageConfig::default(), plant.facts(), 1);
    stage.apply(Command::SetMode(Mode::Pi)).unwrap();
    stage.apply(Command::Servo(true)).unwrap();
    stage.apply(Command::Calibrate).unwrap();
    for _ in 0..200_000 {
        let t = runner::step(&mut stage, &mut plant, DT).tick;
        if let Some(StageEvent::CalibrationDone { lffc, .. }) = t.event {
            return lffc;
        }
        if let Some(StageEvent::Fault(f)) = t.event {
            panic!("fault during calibration: {f}");
        }
    }
    panic!("calibration did not finish");
}

fn main() {
    if std::env::args().any(|a| a == "--ptp") {
        let mut cfg = StageConfig::default();
        if let Some(v) = std::env::var("PTP_V").ok().and_then(|v| v.parse().ok()) {
            cfg.profile.max_velocity_um_per_s = v;
        }
        if let Some(v) = std::env::var("PTP_FA").ok().and_then(|v| v.parse().ok()) {
            cfg.profile.final_approach_um = v;
        }
        if let Some(v) = std::env::var("PTP_FT").ok().and_then(|v| v.parse().ok()) {
            cfg.profile.final_time_constant_s = v;
        }
        for mode in [Mode::Pi, Mode::PiLffc] {
            let worst = ptp_moves(mode, &cfg, true);
            println!("{mode}: worst overshoot {worst:.4} um");
        }
        return;
    }
    if std::env::args().any(|a| a == "--scan") {
        for d in [3e-4, 1e-3, 3e-3, 1e-2, 3e-2] {
            let (a, t) = relay_cycle(d);
            println!(
                "relay {d:e}: amplitude {a:.3} um, period {:.3} ms, Ku {:.3e}",
                t * 1e3,
                4.0 * d / (std::f64::consts::PI * a)
            );
        }
        return;
    }
    let lffc = calibrate_lffc();
    println!("LFFC calibrated on the default simulator (Calibrate procedure):");
    for (a, l) in lffc.iter().enumerate() {
        println!(
            "  axis {a}: dv({:.1} um) = {:.4}, dv({:.1} um) = {:.4}, LFFC(10 um) = {:.4}",
            l.b_min_um,
            l.dv_min,
            l.b_max_um,
            l.dv_max,
            l.output(10.0)
        );
    }

    // 1. Ziegler–Nichols closed loop by a relay experiment.
    let relay_duty = 1e-2;
    let (amp, tu) = relay_cycle(relay_duty);
    let ku = 4.0 * relay_duty / (std::f64::consts::PI * amp);
    let zn = PiConfig {
        kp_duty_per_um: 0.45 * ku,
        ti_s: tu / 1.2,
    };
    println!(
        "Ziegler-Nichols: Ku = {ku:.4e} duty/um, Tu = {:.3} ms",
        tu * 1e3
    );
    println!(
        "  ZN PI: Kp = {:.4e} duty/um, Ti = {:.4e} s (Ki = {:.3} duty/(um s))",
        zn.kp_duty_per_um,
        zn.ti_s,
        zn.ki_duty_per_um_s()
    );
    let (o, s) = step_test(zn);
    println!("  ZN PI steps: overshoot {o:.3} um, settling {s:.3} s");

    // 2. Search around ZN for no overshoot (≤ 1 count) and the fastest settling.
    let max_overshoot_um = MAX_OVERSHOOT_COUNTS * sim(0).facts().resolution_um;
    let mut best: Option<(PiConfig, f64, f64)> = None;
    for kp_scale in [0.05, 0.07, 0.1, 0.14, 0.2, 0.28] {
        for ti_scale in [1.0, 1.4, 2.0, 2.8, 4.0] {
            let pi = PiConfig {
                kp_duty_per_um: zn.kp_duty_per_um * kp_scale,
                ti_s: zn.ti_s * ti_scale,
            };
            let (o, s) = step_test(pi);
            println!(
                "  Kp x{kp_scale:<5} Ti x{ti_scale:<5}: overshoot {o:.3} um, settling {s:.3} s"
            );
            if o <= max_overshoot_um && s.is_finite() && best.is_none_or(|(_, _, bs)| s < bs) {
                best = Some((pi, o, s));
            }
        }
    }
    match best {
        Some((pi, o, s)) => println!(
            "best: Kp = {:.4e} duty/um, Ti = {:.4e} s (Ki = {:.3}), overshoot {o:.3} um, \
             settling {s:.3} s",
            pi.kp_duty_per_um,
            pi.ti_s,
            pi.ki_duty_per_um_s()
        ),
        None => println!("no gains without overshoot in the grid"),
    }
    let defaults = PiConfig::default();
    let (o, s) = step_test(defaults);
    println!(
        "defaults (StageConfig): Kp = {:.4e} duty/um, Ti = {:.4e} s: overshoot {o:.3} um, \
         settling {s:.3} s",
        defaults.kp_duty_per_um, defaults.ti_s
    );
}
