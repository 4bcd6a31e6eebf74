//! `pas-cli identify`: prints what the daemon's identification found (each value with its 1σ
//! uncertainty, the relay's ultimate point, both PI rules, why a result is not applied), and
//! with `--out DIR` writes the measured frequency response as CSV (`identify_x.csv`,
//! `identify_y.csv`) and a Bode figure of the measured points and the fitted model
//! (`identify_bode.png`).
//!
//! The model's curve is drawn from the fitted parameters with pas-core's own model
//! ([`pas_core::identify::ModelFit::response`]), so figure and fit cannot disagree.

use crate::action::Global;
use crate::error::CliError;
use crate::figure::{self, Figure, Panel, Series};
use anyhow::{anyhow, Context};
use pas_core::identify::{Estimate, ModelFit};
use pas_protocol::{AxisIdentification, AxisName, IdentifiedModel, IdentifyResult, IdentifyStop};
use std::fmt::Write as _;
use std::path::Path;

/// Prints the result (JSON with `--json`), writes the files into `out`, and fails (exit 1)
/// when `apply` was asked for and nothing was applied.
pub fn finish(
    global: &Global,
    r: &IdentifyResult,
    apply: bool,
    out: Option<&Path>,
) -> Result<(), CliError> {
    if global.json {
        println!(
            "{}",
            serde_json::to_string(r).expect("results always serialize")
        );
    } else {
        print!("{}", human(r));
    }
    if let Some(dir) = out {
        let written = write_files(dir, r).map_err(CliError::Failed)?;
        if !global.json {
            for p in written {
                println!("wrote {p}");
            }
        }
    }
    if apply && !r.applied {
        return Err(CliError::Failed(anyhow!(
            "the identification was not applied (see the problems above); nothing changed"
        )));
    }
    Ok(())
}

fn axis_str(a: AxisName) -> &'static str {
    match a {
        AxisName::X => "x",
        AxisName::Y => "y",
    }
}

fn pm(e: &pas_protocol::Estimate, scale: f64, decimals: usize) -> String {
    format!(
        "{:.decimals$} ± {:.decimals$}",
        e.value * scale,
        e.sigma * scale
    )
}

/// The human rendering.
pub fn human(r: &IdentifyResult) -> String {
    let mut s = String::new();
    if let Some(stop) = r.stopped {
        let why = match stop {
            IdentifyStop::Excursion => "the position left the allowed excursion",
            IdentifyStop::DutyLimit => "the duty reached 0 or 1",
        };
        let _ = writeln!(s, "identification stopped early: {why}");
    }
    for a in &r.axes {
        let _ = writeln!(
            s,
            "axis {} at {:.3} µm ({} response points):",
            axis_str(a.axis),
            a.operating_point_um,
            a.points.len()
        );
        match &a.model {
            Some(m) => {
                let _ = writeln!(
                    s,
                    "  lowest mode      {} Hz, damping ratio {}",
                    pm(&m.frequency_hz, 1.0, 1),
                    pm(&m.damping_ratio, 1.0, 4)
                );
                let _ = writeln!(
                    s,
                    "  small-signal gain {} µm per duty",
                    pm(&m.gain_um_per_duty, 1.0, 2)
                );
                let _ = writeln!(
                    s,
                    "  driver lag       {} ms (loop delay {} ms; fit RMS {:.2})",
                    pm(&m.driver_lag_s, 1e3, 3),
                    pm(&m.delay_s, 1e3, 3),
                    m.rms
                );
            }
            None => {
                let _ = writeln!(s, "  no model");
            }
        }
        if let Some(rc) = &a.relay {
            let _ = writeln!(
                s,
                "  relay ±{:.4} duty: {} cycles of {:.3} ms, {:.3} µm",
                rc.relay_duty,
                rc.cycles,
                rc.period_s * 1e3,
                rc.amplitude_um
            );
        }
        if let (Some(ku), Some(tu)) = (&a.ultimate_gain, &a.ultimate_period_s) {
            let _ = writeln!(
                s,
                "  ultimate point   Ku {:.4} duty/µm, Tu {:.3} ms",
                ku.value,
                tu.value * 1e3
            );
        }
        if let Some(p) = &a.zn_pi {
            let _ = writeln!(
                s,
                "  PI Ziegler–Nichols  Kp {:.3e} duty/µm, Ti {:.3} ms (not applied: unstable on this stage's steps)",
                p.kp_duty_per_um,
                p.ti_s * 1e3
            );
        }
        if let Some(p) = &a.pi {
            let _ = writeln!(
                s,
                "  PI tempered         Kp {:.3e} duty/µm, Ti {:.3} ms",
                p.kp_duty_per_um,
                p.ti_s * 1e3
            );
        }
        if a.plausible() {
            let _ = writeln!(s, "  plausible");
        } else {
            for p in &a.problems {
                let _ = writeln!(s, "  problem: {p}");
            }
        }
    }
    if r.applied {
        let _ = writeln!(
            s,
            "applied (PI gains, mode, driver lag){}",
            r.state_file
                .as_deref()
                .map(|p| format!("; kept in {p}"))
                .unwrap_or_default()
        );
    } else {
        let _ = writeln!(s, "not applied");
    }
    s
}

fn estimate(e: &pas_protocol::Estimate) -> Estimate {
    Estimate {
        value: e.value,
        sigma: e.sigma,
    }
}

