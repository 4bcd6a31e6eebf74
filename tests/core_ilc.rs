//! Iterative learning on repeated trajectories ([`pas::core::ilc`], `track --learn`) on the
//! default simulated stage, calibrated, with the default `[stage.learn]`, in simulated time:
//! - in `pi-lffc`, 100 periods of the paper's circle (r = 7.5 µm, 2 Hz) and 100 periods of
//!   a 20 Hz sine (5 µm around the centre on both axes): the learning converges (the max
//!   error falls well below the first period's) and, once converged, no period's max error
//!   grows beyond the converged level by more than the encoder's noise (two counts), nor its
//!   RMS by more than one count;
//! - the learned correction is kept by the stage, serves the same trajectory (applied
//!   unchanged it tracks as well as the last learned periods) and is refused for another;
//! - issue 11's goals, in `pi-pim` (after the stage's hysteresis sweep and fit): the circle
//!   within 0.25 µm max error within 20 periods (and within 0.30 µm in each of periods
//!   16–20), the 20 Hz sine within 0.5 µm in each of periods 41–50, its RMS error below 0.7
//!   of the first period's; that sine's correction applied unchanged for 30 periods (as
//!   `experiment`'s comparison measures it) is within a count of the last learned periods in
//!   every period, the first included.

mod common;

use common::sim::{calibrated, tick, DT};
use pas::core::hysteresis::{sweep_and_fit, FitConfig};
use pas::core::stage::{Command, CommandError, Stage, StageEvent, Trajectory};
use pas::core::{Mode, AXES};
use pas::plant::sim::SimPlant;

/// One encoder count, µm.
const COUNT_UM: f64 = 0.061;

/// Per measured period: (max error per axis, RMS error per axis), µm.
type Periods = Vec<([f64; AXES], [f64; AXES])>;

/// Runs `traj` learning (or applying) to its end; returns its periods.
fn run(stage: &mut Stage, plant: &mut SimPlant, traj: Trajectory, learn: bool) -> Periods {
    stage.apply(Command::LearnTrack { traj, learn }).unwrap();
    let mut periods = Vec::new();
    let max_ticks = ((traj.cycles() + 6.0) / traj.freq_hz() / DT) as usize + 100_000;
    for _ in 0..max_ticks {
        match tick(stage, plant) {
            Some(StageEvent::LearnCycle {
                cycle,
                max_error_um,
                rms_error_um,
                ..
            }) => {
                assert_eq!(cycle as usize, periods.len() + 1);
                periods.push((max_error_um, rms_error_um));
            }
            Some(StageEvent::TrackDone { .. }) => return periods,
            _ => {}
        }
    }
    panic!("the trajectory did not end in {max_ticks} ticks");
}

/// Runs `traj` as a plain track (no correction) to its end.
fn plain(stage: &mut Stage, plant: &mut SimPlant, traj: Trajectory) {
    stage.apply(Command::Track(traj)).unwrap();
    let max_ticks = ((traj.cycles() + 6.0) / traj.freq_hz() / DT) as usize + 100_000;
    for _ in 0..max_ticks {
        if let Some(StageEvent::TrackDone { .. }) = tick(stage, plant) {
            return;
        }
    }
    panic!("the track did not end in {max_ticks} ticks");
}

fn worst(p: &([f64; AXES], [f64; AXES])) -> (f64, f64) {
    (p.0[0].max(p.0[1]), p.1[0].max(p.1[1]))
}

/// Converged by period `converged_by`: from there on no period's max error exceeds the
/// best max error seen from `converged_by` up to it by more than two counts, nor its RMS the
/// best RMS by more than one count.
fn assert_no_growth(name: &str, periods: &Periods, converged_by: usize) {
    let (mut best_max, mut best_rms) = (f64::INFINITY, f64::INFINITY);
    for (k, p) in periods.iter().enumerate().skip(converged_by - 1) {
        let (m, r) = worst(p);
        best_max = best_max.min(m);
        best_rms = best_rms.min(r);
        assert!(
            m <= best_max + 2.0 * COUNT_UM && r <= best_rms + COUNT_UM,
            "{name}: period {} grew to max {m:.3} / rms {r:.3} µm from {best_max:.3} / \
             {best_rms:.3} µm",
            k + 1
        );
    }
}

fn circle(cycles: f64) -> Trajectory {
    Trajectory::Circle {
        radius_um: 7.5,
        freq_hz: 2.0,
        center_um: [9.25; AXES],
        cycles,
    }
}

