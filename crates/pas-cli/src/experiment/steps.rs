//! The step-response experiment: steps of [`STEP_SIZES_UM`] up and down, low, in the middle
//! and high in the workspace, both axes at once, in `pi`, `pi-lffc` and `pi-nn`, with the
//! moves' input shaping off and on ([`pas_core::shaper::ShapingConfig`]); per step the settle
//! time by the stage's on-target rule (two counts held 10 ms by default) measured from the
//! recorded encoder positions, the overshoot on the simulator's true position and on a 1 ms
//! mean of the encoder, and the duty's range; with the gentle default move profile and with
//! the fast one derived from the stage, alone and under the PI in µm through the hysteresis
//! model ([`Profile`]). This module owns the runs ([`steps`]),
//! their summary table and their figure ([`markdown`], [`figure`]).
//!
//! A step that latches a fault (an encoder overspeed: a fast move across the hysteresis
//! ridge) is counted as such; the stage is reset and the run goes on with the next start.
//!
//! Each timed step starts from rest: the stage first moves to the step's start (untimed) and
//! rests [`REST_S`]; the step up is then timed, and the step down back to the start follows
//! it. A step is observed until the stage reports `MoveSettled` (at most [`STEP_MAX_S`]) and
//! [`AFTER_SETTLED_S`] beyond, so that a position leaving the window again after the stage
//! called it settled counts against the settle time. The settle time is the loop time from
//! the tick that applied the move to the tick after the last encoder sample outside the
//! window — the stage's own rule applied to the recording. At the `MoveSettled`, that figure
//! must equal the `settle_s` the stage reported (a run stops with an error otherwise); the
//! table gives the later one when the position left the window again afterwards.

use super::bench::Bench;
use super::RATE_HZ;
use crate::figure::{Figure, Panel, Series};
use anyhow::{bail, Result};
use pas_core::compensator::Compensator;
use pas_core::setpoint::ProfileConfig;
use pas_core::shaper::ShaperKind;
use pas_core::stage::{Command, StageConfig, StageEvent};
use pas_core::{Axes, Mode};
use std::fmt::Write as _;

/// Step sizes, µm.
pub const STEP_SIZES_UM: [f64; 4] = [1.0, 5.0, 10.0, 15.0];

/// Distance of the low and high steps from the workspace's edges, µm.
const EDGE_MARGIN_UM: f64 = 1.5;

/// Rest at the start of a step before it is commanded, s.
pub const REST_S: f64 = 0.05;

/// Longest a step is observed for `MoveSettled`, s (the default profile of the move takes
/// about 1.1 s for 15 µm).
pub const STEP_MAX_S: f64 = 3.0;

/// Observation after `MoveSettled`, s.
pub const AFTER_SETTLED_S: f64 = 0.02;

/// The encoder mean over which the overshoot of the goal is judged, ticks (1 ms).
const MEAN_TICKS: usize = 10;

/// The step drawn in the figure: 10 µm in the middle of the workspace.
const FIGURE_SIZE_UM: f64 = 10.0;

/// The shaping settings compared.
pub const SHAPERS: [ShaperKind; 2] = [ShaperKind::Off, ShaperKind::Zvd];

/// The move profiles compared.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Profile {
    /// The configured (default: gentle) limits.
    Gentle,
    /// Limits derived from the stage ([`ProfileConfig::derived`]): half the encoder's speed,
    /// reached in one driver lag, no final approach.
    Fast,
    /// [`Profile::Fast`] with the model-linearized feedback in every mode (its defaults: no
    /// feedforward in holds and moves, [`pas_core::model_feedback`]) and the notch on both
    /// axes, after the hysteresis sweep and fit (`calibrate --hysteresis`): the guide's
    /// fastest moves.
    FastModelFeedback,
}

impl Profile {
    /// All, in the order of the table.
    pub const ALL: [Profile; 3] = [Profile::Gentle, Profile::Fast, Profile::FastModelFeedback];

    /// The table's name.
    pub fn name(self) -> &'static str {
        match self {
            Profile::Gentle => "gentle",
            Profile::Fast => "fast",
            Profile::FastModelFeedback => "fast, model feedback",
        }
    }
}

