//! The wave activity: a shaped approach to the wave's first point ([`Approach`]), then the
//! wave ([`crate::wave`]) of both axes on one clock, so both start on the same tick; an
//! axis without a waveform holds where it was. The errors (reference − measured, per axis,
//! max and RMS, as `TrackDone`) are taken over the wave's measured cycles (after the ramp
//! in), and `WaveDone` reports them: at the end of a finite wave, or — with `stopped` — when
//! the wave is ended early (`stop`, `servo off`, a fault), which is how a continuous wave
//! ends. `stop` holds the reference where it is, as for any motion.
//!
//! Square, triangle and table waves pass through the axis's input shaper (see
//! [`crate::wave`]); a wave's end then waits for the shaper's last impulse, so the
//! reference comes to rest. The velocity goes with the reference (the feedforward leads the
//! driver lag, as for a trajectory).
//!
//! The wave (tables included) is held inline: plain data, no heap.

use super::approach::Approach;
use super::{Aborted, Ctx, Step};
use crate::setpoint::{ErrorStats, MoveLimits};
use crate::shaper::Shaper;
use crate::stage::StageEvent;
use crate::types::{Axes, AXES};
use crate::wave::{Wave, WaveRun};

/// A wave in progress.
#[derive(Debug, Clone, Copy)]
pub struct WaveActivity {
    run: WaveRun,
    approach: Approach,
    /// Per axis the shaper its waveform passes through (the identity for a sine).
    shapers: Axes<Shaper>,
    /// Where an axis without a waveform holds, µm.
    hold_um: Axes<f64>,
    /// Time since the wave started (after the approach), s.
    t_s: f64,
    stats: ErrorStats,
}

impl WaveActivity {
    /// `wave` (validated) from the reference `from_um`: the approach to its first point is
    /// planned within `limits` and shaped by `shapers`, which also shape the waveforms that
    /// are shaped; its time ramps over `ramp_cycles` of its periods.
    pub fn new(
        wave: &Wave,
        from_um: Axes<f64>,
        limits: &Axes<MoveLimits>,
        shapers: &Axes<Shaper>,
        ramp_cycles: f64,
    ) -> WaveActivity {
        let run = WaveRun::new(wave, ramp_cycles);
        let mut start = from_um;
        let mut wave_shapers = [Shaper::identity(); AXES];
        for axis in 0..AXES {
            if let Some(s) = run.start_um(axis) {
                start[axis] = s;
            }
            if wave.axes[axis].is_some_and(|w| w.shaped()) {
                wave_shapers[axis] = shapers[axis];
            }
        }
        WaveActivity {
            run,
            approach: Approach::new(from_um, start, limits, shapers),
            shapers: wave_shapers,
            hold_um: from_um,
            t_s: 0.0,
            stats: ErrorStats::default(),
        }
    }

    /// Where the wave starts, µm.
    pub fn start_um(&self) -> Axes<f64> {
        self.approach.to_um()
    }

    /// The wave's timing.
    pub fn run(&self) -> &WaveRun {
        &self.run
    }

    /// Time since the wave itself started (after the approach), s; `None` while approaching.
    pub fn wave_time_s(&self) -> Option<f64> {
        (!self.approach.running()).then_some(self.t_s)
    }

    /// The reference (µm) and velocity (µm/s) of the wave at `t_s` after its start: what
    /// the stage follows (shaped where the waveform is).
    #[inline]
    pub fn reference(&self, t_s: f64) -> (Axes<f64>, Axes<f64>) {
        let mut r = self.hold_um;
        let mut v = [0.0; AXES];
        for axis in 0..AXES {
            if self.run.wave().axes[axis].is_some() {
                let run = &self.run;
                (r[axis], v[axis]) =
                    self.shapers[axis].shape(t_s, |t| run.sample(axis, t).unwrap_or((0.0, 0.0)));
            }
        }
        (r, v)
    }

    fn done_event(&self, stopped: bool) -> StageEvent {
        StageEvent::WaveDone {
            max_error_um: self.stats.max_um(),
            rms_error_um: self.stats.rms_um(),
            cycles: if self.approach.running() {
                0.0
            } else {
                self.run.cycles_at(self.t_s)
            },
            stopped,
        }
    }

    /// One tick.
    pub fn advance(&mut self, ctx: &mut Ctx) -> Step {
        if let Some(step) = self.approach.step(ctx.dt_s) {
            return step;
        }
        self.t_s += ctx.dt_s;
        let (r, velocity) = self.reference(self.t_s);
        if self.run.measuring(self.t_s) {
            // This tick's reference against this tick's measured position (as a Sample).
            let mut e = [0.0; AXES];
            for axis in 0..AXES {
                e[axis] = r[axis] - ctx.position_um[axis];
            }
            self.stats.add(e);
        }
        let mut step = Step::follow(r, r);
        step.velocity_um_per_s = velocity;
        let settle_s = self.shapers[0]
            .duration_s()
            .max(self.shapers[1].duration_s());
        if self.run.done(self.t_s - settle_s) {
            step.end = Some(self.done_event(false));
        }
        step
    }

