//! The comparison of the compensators: `pi`, `pi-lffc`, the paper's `pi-nn` (two NNs), the
//! state NN (`pi-nn` with [`NnVariant::State`]: fitted to the identified hysteresis model,
//! then trained online), the inverse model (`pi-pim`) and the learned correction (ILC,
//! `Command::LearnTrack`, on top of the best of the others) on a circle at 2 Hz and sines at
//! 2, 10 and 20 Hz of [`AMPLITUDE_UM`] around the workspace centre ([`SPECS`]), on the default
//! simulated stage and on two others ([`plants`]: another hysteresis shape, another
//! resonance) — each compensator trained, calibrated or identified on the plant it runs on.
//!
//! Each compensator gets one stage (calibrated; `pi-nn` right after its training, `pi-pim`
//! after its sweep and fit), which runs the trajectories in turn with the experiment's runner
//! ([`track`]): max and RMS of every tick's reference − encoder position over the measured
//! periods (the stage's `TrackDone`), and the error over the last measured period for the
//! figures. The learned correction learns `learn_cycles` periods per trajectory
//! (`LearnTrack` with `learn`), then runs as measured with the correction applied unchanged
//! (`LearnTrack` without). A run that faults or is refused is kept with its message.
//!
//! Owns: the plan ([`Plan`], [`Spec`], [`Entry`]), the runs ([`run`]), the table
//! ([`markdown`]) and the figures ([`figures`]).

use super::*;
use crate::figure::{Figure, Panel, Series};
use pas_core::compensator::Compensator;
use pas_core::shaper::ModeParams;
use pas_core::stage::{Command, Trajectory};
use pas_core::state_nn::PrefitConfig;
use pas_core::Axes;
use pas_plant::sim::SimConfig;
use std::fmt::Write as _;

/// Amplitude of every trajectory (the circle's radius, each sine axis's amplitude), µm.
pub const AMPLITUDE_UM: f64 = 5.0;

/// Measured time per trajectory, s: the number of measured periods is this times the
/// frequency (3 at 2 Hz, 30 at 20 Hz).
pub const MEASURE_S: f64 = 1.5;

/// Time the stage runs after a fault's reset before the next run, s (as the scans do).
const RECOVER_S: f64 = 2.0;

/// Resets [`recover`] tries.
const RECOVER_TRIES: usize = 3;

/// Figure size of one trajectory's comparison (x and y side by side), px.
const FIGURE_PX: (u32, u32) = (1200, 500);

/// A trajectory shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shape {
    /// x = c + A cos θ, y = c + A sin θ.
    Circle,
    /// Both axes c + A sin θ, in phase.
    Sine,
}

/// One trajectory of the comparison.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spec {
    /// Its shape.
    pub shape: Shape,
    /// Frequency, Hz.
    pub freq_hz: f64,
    /// Periods the learned correction learns before it is measured.
    pub learn_cycles: u32,
}

/// The trajectories: circle 2 Hz and sine 2, 10 and 20 Hz; the learned correction
/// learns 20 periods at 2 Hz and 50 at 10 and 20 Hz (the goals: within 20 on the
/// circle, within 50 at 20 Hz).
pub const SPECS: [Spec; 4] = [
    Spec {
        shape: Shape::Circle,
        freq_hz: 2.0,
        learn_cycles: 20,
    },
    Spec {
        shape: Shape::Sine,
        freq_hz: 2.0,
        learn_cycles: 20,
    },
    Spec {
        shape: Shape::Sine,
        freq_hz: 10.0,
        learn_cycles: 50,
    },
    Spec {
        shape: Shape::Sine,
        freq_hz: 20.0,
        learn_cycles: 50,
    },
];

impl Spec {
    /// "circle 2 Hz".
    pub fn label(&self) -> String {
        let shape = match self.shape {
            Shape::Circle => "circle",
            Shape::Sine => "sine",
        };
        format!("{shape} {} Hz", self.freq_hz)
    }

    /// A file-name part: "circle_2_hz".
    pub fn slug(&self) -> String {
        self.label().replace(' ', "_").to_lowercase()
    }

    /// Measured periods for `measure_s` of measuring (at least one).
    pub fn measured_cycles(&self, measure_s: f64) -> f64 {
        (measure_s * self.freq_hz).round().max(1.0)
    }