/// One axis of one timed step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisStep {
    /// Settle time from the recorded encoder positions, s (`None`: not settled within
    /// [`STEP_MAX_S`]).
    pub settle_s: Option<f64>,
    /// The settle time the stage reported in its `MoveSettled`, s.
    pub stage_settle_s: Option<f64>,
    /// Largest excursion of the true position beyond the target in the direction of the
    /// step, µm (0 if none).
    pub overshoot_true_um: f64,
    /// The same on a 1 ms running mean of the encoder, µm.
    pub overshoot_mean_um: f64,
    /// Smallest and largest duty written during the step.
    pub duty_range: (f64, f64),
}

/// One timed step of both axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// Size, µm.
    pub size_um: f64,
    /// Up (towards larger positions) or down.
    pub up: bool,
    /// Start and target per axis, µm.
    pub from_um: Axes<f64>,
    /// Target per axis, µm.
    pub to_um: Axes<f64>,
    /// Per axis.
    pub axis: Axes<AxisStep>,
    /// Whether the step latched a fault (then nothing else of it counts).
    pub faulted: bool,
}

/// The steps of one mode with one shaping.
#[derive(Debug, Clone)]
pub struct StepRun {
    /// Controller mode.
    pub mode: Mode,
    /// Input shaper of the moves.
    pub shaper: ShaperKind,
    /// Move profile.
    pub profile: Profile,
    /// Every timed step.
    pub steps: Vec<Step>,
    /// X of the figure's step up and step down: (t s from the command, reference, true
    /// position) per tick.
    pub trace: [Vec<(f64, f64, f64)>; 2],
    /// X's target of the figure's step up and step down, µm.
    pub trace_target_um: [f64; 2],
}

/// The step plan: per size, starts low, in the middle and high (both axes alike).
pub fn plan(cfg: &StageConfig) -> Vec<(f64, Axes<f64>)> {
    let ws = cfg.workspace;
    let mut out = Vec::new();
    for size in STEP_SIZES_UM {
        let lo = [0, 1].map(|a| ws.min_um[a] + EDGE_MARGIN_UM);
        let hi = [0, 1].map(|a| ws.max_um[a] - EDGE_MARGIN_UM - size);
        let mid = [0, 1].map(|a| 0.5 * (ws.min_um[a] + ws.max_um[a]) - 0.5 * size);
        for start in [lo, mid, hi] {
            out.push((size, [0, 1].map(|a| start[a].max(ws.min_um[a]))));
        }
    }
    out
}

/// The stage configuration of a run with `shaper` and `profile`.
pub fn config_with(cfg: &StageConfig, shaper: ShaperKind, profile: Profile) -> StageConfig {
    let mut c = cfg.clone();
    c.shaping.shaper = shaper;
    if profile != Profile::Gentle {
        c.profile = ProfileConfig::derived();
    }
    if profile == Profile::FastModelFeedback {
        c.model_feedback.enabled = true;
        c.model_feedback.other_modes = true;
        for n in c.shaping.notch.iter_mut() {
            n.enabled = true;
        }
    }
    c
}

