//! The scan activity: a shaped approach to the raster's start point ([`super::approach`]),
//! then the raster itself ([`crate::raster`]), measured line by line.
//!
//! Events, each fixed-size plain data (the control thread formats and collects nothing):
//! - `ScanLineStart { line }` in the tick the line's useful part starts (the recording's
//!   mark of each line's start);
//! - `ScanLine { line, max_error_um, rms_error_um }` in the first tick after it: the errors
//!   (reference − measured position, per axis, the same pairing as a recorded sample) over
//!   that useful part;
//! - `ScanDone { lines, max_error_um, rms_error_um, stopped }` ends the activity: the same
//!   over every useful part of the scan; also when the scan is ended early (`stop`,
//!   `servo off`, a fault), with `stopped` and over the lines measured to their end (a line
//!   cut short is neither reported nor counted).
//!
//! Tables over the lines are built off the control thread (the daemon and the CLI collect
//! the `ScanLine` events). A line's end and the next line's start are a turnaround apart,
//! which validation keeps to at least a few ticks at the default rate; if a turnaround were
//! shorter than a tick, the start would be reported one tick late (the line's errors are
//! still counted from its first useful tick), so no event is ever lost to the one-event-per-
//! step rule.
//!
//! Like a trajectory, the raster is not shaped (it is smooth, jerk-continuous on the fast
//! axis) and its velocity goes with the reference, so that the stage leads the feedforward by
//! the driver lag.

use super::approach::Approach;
use super::{Aborted, Ctx, Step};
use crate::raster::{Raster, RasterRun};
use crate::setpoint::{ErrorStats, MoveLimits};
use crate::shaper::Shaper;
use crate::stage::StageEvent;
use crate::types::{Axes, AXES};

/// A raster scan in progress.
#[derive(Debug, Clone, Copy)]
pub struct ScanActivity {
    run: RasterRun,
    approach: Approach,
    /// Time since the raster started (after the approach), s.
    t_s: f64,
    /// The line whose useful part the last tick was in.
    in_line: Option<u32>,
    /// A line start not yet reported (its tick also ended the previous line).
    pending_start: Option<u32>,
    line_stats: ErrorStats,
    all_stats: ErrorStats,
    /// `all_stats` as the last line measured to its end left it (what a stop reports).
    done_stats: ErrorStats,
    lines_done: u32,
}

impl ScanActivity {
    /// `raster` (validated) from the reference `from_um`: first a move to its start point
    /// planned within `limits` and shaped by `shapers`.
    pub fn new(
        raster: Raster,
        from_um: Axes<f64>,
        limits: &Axes<MoveLimits>,
        shapers: &Axes<Shaper>,
    ) -> ScanActivity {
        let run = RasterRun::new(raster);
        ScanActivity {
            run,
            approach: Approach::new(from_um, run.start_um(), limits, shapers),
            t_s: 0.0,
            in_line: None,
            pending_start: None,
            line_stats: ErrorStats::default(),
            all_stats: ErrorStats::default(),
            done_stats: ErrorStats::default(),
            lines_done: 0,
        }
    }

    /// Where the raster starts, µm.
    pub fn start_um(&self) -> Axes<f64> {
        self.run.start_um()
    }

    /// The raster's timing and path.
    pub fn run(&self) -> &RasterRun {
        &self.run
    }

    /// Time since the raster itself started (after the approach), s; `None` while
    /// approaching. After [`ScanActivity::advance`] it is that tick's time.
    pub fn raster_time_s(&self) -> Option<f64> {
        (!self.approach.running()).then_some(self.t_s)
    }

    /// Lines measured to their end so far.
    pub fn lines_done(&self) -> u32 {
        self.lines_done
    }

