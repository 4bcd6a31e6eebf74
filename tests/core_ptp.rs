//! Point-to-point moves through the stage on the simulated plant settle without overshoot
//! beyond one encoder count (0.061 µm): the default move profile (jerk-limited, ending in a
//! critically damped approach) does not ring the flexure's lightly damped mode and lets the
//! PI remove the lead the LFFC builds on the steep part of the hysteresis. Checked on the
//! simulator's true (noise-free) position, both axes, in `pi-lffc` (PI + feedforward, the
//! hard case) and `pi` with the same default gains.
//!
//! Then: random moves (1–15 µm, both axes) in `pi`, `pi-lffc` and `pi-nn` (calibrated, 60 s
//! of training) never fault and keep the duty in [0, 1], with their settle times (±2 counts
//! of the encoder, held 10 ms) and overshoot (1 ms mean) held to what they measured; fast
//! moves (the derived profile) in `pi`; on variants of the simulator (300–1200 Hz, ζ
//! 0.01–0.1) the input shaper set to the true mode removes most of a fast move's ringing; the
//! circle with the feedforward led by the driver lag tracks no worse.

use pas::core::runner;
use pas::core::stage::{Command, Stage, StageConfig, StageEvent};
use pas::core::{Mode, AXES};
use pas::plant::sim::{SimConfig, SimPlant};
use pas::plant::Plant;

const DT: f64 = 1e-4;
/// One encoder count, µm.
const COUNT_UM: f64 = 0.061;
/// Targets across the workspace: long and short moves, up and down, across the steep part.
const TARGETS_UM: [f64; 10] = [2.0, 16.0, 5.0, 10.0, 17.5, 1.0, 9.0, 12.0, 3.0, 15.0];
/// Ticks per move (1.5 s; a move settles in about 1.2 s).
const TICKS_PER_MOVE: usize = 15_000;

/// Runs the moves in `mode`; returns (worst overshoot µm, number of moves that settled).
fn moves(mode: Mode) -> (f64, usize) {
    let mut plant = SimPlant::new(&SimConfig::default(), DT, 21);
    let mut stage = Stage::new(&StageConfig::default(), plant.facts(), 21);
    let step = |stage: &mut Stage, plant: &mut SimPlant| {
        let step = runner::step(stage, plant, DT);
        assert!(!step.write_failed);
        let t = step.tick;
        if let Some(StageEvent::Fault(f)) = t.event {
            panic!("{mode}: fault {f}");
        }
        t.event
    };
    // The simulator starts in negative saturation (duty 0, 0 µm): first go to the safe duty
    // open loop, as a start-up would.
    stage.apply(Command::Drive { duty: [0.5; AXES] }).unwrap();
    for _ in 0..10_000 {
        step(&mut stage, &mut plant);
    }
    stage.apply(Command::SetMode(mode)).unwrap();
    stage.apply(Command::Servo(true)).unwrap();
    let mut worst: f64 = 0.0;
    let mut settled = 0;
    let mut here = plant.true_position_um();
    for target in TARGETS_UM {
        stage
            .apply(Command::Move {
                target_um: [Some(target); AXES],
            })
            .unwrap();
        let mut over = [0.0f64; AXES];
        let mut done = false;
        for _ in 0..TICKS_PER_MOVE {
            done |= matches!(
                step(&mut stage, &mut plant),
                Some(StageEvent::MoveSettled { .. })
            );
            let p = plant.true_position_um();
            for a in 0..AXES {
                let beyond = if target > here[a] {
                    p[a] - target
                } else {
                    target - p[a]
                };
                over[a] = over[a].max(beyond);
            }
        }
        println!(
            "{mode}: {:.2} -> {target}: overshoot x {:.4} y {:.4} µm, settled {done}",
            here[0], over[0], over[1]
        );
        worst = worst.max(over[0]).max(over[1]);
        settled += usize::from(done);
        here = [target; AXES];
    }
    (worst, settled)
}

#[test]
fn pi_lffc_moves_do_not_overshoot() {
    let (worst, settled) = moves(Mode::PiLffc);
    assert_eq!(settled, TARGETS_UM.len(), "every move settles");
    assert!(worst <= COUNT_UM, "worst overshoot {worst:.4} µm");
}

#[test]
fn pi_moves_do_not_overshoot() {
    let (worst, settled) = moves(Mode::Pi);
    assert_eq!(settled, TARGETS_UM.len(), "every move settles");
    assert!(worst <= COUNT_UM, "worst overshoot {worst:.4} µm");
}

// ---------------------------------------------------------------------------------------
// Random moves, shaped moves on variants of the simulator, trajectories with the lead.

use pas::core::rng::Rng;
use pas::core::setpoint::{ProfileConfig, Trajectory};
use pas::core::shaper::{ModeParams, ShaperKind};

/// How long each random move is watched (the gentle profile settles in under 1 s).
const WATCH_TICKS: usize = 12_000;
/// Ticks the settle window (±2 counts of the encoder reading) must be held: 10 ms.
const HOLD_TICKS: usize = 100;
/// Ticks of the encoder mean the overshoot is judged on: 1 ms.
const MEAN_TICKS: usize = 10;

/// What a run of moves measured.
#[derive(Debug, Default)]
struct Figures {
    /// Settle time of each move that settled, s (first entry into the window held 10 ms).
    settle_s: Vec<f64>,
    /// Moves that did not settle while watched.
    unsettled: usize,
    /// Worst overshoot beyond the target, on a 1 ms mean of the encoder, µm.
    overshoot_um: f64,
    /// Duty range written.
    duty: (f64, f64),
    /// The fault that ended the run ([`random_moves_to_fault`]; [`random_moves`] panics).
    fault: Option<String>,
}