/// Moves to `target_um` and observes the step; `trace` gets X's (t, reference, true
/// position) per tick when given. `None`: the step latched a fault.
fn timed_step(
    b: &mut Bench,
    from_um: Axes<f64>,
    to_um: Axes<f64>,
    mut trace: Option<&mut Vec<(f64, f64, f64)>>,
) -> Result<Option<Axes<AxisStep>>> {
    let window_um = b.stage().settle_rule().map(|r| r.window_um);
    b.apply(Command::Move {
        target_um: [Some(to_um[0]), Some(to_um[1])],
    })?;
    let dt_s = 1.0 / RATE_HZ;
    let max_ticks = (STEP_MAX_S * RATE_HZ).round() as u64;
    let after_ticks = (AFTER_SETTLED_S * RATE_HZ).round() as u64;
    let dir = [0, 1].map(|a| (to_um[a] - from_um[a]).signum());
    let mut last_outside: Axes<Option<u64>> = [None; 2];
    let mut over_true = [0.0f64; 2];
    let mut over_mean = [0.0f64; 2];
    let mut duty_range = [(f64::INFINITY, f64::NEG_INFINITY); 2];
    let mut recent = [[0.0f64; MEAN_TICKS]; 2];
    let mut reported: Option<Axes<f64>> = None;
    let mut end = max_ticks;
    let mut k = 0u64;
    while k < end {
        let t = b.tick();
        let true_um = b.true_position_um();
        for a in 0..2 {
            let enc = t.sample.position_um[a];
            if (enc - to_um[a]).abs() > window_um[a] {
                last_outside[a] = Some(k);
            }
            over_true[a] = over_true[a].max((true_um[a] - to_um[a]) * dir[a]);
            recent[a][k as usize % MEAN_TICKS] = enc;
            if k as usize + 1 >= MEAN_TICKS {
                let mean = recent[a].iter().sum::<f64>() / MEAN_TICKS as f64;
                over_mean[a] = over_mean[a].max((mean - to_um[a]) * dir[a]);
            }
            let d = t.sample.duty[a];
            duty_range[a] = (duty_range[a].0.min(d), duty_range[a].1.max(d));
        }
        if let Some(tr) = trace.as_deref_mut() {
            tr.push((k as f64 * dt_s, t.sample.reference_um[0], true_um[0]));
        }
        if t.sample.fault.is_some() {
            return Ok(None);
        }
        if let Some(StageEvent::MoveSettled { settle_s }) = t.event {
            // The stage's rule on the samples so far must give what the stage reported.
            for a in 0..2 {
                let recorded = last_outside[a].map_or(0.0, |i| (i + 1) as f64 * dt_s);
                if (recorded - settle_s[a]).abs() > 0.5 * dt_s {
                    bail!(
                        "axis {a}: settle time from the samples {recorded} s, the stage's {} s",
                        settle_s[a]
                    );
                }
            }
            reported = Some(settle_s);
            end = k + 1 + after_ticks;
        }
        k += 1;
    }
    let settled = reported.is_some();
    let mut out = [AxisStep {
        settle_s: None,
        stage_settle_s: None,
        overshoot_true_um: 0.0,
        overshoot_mean_um: 0.0,
        duty_range: (0.0, 0.0),
    }; 2];
    for a in 0..2 {
        // Later than the stage's if the position left the window again after the stage
        // called it settled.
        let settle_s = settled.then(|| last_outside[a].map_or(0.0, |i| (i + 1) as f64 * dt_s));
        out[a] = AxisStep {
            settle_s,
            stage_settle_s: reported.map(|r| r[a]),
            overshoot_true_um: over_true[a],
            overshoot_mean_um: over_mean[a],
            duty_range: duty_range[a],
        };
    }
    Ok(Some(out))
}

/// A step that was not measured (a fault, or a start not reached).
const NOT_MEASURED: AxisStep = AxisStep {
    settle_s: None,
    stage_settle_s: None,
    overshoot_true_um: 0.0,
    overshoot_mean_um: 0.0,
    duty_range: (f64::NAN, f64::NAN),
};

/// Back to a working stage after a fault: the safe ramp ends, the fault is cleared.
fn recover(b: &mut Bench) -> Result<()> {
    b.run_for(3.0, |_| {});
    b.apply(Command::Reset)
}

/// Moves (untimed) to a step's start. `None`: there and settled; `Some(faulted)`: not
/// reached within [`STEP_MAX_S`] (after a fault, the stage is recovered).
fn approach(b: &mut Bench, start: Axes<f64>) -> Result<Option<bool>> {
    b.apply(Command::Servo(true))?;
    b.apply(Command::Move {
        target_um: [Some(start[0]), Some(start[1])],
    })?;
    let mut faulted = false;
    let settled = b.run_until(STEP_MAX_S, |t| {
        faulted |= t.sample.fault.is_some();
        faulted || matches!(t.event, Some(StageEvent::MoveSettled { .. }))
    });
    if faulted {
        recover(b)?;
        return Ok(Some(true));
    }
    Ok((!settled).then_some(false))
}

