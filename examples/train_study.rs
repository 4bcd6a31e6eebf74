//! Training study: does the NN feedforward beat PI and PI + LFFC on the paper's circle?
//!
//! Runs the [`Stage`] against the simulated stage ([`SimPlant`]) in simulated time at 10 kHz
//! (no daemon, no clock), and prints a table of circle-tracking errors (r = 7.5 µm, 2 Hz,
//! centred in the workspace) for `pi`, `pi-lffc` and `pi-nn` after training budgets of 60 s
//! and 300 s of plant time. Every run starts from the same fresh stage: LFFC calibrated on
//! the plant (`Calibrate`, paper section 2), then either tracking, or training
//! (`StartTraining`) followed by tracking.
//!
//! ```text
//! cargo run --release --example train_study [-- OPTIONS]
//!   --budgets 60,300          training budgets, s of plant time
//!   --cycles 3                measured circle revolutions
//!   --seed 1                  seed of the plant and the stage
//!   --paper                   train with the paper's procedure (TrainConfig::paper, no bias)
//!   --set key.path=JSON       override a StageConfig field, e.g. --set nn.learning_rate=4
//!   --trace                   print the worst `pi-nn` sample per axis
//!   --prefit                  before each training: the hysteresis sweep and fit
//!                             (`calibrate --hysteresis`), then the `state` variant's first
//!                             fit to the model's inverse (use with nn.variant="state")
//!   --resonance HZ,ZETA       both axes' flexure mode (and the stage's shaping modes) at HZ
//!                             with damping ZETA (the comparison's other resonance: 400,0.02)
//!   --pim                     also a `pi-pim` row (after its own sweep and fit)
//!   --diag                    with --prefit: the first fit's feedforward along the circle
//!                             through the fitted model, open loop (max position error per
//!                             axis, where, and the duty error there)
//! ```
//!
//! # The state NN within 60 s (issue 11's goal: ≤ −80 % vs `pi`, ≤ 0.82 µm, on both axes)
//! `--prefit --budgets 50 --set nn.variant="state" --seed N`: the sweep (6.2 s of loop time),
//! the first fit (computation) and 50 s online, 56.2 s of loop time in all. Max error x / y,
//! µm (`pi` 4.08–4.14, `pi-lffc` 2.39–2.59 on every seed):
//!
//! | seed | one attempt of the first fit (`PREFIT_RESTARTS=1`) | three, the best kept per axis (default) |
//! | --- | --- | --- |
//! | 1 | 0.556 / 0.645 | 0.642 / 0.534 |
//! | 2 | 0.630 / 0.775 | 0.496 / 0.639 |
//! | 3 | 0.821 / 0.645 | 0.672 / 0.559 |
//! | 4 | 0.563 / 0.541 | 0.613 / 0.605 |
//! | 5 | 0.651 / 0.558 | 0.748 / 0.725 |
//! | 6 | 0.605 / 0.648 | 0.577 / 0.662 |
//! | 7 | 1.054 / 0.510 | 0.614 / 0.556 |
//! | 8 | 0.839 / 0.679 | 0.732 / 0.691 |
//! | 9 | 0.596 / 0.576 | 0.760 / 0.709 |
//! | 10 | 0.571 / 0.494 | 0.571 / 0.601 |
//! | 11 | 0.613 / 0.497 | 0.534 / 0.630 |
//! | 12 | 0.600 / 0.554 | 0.600 / 0.554 |
//! | 13 | 0.493 / 0.664 | 0.530 / 0.562 |
//! | 14 | 0.580 / 0.651 | 0.577 / 0.629 |
//! | 15 | 0.655 / 0.568 | 0.655 / 0.568 |
//! | 16 | 0.600 / 0.572 | 0.605 / 0.527 |
//! | 17 | 0.602 / 0.588 | 0.626 / 0.548 |
//! | 18 | 0.638 / 0.559 | 0.561 / 0.756 |
//! | 19 | 0.588 / 0.793 | 0.585 / 0.495 |
//! | 20 | 0.790 / 0.757 | 0.620 / 0.620 |
//!
//! One attempt: 17 of 20 seeds within 0.82 µm, worst 1.054 (seed 7, whose x fit ended at
//! 0.0198 duty RMS along the circle through the model, twice the others). Three attempts
//! ([`pas_core::state_nn::PrefitConfig::restarts`]): 20 of 20, worst 0.760 µm, median of
//! the worse axis 0.63 µm; `pi-pim` on the same seeds 0.57–0.64 µm.
//! Before the output layer's solve (seeds 1–5): 0.490 / 0.625, 0.480 / 0.982,
//! 0.540 / 0.766, 0.724 / 1.101, 0.774 / 0.664.
//!
//! The table is of the hysteresis fit's 12-step grid. With its 16 steps (the default since,
//! `pas_core::hysteresis::FitConfig`), `--pim` as well, seeds 1–6, max error x / y: the
//! state NN 0.604 / 0.657, 0.585 / 0.695, 0.473 / 0.523, 0.747 / 0.440, 0.456 / 0.717,
//! 0.501 / 0.564 µm (the worse axis 0.52–0.75 µm, against 0.61–0.75 on these seeds with
//! 12); `pi-pim` 0.39–0.48 µm (0.57–0.64 with 12).
//!
//! `TRAIN_STUDY_FAULT_TRACE=1` prints the last 20 ms before a fault, every 4th tick.
//!
//! The functions here ([`Sim`], [`Sim::calibrate`], [`Sim::track_circle`], [`Sim::train`])
//! are the procedure the experiments of `pas-cli experiment` repeat.

