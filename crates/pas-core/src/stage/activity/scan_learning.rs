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
//! previous tick's time in the frame (the output it judges), less what the feedback held at
//! rest at the start point before the raster began: the PI's integrator carries that hold
//! into every frame, and a correction learned from it could only be met by the proportional
//! term — by an error — so it would grow frame after frame. Learned from the difference, the
//! fixed point is an idle loop that keeps its hold: no error.
//!
//! Events: the scan's own (`ScanLineStart`, `ScanLine` per line of every frame, their
//! numbers from 0 in each frame), `ScanFrame` at the end of every frame (its errors over the
//! useful parts and the correction's peak), and `ScanDone` after the last frame with that
//! frame's errors. [`LearnedScan`] is what the stage keeps when the scan ends or is stopped:
//! the table and what it is valid for (the raster and the mode), from which the next learning
//! scan of the same raster in the same mode continues.

use super::scanning::ScanActivity;
use super::{Ctx, Step};
use crate::ilc::{Correction, IlcConfig, Learner};
use crate::raster::{Raster, RasterRun};
use crate::setpoint::MoveLimits;
use crate::shaper::Shaper;
use crate::stage::StageEvent;
use crate::types::{Axes, Mode, AXES};
use std::f64::consts::TAU;

/// Most frames one learning scan may run.
pub const MAX_SCAN_FRAMES: u32 = 100;

/// A scan's learned correction and what it is valid for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LearnedScan {
    /// The raster it was learned on.
    pub raster: Raster,
    /// The mode it was learned in (the feedforward it corrects).
    pub mode: Mode,
    /// Frames learned in total.
    pub frames: u64,
    /// The table over one frame.
    pub correction: Correction,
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
    /// Time in the frame of the previous tick when it lay in the raster: its feedback is
    /// learned.
    observe_at: Option<f64>,
    /// The feedback at rest at the start point before the frame's raster, per axis, duty:
    /// the integrator's hold there, which the frame starts with and which is not learned.
    rest_feedback_duty: Axes<f64>,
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
        }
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
        if let Some(theta) = self.observe_at.take() {
            let mut fb = ctx.feedback_duty;
            for axis in 0..AXES {
                fb[axis] -= self.rest_feedback_duty[axis];
            }
            self.learner.observe(theta, fb);
        }
        let mut step = self.scan.advance(ctx);
        let Some(t) = self.scan.raster_time_s() else {
            // Until the raster starts: what the feedback holds at rest at the start point.
            self.rest_feedback_duty = ctx.feedback_duty;
            return step;
        };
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
        for axis in 0..AXES {
            step.excitation_duty[axis] = self.learner.output(axis, theta, rate, scale);
        }
        let Some(StageEvent::ScanDone {
            max_error_um,
            rms_error_um,
            ..
        }) = step.end
        else {
            // Only where the correction is applied in full: in the fades the feedback would
            // be learned into a correction that is not (yet) applied, and grow frame by frame.
            if scale >= 1.0 {
                self.observe_at = Some(theta);
            }
            return step;
        };
        // The frame is over: learn from it, report it, and go on or end.
        self.learner.end_period();
        self.frames_learned += 1;
        let event = StageEvent::ScanFrame {
            frame: self.frame,
            max_error_um,
            rms_error_um,
            peak_correction_duty: [
                self.learner.correction().peak(0),
                self.learner.correction().peak(1),
            ],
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

    /// Ended early: the frame in progress's `ScanDone` with `stopped` ([`ScanActivity::abort`]);
    /// the correction learned so far is kept by the stage.
    pub fn abort(&self) -> super::Aborted {
        self.scan.abort()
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
            // The feedback holds 0.005 on x at rest before each raster, 0.01 during it.
            let in_raster = a.scan.raster_time_s().is_some_and(|t| t > 0.0);
            let step = plant.advance(|ctx| {
                ctx.feedback_duty = if in_raster {
                    [0.01, -0.02]
                } else {
                    [0.005, 0.0]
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
    /// feedback beyond its hold at rest before the raster is learned as `gain · feedback` per
    /// frame (the peak reported after each frame's update), added to the duty, and kept for
    /// the next scan of the same raster.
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
            // x: 0.5 · (0.01 − 0.005); y: 0.5 · (−0.02 − 0).
            assert!((peak_correction_duty[0] - 0.0025 * n).abs() < 1e-9, "{f:?}");
            assert!((peak_correction_duty[1] - 0.010 * n).abs() < 1e-9, "{f:?}");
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