/// Runs every step of [`plan`] in `mode` on `b` (whose configuration sets the shaping and
/// the profile, named by `profile`).
pub fn steps(b: &mut Bench, cfg: &StageConfig, mode: Mode, profile: Profile) -> Result<StepRun> {
    b.apply(Command::SetMode(mode))?;
    b.apply(Command::Servo(true))?;
    let mut steps = Vec::new();
    let mut trace = [Vec::new(), Vec::new()];
    let mut trace_target_um = [f64::NAN; 2];
    let ws = cfg.workspace;
    let mid = 0.5 * (ws.min_um[0] + ws.max_um[0]) - 0.5 * FIGURE_SIZE_UM;
    for (size, start) in plan(cfg) {
        let top = [start[0] + size, start[1] + size];
        if let Some(faulted) = approach(b, start)? {
            // The start was not reached: the step counts as faulted or not settled.
            steps.push(Step {
                size_um: size,
                up: true,
                from_um: start,
                to_um: top,
                axis: [NOT_MEASURED; 2],
                faulted,
            });
            continue;
        }
        b.run_for(REST_S, |_| {});
        let drawn = size == FIGURE_SIZE_UM && (start[0] - mid).abs() < 1e-9;
        for (up, from, to) in [(true, start, top), (false, top, start)] {
            if drawn {
                trace_target_um[usize::from(!up)] = to[0];
            }
            let tr = drawn.then_some(&mut trace[usize::from(!up)]);
            let axis = timed_step(b, from, to, tr)?;
            steps.push(Step {
                size_um: size,
                up,
                from_um: from,
                to_um: to,
                axis: axis.unwrap_or([NOT_MEASURED; 2]),
                faulted: axis.is_none(),
            });
            match axis {
                None => {
                    recover(b)?;
                    break;
                }
                // Not settled: the step down would not start from rest.
                Some(a) if a.iter().any(|a| a.settle_s.is_none()) => break,
                Some(_) => {}
            }
        }
    }
    Ok(StepRun {
        mode,
        shaper: b.stage().config().shaping.shaper,
        profile,
        steps,
        trace,
        trace_target_um,
    })
}

/// Every mode with every shaping in [`SHAPERS`], each on a freshly calibrated bench, with
/// `comp` (a trained compensator) loaded for `pi-nn`.
pub fn run(
    cfg: &StageConfig,
    seed: u64,
    comp: &Compensator,
    mut progress: impl FnMut(&str),
) -> Result<Vec<StepRun>> {
    let mut runs = Vec::new();
    for profile in Profile::ALL {
        for shaper in SHAPERS {
            let c = config_with(cfg, shaper, profile);
            let mut b = Bench::calibrated(&c, seed)?;
            b.load_weights(comp.clone())?;
            if profile == Profile::FastModelFeedback {
                super::pim::sweep_and_fit(&mut b)?;
            }
            for mode in [Mode::Pi, Mode::PiLffc, Mode::PiNn] {
                runs.push(steps(&mut b, &c, mode, profile)?);
                progress(&format!(
                    "steps: {mode}, {} profile, shaping {} done",
                    profile.name(),
                    shaper_name(shaper)
                ));
            }
        }
    }
    Ok(runs)
}

/// The wire name of a shaper kind.
pub fn shaper_name(k: ShaperKind) -> &'static str {
    match k {
        ShaperKind::Off => "off",
        ShaperKind::Zv => "zv",
        ShaperKind::Zvd => "zvd",
        ShaperKind::Ei => "ei",
    }
}

/// Per size and direction: the longest settle time (`None` if a step did not settle), the
/// largest overshoots and the duty's range, over both axes and every start that did not
/// fault, and the number of faulted steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    /// Longest settle time, s.
    pub settle_s: Option<f64>,
    /// Largest overshoot of the true position, µm.
    pub overshoot_true_um: f64,
    /// Largest overshoot of the 1 ms encoder mean, µm.
    pub overshoot_mean_um: f64,
    /// Duty range.
    pub duty_range: (f64, f64),
    /// Steps that latched a fault.
    pub faults: usize,
    /// Steps measured (the others faulted).
    pub measured: usize,
}

/// The summary of the steps of `run` of `size_um` going `up`.
pub fn summarize(run: &StepRun, size_um: f64, up: bool) -> Summary {
    let mut s = Summary {
        settle_s: Some(0.0),
        overshoot_true_um: 0.0,
        overshoot_mean_um: 0.0,
        duty_range: (f64::INFINITY, f64::NEG_INFINITY),
        faults: 0,
        measured: 0,
    };
    for st in run
        .steps
        .iter()
        .filter(|st| st.size_um == size_um && st.up == up)
    {
        if st.faulted {
            s.faults += 1;
            continue;
        }
        s.measured += 1;
        for a in &st.axis {
            s.settle_s = match (s.settle_s, a.settle_s) {
                (Some(x), Some(y)) => Some(x.max(y)),
                _ => None,
            };
            s.overshoot_true_um = s.overshoot_true_um.max(a.overshoot_true_um);
            s.overshoot_mean_um = s.overshoot_mean_um.max(a.overshoot_mean_um);
            s.duty_range = (
                s.duty_range.0.min(a.duty_range.0),
                s.duty_range.1.max(a.duty_range.1),
            );
        }
    }
    s
}

