//! The learned correction as `experiment`'s comparison runs it (`docs/results.md`, the
//! "learned correction" rows), without the rest of the comparison: the `pi-pim` stage of one
//! plant (calibrated, swept and fitted, `pas_cli::experiment::compare`'s own bench), the four
//! plain tracks of its row (circle 2 Hz, sines 2, 10, 20 Hz, 5 µm, 1.5 s measured each), then
//! for each trajectory in turn N periods learned and 1.5 s measured with the correction
//! applied unchanged — the sequence that gives the comparison's figures, in a few minutes
//! instead of the whole `experiment --compare` (both NN trainings included) run.
//!
//! Run: `cargo run --release --example ilc_compare -- [default|hysteresis|resonance]` (about
//! a second per plant). By environment:
//! - `ILC_SEED` (default 1, the comparison's `--seed`); `ILC_QUIET=1`: no line per period;
//! - `ILC_ONLY_HZ=20`: learn and apply only the sine at that frequency (after the plain
//!   tracks); `ILC_SKIP_TRACKS=1`: no plain tracks; `ILC_TRACKS=30`: only these plain tracks,
//!   in this order (the digits index the four: here the 20 Hz sine, then the circle);
//! - `ILC_WHERE=1`: per applied period, where in it the worst error of each axis lies and
//!   how many ticks exceed 80 % of it (one spike or a broad error);
//! - `ILC_INTEGRAL=1`: per period, the PI's integral (mean and range);
//! - `ILC_PROFILE=K`: every tick of learned period K (reference, error, P, I, duty);
//!   with `ILC_PROFILE_APPLIED=1` of the applied run's period K;
//! - the learning's settings as in `examples/ilc_study.rs`: `ILC_GAIN`, `ILC_GUARD`,
//!   `ILC_LEAD_S`, `ILC_FILTER_S`, `ILC_MAX_STEP`.
//!
//! Prints per trajectory the learned and the applied periods, and a summary line: the last
//! ten learned periods' largest max per axis, the applied run's max and RMS per axis (what
//! the comparison's table shows) and its first period's max (worst axis).

use pas::cli::experiment::bench::Bench;
use pas::cli::experiment::compare::{plants, stage_config, Shape, Spec, MEASURE_S, SPECS};
use pas::cli::experiment::pim::sweep_and_fit;
use pas::cli::experiment::runs::centre;
use pas::core::stage::{Command, StageConfig, StageEvent, Trajectory};
use pas::core::{Mode, AXES};

fn env<T: std::str::FromStr>(name: &str) -> Option<T> {
    std::env::var(name).ok().and_then(|v| v.parse().ok())
}

/// Per measured period: max and RMS per axis; the run's `TrackDone` max and RMS.
struct Run {
    periods: Vec<([f64; AXES], [f64; AXES])>,
    done: ([f64; AXES], [f64; AXES]),
}

/// Runs `cmd` (a `Track` or `LearnTrack`) in `pi-pim` to its end, as the comparison's
/// `run_one` does (mode, servo on, the command).
fn run(b: &mut Bench, cmd: Command, traj: &Trajectory, show_where: bool) -> Run {
    b.apply(Command::SetMode(Mode::PiPim)).unwrap();
    b.apply(Command::Servo(true)).unwrap();
    b.apply(cmd).unwrap();
    let profile: Option<usize> = env("ILC_PROFILE");
    // The profile of a learning run, or with ILC_PROFILE_APPLIED of an applied one.
    let profiled = matches!(cmd, Command::LearnTrack { learn, .. }
        if learn == (env::<u8>("ILC_PROFILE_APPLIED") != Some(1)));
    let mut periods = Vec::new();
    let mut done = None;
    let max_s = (2.0 * traj.cycles() + 4.0) / traj.freq_hz() + 10.0;
    // (phase in periods, e per axis) over the period in progress.
    let mut ticks: Vec<(f64, [f64; AXES])> = Vec::new();
    let show_integral = env::<u8>("ILC_INTEGRAL") == Some(1);
    let mut integral: Vec<[f64; AXES]> = Vec::new();
    let mut t_start: Option<f64> = None;
    b.run_until(max_s, |t| {
        let s = &t.sample;
        let e = [0, 1].map(|a| s.reference_um[a] - s.position_um[a]);
        let t0 = *t_start.get_or_insert(s.t_s);
        if profiled && profile == Some(periods.len() + 1) {
            println!(
                "profile t {:.4} ref {:.3} / {:.3} e {:+.3} / {:+.3} p {:+.4} / {:+.4} i {:+.4} / {:+.4} duty {:.4} / {:.4}",
                s.t_s, s.reference_um[0], s.reference_um[1], e[0], e[1], s.p[0], s.p[1], s.i[0], s.i[1], s.duty[0], s.duty[1]
            );
        }
        ticks.push((((s.t_s - t0) * traj.freq_hz()).fract(), e));
        integral.push(s.i);
        match t.event {
            Some(StageEvent::LearnCycle {
                max_error_um,
                rms_error_um,
                ..
            }) => {
                if show_where {
                    let n = ticks.len().min((0.5 + 1.0 / (traj.freq_hz() * 1e-4)) as usize);
                    let ticks = &ticks[ticks.len() - n..];
                    let mut line = format!("  period {:3}:", periods.len() + 1);
                    for a in 0..AXES {
                        let (ph, m) = ticks
                            .iter()
                            .enumerate()
                            .map(|(k, &(_, e))| (k as f64 / n as f64, e[a]))
                            .fold((0.0, 0.0f64), |b, x| if x.1.abs() > b.1.abs() { x } else { b });
                        let near = ticks.iter().filter(|x| x.1[a].abs() > 0.8 * m.abs()).count();
                        line += &format!(" axis {a} max {m:+.3} at phase {ph:.3} ({near} ticks > 80 %);");
                    }
                    println!("{line}");
                }
                if show_integral {
                    let n = integral.len().min((0.5 + 1.0 / (traj.freq_hz() * 1e-4)) as usize);
                    let last = &integral[integral.len() - n..];
                    let mut line = format!("  period {:3} integral:", periods.len() + 1);
                    for a in 0..AXES {
                        let mean = last.iter().map(|v| v[a]).sum::<f64>() / n as f64;
                        let lo = last.iter().map(|v| v[a]).fold(f64::INFINITY, f64::min);
                        let hi = last.iter().map(|v| v[a]).fold(f64::NEG_INFINITY, f64::max);
                        line += &format!(" axis {a} mean {mean:+.4} range {:.4};", hi - lo);
                    }
                    println!("{line}");
                }
                integral.clear();
                ticks.clear();
                periods.push((max_error_um, rms_error_um));
                false
            }
            Some(StageEvent::TrackDone {
                max_error_um,
                rms_error_um,
            }) => {
                done = Some((max_error_um, rms_error_um));
                true
            }
            Some(StageEvent::Fault(f)) => panic!("fault {f} at {:.3} s", s.t_s),
            _ => false,
        }
    });
    Run {
        periods,
        done: done.expect("the run ends"),
    }
}

