//! Unit tests of the analysis on synthetic data: exact and noisy responses of known models,
//! an overdamped plant, the relay's ultimate point and the PI rules, the sine fit.

use super::*;
use crate::rng::Rng;

const DELAY_S: f64 = 5e-5;

/// Points of the model `[K, τ, fn, ζ]` on a grid like the activity's (a log grid and a fine
/// one around fn), each with relative complex noise `noise` (1σ).
fn synthetic(p: [f64; 4], noise: f64, seed: u64) -> Vec<ResponsePoint> {
    let mut rng = Rng::new(seed);
    let mut f: Vec<f64> = (0..40)
        .map(|i| 50.0 * (2500.0f64 / 50.0).powf(i as f64 / 39.0))
        .collect();
    for i in 0..24 {
        f.push(p[2] * (0.85 + 0.3 * i as f64 / 23.0));
    }
    f.iter()
        .map(|&f| {
            let g = model(p, DELAY_S, f);
            let e = Complex::new(rng.normal(), rng.normal()) * (noise / 2f64.sqrt());
            let g = g * (Complex::new(1.0, 0.0) + e);
            ResponsePoint {
                frequency_hz: f,
                gain_re: g.re,
                gain_im: g.im,
                std_err: noise * g.norm(),
                excitation_duty: 0.01,
                amplitude_um: 0.01 * g.norm(),
                converged: true,
            }
        })
        .collect()
}

fn close(what: &str, got: f64, want: f64, rel: f64) {
    assert!(
        (got - want).abs() <= rel * want.abs(),
        "{what}: {got} vs {want} (allowed {:.1}%)",
        rel * 100.0
    );
}

#[test]
fn fits_exact_responses_of_variants() {
    for (k, tau, fnat, z) in [
        (6.6, 1.25e-3, 600.0, 0.05),
        (6.6, 1.25e-3, 300.0, 0.01),
        (30.0, 0.5e-3, 1200.0, 0.1),
        (200.0, 3e-3, 450.0, 0.02),
        (6.6, 0.0, 800.0, 0.05),
    ] {
        let pts = synthetic([k, tau, fnat, z], 0.0, 1);
        let m = fit_model(&pts, Delay::Given(DELAY_S)).unwrap();
        close("K", m.gain_um_per_duty.value, k, 1e-4);
        close("fn", m.frequency_hz.value, fnat, 1e-4);
        close("zeta", m.damping_ratio.value, z, 1e-3);
        assert!((m.driver_lag_s.value - tau).abs() < 1e-6, "{m:?}");
        assert!(m.rms < 1e-3, "{m:?}");
    }
}

#[test]
fn noisy_responses_are_fitted_within_their_uncertainty() {
    let truth = [6.6, 1.25e-3, 600.0, 0.05];
    for seed in 1..=5 {
        let pts = synthetic(truth, 0.03, seed);
        let m = fit_model(&pts, Delay::Given(DELAY_S)).unwrap();
        for (what, e, t) in [
            ("K", m.gain_um_per_duty, truth[0]),
            ("tau", m.driver_lag_s, truth[1]),
            ("fn", m.frequency_hz, truth[2]),
            ("zeta", m.damping_ratio, truth[3]),
        ] {
            assert!(e.sigma > 0.0 && e.sigma.is_finite(), "{what}: {e:?}");
            assert!(
                (e.value - t).abs() <= 4.0 * e.sigma,
                "{what}: {} vs {t}, σ {}",
                e.value,
                e.sigma
            );
        }
        // Weighted by the points' own errors, the misfit is about one per phase residual and
        // the magnitude weight per magnitude residual.
        assert!(m.rms > 0.35 && m.rms < 1.3, "{m:?}");
        let id = analyse(0, &pts, None, Delay::Given(DELAY_S), 1e-4);
        assert!(id.problems.is_empty(), "{:?}", id.problems);
    }
}

#[test]
fn an_overdamped_plant_has_no_mode_to_apply() {
    let pts = synthetic([6.6, 1.25e-3, 600.0, 0.7], 0.02, 3);
    let id = analyse(0, &pts, None, Delay::Given(DELAY_S), 1e-4);
    assert!(
        id.problems
            .iter()
            .any(|p| matches!(p, Problem::NoLightMode { .. })),
        "{:?}",
        id.problems
    );
    assert!(!id.plausible());
}

#[test]
fn a_flat_response_has_no_peak() {
    let mut pts = synthetic([6.6, 0.0, 600.0, 0.05], 0.0, 1);
    for p in &mut pts {
        p.gain_re = 6.6;
        p.gain_im = 0.0;
        p.std_err = 0.066;
    }
    assert!(matches!(
        fit_model(&pts, Delay::Given(DELAY_S)),
        Err(FitError::NoPeak)
    ));
}

