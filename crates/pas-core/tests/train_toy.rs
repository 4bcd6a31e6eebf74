//! The training state machine against a toy plant with memory, written here: per axis a play
//! (backlash) operator on the duty followed by a monotone static nonlinearity and a first-order
//! lag. The stage's role is played by a tiny PI (Approach) and a fixed LFFC line + the NN
//! (Step). Also proves that a training tick (trainer + NN forward + BPG) allocates nothing.

// Index loops over axes mirror the per-axis equations.
#![allow(clippy::needless_range_loop)]

use pas_core::compensator::{Compensator, NnConfig};
use pas_core::train::{TrainConfig, TrainPhase, TrainProgress, TrainStopReason, Trainer};
use pas_core::{Axes, Workspace, AXES};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

// ---- counting allocator (per thread, so parallel tests do not disturb each other) ----------

struct Counting;

thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        System.alloc(layout)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        System.realloc(ptr, layout, new_size)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations() -> u64 {
    ALLOCS.with(|c| c.get())
}

// ---- the toy plant -------------------------------------------------------------------------

const STROKE_UM: f64 = 30.0;
/// Half widths of the play operators, duty (a Prandtl–Ishlinskii operator: the mean of plays).
const PLAY_DUTY: [f64; 4] = [0.0, 0.03, 0.06, 0.09];
/// Time constant of the lag, s.
const LAG_S: f64 = 0.002;

#[derive(Clone, Copy)]
struct ToyAxis {
    play: [f64; 4],
    position_um: f64,
}

impl ToyAxis {
    fn new() -> Self {
        ToyAxis {
            play: [0.3; 4],
            position_um: 0.0,
        }
    }
    /// Monotone static nonlinearity from the play output to µm.
    fn shape_um(p: f64) -> f64 {
        let p = p.clamp(0.0, 1.0);
        STROKE_UM * (0.6 * p * p + 0.4 * p)
    }
    fn step(&mut self, duty: f64, dt_s: f64) -> f64 {
        let mut mean = 0.0;
        for (p, r) in self.play.iter_mut().zip(PLAY_DUTY) {
            *p = p.clamp(duty - r, duty + r);
            mean += *p / PLAY_DUTY.len() as f64;
        }
        let target = Self::shape_um(mean);
        self.position_um += (target - self.position_um) * (dt_s / LAG_S).min(1.0);
        self.position_um
    }
}

/// Turning-value tracker with a dead band (the stage's role).
#[derive(Clone, Copy)]
struct Turning {
    extreme_um: f64,
    turning_um: f64,
    rising: bool,
}

impl Turning {
    const DEADBAND_UM: f64 = 0.2;
    fn update(&mut self, x: f64) {
        if self.rising {
            if x > self.extreme_um {
                self.extreme_um = x;
            } else if x < self.extreme_um - Self::DEADBAND_UM {
                self.turning_um = self.extreme_um;
                self.rising = false;
                self.extreme_um = x;
            }
        } else if x < self.extreme_um {
            self.extreme_um = x;
        } else if x > self.extreme_um + Self::DEADBAND_UM {
            self.turning_um = self.extreme_um;
            self.rising = true;
            self.extreme_um = x;
        }
    }
}

/// The test "stage": toy plant, PI for Approach, LFFC + NN for Step.
struct ToyStage {
    axes: [ToyAxis; AXES],
    turning: [Turning; AXES],
    integ: Axes<f64>,
    duty: Axes<f64>,
    position_um: Axes<f64>,
    last_phase: Axes<TrainPhase>,
}

const KP: f64 = 0.002;
const KI: f64 = 8.0;

fn lffc(reference_um: f64) -> f64 {
    // A fixed line through the two ends of the stroke — deliberately not the plant's inverse.
    reference_um / STROKE_UM + 0.1
}

impl ToyStage {
    fn new() -> Self {
        let mut axes = [ToyAxis::new(); AXES];
        let mut position_um = [0.0; AXES];
        for (a, p) in axes.iter_mut().zip(position_um.iter_mut()) {
            for _ in 0..100 {
                *p = a.step(0.3, 1e-4);
            }
        }
        ToyStage {
            axes,
            turning: [Turning {
                extreme_um: position_um[0],
                turning_um: position_um[0],
                rising: true,
            }; AXES],
            integ: [0.3; AXES],
            duty: [0.3; AXES],
            position_um,
            last_phase: [TrainPhase::Approach; AXES],
        }
    }

