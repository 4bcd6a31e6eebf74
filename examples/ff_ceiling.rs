//! How fast a move can settle on the feedforward alone, and how far the fitted hysteresis
//! model is from that: random 1–15 µm moves (as `ptp_fast` draws them) driven open loop, the
//! duty each tick the inverse of a hysteresis operator at a shaped reference, the driver's
//! lag inverted exactly (the duty that makes the filtered voltage land on the inverse's), no
//! feedback at all. A diagnostic of the simulator, not a controller: it reads the simulated
//! plant's own state, which no controller has.
//!
//! Run: `cargo run --release --example ff_ceiling -- [oracle|model] [moves]`.
//! - `oracle`: the inverse of the plant's own Preisach operator (a copy of its memory each
//!   tick, bisection on the voltage), the creep offset taken at each move's start. What is
//!   left is creep during the move, the mode's residual after the shaper, the clipped duty.
//! - `model`: the inverse of the model fitted to the stage's hysteresis sweep (the default
//!   `FitConfig`, as `calibrate --hysteresis` fits it), its state advanced with the duty the
//!   driver delivers, its offset taken at each move's start on the true position.
//!
//! Environment: `FFC_SEED` (default 7), `FFC_V` (profile speed, µm/s; default 3050, the
//! derived profile's), `FFC_KAPPA` (model only: its change over a move scaled by `1/κ`),
//! `FFC_GRID` (model only: the fit's grid), `FFC_VERBOSE` (1: each move, with the signed
//! end error per axis).
//!
//! What it measured (20 moves, seeds 1, 2, 7; the default simulated stage and `FitConfig`):
//!
//! | inverse | settle median / max | end error median / max | peak true speed |
//! | --- | --- | --- | --- |
//! | oracle | 5.9–6.6 / 11.7–16.7 ms (1–3 of 20 not settled in 60 ms) | 0.008–0.010 / ≤ 0.017 µm | 3.0 mm/s |
//! | oracle without the creep's share (`h = r − offset`) | none settled | 0.28 / 0.41 µm (seed 7, before the example compensated that share) | 3.5 mm/s |
//! | fitted model (16 steps) | 16–20 of 20 not settled | 0.18–0.20 / 0.34–0.60 µm | 3.5–4.3 mm/s |
//!
//! No encoder fault in any of them. So on this simulator a move is about as fast as its
//! reference when the feedforward is exact: a 15 µm move at 3050 µm/s is 9.2 ms of
//! minimum-jerk profile and 1.7 ms of ZVD. The creep matters open loop: 3 % of a change
//! arrives late (three 1 % elements at 0.1, 1 and 10 s), 0.3–0.4 µm on a long move, more
//! than the ±2-count window. The fitted model leaves ~0.2 µm at a move's end, of either sign
//! (κ below 1 made it worse: 0.98 → 0.31 µm median), with up to 0.5 µm of overshoot on the
//! way; that is what a feedback loop has to remove, about 1.6× the settle window.
//!
//! Reference: a minimum-jerk move of `1.875·L / v` (at least 2 ms), through the stage's ZVD
//! shaper ([`pas::core::shaper::Shaper`]) at each axis's configured mode. Settle: the first entry into ±2 counts of the encoder reading
//! held 10 ms, from the command; the end error is the true position's |error| 10 ms after the
//! reference ends.

#[path = "common/moves.rs"]
mod moves;

use pas::core::hysteresis::{sweep_and_fit, FitConfig};
use pas::core::rng::Rng;
use pas::core::runner;
use pas::core::shaper::{Shaper, ShaperKind};
use pas::core::stage::{Command, Stage, StageConfig};
use pas::core::{Mode, AXES};
use pas::plant::sim::{SimConfig, SimPlant};
use pas::plant::Plant;

const DT: f64 = 1e-4;
const HOLD_TICKS: usize = 100;
const WATCH_TICKS: usize = 600;

fn env<T: std::str::FromStr>(name: &str) -> Option<T> {
    std::env::var(name).ok().and_then(|v| v.parse().ok())
}