use pas_core::compensator::NnConfig;
use pas_core::runner::ClosedLoop;
use pas_core::setpoint::Trajectory;
use pas_core::stage::{Command, Sample, Stage, StageConfig, StageEvent, Tick};
use pas_core::train::{TrainConfig, TrainStopReason};
use pas_core::{Axes, Mode, AXES};
use pas_plant::sim::{SimConfig, SimPlant};
use pas_plant::Plant;
use std::process::ExitCode;

/// Tick period of the study, s (10 kHz, the daemon's default).
pub const PERIOD_S: f64 = 1e-4;
/// The paper's circle (section 4): radius, µm.
pub const CIRCLE_RADIUS_UM: f64 = 7.5;
/// The paper's circle: frequency, Hz.
pub const CIRCLE_FREQ_HZ: f64 = 2.0;

/// Circle-tracking errors per axis, µm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackErrors {
    /// Maximum |reference − position| over the measured revolutions, per axis.
    pub max_um: Axes<f64>,
    /// RMS error, per axis.
    pub rms_um: Axes<f64>,
}

/// How a training ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrainOutcome {
    /// Plant time spent training, s.
    pub elapsed_s: f64,
    /// Why it stopped.
    pub reason: TrainStopReason,
    /// SSE reports (eqs 18–19): first and last, summed over the axes.
    pub first_sse: f64,
    /// Last SSE report, summed over the axes.
    pub last_sse: f64,
    /// Number of SSE reports.
    pub reports: usize,
}

/// A stage closed around a simulated plant by pas-core's closed-loop runner, stepped in
/// simulated time.
pub struct Sim {
    /// The controller and the simulated stage.
    pub lp: ClosedLoop<SimPlant>,
    /// Print the last [`FAULT_TRACE_TICKS`] ticks before a fault.
    pub fault_trace: bool,
}

/// Ticks [`Sim::run_until`] prints before a fault when asked to.
pub const FAULT_TRACE_TICKS: usize = 200;

impl Sim {
    /// A fresh stage and plant.
    pub fn new(stage_cfg: &StageConfig, sim_cfg: &SimConfig, seed: u64) -> Sim {
        let plant = SimPlant::new(sim_cfg, PERIOD_S, seed);
        Sim {
            lp: ClosedLoop::new(Stage::new(stage_cfg, plant.facts(), seed), plant, PERIOD_S),
            fault_trace: std::env::var_os("TRAIN_STUDY_FAULT_TRACE").is_some(),
        }
    }

    /// One tick: read, control, write.
    pub fn tick(&mut self) -> Tick {
        self.lp.tick()
    }

