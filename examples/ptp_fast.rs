//! Random point-to-point moves on the simulated stage, in simulated time, with the figures of
//! a fast move per move and summed up: settle time from the command (the first entry into
//! ±2 counts of the encoder reading that is held 10 ms), overshoot (1 ms mean of the encoder, and the true
//! position), duty range, peak true speed, faults.
//!
//! Run: `cargo run --release --example ptp_fast -- [pi|pi-lffc|pi-nn|pi-pim] [moves]`. Settings by
//! environment (unset: the stage's defaults with the derived profile,
//! `ProfileConfig::derived`): `PTP_GENTLE` (1: the default gentle profile), `PTP_SHAPER` (off|zv|zvd|ei), `PTP_V` (µm/s), `PTP_A`, `PTP_J`, `PTP_FA` / `PTP_FT` (final approach µm / s),
//! `PTP_WATCH_MS` (how long each move is watched, default 50),
//! `PTP_LAG` (driver lag the feedforward leads, s), `PTP_NOTCH` (1: on), `PTP_KP`, `PTP_TI`,
//! `PTP_TRAIN_S` (training time for pi-nn, default 60), `PTP_SEED`, `PTP_VERBOSE` (1: each
//! move), `PTP_TRACE` (1: the last 40 ms before a fault, tick by tick), `PTP_GS` (1: the gain
//! schedule on, 0: off, [`pas::core::gain_schedule`]), `PTP_GS_MAX` (its max_scale), `PTP_GS_FILTER`
//! (its filter_s), `PTP_GS_REF` (its reference slope, µm/duty), `PTP_GS_DEADBAND` (µm), `PTP_MODEL` (0: no hysteresis sweep outside pi-pim; by default every
//! closed-loop mode sweeps and fits the model after its calibration, before training, so that
//! the gain schedule has a model), `PTP_MFB` (1: the model-linearized feedback on, 0: off,
//! [`pas::core::model_feedback`]), `PTP_MFB_ALL` (1: also in pi / pi-lffc / pi-nn),
//! `PTP_MFB_FF` (0: the model feedback without the mode's feedforward), `PTP_MFB_KP` (µm/µm), `PTP_MFB_TI` (s), `PTP_MFB_FLOOR` (its slope floor, µm/duty), `PTP_MFB_STATE` (feedforward: the model's state advanced with the feedforward's duty), `PTP_SHOW_MOVE` (n: move n's ticks, every 5th), `PTP_DUMP` (1: the fitted model's slopes along its range, 2: its heaviest cells), `PTP_SLEW` (the limiter's duty slew limit, duty/s), `PTP_PLANT_HZ` / `PTP_PLANT_ZETA` / `PTP_PLANT_LAG` (a variant of the simulator: its flexure mode and driver lag on both axes, the stage's shaping mode and lag set to match), `PTP_GRID` (the hysteresis fit's grid size, `FitConfig::grid`), `PTP_STAGE_LAG` (the driver lag the stage is configured with, set after `PTP_PLANT_LAG`: a mismatch).