fn sine(freq_hz: f64, cycles: f64) -> Trajectory {
    Trajectory::Sine {
        amplitude_um: [5.0; AXES],
        freq_hz,
        center_um: [9.25; AXES],
        phase_rad: [0.0; AXES],
        cycles,
    }
}

fn print(name: &str, periods: &Periods) {
    for (k, p) in periods.iter().enumerate() {
        let (m, r) = worst(p);
        println!("{name} period {:3}: max {m:.3} µm, rms {r:.3} µm", k + 1);
    }
}

#[test]
fn a_hundred_circle_periods_converge_and_never_grow() {
    let (mut stage, mut plant) = calibrated(3);
    let periods = run(&mut stage, &mut plant, circle(100.0), true);
    print("circle 2 Hz", &periods);
    assert_eq!(periods.len(), 100);
    let (first, _) = worst(&periods[0]);
    let (at_30, _) = worst(&periods[29]);
    assert!(
        at_30 < 0.3 * first,
        "not converged: {first:.3} -> {at_30:.3} µm"
    );
    assert_no_growth("circle 2 Hz", &periods, 30);

    // Kept by the stage; applied unchanged to the same circle (another number of cycles) it
    // tracks about as well as the last learned periods.
    let learned = *stage.learned().expect("the stage keeps the correction");
    assert_eq!(learned.periods, 100);
    let (last, _) = worst(&periods[99]);
    let applied = run(&mut stage, &mut plant, circle(5.0), false);
    for p in &applied {
        let (m, _) = worst(p);
        assert!(
            m <= last + 2.0 * COUNT_UM,
            "applied: {m:.3} µm vs learned {last:.3} µm"
        );
    }
    assert_eq!(
        stage.learned().map(|l| l.periods),
        Some(100),
        "applying learns nothing"
    );

    // Refused for another trajectory (another frequency, another radius) and another mode.
    let mut other = circle(5.0);
    if let Trajectory::Circle { freq_hz, .. } = &mut other {
        *freq_hz = 2.5;
    }
    for traj in [other, sine(2.0, 5.0)] {
        let e = stage
            .apply(Command::LearnTrack { traj, learn: false })
            .unwrap_err();
        assert!(matches!(e, CommandError::BadRequest(m) if m.contains("another trajectory")));
    }
    stage.apply(Command::SetMode(Mode::Pi)).unwrap();
    assert!(stage
        .apply(Command::LearnTrack {
            traj: circle(5.0),
            learn: false
        })
        .is_err());
}

/// [`calibrated`], then the stage's hysteresis sweep and the fit of both axes (as
/// `calibrate --hysteresis` does), in `pi-pim`.
fn pim(seed: u64) -> (Stage, SimPlant) {
    let (mut stage, mut plant) = calibrated(seed);
    stage.apply(Command::SetMode(Mode::Pi)).unwrap();
    sweep_and_fit(&mut stage, 600_000, &FitConfig::default(), |s| {
        tick(s, &mut plant)
    })
    .expect("the hysteresis sweep ends in 60 s and fits");
    stage.apply(Command::SetMode(Mode::PiPim)).unwrap();
    (stage, plant)
}

#[test]
fn a_hundred_20_hz_sine_periods_converge_and_never_grow() {
    let (mut stage, mut plant) = calibrated(3);
    let periods = run(&mut stage, &mut plant, sine(20.0, 100.0), true);
    print("sine 20 Hz", &periods);
    assert_eq!(periods.len(), 100);
    let (first, _) = worst(&periods[0]);
    let (at_60, _) = worst(&periods[59]);
    assert!(
        at_60 < 0.2 * first,
        "not converged: {first:.3} -> {at_60:.3} µm"
    );
    assert_no_growth("sine 20 Hz", &periods, 60);
}

/// Issue 11's goal for the circle: max error ≤ 0.25 µm within 20 periods.
#[test]
fn in_pi_pim_the_circle_is_learned_to_a_quarter_micron_within_20_periods() {
    let (mut stage, mut plant) = pim(3);
    let periods = run(&mut stage, &mut plant, circle(20.0), true);
    print("circle 2 Hz pi-pim", &periods);
    assert_eq!(periods.len(), 20);
    let best = periods
        .iter()
        .map(|p| worst(p).0)
        .fold(f64::INFINITY, f64::min);
    assert!(best <= 0.25, "best period {best:.3} µm");
    for (k, p) in periods.iter().enumerate().skip(15) {
        let (m, _) = worst(p);
        assert!(m <= 0.30, "period {}: {m:.3} µm", k + 1);
    }
}