    /// Applies what the trainer asked for and advances the plant one tick.
    fn apply(
        &mut self,
        reference_um: Axes<f64>,
        phase: Axes<TrainPhase>,
        comp: &mut Compensator,
        ws: &Workspace,
        dt_s: f64,
    ) {
        let mut ref_n = [0.0; AXES];
        let mut tv_n = [0.0; AXES];
        for a in 0..AXES {
            ref_n[a] = ws.normalize(a, reference_um[a]);
            tv_n[a] = ws.normalize(a, self.turning[a].turning_um);
        }
        let nn = comp.output(ref_n, tv_n);
        for a in 0..AXES {
            let duty = match phase[a] {
                TrainPhase::Approach => {
                    if self.last_phase[a] != TrainPhase::Approach {
                        self.integ[a] = self.duty[a]; // bumpless
                    }
                    let e = reference_um[a] - self.position_um[a];
                    self.integ[a] = (self.integ[a] + KI * e * dt_s).clamp(0.0, 1.0);
                    (self.integ[a] + KP * e).clamp(0.0, 1.0)
                }
                TrainPhase::Step => (lffc(reference_um[a]) + nn[a]).clamp(0.0, 1.0),
            };
            self.last_phase[a] = phase[a];
            self.duty[a] = duty;
            self.position_um[a] = self.axes[a].step(duty, dt_s);
            self.turning[a].update(self.position_um[a]);
        }
    }

    fn turning_n(&self, ws: &Workspace) -> Axes<f64> {
        let mut t = [0.0; AXES];
        for a in 0..AXES {
            t[a] = ws.normalize(a, self.turning[a].turning_um);
        }
        t
    }
}

/// Runs a training for at most `budget_s` of tick time; returns the SSE reports and the reason.
fn run(
    cfg: &TrainConfig,
    budget_s: f64,
    nn: &NnConfig,
    seed: u64,
) -> (Vec<TrainProgress>, TrainStopReason, Compensator) {
    run_with(cfg, budget_s, Compensator::new(nn, seed), seed)
}

/// Runs `cfg` with a given compensator.
fn run_with(
    cfg: &TrainConfig,
    budget_s: f64,
    mut comp: Compensator,
    seed: u64,
) -> (Vec<TrainProgress>, TrainStopReason, Compensator) {
    let ws = Workspace::default();
    let dt_s = 1e-4;
    let mut trainer = Trainer::new(cfg, &ws, [true, true], budget_s, seed);
    let mut stage = ToyStage::new();
    let mut reports = Vec::new();
    let max_ticks = ((budget_s + 1.0) / dt_s) as u64;
    for _ in 0..max_ticks {
        let step = trainer.tick(stage.position_um, stage.turning_n(&ws), &mut comp, dt_s);
        for a in 0..AXES {
            assert!(
                ws.contains(a, step.reference_um[a]),
                "reference outside the workspace"
            );
        }
        if let Some(p) = step.progress {
            reports.push(p);
        }
        if let Some(reason) = step.done {
            return (reports, reason, comp);
        }
        stage.apply(step.reference_um, step.phase, &mut comp, &ws, dt_s);
    }
    panic!("training did not stop within its budget");
}

fn mean_sse(r: &[TrainProgress]) -> f64 {
    r.iter().map(|p| p.sse[0] + p.sse[1]).sum::<f64>() / r.len() as f64
}

/// Mean SSE per report of an evaluation run (no learning) of `comp` on a fixed schedule.
fn evaluate(comp: &Compensator, paper: bool) -> f64 {
    let base = if paper {
        TrainConfig::paper()
    } else {
        TrainConfig::default()
    };
    let cfg = TrainConfig {
        sse_window: 50,
        plateau_stop: false,
        learn: false,
        repetitions: 1,
        ..base
    };
    let (reports, _, after) = run_with(&cfg, 20.0, comp.clone(), 99);
    assert_eq!(after.nets(), comp.nets(), "evaluation must not learn");
    mean_sse(&reports)
}

