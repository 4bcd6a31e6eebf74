//! `pas-cli scan`: a raster scan — its arguments ([`ScanArgs`]), their checks, the request,
//! and the report: a table of the errors along each line's useful part (max and RMS per
//! axis, µm) and the same over all lines — of the lines measured when the scan was stopped,
//! said so, and any line whose row the daemon lost named — or the daemon's answer as it is
//! with `--json`.
//! With `--learn N` the raster runs N frames with a learned correction: a row per frame
//! first, then the last frame's lines.

use crate::action::Global;
use crate::commands::{report, request_stoppable, RESPONSE_MARGIN};
use crate::daemon::Daemon;
use crate::error::CliError;
use anyhow::anyhow;
use pas_protocol::{CommandName, ScanParams, ScanReply, ScanResult};
use std::time::Duration;

/// `scan`'s arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ScanArgs {
    /// The fast axis's line, A B in µm: lines run from A to B (with --serpentine every other
    /// one back from B to A).
    #[arg(long, num_args = 2, value_names = ["A", "B"], required = true)]
    pub x: Vec<f64>,
    /// The slow axis, C D in µm: the first line at y = C, the last at y = D.
    #[arg(long, num_args = 2, value_names = ["C", "D"], required = true)]
    pub y: Vec<f64>,
    /// Number of lines (1 to 512; one line needs C = D).
    #[arg(long, value_name = "N")]
    pub lines: u32,
    /// Lines traced per second (without --serpentine a line is a trace and its retrace).
    #[arg(long, value_name = "HZ")]
    pub line_rate: f64,
    /// Trace every other line backwards instead of retracing.
    #[arg(long)]
    pub serpentine: bool,
    /// Share of each pass spent in its turnaround (0.05 to 0.5; default 0.15).
    #[arg(long, value_name = "F")]
    pub turnaround: Option<f64>,
    /// Run the raster N times (1 to 100 frames) with a duty correction learned frame by
    /// frame, continuing from the one the daemon holds for this raster and mode (needs a
    /// mode with the PI); the lines reported are the last frame's.
    #[arg(long, value_name = "N")]
    pub learn: Option<u32>,
}

/// Checks the arguments into the request's parameters (the daemon checks the rest: the
/// limits, the speed).
pub fn params(a: &ScanArgs) -> Result<ScanParams, CliError> {
    let two = |name: &str, v: &[f64]| -> Result<[f64; 2], CliError> {
        match v {
            [a, b] if a.is_finite() && b.is_finite() => Ok([*a, *b]),
            [_, _] => Err(CliError::Usage(format!(
                "{name} takes two finite numbers, got {v:?}"
            ))),
            _ => Err(CliError::Usage(format!("{name} takes two values"))),
        }
    };
    if a.lines == 0 {
        return Err(CliError::Usage("--lines must be at least 1".into()));
    }
    if !(a.line_rate.is_finite() && a.line_rate > 0.0) {
        return Err(CliError::Usage(format!(
            "--line-rate must be a finite number > 0, got {}",
            a.line_rate
        )));
    }
    if let Some(n) = a
        .learn
        .filter(|n| !(1..=pas_protocol::MAX_SCAN_FRAMES).contains(n))
    {
        return Err(CliError::Usage(format!(
            "--learn takes 1 to {} frames, got {n}",
            pas_protocol::MAX_SCAN_FRAMES
        )));
    }
    if let Some(f) = a.turnaround.filter(|f| !f.is_finite()) {
        return Err(CliError::Usage(format!(
            "--turnaround must be a finite number, got {f}"
        )));
    }
    Ok(ScanParams {
        x_um: two("--x", &a.x)?,
        y_um: two("--y", &a.y)?,
        lines: a.lines,
        line_rate_hz: a.line_rate,
        serpentine: a.serpentine,
        turnaround_fraction: a.turnaround,
        learn: a.learn,
        wait: true,
    })
}

/// Runs the scan and reports it.
pub fn run(d: &mut Daemon, global: &Global, p: &ScanParams) -> Result<(), CliError> {
    // The raster's own duration (the daemon has the exact one) bounds the wait, plus time for
    // the approach.
    let frames = f64::from(p.learn.unwrap_or(1));
    let lines_s = f64::from(p.lines) / p.line_rate_hz * frames;
    let timeout =
        Duration::from_secs_f64((2.0 * lines_s + 60.0 * frames).min(7200.0)) + RESPONSE_MARGIN;
    let r: ScanReply = request_stoppable(d, CommandName::Scan, p, timeout, "the scan")?;
    let ScanReply::Done(r) = r else {
        return Err(CliError::Failed(anyhow!(
            "the daemon answered a waiting scan with a start"
        )));
    };
    report(global, &r, || table(p, &r));
    Ok(())
}