impl Figures {
    fn max_settle_s(&self) -> f64 {
        self.settle_s.iter().copied().fold(0.0, f64::max)
    }
    fn median_settle_s(&self) -> f64 {
        let mut s = self.settle_s.clone();
        s.sort_by(|a, b| a.partial_cmp(b).unwrap());
        s.get(s.len() / 2).copied().unwrap_or(f64::NAN)
    }
}

/// A stage on `sim` at the safe duty, servo on in `pi`; with `lffc`, calibrated; with
/// `train_s`, trained that long. Plant and stage seeded with 5 ([`prepared_seeded`]).
fn prepared(
    cfg: &StageConfig,
    sim: &SimConfig,
    lffc: bool,
    train_s: Option<f64>,
) -> (Stage, SimPlant) {
    prepared_seeded(cfg, sim, lffc, train_s, 5)
}

/// [`prepared`] with the plant and the stage seeded with `seed`.
fn prepared_seeded(
    cfg: &StageConfig,
    sim: &SimConfig,
    lffc: bool,
    train_s: Option<f64>,
    seed: u64,
) -> (Stage, SimPlant) {
    let mut plant = SimPlant::new(sim, DT, seed);
    let mut stage = Stage::new(cfg, plant.facts(), seed);
    stage.apply(Command::Drive { duty: [0.5; AXES] }).unwrap();
    for _ in 0..10_000 {
        tick(&mut stage, &mut plant);
    }
    stage.apply(Command::SetMode(Mode::Pi)).unwrap();
    stage.apply(Command::Servo(true)).unwrap();
    let wait_for = |stage: &mut Stage,
                    plant: &mut SimPlant,
                    max_ticks: usize,
                    done: fn(&StageEvent) -> bool| {
        for _ in 0..max_ticks {
            if tick(stage, plant).is_some_and(|e| done(&e)) {
                return;
            }
        }
        panic!("not done in {max_ticks} ticks");
    };
    if lffc {
        stage.apply(Command::Calibrate).unwrap();
        wait_for(&mut stage, &mut plant, 400_000, |e| {
            matches!(e, StageEvent::CalibrationDone { applied: true, .. })
        });
    }
    if let Some(budget_s) = train_s {
        stage
            .apply(Command::StartTraining {
                axes: [true; AXES],
                budget_s,
            })
            .unwrap();
        wait_for(
            &mut stage,
            &mut plant,
            (budget_s / DT) as usize + 100_000,
            |e| matches!(e, StageEvent::TrainDone { .. }),
        );
        assert!(stage.status().trained);
    }
    (stage, plant)
}

/// One tick; panics on a fault (an encoder overspeed reads as `encoder_read`).
fn tick(stage: &mut Stage, plant: &mut SimPlant) -> Option<StageEvent> {
    try_tick(stage, plant).unwrap_or_else(|f| panic!("{f}"))
}

/// One tick; a fault is returned as `Err` (its kind and time); the duty is checked.
fn try_tick(stage: &mut Stage, plant: &mut SimPlant) -> Result<Option<StageEvent>, String> {
    let step = runner::step(stage, plant, DT);
    assert!(!step.write_failed);
    let t = step.tick;
    if let Some(StageEvent::Fault(f)) = t.event {
        return Err(format!("fault {f} at {:.4} s", plant.time_s()));
    }
    for d in t.duty {
        assert!((0.0..=1.0).contains(&d), "duty {d}");
    }
    Ok(t.event)
}

/// `n` random moves of both axes, each 1–15 µm long, in `mode` (the stage prepared by
/// [`prepared`]); every tick is checked by [`tick`].
fn random_moves(
    stage: &mut Stage,
    plant: &mut SimPlant,
    mode: Mode,
    n: usize,
    watch_ticks: usize,
    seed: u64,
) -> Figures {
    let f = random_moves_to_fault(stage, plant, mode, n, watch_ticks, seed);
    if let Some(fault) = &f.fault {
        panic!("{mode}: {fault}");
    }
    f
}

/// [`random_moves`], ended by a fault instead of panicking ([`Figures::fault`]; the move it
/// ended counts as unsettled).
fn random_moves_to_fault(
    stage: &mut Stage,
    plant: &mut SimPlant,
    mode: Mode,
    n: usize,
    watch_ticks: usize,
    seed: u64,
) -> Figures {
    stage.apply(Command::SetMode(mode)).unwrap();
    let ws = stage.config().workspace;
    let window_um = 2.0 * plant.facts().resolution_um;
    let mut rng = Rng::new(seed);
    let mut here = stage.status().reference_um;
    let mut f = Figures {
        duty: (1.0, 0.0),
        ..Figures::default()
    };
    for _ in 0..n {
        let mut target = here;
        for a in 0..AXES {
            // Bounded: the workspace is 17.5 µm long, so one of the two directions fits.
            for _ in 0..100 {
                let sign = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
                let t = here[a] + sign * rng.uniform_in(1.0, 15.0);
                if t >= ws.min_um[a] + 0.5 && t <= ws.max_um[a] - 0.5 {
                    target[a] = t;
                    break;
                }
            }
        }
        stage
            .apply(Command::Move {
                target_um: [Some(target[0]), Some(target[1])],
            })
            .unwrap();
        let mut run = [0usize; AXES];
        let mut settled: [Option<usize>; AXES] = [None; AXES];
        let mut recent = [[0.0f64; MEAN_TICKS]; AXES];
        for k in 0..watch_ticks {
            if let Err(fault) = try_tick(stage, plant) {
                f.fault = Some(fault);
                f.unsettled += 1;
                return f;
            }
            let s = stage.status();
            for a in 0..AXES {
                let p = s.position_um[a];
                f.duty.0 = f.duty.0.min(s.duty[a]);
                f.duty.1 = f.duty.1.max(s.duty[a]);
                recent[a][k % MEAN_TICKS] = p;
                if k + 1 >= MEAN_TICKS {
                    let mean = recent[a].iter().sum::<f64>() / MEAN_TICKS as f64;
                    let dir = (target[a] - here[a]).signum();
                    f.overshoot_um = f.overshoot_um.max(dir * (mean - target[a]));
                }
                run[a] = if (p - target[a]).abs() <= window_um {
                    run[a] + 1
                } else {
                    0
                };
                if run[a] == HOLD_TICKS && settled[a].is_none() {
                    settled[a] = Some(k + 2 - HOLD_TICKS);
                }
            }
        }
        match settled {
            [Some(x), Some(y)] => f.settle_s.push(x.max(y) as f64 * DT),
            _ => f.unsettled += 1,
        }
        here = target;
    }
    f
}