    /// One tick.
    pub fn advance(&mut self, ctx: &mut Ctx) -> Step {
        if let Some(step) = self.approach.step(ctx.dt_s) {
            return step;
        }
        self.t_s += ctx.dt_s;
        let p = self.run.sample(self.t_s);
        let r = p.position_um;
        let mut step = Step::follow(r, r);
        step.velocity_um_per_s = p.velocity_um_per_s;
        let now = p.useful.then_some(p.line);
        if let Some(line) = self.in_line.filter(|&l| now != Some(l)) {
            // The useful part of `line` ended with the last tick.
            step.event = Some(StageEvent::ScanLine {
                line,
                max_error_um: self.line_stats.max_um(),
                rms_error_um: self.line_stats.rms_um(),
            });
            self.lines_done += 1;
            self.done_stats = self.all_stats;
        }
        if let Some(line) = now {
            if self.in_line != Some(line) {
                self.line_stats = ErrorStats::default();
                if step.event.is_none() {
                    step.event = Some(StageEvent::ScanLineStart { line });
                } else {
                    self.pending_start = Some(line);
                }
            }
            // The same pairing as a recorded Sample: this tick's reference and this tick's
            // measured position.
            let mut e = [0.0; AXES];
            for axis in 0..AXES {
                e[axis] = r[axis] - ctx.position_um[axis];
            }
            self.line_stats.add(e);
            self.all_stats.add(e);
        }
        if step.event.is_none() {
            if let Some(line) = self.pending_start.take() {
                step.event = Some(StageEvent::ScanLineStart { line });
            }
        }
        self.in_line = now;
        if self.run.done(self.t_s) {
            step.end = Some(StageEvent::ScanDone {
                lines: self.lines_done,
                max_error_um: self.all_stats.max_um(),
                rms_error_um: self.all_stats.rms_um(),
                stopped: false,
            });
        }
        step
    }

