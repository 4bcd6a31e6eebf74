//! One compensator of the comparison (`pas-cli experiment --compare`) on one of its plants:
//! its preparation (calibration; the sweep and fit for `pim` and `state`; the state NN's
//! first fit; the online training of both NN layouts with the peak true speed the stage
//! reached while training), then the comparison's four trajectories in turn, each to its
//! `track_done` or its fault, with the last 40 ms before a fault with `--trace`.
//!
//! ```text
//! cargo run --release --example plant_study -- ENTRY [OPTIONS]
//!   ENTRY                 pi | pi-lffc | two (pi-nn, two NNs) | state (the state NN) | pim
//!   --plant N             the comparison's plant: 0 default stage, 1 other hysteresis,
//!                         2 other resonance (400 Hz, ζ 0.02; the default)
//!   --train-s 300         online training budget of the NNs, s of plant time
//!   --seed 1              seed of the plant and the stage
//!   --set key.path=JSON   override a StageConfig field, e.g. --set train.plateau_stop=false
//!   --trace               print the last 40 ms before a track's fault, every 4th tick
//! ```
//!
//! What it measured on the other resonance is in the docs of
//! `pas_core::shaper::DEFAULT_NOTCH_BELOW_DAMPING`.

use pas_cli::experiment::compare::{plants, recover, stage_config, MEASURE_S, SPECS};
use pas_cli::experiment::{centre, pim, Bench, RATE_HZ};
use pas_core::compensator::NnVariant;
use pas_core::stage::{Command, Sample, StageConfig, StageEvent};
use pas_core::{Mode, AXES};
use std::collections::VecDeque;

type R<T> = Result<T, Box<dyn std::error::Error>>;

/// Ticks kept for `--trace` (40 ms).
const TRACE_TICKS: usize = 400;
/// Longest a trajectory may take, s of plant time.
const TRACK_MAX_S: f64 = 20.0;

struct Args {
    entry: String,
    plant: usize,
    train_s: f64,
    seed: u64,
    trace: bool,
    cfg: StageConfig,
}

fn parse_args() -> R<Args> {
    let mut args = std::env::args().skip(1);
    let entry = args
        .next()
        .ok_or("ENTRY: pi | pi-lffc | two | state | pim")?;
    let mut a = Args {
        entry,
        plant: 2,
        train_s: 300.0,
        seed: 1,
        trace: false,
        cfg: StageConfig::default(),
    };
    let mut cfg = serde_json::to_value(StageConfig::default())?;
    while let Some(flag) = args.next() {
        let mut value = || args.next().ok_or(format!("{flag} needs a value"));
        match flag.as_str() {
            "--plant" => a.plant = value()?.parse()?,
            "--train-s" => a.train_s = value()?.parse()?,
            "--seed" => a.seed = value()?.parse()?,
            "--trace" => a.trace = true,
            "--set" => {
                let v = value()?;
                let (path, json) = v.split_once('=').ok_or("--set wants key.path=JSON")?;
                let mut node = &mut cfg;
                for key in path.split('.') {
                    node = node
                        .get_mut(key)
                        .ok_or(format!("--set: no field `{path}`"))?;
                }
                *node = serde_json::from_str(json)?;
            }
            other => return Err(format!("unknown argument `{other}`").into()),
        }
    }
    a.cfg = serde_json::from_value(cfg)?;
    a.cfg.validate().map_err(|e| e.to_string())?;
    Ok(a)
}

/// Trains the NN online for `budget_s`; prints how it ended, the peak true speed per axis
/// and the ticks faster than half the encoder's maximum.
fn train(b: &mut Bench, budget_s: f64, encoder_max_um_per_s: f64) -> R<()> {
    b.apply(Command::StartTraining {
        axes: [true; AXES],
        budget_s,
    })?;
    let t0 = b.t_s();
    let mut last = b.true_position_um();
    let mut peak = [0.0f64; AXES];
    let mut fast = 0u64;
    let mut reason = "did not end".to_string();
    let ticks = ((budget_s + 30.0) * RATE_HZ) as u64;
    for _ in 0..ticks {
        let t = b.tick();
        let p = b.true_position_um();
        for a in 0..AXES {
            let v = ((p[a] - last[a]) * RATE_HZ).abs();
            peak[a] = peak[a].max(v);
            fast += u64::from(v > 0.5 * encoder_max_um_per_s);
        }
        last = p;
        if let Some(StageEvent::TrainDone { reason: r, .. }) = t.event {
            reason = r.as_str().to_string();
            break;
        }
    }
    println!(
        "trained {:.1} s ({reason}), fault {:?}, peak true speed {:.0} / {:.0} µm/s, {fast} \
         ticks above half the encoder's max",
        b.t_s() - t0,
        b.stage().status().fault,
        peak[0],
        peak[1]
    );
    recover(b);
    Ok(())
}