fn report(name: &str, f: &Figures) {
    println!(
        "{name}: {} moves settled (median {:.1} ms, max {:.1} ms), {} unsettled; overshoot \
         {:.3} µm ({:.2} counts, 1 ms mean); duty {:.3}..{:.3}; {}",
        f.settle_s.len(),
        f.median_settle_s() * 1e3,
        f.max_settle_s() * 1e3,
        f.unsettled,
        f.overshoot_um,
        f.overshoot_um / COUNT_UM,
        f.duty.0,
        f.duty.1,
        f.fault.as_deref().unwrap_or("no fault")
    );
}

/// Random moves with the default (gentle, ZVD-shaped, lag-led) profile never fault and keep
/// the duty in [0, 1] in `pi`, `pi-lffc` and `pi-nn` (calibrated, 60 s of training); settle
/// times (first entry into ±2 counts held 10 ms) and overshoot (1 ms mean of the encoder)
/// are held to what they measured, with a margin.
#[test]
fn random_moves_never_fault_in_pi_pi_lffc_and_pi_nn() {
    let cfg = StageConfig::default();
    let sim = SimConfig::default();
    // (mode, calibrate, train, measured max settle s, measured overshoot counts)
    for (mode, lffc, train) in [
        (Mode::Pi, false, None),
        (Mode::PiLffc, true, None),
        (Mode::PiNn, true, Some(60.0)),
    ] {
        let (mut stage, mut plant) = prepared(&cfg, &sim, lffc, train);
        let f = random_moves(&mut stage, &mut plant, mode, 12, WATCH_TICKS, 11);
        report(&format!("{mode} default profile"), &f);
        assert_eq!(f.unsettled, 0, "{mode}: every move settles within 1.2 s");
        // Measured: max 0.91–0.94 s.
        assert!(f.max_settle_s() < 1.1, "{mode}: {f:?}");
        // Measured 1.00–1.21 counts.
        assert!(f.overshoot_um <= 2.0 * COUNT_UM, "{mode}: {f:?}");
    }
}

/// Fast moves (the derived profile: half the encoder's speed, reached in one driver lag,
/// ZVD-shaped) in `pi` never fault; they settle as fast as the default PI allows.
#[test]
fn fast_moves_in_pi_never_fault() {
    let cfg = StageConfig {
        profile: ProfileConfig::derived(),
        ..StageConfig::default()
    };
    let (mut stage, mut plant) = prepared(&cfg, &SimConfig::default(), false, None);
    let f = random_moves(&mut stage, &mut plant, Mode::Pi, 12, 6_000, 13);
    report("pi derived profile", &f);
    assert_eq!(f.unsettled, 0);
    // Measured: median 0.18 s, max 0.33 s; overshoot 1.22 counts.
    assert!(f.max_settle_s() < 0.45, "{f:?}");
    assert!(f.overshoot_um <= 2.0 * COUNT_UM, "{f:?}");
}

/// Residual vibration of the true position after a fast 1 µm move in `pi-lffc` on a
/// simulator whose X and Y modes are `mode`, with the shaper `kind` set to that mode: over
/// the 10 ms after the reference stops, the largest distance of X from the straight line
/// fitted to it (the line takes out the slow motion of the loop removing the feedforward's
/// error; what is left is the mode's ringing).
fn ringing_um(mode: ModeParams, kind: ShaperKind) -> f64 {
    let mut sim = SimConfig::default();
    for ax in [&mut sim.x, &mut sim.y] {
        ax.mechanics.natural_frequency_hz = mode.frequency_hz;
        ax.mechanics.damping_ratio = mode.damping_ratio;
    }
    let mut cfg = StageConfig {
        profile: ProfileConfig::derived(),
        ..StageConfig::default()
    };
    cfg.shaping.shaper = kind;
    cfg.shaping.mode = [mode; AXES];
    let (mut stage, mut plant) = prepared(&cfg, &sim, false, None);
    stage.apply(Command::SetMode(Mode::PiLffc)).unwrap();
    for _ in 0..5_000 {
        tick(&mut stage, &mut plant);
    }
    let from = stage.status().reference_um;
    stage
        .apply(Command::Move {
            target_um: [Some(from[0] - 1.0), Some(from[1] - 1.0)],
        })
        .unwrap();
    let mut ticks = 0;
    while !(0..AXES).all(|a| stage.activity().at_rest(a)) {
        tick(&mut stage, &mut plant);
        ticks += 1;
        assert!(ticks < 1_000);
    }
    let mut xs = Vec::new();
    for _ in 0..100 {
        tick(&mut stage, &mut plant);
        xs.push(plant.true_position_um()[0]);
    }
    let n = xs.len() as f64;
    let t_mean = (n - 1.0) / 2.0;
    let x_mean = xs.iter().sum::<f64>() / n;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (k, x) in xs.iter().enumerate() {
        sxy += (k as f64 - t_mean) * (x - x_mean);
        sxx += (k as f64 - t_mean).powi(2);
    }
    let slope = sxy / sxx;
    xs.iter().enumerate().fold(0.0, |m, (k, x)| {
        m.max((x - x_mean - slope * (k as f64 - t_mean)).abs())
    })
}

