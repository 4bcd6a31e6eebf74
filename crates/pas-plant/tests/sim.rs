//! The default simulated stage against the paper's section 2, by the paper's procedures on the
//! full simulator (driver filter, hysteresis, creep, mechanics, encoder with noise): slow duty
//! ramps for the branches, and a PI servo for "the duty that holds X after this history".
//! Also: determinism, input validation, ringing, creep and the encoder's speed limit.

use pas_plant::calibration::{FIG5_HIGH_UM, FIG5_LOW_UM, LFFC_DUTY_AT_10};
use pas_plant::sim::{SimConfig, SimPlant};
use pas_plant::{Plant, PlantErrorKind};

const PERIOD_S: f64 = 1e-4;
/// Quasi-static ramp rate, duty per second (0.1: a full stroke in 10 s).
const RAMP_DUTY_PER_S: f64 = 0.1;
/// Tolerances of the section-2 reproduction (issue 3).
const DUTY_TOL: f64 = 0.05;
const POSITION_TOL_UM: f64 = 1.0;

struct Bench {
    plant: SimPlant,
    axis: usize,
    duty: f64,
}

impl Bench {
    fn new(axis: usize) -> Bench {
        Bench {
            plant: SimPlant::new(&SimConfig::default(), PERIOD_S, 7),
            axis,
            duty: 0.0,
        }
    }

    fn position(&mut self) -> f64 {
        self.plant.read_positions().unwrap()[self.axis]
    }

    fn tick(&mut self, duty: f64) {
        self.duty = duty.clamp(0.0, 1.0);
        let mut d = [0.5; 2];
        d[self.axis] = self.duty;
        self.plant.write_duties(d).unwrap();
    }

    /// Ramps the duty towards `to` until `stop(position)` holds or `to` is reached; returns
    /// the duty at the stop.
    fn ramp_until(&mut self, to: f64, mut stop: impl FnMut(f64, f64) -> bool) -> f64 {
        let step = RAMP_DUTY_PER_S * PERIOD_S;
        for _ in 0..2_000_000 {
            let p = self.position();
            if stop(self.duty, p) || self.duty == to {
                return self.duty;
            }
            let next = if to > self.duty {
                (self.duty + step).min(to)
            } else {
                (self.duty - step).max(to)
            };
            self.tick(next);
        }
        panic!("ramp did not finish");
    }

    fn hold(&mut self, seconds: f64) {
        for _ in 0..(seconds / PERIOD_S) as usize {
            self.tick(self.duty);
        }
    }

    /// PI servo (written here, not the project's controller): a reference ramp at 5 µm/s from
    /// the current position to `target_um`, then a hold; returns the mean duty over the last
    /// 0.2 s of the hold. Integral-dominated (as the hysteresis demands), no overshoot on any
    /// branch slope of this stage.
    fn servo_to(&mut self, target_um: f64) -> f64 {
        let (kp, ki) = (2e-4, 1.0); // duty/µm, duty/(µm·s)
        let rate = 5.0;
        let mut reference = self.position();
        let mut integral = self.duty;
        let ramp_s = (target_um - reference).abs() / rate;
        let total = ((ramp_s + 1.5) / PERIOD_S) as usize;
        let avg_from = total - (0.2 / PERIOD_S) as usize;
        let mut sum = 0.0;
        for k in 0..total {
            let step = rate * PERIOD_S;
            reference = if target_um > reference {
                (reference + step).min(target_um)
            } else {
                (reference - step).max(target_um)
            };
            let e = reference - self.position();
            integral = (integral + ki * e * PERIOD_S).clamp(0.0, 1.0);
            self.tick(integral + kp * e);
            if k >= avg_from {
                sum += self.duty;
            }
        }
        let held = self.position();
        assert!(
            (held - target_um).abs() < 0.2,
            "servo did not settle at {target_um} µm: {held}"
        );
        sum / (total - avg_from) as f64
    }
}

fn assert_near(what: &str, got: f64, paper: f64, tol: f64) {
    println!("{what}: ours {got:.3}, paper {paper}");
    assert!(
        (got - paper).abs() <= tol,
        "{what}: got {got:.3}, paper {paper} ± {tol}"
    );
}

/// Fig. 5: up to 16 µm, down to 2 µm, trajectory 1 up to 16 µm, trajectory 2 down to 2 µm,
/// by slow duty ramps. Returns (d_low, d_high, traj1 at 0.59, traj2 at 0.59).
fn fig5_loop(b: &mut Bench) -> (f64, f64, f64, f64) {
    b.ramp_until(1.0, |_, p| p >= FIG5_HIGH_UM);
    b.ramp_until(0.0, |_, p| p <= FIG5_LOW_UM);
    b.ramp_until(LFFC_DUTY_AT_10, |_, _| false);
    let traj1_059 = b.position();
    let d_high = b.ramp_until(1.0, |_, p| p >= FIG5_HIGH_UM);
    b.ramp_until(LFFC_DUTY_AT_10, |_, _| false);
    let traj2_059 = b.position();
    let d_low = b.ramp_until(0.0, |_, p| p <= FIG5_LOW_UM);
    (d_low, d_high, traj1_059, traj2_059)
}

