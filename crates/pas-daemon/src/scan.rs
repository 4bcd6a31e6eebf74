//! `scan`: a raster scan ([`pas_core::raster`]) sent to the stage, and — off the control
//! thread — its `scan_line` events collected, in order, into the answer's per-line table.
//!
//! The stage refuses a raster that leaves the workspace or the soft limits, moves faster
//! than half the encoder's speed, or has nonsense numbers, with a message naming the
//! numbers ([`pas_core::raster::RasterError`]); nothing moves then. While it runs, `stop`
//! (from any connection) or `servo off` ends it; the stage then reports `scan_done` with
//! `stopped` in that tick, and the waiting `scan` answers with the lines measured to their
//! end and `stopped: true`, as a stopped wave does.
//!
//! Every line the stage measured has its row: a row whose `scan_line` did not reach the
//! wait (only if the daemon's event path overflowed) is named in the answer's
//! `missing_lines`, so a table with a gap says so; the overall figures, from `scan_done`,
//! cover every line measured.
//!
//! With `learn: N` the stage runs the raster N times with a correction learned frame by
//! frame ([`pas_core::stage::activity::scan_learning`]); each `scan_frame` event adds a row
//! to the answer's `frames` and starts the per-line table afresh, so that the answer's lines
//! are the last frame's (of the frame in progress when stopped).

use crate::bridge::Recorded;
use crate::server::{typed, wait_event, ServerState};
use crate::waits::Waits;
use pas_core::raster::{Raster, RasterRun, DEFAULT_TURNAROUND_FRACTION};
use pas_core::stage::{ActivityKind, Command as StageCmd, StageEvent};
use pas_protocol::{
    ErrorBody, ScanFrameResult, ScanLineResult, ScanParams, ScanResult, ScanStarted, MAX_WAIT_S,
};
use serde_json::Value;
use std::sync::Arc;
use std::time::Duration;

/// The figures on the wire are rounded to 0.1 nm (far below a count), which keeps a table of
/// the most lines under the protocol's line limit.
fn round(v: [f64; 2]) -> [f64; 2] {
    v.map(|e| (e * 1e4).round() / 1e4)
}

/// The raster `p` asks for.
pub fn raster(p: &ScanParams) -> Raster {
    Raster {
        x_um: p.x_um,
        y_um: p.y_um,
        lines: p.lines,
        line_rate_hz: p.line_rate_hz,
        serpentine: p.serpentine,
        turnaround_fraction: p.turnaround_fraction.unwrap_or(DEFAULT_TURNAROUND_FRACTION),
    }
}

/// Runs `scan`.
pub(crate) async fn run(
    state: &Arc<ServerState>,
    waits: &Waits,
    record: &mut Option<Recorded>,
    p: ScanParams,
) -> Result<Value, ErrorBody> {
    let raster = raster(&p);
    // Follow before queueing so that no line's event can be missed.
    let mut follow = state.follow();
    let mut armed = waits.arm(&state.stops);
    let cmd = match p.learn {
        Some(frames) => StageCmd::LearnScan { raster, frames },
        None => StageCmd::Scan(raster),
    };
    let applied = state.stage_as(cmd, record).await?;
    armed.accepted(&applied);
    follow.applied(applied.t_s);
    let run = RasterRun::new(raster);
    let frames = p.learn.unwrap_or(1);
    let duration_s = run.duration_s() * f64::from(frames);
    if !p.wait {
        return Ok(typed(&ScanStarted {
            started: true,
            duration_s,
        }));
    }
    // The raster plus a generous allowance for the approach to its start, per frame.
    let timeout =
        Duration::from_secs_f64((2.0 * duration_s + 60.0 * f64::from(frames)).min(MAX_WAIT_S));
    let mut lines = Vec::with_capacity(p.lines as usize);
    let mut frame_rows = Vec::new();
    let (measured, max_error_um, rms_error_um, stopped) = wait_event(
        state,
        &mut follow,
        &mut armed,
        timeout,
        "the scan",
        |e| match *e {
            StageEvent::ScanLine {
                line,
                max_error_um,
                rms_error_um,
            } => {
                lines.push(ScanLineResult {
                    line,
                    max_error_um: round(max_error_um),
                    rms_error_um: round(rms_error_um),
                });
                None
            }
            StageEvent::ScanFrame {
                frame,
                max_error_um,
                rms_error_um,
                peak_correction_duty,
            } => {
                frame_rows.push(ScanFrameResult {
                    frame,
                    max_error_um: round(max_error_um),
                    rms_error_um: round(rms_error_um),
                    peak_correction_duty: round(peak_correction_duty),
                });
                if frame < frames {
                    lines.clear();
                }
                None
            }
            StageEvent::ScanDone {
                lines,
                max_error_um,
                rms_error_um,
                stopped,
            } => Some((lines, max_error_um, rms_error_um, stopped)),
            _ => None,
        },
        |s| s.status.activity != ActivityKind::Scanning,
    )
    .await?;
    let missing_lines = missing(&lines, measured);
    Ok(typed(&ScanResult {
        lines,
        frames: frame_rows,
        max_error_um: round(max_error_um),
        rms_error_um: round(rms_error_um),
        stopped,
        missing_lines,
        line_speed_um_per_s: run.line_speed_um_per_s(),
        duration_s,
    }))
}

/// The lines among the first `measured` (the stage's count) that have no row in `rows`.
fn missing(rows: &[ScanLineResult], measured: u32) -> Vec<u32> {
    let mut have = vec![false; measured as usize];
    for r in rows {
        if let Some(h) = have.get_mut(r.line as usize) {
            *h = true;
        }
    }
    (0..measured).filter(|&l| !have[l as usize]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(line: u32) -> ScanLineResult {
        ScanLineResult {
            line,
            max_error_um: [0.1, 0.1],
            rms_error_um: [0.05, 0.05],
        }
    }

    #[test]
    fn the_lines_without_a_row_are_named() {
        let rows: Vec<_> = [0, 1, 3, 5].into_iter().map(row).collect();
        assert_eq!(missing(&rows, 6), [2, 4]);
        assert_eq!(missing(&rows, 4), [2], "only lines the stage measured");
        assert!(missing(&rows[..2], 2).is_empty());
        assert_eq!(missing(&[], 3), [0, 1, 2], "every row lost");
        assert!(missing(&[], 0).is_empty(), "stopped before its first line");
    }

    #[test]
    fn the_wire_and_the_stage_bound_the_frames_alike() {
        // Two crates that do not depend on each other name the bound; the wire's check and
        // the stage's must agree, or a request the wire accepts is refused by the stage
        // with a different message (or the other way round).
        assert_eq!(
            pas_protocol::MAX_SCAN_FRAMES,
            pas_core::stage::activity::MAX_SCAN_FRAMES
        );
    }
}
