//! The learn-scan activity: a raster scan ([`super::scanning`]) repeated frame after frame
//! with a duty correction ([`crate::ilc`]) added to the controller's output, indexed by the
//! time in the frame and refined after every frame from what the PI still had to add.
//!
//! A microscope scans the same frame again and again, and what the feedforward gets wrong
//! along it — its residual on the hysteresis (a function of the position and the direction
//! along each line, different on every line of y), the branch change at every turnaround,
//! the driver's lag — comes back at the same time in every frame; only the feedback's late
//! answer removes it in a plain scan. Learning per frame moves that effort into the
//! feedforward ([`crate::ilc`] explains why from the feedback and not from the error). The
//! table spans one frame (the raster from its start at rest to its end at rest) with at most
//! [`crate::ilc::MAX_BINS`] bins per axis; each frame starts with a shaped approach from the
//! end of the previous one, so every frame after the first starts from the same history.
//!
//! The correction fades in over the raster's lead-in and out over its lead-out (the fast
//! axis at rest there) so that it never steps the duty, and is learned only between them,
//! where it is applied in full. The feedback learned from is the previous tick's, at the
//! previous tick's time in the frame (the output it judges), less what the PI's integrator
//! held at rest at the start point when the approach ended: the integrator carries that hold
//! into every frame, and a correction learned from it could only be met by the proportional
//! term — by an error — so it would grow frame after frame. Learned from the difference, the
//! fixed point is an idle loop that keeps its hold: no error. (The integrator alone, not the
//! feedback: the approach has just ended, and the feedback there still holds a proportional
//! term of its last error, which the frame does not start with.)
//!
//! # The slow axis, per line
//! The fast axis x is learned in time bins over the frame ([`crate::ilc`]); the slow axis y
//! is learned **per line**. y stands still along every line and steps by the pitch in the
//! turnarounds, and what it gets wrong is not a transient: measured on the simulated stage
//! (`examples/scan_study.rs`: `pi-nn` trained 300 s, the experiment's 15 × 15 µm raster of
//! 16 lines at 10 lines/s) y's error is an offset held along the whole line (−0.69 µm at a
//! line's start, −0.51 µm at its end), alternating in sign from line to line on the steep
//! part of the upward branch (lines 10–15). The feedforward's step overshoots there, and
//! coming back starts a descending branch some 30× flatter, on which the integrator (its
//! time constant `1/(Ki·slope)` ~160 ms on a flat branch, against a line of 85 ms) moves the
//! duty by 0.05 but the position by only 0.2 µm; the next line then starts from that lower
//! branch and undershoots. A correction binned in time learned this with the frame's gain
//! where 0.01 duty is 2 µm and oscillated from frame to frame (y RMS 0.28–0.42 µm over ten
//! frames, worse than without learning). What y needs is one duty per line: after every
//! frame each line's correction grows by [`LINE_GAIN`] times the mean feedback (beyond the
//! rest hold) over that line's useful part — the turnarounds, where y steps, are not learned —
//! and it is applied as a constant along the line and blended to the next line's with y's
//! own step σ ([`RasterRun::slow_step`]), so the duty never steps; it fades in and out with
//! x's. Measured with the same study over ten frames, seed 1: y RMS 0.296 → 0.063 µm, x
//! unchanged (0.779 → 0.158 µm); seeds 2 and 3: y 0.281 → 0.046 and 0.248 → 0.045 µm;
//! `pi-pim` 0.177 → 0.077 µm, not monotonically (its ridge lines still flip between over-
//! and undershoot from frame to frame). A gain of 0.5 reached 0.052 µm in `pi-nn` but
//! 0.19 µm in `pi-pim`, 1.0 went through 0.68 µm at frame 3.
//!
//! Events: the scan's own (`ScanLineStart`, `ScanLine` per line of every frame, their
//! numbers from 0 in each frame), `ScanFrame` at the end of every frame (its errors over the
//! useful parts and the correction's peak), and `ScanDone` after the last frame with that
//! frame's errors. [`LearnedScan`] is what the stage keeps when the scan ends or is stopped:
//! the tables and what they are valid for (the raster and the mode), from which the next
//! learning scan of the same raster in the same mode continues. A stop in the tick that holds
//! after a frame (its `ScanFrame` still due) reports that frame's row first
//! ([`ScanLearnActivity::pending_frame`], the stage's abort), since its correction is kept.