    /// Ticks until `until` returns `Some` for an event, at most `max_s` of plant time;
    /// `each` sees every tick.
    pub fn run_until<T>(
        &mut self,
        max_s: f64,
        mut each: impl FnMut(&Tick),
        mut until: impl FnMut(&StageEvent) -> Option<T>,
    ) -> Option<T> {
        let ticks = (max_s / PERIOD_S).ceil() as u64;
        let mut last = std::collections::VecDeque::with_capacity(FAULT_TRACE_TICKS);
        for _ in 0..ticks {
            let tick = self.tick();
            each(&tick);
            if self.fault_trace {
                if last.len() == FAULT_TRACE_TICKS {
                    last.pop_front();
                }
                last.push_back((tick.sample, self.lp.plant().true_position_um()));
            }
            if let Some(ev) = &tick.event {
                if let Some(t) = until(ev) {
                    return Some(t);
                }
                if let StageEvent::Fault(kind) = ev {
                    eprintln!("fault at t = {:.3} s: {kind:?}", self.lp.plant().time_s());
                    for (s, p) in last.iter().step_by(4) {
                        eprintln!(
                            "  t {:.4} training {} ref {:.3?} enc {:.3?} true {:.3?} duty {:.4?} \
                             lffc {:.4?} nn {:.4?} p {:.4?} i {:.4?}",
                            s.t_s,
                            s.training,
                            s.reference_um,
                            s.position_um,
                            p,
                            s.duty,
                            s.lffc,
                            s.nn,
                            s.p,
                            s.i
                        );
                    }
                }
            }
        }
        None
    }

    /// Applies a command, with its error as a string.
    pub fn command(&mut self, cmd: Command) -> Result<(), String> {
        self.lp.stage_mut().apply(cmd).map_err(|e| format!("{e:?}"))
    }

    /// The hysteresis sweep and fit (`calibrate --hysteresis`), then the `state` variant's
    /// first fit to the model's inverse ([`pas_core::state_nn::prefit`]); prints what each
    /// took.
    pub fn sweep_and_prefit(&mut self, seed: u64, diag: bool) -> Result<(), String> {
        let model = self.sweep_and_fit()?;
        let mut comp = self.lp.stage().compensator().clone();
        let lffc = self.lp.stage().status().lffc;
        let ws = self.lp.stage().config().workspace;
        let wall = std::time::Instant::now();
        let report =
            pas_core::state_nn::prefit(&mut comp, &model, &lffc, &ws, &prefit_config(), seed)
                .ok_or("prefit needs nn.variant = state")?;
        println!(
            "prefit {} steps in {:.2} s wall, RMS {:.4?} duty",
            report.steps,
            wall.elapsed().as_secs_f64(),
            report.rms_duty
        );
        if diag {
            for (axis, c) in feedforward_check(&comp, &model, &lffc, &ws)
                .iter()
                .enumerate()
            {
                println!(
                    "  first fit through the model, circle, axis {axis}: max {:.3} µm at \
                     reference {:.3} µm ({}), duty error there {:+.4}, RMS duty error {:.4}",
                    c.max_um,
                    c.at_reference_um,
                    if c.rising { "rising" } else { "falling" },
                    c.duty_error,
                    c.rms_duty
                );
            }
        }
        self.lp
            .stage_mut()
            .load_weights(comp)
            .map_err(|e| format!("{e:?}"))?;
        Ok(())
    }

    /// The hysteresis sweep and fit (`calibrate --hysteresis`,
    /// [`pas_core::hysteresis::sweep_and_fit`]); the model is loaded into the stage and
    /// returned.
    pub fn sweep_and_fit(&mut self) -> Result<pas_core::hysteresis::HysteresisModel, String> {
        let t0 = self.lp.plant().time_s();
        let model = self
            .lp
            .sweep_and_fit(120.0, &pas_core::hysteresis::FitConfig::default())
            .map_err(|e| e.to_string())?
            .fit
            .model;
        let sweep_s = self.lp.plant().time_s() - t0;
        println!(
            "sweep {sweep_s:.1} s of plant time; fit residual RMS / max {:.3?} µm",
            model.residual_um
        );
        Ok(model)
    }

    /// Measures the LFFC boundary pairs (paper section 2).
    pub fn calibrate(&mut self) -> Result<(), String> {
        self.command(Command::Servo(true))?;
        self.command(Command::Calibrate)?;
        self.run_until(
            60.0,
            |_| {},
            |ev| matches!(ev, StageEvent::CalibrationDone { .. }).then_some(()),
        )
        .ok_or_else(|| "calibration did not finish".to_string())
    }