    /// Ended early: the errors so far, `stopped`; the reference holds where it is.
    pub fn abort(&self) -> Aborted {
        Aborted {
            event: Some(self.done_event(true)),
            hold_position: false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shaper::{ShaperKind, DEFAULT_MODES};
    use crate::stage::activity::testkit::{TestPlant, DT};
    use crate::wave::{AxisWave, Shape, Table};
    use std::f64::consts::PI;

    fn lissajous(cycles: Option<f64>) -> Wave {
        Wave {
            axes: [
                Some(AxisWave {
                    shape: Shape::Sine {
                        amplitude_um: 3.0,
                        freq_hz: 5.0,
                    },
                    offset_um: 9.0,
                    phase_rad: 0.0,
                }),
                Some(AxisWave {
                    shape: Shape::Sine {
                        amplitude_um: 2.0,
                        freq_hz: 10.0,
                    },
                    offset_um: 8.0,
                    phase_rad: PI / 2.0,
                }),
            ],
            cycles,
        }
    }

    #[test]
    fn approach_then_both_axes_on_one_clock_then_wave_done_with_the_errors() {
        let mut plant = TestPlant::at([3.0, 3.0]);
        let limits = [MoveLimits::GENTLE; AXES];
        let wave = lissajous(Some(2.0));
        let mut w = WaveActivity::new(&wave, [3.0, 3.0], &limits, &[Shaper::identity(); AXES], 1.0);
        assert_eq!(w.start_um(), [9.0, 10.0]);
        let (mut ticks, mut end, mut waved) = (0u32, None, 0u32);
        while end.is_none() && ticks < 200_000 {
            let step = plant.advance(|ctx| w.advance(ctx));
            ticks += 1;
            if let Some(t) = w.wave_time_s() {
                waved += 1;
                // Both axes follow their formula at the same wave time: one clock.
                let (tau, _) = w.run().warp(t);
                let x = 9.0 + 3.0 * (2.0 * PI * 5.0 * tau).sin();
                let y = 8.0 + 2.0 * (2.0 * PI * 10.0 * tau + PI / 2.0).sin();
                assert!((step.reference_um[0] - x).abs() < 1e-9, "{t}");
                assert!((step.reference_um[1] - y).abs() < 1e-9, "{t}");
                assert_eq!(step.target_um, step.reference_um);
            } else {
                assert_eq!(step.target_um, [9.0, 10.0]);
            }
            end = step.end;
        }
        let Some(StageEvent::WaveDone {
            max_error_um,
            rms_error_um,
            cycles,
            stopped,
        }) = end
        else {
            panic!("no WaveDone: {end:?}");
        };
        assert!(!stopped);
        assert!((cycles - 2.0).abs() < 1e-9, "{cycles}");
        // 1 ms behind: x at 5 Hz, 3 µm peaks ~0.094 µm, y at 10 Hz, 2 µm ~0.126 µm.
        assert!(
            max_error_um[0] > 0.07 && max_error_um[0] < 0.12,
            "{max_error_um:?}"
        );
        assert!(
            max_error_um[1] > 0.1 && max_error_um[1] < 0.16,
            "{max_error_um:?}"
        );
        for a in 0..AXES {
            assert!(rms_error_um[a] > 0.0 && rms_error_um[a] < max_error_um[a]);
        }
        // Two periods of 0.2 s plus a ramp of one in and one out.
        assert!(((waved as f64) * DT - 0.8).abs() < 2.0 * DT, "{waved}");
    }

    #[test]
    fn a_continuous_wave_runs_until_aborted_and_reports_stopped() {
        let mut plant = TestPlant::at([9.0, 8.0]);
        let limits = [MoveLimits::GENTLE; AXES];
        let table = Table::new(1, &[7.0, 9.0, 8.0, 6.0], 20.0).unwrap();
        let wave = Wave {
            axes: [
                None,
                Some(AxisWave {
                    shape: Shape::Table(table),
                    offset_um: 0.0,
                    phase_rad: 0.0,
                }),
            ],
            cycles: None,
        };
        let zvd = [
            Shaper::new(ShaperKind::Zvd, DEFAULT_MODES[0]),
            Shaper::new(ShaperKind::Zvd, DEFAULT_MODES[1]),
        ];
        let mut w = WaveActivity::new(&wave, [9.0, 8.0], &limits, &zvd, 0.0);
        assert_eq!(w.start_um(), [9.0, 7.0]);
        for _ in 0..100_000 {
            let step = plant.advance(|ctx| w.advance(ctx));
            assert_eq!(step.end, None, "a continuous wave does not end by itself");
            assert_eq!(
                step.reference_um[0], 9.0,
                "the axis without a waveform holds"
            );
        }
        // The table is shaped: the reference at a point's time is the points around it
        // weighted by the shaper, not the point.
        let t = w.wave_time_s().unwrap();
        assert!(t > 5.0);
        let Aborted {
            event:
                Some(StageEvent::WaveDone {
                    cycles,
                    stopped,
                    rms_error_um,
                    ..
                }),
            hold_position: false,
        } = w.abort()
        else {
            panic!("{:?}", w.abort());
        };
        assert!(stopped);
        // 0.2 s periods, no ramp: every full period since the wave started counts.
        assert!((cycles - t / 0.2).abs() < 1e-9, "{cycles} {t}");
        assert!(rms_error_um[1] > 0.0);
        let (r, _) = w.reference(1.0);
        assert!(
            (r[1] - 7.0).abs() > 1e-3 && (r[1] - 7.0).abs() < 0.5,
            "{r:?}"
        );
    }
}