#[test]
fn fig5_lffc_positions_and_line() {
    for axis in [0, 1] {
        let mut b = Bench::new(axis);
        let (d_low, d_high, t1, t2) = fig5_loop(&mut b);
        println!("axis {axis}: LFFC points (2 µm, {d_low:.3}), (16 µm, {d_high:.3})");
        assert_near("trajectory 1 at duty 0.59, µm", t1, 6.4, POSITION_TOL_UM);
        assert_near("trajectory 2 at duty 0.59, µm", t2, 13.8, POSITION_TOL_UM);
        let lffc_10 =
            d_low + (d_high - d_low) * (10.0 - FIG5_LOW_UM) / (FIG5_HIGH_UM - FIG5_LOW_UM);
        assert_near("LFFC duty at 10 µm", lffc_10, 0.59, DUTY_TOL);
    }
}

/// The paper's own reading of Fig. 5: the LFFC's duty for 10 µm (0.59) applied at once from
/// each turning point, then left to settle.
#[test]
fn fig5_lffc_steps_from_the_turning_points() {
    for axis in [0, 1] {
        let mut b = Bench::new(axis);
        b.ramp_until(1.0, |_, p| p >= FIG5_HIGH_UM);
        b.ramp_until(0.0, |_, p| p <= FIG5_LOW_UM);
        let mut from_low = Bench {
            plant: b.plant.clone(),
            axis,
            duty: b.duty,
        };
        b.ramp_until(1.0, |_, p| p >= FIG5_HIGH_UM);
        let mut from_high = b;
        for (bench, paper) in [(&mut from_low, 6.4), (&mut from_high, 13.8)] {
            bench.tick(LFFC_DUTY_AT_10);
            bench.hold(1.0);
            let p = bench.position();
            assert_near("LFFC step to duty 0.59, µm", p, paper, POSITION_TOL_UM);
        }
    }
}

#[test]
fn fig5_duties_holding_10um() {
    for axis in [0, 1] {
        // Trajectory 1: the loop's bottom (2 µm, reached from 16 µm), then servo up to 10.
        let mut b = Bench::new(axis);
        b.ramp_until(1.0, |_, p| p >= FIG5_HIGH_UM);
        b.ramp_until(0.0, |_, p| p <= FIG5_LOW_UM);
        b.hold(0.3);
        let d1 = b.servo_to(10.0);
        assert_near("duty holding 10 µm on trajectory 1", d1, 0.75, DUTY_TOL);
        // Trajectory 2: the loop's top (16 µm, reached from 2 µm), then servo down to 10.
        let mut b = Bench::new(axis);
        b.ramp_until(1.0, |_, p| p >= FIG5_HIGH_UM);
        b.ramp_until(0.0, |_, p| p <= FIG5_LOW_UM);
        b.ramp_until(1.0, |_, p| p >= FIG5_HIGH_UM);
        b.hold(0.3);
        let d2 = b.servo_to(10.0);
        assert_near("duty holding 10 µm on trajectory 2", d2, 0.48, DUTY_TOL);
    }
}

#[test]
fn fig4_six_ptp_moves_reach_15um_with_different_duties() {
    for axis in [0, 1] {
        let mut b = Bench::new(axis);
        let up = b.servo_to(15.0); // 0 → 15
        b.ramp_until(1.0, |_, _| false); // 15 → 30 (duty 1: the top of the stroke)
        b.hold(0.5);
        assert!(b.position() > 28.5, "top of the stroke: {}", b.position());
        let down = b.servo_to(15.0); // 30 → 15
        b.servo_to(10.0); // 15 → 10
        let from_10 = b.servo_to(15.0); // 10 → 15
        assert_near("duty at 15 µm from below", up, 0.79, DUTY_TOL);
        assert_near("duty at 15 µm from the top", down, 0.55, DUTY_TOL);
        assert_near("duty at 15 µm from 10 µm", from_10, 0.65, DUTY_TOL);
    }
}

#[test]
fn starts_at_zero_and_the_major_loop_spans_the_stroke() {
    let mut b = Bench::new(0);
    assert_eq!(b.position(), 0.0);
    b.ramp_until(1.0, |_, _| false);
    b.hold(2.0);
    let top = b.plant.true_position_um()[0];
    assert!((top - 30.0).abs() < 0.3, "top {top}");
    b.ramp_until(0.0, |_, _| false);
    b.hold(2.0);
    let bottom = b.plant.true_position_um()[0];
    assert!(bottom.abs() < 0.3, "bottom {bottom}");
}