/// On variants of the simulator (300–1200 Hz, ζ 0.01–0.1) a shaper set to the variant's
/// true mode removes most of the ringing an unshaped fast move leaves.
#[test]
fn the_shaper_set_to_the_true_mode_removes_the_ringing_on_variants() {
    // Measured: off 0.016–0.22 µm; zvd and ei 3–24 % of it (the most at 1200 Hz, where the
    // driver's lag already filters the mode).
    for (f_hz, zeta) in [
        (300.0, 0.05),
        (600.0, 0.01),
        (600.0, 0.05),
        (900.0, 0.1),
        (1200.0, 0.02),
    ] {
        let mode = ModeParams {
            frequency_hz: f_hz,
            damping_ratio: zeta,
        };
        let off = ringing_um(mode, ShaperKind::Off);
        let zvd = ringing_um(mode, ShaperKind::Zvd);
        let ei = ringing_um(mode, ShaperKind::Ei);
        println!("{f_hz} Hz, ζ {zeta}: ringing off {off:.4} µm, zvd {zvd:.4}, ei {ei:.4}");
        assert!(off > 0.01, "an unshaped move rings: {off}");
        assert!(zvd <= 0.35 * off, "zvd {zvd} vs off {off}");
        assert!(ei <= 0.35 * off, "ei {ei} vs off {off}");
    }
}

/// The circle (the paper's TT, 7.5 µm at 2 Hz) with the feedforward led by the driver lag
/// tracks no worse than without the lead, in `pi-lffc`: a lower RMS error, the same max
/// error within one count.
#[test]
fn the_lead_keeps_the_circle_no_worse() {
    let circle = Trajectory::Circle {
        radius_um: 7.5,
        freq_hz: 2.0,
        center_um: [9.25, 9.25],
        cycles: 2.0,
    };
    let errors = |lag_s: f64| {
        let mut cfg = StageConfig::default();
        cfg.shaping.driver_lag_s = [lag_s; AXES];
        let (mut stage, mut plant) = prepared(&cfg, &SimConfig::default(), true, None);
        stage.apply(Command::SetMode(Mode::PiLffc)).unwrap();
        stage.apply(Command::Track(circle)).unwrap();
        for _ in 0..100_000 {
            if let Some(StageEvent::TrackDone {
                max_error_um,
                rms_error_um,
            }) = tick(&mut stage, &mut plant)
            {
                return (max_error_um, rms_error_um);
            }
        }
        panic!("the circle did not end");
    };
    let (led_max, led_rms) = errors(pas::core::shaper::DEFAULT_DRIVER_LAG_S);
    let (max, rms) = errors(0.0);
    println!("circle: max {led_max:?} rms {led_rms:?} µm with the lead, {max:?} {rms:?} without");
    for a in 0..AXES {
        // The max error is a count-quantized peak on the hysteresis ridge: within a count.
        assert!(
            led_max[a] <= max[a] + COUNT_UM + 1e-9,
            "axis {a}: {led_max:?} vs {max:?}"
        );
        assert!(led_rms[a] <= rms[a], "axis {a}: {led_rms:?} vs {rms:?}");
    }
}

// ---------------------------------------------------------------------------------------
// The gain schedule (pas_core::gain_schedule): the PI's gains follow the plant's local slope.

use pas::core::hysteresis::{sweep_and_fit, FitConfig, Swept};

/// `cfg` with moves at 300 µm/s (the derived profile's acceleration and jerk), ZVD-shaped, and
/// the gain schedule `on` or off.
fn scheduled(on: bool) -> StageConfig {
    let mut cfg = StageConfig {
        profile: ProfileConfig::derived(),
        ..StageConfig::default()
    };
    let l = cfg
        .profile
        .limits(cfg.encoder_max_speed_um_per_s, cfg.shaping.driver_lag_s[0]);
    cfg.profile.derive_from_stage = false;
    cfg.profile.max_velocity_um_per_s = 300.0;
    cfg.profile.max_accel_um_per_s2 = l.max_accel_um_per_s2;
    cfg.profile.max_jerk_um_per_s3 = l.max_jerk_um_per_s3;
    cfg.shaping.shaper = ShaperKind::Zvd;
    cfg.gain_schedule.enabled = on;
    cfg
}

/// A stage on `sim` prepared as [`prepared`] does, then swept and fitted as `calibrate
/// --hysteresis` does (the fit off the tick), the model held.
fn with_model(cfg: &StageConfig, sim: &SimConfig) -> (Stage, SimPlant) {
    let (stage, plant, _) = with_model_seeded(cfg, sim, 5);
    (stage, plant)
}

/// [`with_model`] seeded with `seed`, with the sweep and its fits.
fn with_model_seeded(cfg: &StageConfig, sim: &SimConfig, seed: u64) -> (Stage, SimPlant, Swept) {
    let (mut stage, mut plant) = prepared_seeded(cfg, sim, false, None, seed);
    let swept = sweep_and_fit(&mut stage, 600_000, &FitConfig::default(), |s| {
        tick(s, &mut plant)
    })
    .expect("the sweep ends and fits");
    (stage, plant, swept)
}