fn ms(v: Option<f64>) -> String {
    v.map_or("not settled".to_string(), |s| format!("{:.1}", s * 1e3))
}

/// A settle time with its unit.
fn ms_unit(v: Option<f64>) -> String {
    v.map_or("not settled".to_string(), |s| format!("{:.1} ms", s * 1e3))
}

/// One direction's cells: settle, true overshoot, mean overshoot (— when every step
/// faulted).
fn cells(u: &Summary) -> [String; 3] {
    if u.measured == 0 {
        return ["—".into(), "—".into(), "—".into()];
    }
    [
        ms(u.settle_s),
        format!("{:.3}", u.overshoot_true_um),
        format!("{:.3}", u.overshoot_mean_um),
    ]
}

/// The modes of the experiment.
const MODES: [Mode; 3] = [Mode::Pi, Mode::PiLffc, Mode::PiNn];

/// The section of `results.md`: the table, the figure's link and what it shows.
pub fn markdown(runs: &[StepRun], resolution_um: f64, trained_s: f64, figures_rel: &str) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "## Step responses: settle time, overshoot and duty\n");
    let _ = writeln!(
        s,
        "Steps of {sizes} µm, up and then back down, starting low ({EDGE_MARGIN_UM} µm from \
         the workspace's lower edge), in the middle and high ({EDGE_MARGIN_UM} µm below the \
         upper edge), both axes at once, each from rest; `pi`, `pi-lffc` and `pi-nn` (the NN \
         trained {trained_s:.0} s, two NNs) with the same PI gains; with the gentle default \
         move profile and with the fast one derived from the stage \
         (`stage.profile.derive_from_stage`: half the encoder's speed, reached in one driver \
         lag, no final approach), and with the fast one under the PI in µm through the \
         hysteresis model (`[stage.model_feedback]` on in every mode, no feedforward in the \
         moves, the notch on; after `calibrate --hysteresis`'s sweep and fit: \
         `docs/guide.md`'s fastest moves); with the moves' input shaping off and `zvd`; each \
         combination on a freshly calibrated stage. Settle time: from the command (the tick \
         that applied it) to the entry into ±2 encoder counts ({w} µm) that then held for \
         10 ms, from the encoder — the stage's on-target rule; the longest over both axes and \
         the three starts. Overshoot beyond the target in the direction of the step, on the \
         simulator's true position and on a 1 ms mean of the encoder (the goal: within one \
         count, {resolution_um} µm). Duty: the range written. Faults: steps (of 3) that \
         latched a fault (an encoder overspeed), left out of the other columns.\n",
        sizes = STEP_SIZES_UM.map(|v| format!("{v}")).join(", "),
        w = 2.0 * resolution_um,
    );
    let _ = writeln!(
        s,
        "| mode | profile | shaping | step [µm] | settle up / down [ms] | overshoot true up / down [µm] | overshoot 1 ms mean up / down [µm] | duty min – max | faults up / down |"
    );
    let _ = writeln!(s, "| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for run in runs {
        for size in STEP_SIZES_UM {
            let (u, d) = (summarize(run, size, true), summarize(run, size, false));
            let (cu, cd) = (cells(&u), cells(&d));
            let (lo, hi) = (
                u.duty_range.0.min(d.duty_range.0),
                u.duty_range.1.max(d.duty_range.1),
            );
            let duty = if lo <= hi {
                format!("{lo:.3} – {hi:.3}")
            } else {
                "—".into()
            };
            let _ = writeln!(
                s,
                "| {} | {} | {} | {size} | {} / {} | {} / {} | {} / {} | {duty} | {} / {} |",
                run.mode,
                run.profile.name(),
                shaper_name(run.shaper),
                cu[0],
                cd[0],
                cu[1],
                cd[1],
                cu[2],
                cd[2],
                u.faults,
                d.faults,
            );
        }
    }
    let _ = writeln!(
        s,
        "\nThe encoder floors the position to its count, so at rest the true position sits \
         between 0 and 1 count (on average half a count) above the reading the servo holds at \
         the target: a true overshoot of up to about one count on the steps up (and none on \
         the steps down) is that offset, not motion past the target.\n"
    );
    for line in verdict(runs, resolution_um) {
        let _ = writeln!(s, "- {line}");
    }
    let _ = writeln!(
        s,
        "\n![Step responses]({figures_rel}/{FIGURE_FILE})\n![Step responses, error]({figures_rel}/{ERROR_FIGURE_FILE})\n"
    );
    s
}