    /// Tracks the paper's circle in `mode` for `cycles` revolutions, centred in the workspace.
    pub fn track_circle(&mut self, mode: Mode, cycles: f64) -> Result<TrackErrors, String> {
        self.track_circle_with(mode, cycles, |_| {})
    }

    /// [`Sim::track_circle`], showing every tick's [`Sample`] to `each` (for plots).
    pub fn track_circle_with(
        &mut self,
        mode: Mode,
        cycles: f64,
        mut each: impl FnMut(&Sample),
    ) -> Result<TrackErrors, String> {
        self.command(Command::SetMode(mode))?;
        self.command(Command::Servo(true))?;
        let ws = self.lp.stage().config().workspace;
        let center_um = [
            0.5 * (ws.min_um[0] + ws.max_um[0]),
            0.5 * (ws.min_um[1] + ws.max_um[1]),
        ];
        self.command(Command::Track(Trajectory::Circle {
            radius_um: CIRCLE_RADIUS_UM,
            freq_hz: CIRCLE_FREQ_HZ,
            center_um,
            cycles,
        }))?;
        let max_s = 10.0 + 2.0 * cycles / CIRCLE_FREQ_HZ;
        self.run_until(
            max_s,
            |t| each(&t.sample),
            |ev| match *ev {
                StageEvent::TrackDone {
                    max_error_um,
                    rms_error_um,
                } => Some(TrackErrors {
                    max_um: max_error_um,
                    rms_um: rms_error_um,
                }),
                _ => None,
            },
        )
        .ok_or_else(|| "the circle did not finish".to_string())
    }

    /// Trains both axes for at most `budget_s` of plant time.
    pub fn train(&mut self, budget_s: f64) -> Result<TrainOutcome, String> {
        self.command(Command::StartTraining {
            axes: [true; AXES],
            budget_s,
        })?;
        let mut sse = Vec::new();
        let t0 = self.lp.plant().time_s();
        let reason = self
            .run_until(
                budget_s + 5.0,
                |_| {},
                |ev| match *ev {
                    StageEvent::TrainProgress(p) => {
                        sse.push(p.sse[0] + p.sse[1]);
                        None
                    }
                    StageEvent::TrainDone { reason, .. } => Some(reason),
                    _ => None,
                },
            )
            .ok_or_else(|| "training did not finish".to_string())?;
        if std::env::var_os("TRAIN_STUDY_SSE").is_some() {
            println!("SSE reports: {sse:.3?}");
        }
        Ok(TrainOutcome {
            elapsed_s: self.lp.plant().time_s() - t0,
            reason,
            first_sse: sse.first().copied().unwrap_or(f64::NAN),
            last_sse: sse.last().copied().unwrap_or(f64::NAN),
            reports: sse.len(),
        })
    }
}

/// What [`feedforward_check`] found on one axis.
#[derive(Debug, Clone, Copy, Default)]
pub struct FeedforwardCheck {
    /// Max |model position − reference| over the last two revolutions, µm.
    pub max_um: f64,
    /// The reference there, µm, and whether it rose.
    pub at_reference_um: f64,
    pub rising: bool,
    /// NN term − (model inverse − LFFC line) there, duty.
    pub duty_error: f64,
    /// RMS of that duty error over the last two revolutions.
    pub rms_duty: f64,
}