    /// The trajectory around `centre` with `cycles` measured periods.
    pub fn trajectory(&self, centre: Axes<f64>, cycles: f64) -> Trajectory {
        match self.shape {
            Shape::Circle => Trajectory::Circle {
                radius_um: AMPLITUDE_UM,
                freq_hz: self.freq_hz,
                center_um: centre,
                cycles,
            },
            Shape::Sine => Trajectory::Sine {
                amplitude_um: [AMPLITUDE_UM; 2],
                freq_hz: self.freq_hz,
                center_um: centre,
                phase_rad: [0.0; 2],
                cycles,
            },
        }
    }
}

/// A compensator of the table (a row).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Entry {
    /// PI alone.
    Pi,
    /// PI + LFFC after `calibrate`.
    PiLffc,
    /// The paper's NN (two 2-input nets), trained online.
    PiNn,
    /// The state NN: fitted to the identified model's inverse, then trained online.
    StateNn,
    /// PI + the identified inverse hysteresis model.
    PiPim,
    /// A learned correction (ILC) on top of the best of the others.
    Learned,
}

/// Every row, in the table's order.
pub const ENTRIES: [Entry; 6] = [
    Entry::Pi,
    Entry::PiLffc,
    Entry::PiNn,
    Entry::StateNn,
    Entry::PiPim,
    Entry::Learned,
];

impl Entry {
    /// The row's name.
    pub fn label(self) -> &'static str {
        match self {
            Entry::Pi => "pi",
            Entry::PiLffc => "pi-lffc",
            Entry::PiNn => "pi-nn (paper, two NNs)",
            Entry::StateNn => "pi-nn, state NN",
            Entry::PiPim => "pi-pim",
            Entry::Learned => "learned correction",
        }
    }

    /// The stage's mode of a compensator other than the learned correction.
    fn mode(self) -> Mode {
        match self {
            Entry::Pi => Mode::Pi,
            Entry::PiLffc => Mode::PiLffc,
            Entry::PiNn | Entry::StateNn => Mode::PiNn,
            Entry::PiPim => Mode::PiPim,
            Entry::Learned => unreachable!("the learned correction runs in its base's mode"),
        }
    }
}

/// The figures of one run.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// Max |error| per axis over the measured periods, µm.
    pub max_error_um: Axes<f64>,
    /// RMS error per axis over the measured periods, µm.
    pub rms_error_um: Axes<f64>,
    /// (t s from the start of the last measured period, e_x, e_y) over that period.
    pub cycle: Vec<(f64, f64, f64)>,
}

/// One compensator's runs on one plant.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// The compensator.
    pub entry: Entry,
    /// What it was trained, calibrated or identified with ("—": nothing).
    pub training: String,
    /// The compensator the learned correction runs on.
    pub base: Option<Entry>,
    /// Per trajectory of the table (its `specs`, in order): the figures, or why there are
    /// none.
    pub runs: Vec<Result<Outcome, String>>,
}

/// A simulated plant of the comparison.
#[derive(Debug, Clone)]
pub struct Plant {
    /// Short name.
    pub name: &'static str,
    /// How it differs from the default stage.
    pub about: &'static str,
    /// The simulator's configuration.
    pub sim: SimConfig,
}

/// The default stage; one with a narrower, smoother hysteresis; one with a lower, less
/// damped resonance.
pub fn plants() -> Vec<Plant> {
    let mut smooth = SimConfig::default();
    for axis in [&mut smooth.x, &mut smooth.y] {
        // The components of `x_axis_hysteresis`, in order: the steep switch-up band, narrow
        // loops, wide loops, the reversible part.
        let c = &mut axis.hysteresis.components;
        c[0].scale_v *= 4.0;
        c[0].center_v -= 16.0;
        c[1].weight *= 3.0;
        c[2].width_min_v *= 0.75;
        c[2].width_max_v *= 0.75;
        c[3].weight *= 4.0;
    }
    let mut soft = SimConfig::default();
    for axis in [&mut soft.x, &mut soft.y] {
        axis.mechanics.natural_frequency_hz = 400.0;
        axis.mechanics.damping_ratio = 0.02;
    }
    vec![
        Plant {
            name: "default stage",
            about: "the calibrated simulator of the rest of this report",
            sim: SimConfig::default(),
        },
        Plant {
            name: "other hysteresis",
            about: "both axes' Preisach density reshaped: the steep switch-up band 4× wider \
                    and 16 V lower, 3× the narrow loops, the wide loops 25 % narrower, 4× the \
                    reversible part (a smoother, narrower loop)",
            sim: smooth,
        },
        Plant {
            name: "other resonance",
            about: "both axes' flexure mode at 400 Hz, ζ 0.02 (default 600 / 640 Hz, ζ 0.05 / \
                    0.045); the stage's shaping modes set to match, which puts the notch on the \
                    servo output (a mode damped below ζ 0.03)",
            sim: soft,
        },
    ]
}