/// Runs `traj` in `mode` to its end; the result line, and the trace before a fault.
fn track(b: &mut Bench, mode: Mode, cmd: Command, trace: bool) -> R<String> {
    b.apply(Command::SetMode(mode))?;
    b.apply(Command::Servo(true))?;
    b.apply(cmd)?;
    let mut last: VecDeque<Sample> = VecDeque::with_capacity(TRACE_TICKS);
    let t0 = b.t_s();
    let mut out = String::from("did not finish");
    b.run_until(TRACK_MAX_S, |t| {
        if last.len() == TRACE_TICKS {
            last.pop_front();
        }
        last.push_back(t.sample);
        match t.event {
            Some(StageEvent::TrackDone {
                max_error_um: m,
                rms_error_um: r,
            }) => {
                out = format!(
                    "max {:.3} / {:.3} µm, RMS {:.3} / {:.3} µm",
                    m[0], m[1], r[0], r[1]
                );
                true
            }
            Some(StageEvent::Fault(f)) => {
                out = format!("fault {f} at {:.4} s", t.sample.t_s - t0);
                true
            }
            _ => false,
        }
    });
    if trace && b.stage().status().fault.is_some() {
        for s in last.iter().step_by(4) {
            out.push_str(&format!(
                "\n  t {:.4} ref {:.3?} enc {:.3?} duty {:.4?} lffc {:.4?} nn {:.4?} p {:.4?} \
                 i {:.4?}",
                s.t_s - t0,
                s.reference_um,
                s.position_um,
                s.duty,
                s.lffc,
                s.nn,
                s.p,
                s.i
            ));
        }
    }
    recover(b);
    Ok(out)
}

fn run() -> R<()> {
    let a = parse_args()?;
    let plant = plants()
        .into_iter()
        .nth(a.plant)
        .ok_or("--plant: 0, 1 or 2")?;
    let mut cfg = stage_config(&a.cfg, &plant.sim);
    let (mode, variant) = match a.entry.as_str() {
        "pi" => (Mode::Pi, None),
        "pi-lffc" => (Mode::PiLffc, None),
        "two" => (Mode::PiNn, Some(NnVariant::Two)),
        "state" => (Mode::PiNn, Some(NnVariant::State)),
        "pim" => (Mode::PiPim, None),
        other => return Err(format!("unknown ENTRY `{other}`").into()),
    };
    if let Some(v) = variant {
        cfg.nn.variant = v;
    }
    println!(
        "{}; notch on {:?}; train {}",
        plant.name,
        [cfg.shaping.notch_on(0), cfg.shaping.notch_on(1)],
        serde_json::to_string(&cfg.train)?
    );
    let mut b = Bench::calibrated_on(&cfg, &plant.sim, a.seed)?;
    if matches!(a.entry.as_str(), "pim" | "state") {
        pim::sweep_and_fit(&mut b)?;
    }
    if variant == Some(NnVariant::State) {
        let model = *b.stage().hysteresis().ok_or("no model")?;
        let mut comp = b.stage().compensator().clone();
        let lffc = b.stage().status().lffc;
        // `PREFIT_RESTARTS` overrides the first fit's attempts (`PrefitConfig::restarts`).
        let mut prefit = pas_core::state_nn::PrefitConfig::default();
        if let Some(n) = std::env::var("PREFIT_RESTARTS")
            .ok()
            .and_then(|v| v.parse().ok())
        {
            prefit.restarts = n;
        }
        pas_core::state_nn::prefit(&mut comp, &model, &lffc, &cfg.workspace, &prefit, a.seed)
            .ok_or("the first fit")?;
        b.load_weights(comp)?;
    }
    if variant.is_some() {
        train(&mut b, a.train_s, cfg.encoder_max_speed_um_per_s)?;
    }
    let c = centre(&cfg);
    for spec in &SPECS {
        let traj = spec.trajectory(c, spec.measured_cycles(MEASURE_S));
        let out = track(&mut b, mode, Command::Track(traj), a.trace)?;
        println!("{}: {out}", spec.label());
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("plant_study: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