/// The figure's file name.
pub const FIGURE_FILE: &str = "steps_x_10um.png";

/// Per profile and shaping: whether the paper's Figs. 9–10 contrast (PI overshoots, PI + NN
/// does not) appears, judged by one count on the true position, with the figures it rests
/// on; and, per profile, whether shaping changed anything at all.
fn verdict(runs: &[StepRun], resolution_um: f64) -> Vec<String> {
    let mut out = Vec::new();
    for profile in Profile::ALL {
        for shaper in SHAPERS {
            let of = |mode| {
                runs.iter()
                    .filter(move |r| r.mode == mode && r.shaper == shaper && r.profile == profile)
                    .flat_map(|r| r.steps.iter())
            };
            if of(Mode::Pi).next().is_none() {
                continue;
            }
            let worst = |mode| {
                of(mode)
                    .filter(|st| !st.faulted)
                    .flat_map(|st| st.axis.iter().map(|a| a.overshoot_true_um))
                    .fold(0.0f64, f64::max)
            };
            let slowest = |mode| {
                of(mode)
                    .filter(|st| !st.faulted)
                    .flat_map(|st| st.axis.iter().map(|a| a.settle_s.unwrap_or(f64::INFINITY)))
                    .fold(0.0f64, f64::max)
            };
            let faults = |mode| of(mode).filter(|st| st.faulted).count();
            let total = of(Mode::Pi).count();
            let (pi, nn) = (worst(Mode::Pi), worst(Mode::PiNn));
            let contrast = if profile == Profile::FastModelFeedback {
                // The same controller in both modes: no contrast to judge.
                "cannot be judged here"
            } else if pi > resolution_um && nn <= resolution_um {
                "appears"
            } else if nn > resolution_um && pi <= resolution_um {
                "does not appear; the opposite does: PI stays within a count, PI + NN overshoots"
            } else {
                "does not appear"
            };
            let figures: Vec<String> = MODES
                .iter()
                .map(|&m| {
                    format!(
                        "`{m}` overshoot {:.3} µm, slowest {}, {} of {total} steps faulted",
                        worst(m),
                        ms_unit(Some(slowest(m)).filter(|v| v.is_finite())),
                        faults(m)
                    )
                })
                .collect();
            let why = if profile == Profile::FastModelFeedback {
                " (here no mode carries its feedforward in a move: `pi` and `pi-nn` are the \
                 same controller, and differ only by the stage's history)"
            } else {
                ""
            };
            out.push(format!(
                "{} profile, shaping {}: {}. The paper's Figs. 9–10 contrast (PI overshoots by \
                 more than a count, PI + NN does not) {}{why}.",
                profile.name(),
                shaper_name(shaper),
                figures.join("; "),
                contrast,
            ));
        }
        let same = MODES.iter().all(|&mode| {
            let of = |k| {
                runs.iter()
                    .find(|r| r.mode == mode && r.shaper == k && r.profile == profile)
            };
            match (of(ShaperKind::Off), of(ShaperKind::Zvd)) {
                (Some(a), Some(b)) => a.steps == b.steps,
                _ => false,
            }
        });
        if same {
            out.push(format!(
                "{} profile: shaping off and `zvd` gave identical responses in every mode (the \
                 moves did not pass through the input shaper in this build).",
                profile.name()
            ));
        }
    }
    out
}

/// The figure's second file: the error near the target.
pub const ERROR_FIGURE_FILE: &str = "steps_x_10um_error.png";

/// The band the error figure shows, µm (errors beyond it are drawn at its edge).
const ERROR_BAND_UM: f64 = 0.5;