/// Which plants `experiment` compares on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Scope {
    /// No comparison.
    Off,
    /// The default stage only.
    Default,
    /// The default stage and the two others.
    All,
}

/// What the comparison runs.
#[derive(Debug, Clone)]
pub struct Plan {
    /// The trajectories.
    pub specs: Vec<Spec>,
    /// The plants.
    pub plants: Vec<Plant>,
    /// Online training budget of both NNs, s of simulated time.
    pub train_s: f64,
    /// Measured time per trajectory, s ([`MEASURE_S`]).
    pub measure_s: f64,
    /// The state NN's first fit to the model.
    pub prefit: PrefitConfig,
}

impl Plan {
    /// The experiment's plan for `scope` (empty for `Off`).
    pub fn new(scope: Scope, train_s: f64) -> Plan {
        let mut plants = plants();
        match scope {
            Scope::Off => plants.clear(),
            Scope::Default => plants.truncate(1),
            Scope::All => {}
        }
        Plan {
            specs: SPECS.to_vec(),
            plants,
            train_s,
            measure_s: MEASURE_S,
            prefit: PrefitConfig::default(),
        }
    }
}

/// One plant's table.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    /// The plant's name.
    pub plant: String,
    /// How it differs from the default stage.
    pub about: String,
    /// The trajectories (the columns).
    pub specs: Vec<Spec>,
    /// The compensators run (the rows; one missing from it was not run).
    pub rows: Vec<Row>,
}

impl Table {
    fn row(&self, e: Entry) -> Option<&Row> {
        self.rows.iter().find(|r| r.entry == e)
    }
}

/// The stage's configuration for a plant: `cfg` with the shaping modes of the plant's
/// flexures (what `identify` would find).
pub fn stage_config(cfg: &StageConfig, sim: &SimConfig) -> StageConfig {
    let mut c = cfg.clone();
    for (axis, p) in [&sim.x, &sim.y].into_iter().enumerate() {
        c.shaping.mode[axis] = ModeParams {
            frequency_hz: p.mechanics.natural_frequency_hz,
            damping_ratio: p.mechanics.damping_ratio,
        };
    }
    c
}

/// Runs `cmd` (a `Track` or `LearnTrack`) in `mode`; a refusal or a fault is the message
/// (the stage is reset for the next run).
fn run_one(b: &mut Bench, cfg: &StageConfig, mode: Mode, cmd: Command) -> Result<Outcome, String> {
    match track(b, cfg, mode, cmd) {
        Ok(c) => {
            let freq_hz = match cmd {
                Command::Track(t) | Command::LearnTrack { traj: t, .. } => t.freq_hz(),
                _ => unreachable!(),
            };
            let from = c.measured_s.1 - 1.0 / freq_hz;
            let cycle = c
                .error
                .iter()
                .filter(|e| e.0 >= from && e.0 < c.measured_s.1)
                .map(|&(t, x, y)| (t - from, x, y))
                .collect();
            Ok(Outcome {
                max_error_um: c.max_error_um,
                rms_error_um: c.rms_error_um,
                cycle,
            })
        }
        Err(e) => {
            recover(b);
            Err(format!("{e:#}"))
        }
    }
}

/// Clears a latched fault for the next run: reset and run [`RECOVER_S`], again while the
/// fault comes back (an encoder that lost its reading fails the first read after the reset
/// too), at most [`RECOVER_TRIES`] times.
pub fn recover(b: &mut Bench) {
    for _ in 0..RECOVER_TRIES {
        if b.stage().status().fault.is_none() {
            return;
        }
        let _ = b.try_apply(Command::Reset);
        b.run_for(RECOVER_S, |_| {});
    }
}