/// Random moves (1–15 µm, both axes, 300 µm/s, ZVD) in `pi` with the gain schedule settle
/// faster than without, every tick checked for a fault and the duty in [0, 1]; without a
/// model, or off, the scale is 1, and with one it leaves 1. (Not `pi-pim`: there the
/// schedule faulted, an encoder overspeed in the first moves, where without it two of six
/// moves did not settle in 300 ms and one overshot 1.9 µm: see `pas_core::gain_schedule`.)
#[test]
fn the_gain_schedule_settles_moves_faster_without_a_fault() {
    let sim = SimConfig::default();
    // Without a model the schedule changes nothing.
    let (mut stage, mut plant) = prepared(&scheduled(true), &sim, false, None);
    for _ in 0..1_000 {
        tick(&mut stage, &mut plant);
        assert_eq!(stage.gain_scale(), [1.0; AXES]);
    }
    for (mode, n, seed) in [(Mode::Pi, 12, 3)] {
        let mut figures = Vec::new();
        for on in [false, true] {
            let (mut stage, mut plant) = with_model(&scheduled(on), &sim);
            let f = random_moves(&mut stage, &mut plant, mode, n, 3_000, seed);
            report(&format!("{mode} gain schedule {on}"), &f);
            let k = stage.gain_scale();
            if on {
                assert!(
                    k.iter().all(|k| *k > 1.0),
                    "the scale follows the slope: {k:?}"
                );
            } else {
                assert_eq!(k, [1.0; AXES]);
            }
            figures.push(f);
        }
        let (off, on) = (&figures[0], &figures[1]);
        // Measured: off median 173 ms, max 234 ms, one move unsettled after 300 ms; on
        // median 84 ms, max 123 ms, all settled; overshoot 1.47 counts both.
        assert_eq!(on.unsettled, 0, "{mode}: {on:?}");
        assert!(
            on.median_settle_s() < 0.67 * off.median_settle_s(),
            "{mode}: median {} vs {} s",
            on.median_settle_s(),
            off.median_settle_s()
        );
        assert!(
            on.max_settle_s() < 0.67 * off.max_settle_s(),
            "{mode}: max {} vs {} s",
            on.max_settle_s(),
            off.max_settle_s()
        );
        assert!(
            on.overshoot_um <= off.overshoot_um + COUNT_UM,
            "{on:?} vs {off:?}"
        );
    }
}

/// On variants of the simulator (other flexure modes and damping) the schedule's loop stays
/// stable: random moves in `pi` with the gain schedule never fault, keep the duty in [0, 1]
/// and settle. Not on every variant: with a 400 Hz, ζ 0.02 flexure it faulted (encoder
/// overspeed), the resonance's peak lowering the ultimate gain below `max_scale` times `Kp`
/// (which is why the schedule is off by default).
#[test]
fn the_gain_schedule_is_stable_on_variants() {
    for (f_hz, zeta) in [(300.0, 0.05), (900.0, 0.05), (1200.0, 0.1)] {
        let mut sim = SimConfig::default();
        for ax in [&mut sim.x, &mut sim.y] {
            ax.mechanics.natural_frequency_hz = f_hz;
            ax.mechanics.damping_ratio = zeta;
        }
        let mut cfg = scheduled(true);
        cfg.shaping.mode = [ModeParams {
            frequency_hz: f_hz,
            damping_ratio: zeta,
        }; AXES];
        let (mut stage, mut plant) = with_model(&cfg, &sim);
        let f = random_moves(&mut stage, &mut plant, Mode::Pi, 8, 3_000, 5);
        report(&format!("{f_hz} Hz, ζ {zeta}: pi gain schedule"), &f);
        assert_eq!(f.unsettled, 0, "{f_hz} Hz, ζ {zeta}: {f:?}");
    }
}

// ---------------------------------------------------------------------------------------
// The model-linearized feedback (pas_core::model_feedback): the PI in µm through the model's
// inverse, as fast on the flat part of the curve as on the ridge.

/// [`scheduled`]`(false)` (300 µm/s, ZVD) with the model-linearized feedback `on` or off.
fn linearized(on: bool) -> StageConfig {
    let mut cfg = scheduled(false);
    cfg.model_feedback.enabled = on;
    cfg
}

/// Random moves (1–15 µm, both axes, 300 µm/s, ZVD) in `pi-pim` with the model-linearized
/// feedback settle faster than with the duty PI, every tick checked for a fault (an encoder
/// overspeed among them) and the duty in [0, 1], in simulated time.
#[test]
fn the_model_feedback_settles_pi_pim_moves_faster_without_a_fault() {
    let sim = SimConfig::default();
    let mut figures = Vec::new();
    for on in [false, true] {
        let (mut stage, mut plant) = with_model(&linearized(on), &sim);
        let f = random_moves_to_fault(&mut stage, &mut plant, Mode::PiPim, 24, 3_000, 3);
        report(&format!("pi-pim model feedback {on}"), &f);
        figures.push(f);
    }
    let (off, on) = (&figures[0], &figures[1]);
    assert_eq!(on.fault, None);
    assert_eq!(on.unsettled, 0, "{on:?}");
    assert!(
        on.median_settle_s() < 0.5 * off.median_settle_s(),
        "median {} vs {} s",
        on.median_settle_s(),
        off.median_settle_s()
    );
    assert!(
        on.max_settle_s() < off.max_settle_s(),
        "max {} vs {} s",
        on.max_settle_s(),
        off.max_settle_s()
    );
    // Measured: without, median 178 ms, max 286 ms, 5 of 24 unsettled in 300 ms, overshoot
    // 56.5 counts; with (the feedforward left out, the default), median 52 ms, max 76 ms, all
    // settled, overshoot 1.07 counts (with the feedforward kept: 44 ms, 110 ms, 6.6 counts).
    assert!(
        on.overshoot_um < 0.25 * off.overshoot_um,
        "overshoot {} vs {} µm",
        on.overshoot_um,
        off.overshoot_um
    );
}