/// The figure: X's 10 µm step up and down in the middle of the workspace, true position
/// against the reference, per shaping and mode, over the slowest of the drawn steps' settle
/// time plus 20 ms; with `error`, the true position's distance beyond the target in the
/// direction of the step (positive: overshoot), clipped to ±[`ERROR_BAND_UM`].
pub fn figure(runs: &[StepRun], error: bool) -> Figure {
    let mut panels = Vec::new();
    for shaper in SHAPERS {
        for (dir, name) in [(0usize, "up"), (1, "down")] {
            // The fast profile when it was run (the gentle one's steps take a second).
            let shown = if runs.iter().any(|r| r.profile == Profile::Fast) {
                Profile::Fast
            } else {
                Profile::Gentle
            };
            let mine: Vec<&StepRun> = runs
                .iter()
                .filter(|r| r.shaper == shaper && r.profile == shown)
                .collect();
            let horizon = mine
                .iter()
                .flat_map(|r| r.steps.iter())
                .filter(|st| st.size_um == FIGURE_SIZE_UM && st.up == (dir == 0))
                .filter_map(|st| st.axis[0].settle_s)
                .fold(0.0f64, f64::max)
                + 0.02;
            let mut series = Vec::new();
            let sign = if dir == 0 { 1.0 } else { -1.0 };
            if error {
                for r in &mine {
                    let to = r.trace_target_um[dir];
                    series.push(Series::new(
                        r.mode.as_str(),
                        r.trace[dir]
                            .iter()
                            .filter(|p| p.0 <= horizon)
                            .map(|&(t, _, p)| {
                                let e = ((p - to) * sign).clamp(-ERROR_BAND_UM, ERROR_BAND_UM);
                                (t * 1e3, e)
                            })
                            .collect(),
                    ));
                }
                panels.push(Panel {
                    title: format!(
                        "10 µm {name}, {} profile, shaping {}",
                        shown.name(),
                        shaper_name(shaper)
                    ),
                    x_label: "t from the command [ms]".into(),
                    y_label: "beyond the target [µm]".into(),
                    series,
                    ..Panel::default()
                });
                continue;
            }
            if let Some(first) = mine.first() {
                series.push(Series::new(
                    "reference",
                    first.trace[dir]
                        .iter()
                        .filter(|p| p.0 <= horizon)
                        .map(|&(t, r, _)| (t * 1e3, r))
                        .collect(),
                ));
            }
            for r in &mine {
                series.push(Series::new(
                    r.mode.as_str(),
                    r.trace[dir]
                        .iter()
                        .filter(|p| p.0 <= horizon)
                        .map(|&(t, _, p)| (t * 1e3, p))
                        .collect(),
                ));
            }
            panels.push(Panel {
                title: format!(
                    "10 µm {name}, {} profile, shaping {}",
                    shown.name(),
                    shaper_name(shaper)
                ),
                x_label: "t from the command [ms]".into(),
                y_label: "x, true position [µm]".into(),
                series,
                ..Panel::default()
            });
        }
    }
    Figure {
        title: if error {
            format!("X beyond its target, true position (clipped to ±{ERROR_BAND_UM} µm)")
        } else {
            "Step responses of X (middle of the workspace)".into()
        },
        cols: 2,
        panels,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_plan_stays_in_the_workspace_and_covers_every_size_three_times() {
        let cfg = StageConfig::default();
        let p = plan(&cfg);
        assert_eq!(p.len(), 3 * STEP_SIZES_UM.len());
        let ws = cfg.workspace;
        for (size, start) in p {
            for (a, s) in start.into_iter().enumerate() {
                assert!(s >= ws.min_um[a] && s + size <= ws.max_um[a]);
            }
        }
    }

    #[test]
    fn steps_measure_what_the_stage_reports() {
        // One run (pi-lffc, shaping as configured): every step settles (and at the
        // `MoveSettled`, the settle time from the samples equals the stage's: checked inside,
        // an error otherwise), never earlier than the stage said, the duty stays in [0, 1].
        let cfg = StageConfig::default();
        let mut b = Bench::calibrated(&cfg, 1).unwrap();
        let run = steps(&mut b, &cfg, Mode::PiLffc, Profile::Gentle).unwrap();
        assert_eq!(run.steps.len(), 2 * plan(&cfg).len());
        for st in &run.steps {
            for a in &st.axis {
                assert!(a.settle_s.is_some(), "{st:?}");
                let (s, r) = (a.settle_s.unwrap(), a.stage_settle_s.unwrap());
                assert!(s >= r - 0.5 / RATE_HZ, "{st:?}");
                assert!(a.duty_range.0 >= 0.0 && a.duty_range.1 <= 1.0, "{st:?}");
            }
        }
        assert!(!run.trace[0].is_empty() && !run.trace[1].is_empty());
    }
}
