//! The raster-scan experiment: a 15 × 15 µm raster centred in the workspace
//! ([`SCAN_SPAN_UM`], [`SCAN_LINES`] lines, serpentine) at 1, 10 and 50 lines/s
//! ([`SCAN_RATES_HZ`]) in `pi`, `pi-lffc` and `pi-nn`, each run from a calibrated stage
//! (`pi-nn` with the NN trained as for Figs. 11–12), measured by the stage's own scan
//! activity: the error (reference − encoder position, per axis) along the useful part of
//! each line, max and RMS per line and over all lines. A run that latches a fault is kept
//! and said so (the stage recovers: reset, servo on).

use super::*;
use pas_core::raster::{Raster, RasterRun, DEFAULT_TURNAROUND_FRACTION};
use pas_core::stage::{Command, StageEvent};
use pas_core::Axes;

/// Side of the raster, µm (the 15 × 15 µm).
pub const SCAN_SPAN_UM: f64 = 15.0;
/// Lines per raster (1 µm apart).
pub const SCAN_LINES: u32 = 16;
/// Line rates, lines/s.
pub const SCAN_RATES_HZ: [f64; 3] = [1.0, 10.0, 50.0];
/// The goal: RMS error along the lines at 10 lines/s in `pi-nn`, µm.
pub const SCAN_GOAL_RMS_UM: f64 = 0.2;

/// One scan of the experiment.
#[derive(Debug, Clone)]
pub struct ScanRun {
    /// Controller mode.
    pub mode: Mode,
    /// Lines per second.
    pub line_rate_hz: f64,
    /// Speed along a line, µm/s.
    pub line_speed_um_per_s: f64,
    /// Per line (max, RMS) per axis, µm.
    pub lines: Vec<(Axes<f64>, Axes<f64>)>,
    /// Over all lines: max per axis, µm.
    pub max_error_um: Axes<f64>,
    /// Over all lines: RMS per axis, µm.
    pub rms_error_um: Axes<f64>,
    /// The fault latched, if the scan did not finish.
    pub fault: Option<String>,
    /// (t s from the scan's first line, e_x, e_y) every [`FIGURE_DECIMATION`] ticks over the
    /// lines, the useful parts only (`None` elsewhere, a gap in the figure).
    pub error: Vec<(f64, Option<Axes<f64>>)>,
    /// Wall-clock-free duration of the raster, s.
    pub duration_s: f64,
}

/// The experiment's raster at `line_rate_hz`, centred in `cfg`'s workspace.
pub fn raster(cfg: &StageConfig, line_rate_hz: f64) -> Raster {
    let c = centre(cfg);
    let h = 0.5 * SCAN_SPAN_UM;
    Raster {
        x_um: [c[0] - h, c[0] + h],
        y_um: [c[1] - h, c[1] + h],
        lines: SCAN_LINES,
        line_rate_hz,
        serpentine: true,
        turnaround_fraction: DEFAULT_TURNAROUND_FRACTION,
    }
}

/// One scan in `mode` at `line_rate_hz` on `b` (servo on, in the mode).
pub fn scan(b: &mut Bench, cfg: &StageConfig, mode: Mode, line_rate_hz: f64) -> Result<ScanRun> {
    b.apply(Command::Servo(true))?;
    b.apply(Command::SetMode(mode))?;
    let r = raster(cfg, line_rate_hz);
    let run = RasterRun::new(r);
    b.apply(Command::Scan(r))?;
    let (mut lines, mut done, mut fault) = (Vec::new(), None, None);
    let mut error = Vec::new();
    let (mut k, mut first_line_t) = (0u64, None);
    let mut useful = false;
    let max_s = 2.0 * run.duration_s() + 10.0;
    b.run_until(max_s, |t| {
        k += 1;
        match t.event {
            Some(StageEvent::ScanLineStart { .. }) => {
                useful = true;
                first_line_t.get_or_insert(k);
            }
            Some(StageEvent::ScanLine {
                max_error_um,
                rms_error_um,
                ..
            }) => {
                useful = false;
                lines.push((max_error_um, rms_error_um));
            }
            _ => {}
        }
        if let Some(k0) = first_line_t {
            if k.is_multiple_of(FIGURE_DECIMATION) {
                let s = &t.sample;
                let e = [
                    s.reference_um[0] - s.position_um[0],
                    s.reference_um[1] - s.position_um[1],
                ];
                error.push(((k - k0) as f64 / RATE_HZ, useful.then_some(e)));
            }
        }
        match t.event {
            Some(StageEvent::ScanDone {
                max_error_um,
                rms_error_um,
                ..
            }) => {
                done = Some((max_error_um, rms_error_um));
                true
            }
            Some(StageEvent::Fault(f)) => {
                fault = Some(f.to_string());
                true
            }
            _ => false,
        }
    });
    let (max_error_um, rms_error_um) = match (done, &fault) {
        (Some(d), _) => d,
        (None, Some(_)) => {
            // Recover for the next run.
            b.apply(Command::Reset)?;
            b.run_for(2.0, |_| {});
            ([f64::NAN; 2], [f64::NAN; 2])
        }
        (None, None) => anyhow::bail!("scan in {mode} at {line_rate_hz} lines/s did not finish"),
    };
    Ok(ScanRun {
        mode,
        line_rate_hz,
        line_speed_um_per_s: run.line_speed_um_per_s(),
        lines,
        max_error_um,
        rms_error_um,
        fault,
        error,
        duration_s: run.duration_s(),
    })
}