/// The human report: a heading, a row per line, the overall row.
pub fn table(p: &ScanParams, r: &ScanResult) -> String {
    let mut s = format!(
        "scan: {} line{} of {:.3} µm at {} lines/s{}, {:.1} µm/s along the lines, {:.3} s\n",
        p.lines,
        if p.lines == 1 { "" } else { "s" },
        (p.x_um[1] - p.x_um[0]).abs(),
        p.line_rate_hz,
        if p.serpentine { " (serpentine)" } else { "" },
        r.line_speed_um_per_s,
        r.duration_s
    );
    if !r.frames.is_empty() {
        s.push_str("learning, per frame (errors over its lines, µm; the correction's peak after it, duty)\n");
        s.push_str("frame    max x    max y    rms x    rms y   peak x   peak y\n");
        for f in &r.frames {
            s.push_str(&format!(
                "{:>5} {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>8.4} {:>8.4}\n",
                f.frame,
                f.max_error_um[0],
                f.max_error_um[1],
                f.rms_error_um[0],
                f.rms_error_um[1],
                f.peak_correction_duty[0],
                f.peak_correction_duty[1]
            ));
        }
        s.push_str("the last frame:\n");
    }
    s.push_str("errors along the useful part of each line (reference − position), µm\n");
    s.push_str(" line    max x    max y    rms x    rms y\n");
    for l in &r.lines {
        s.push_str(&format!(
            "{:>5} {:>8.3} {:>8.3} {:>8.3} {:>8.3}\n",
            l.line, l.max_error_um[0], l.max_error_um[1], l.rms_error_um[0], l.rms_error_um[1]
        ));
    }
    s.push_str(&format!(
        "  all {:>8.3} {:>8.3} {:>8.3} {:>8.3}",
        r.max_error_um[0], r.max_error_um[1], r.rms_error_um[0], r.rms_error_um[1]
    ));
    if !r.missing_lines.is_empty() {
        let names: Vec<String> = r.missing_lines.iter().map(|l| l.to_string()).collect();
        let (lines, whose, them) = if names.len() == 1 {
            ("line", "its event", "it")
        } else {
            ("lines", "their events", "them")
        };
        s.push_str(&format!(
            "\nno row for {lines} {}: the daemon lost {whose} (the overall row covers {them})",
            names.join(", ")
        ));
    }
    if r.stopped {
        let measured = r.lines.len() + r.missing_lines.len();
        s.push_str(&format!(
            "\nstopped: {measured} of {} line{} measured to their end",
            p.lines,
            if p.lines == 1 { "" } else { "s" }
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(x: [f64; 2], lines: u32, rate: f64) -> ScanArgs {
        ScanArgs {
            x: x.to_vec(),
            y: vec![2.0, 16.0],
            lines,
            line_rate: rate,
            serpentine: false,
            turnaround: None,
            learn: None,
        }
    }

    #[test]
    fn a_stopped_scan_and_a_lost_row_are_said_under_the_table() {
        let p = params(&args([2.0, 16.0], 8, 10.0)).unwrap();
        let line = |line| pas_protocol::ScanLineResult {
            line,
            max_error_um: [0.2, 0.1],
            rms_error_um: [0.1, 0.05],
        };
        let mut r = ScanResult {
            lines: vec![line(0), line(2)],
            frames: vec![],
            max_error_um: [0.2, 0.1],
            rms_error_um: [0.1, 0.05],
            stopped: false,
            missing_lines: vec![],
            line_speed_um_per_s: 140.0,
            duration_s: 0.9,
        };
        let t = table(&p, &r);
        assert!(
            t.ends_with("  all    0.200    0.100    0.100    0.050"),
            "{t}"
        );
        r.stopped = true;
        r.missing_lines = vec![1];
        let t = table(&p, &r);
        let tail: Vec<&str> = t.lines().rev().take(2).collect();
        assert_eq!(
            tail[0], "stopped: 3 of 8 lines measured to their end",
            "{t}"
        );
        assert_eq!(
            tail[1],
            "no row for line 1: the daemon lost its event (the overall row covers it)"
        );
    }

    #[test]
    fn arguments_are_checked_before_anything_is_sent() {
        let p = params(&args([2.0, 16.0], 8, 10.0)).unwrap();
        assert_eq!(
            (p.x_um, p.y_um, p.lines, p.wait),
            ([2.0, 16.0], [2.0, 16.0], 8, true)
        );
        for bad in [
            args([f64::NAN, 16.0], 8, 10.0),
            args([2.0, 16.0], 0, 10.0),
            args([2.0, 16.0], 8, f64::NAN),
            args([2.0, 16.0], 8, 0.0),
            ScanArgs {
                learn: Some(0),
                ..args([2.0, 16.0], 8, 10.0)
            },
            ScanArgs {
                learn: Some(101),
                ..args([2.0, 16.0], 8, 10.0)
            },
        ] {
            assert!(matches!(params(&bad), Err(CliError::Usage(_))), "{bad:?}");
        }
    }
}