use super::scanning::ScanActivity;
use super::{Ctx, Step};
use crate::ilc::{Correction, IlcConfig, Learner};
use crate::raster::{Raster, RasterRun, MAX_SCAN_LINES};
use crate::setpoint::MoveLimits;
use crate::shaper::Shaper;
use crate::stage::StageEvent;
use crate::types::{Axes, Mode, AXES};
use std::f64::consts::TAU;

/// Most frames one learning scan may run.
pub const MAX_SCAN_FRAMES: u32 = 100;

/// Size of the slow axis's per-line table.
const LINES: usize = MAX_SCAN_LINES as usize;

/// The slow axis's (y's) per-line learning gain: the share of a line's mean feedback (beyond
/// the rest hold) moved into that line's correction per frame.
pub const LINE_GAIN: f64 = 0.3;

/// A scan's learned correction and what it is valid for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LearnedScan {
    /// The raster it was learned on.
    pub raster: Raster,
    /// The mode it was learned in (the feedforward it corrects).
    pub mode: Mode,
    /// Frames learned in total.
    pub frames: u64,
    /// The fast axis's (x's) table over one frame (y's bins stay 0: y is learned per line).
    pub correction: Correction,
    /// The slow axis's (y's) correction per line, duty (the first `raster.lines` used).
    pub line_duty: [f64; LINES],
}

impl LearnedScan {
    /// No correction yet for `raster` in `mode`, at ticks of `dt_s`.
    pub fn zero(raster: Raster, mode: Mode, dt_s: f64) -> LearnedScan {
        let period_s = RasterRun::new(raster).duration_s();
        LearnedScan {
            raster,
            mode,
            frames: 0,
            correction: Correction::zero(crate::ilc::bins_for(period_s, dt_s)),
            line_duty: [0.0; LINES],
        }
    }

    /// Whether this correction serves `raster` in `mode`.
    pub fn serves(&self, raster: &Raster, mode: Mode) -> bool {
        self.mode == mode && self.raster == *raster
    }
}

/// The quintic smoothstep on [0, 1] (0 before, 1 after): the correction's fade.
fn fade(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 + s * (-15.0 + 6.0 * s))
}

/// A learning scan in progress.
#[derive(Debug, Clone, Copy)]
pub struct ScanLearnActivity {
    scan: ScanActivity,
    learner: Learner,
    raster: Raster,
    mode: Mode,
    limits: Axes<MoveLimits>,
    shapers: Axes<Shaper>,
    /// Frames to run, and the one in progress (from 1).
    frames: u32,
    frame: u32,
    frames_before: u64,
    frames_learned: u64,
    /// Time in the frame of the previous tick when it lay in the raster, and the line whose
    /// useful part it lay in: its feedback is learned.
    observe_at: Option<(f64, Option<u32>)>,
    /// The PI's integral at rest at the start point when the frame's approach ended, per
    /// axis, duty: the hold the frame starts with, which is not learned.
    rest_feedback_duty: Axes<f64>,
    /// y's correction per line, as applied in this frame.
    line_duty: [f64; LINES],
    /// y's feedback beyond the rest hold summed over each line's useful part in this frame,
    /// and the ticks summed.
    line_sum: [f64; LINES],
    line_ticks: [u32; LINES],
    /// Largest |correction|, duty.
    max_correction_duty: f64,
    /// A frame's `ScanFrame` not yet reported (its tick's event was taken), and whether the
    /// scan ends with it.
    pending: Option<(StageEvent, Option<StageEvent>)>,
}