/// One line per period: max and RMS error per axis.
fn print_periods(label: &str, what: &str, periods: &[([f64; AXES], [f64; AXES])]) {
    for (k, p) in periods.iter().enumerate() {
        println!(
            "{label} {what} period {:3}: max {:.3} / {:.3} µm, rms {:.3} / {:.3} µm",
            k + 1,
            p.0[0],
            p.0[1],
            p.1[0],
            p.1[1]
        );
    }
}

fn main() {
    let which = std::env::args().nth(1).unwrap_or_else(|| "default".into());
    let plant = plants()
        .into_iter()
        .find(|p| p.name.contains(which.as_str()))
        .expect("a plant: default, hysteresis or resonance");
    let seed = env("ILC_SEED").unwrap_or(1);
    let quiet = env::<u8>("ILC_QUIET") == Some(1);
    let show_where = env::<u8>("ILC_WHERE") == Some(1);
    let mut cfg = stage_config(&StageConfig::default(), &plant.sim);
    if let Some(g) = env("ILC_GAIN") {
        cfg.learn.track_gain = g;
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
    if let Some(m) = env("ILC_MAX_STEP") {
        cfg.learn.max_step_duty = m;
    }
    let c = centre(&cfg);
    let mut b = Bench::calibrated_on(&cfg, &plant.sim, seed).unwrap();
    sweep_and_fit(&mut b).unwrap();
    let specs: Vec<Spec> = SPECS.to_vec();
    if env::<u8>("ILC_SKIP_TRACKS") != Some(1) {
        let pick: String = env("ILC_TRACKS").unwrap_or_else(|| "0123".into());
        let picked: Vec<Spec> = pick
            .chars()
            .filter_map(|k| specs.get(k.to_digit(10)? as usize).copied())
            .collect();
        for spec in &picked {
            let traj = spec.trajectory(c, spec.measured_cycles(MEASURE_S));
            let r = run(&mut b, Command::Track(traj), &traj, false);
            println!(
                "{} {} pi-pim track: max {:.3} / {:.3} µm, rms {:.3} / {:.3} µm",
                plant.name,
                spec.label(),
                r.done.0[0],
                r.done.0[1],
                r.done.1[0],
                r.done.1[1]
            );
        }
    }
    let only: Option<f64> = env("ILC_ONLY_HZ");
    let wanted = |s: &&Spec| match only {
        Some(f) => s.freq_hz == f && s.shape == Shape::Sine,
        None => true,
    };
    for spec in specs.iter().filter(wanted) {
        let learn_traj = spec.trajectory(c, f64::from(spec.learn_cycles));
        let learned = run(
            &mut b,
            Command::LearnTrack {
                traj: learn_traj,
                learn: true,
            },
            &learn_traj,
            false,
        );
        if !quiet {
            print_periods(&spec.label(), "learning", &learned.periods);
        }
        let n = learned.periods.len();
        let last10 = &learned.periods[n.saturating_sub(10)..];
        let last_max = [0, 1].map(|a| last10.iter().map(|p| p.0[a]).fold(0.0f64, f64::max));
        let traj = spec.trajectory(c, spec.measured_cycles(MEASURE_S));
        let applied = run(
            &mut b,
            Command::LearnTrack { traj, learn: false },
            &traj,
            show_where,
        );
        if !quiet {
            print_periods(&spec.label(), "applied", &applied.periods);
        }
        let worst_first = applied
            .periods
            .first()
            .map_or(f64::NAN, |p| p.0[0].max(p.0[1]));
        println!(
            "summary {} {} seed {seed}: last 10 learned max {:.3} / {:.3} µm; applied {} periods max {:.3} / {:.3} µm, rms {:.3} / {:.3} µm (first period {:.3} µm)",
            plant.name,
            spec.label(),
            last_max[0],
            last_max[1],
            applied.periods.len(),
            applied.done.0[0],
            applied.done.0[1],
            applied.done.1[0],
            applied.done.1[1],
            worst_first
        );
    }
}