/// The `state` compensator's feedforward (LFFC line + NN) along the circle run open loop
/// through the fitted model (no dynamics): how far the first fit leaves the model's position
/// from the reference, and its duty error against the model's exact inverse.
pub fn feedforward_check(
    comp: &pas_core::compensator::Compensator,
    model: &pas_core::hysteresis::HysteresisModel,
    lffc: &Axes<pas_core::lffc::LffcConfig>,
    ws: &pas_core::Workspace,
) -> Axes<FeedforwardCheck> {
    let mut comp = comp.clone();
    comp.reset_runtime();
    let centre = [
        0.5 * (ws.min_um[0] + ws.max_um[0]),
        0.5 * (ws.min_um[1] + ws.max_um[1]),
    ];
    let n = (1.0 / (CIRCLE_FREQ_HZ * PERIOD_S)).round() as usize;
    let mut out = [FeedforwardCheck::default(); AXES];
    let mut states = [None; AXES];
    let mut exact = [None; AXES];
    let mut sq = [0.0; AXES];
    let mut count = 0usize;
    for k in 0..4 * n {
        let th = 2.0 * std::f64::consts::PI * k as f64 / n as f64;
        let r = [
            centre[0] + CIRCLE_RADIUS_UM * th.cos(),
            centre[1] + CIRCLE_RADIUS_UM * th.sin(),
        ];
        let dr = [-th.sin(), th.cos()];
        let r_n = [ws.normalize(0, r[0]), ws.normalize(1, r[1])];
        let nn = comp.output(r_n, r_n);
        for a in 0..AXES {
            let Some(m) = model.axes[a] else { continue };
            let line = lffc[a].output(r[a]);
            let st = states[a].get_or_insert_with(|| m.state_at(line.clamp(0.0, 1.0)));
            let ex: &mut pas_core::hysteresis::ModelState =
                exact[a].get_or_insert_with(|| m.state_at(line.clamp(0.0, 1.0)));
            let u_star = m.inverse(ex, r[a], ex.last_input().unwrap_or(line));
            m.observe(ex, u_star);
            let u = (line + nn[a]).clamp(0.0, 1.0);
            let y = m.step_forward(st, u);
            if k >= 2 * n {
                let de = nn[a] - (u_star - line);
                sq[a] += de * de;
                let e = (y - r[a]).abs();
                if e > out[a].max_um {
                    out[a].max_um = e;
                    out[a].at_reference_um = r[a];
                    out[a].rising = dr[a] > 0.0;
                    out[a].duty_error = de;
                }
            }
        }
        if k >= 2 * n {
            count += 1;
        }
    }
    for a in 0..AXES {
        out[a].rms_duty = (sq[a] / count.max(1) as f64).sqrt();
    }
    out
}

/// One row of the table.
struct Row {
    label: String,
    train_s: Option<f64>,
    errors: TrackErrors,
}

struct Args {
    cfg: StageConfig,
    budgets: Vec<f64>,
    cycles: f64,
    seed: u64,
    trace: bool,
    prefit: bool,
    pim: bool,
    diag: bool,
    resonance: Option<(f64, f64)>,
}

fn parse_args() -> Result<Args, String> {
    let mut cfg = serde_json::to_value(StageConfig::default()).map_err(|e| e.to_string())?;
    let mut budgets = vec![60.0, 300.0];
    let mut cycles = 3.0;
    let mut seed = 1;
    let mut trace = false;
    let mut prefit = false;
    let mut pim = false;
    let mut diag = false;
    let mut resonance = None;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || args.next().ok_or_else(|| format!("{a} needs a value"));
        match a.as_str() {
            "--budgets" => {
                budgets = value()?
                    .split(',')
                    .map(|s| {
                        s.trim()
                            .parse::<f64>()
                            .map_err(|e| format!("--budgets: {e}"))
                    })
                    .collect::<Result<_, _>>()?
            }
            "--cycles" => cycles = value()?.parse().map_err(|e| format!("--cycles: {e}"))?,
            "--trace" => trace = true,
            "--prefit" => prefit = true,
            "--pim" => pim = true,
            "--diag" => diag = true,
            "--resonance" => {
                let v = value()?;
                let (f, z) = v.split_once(',').ok_or("--resonance wants HZ,ZETA")?;
                let f: f64 = f.parse().map_err(|e| format!("--resonance: {e}"))?;
                let z: f64 = z.parse().map_err(|e| format!("--resonance: {e}"))?;
                resonance = Some((f, z));
            }
            "--seed" => seed = value()?.parse().map_err(|e| format!("--seed: {e}"))?,
            "--paper" => {
                cfg["train"] = serde_json::to_value(TrainConfig::paper()).unwrap();
                cfg["nn"] = serde_json::to_value(NnConfig::paper()).unwrap();
            }
            "--set" => {
                let v = value()?;
                let (path, json) = v.split_once('=').ok_or("--set wants key.path=JSON")?;
                let json: serde_json::Value =
                    serde_json::from_str(json).map_err(|e| format!("--set {path}: {e}"))?;
                let mut node = &mut cfg;
                for key in path.split('.') {
                    node = node
                        .get_mut(key)
                        .ok_or_else(|| format!("--set: no field `{path}`"))?;
                }
                *node = json;
            }
            other => return Err(format!("unknown argument `{other}`")),
        }
    }
    let cfg: StageConfig = serde_json::from_value(cfg).map_err(|e| e.to_string())?;
    cfg.validate().map_err(|e| e.to_string())?;
    Ok(Args {
        cfg,
        budgets,
        cycles,
        seed,
        trace,
        prefit,
        pim,
        diag,
        resonance,
    })
}