#[test]
fn axes_are_similar_but_not_identical() {
    let cfg = SimConfig::default();
    assert_ne!(cfg.x, cfg.y);
    let mut p = SimPlant::new(&cfg, PERIOD_S, 1);
    for _ in 0..20_000 {
        p.write_duties([0.7, 0.7]).unwrap();
    }
    let [x, y] = p.true_position_um();
    assert!((x - y).abs() > 0.05 && (x - y).abs() < 3.0, "x {x}, y {y}");
}

fn drive(p: &mut SimPlant, ticks: usize) -> Vec<[f64; 2]> {
    (0..ticks)
        .map(|k| {
            let t = k as f64 * PERIOD_S;
            let d = [
                0.5 + 0.4 * (2.0 * std::f64::consts::PI * 3.0 * t).sin(),
                0.5 + 0.3 * (2.0 * std::f64::consts::PI * 1.7 * t).cos(),
            ];
            p.write_duties(d).unwrap();
            // The first tick steps Y from 0 to 0.8: an overspeed read error, deterministic too.
            p.read_positions().unwrap_or([-1.0e9; 2])
        })
        .collect()
}

#[test]
fn deterministic_for_a_seed() {
    let cfg = SimConfig::default();
    let a = drive(&mut SimPlant::new(&cfg, PERIOD_S, 42), 5000);
    let b = drive(&mut SimPlant::new(&cfg, PERIOD_S, 42), 5000);
    assert!(a
        .iter()
        .zip(&b)
        .all(|(x, y)| x[0].to_bits() == y[0].to_bits() && x[1].to_bits() == y[1].to_bits()));
    let c = drive(&mut SimPlant::new(&cfg, PERIOD_S, 43), 5000);
    assert_ne!(a, c, "a different seed gives different read noise");
}

#[test]
fn bad_duties_are_refused_and_change_nothing() {
    let mut p = SimPlant::new(&SimConfig::default(), PERIOD_S, 1);
    for _ in 0..100 {
        p.write_duties([0.6, 0.4]).unwrap();
    }
    let before = (
        p.true_position_um(),
        p.time_s(),
        p.read_positions().unwrap(),
    );
    for bad in [
        [1.01, 0.5],
        [0.5, -0.01],
        [f64::NAN, 0.5],
        [0.5, f64::INFINITY],
    ] {
        let e = p.write_duties(bad).unwrap_err();
        assert_eq!(e.kind(), PlantErrorKind::OutOfRange);
        assert!(e.axis.is_some());
        assert_eq!(
            (
                p.true_position_um(),
                p.time_s(),
                p.read_positions().unwrap()
            ),
            before
        );
    }
    // Both axes are checked before either moves.
    assert!(p.write_duties([0.7, 2.0]).is_err());
    assert_eq!(p.true_position_um(), before.0);
}

#[test]
fn the_mode_is_lightly_damped() {
    // Without the driver's filter a duty step rings the 600 Hz, ζ = 0.05 mode.
    let mut cfg = SimConfig::default();
    cfg.x.driver.filter_time_constant_s = 0.0;
    cfg.x.encoder.overspeed_is_error = false;
    let mut p = SimPlant::new(&cfg, PERIOD_S, 1);
    for _ in 0..5000 {
        p.write_duties([0.45, 0.45]).unwrap();
    }
    let start = p.true_position_um()[0];
    let mut peak = start;
    for _ in 0..200 {
        p.write_duties([0.6, 0.45]).unwrap();
        peak = peak.max(p.true_position_um()[0]);
    }
    for _ in 0..5000 {
        p.write_duties([0.6, 0.45]).unwrap();
    }
    let end = p.true_position_um()[0];
    let overshoot = (peak - end) / (end - start);
    assert!(end > start + 1.0);
    assert!(overshoot > 0.3, "overshoot {overshoot}");
}

/// Peak position while an integral servo moves the X axis from 10 to 15 µm (upward branch,
/// the steep part of the loop) with a reference step, and whether the encoder lost track
/// (the servo rang the stage faster than 6.1 mm/s).
fn integral_servo_peak_um(ki: f64) -> (f64, bool) {
    let mut b = Bench::new(0);
    b.servo_to(10.0);
    let mut integral = b.duty;
    let mut peak: f64 = 0.0;
    for _ in 0..10_000 {
        let Ok(pos) = b.plant.read_positions() else {
            return (peak, true);
        };
        integral = (integral + ki * (15.0 - pos[0]) * PERIOD_S).clamp(0.0, 1.0);
        b.tick(integral);
        peak = peak.max(b.plant.true_position_um()[0]);
    }
    (peak, false)
}