/// The trained stage and what its training took; a fault that ended the training is said
/// and cleared (the NN keeps what it learned until then).
fn after_training(t: TrainRun, mut training: String) -> Result<(Bench, String)> {
    if t.reason != "Budget" {
        let _ = write!(training, " (stopped: {})", t.reason.to_lowercase());
    }
    let mut b = t.bench;
    if let Some(f) = b.stage().status().fault {
        let _ = write!(training, ", ended by a fault ({f})");
        recover(&mut b);
    }
    Ok((b, training))
}

/// The mean of the two axes' max errors of `o` (the ranking's measure).
fn mean_max(o: &Outcome) -> f64 {
    0.5 * (o.max_error_um[0] + o.max_error_um[1])
}

/// Every plant of `plan` in turn.
pub fn run(
    cfg: &StageConfig,
    plan: &Plan,
    seed: u64,
    progress: &mut impl FnMut(&str),
) -> Result<Vec<Table>> {
    plan.plants
        .iter()
        .map(|p| run_plant(cfg, p, plan, seed, progress).with_context(|| p.name))
        .collect()
}

/// The table of one plant: each compensator prepared on its own stage, then the
/// trajectories in turn; then the learned correction on the stage of the compensator with
/// the lowest max error on the first trajectory.
pub fn run_plant(
    cfg: &StageConfig,
    plant: &Plant,
    plan: &Plan,
    seed: u64,
    progress: &mut impl FnMut(&str),
) -> Result<Table> {
    let cfg = stage_config(cfg, &plant.sim);
    let c = centre(&cfg);
    let measured: Vec<Trajectory> = plan
        .specs
        .iter()
        .map(|s| s.trajectory(c, s.measured_cycles(plan.measure_s)))
        .collect();
    let with_variant = |variant| {
        let mut c = cfg.clone();
        c.nn.variant = variant;
        c
    };
    let mut benches: Vec<(Entry, Bench)> = Vec::new();
    let mut rows = Vec::new();
    for entry in ENTRIES {
        let (bench, training) = match entry {
            Entry::Learned => continue,
            Entry::Pi => (
                Bench::calibrated_on(&cfg, &plant.sim, seed)?,
                "—".to_string(),
            ),
            Entry::PiLffc => {
                let b = Bench::calibrated_on(&cfg, &plant.sim, seed)?;
                let t = format!("calibrate ({:.1} s)", b.t_s());
                (b, t)
            }
            Entry::PiNn => {
                let two = with_variant(NnVariant::Two);
                let b = Bench::calibrated_on(&two, &plant.sim, seed)?;
                let t = train_bench(b, NnVariant::Two, plan.train_s).context("pi-nn training")?;
                let s = format!("{:.0} s online", t.elapsed_s);
                after_training(t, s)?
            }
            Entry::StateNn => {
                let state = with_variant(NnVariant::State);
                let mut b = Bench::calibrated_on(&state, &plant.sim, seed)?;
                let fit = pim::sweep_and_fit(&mut b).context("state NN: sweep")?;
                let model = *b.stage().hysteresis().context("state NN: no model")?;
                let mut comp: Compensator = b.stage().compensator().clone();
                let lffc = b.stage().status().lffc;
                pas_core::state_nn::prefit(
                    &mut comp,
                    &model,
                    &lffc,
                    &state.workspace,
                    &plan.prefit,
                    seed,
                )
                .context("state NN: the first fit")?;
                b.load_weights(comp)?;
                let t =
                    train_bench(b, NnVariant::State, plan.train_s).context("state NN training")?;
                let s = format!(
                    "sweep {:.1} s + fit to the model + {:.0} s online",
                    fit.sweep_s, t.elapsed_s
                );
                after_training(t, s)?
            }
            Entry::PiPim => {
                let mut b = Bench::calibrated_on(&cfg, &plant.sim, seed)?;
                let fit = pim::sweep_and_fit(&mut b).context("pi-pim: sweep")?;
                (b, format!("sweep {:.1} s", fit.sweep_s))
            }
        };
        let mut bench = bench;
        let runs: Vec<_> = measured
            .iter()
            .zip(&plan.specs)
            .map(|(traj, spec)| {
                let o = run_one(&mut bench, &cfg, entry.mode(), Command::Track(*traj));
                progress(&report_line(plant, entry, spec, &o));
                o
            })
            .collect();
        benches.push((entry, bench));
        rows.push(Row {
            entry,
            training,
            base: None,
            runs,
        });
    }
    // The learned correction on the best of the others on the first trajectory.
    let best = rows
        .iter()
        .filter_map(|r| Some((r.entry, mean_max(r.runs.first()?.as_ref().ok()?))))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(e, _)| e);
    if let Some(base) = best {
        let b = &mut benches.iter_mut().find(|(e, _)| *e == base).unwrap().1;
        let mode = base.mode();
        let runs: Vec<_> = measured
            .iter()
            .zip(&plan.specs)
            .map(|(traj, spec)| {
                let learn = Command::LearnTrack {
                    traj: spec.trajectory(c, f64::from(spec.learn_cycles)),
                    learn: true,
                };
                let o = run_one(b, &cfg, mode, learn).and_then(|_| {
                    run_one(
                        b,
                        &cfg,
                        mode,
                        Command::LearnTrack {
                            traj: *traj,
                            learn: false,
                        },
                    )
                });
                progress(&report_line(plant, Entry::Learned, spec, &o));
                o
            })
            .collect();
        let cycles: Vec<String> = plan
            .specs
            .iter()
            .map(|s| s.learn_cycles.to_string())
            .collect();
        rows.push(Row {
            entry: Entry::Learned,
            training: format!(
                "{} periods learned (per trajectory, in the columns' order) on {}",
                cycles.join(" / "),
                base.label()
            ),
            base: Some(base),
            runs,
        });
    }
    Ok(Table {
        plant: plant.name.to_string(),
        about: plant.about.to_string(),
        specs: plan.specs.clone(),
        rows,
    })
}