/// The prefit's settings: the defaults, `PREFIT_STEPS`, `PREFIT_LR`, `PREFIT_SWING`,
/// `PREFIT_SWINGS`, `PREFIT_AMP_MIN`, `PREFIT_AMP_MAX`, `PREFIT_POWER`, `PREFIT_WMAX`,
/// `PREFIT_SOLVE`, `PREFIT_SOLVE_POWER`, `PREFIT_SOLVE_WMAX` and `PREFIT_RESTARTS` from the
/// environment if set.
fn prefit_config() -> pas_core::state_nn::PrefitConfig {
    let mut c = pas_core::state_nn::PrefitConfig::default();
    let env = |k: &str| std::env::var(k).ok();
    if let Some(v) = env("PREFIT_STEPS").and_then(|v| v.parse().ok()) {
        c.steps = v;
    }
    if let Some(v) = env("PREFIT_LR").and_then(|v| v.parse().ok()) {
        c.learning_rate = v;
    }
    if let Some(v) = env("PREFIT_SWING").and_then(|v| v.parse().ok()) {
        c.samples_per_swing = v;
    }
    if let Some(v) = env("PREFIT_SWINGS").and_then(|v| v.parse().ok()) {
        c.swings = v;
    }
    if let Some(v) = env("PREFIT_AMP_MAX").and_then(|v| v.parse().ok()) {
        c.amplitude_n.1 = v;
    }
    if let Some(v) = env("PREFIT_AMP_MIN").and_then(|v| v.parse().ok()) {
        c.amplitude_n.0 = v;
    }
    if let Some(v) = env("PREFIT_POWER").and_then(|v| v.parse().ok()) {
        c.slope_weight_power = v;
    }
    if let Some(v) = env("PREFIT_WMAX").and_then(|v| v.parse().ok()) {
        c.slope_weight_range.1 = v;
    }
    if let Some(v) = env("PREFIT_SOLVE").and_then(|v| v.parse().ok()) {
        c.solve_steps = v;
    }
    if let Some(v) = env("PREFIT_SOLVE_POWER").and_then(|v| v.parse().ok()) {
        c.solve_weight_power = v;
    }
    if let Some(v) = env("PREFIT_SOLVE_WMAX").and_then(|v| v.parse().ok()) {
        c.solve_weight_range.1 = v;
    }
    if let Some(v) = env("PREFIT_RESTARTS").and_then(|v| v.parse().ok()) {
        c.restarts = v;
    }
    c
}

fn pct(v: f64, base: f64) -> String {
    format!("{:+.0}%", 100.0 * (v / base - 1.0))
}