//!
//! What it measured (20 moves, each watched 1.5 s; `pi-nn` after calibrate and 60 s of
//! training; settle = first entry into ±2 counts held 10 ms; overshoot on a 1 ms encoder
//! mean):
//!
//! | mode | profile | settle median / max | overshoot | peak true speed |
//! | --- | --- | --- | --- | --- |
//! | pi | gentle (default), zvd, lead | 884 / 980 ms | 1.08 counts | 930 µm/s |
//! | pi | gentle, no shaper, no lead (as before) | 887 / 973 ms | 1.17 counts | 927 µm/s |
//! | pi | derived (3050 µm/s), zvd | 179 / 294 ms | 1.45 counts | 1406 µm/s |
//! | pi | 300 µm/s, zvd, notch, Kp 0.02, Ti 2 ms | 45 / 62 ms | 2.68 counts | 4517 µm/s |
//! | pi-lffc | gentle (default) | 850 / 939 ms | 1.31 counts | 1005 µm/s |
//! | pi-lffc | derived, zvd or off | encoder overspeed fault | | |
//! | pi-lffc | 300 µm/s, zvd | 255 / 489 ms | 62 counts | 3584 µm/s |
//! | pi-lffc | 300 µm/s, zvd, notch, Kp 0.02, Ti 2 ms | 68 / 140 ms | 17 counts | 5619 µm/s |
//! | pi-nn | gentle (default) | 856 / 943 ms | 3.12 counts | 1039 µm/s |
//! | pi-nn | gentle, no shaper, no lead | 862 / 940 ms | 3.42 counts | 954 µm/s |
//! | pi-nn | derived, zvd or off | encoder overspeed fault | | |
//! | pi-nn | 300 µm/s, zvd | 233 / 441 ms | 78 counts | 5111 µm/s |
//!
//! Without the notch the PI is unstable (an overspeed fault) at Kp 0.01; with it Kp 0.02 is
//! stable. Fast moves are as good as the feedforward on their path: the LFFC and the 60 s NN
//! leave µm of error that the PI removes in tens to hundreds of ms.
//!
//! ## The model-linearized feedback in `pi-pim` (`PTP_MFB=1`, [`pas::core::model_feedback`])
//! Measured with the feedforward kept (`PTP_MFB_FF=1`, the default then); without it (now
//! the default) see `ModelFeedbackConfig::feedforward` and the guide's fastest moves.
//! 20 moves (the sweep ends at ~7.5 s, the moves start at ~8 s), each watched 300 ms (`PTP_WATCH_MS=300`), ZVD, after the hysteresis sweep and fit;
//! `PTP_V` sets the profile's speed (the derived profile's acceleration and jerk); defaults
//! Kp 0.3 µm/µm, Ti 1 ms, slope floor 20 µm/duty, the state advanced with the duty written.
//! `cargo run --release --example ptp_fast -- pi-pim 20` with `PTP_SEED`, `PTP_V`, `PTP_MFB`:
//!
//! | seed | speed | duty PI (`PTP_MFB=0`) | model feedback: settle median / p90 / max | overshoot | peak true speed |
//! | --- | --- | --- | --- | --- | --- |
//! | 7 | 300 µm/s | encoder overspeed fault at 9.69 s | 53 / 67 / 224 ms, all settled | 2.0 counts | 2321 µm/s |
//! | 7 | 1000 µm/s | the same fault at 9.69 s | 30 / 41 / 192 ms, all settled | 11.8 counts | 5338 µm/s |
//! | 7 | derived (3050 µm/s) | the same fault at 9.69 s | fault in the first move (up across the ridge) | | |
//! | 1 | 300 µm/s | fault at 7.89 s | 44 / 80 / 120 ms, all settled | 5.5 counts | 3785 µm/s |
//! | 1 | 1000 µm/s | fault at 7.89 s | 30 / 38 / 57 ms, all settled | 8.1 counts | 4924 µm/s |
//! | 2 | 300 µm/s | fault at 12.39 s | 40 / 65 / 146 ms, 1 unsettled | 8.6 counts | 1955 µm/s |
//! | 2 | 1000 µm/s | fault at 8.80 s | 30 / 55 / 120 ms, 1 unsettled | 11.5 counts | 5471 µm/s |
//!
//! The other modes with `PTP_MFB_ALL=1` (seed 7; `pi-nn` after 60 s of training), duty PI →
//! model feedback: `pi` 300 µm/s 176 / 213 / 266 ms (2 unsettled), 1.45 counts → 52 / 66 /
//! 159 ms (all settled), 1.18 counts; `pi` 1000 µm/s 165 / 213 / 281 ms (1 unsettled), 1.35
//! counts → 34 / 44 / 132 ms, 2.38 counts; `pi-lffc` 300 µm/s 209 / 264 / 267 ms (6
//! unsettled), 59.7 counts → 59 / 76 / 81 ms (all settled), 25.6 counts; `pi-nn` 300 µm/s 192
//! / 267 / 282 ms (5 unsettled), 67.3 counts → an encoder overspeed fault in the moves.
//!
//! At 300 µm/s a 15 µm move takes 50 ms of reference alone: the settle times there are the
//! profile's. What is left: moves up across the ridge overshoot (2–12 counts) because the
//! model's ridge sits a little off the plant's: fed the duty written, the model crosses its
//! ridge before the plant does, its feedforward for the next µm falls back onto a descending
//! branch and the integral has to make up for it (with the state fed the feedforward's duty
//! instead, `PTP_MFB_STATE=feedforward`, overshoot 5.0 / 23.0 counts at 300 / 1000 µm/s). The
//! slope floor is what keeps the loop stable after a reversal, where the model's own slope is
//! its least one (2 µm/duty) and the plant's is several times more: without it (Kp 0.3,
//! Ti 1 ms) the axes held a 100 Hz limit cycle of ±0.8 µm and 11 of 20 moves did not settle.
//!
//! ## The fit's grid (`PTP_GRID`)
//! The guide's fastest moves (`PTP_MFB=1 PTP_MFB_ALL=1 PTP_NOTCH=1 PTP_WATCH_MS=300`, `pi`,
//! 20 moves, seeds 1, 2, 7), settle median / max: 12 steps 27.0 / 46.5, 28.1 / 38.6, 28.6 /
//! 37.6 ms; 16 steps (the default now) 26.4 / 36.0, 29.6 / 36.7, 27.9 / 34.9 ms; overshoot
//! 1.05–1.26 counts either way, no fault. With 16 steps a lower slope floor is safe on these
//! seeds (`PTP_MFB_FLOOR`, seeds 1–4 and 7: floor 10 medians 22.1–24.9 ms, max 28.5–33.1;
//! 15: 24.4–27.7 / 30.7–34.8 ms), but seed 2's peak true speed climbs with it (20: 4.8, 15:
//! 5.1, 12: 5.4, 10: 5.6–5.9 mm/s against the encoder's 6.1), so the default floor stays 20.
//! That peak (`PTP_VERBOSE=1` prints each move's peak true speed per axis) is seed 2's
//! seventh move, y from 4.5 up to 17.0 µm at floor 10: the integral ramps the duty at ~8
//! duty/s along the flat start of the branch (y 10.7 → 11.6 µm while the duty goes 0.783 →
//! 0.805 in 2.5 ms), then the plant's ridge takes y from 11.6 to 15.5 µm in 1 ms with the
//! written duty at 0.805–0.808 (the duty the driver delivers lags it by ~0.01): a duty
//! ramped across the flat part at that rate meets the ridge at 5.6 mm/s. A rate limit safe
//! on the ridge (~5 duty/s) would take tens of ms across the flat parts, whose duty span is
//! 0.3 and more; only a model that places every branch's ridge to a few thousandths of duty
//! lets the ramp slow down just before it.
//! With the feedforward (`PTP_MFB_FF=1`, `pi-pim`) a finer model is no cure: with 16, 20, 24
//! or 32 steps (RMS residual 0.044 µm at 32) the derived profile still faults with an
//! encoder overspeed on the first move up across the ridge (seeds 1 and 7), and at 1000 µm/s
//! 32 steps overshoot more than 12 (15–20 counts against 6–12). A move traced with 16 steps
//! (seed 7, 1500 µm/s, floor 10, x up from a stop at 13.6 µm to 16.0 µm) shows how: the duty
//! jumps across the flat start of the new branch (0.754 → 0.79 in 0.5 ms), then meets the
//! ridge through the driver's lag, where 0.005 duty is 1 µm, and x overshoots to 17.6 µm.
//!
//! ## The driver's lag against the configured one (`PTP_STAGE_LAG`)
//! The guide's fastest moves (model feedback in `pi`, no feedforward, notch, 20 moves) with
//! the stage configured for 1.25 ms and the plant's lag other, seeds 7 / 2, settle median /
//! max, overshoot, peak true speed: plant 1.06 ms 28.6 / 35.9 ms, 1.08 counts, 2.7 mm/s and
//! 29.7 / 38.4 ms, 1.06 counts, 4.1 mm/s; 1.44 ms 27.2 / 33.9 ms, 1.18 counts, 2.8 mm/s and
//! 26.8 / 36.6 ms, 1.16 counts, 5.2 mm/s; 2.5 ms 29.2 / 45.8 ms, 6.5 counts and 31.0 / 58.4
//! ms, 9.1 counts, 6.3 mm/s. So ±15 % costs nothing; twice the lag overshoots.
//!
//! ## Inverting the driver's lag (tried, not kept)
//! The model feedback's duty written as the one whose filtered value lands on the law's duty
//! in one tick (`d̂ + (u − d̂)/g`, `g = 1 − e^{−dt/τ}`, `d̂` the duty delivered, estimated
//! through the configured lag; the model's state advanced with `d̂`) takes the lag out of the
//! loop, and the loop then takes higher gains: Kp 0.5, Ti 0.5 ms (no feedforward, `pi`,
//! seeds 1–4 and 7) settled with medians 14.0–16.0 ms, max 19.2–25.6 ms (the default: 26.4–
//! 29.6 / 34.9–37.0 ms), overshoot 0.96–1.75 counts, peak true speed 3.6–5.4 mm/s; 13.5 ms
//! at 1200 Hz, 14.2 at ζ 0.1, 16.1 with a 2.5 ms lag (all with the lag known). But it needs
//! the lag to within about ±5 %: with the plant's lag 1.06, 1.1, 1.38 or 1.44 ms against
//! 1.25 configured every such run faulted (encoder overspeed) on seed 7 or 2, in the first
//! move up across the ridge, the written duty swinging by tenths from tick to tick (the
//! inversion multiplies a duty change by `1/g` ≈ 13). Inverting part of the lag (0.6 or
//! 0.9 ms of 1.25) or holding the delivered duty above a measured speed (3 or 3.5 mm/s) did
//! not make those gains safe; the gains that were safe with ±15 % gave 20–24 ms. With the
//! 300 Hz mode (27.6 ms, 23.7 counts) and 400 Hz at ζ 0.02 (46.3 ms, 14 counts) the gains
//! were too high as well. With the feedforward kept (`pi-pim`, its inverse at the unled
//! reference, the same inversion on the law's whole duty, and the anti-windup judging
//! saturation on the duty delivered, not the one written) no move faulted and all settled
//! (seeds 1, 2, 7), but with medians 13–25 ms and 4.5–10.5 counts of overshoot (0.47–0.95 µm true;
//! about 0.5 µm of it is in the feedforward itself, open loop too). A lead taken on the
//! feedforward's own duty change alone (`k·Δu_ff`, `k = 1/g − 1`) faulted: where the inverse
//! jumps across the flat start of a branch that lead reaches 0.44 duty, the written duty
//! clips at 1 and the delivered duty never makes up the clipped ticks.
//! `examples/ff_ceiling.rs` has the open-loop ceiling these moves are measured against.