fn report_line(plant: &Plant, e: Entry, spec: &Spec, o: &Result<Outcome, String>) -> String {
    match o {
        Ok(o) => format!(
            "compare, {}: {} on {}: max {:.3} / {:.3} µm, RMS {:.3} / {:.3} µm",
            plant.name,
            e.label(),
            spec.label(),
            o.max_error_um[0],
            o.max_error_um[1],
            o.rms_error_um[0],
            o.rms_error_um[1]
        ),
        Err(m) => format!(
            "compare, {}: {} on {}: {m}",
            plant.name,
            e.label(),
            spec.label()
        ),
    }
}

/// A cell pair "x / y" with three decimals.
fn pair(v: Axes<f64>) -> String {
    format!("{:.3} / {:.3}", v[0], v[1])
}

/// The compensators in order of their mean max error on `spec_ix` (those that ran).
fn ranking(t: &Table, spec_ix: usize) -> Vec<(Entry, f64)> {
    let mut v: Vec<(Entry, f64)> = t
        .rows
        .iter()
        .filter_map(|r| Some((r.entry, mean_max(r.runs.get(spec_ix)?.as_ref().ok()?))))
        .collect();
    v.sort_by(|a, b| a.1.total_cmp(&b.1));
    v
}

/// The pairs of compensators ranked in both `there` and `here` whose order `here` reverses:
/// (ahead here, ahead there).
fn swaps(there: &[Entry], here: &[Entry]) -> Vec<(Entry, Entry)> {
    let pos = |v: &[Entry], e: Entry| v.iter().position(|&x| x == e);
    let mut out = Vec::new();
    for (i, &a) in here.iter().enumerate() {
        for &b in &here[i + 1..] {
            if let (Some(pa), Some(pb)) = (pos(there, a), pos(there, b)) {
                if pb < pa {
                    out.push((a, b));
                }
            }
        }
    }
    out
}

/// The comparison's file name of a trajectory's figure.
pub fn figure_file(spec: &Spec) -> String {
    format!("compare_{}.png", spec.slug())
}