#[test]
fn a_too_aggressive_servo_overshoots_or_loses_the_encoder() {
    let (gentle, gentle_lost) = integral_servo_peak_um(0.5);
    let (hot, hot_lost) = integral_servo_peak_um(4.0);
    let (wild, wild_lost) = integral_servo_peak_um(8.0);
    println!(
        "peak: ki 0.5 {gentle:.2} µm, ki 4 {hot:.2} µm, ki 8 {wild:.2} µm (lost: {wild_lost})"
    );
    assert!(
        !gentle_lost && gentle < 15.15,
        "gentle servo overshoots: {gentle}"
    );
    assert!(!hot_lost && hot > 15.5, "ki 4 does not overshoot: {hot}");
    assert!(wild_lost, "ki 8 rings the stage past the encoder's speed");
}

#[test]
fn creep_drifts_about_a_percent_per_decade() {
    let mut p = SimPlant::new(&SimConfig::default(), PERIOD_S, 1);
    let at = |p: &mut SimPlant, until_s: f64| {
        while p.time_s() < until_s {
            p.write_duties([0.8, 0.5]).unwrap();
        }
        p.true_position_um()[0]
    };
    let x_01 = at(&mut p, 0.1);
    let x_1 = at(&mut p, 1.0);
    let x_10 = at(&mut p, 10.0);
    let step = x_10;
    for (a, b) in [(x_01, x_1), (x_1, x_10)] {
        let per_decade = (b - a) / step;
        assert!(
            per_decade > 0.004 && per_decade < 0.02,
            "drift {per_decade} of the step per decade"
        );
    }
}

#[test]
fn encoder_loses_counts_beyond_its_speed_limit() {
    // A slow move: no counts lost, reading within a count (and the noise) of the truth.
    let mut p = SimPlant::new(&SimConfig::default(), PERIOD_S, 1);
    for k in 0..50_000 {
        let d = 0.8 * k as f64 / 50_000.0;
        p.write_duties([d, d]).unwrap();
    }
    assert_eq!(p.lost_counts(), [0, 0]);
    let read = p.read_positions().unwrap()[0];
    assert!((read - p.true_position_um()[0]).abs() < 0.3);
    // A full-stroke step drives the scale far faster than 6.1 mm/s: counts are lost for
    // good, and the decoder's error flag fails the next read (once).
    let mut p = SimPlant::new(&SimConfig::default(), PERIOD_S, 1);
    for _ in 0..20_000 {
        p.write_duties([1.0, 0.0]).unwrap();
    }
    assert!(p.lost_counts()[0] > 0);
    assert!(p.illegal_transitions()[0] > 0);
    assert_eq!(p.lost_counts()[1], 0);
    let e = p.read_positions().unwrap_err();
    assert_eq!(e.kind(), PlantErrorKind::Read);
    assert_eq!(e.axis, Some(0));
    let read = p.read_positions().unwrap()[0];
    assert!(
        (read - p.true_position_um()[0]).abs() > 1.0,
        "the reading keeps the lost counts as an offset"
    );
    // With the flag off the counts are lost silently.
    let mut cfg = SimConfig::default();
    cfg.x.encoder.overspeed_is_error = false;
    let mut p = SimPlant::new(&cfg, PERIOD_S, 1);
    for _ in 0..20_000 {
        p.write_duties([1.0, 0.0]).unwrap();
        p.read_positions().unwrap();
    }
    assert!(p.lost_counts()[0] > 0);
}

#[test]
fn slow_motion_does_not_depend_on_the_tick_period() {
    // The same 4 s duty ramp (0 → 0.8 → 0.4) at 20 kHz, 10 kHz and 1 kHz (below the mode's
    // Nyquist rate: exact discretisation keeps it stable) ends at the same place.
    let end_at = |period_s: f64| {
        let mut p = SimPlant::new(&SimConfig::default(), period_s, 1);
        let n = (2.0 / period_s).round() as usize;
        for k in 1..=n {
            let d = 0.8 * k as f64 / n as f64;
            p.write_duties([d, d]).unwrap();
        }
        for k in 1..=n {
            let d = 0.8 - 0.4 * k as f64 / n as f64;
            p.write_duties([d, d]).unwrap();
        }
        p.true_position_um()
    };
    let reference = end_at(1e-4);
    for period_s in [5e-5, 1e-3] {
        let e = end_at(period_s);
        for axis in 0..2 {
            assert!(
                (e[axis] - reference[axis]).abs() < 0.05,
                "period {period_s}: {e:?} vs {reference:?}"
            );
        }
    }
}