#[test]
fn default_training_drives_the_sse_down() {
    // Windows of 50 measurements (0.1 s of ramps), so that the first report shows the
    // untrained network: with a BPG update every 2 ms a 500-measurement window is already
    // mostly trained.
    let cfg = TrainConfig {
        plateau_stop: false,
        sse_window: 50,
        ..TrainConfig::default()
    };
    let nn = NnConfig::default();
    let before = evaluate(&Compensator::new(&nn, 1), false);
    let (reports, reason, comp) = run(&cfg, 30.0, &nn, 1);
    assert_eq!(reason, TrainStopReason::Budget);
    assert!(comp.is_trained());
    assert!(reports.len() >= 10, "only {} reports", reports.len());
    let first = mean_sse(&reports[..2]);
    let last = mean_sse(&reports[reports.len() - 20..]);
    let after = evaluate(&comp, false);
    println!(
        "training SSE {first:.4} -> {last:.4} ({:.1}x); evaluation SSE {before:.4} -> {after:.4} ({:.1}x)",
        first / last,
        before / after
    );
    // While training, the SSE falls fast (an immediate BPG step also adapts to the current
    // pair); the evaluation runs (same schedule, no learning, before and after) measure the
    // model itself.
    assert!(
        first > 2.0 * last,
        "training SSE {first:e} -> {last:e}: not a 2x drop"
    );
    assert!(
        before > 3.0 * after,
        "evaluation SSE {before:e} -> {after:e}: not a 3x drop"
    );
}

#[test]
fn paper_procedure_drives_the_sse_down() {
    // The paper's procedure (uniform pairs, 100 repetitions per pair, a pure step, one update
    // per repetition) is slow: one measurement per approach + step. Judge it on evaluation
    // runs of the same schedule before and after 60 s.
    let cfg = TrainConfig {
        sse_window: 50,
        plateau_stop: false,
        ..TrainConfig::paper()
    };
    let nn = NnConfig::paper();
    let before = evaluate(&Compensator::new(&nn, 2), true);
    let (reports, reason, comp) = run(&cfg, 60.0, &nn, 2);
    assert_eq!(reason, TrainStopReason::Budget);
    assert!(reports.len() >= 6, "only {} reports", reports.len());
    let after = evaluate(&comp, true);
    println!(
        "paper procedure: evaluation SSE {before:.4} -> {after:.4} ({:.1}x)",
        before / after
    );
    assert!(
        before > 1.5 * after,
        "evaluation SSE {before:e} -> {after:e}: not a 1.5x drop"
    );
}

#[test]
fn stops_on_request_and_on_plateau() {
    let ws = Workspace::default();
    let mut comp = Compensator::new(&NnConfig::default(), 3);
    let mut trainer = Trainer::new(&TrainConfig::default(), &ws, [true, false], 60.0, 3);
    let mut stage = ToyStage::new();
    for k in 0..5000 {
        if k == 4000 {
            trainer.request_stop();
        }
        let step = trainer.tick(stage.position_um, stage.turning_n(&ws), &mut comp, 1e-4);
        // Y is not trained: held with PI where it started.
        assert_eq!(step.phase[1], TrainPhase::Approach);
        if k < 4000 {
            assert!(step.done.is_none());
        } else {
            assert_eq!(step.done, Some(TrainStopReason::Requested));
            assert_eq!(step.phase, [TrainPhase::Approach; AXES]);
        }
        stage.apply(step.reference_um, step.phase, &mut comp, &ws, 1e-4);
    }
    // A plateau: a tiny learning rate cannot improve, so the SSE reports stall.
    let cfg = TrainConfig {
        sse_window: 20,
        plateau_reports: 5,
        ..TrainConfig::default()
    };
    let nn = NnConfig {
        learning_rate: 1e-9,
        ..NnConfig::default()
    };
    let (reports, reason, _) = run(&cfg, 600.0, &nn, 4);
    assert_eq!(
        reason,
        TrainStopReason::Plateau,
        "after {} reports",
        reports.len()
    );
}

#[test]
fn a_training_tick_allocates_nothing() {
    let ws = Workspace::default();
    let cfg = TrainConfig {
        sse_window: 50,
        ..TrainConfig::default()
    };
    let mut comp = Compensator::new(&NnConfig::default(), 5);
    let mut trainer = Trainer::new(&cfg, &ws, [true, true], 60.0, 5);
    let mut stage = ToyStage::new();
    let before = allocations();
    let mut reports = 0;
    for _ in 0..50_000 {
        let step = trainer.tick(stage.position_um, stage.turning_n(&ws), &mut comp, 1e-4);
        reports += usize::from(step.progress.is_some());
        stage.apply(step.reference_um, step.phase, &mut comp, &ws, 1e-4);
    }
    let after = allocations();
    assert!(reports > 0 && comp.is_trained(), "the loop did train");
    assert_eq!(after - before, 0, "training ticks allocated");
}