/// On variants of the simulator (flexure modes of 300, 600 and 1200 Hz, another driver lag)
/// the model-linearized loop stays stable: random moves in `pi-pim` with it never fault, keep
/// the duty in [0, 1] and settle.
#[test]
fn the_model_feedback_is_stable_on_variants() {
    for (f_hz, zeta, lag_s) in [
        (300.0, 0.05, None),
        (600.0, 0.05, Some(2.5e-3)),
        (1200.0, 0.05, None),
    ] {
        let mut sim = SimConfig::default();
        for ax in [&mut sim.x, &mut sim.y] {
            ax.mechanics.natural_frequency_hz = f_hz;
            ax.mechanics.damping_ratio = zeta;
            if let Some(l) = lag_s {
                ax.driver.filter_time_constant_s = l;
            }
        }
        let mut cfg = linearized(true);
        cfg.shaping.mode = [ModeParams {
            frequency_hz: f_hz,
            damping_ratio: zeta,
        }; AXES];
        if let Some(l) = lag_s {
            cfg.shaping.driver_lag_s = [l; AXES];
        }
        let (mut stage, mut plant) = with_model(&cfg, &sim);
        let f = random_moves(&mut stage, &mut plant, Mode::PiPim, 8, 3_000, 5);
        report(
            &format!("{f_hz} Hz, lag {lag_s:?}: pi-pim model feedback"),
            &f,
        );
        assert_eq!(f.unsettled, 0, "{f_hz} Hz, lag {lag_s:?}: {f:?}");
    }
}

/// The largest change of the duty on either axis over the next `ticks` ticks from `last`
/// (the duty of the tick before), and the duty of the last of them.
fn duty_change(
    stage: &mut Stage,
    plant: &mut SimPlant,
    last: [f64; AXES],
    ticks: usize,
) -> (f64, [f64; AXES]) {
    let (mut worst, mut last) = (0.0f64, last);
    for _ in 0..ticks {
        tick(stage, plant);
        let d = stage.status().duty;
        for a in 0..AXES {
            worst = worst.max((d[a] - last[a]).abs());
        }
        last = d;
    }
    (worst, last)
}

/// The largest duty change at a transition's tick that counts as bumpless (a bumpless
/// engage writes the last duty again; holding changes it by up to ~2e-3 per tick, a move by
/// ~1e-2).
const BUMPLESS_DUTY: f64 = 1e-4;

/// A notch switched on while `pi-pim` holds with the model-linearized feedback starts at
/// rest at the position correction it then filters (µm, not the duty it filters in the duty
/// PI): at the tick it goes on the duty stays where a twin stage without the notch (the same
/// plant, the same noise) puts it.
#[test]
fn a_notch_switched_on_under_the_model_feedback_is_bumpless() {
    use pas::core::stage::{Param, ParamValue};
    let (mut stage, mut plant) = with_model(&linearized(true), &SimConfig::default());
    stage.apply(Command::SetMode(Mode::PiPim)).unwrap();
    for _ in 0..5_000 {
        tick(&mut stage, &mut plant);
    }
    let (mut twin, mut twin_plant) = (stage.clone(), plant.clone());
    for a in 0..AXES {
        stage
            .apply(Command::SetParam {
                param: Param::NotchEnabled(a),
                value: ParamValue::Bool(true),
            })
            .unwrap();
    }
    tick(&mut stage, &mut plant);
    tick(&mut twin, &mut twin_plant);
    let (d, t) = (stage.status().duty, twin.status().duty);
    let first = (0..AXES).map(|a| (d[a] - t[a]).abs()).fold(0.0, f64::max);
    // Measured: 5.4e-5 duty; settled at the duty feedback instead of the µm correction,
    // 1.2e-4 (the notch's later effect on the loop, ~1.1e-3 over 200 ticks, is the same
    // both ways).
    println!("notch on: duty from the twin's at the first tick {first:.2e}");
    assert!(first <= 8e-5, "first tick {first}");
}

/// The model-linearized feedback's transitions in `pi-pim` are bumpless (servo on): holding
/// → a track (the duty PI takes over), the track's end → holding (the model feedback engages
/// again), a move and, in the middle of a move, `pi-pim` → `pi`; and servo off → on; with
/// the feedforward left out (the default) and kept.
#[test]
fn the_model_feedback_engages_and_hands_over_bumplessly() {
    for feedforward in [false, true] {
        let mut cfg = linearized(true);
        cfg.model_feedback.feedforward = feedforward;
        transitions_are_bumpless(&cfg);
    }
}