#[path = "common/moves.rs"]
mod moves;

use pas::core::hysteresis::{sweep_and_fit, FitConfig};
use pas::core::rng::Rng;
use pas::core::runner;
use pas::core::shaper::ShaperKind;
use pas::core::stage::{Command, Stage, StageConfig, StageEvent};
use pas::core::{Mode, AXES};
use pas::plant::sim::{SimConfig, SimPlant};
use pas::plant::Plant;

const DT: f64 = 1e-4;
/// Ticks the settle window must be held (10 ms).
const HOLD_TICKS: usize = 100;
/// Ticks of the encoder mean the overshoot is judged on (1 ms).
const MEAN_TICKS: usize = 10;
/// Ticks of history `PTP_TRACE=1` prints at a fault.
const TRACE_TICKS: usize = 400;

fn env<T: std::str::FromStr>(name: &str) -> Option<T> {
    std::env::var(name).ok().and_then(|v| v.parse().ok())
}

/// Replaces derived limits by their values, so that one of them can be overridden.
fn freeze(cfg: &mut StageConfig) {
    let l = cfg
        .profile
        .limits(cfg.encoder_max_speed_um_per_s, cfg.shaping.driver_lag_s[0]);
    cfg.profile.derive_from_stage = false;
    cfg.profile.max_velocity_um_per_s = l.max_velocity_um_per_s;
    cfg.profile.max_accel_um_per_s2 = l.max_accel_um_per_s2;
    cfg.profile.max_jerk_um_per_s3 = l.max_jerk_um_per_s3;
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let mode: Mode = args
        .get(1)
        .and_then(|m| m.parse().ok())
        .unwrap_or(Mode::PiLffc);
    let n_moves: usize = args.get(2).and_then(|m| m.parse().ok()).unwrap_or(40);
    let seed: u64 = env("PTP_SEED").unwrap_or(7);
    // Ticks a move is watched for (default 50 ms).
    let ticks_per_move = (env::<f64>("PTP_WATCH_MS").unwrap_or(50.0) * 10.0) as usize;
    let verbose = env::<u32>("PTP_VERBOSE") == Some(1);
    let mut cfg = StageConfig::default();
    // The derived profile unless PTP_GENTLE=1.
    if env::<u32>("PTP_GENTLE") != Some(1) {
        cfg.profile = pas::core::setpoint::ProfileConfig::derived();
    }
    if let Ok(s) = std::env::var("PTP_SHAPER") {
        cfg.shaping.shaper = ShaperKind::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .expect("PTP_SHAPER: off|zv|zvd|ei");
    }
    if let Some(v) = env("PTP_V") {
        freeze(&mut cfg);
        cfg.profile.max_velocity_um_per_s = v;
    }
    if let Some(v) = env("PTP_A") {
        freeze(&mut cfg);
        cfg.profile.max_accel_um_per_s2 = v;
    }
    if let Some(v) = env("PTP_J") {
        freeze(&mut cfg);
        cfg.profile.max_jerk_um_per_s3 = v;
    }
    if let Some(v) = env("PTP_FA") {
        cfg.profile.final_approach_um = v;
    }
    if let Some(v) = env("PTP_FT") {
        cfg.profile.final_time_constant_s = v;
    }
    if let Some(l) = env("PTP_LAG") {
        cfg.shaping.driver_lag_s = [l; AXES];
    }
    if env::<u32>("PTP_NOTCH") == Some(1) {
        for n in cfg.shaping.notch.iter_mut() {
            n.enabled = true;
        }
    }
    for pi in cfg.pi.iter_mut() {
        if let Some(kp) = env("PTP_KP") {
            pi.kp_duty_per_um = kp;
        }
        if let Some(ti) = env("PTP_TI") {
            pi.ti_s = ti;
        }
    }
    if let Some(on) = env::<u32>("PTP_GS") {
        cfg.gain_schedule.enabled = on == 1;
    }
    if let Some(v) = env("PTP_GS_MAX") {
        cfg.gain_schedule.max_scale = v;
    }
    if let Some(v) = env("PTP_GS_REF") {
        cfg.gain_schedule.reference_slope_um_per_duty = Some(v);
    }
    if let Some(v) = env("PTP_GS_DEADBAND") {
        cfg.gain_schedule.deadband_um = Some(v);
    }
    if let Some(v) = env("PTP_GS_FILTER") {
        cfg.gain_schedule.filter_s = v;
    }
    if let Some(v) = env("PTP_SLEW") {
        cfg.limiter.max_slew_duty_per_s = Some(v);
    }
    if let Some(on) = env::<u32>("PTP_MFB") {
        cfg.model_feedback.enabled = on == 1;
    }
    if let Some(on) = env::<u32>("PTP_MFB_ALL") {
        cfg.model_feedback.other_modes = on == 1;
    }
    if let Some(on) = env::<u32>("PTP_MFB_FF") {
        cfg.model_feedback.feedforward = on == 1;
    }
    if let Some(v) = env("PTP_MFB_KP") {
        cfg.model_feedback.kp = v;
    }
    if std::env::var("PTP_MFB_STATE").as_deref() == Ok("feedforward") {
        cfg.model_feedback.state_input = pas::core::model_feedback::StateInput::Feedforward;
    }
    if let Some(v) = env("PTP_MFB_FLOOR") {
        cfg.model_feedback.slope_floor_um_per_duty = v;
    }
    if let Some(v) = env("PTP_MFB_TI") {
        cfg.model_feedback.ti_s = v;
    }
    let sweep = mode.uses_pim() || (mode.uses_pi() && env::<u32>("PTP_MODEL") != Some(0));
    let mut sim = SimConfig::default();
    // A variant of the simulator; the stage's shaping mode and lag follow, as an applied
    // identification would set them.
    let plant_hz: Option<f64> = env("PTP_PLANT_HZ");
    let plant_zeta: Option<f64> = env("PTP_PLANT_ZETA");
    let plant_lag: Option<f64> = env("PTP_PLANT_LAG");
    for (a, ax) in [&mut sim.x, &mut sim.y].into_iter().enumerate() {
        if let Some(f) = plant_hz {
            ax.mechanics.natural_frequency_hz = f;
            cfg.shaping.mode[a].frequency_hz = f;
        }
        if let Some(z) = plant_zeta {
            ax.mechanics.damping_ratio = z;
            cfg.shaping.mode[a].damping_ratio = z;
        }
        if let Some(l) = plant_lag {
            ax.driver.filter_time_constant_s = l;
            cfg.shaping.driver_lag_s[a] = l;
        }
    }
    if let Some(l) = env("PTP_STAGE_LAG") {
        // The lag the stage believes in, after PTP_PLANT_LAG: a mismatch.
        cfg.shaping.driver_lag_s = [l; AXES];
    }
    let mut plant = SimPlant::new(&sim, DT, seed);
    let mut stage = Stage::new(&cfg, plant.facts(), seed);
    let count_um = plant.facts().resolution_um;
    let window_um = 2.0 * count_um;
    // PTP_TRACE=1: the last TRACE_TICKS ticks are printed when a fault ends the run.
    let trace = env::<u32>("PTP_TRACE") == Some(1);
    let mut ring: Vec<String> = Vec::with_capacity(TRACE_TICKS);
    let mut tick = |stage: &mut Stage, plant: &mut SimPlant| {
        let t = runner::step(stage, plant, DT).tick;
        if trace {
            let k = stage.gain_scale();
            if ring.len() == TRACE_TICKS {
                ring.remove(0);
            }
            let s = &t.sample;
            let tp = plant.true_position_um();
            ring.push(format!(
                "{:.4} ref {:7.3} {:7.3} enc {:7.3} {:7.3} true {:7.3} {:7.3} duty {:.4} {:.4} ff {:.4} {:.4} p {:+.4} {:+.4} i {:+.4} {:+.4} k {:5.2} {:5.2}",
                s.t_s, s.reference_um[0], s.reference_um[1], s.position_um[0], s.position_um[1],
                tp[0], tp[1], s.duty[0], s.duty[1], s.lffc[0] + s.nn[0], s.lffc[1] + s.nn[1],
                s.p[0], s.p[1], s.i[0], s.i[1], k[0], k[1]
            ));
        }
        if let Some(StageEvent::Fault(f)) = t.event {
            for line in &ring {
                println!("{line}");
            }
            println!("FAULT {f} at t = {:.4} s", plant.time_s());
            std::process::exit(1);
        }
        t
    };
    stage.apply(Command::Drive { duty: [0.5; AXES] }).unwrap();
    for _ in 0..10_000 {
        tick(&mut stage, &mut plant);
    }
    stage.apply(Command::SetMode(Mode::Pi)).unwrap();
    stage.apply(Command::Servo(true)).unwrap();
    if mode.uses_lffc() {
        stage.apply(Command::Calibrate).unwrap();
        for _ in 0..400_000 {
            if let Some(StageEvent::CalibrationDone { .. }) = tick(&mut stage, &mut plant).event {
                break;
            }
        }
    }
    if sweep {
        // The hysteresis sweep and fit, as `calibrate --hysteresis` does (the fit off the tick).
        let mut fit_cfg = FitConfig::default();
        if let Some(g) = env("PTP_GRID") {
            fit_cfg.grid = g;
        }
        let swept = sweep_and_fit(&mut stage, 600_000, &fit_cfg, |s| tick(s, &mut plant).event)
            .expect("hysteresis sweep and fit");
        for (axis, fit) in swept.fit.fits.iter().enumerate() {
            let fit = fit.expect("both axes fitted");
            println!(
                "hysteresis fit axis {axis}: residual RMS {:.3} µm, max {:.3} µm; steepest \
                 ascending slope {:.1} µm/duty, least slope {:.1}",
                fit.rms_um,
                fit.max_um,
                fit.model.steepest_ascending_slope().unwrap_or(f64::NAN),
                fit.model.linear()
            );
            if env::<u32>("PTP_DUMP") == Some(2) {
                // The cells of more than 30 µm/duty, with the middles of their ramps up (α)
                // and down (β).
                let m = fit.model;
                println!(
                    "  u_min {:.4} step {:.4} grid {} linear {:.1}",
                    m.u_min(),
                    m.step(),
                    m.grid(),
                    m.linear()
                );
                let mut i = 0;
                for k in 0..m.grid() {
                    for q in 0..m.grid() - k {
                        let p = q + k;
                        let w = m.weights()[i];
                        if w > 30.0 {
                            let mid = |j: usize| m.u_min() + (j as f64 + 0.5) * m.step();
                            println!(
                                "  cell k {k} q {q}: alpha {:.3} beta {:.3} w {w:.1}",
                                mid(p),
                                mid(q)
                            );
                        }
                        i += 1;
                    }
                }
            }
            if env::<u32>("PTP_DUMP") == Some(1) {
                let m = fit.model;
                let top = m.u_min() + m.grid() as f64 * m.step();
                let mut st = m.state_at(top);
                m.observe(&mut st, m.u_min());
                for j in 0..=4 * m.grid() {
                    let u = m.u_min() + j as f64 * m.step() / 4.0;
                    m.observe(&mut st, u);
                    let (up, down) = m.secant_slopes(&st, u);
                    println!(
                        "  u {u:.4} y {:8.3} up {up:8.1} down {down:8.1}",
                        m.output(&st, u)
                    );
                }
            }
        }
    }
    if mode.uses_nn() {
        let train_s: f64 = env("PTP_TRAIN_S").unwrap_or(60.0);
        stage
            .apply(Command::StartTraining {
                axes: [true; AXES],
                budget_s: train_s,
            })
            .unwrap();
        for _ in 0..((train_s / DT) as usize + 100_000) {
            if let Some(StageEvent::TrainDone { .. }) = tick(&mut stage, &mut plant).event {
                break;
            }
        }
    }
    stage.apply(Command::SetMode(mode)).unwrap();
    stage
        .apply(Command::Move {
            target_um: [Some(9.0); AXES],
        })
        .unwrap();
    for _ in 0..5_000 {
        tick(&mut stage, &mut plant);
    }
    let ws = cfg.workspace;
    let mut rng = Rng::new(seed);
    let mut here = [9.0; AXES];
    let mut settles = Vec::new();
    let (mut worst_over, mut worst_over_true, mut dmin, mut dmax, mut vmax) =
        (0.0f64, 0.0f64, 1.0f64, 0.0f64, 0.0f64);
    let mut unsettled = 0;
    let show_move: Option<usize> = env("PTP_SHOW_MOVE");
    for move_index in 0..n_moves {
        let target = moves::random_target(&mut rng, here, &ws);
        stage
            .apply(Command::Move {
                target_um: [Some(target[0]), Some(target[1])],
            })
            .unwrap();
        let mut enc = Vec::with_capacity(ticks_per_move);
        let mut over = [0.0f64; AXES];
        let mut over_true = [0.0f64; AXES];
        let mut last_true = plant.true_position_um();
        let mut move_vmax = [0.0f64; AXES];
        for k in 0..ticks_per_move {
            let t = tick(&mut stage, &mut plant);
            let p = t.sample.position_um;
            enc.push(p);
            if show_move == Some(move_index) && k % 5 == 0 {
                let s = &t.sample;
                let tp = plant.true_position_um();
                println!(
                    "{:6.1} ms ref {:7.3} {:7.3} enc {:7.3} {:7.3} true {:7.3} {:7.3} duty {:.4} {:.4} ff {:.4} {:.4} p {:+.4} {:+.4} i {:+.4} {:+.4}",
                    k as f64 * DT * 1e3, s.reference_um[0], s.reference_um[1], p[0], p[1],
                    tp[0], tp[1], s.duty[0], s.duty[1], s.lffc[0] + s.nn[0], s.lffc[1] + s.nn[1],
                    s.p[0], s.p[1], s.i[0], s.i[1]
                );
            }
            let tp = plant.true_position_um();
            for a in 0..AXES {
                let dir = (target[a] - here[a]).signum();
                over_true[a] = over_true[a].max(dir * (tp[a] - target[a]));
                if k + 1 >= MEAN_TICKS {
                    let m: f64 = enc[k + 1 - MEAN_TICKS..=k]
                        .iter()
                        .map(|e| e[a])
                        .sum::<f64>()
                        / MEAN_TICKS as f64;
                    over[a] = over[a].max(dir * (m - target[a]));
                }
                dmin = dmin.min(t.duty[a]);
                dmax = dmax.max(t.duty[a]);
                move_vmax[a] = move_vmax[a].max((tp[a] - last_true[a]).abs() / DT);
            }
            last_true = tp;
        }
        vmax = vmax.max(move_vmax[0].max(move_vmax[1]));
        // Settled: the first tick that starts HOLD_TICKS readings in the window.
        let s = moves::settle_time(&enc, target, window_um, HOLD_TICKS, DT);
        match s {
            Some(s) => settles.push(s),
            None => unsettled += 1,
        }
        let o = over[0].max(over[1]);
        worst_over = worst_over.max(o);
        worst_over_true = worst_over_true.max(over_true[0].max(over_true[1]));
        if verbose {
            println!(
                "{:5.2},{:5.2} -> {:5.2},{:5.2}: settle {} over {:.3} (true {:.3}) µm, \
                 peak true speed {:.0} / {:.0} µm/s",
                here[0],
                here[1],
                target[0],
                target[1],
                s.map_or("   --   ".to_string(), |s| format!("{:6.2} ms", s * 1e3)),
                o,
                over_true[0].max(over_true[1]),
                move_vmax[0],
                move_vmax[1]
            );
        }
        here = target;
    }
    settles.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let pct = |q: f64| {
        settles
            .get(((settles.len() as f64 - 1.0) * q).round() as usize)
            .map_or(f64::NAN, |s| s * 1e3)
    };
    println!(
        "{mode} shaper {} v {:.0} gain schedule {} model feedback {}: {n_moves} moves, {unsettled} unsettled; settle \
         median {:.2} ms, p90 {:.2}, max {:.2}; overshoot (1 ms mean) {:.3} µm = {:.2} counts, \
         true {:.3} µm; duty {:.3}..{:.3}; peak true speed {:.0} µm/s",
        cfg.shaping.shaper,
        cfg.profile
            .limits(cfg.encoder_max_speed_um_per_s, cfg.shaping.driver_lag_s[0])
            .max_velocity_um_per_s,
        if sweep && cfg.gain_schedule.enabled {
            "on"
        } else {
            "off"
        },
        if sweep
            && cfg.model_feedback.enabled
            && (mode.uses_pim() || cfg.model_feedback.other_modes)
        {
            "on"
        } else {
            "off"
        },
        pct(0.5),
        pct(0.9),
        pct(1.0),
        worst_over,
        worst_over / count_um,
        worst_over_true,
        dmin,
        dmax,
        vmax
    );
}