    /// Ended early: `ScanDone` with `stopped`, over the lines measured to their end; the
    /// reference holds where it is.
    pub fn abort(&self) -> Aborted {
        Aborted {
            event: Some(StageEvent::ScanDone {
                lines: self.lines_done,
                max_error_um: self.done_stats.max_um(),
                rms_error_um: self.done_stats.rms_um(),
                stopped: true,
            }),
            hold_position: false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::raster::DEFAULT_TURNAROUND_FRACTION;
    use crate::shaper::{ShaperKind, DEFAULT_MODES};
    use crate::stage::activity::testkit::{TestPlant, DT};

    fn raster(serpentine: bool) -> Raster {
        Raster {
            x_um: [3.0, 15.0],
            y_um: [4.0, 14.0],
            lines: 5,
            line_rate_hz: 10.0,
            serpentine,
            turnaround_fraction: DEFAULT_TURNAROUND_FRACTION,
        }
    }

    /// Runs a scan to its end on the test plant: (events in order with their tick, the end).
    fn run(serpentine: bool) -> (Vec<(u64, StageEvent)>, StageEvent, ScanActivity, u64) {
        let mut plant = TestPlant::at([2.0, 2.0]);
        let shapers = [
            Shaper::new(ShaperKind::Zvd, DEFAULT_MODES[0]),
            Shaper::new(ShaperKind::Zvd, DEFAULT_MODES[1]),
        ];
        let mut s = ScanActivity::new(
            raster(serpentine),
            [2.0, 2.0],
            &[MoveLimits::GENTLE; AXES],
            &shapers,
        );
        let start = s.start_um();
        let mut events = Vec::new();
        let mut first_raster_tick = None;
        for tick in 0..200_000u64 {
            let step = plant.advance(|ctx| s.advance(ctx));
            if s.approach.running() {
                assert_eq!(step.target_um, start, "the target is the start point");
            } else if first_raster_tick.is_none() {
                first_raster_tick = Some(tick);
            }
            if let Some(e) = step.event {
                events.push((tick, e));
            }
            if let Some(end) = step.end {
                return (events, end, s, first_raster_tick.unwrap());
            }
        }
        panic!("the scan did not end");
    }

    #[test]
    fn approach_then_a_start_and_a_line_event_per_line_then_scan_done() {
        for serpentine in [true, false] {
            let (events, end, s, raster_tick) = run(serpentine);
            let r = s.run();
            assert_eq!(events.len(), 10, "{events:?}");
            let mut overall_max = [0.0f64; AXES];
            for (k, pair) in events.chunks(2).enumerate() {
                let line = k as u32;
                let (t_start, StageEvent::ScanLineStart { line: l0 }) = pair[0] else {
                    panic!("{pair:?}");
                };
                let (
                    t_end,
                    StageEvent::ScanLine {
                        line: l1,
                        max_error_um,
                        rms_error_um,
                    },
                ) = pair[1]
                else {
                    panic!("{pair:?}");
                };
                assert_eq!((l0, l1), (line, line));
                // The start is the first tick of the useful part, the end the first after it.
                let since = |t: u64| (t - raster_tick) as f64 * DT;
                assert!(
                    (since(t_start) - r.line_start_s(line)).abs() <= DT + 1e-9,
                    "line {line} starts at {} (expected {})",
                    since(t_start),
                    r.line_start_s(line)
                );
                let ends = r.line_start_s(line) + r.useful_s();
                assert!((since(t_end) - ends).abs() <= DT + 1e-9);
                // The test plant lags the reference by 1 ms: along x at v the error is ~v·1 ms,
                // and y holds still (its step has settled by the line).
                let v = r.line_speed_um_per_s();
                assert!(
                    (max_error_um[0] - v * 1e-3).abs() < 0.2 * v * 1e-3,
                    "{max_error_um:?} at {v} µm/s"
                );
                assert!(rms_error_um[0] > 0.8 * v * 1e-3 && rms_error_um[0] <= max_error_um[0]);
                assert!(max_error_um[1] < 0.05, "{max_error_um:?}");
                for a in 0..AXES {
                    overall_max[a] = overall_max[a].max(max_error_um[a]);
                }
            }
            let StageEvent::ScanDone {
                lines,
                max_error_um,
                ..
            } = end
            else {
                panic!("{end:?}");
            };
            assert_eq!(lines, 5);
            assert_eq!(
                max_error_um, overall_max,
                "the overall max is the lines' max"
            );
            assert_eq!(s.lines_done(), 5);
        }
    }

    #[test]
    fn aborted_it_reports_the_lines_measured_to_their_end_stopped() {
        let (events, end, _, _) = run(true);
        let StageEvent::ScanDone { stopped: false, .. } = end else {
            panic!("{end:?}");
        };
        // The same scan ended in the middle of its fourth line (after three line events).
        let mut plant = TestPlant::at([2.0, 2.0]);
        let mut s = ScanActivity::new(
            raster(true),
            [2.0, 2.0],
            &[MoveLimits::GENTLE; AXES],
            &[
                Shaper::new(ShaperKind::Zvd, DEFAULT_MODES[0]),
                Shaper::new(ShaperKind::Zvd, DEFAULT_MODES[1]),
            ],
        );
        let mut lines = Vec::new();
        let mut ticks = 0u32;
        loop {
            let step = plant.advance(|ctx| s.advance(ctx));
            assert!(step.end.is_none());
            match step.event {
                Some(StageEvent::ScanLine { max_error_um, .. }) => lines.push(max_error_um),
                Some(StageEvent::ScanLineStart { line: 3 }) => break,
                _ => {}
            }
            ticks += 1;
            assert!(ticks < 200_000);
        }
        // Some of line 3 is measured, far off on y (the stroke ends 5 µm short), then the
        // stop: that part is in no figure.
        plant.limit_um[1] = plant.position_um[1] - 5.0;
        for _ in 0..20 {
            plant.advance(|ctx| s.advance(ctx));
        }
        let Some(StageEvent::ScanDone {
            lines: n,
            max_error_um,
            rms_error_um,
            stopped: true,
        }) = s.abort().event
        else {
            panic!("{:?}", s.abort());
        };
        assert_eq!(n, 3);
        let mut max = [0.0f64; AXES];
        for m in &lines {
            for a in 0..AXES {
                max[a] = max[a].max(m[a]);
            }
        }
        assert_eq!(max_error_um, max, "the max of the three lines measured");
        assert!(max_error_um[1] < 0.05, "{max_error_um:?}");
        assert!(rms_error_um[0] > 0.0 && rms_error_um[0] <= max_error_um[0]);
        assert!(!s.abort().hold_position);
        assert!(events.len() > 6);
    }
}