fn transitions_are_bumpless(cfg: &StageConfig) {
    let (mut stage, mut plant) = with_model(cfg, &SimConfig::default());
    stage.apply(Command::SetMode(Mode::PiPim)).unwrap();
    let d0 = stage.status().duty;
    let (_, mut last) = duty_change(&mut stage, &mut plant, d0, 5_000);
    let mut steps = Vec::new();
    // Holding → track: a sine about where the stage holds, starting there.
    let here = stage.status().reference_um;
    stage
        .apply(Command::Track(Trajectory::Sine {
            amplitude_um: [2.0; AXES],
            freq_hz: 10.0,
            center_um: here,
            phase_rad: [0.0; AXES],
            cycles: 2.0,
        }))
        .unwrap();
    let (step, l) = duty_change(&mut stage, &mut plant, last, 1);
    steps.push(("hold -> track", step));
    last = l;
    // The track's end → holding.
    let mut ended = false;
    for _ in 0..20_000 {
        if let Some(StageEvent::TrackDone { .. }) = tick(&mut stage, &mut plant) {
            ended = true;
            break;
        }
        last = stage.status().duty;
    }
    assert!(ended, "the track ends");
    // `tick` ran the first idle tick: the change from the track's last tick.
    let d = stage.status().duty;
    steps.push((
        "track -> hold",
        (0..AXES)
            .map(|a| (d[a] - last[a]).abs())
            .fold(0.0, f64::max),
    ));
    let (_, l) = duty_change(&mut stage, &mut plant, d, 3_000);
    last = l;
    // A move; in its middle pi-pim → pi.
    let here = stage.status().reference_um;
    stage
        .apply(Command::Move {
            target_um: [Some(here[0] - 6.0), Some(here[1] - 6.0)],
        })
        .unwrap();
    let (_, l) = duty_change(&mut stage, &mut plant, last, 100);
    assert_eq!(
        stage.activity().kind(),
        pas::core::stage::ActivityKind::Moving
    );
    let (moving, l) = duty_change(&mut stage, &mut plant, l, 20);
    // The duty PI's engage writes the last duty plus its first tick's integration,
    // `Ki·e·dt`: without the feedforward the move's error is larger (the integral carries
    // the move; measured 1.7e-4 duty at the switch, e ≈ 1.6 µm), so that much, at the error
    // before the switch plus 0.3 µm (a tick's motion and the encoder's noise), is allowed.
    let before = stage.status();
    let d0 = l;
    stage.apply(Command::SetMode(Mode::Pi)).unwrap();
    let (_, d1) = duty_change(&mut stage, &mut plant, d0, 1);
    let bump = (0..AXES)
        .map(|a| {
            let e = (before.reference_um[a] - before.position_um[a]).abs() + 0.3;
            let own = cfg.pi[a].ki_duty_per_um_s() * e * DT;
            ((d1[a] - d0[a]).abs() - own).max(0.0)
        })
        .fold(0.0, f64::max);
    steps.push(("pi-pim -> pi moving (beyond one integration)", bump));
    let l = d1;
    // Back to pi-pim, then servo off and on while holding.
    let (_, l) = duty_change(&mut stage, &mut plant, l, 5_000);
    stage.apply(Command::SetMode(Mode::PiPim)).unwrap();
    let (step, l) = duty_change(&mut stage, &mut plant, l, 1);
    steps.push(("pi -> pi-pim", step));
    let (_, l) = duty_change(&mut stage, &mut plant, l, 3_000);
    stage.apply(Command::Servo(false)).unwrap();
    let (_, l) = duty_change(&mut stage, &mut plant, l, 100);
    stage.apply(Command::Servo(true)).unwrap();
    let (step, _) = duty_change(&mut stage, &mut plant, l, 1);
    steps.push(("servo on", step));
    println!(
        "feedforward {}: moving {moving:.2e} per tick; transitions {steps:?}",
        cfg.model_feedback.feedforward
    );
    for (what, step) in steps {
        assert!(step <= BUMPLESS_DUTY, "{what}: {step} (moving {moving})");
    }
}

/// `[stage.model_feedback] other_modes`: random moves (1–15 µm, both axes, 300 µm/s, ZVD) in
/// `pi` and `pi-lffc` (the default LFFC line) with the model-linearized feedback around
/// their feedforward settle faster than with the duty PI, all settled, no fault and the duty
/// in [0, 1] every tick, in simulated time.
#[test]
fn the_model_feedback_in_other_modes_settles_moves_faster_without_a_fault() {
    let sim = SimConfig::default();
    for mode in [Mode::Pi, Mode::PiLffc] {
        let mut figures = Vec::new();
        for on in [false, true] {
            let mut cfg = linearized(on);
            cfg.model_feedback.other_modes = on;
            // Around the mode's feedforward (without it every mode is `pi`'s: below).
            cfg.model_feedback.feedforward = true;
            let (mut stage, mut plant) = with_model(&cfg, &sim);
            let f = random_moves(&mut stage, &mut plant, mode, 12, 3_000, 3);
            report(&format!("{mode} model feedback other_modes {on}"), &f);
            figures.push(f);
        }
        let (off, on) = (&figures[0], &figures[1]);
        // Measured: pi median 173 → 52 ms, max 234 → 75 ms, 1 → 0 unsettled; pi-lffc 209 →
        // 64 ms, max 242 → 74 ms, 6 → 0 unsettled, overshoot 3.93 → 1.23 µm.
        assert_eq!(on.unsettled, 0, "{mode}: {on:?}");
        assert!(
            on.median_settle_s() < 0.5 * off.median_settle_s(),
            "{mode}: median {} vs {} s",
            on.median_settle_s(),
            off.median_settle_s()
        );
    }
}

/// The guide's fastest moves: the profile derived from the stage, ZVD, the notch on both
/// axes, the model-linearized feedback in every mode, with or without the feedforward.
fn fastest(feedforward: bool) -> StageConfig {
    let mut cfg = StageConfig {
        profile: ProfileConfig::derived(),
        ..StageConfig::default()
    };
    cfg.shaping.shaper = ShaperKind::Zvd;
    for n in cfg.shaping.notch.iter_mut() {
        n.enabled = true;
    }
    cfg.model_feedback.enabled = true;
    cfg.model_feedback.other_modes = true;
    cfg.model_feedback.feedforward = feedforward;
    cfg
}