/// Issue 11's goal for the 20 Hz sine: max error ≤ 0.5 µm within 50 periods. The inverse
/// model alone starts near it; the learning halves the RMS error and holds the max.
#[test]
fn in_pi_pim_the_20_hz_sine_is_learned_to_half_a_micron_within_50_periods() {
    let (mut stage, mut plant) = pim(3);
    let periods = run(&mut stage, &mut plant, sine(20.0, 50.0), true);
    print("sine 20 Hz pi-pim", &periods);
    assert_eq!(periods.len(), 50);
    for (k, p) in periods.iter().enumerate().skip(40) {
        let (m, _) = worst(p);
        assert!(m <= 0.5, "period {}: {m:.3} µm", k + 1);
    }
    let (_, rms_first) = worst(&periods[0]);
    let (_, rms_last) = worst(&periods[49]);
    assert!(
        rms_last < 0.7 * rms_first,
        "rms {rms_first:.3} -> {rms_last:.3} µm"
    );
}

/// A correction learned over 50 periods of the 20 Hz sine and then applied unchanged (30
/// periods, as the comparison in `docs/results.md` measures it) tracks as well as the last
/// learned periods from its first period on: the ramp-in carries the PI's integral to where
/// the learned periods held it. Without that the integral started from its value at rest
/// and the first applied period reached 0.75 µm (the learned ones 0.49 µm at most).
#[test]
fn in_pi_pim_a_learned_20_hz_sine_applied_unchanged_tracks_as_the_last_learned_periods() {
    let (mut stage, mut plant) = pim(3);
    let learned = run(&mut stage, &mut plant, sine(20.0, 50.0), true);
    print("sine 20 Hz pi-pim learning", &learned);
    let last = learned[40..]
        .iter()
        .map(|p| worst(p).0)
        .fold(0.0f64, f64::max);
    assert!(
        stage.learned().and_then(|l| l.integral_duty).is_some(),
        "the learned integral is kept"
    );
    let applied = run(&mut stage, &mut plant, sine(20.0, 30.0), false);
    print("sine 20 Hz pi-pim applied", &applied);
    assert_eq!(applied.len(), 30);
    for (k, p) in applied.iter().enumerate() {
        let (m, _) = worst(p);
        assert!(
            m <= last + COUNT_UM,
            "applied period {}: {m:.3} µm, the last learned periods {last:.3} µm",
            k + 1
        );
    }
}

/// Issue 11's 20 Hz goal as `experiment`'s comparison reaches it: there the `pi-pim` stage
/// has run the trajectories as plain tracks before it learns, and a plain 20 Hz track leaves
/// the first learned period at 0.9 µm instead of 0.5. With the whole table updated at each
/// period's end and the change at that phase handed to the PI's integral, the learning then
/// settled into a period-two oscillation at the hand-over (the table's change correlated
/// −1.00 with the previous period's, 0.004 duty at the period's start) and its last ten
/// periods reached 0.55–0.62 µm on every seed (RMS 0.16–0.20, twice a fresh stage's).
/// Updated bin by bin, the learning of seeds 1–3 stays within 0.5 µm in periods 41–50, and
/// so does its correction applied unchanged for 30 periods (as the comparison measures it)
/// in every period: the ramp-in carries the PI's integral to the learned one including what
/// the PI integrates along the ramp (carried by the share alone, the integral started the
/// first applied period 0.002 duty above it, and that period reached 0.55 µm on the ridge).
#[test]
fn in_pi_pim_after_a_plain_20_hz_track_the_20_hz_sine_is_learned_and_applied_within_half_a_micron()
{
    for seed in 1..=3 {
        let (mut stage, mut plant) = pim(seed);
        plain(&mut stage, &mut plant, sine(20.0, 30.0));
        let periods = run(&mut stage, &mut plant, sine(20.0, 50.0), true);
        let name = format!("seed {seed}: sine 20 Hz pi-pim after a plain track");
        print(&name, &periods);
        assert_eq!(periods.len(), 50);
        for (k, p) in periods.iter().enumerate().skip(40) {
            let (m, r) = worst(p);
            assert!(m <= 0.5, "{name}: period {}: {m:.3} µm", k + 1);
            assert!(r <= 0.12, "{name}: period {}: rms {r:.3} µm", k + 1);
        }
        let applied = run(&mut stage, &mut plant, sine(20.0, 30.0), false);
        print(&format!("{name}, applied"), &applied);
        assert_eq!(applied.len(), 30);
        for (k, p) in applied.iter().enumerate() {
            let (m, _) = worst(p);
            assert!(m <= 0.5, "{name}: applied period {}: {m:.3} µm", k + 1);
        }
    }
}