impl ScanLearnActivity {
    /// `frames` frames of `raster` (validated) from the reference `from_um`, in `mode`,
    /// starting from `start` (a zero correction, or one learned before for this raster and
    /// mode), learning with `cfg`. `driver_lag_s` and `mode_hz` per axis give the lead's and
    /// the filter's defaults.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        raster: Raster,
        frames: u32,
        from_um: Axes<f64>,
        limits: &Axes<MoveLimits>,
        shapers: &Axes<Shaper>,
        cfg: &IlcConfig,
        start: &LearnedScan,
        driver_lag_s: Axes<f64>,
        mode_hz: Axes<f64>,
    ) -> ScanLearnActivity {
        let scan = ScanActivity::new(raster, from_um, limits, shapers);
        let period_s = scan.run().duration_s();
        ScanLearnActivity {
            scan,
            learner: Learner::new(cfg, start.correction, period_s, driver_lag_s, mode_hz),
            raster,
            mode: start.mode,
            limits: *limits,
            shapers: *shapers,
            frames: frames.max(1),
            frame: 1,
            frames_before: start.frames,
            frames_learned: 0,
            observe_at: None,
            rest_feedback_duty: [0.0; AXES],
            line_duty: start.line_duty,
            line_sum: [0.0; LINES],
            line_ticks: [0; LINES],
            max_correction_duty: cfg.max_correction_duty,
            pending: None,
        }
    }

    /// Where the raster starts, µm.
    pub fn start_um(&self) -> Axes<f64> {
        self.scan.start_um()
    }

    /// The frame in progress (from 1).
    pub fn frame(&self) -> u32 {
        self.frame
    }

    /// The correction as it stands, with what it is valid for.
    pub fn learned(&self) -> LearnedScan {
        LearnedScan {
            raster: self.raster,
            mode: self.mode,
            frames: self.frames_before + self.frames_learned,
            correction: *self.learner.correction(),
            line_duty: self.line_duty,
        }
    }

    /// y's correction at `t_s` after the raster started: the line's, and along y's step
    /// between two lines the step's own blend (σ) from one line's to the next's.
    fn line_output(&self, run: &RasterRun, t_s: f64) -> f64 {
        let (line, s) = run.slow_step(t_s);
        let k = line as usize;
        let c = self.line_duty[k];
        if s > 0.0 {
            c + (self.line_duty[k + 1] - c) * s
        } else {
            c
        }
    }

    /// Largest |y correction| over the raster's lines.
    fn line_peak(&self) -> f64 {
        let n = self.raster.lines as usize;
        self.line_duty[..n].iter().fold(0.0, |m, c| m.max(c.abs()))
    }

    /// The phase in the frame's table at `t_s` after the raster started.
    fn theta(run: &RasterRun, t_s: f64) -> f64 {
        TAU * (t_s / run.duration_s()).clamp(0.0, 1.0)
    }

    /// One tick.
    pub fn advance(&mut self, ctx: &mut Ctx) -> Step {
        if let Some((event, end)) = self.pending.take() {
            // The end of a frame whose event is still due: hold there one tick.
            let at = self.scan.run().end_um();
            let mut step = Step::follow(at, at);
            step.event = Some(event);
            step.end = end;
            if end.is_none() {
                self.next_frame(at);
            }
            return step;
        }
        if let Some((theta, line)) = self.observe_at.take() {
            let mut fb = ctx.feedback_duty;
            for axis in 0..AXES {
                fb[axis] -= self.rest_feedback_duty[axis];
            }
            self.learner.observe(theta, [fb[0], 0.0]);
            if let Some(k) = line {
                if fb[1].is_finite() {
                    self.line_sum[k as usize] += fb[1];
                    self.line_ticks[k as usize] += 1;
                }
            }
        }
        let mut step = self.scan.advance(ctx);
        let Some(t) = self.scan.raster_time_s() else {
            // Until the approach ends: what the integrator holds at rest at the start point.
            self.rest_feedback_duty = ctx.integral_duty;
            return step;
        };
        if t <= 0.0 {
            // The approach's last tick (it holds the start point).
            self.rest_feedback_duty = ctx.integral_duty;
        }
        let run = *self.scan.run();
        let duration_s = run.duration_s();
        let lead_s = run.line_start_s(0);
        let theta = Self::theta(&run, t);
        let scale = if lead_s > 0.0 {
            fade(t / lead_s).min(fade((duration_s - t) / lead_s))
        } else {
            1.0
        };
        let rate = TAU / duration_s;
        step.excitation_duty[0] = self.learner.output(0, theta, rate, scale);
        step.excitation_duty[1] = scale * self.line_output(&run, t);
        let Some(StageEvent::ScanDone {
            max_error_um,
            rms_error_um,
            ..
        }) = step.end
        else {
            // Only where the correction is applied in full: in the fades the feedback would
            // be learned into a correction that is not (yet) applied, and grow frame by frame.
            if scale >= 1.0 {
                let p = run.sample(t);
                self.observe_at = Some((theta, p.useful.then_some(p.line)));
            }
            return step;
        };
        // The frame is over: learn from it, report it, and go on or end.
        self.learner.end_period();
        self.end_lines();
        self.frames_learned += 1;
        let event = StageEvent::ScanFrame {
            frame: self.frame,
            max_error_um,
            rms_error_um,
            peak_correction_duty: [self.learner.correction().peak(0), self.line_peak()],
        };
        let last = self.frame >= self.frames;
        let end = if last { step.end } else { None };
        step.end = None;
        if step.event.is_some() {
            self.pending = Some((event, end));
        } else {
            step.event = Some(event);
            step.end = end;
            if !last {
                self.next_frame(run.end_um());
            }
        }
        step
    }

    /// The `ScanFrame` of a frame that is over but not yet reported (the one-tick hold after
    /// it): the stage reports it before [`ScanLearnActivity::abort`]'s event when the scan is
    /// ended in that tick, since that frame's correction is kept.
    pub fn pending_frame(&self) -> Option<StageEvent> {
        self.pending.map(|(frame, _)| frame)
    }

    /// Ended early: the frame in progress's `ScanDone` with `stopped` ([`ScanActivity::abort`]);
    /// the correction learned so far is kept by the stage. In the hold after a frame (see
    /// [`ScanLearnActivity::pending_frame`]) the next frame has measured nothing (`ScanDone`
    /// over no lines), or, after the last frame, the scan's own end.
    pub fn abort(&self) -> super::Aborted {
        match self.pending {
            None => self.scan.abort(),
            Some((_, end)) => super::Aborted {
                event: Some(end.unwrap_or(StageEvent::ScanDone {
                    lines: 0,
                    max_error_um: [0.0; AXES],
                    rms_error_um: [0.0; AXES],
                    stopped: true,
                })),
                hold_position: false,
            },
        }
    }

    /// The end of a frame for y: each line's correction grows by [`LINE_GAIN`] times the
    /// mean feedback beyond the rest hold over its useful part.
    fn end_lines(&mut self) {
        let m = self.max_correction_duty;
        for k in 0..self.raster.lines as usize {
            if self.line_ticks[k] > 0 {
                let mean = self.line_sum[k] / f64::from(self.line_ticks[k]);
                self.line_duty[k] = (self.line_duty[k] + LINE_GAIN * mean).clamp(-m, m);
            }
        }
        self.line_sum = [0.0; LINES];
        self.line_ticks = [0; LINES];
    }

    /// Starts the next frame: the approach from `from_um` (the end of this one) to the start.
    fn next_frame(&mut self, from_um: Axes<f64>) {
        self.frame += 1;
        self.scan = ScanActivity::new(self.raster, from_um, &self.limits, &self.shapers);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::raster::DEFAULT_TURNAROUND_FRACTION;
    use crate::stage::activity::testkit::{TestPlant, DT};

    fn raster() -> Raster {
        Raster {
            x_um: [3.0, 15.0],
            y_um: [4.0, 14.0],
            lines: 4,
            line_rate_hz: 20.0,
            serpentine: true,
            turnaround_fraction: DEFAULT_TURNAROUND_FRACTION,
        }
    }

    /// Runs a learning scan of `frames` on the test plant with a constant feedback:
    /// (frame events, line events per frame, the end, the largest excitation, the activity).
    fn run(
        frames: u32,
        start: &LearnedScan,
    ) -> (
        Vec<StageEvent>,
        Vec<u32>,
        StageEvent,
        f64,
        ScanLearnActivity,
    ) {
        let mut plant = TestPlant::at([2.0, 2.0]);
        let cfg = IlcConfig {
            gain: 0.5,
            lead_s: Some(0.0),
            filter_s: Some(0.0),
            ..IlcConfig::default()
        };
        let mut a = ScanLearnActivity::new(
            raster(),
            frames,
            [2.0, 2.0],
            &[MoveLimits::GENTLE; AXES],
            &[Shaper::identity(); AXES],
            &cfg,
            start,
            [0.0; AXES],
            [600.0; AXES],
        );
        let (mut frame_events, mut lines) = (Vec::new(), vec![0u32]);
        let mut max_excitation: f64 = 0.0;
        for _ in 0..2_000_000u64 {
            // At rest before each raster the integrator holds 0.005 on x, and the feedback
            // adds a proportional term to it (the approach has just ended); during the raster
            // the feedback is 0.01.
            let in_raster = a.scan.raster_time_s().is_some_and(|t| t > 0.0);
            let step = plant.advance(|ctx| {
                (ctx.feedback_duty, ctx.integral_duty) = if in_raster {
                    ([0.01, -0.02], [0.01, -0.02])
                } else {
                    ([0.008, 0.0], [0.005, 0.0])
                };
                a.advance(ctx)
            });
            max_excitation = max_excitation.max(step.excitation_duty[0].abs());
            match step.event {
                Some(e @ StageEvent::ScanFrame { .. }) => {
                    frame_events.push(e);
                    lines.push(0);
                }
                Some(StageEvent::ScanLine { .. }) => *lines.last_mut().unwrap() += 1,
                _ => {}
            }
            if let Some(end) = step.end {
                lines.pop();
                return (frame_events, lines, end, max_excitation, a);
            }
        }
        panic!("the learning scan did not end");
    }

    /// Every frame reports its lines and a `ScanFrame`, the last then `ScanDone`; the
    /// feedback beyond the integrator's hold at rest before the raster (not the feedback
    /// there, which holds a proportional term too) is learned as `gain · feedback` per frame
    /// on x and `LINE_GAIN · feedback` per line on y (the peak reported after each frame's
    /// update), added to the duty, and kept for the next scan of the same raster.
    #[test]
    fn frames_report_learn_the_feedback_and_continue_from_the_kept_correction() {
        let zero = LearnedScan::zero(raster(), Mode::PiLffc, DT);
        let (frames, lines, end, max_excitation, a) = run(3, &zero);
        assert_eq!(lines, [4, 4, 4], "every frame traces every line");
        assert_eq!(frames.len(), 3, "{frames:?}");
        for (k, f) in frames.iter().enumerate() {
            let StageEvent::ScanFrame {
                frame,
                peak_correction_duty,
                max_error_um,
                rms_error_um,
            } = *f
            else {
                panic!("{f:?}");
            };
            assert_eq!(frame, k as u32 + 1);
            let n = (k + 1) as f64;
            // x: 0.5 · (0.01 − 0.005); y: LINE_GAIN · (−0.02 − 0) on every line.
            assert!((peak_correction_duty[0] - 0.0025 * n).abs() < 1e-9, "{f:?}");
            assert!(
                (peak_correction_duty[1] - 0.02 * LINE_GAIN * n).abs() < 1e-9,
                "{f:?}"
            );
            assert!(rms_error_um[0] > 0.0 && rms_error_um[0] <= max_error_um[0]);
        }
        let StageEvent::ScanDone {
            lines: done_lines,
            max_error_um,
            ..
        } = end
        else {
            panic!("{end:?}");
        };
        assert_eq!(done_lines, 4);
        let StageEvent::ScanFrame {
            max_error_um: last_max,
            ..
        } = frames[2]
        else {
            unreachable!()
        };
        assert_eq!(
            max_error_um, last_max,
            "ScanDone carries the last frame's errors"
        );
        // Two frames' correction (0.005) was added during the third.
        assert!((max_excitation - 0.005).abs() < 1e-6, "{max_excitation}");
        let kept = a.learned();
        assert_eq!(kept.frames, 3);
        // y per line, none in its time table.
        for k in 0..4 {
            assert!((kept.line_duty[k] + 0.06 * LINE_GAIN).abs() < 1e-9, "{k}");
        }
        assert_eq!(kept.line_duty[4], 0.0, "no line 4");
        assert_eq!(kept.correction.peak(1), 0.0);
        // Nothing is learned where the correction fades in (the lead-in's first bin).
        assert_eq!(kept.correction.values(0)[0], 0.0);
        assert!((kept.correction.values(0)[kept.correction.bins() / 2] - 0.0075).abs() < 1e-9);
        assert!(kept.serves(&raster(), Mode::PiLffc) && !kept.serves(&raster(), Mode::PiNn));
        let mut other = raster();
        other.line_rate_hz = 10.0;
        assert!(!kept.serves(&other, Mode::PiLffc));
        // The next scan continues from it.
        let (frames, _, _, _, a) = run(1, &kept);
        let StageEvent::ScanFrame {
            peak_correction_duty,
            ..
        } = frames[0]
        else {
            unreachable!()
        };
        assert!((peak_correction_duty[0] - 0.01).abs() < 1e-9);
        assert_eq!(a.learned().frames, 4);
    }

    /// y is learned per line, from the feedback along each line's useful part only (not in
    /// the turnarounds, where y steps), and applied as a constant along each line that steps
    /// with y between lines (no jump in the duty); y's feedback reaches no time bin.
    #[test]
    fn y_is_learned_per_line_from_its_useful_part_and_steps_with_y() {
        let mut plant = TestPlant::at([2.0, 2.0]);
        let cfg = IlcConfig {
            gain: 0.5,
            lead_s: Some(0.0),
            filter_s: Some(0.0),
            ..IlcConfig::default()
        };
        let start = LearnedScan::zero(raster(), Mode::PiLffc, DT);
        let mut a = ScanLearnActivity::new(
            raster(),
            2,
            [2.0, 2.0],
            &[MoveLimits::GENTLE; AXES],
            &[Shaper::identity(); AXES],
            &cfg,
            &start,
            [0.0; AXES],
            [600.0; AXES],
        );
        let run = *a.scan.run();
        let gap_s = run.line_start_s(1) - run.line_start_s(0) - run.useful_s();
        let mut prev = None;
        let (mut checked, mut last, mut steepest) = (0u32, 0.0f64, 0.0f64);
        let mut learned = None;
        for _ in 0..2_000_000u64 {
            // The feedback the activity sees is the previous tick's: −0.01·(line + 1) along
            // that tick's line, 0.05 in the turnarounds and lead-in and lead-out.
            let fb_y = match prev {
                Some(p @ crate::raster::RasterPoint { useful: true, .. }) => {
                    -0.01 * f64::from(p.line + 1)
                }
                Some(_) => 0.05,
                None => 0.0,
            };
            let frame = a.frame();
            let step = plant.advance(|ctx| {
                ctx.feedback_duty = [0.0, fb_y];
                ctx.integral_duty = [0.0, fb_y];
                a.advance(ctx)
            });
            prev = a.scan.raster_time_s().map(|t| run.sample(t));
            if frame == 2 && a.frame() == 2 {
                let c: &LearnedScan = learned.get_or_insert_with(|| a.learned());
                let e = step.excitation_duty[1];
                if let Some(p) = prev.filter(|p| p.useful) {
                    assert!(
                        (e - c.line_duty[p.line as usize]).abs() < 1e-12,
                        "{p:?}: {e}"
                    );
                    checked += 1;
                }
                let between = prev.is_some_and(|p| !p.useful && p.velocity_um_per_s[1] != 0.0);
                if between {
                    steepest = steepest.max((e - last).abs());
                }
                last = e;
            }
            if step.end.is_some() {
                break;
            }
        }
        let c = learned.expect("a second frame");
        for k in 0..4 {
            let want = -0.01 * (k + 1) as f64 * LINE_GAIN;
            assert!(
                (c.line_duty[k] - want).abs() < 1e-12,
                "line {k}: {}",
                c.line_duty[k]
            );
        }
        assert_eq!(c.correction.peak(1), 0.0, "no time bins on y");
        assert_eq!(c.correction.peak(0), 0.0, "x saw no feedback");
        assert!(
            f64::from(checked) >= 4.0 * (run.useful_s() / DT - 1.0),
            "{checked}"
        );
        // Between lines the correction steps as y does, σ's steepest slope over the gap.
        let bound = 1.875 * 0.01 * LINE_GAIN * DT / gap_s;
        assert!(
            steepest <= 1.01 * bound && steepest > 0.9 * bound,
            "{steepest} vs {bound}"
        );
    }

    /// A stop in the tick that holds after a frame (its row still due): the stage reports
    /// that frame's row ([`ScanLearnActivity::pending_frame`]) and the scan's end over the
    /// next frame, which measured nothing; the frame's correction is kept.
    #[test]
    fn a_stop_in_the_hold_after_a_frame_keeps_that_frames_row() {
        // A turnaround shorter than a tick (as at a slower loop): the last line's end and the
        // frame's end fall in one tick.
        let r = Raster {
            x_um: [3.0, 4.0],
            y_um: [4.0, 5.0],
            lines: 2,
            line_rate_hz: 1000.0,
            serpentine: true,
            turnaround_fraction: 0.05,
        };
        let mut plant = TestPlant::at([3.0, 4.0]);
        let start = LearnedScan::zero(r, Mode::PiLffc, DT);
        let mut a = ScanLearnActivity::new(
            r,
            MAX_SCAN_FRAMES,
            [3.0, 4.0],
            &[MoveLimits::GENTLE; AXES],
            &[Shaper::identity(); AXES],
            &IlcConfig::default(),
            &start,
            [0.0; AXES],
            [600.0; AXES],
        );
        let mut ticks = 0u32;
        while a.pending.is_none() {
            let step = plant.advance(|ctx| {
                ctx.feedback_duty = [0.01, 0.01];
                a.advance(ctx)
            });
            assert!(step.end.is_none());
            ticks += 1;
            assert!(ticks < 1_000_000, "no hold after a frame");
        }
        let frame = a.frame();
        let Some(StageEvent::ScanFrame { frame: f, .. }) = a.pending_frame() else {
            panic!("{:?}", a.pending_frame());
        };
        assert_eq!(f, frame, "the frame just over");
        assert_eq!(
            a.abort().event,
            Some(StageEvent::ScanDone {
                lines: 0,
                max_error_um: [0.0; AXES],
                rms_error_um: [0.0; AXES],
                stopped: true,
            })
        );
        assert_eq!(
            a.learned().frames,
            u64::from(frame),
            "the frame's correction is kept"
        );
    }

    /// The correction fades in from zero at the raster's start (no step in the duty).
    #[test]
    fn the_correction_fades_in_without_a_step() {
        let mut start = LearnedScan::zero(raster(), Mode::PiLffc, DT);
        let n = start.correction.bins();
        let v = vec![0.05; n];
        start.correction = Correction::from_values([&v, &v]).unwrap();
        let mut plant = TestPlant::at([2.0, 2.0]);
        let mut a = ScanLearnActivity::new(
            raster(),
            1,
            [2.0, 2.0],
            &[MoveLimits::GENTLE; AXES],
            &[Shaper::identity(); AXES],
            &IlcConfig::default(),
            &start,
            [0.0; AXES],
            [600.0; AXES],
        );
        let (mut last, mut biggest_step, mut peak) = (0.0f64, 0.0f64, 0.0f64);
        for _ in 0..2_000_000u64 {
            let step = plant.advance(|ctx| a.advance(ctx));
            let e = step.excitation_duty[0];
            biggest_step = biggest_step.max((e - last).abs());
            peak = peak.max(e);
            last = e;
            if step.end.is_some() {
                break;
            }
        }
        assert!((peak - 0.05).abs() < 1e-9, "{peak}");
        assert!(last.abs() < 1e-9, "faded out at the end: {last}");
        // The smoothstep's steepest slope (1.875) over the lead-in, not the 0.05 at once.
        let lead_s = RasterRun::new(raster()).line_start_s(0);
        let bound = 1.875 * 0.05 * DT / lead_s;
        assert!(
            biggest_step <= 1.01 * bound && bound < 0.003,
            "{biggest_step} {bound}"
        );
    }
}