#[test]
fn too_few_points_are_refused() {
    let pts = synthetic([6.6, 1.25e-3, 600.0, 0.05], 0.0, 1);
    let e = fit_model(&pts[..MIN_POINTS - 1], Delay::Given(DELAY_S)).unwrap_err();
    assert_eq!(e, FitError::TooFewPoints(MIN_POINTS - 1));
    let id = analyse(1, &pts[..3], None, Delay::Given(DELAY_S), 1e-4);
    assert!(matches!(id.problems[0], Problem::Fit(_)), "{id:?}");
}

#[test]
fn the_relay_gives_the_ultimate_point_and_the_rules_the_default_gains() {
    // The relay of the default gains' derivation (pi.rs): ±0.01 duty, 0.14 µm, 1.65 ms.
    let r = RelayMeasurement {
        relay_duty: 0.01,
        kp_in_loop: 0.0,
        period_s: 1.65e-3,
        period_sd_s: 1e-5,
        amplitude_um: 0.143,
        amplitude_sd_um: 0.01,
        cycles: 16,
    };
    let (ku, tu) = ultimate_from_relay(&r).unwrap();
    close("Ku", ku.value, 8.9e-2, 0.01);
    close("Ku sigma", ku.sigma, ku.value * 0.01 / 0.143 / 4.0, 1e-9);
    close("Tu", tu.value, 1.65e-3, 1e-12);
    let zn = ziegler_nichols_pi(ku.value, tu.value);
    close("ZN Kp", zn.kp_duty_per_um, 4.0e-2, 0.01);
    close("ZN Ti", zn.ti_s, 1.375e-3, 0.01);
    let pi = tempered_pi(ku.value, tu.value);
    close(
        "Kp",
        pi.kp_duty_per_um,
        crate::pi::DEFAULT_KP_DUTY_PER_UM,
        0.01,
    );
    close("Ti", pi.ti_s, crate::pi::DEFAULT_TI_S, 0.02);
    // The PI's own Kp in parallel with the relay adds to Ku.
    let with_kp = ultimate_from_relay(&RelayMeasurement {
        kp_in_loop: 0.004,
        ..r
    })
    .unwrap();
    close("Ku + Kp", with_kp.0.value, ku.value + 0.004, 1e-12);
    assert!(ultimate_from_relay(&RelayMeasurement {
        amplitude_um: 0.0,
        ..r
    })
    .is_none());
}

#[test]
fn a_relay_far_from_the_models_crossover_gives_way_to_the_model() {
    let truth = [6.6, 1.25e-3, 600.0, 0.05];
    let pts = synthetic(truth, 0.01, 2);
    let m = fit_model(&pts, Delay::Given(DELAY_S)).unwrap();
    let (ku_model, tu_model) = m.ultimate(1.5e-4).unwrap();
    // The model's own crossover: a relay there is plausible, one at twice the period is not.
    let relay = |period_s: f64| RelayMeasurement {
        relay_duty: 0.02,
        kp_in_loop: 0.0,
        period_s,
        period_sd_s: 1e-5,
        amplitude_um: 4.0 * 0.02 / (PI * ku_model),
        amplitude_sd_um: 0.005,
        cycles: 16,
    };
    let good = analyse(0, &pts, Some(relay(tu_model)), Delay::Given(DELAY_S), 1e-4);
    assert!(good.plausible(), "{:?}", good.problems);
    close("Ku", good.ultimate_gain.unwrap().value, ku_model, 1e-9);
    assert_eq!(good.ultimate_from, UltimateSource::Relay);
    // A relay at twice the period: the model's crossover is used instead, and said so.
    let bad = analyse(
        0,
        &pts,
        Some(relay(2.0 * tu_model)),
        Delay::Given(DELAY_S),
        1e-4,
    );
    assert!(bad.problems.is_empty(), "{:?}", bad.problems);
    assert!(
        matches!(bad.notes[..], [Problem::RelayDisagrees { .. }]),
        "{:?}",
        bad.notes
    );
    assert_eq!(bad.ultimate_from, UltimateSource::Model);
    close(
        "Ku from the model",
        bad.ultimate_gain.unwrap().value,
        ku_model,
        1e-9,
    );
    close(
        "Tu from the model",
        bad.ultimate_period_s.unwrap().value,
        tu_model,
        1e-9,
    );
    assert!(bad.plausible());
}

#[test]
fn the_sine_fit_ignores_offset_drift_and_partial_cycles() {
    let (f, dt) = (173.0, 1e-4);
    let w = 2.0 * PI * f;
    let want = Complex::from_polar(0.7, -1.1);
    let mut fit = SignalFit::default();
    // 7.3 periods, an offset and a drift.
    let n = (7.3 / f / dt) as usize;
    for k in 0..n {
        let t = k as f64 * dt;
        let theta = w * t + 0.4;
        let x = 3.0 + 20.0 * t + (want * Complex::from_polar(1.0, theta)).im;
        let (s, c) = theta.sin_cos();
        fit.add_sc(t, s, c, x);
    }
    let (got, rms) = fit.phasor().unwrap();
    assert!((got - want).norm() < 1e-9, "{got} vs {want}");
    assert!(rms < 1e-6, "{rms}");
}