fn run() -> Result<(), String> {
    let Args {
        cfg,
        budgets,
        cycles,
        seed,
        trace,
        prefit,
        pim,
        diag,
        resonance,
    } = parse_args()?;
    let mut sim_cfg = SimConfig::default();
    let mut cfg = cfg;
    if let Some((f, z)) = resonance {
        for (axis, p) in [&mut sim_cfg.x, &mut sim_cfg.y].into_iter().enumerate() {
            p.mechanics.natural_frequency_hz = f;
            p.mechanics.damping_ratio = z;
            cfg.shaping.mode[axis] = pas_core::shaper::ModeParams {
                frequency_hz: f,
                damping_ratio: z,
            };
        }
    }
    println!(
        "nn: {}\ntrain: {}",
        serde_json::to_string(&cfg.nn).unwrap(),
        serde_json::to_string(&cfg.train).unwrap()
    );
    let fresh = || -> Result<Sim, String> {
        let mut sim = Sim::new(&cfg, &sim_cfg, seed);
        sim.calibrate()?;
        Ok(sim)
    };
    let mut rows = Vec::new();
    for mode in [Mode::Pi, Mode::PiLffc] {
        let errors = fresh()?.track_circle(mode, cycles)?;
        rows.push(Row {
            label: mode.as_str().to_string(),
            train_s: None,
            errors,
        });
    }
    if pim {
        let mut sim = fresh()?;
        sim.sweep_and_fit()?;
        let errors = sim.track_circle(Mode::PiPim, cycles)?;
        rows.push(Row {
            label: Mode::PiPim.as_str().to_string(),
            train_s: None,
            errors,
        });
    }
    for &budget in &budgets {
        let mut sim = fresh()?;
        if prefit {
            sim.sweep_and_prefit(seed, diag)?;
        }
        let out = sim.train(budget)?;
        println!(
            "trained {:.1} s ({}): {} SSE reports, SSE {:.4} -> {:.4}",
            out.elapsed_s,
            out.reason.as_str(),
            out.reports,
            out.first_sse,
            out.last_sse
        );
        // The worst sample per axis while in `pi-nn` (the approach to the circle included).
        let mut worst: Axes<(f64, Option<Sample>)> = [(0.0, None); AXES];
        let mut last_nn: Option<Axes<f64>> = None;
        let t_first = sim.lp.plant().time_s();
        let mut max_step_nn = [0.0f64; AXES];
        let errors = sim.track_circle_with(Mode::PiNn, cycles, |s| {
            if s.mode == Mode::PiNn {
                if let Some(l) = last_nn.filter(|_| s.t_s > t_first + 1.0) {
                    for a in 0..AXES {
                        max_step_nn[a] = max_step_nn[a].max((s.nn[a] - l[a]).abs());
                    }
                }
                last_nn = Some(s.nn);
            }
            for (a, w) in worst.iter_mut().enumerate() {
                let e = (s.reference_um[a] - s.position_um[a]).abs();
                if s.mode == Mode::PiNn && e > w.0 {
                    *w = (e, Some(*s));
                }
            }
        })?;
        if trace {
            println!("  largest change of the NN term in one tick: {max_step_nn:.4?} duty");
            for (a, (e, s)) in worst.iter().enumerate() {
                if let Some(s) = s {
                    println!(
                        "  worst error axis {a}: {e:.3} µm at t = {:.4} s: reference {:.3} µm, \
                         position {:.3} µm, measured turning value {:.3} µm, duty {:.4} = \
                         lffc {:.4} + nn {:.4} + p {:.4} + i {:.4}",
                        s.t_s,
                        s.reference_um[a],
                        s.position_um[a],
                        s.turning_um[a],
                        s.duty[a],
                        s.lffc[a],
                        s.nn[a],
                        s.p[a],
                        s.i[a]
                    );
                }
            }
        }
        rows.push(Row {
            label: "pi-nn".to_string(),
            train_s: Some(out.elapsed_s),
            errors,
        });
    }
    let base = rows[0].errors;
    println!(
        "\ncircle r = {CIRCLE_RADIUS_UM} µm, {CIRCLE_FREQ_HZ} Hz, {cycles} revolutions; errors in µm (change vs pi)"
    );
    println!(
        "{:<8} {:>8} | {:>14} {:>14} | {:>14} {:>14}",
        "mode", "train_s", "max x", "max y", "rms x", "rms y"
    );
    for r in &rows {
        let e = r.errors;
        let t = r.train_s.map_or("-".to_string(), |t| format!("{t:.0}"));
        println!(
            "{:<8} {:>8} | {:>6.3} {:>7} {:>6.3} {:>7} | {:>6.3} {:>7} {:>6.3} {:>7}",
            r.label,
            t,
            e.max_um[0],
            pct(e.max_um[0], base.max_um[0]),
            e.max_um[1],
            pct(e.max_um[1], base.max_um[1]),
            e.rms_um[0],
            pct(e.rms_um[0], base.rms_um[0]),
            e.rms_um[1],
            pct(e.rms_um[1], base.rms_um[1]),
        );
    }
    Ok(())
}

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("train_study: {e}");
            ExitCode::FAILURE
        }
    }
}