/// The guide's fastest moves on variants of the simulator (flexure modes of 300 and
/// 1200 Hz, a mode damped ζ 0.01, a driver lag of 2.5 ms; the stage's shaping mode and lag
/// set to match, as an applied identification sets them): random moves in `pi` never fault
/// and all settle. Not held to the default stage's overshoot: measured (examples/ptp_fast.rs,
/// 20 moves, seed 7) 9.9 counts at 300 Hz and 6.6 with the 2.5 ms lag, 1.0–1.7 elsewhere;
/// medians 28–37 ms.
#[test]
fn the_fastest_moves_never_fault_on_variants() {
    for (f_hz, zeta, lag_s) in [
        (300.0, 0.05, None),
        (1200.0, 0.05, None),
        (600.0, 0.01, None),
        (600.0, 0.05, Some(2.5e-3)),
    ] {
        let mut sim = SimConfig::default();
        let mut cfg = fastest(false);
        for (a, ax) in [&mut sim.x, &mut sim.y].into_iter().enumerate() {
            ax.mechanics.natural_frequency_hz = f_hz;
            ax.mechanics.damping_ratio = zeta;
            cfg.shaping.mode[a] = ModeParams {
                frequency_hz: f_hz,
                damping_ratio: zeta,
            };
            if let Some(l) = lag_s {
                ax.driver.filter_time_constant_s = l;
                cfg.shaping.driver_lag_s[a] = l;
            }
        }
        let (mut stage, mut plant) = with_model(&cfg, &sim);
        let f = random_moves(&mut stage, &mut plant, Mode::Pi, 8, 3_000, 5);
        report(&format!("{f_hz} Hz, ζ {zeta}, lag {lag_s:?}: fastest"), &f);
        assert_eq!(f.unsettled, 0, "{f_hz} Hz, ζ {zeta}, lag {lag_s:?}: {f:?}");
    }
}

/// `[stage.model_feedback] feedforward = false`: fast moves (the profile derived from the
/// stage, 3050 µm/s, ZVD, the notch on) under the model-linearized feedback in `pi-lffc` and
/// `pi-pim`: with their feedforward the moves end in an encoder overspeed (the feedforward's
/// duty error on the ridge arrives with the reference); without it the PI's integral, in µm
/// through the model's inverse, carries the moves as it does in `pi`: all settle, no fault,
/// overshoot about a count (the duty's range is checked every tick by [`try_tick`]).
#[test]
fn without_the_feedforward_fast_moves_under_the_model_feedback_settle_without_a_fault() {
    let sim = SimConfig::default();
    for mode in [Mode::PiLffc, Mode::PiPim] {
        let mut figures = Vec::new();
        for feedforward in [true, false] {
            let (mut stage, mut plant) = with_model(&fastest(feedforward), &sim);
            let f = random_moves_to_fault(&mut stage, &mut plant, mode, 12, 3_000, 3);
            report(
                &format!("{mode} fast, model feedback, feedforward {feedforward}"),
                &f,
            );
            figures.push(f);
        }
        let (with, without) = (&figures[0], &figures[1]);
        assert!(
            with.fault.is_some(),
            "{mode} with the feedforward: {with:?}"
        );
        assert_eq!(without.fault, None, "{mode}: {without:?}");
        assert_eq!(without.unsettled, 0, "{mode}: {without:?}");
        // Measured: median 26-28 ms, max 38-47 ms, overshoot 1.0-1.2 counts (both modes).
        assert!(
            without.median_settle_s() < 0.05,
            "{mode}: median {} s",
            without.median_settle_s()
        );
        assert!(
            without.overshoot_um < 2.0 * COUNT_UM,
            "{mode}: overshoot {} µm",
            without.overshoot_um
        );
    }
}

/// The sweep's fit gives the cells it barely exercises no weight the plant does not have
/// (`pas_core::hysteresis`, "Fit": the ridge scaled by each cell's exercised share): on the
/// default stage with the plant and stage seeded 7 the model's steepest ascending slope on
/// the swept paths stays near the plant's ridge (~200 µm/duty), and the guide's fastest
/// moves, which take the duty below the swept range, settle in tens of ms. Before, one
/// ridge for all: the corner cell of y took 1126 µm/duty, the steepest slope read 1282 and a
/// move down to y = 1.2 µm took 186 ms (examples/ptp_fast.rs, seed 7). The residual is
/// held under 0.12 µm RMS: the default 16-step grid resolves the ridge, about 0.04 duty wide
/// (seed 7: 0.067 / 0.088 µm), where the 12-step grid of before smeared it over two cells
/// (0.161 / 0.179 µm; `pas_core::hysteresis::FitConfig`).
#[test]
fn the_fit_gives_the_sweeps_barely_exercised_cells_no_weight() {
    let sim = SimConfig::default();
    let cfg = fastest(false);
    let (mut stage, mut plant, swept) = with_model_seeded(&cfg, &sim, 7);
    for (axis, fit) in swept.fit.fits.iter().enumerate() {
        let fit = fit.as_ref().expect("both axes fitted");
        let steepest = fit.model.steepest_ascending_slope().unwrap();
        println!(
            "axis {axis}: residual RMS {:.3} µm, steepest ascending slope {steepest:.1} µm/duty",
            fit.rms_um
        );
        assert!(steepest < 400.0, "axis {axis}: {steepest} µm/duty");
        assert!(fit.rms_um < 0.12, "axis {axis}: {} µm", fit.rms_um);
    }
    let f = random_moves_to_fault(&mut stage, &mut plant, Mode::Pi, 20, 3_000, 7);
    report("pi fast, model feedback, seed 7", &f);
    assert_eq!(f.fault, None, "{f:?}");
    assert_eq!(f.unsettled, 0, "{f:?}");
    assert!(f.max_settle_s() < 0.08, "max {} s", f.max_settle_s());
}