/// pas-core's model from its wire form (for the figure's curve).
fn core_model(m: &IdentifiedModel, points: usize) -> ModelFit {
    ModelFit {
        gain_um_per_duty: estimate(&m.gain_um_per_duty),
        driver_lag_s: estimate(&m.driver_lag_s),
        frequency_hz: estimate(&m.frequency_hz),
        damping_ratio: estimate(&m.damping_ratio),
        delay_s: estimate(&m.delay_s),
        phase_rad: estimate(&m.phase_rad),
        rms: m.rms,
        points,
        iterations: 0,
    }
}

/// The CSV of one axis: one line per measured point, with the model beside it.
pub fn csv(a: &AxisIdentification) -> String {
    let model = a.model.as_ref().map(|m| core_model(m, a.points.len()));
    let mut s = String::from(
        "frequency_hz,gain_re_um_per_duty,gain_im_um_per_duty,magnitude_um_per_duty,magnitude_db,phase_deg,std_err_um_per_duty,excitation_duty,amplitude_um,converged,model_magnitude_db,model_phase_deg\n",
    );
    let mut points = a.points.clone();
    points.sort_by(|p, q| p.frequency_hz.total_cmp(&q.frequency_hz));
    for p in &points {
        let mag = p.gain_re.hypot(p.gain_im);
        let (mm, mp) = model
            .as_ref()
            .map(|m| {
                let g = m.response(p.frequency_hz);
                (
                    format!("{:.4}", 20.0 * g.norm().log10()),
                    format!("{:.3}", g.arg().to_degrees()),
                )
            })
            .unwrap_or_default();
        let _ = writeln!(
            s,
            "{:.3},{:.6},{:.6},{:.6},{:.4},{:.3},{:.6},{:.6},{:.6},{},{mm},{mp}",
            p.frequency_hz,
            p.gain_re,
            p.gain_im,
            mag,
            20.0 * mag.log10(),
            p.gain_im.atan2(p.gain_re).to_degrees(),
            p.std_err,
            p.excitation_duty,
            p.amplitude_um,
            p.converged,
        );
    }
    s
}

/// The Bode figure: magnitude (dB of µm per duty) and phase (degrees) against log10 of the
/// frequency, the measured points and the fitted model, one column per axis.
pub fn bode(r: &IdentifyResult) -> Figure {
    let mut mag = Vec::new();
    let mut phase = Vec::new();
    for a in &r.axes {
        let name = axis_str(a.axis);
        let mut points = a.points.clone();
        points.sort_by(|p, q| p.frequency_hz.total_cmp(&q.frequency_hz));
        let lf = |f: f64| f.log10();
        let mut m = vec![Series::new(
            format!("{name} measured"),
            points
                .iter()
                .map(|p| {
                    (
                        lf(p.frequency_hz),
                        20.0 * p.gain_re.hypot(p.gain_im).log10(),
                    )
                })
                .collect(),
        )];
        let mut ph = vec![Series::new(
            format!("{name} measured"),
            points
                .iter()
                .map(|p| (lf(p.frequency_hz), p.gain_im.atan2(p.gain_re).to_degrees()))
                .collect(),
        )];
        if let (Some(model), Some(lo), Some(hi)) = (
            a.model.as_ref().map(|m| core_model(m, a.points.len())),
            points.first(),
            points.last(),
        ) {
            let n = 400;
            let (l0, l1) = (lf(lo.frequency_hz), lf(hi.frequency_hz));
            let fs: Vec<f64> = (0..=n)
                .map(|i| 10f64.powf(l0 + (l1 - l0) * i as f64 / n as f64))
                .collect();
            m.push(Series::new(
                format!("{name} model"),
                fs.iter()
                    .map(|&f| (lf(f), 20.0 * model.response(f).norm().log10()))
                    .collect(),
            ));
            ph.push(Series::new(
                format!("{name} model"),
                fs.iter()
                    .map(|&f| (lf(f), model.response(f).arg().to_degrees()))
                    .collect(),
            ));
        }
        mag.push(Panel {
            title: format!("axis {name}: |G| duty → position"),
            x_label: "log10(frequency / Hz)".into(),
            y_label: "dB (µm per duty)".into(),
            series: m,
            ..Panel::default()
        });
        phase.push(Panel {
            title: format!("axis {name}: phase"),
            x_label: "log10(frequency / Hz)".into(),
            y_label: "degrees".into(),
            series: ph,
            ..Panel::default()
        });
    }
    let cols = r.axes.len().max(1);
    let mut panels = mag;
    panels.extend(phase);
    Figure {
        title: "identify: measured frequency response and fitted model".into(),
        cols,
        panels,
    }
}

/// Writes the CSVs and the Bode figure into `dir` (created if needed); returns the paths.
pub fn write_files(dir: &Path, r: &IdentifyResult) -> anyhow::Result<Vec<String>> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut written = Vec::new();
    for a in &r.axes {
        let path = dir.join(format!("identify_{}.csv", axis_str(a.axis)));
        crate::commands::write_file_atomic(&path, csv(a).as_bytes())
            .with_context(|| format!("cannot write {}", path.display()))?;
        written.push(path.display().to_string());
    }
    if !r.axes.is_empty() {
        let path = dir.join("identify_bode.png");
        let cols = r.axes.len().max(1) as u32;
        figure::draw(&bode(r), &path, (560 * cols, 720))?;
        written.push(path.display().to_string());
    }
    Ok(written)
}