/// Minimum-jerk position fraction at `s` in [0, 1].
fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let oracle = args.get(1).map_or("model", |s| s.as_str()) == "oracle";
    let n_moves: usize = args.get(2).and_then(|m| m.parse().ok()).unwrap_or(20);
    let seed: u64 = env("FFC_SEED").unwrap_or(7);
    let v_max: f64 = env("FFC_V").unwrap_or(3050.0);
    let verbose = env::<u32>("FFC_VERBOSE") == Some(1);
    let kappa: f64 = env("FFC_KAPPA").unwrap_or(1.0);
    let cfg = StageConfig::default();
    let sim = SimConfig::default();
    let mut plant = SimPlant::new(&sim, DT, seed);
    let mut stage = Stage::new(&cfg, plant.facts(), seed);
    let count_um = plant.facts().resolution_um;

    // As ptp_fast: settle in, servo on in `pi`, the hysteresis sweep and fit.
    stage.apply(Command::Drive { duty: [0.5; AXES] }).unwrap();
    for _ in 0..10_000 {
        runner::step(&mut stage, &mut plant, DT);
    }
    stage.apply(Command::SetMode(Mode::Pi)).unwrap();
    stage.apply(Command::Servo(true)).unwrap();
    let mut fit_cfg = FitConfig::default();
    if let Some(g) = env("FFC_GRID") {
        fit_cfg.grid = g;
    }
    let swept = sweep_and_fit(&mut stage, 600_000, &fit_cfg, |s| {
        runner::step(s, &mut plant, DT).tick.event
    })
    .expect("hysteresis sweep and fit");
    let models = [
        swept.fit.fits[0].expect("x fitted").model,
        swept.fit.fits[1].expect("y fitted").model,
    ];

    // From here on the plant is driven directly, open loop.
    let drv = [sim.x.driver, sim.y.driver];
    let span = |a: usize| drv[a].voltage_max_v - drv[a].voltage_min_v;
    let gain: [f64; AXES] =
        std::array::from_fn(|a| -(-DT / drv[a].filter_time_constant_s).exp_m1());
    let delivered =
        |plant: &SimPlant, a: usize| (plant.voltage_v()[a] - drv[a].voltage_min_v) / span(a);
    let write = |plant: &mut SimPlant, duty: [f64; AXES]| {
        plant.write_duties(duty).expect("sim write");
        plant.read_positions()
    };
    // Wipe both memories: the duty ramped to 1, then down to the middle of the workspace.
    let here_duty = plant.duty();
    for k in 0..4000 {
        let s = k as f64 / 4000.0;
        let d = std::array::from_fn(|a| here_duty[a] + (1.0 - here_duty[a]) * s);
        let _ = write(&mut plant, d);
    }
    for _ in 0..2000 {
        let _ = write(&mut plant, [1.0; AXES]);
    }
    let mut states: [_; AXES] = std::array::from_fn(|a| models[a].state_at(delivered(&plant, a)));
    let mut duty = [1.0; AXES];
    // Down to ~9 µm on the model's inverse, slowly.
    for k in 0..6000 {
        let s = (k as f64 / 5000.0).min(1.0);
        for a in 0..AXES {
            let top = models[a].output(&states[a], 1.0);
            let r = top + (9.0 - top) * s;
            duty[a] = models[a].inverse(&states[a], r, duty[a]);
        }
        let _ = write(&mut plant, duty);
        for a in 0..AXES {
            models[a].observe(&mut states[a], delivered(&plant, a));
        }
    }

    // The share of a hysteresis change that reaches the position at once (the rest creeps).
    let instant: [f64; AXES] = std::array::from_fn(|a| {
        1.0 - sim
            .axis(a)
            .creep
            .elements
            .iter()
            .map(|e| e.fraction)
            .sum::<f64>()
    });
    let ws = cfg.workspace;
    let mut rng = Rng::new(seed);
    let mut here = plant.true_position_um();
    let mut settles = Vec::new();
    let (mut unsettled, mut clipped, mut faults) = (0, 0usize, 0usize);
    let mut end_errors = Vec::new();
    let mut vmax = 0.0f64;
    // ZVD at each axis's configured mode.
    let zvd: [Shaper; AXES] =
        std::array::from_fn(|a| Shaper::new(ShaperKind::Zvd, cfg.shaping.mode[a]));
    for move_index in 0..n_moves {
        let target = moves::random_target(&mut rng, here, &ws);
        let start = plant.true_position_um();
        let dur: [f64; AXES] =
            std::array::from_fn(|a| (1.875 * (target[a] - start[a]).abs() / v_max).max(2e-3));
        // The offset of the hysteresis output (creep, the model's error) at the start.
        let offset: [f64; AXES] = std::array::from_fn(|a| {
            if oracle {
                // The creep elements' part of the position, held through the move.
                start[a] - instant[a] * plant.hysteresis(a).output_um()
            } else {
                start[a] - models[a].output(&states[a], delivered(&plant, a))
            }
        });
        let reference = |a: usize, t: f64| {
            zvd[a]
                .shape(t, |t| {
                    let p = start[a] + (target[a] - start[a]) * min_jerk(t / dur[a]);
                    (p, 0.0)
                })
                .0
        };
        let mut enc = Vec::with_capacity(WATCH_TICKS);
        let mut last_true = start;
        let mut move_over = 0.0f64;
        let mut end_err = 0.0f64;
        let mut signed = [0.0f64; AXES];
        let ref_end = dur[0].max(dur[1]) + zvd[0].duration_s().max(zvd[1].duration_s());
        for k in 0..WATCH_TICKS {
            let t = (k + 1) as f64 * DT;
            for a in 0..AXES {
                let r = if oracle {
                    // The hysteresis output whose instant share lands on the reference.
                    (reference(a, t) - offset[a]) / instant[a]
                } else {
                    // The model's change scaled by 1/κ: the share of a fast change the slow
                    // sweep's fit does not see.
                    start[a] - offset[a] + (reference(a, t) - start[a]) / kappa
                };
                let prev = delivered(&plant, a);
                // The delivered duty wanted after this tick.
                let want = if oracle {
                    let p = *plant.hysteresis(a);
                    let (mut lo, mut hi) = (0.0f64, 1.0f64);
                    for _ in 0..50 {
                        let mid = 0.5 * (lo + hi);
                        let mut q = p;
                        if q.apply(drv[a].voltage_v(mid)) < r {
                            lo = mid;
                        } else {
                            hi = mid;
                        }
                    }
                    0.5 * (lo + hi)
                } else {
                    models[a].inverse(&states[a], r, prev)
                };
                // The duty whose filtered voltage lands on `want` in one tick.
                let d = prev + (want - prev) / gain[a];
                if !(0.0..=1.0).contains(&d) {
                    clipped += 1;
                }
                duty[a] = d.clamp(0.0, 1.0);
            }
            let read = write(&mut plant, duty);
            if read.is_err() {
                faults += 1;
            }
            let p = read.unwrap_or([f64::NAN; AXES]);
            enc.push(p);
            let tp = plant.true_position_um();
            for a in 0..AXES {
                models[a].observe(&mut states[a], delivered(&plant, a));
                vmax = vmax.max((tp[a] - last_true[a]).abs() / DT);
                let dir = (target[a] - start[a]).signum();
                move_over = move_over.max(dir * (tp[a] - target[a]));
                if (t - (ref_end + 0.01)).abs() < DT / 2.0 {
                    end_err = end_err.max((tp[a] - target[a]).abs());
                    signed[a] = tp[a] - target[a];
                }
            }
            last_true = tp;
        }
        end_errors.push(end_err);
        let s = moves::settle_time(&enc, target, 2.0 * count_um, HOLD_TICKS, DT);
        match s {
            Some(s) => settles.push(s),
            None => unsettled += 1,
        }
        if verbose {
            println!(
                "move {move_index}: {:5.2},{:5.2} -> {:5.2},{:5.2}: settle {} end error {:.3} µm \
                 ({:+.3} {:+.3}) overshoot (true) {:.3} µm",
                start[0],
                start[1],
                target[0],
                target[1],
                s.map_or("  --  ".to_string(), |s| format!("{:5.2} ms", s * 1e3)),
                end_err,
                signed[0],
                signed[1],
                move_over
            );
        }
        here = target;
    }
    settles.sort_by(|a, b| a.partial_cmp(b).unwrap());
    end_errors.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let pct = |v: &[f64], q: f64| {
        v.get(((v.len() as f64 - 1.0) * q).round() as usize)
            .copied()
            .unwrap_or(f64::NAN)
    };
    println!(
        "{} v {v_max:.0}: {n_moves} moves, {unsettled} unsettled; settle median \
         {:.2} ms, max {:.2}; end error median {:.3} µm, max {:.3}; clipped ticks {clipped}; \
         encoder faults {faults}; peak true speed {vmax:.0} µm/s",
        if oracle { "oracle" } else { "model" },
        pct(&settles, 0.5) * 1e3,
        pct(&settles, 1.0) * 1e3,
        pct(&end_errors, 0.5),
        pct(&end_errors, 1.0),
    );
}