/// The section of `results.md`: one table per plant, the ranking per trajectory (and
/// whether it is the first plant's), the first plant's figures.
pub fn markdown(tables: &[Table], figures_rel: &str) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "## Compensators compared — circle and sines of {AMPLITUDE_UM} µm at 2–20 Hz\n"
    );
    let Some(first) = tables.first() else {
        let _ = writeln!(s, "Not run (`experiment --compare off`).\n");
        return s;
    };
    let _ = writeln!(
        s,
        "Every trajectory is centred in the workspace with {AMPLITUDE_UM} µm amplitude (the \
         circle's radius; the sines move both axes in phase), measured over {MEASURE_S} s \
         after the trajectory's lead-in (3 periods at 2 Hz, 30 at 20 Hz): max and RMS of \
         every tick's reference − encoder position, x / y, µm. Each compensator runs on its \
         own stage, calibrated on its plant, the trajectories in turn: `pi-nn` right after its \
         online training (`train`, two NNs), the state NN (`train --variant state`) after the \
         hysteresis sweep, its first fit to the identified model's inverse and its online \
         training, `pi-pim` after the sweep and fit of `calibrate --hysteresis`. The learned \
         correction (`track ... --learn N`) runs on the stage of the compensator with the \
         lowest max error on the circle (named in its row), learns N periods of each \
         trajectory, then runs it measured with the learned correction applied unchanged. \
         Training times are plant time. A run that faulted or was refused shows its message \
         under the table; a compensator that was not run is marked so.\n"
    );
    for (k, t) in tables.iter().enumerate() {
        let _ = writeln!(s, "### {}: {}\n", t.plant, t.about);
        let mut head = String::from("| compensator | training |");
        let mut rule = String::from("| --- | --- |");
        for spec in &t.specs {
            let l = spec.label();
            let _ = write!(head, " {l} max x / y [µm] | {l} RMS x / y [µm] |");
            rule.push_str(" --- | --- |");
        }
        let _ = writeln!(s, "{head}\n{rule}");
        let mut failures = Vec::new();
        for e in ENTRIES {
            let Some(r) = t.row(e) else {
                let _ = writeln!(
                    s,
                    "| {} | not run |{}",
                    e.label(),
                    " — | — |".repeat(t.specs.len())
                );
                continue;
            };
            let mut line = format!("| {} | {} |", e.label(), r.training);
            for (i, spec) in t.specs.iter().enumerate() {
                match r.runs.get(i) {
                    Some(Ok(o)) => {
                        let _ = write!(
                            line,
                            " {} | {} |",
                            pair(o.max_error_um),
                            pair(o.rms_error_um)
                        );
                    }
                    Some(Err(m)) => {
                        line.push_str(" did not finish | — |");
                        failures.push(format!("{}, {}: {m}", e.label(), spec.label()));
                    }
                    None => line.push_str(" — | — |"),
                }
            }
            let _ = writeln!(s, "{line}");
        }
        for f in &failures {
            let _ = writeln!(s, "\n- {f}");
        }
        let _ = writeln!(
            s,
            "\nRanking by max error (mean of x and y, µm), best first{}:\n",
            if k == 0 {
                ""
            } else {
                "; whether the order of the compensators ranked on both is the first table's"
            }
        );
        let mut kept = 0;
        for (i, spec) in t.specs.iter().enumerate() {
            let order = ranking(t, i);
            let text: Vec<String> = order
                .iter()
                .map(|(e, m)| format!("{} {m:.3}", e.label()))
                .collect();
            let same = if k == 0 {
                String::new()
            } else {
                let here: Vec<Entry> = order.iter().map(|x| x.0).collect();
                let there: Vec<Entry> = ranking(first, i).iter().map(|x| x.0).collect();
                let swapped = swaps(&there, &here);
                if swapped.is_empty() {
                    kept += 1;
                    format!(" (same as the {})", first.plant)
                } else {
                    let pairs: Vec<String> = swapped
                        .iter()
                        .map(|(a, b)| format!("{} ahead of {}", a.label(), b.label()))
                        .collect();
                    format!(" (differs from the {}: {})", first.plant, pairs.join(", "))
                }
            };
            let _ = writeln!(s, "- {}: {}{same}", spec.label(), text.join(" < "));
        }
        if k > 0 {
            let _ = writeln!(
                s,
                "\nOn the {} the ranking is the {}'s on {kept} of {} trajectories.",
                t.plant,
                first.plant,
                t.specs.len()
            );
        }
        s.push('\n');
    }
    let _ = writeln!(
        s,
        "The error over the last measured period of each trajectory on the {}, every \
         compensator:\n",
        first.plant
    );
    for spec in &first.specs {
        let _ = writeln!(
            s,
            "![{}]({figures_rel}/{})",
            spec.label(),
            figure_file(spec)
        );
    }
    s
}