/// Every scan of the table: per mode a calibrated stage (`pi-nn` loads `nn`), each rate in
/// turn.
pub fn run(
    cfg: &StageConfig,
    seed: u64,
    nn: &pas_core::compensator::Compensator,
    progress: &mut impl FnMut(&str),
) -> Result<Vec<ScanRun>> {
    let mut out = Vec::new();
    for mode in [Mode::Pi, Mode::PiLffc, Mode::PiNn] {
        let mut b = Bench::calibrated(cfg, seed)?;
        if mode == Mode::PiNn {
            b.load_weights(nn.clone())?;
        }
        for rate in SCAN_RATES_HZ {
            let s = scan(&mut b, cfg, mode, rate)
                .with_context(|| format!("scan in {mode} at {rate} lines/s"))?;
            progress(&format!(
                "scan {mode} at {rate} lines/s: max {:.3} / {:.3} µm, RMS {:.3} / {:.3} µm{}",
                s.max_error_um[0],
                s.max_error_um[1],
                s.rms_error_um[0],
                s.rms_error_um[1],
                s.fault
                    .as_deref()
                    .map(|f| format!(" (fault {f})"))
                    .unwrap_or_default()
            ));
            out.push(s);
        }
    }
    Ok(out)
}

/// The section of `results.md`.
pub fn markdown(runs: &[ScanRun], trained_s: f64) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "## Raster scans — {SCAN_SPAN_UM} × {SCAN_SPAN_UM} µm\n");
    let _ = writeln!(
        s,
        "The stage's own `scan` (`pas_core::raster`): {SCAN_LINES} serpentine lines of {SCAN_SPAN_UM} µm, 1 µm \
         apart, centred in the workspace, turnarounds beyond the lines' ends (15 % of each \
         pass); each mode on a freshly calibrated stage, `pi-nn` with the two NNs trained \
         {trained_s:.0} s (as for Figs. 11–12), the three rates in turn. Errors = reference − \
         encoder position along the useful (constant-velocity) part of each line, per axis; \
         max and RMS over all lines, and the worst line's RMS. The issue's goal: RMS below \
         {SCAN_GOAL_RMS_UM} µm along the lines at 10 lines/s in `pi-nn`.\n"
    );
    let _ = writeln!(
        s,
        "| mode | lines/s | speed along a line [µm/s] | max x / y [µm] | RMS x / y [µm] | worst line's RMS x / y [µm] | fault |"
    );
    let _ = writeln!(s, "| --- | --- | --- | --- | --- | --- | --- |");
    for r in runs {
        let worst = r
            .lines
            .iter()
            .fold([0.0f64; 2], |w, l| [w[0].max(l.1[0]), w[1].max(l.1[1])]);
        let pair = |v: [f64; 2]| {
            if v[0].is_finite() {
                format!("{:.3} / {:.3}", v[0], v[1])
            } else {
                "—".to_string()
            }
        };
        let _ = writeln!(
            s,
            "| {} | {} | {:.0} | {} | {} | {} | {} |",
            r.mode,
            r.line_rate_hz,
            r.line_speed_um_per_s,
            pair(r.max_error_um),
            pair(r.rms_error_um),
            if r.fault.is_some() || r.lines.is_empty() {
                "—".to_string()
            } else {
                pair(worst)
            },
            r.fault.as_deref().unwrap_or("—")
        );
    }
    if let Some(goal) = runs
        .iter()
        .find(|r| r.mode == Mode::PiNn && r.line_rate_hz == 10.0)
    {
        let rms = goal.rms_error_um[0].max(goal.rms_error_um[1]);
        let _ =
            writeln!(
            s,
            "\nAt 10 lines/s in `pi-nn` the RMS error along the lines is {rms:.3} µm: the goal \
             of {SCAN_GOAL_RMS_UM} µm is {}.",
            if rms < SCAN_GOAL_RMS_UM { "met" } else { "not met" }
        );
        let _ = writeln!(
            s,
            "The error grows with the speed along the lines in every mode (the feedforward's \
             residual on the hysteresis, which the PI — its gain held low by the ridge of the \
             upward branches — removes slowly, and the branch change at every turnaround); a \
             fault is the encoder's overspeed (the sensor lost counts: the stage moved faster \
             than 6.1 mm/s), the scan then ends and the stage is reset for the next one."
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[ignore = "a probe: prints the scan figures of a short training"]
    fn probe() {
        let cfg = StageConfig::default();
        let t = train(&cfg, NnVariant::Two, 60.0, 1).unwrap();
        let nn = t.bench.stage().compensator().clone();
        let runs = run(&cfg, 1, &nn, &mut |l| eprintln!("{l}")).unwrap();
        assert_eq!(runs.len(), 9);
    }
}