/// The first table's figures: per trajectory the error over its last measured period, x
/// and y, every compensator that ran it. (file name, figure, size).
pub fn figures(tables: &[Table]) -> Vec<(String, Figure, (u32, u32))> {
    let Some(t) = tables.first() else {
        return Vec::new();
    };
    t.specs
        .iter()
        .enumerate()
        .map(|(i, spec)| {
            let panels = ["x", "y"]
                .iter()
                .enumerate()
                .map(|(axis, name)| Panel {
                    title: format!("error {name}"),
                    note: format!(
                        "legend: max |error| and RMS over the {} measured periods",
                        spec.measured_cycles(MEASURE_S)
                    ),
                    x_label: "t from the start of the last measured period [ms]".into(),
                    y_label: "reference − position [µm]".into(),
                    series: t
                        .rows
                        .iter()
                        .filter_map(|r| {
                            let o = r.runs.get(i)?.as_ref().ok()?;
                            Some(Series::new(
                                format!(
                                    "{}: max {:.3}, RMS {:.3} µm",
                                    r.entry.label(),
                                    o.max_error_um[axis],
                                    o.rms_error_um[axis]
                                ),
                                o.cycle
                                    .iter()
                                    .map(|&(t, ex, ey)| (1e3 * t, [ex, ey][axis]))
                                    .collect(),
                            ))
                        })
                        .collect(),
                    ..Panel::default()
                })
                .collect();
            let fig = Figure {
                title: format!(
                    "{} ({AMPLITUDE_UM} µm), {}: tracking error over one period",
                    spec.label(),
                    t.plant
                ),
                cols: 2,
                panels,
            };
            (figure_file(spec), fig, FIGURE_PX)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outcome(max: f64, rms: f64) -> Outcome {
        Outcome {
            max_error_um: [max, max + 0.1],
            rms_error_um: [rms, rms + 0.01],
            cycle: vec![(0.0, max, -max), (0.25, -max, max)],
        }
    }

    fn synthetic(plant: &str, pi_max: f64) -> Table {
        let specs = vec![SPECS[0], SPECS[3]];
        let row = |entry, training: &str, runs| Row {
            entry,
            training: training.into(),
            base: None,
            runs,
        };
        Table {
            plant: plant.into(),
            about: "synthetic".into(),
            specs,
            rows: vec![
                row(
                    Entry::Pi,
                    "—",
                    vec![Ok(outcome(pi_max, 1.0)), Ok(outcome(2.0, 0.5))],
                ),
                row(
                    Entry::PiLffc,
                    "calibrate (3.0 s)",
                    vec![
                        Ok(outcome(1.5, 0.75)),
                        Err("fault encoder_read in pi-lffc".into()),
                    ],
                ),
                row(
                    Entry::PiPim,
                    "sweep 12.0 s",
                    vec![Ok(outcome(0.5, 0.25)), Ok(outcome(1.0, 0.125))],
                ),
            ],
        }
    }

    #[test]
    fn the_table_has_a_row_per_compensator_and_a_cell_pair_per_trajectory() {
        let md = markdown(
            &[synthetic("plant A", 3.0), synthetic("plant B", 1.0)],
            "figs",
        );
        let rows =
            |prefix: &str| -> Vec<&str> { md.lines().filter(|l| l.starts_with(prefix)).collect() };
        // Two tables, each with its header: compensator, training, then max and RMS of
        // each trajectory.
        let heads = rows("| compensator |");
        assert_eq!(heads.len(), 2, "{md}");
        assert_eq!(
            heads[0],
            "| compensator | training | circle 2 Hz max x / y [µm] | circle 2 Hz RMS x / y [µm] \
             | sine 20 Hz max x / y [µm] | sine 20 Hz RMS x / y [µm] |"
        );
        // Every row has as many cells as the header.
        let cells = |l: &str| l.matches('|').count();
        for l in md.lines().filter(|l| l.starts_with("| ")) {
            assert_eq!(cells(l), cells(heads[0]), "{l}");
        }
        // Measured cells: max x / y then RMS x / y, per trajectory in order.
        assert_eq!(
            rows("| pi |")[0],
            "| pi | — | 3.000 / 3.100 | 1.000 / 1.010 | 2.000 / 2.100 | 0.500 / 0.510 |"
        );
        // A run that did not finish: its cell says so and its message is under the table.
        assert_eq!(
            rows("| pi-lffc |")[0],
            "| pi-lffc | calibrate (3.0 s) | 1.500 / 1.600 | 0.750 / 0.760 | did not finish | — |"
        );
        assert!(
            md.contains("\n- pi-lffc, sine 20 Hz: fault encoder_read in pi-lffc\n"),
            "{md}"
        );
        // Compensators that were not run are rows that say so, in every table.
        for e in [Entry::PiNn, Entry::StateNn, Entry::Learned] {
            let r = rows(&format!("| {} |", e.label()));
            assert_eq!(r.len(), 2, "{e:?}");
            assert_eq!(r[0], format!("| {} | not run | — | — | — | — |", e.label()));
        }
        // The ranking by the mean max error; the second plant's differs on the circle
        // (pi 1.05 beats pi-lffc 1.55) and not at 20 Hz (pi-lffc did not run it).
        assert!(
            md.contains("- circle 2 Hz: pi-pim 0.550 < pi-lffc 1.550 < pi 3.050\n"),
            "{md}"
        );
        assert!(
            md.contains(
                "- circle 2 Hz: pi-pim 0.550 < pi 1.050 < pi-lffc 1.550 (differs from the \
                 plant A: pi ahead of pi-lffc)\n"
            ),
            "{md}"
        );
        assert!(
            md.contains("- sine 20 Hz: pi-pim 1.050 < pi 2.050 (same as the plant A)\n"),
            "{md}"
        );
        assert!(
            md.contains("\nOn the plant B the ranking is the plant A's on 1 of 2 trajectories.\n"),
            "{md}"
        );
        assert_eq!(md.matches("the ranking is the").count(), 1, "{md}");
        // The first plant's figures are linked, one per trajectory.
        assert!(
            md.contains("![circle 2 Hz](figs/compare_circle_2_hz.png)"),
            "{md}"
        );
        assert!(
            md.contains("![sine 20 Hz](figs/compare_sine_20_hz.png)"),
            "{md}"
        );
        let figs = figures(&[synthetic("plant A", 3.0)]);
        assert_eq!(figs.len(), 2);
        assert_eq!(figs[0].0, "compare_circle_2_hz.png");
        // Per axis a series per compensator that ran the trajectory.
        assert_eq!(figs[1].1.panels[1].series.len(), 2);
        // With no tables the section says it was not run.
        assert!(markdown(&[], "figs").contains("Not run"));
    }

    #[test]
    fn every_compensator_tracks_and_learning_beats_its_base() {
        // One short trajectory, a short training and a short first fit: a smoke run of the
        // whole comparison on the default stage.
        let plan = Plan {
            specs: vec![Spec {
                shape: Shape::Sine,
                freq_hz: 10.0,
                learn_cycles: 20,
            }],
            plants: plants().into_iter().take(1).collect(),
            train_s: 5.0,
            measure_s: 0.3,
            prefit: PrefitConfig {
                steps: 60_000,
                ..PrefitConfig::default()
            },
        };
        let tables = run(&StageConfig::default(), &plan, 3, &mut |_| {}).unwrap();
        let t = &tables[0];
        assert_eq!(
            t.rows.iter().map(|r| r.entry).collect::<Vec<_>>(),
            ENTRIES.to_vec()
        );
        for r in &t.rows {
            let o = r.runs[0]
                .as_ref()
                .unwrap_or_else(|e| panic!("{:?}: {e}", r.entry));
            for v in o.max_error_um.iter().chain(&o.rms_error_um) {
                assert!(
                    v.is_finite() && *v > 0.0,
                    "{:?}: max {:?}, RMS {:?}",
                    r.entry,
                    o.max_error_um,
                    o.rms_error_um
                );
            }
            assert!(o.rms_error_um[0] <= o.max_error_um[0], "{:?}", r.entry);
            // The figure's period: 100 ms at 1 kHz.
            assert!((95..=101).contains(&o.cycle.len()), "{}", o.cycle.len());
        }
        let learned = t.row(Entry::Learned).unwrap();
        let base = t.row(learned.base.unwrap()).unwrap();
        let (l, b) = (
            learned.runs[0].as_ref().unwrap(),
            base.runs[0].as_ref().unwrap(),
        );
        for axis in 0..2 {
            assert!(
                l.rms_error_um[axis] < 0.8 * b.rms_error_um[axis],
                "axis {axis}: learned RMS {:?} vs {:?} {:?}",
                l.rms_error_um,
                base.entry,
                b.rms_error_um
            );
        }
    }
}
