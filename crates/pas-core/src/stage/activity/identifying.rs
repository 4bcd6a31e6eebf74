//! The identify activity: measures, per axis, the frequency response duty → position and a
//! relay experiment's limit cycle on the live plant, at the operating point where the stage
//! holds, with a bounded excitation. What it measured leaves as events; the analysis
//! ([`crate::identify::analyse`]) runs once at the end, off the control thread.
//!
//! # Why the analysis is not done here
//! The activity lives inside the stage and must not allocate in a tick, and a model fit does
//! (and takes far longer than a tick). Each measured point is therefore handed out the tick
//! it is measured, as a small event ([`StageEvent::IdentifyPoint`], then
//! [`StageEvent::IdentifyRelay`] and at the end [`StageEvent::IdentifyDone`]); whoever
//! started the identification (the daemon, an experiment, a test) collects them with
//! [`crate::identify::Capture`] and analyses them. The activity itself keeps O(1) state:
//! running sums of the current window, the previous window's estimate, the relay's cycle
//! statistics — no sample buffers.
//!
//! # Procedure (both axes in mode `pi`, one axis excited at a time, the other holding)
//! 1. **Hold** `settle_s` at the reference the stage held when the command came.
//! 2. **Coarse sweep**: a sine of `coarse_points` log-spaced frequencies from `min_hz` to
//!    `max_hz`, added to the duty the PI computes (the PI holds the operating point: its
//!    bandwidth is far below the sweep). Per frequency, windows of `window_cycles` periods
//!    (at least `window_min_s`) are fitted ([`crate::identify::SignalFit`]) for the duty
//!    written and the position measured, until two windows in a row agree within
//!    `agree` (the transient of the frequency change has died out), at most `max_windows`.
//!    The duty amplitude aims at `excitation_um` of position from the last point's gain,
//!    within [`IdentifyConfig::min_duty`, `max_duty`].
//! 3. **Fine sweep**: `fine_points` frequencies within ±`fine_span` of the coarse sweep's
//!    largest gain (the resonance), the same way.
//! 4. **Relay**: a relay on the position error, added to the PI's duty, of the amplitude that
//!    gives a limit cycle of about `relay_um` from the largest gain measured (at most
//!    `relay_duty`); the
//!    first `relay_skip_cycles` cycles are dropped, the next `relay_cycles` averaged (period
//!    and half peak-to-peak), at most `relay_max_s`.
//! 5. **Rest** `settle_s`, then the next axis, or the end.
//!
//! # Safety
//! The excitation is bounded in duty; if the position leaves ±`max_excursion_um` of the
//! operating point or the duty reaches 0 or 1, the excitation stops at once and the
//! identification ends with a reason ([`IdentifyStop`]): the stage holds the operating point.
//! An encoder fault stops it like any other activity (the stage's fault latch).

use super::{Ctx, Step};
use crate::identify::{RelayMeasurement, ResponsePoint, SignalFit};
use crate::stage::StageEvent;
use crate::types::{Axes, Mode, AXES};
use nalgebra::Complex;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Settings of the identification procedure (see the [module docs](self)).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IdentifyConfig {
    /// Hold before and after each axis, s.
    pub settle_s: f64,
    /// Lowest frequency of the sweep, Hz.
    pub min_hz: f64,
    /// Highest frequency of the sweep, Hz.
    pub max_hz: f64,
    /// Points of the coarse, log-spaced sweep.
    pub coarse_points: u32,
    /// Points of the fine sweep around the resonance.
    pub fine_points: u32,
    /// Half-width of the fine sweep, as a fraction of the coarse peak's frequency.
    pub fine_span: f64,
    /// Position amplitude the excitation aims at, µm.
    pub excitation_um: f64,
    /// Smallest duty amplitude of the sine.
    pub min_duty: f64,
    /// Largest duty amplitude of the sine.
    pub max_duty: f64,
    /// Periods per window.
    pub window_cycles: f64,
    /// Shortest window, s.
    pub window_min_s: f64,
    /// Two windows agree when their gains differ by at most this fraction (plus noise).
    pub agree: f64,
    /// Most windows per frequency.
    pub max_windows: u32,
    /// Position amplitude the relay aims at, µm: the relay's duty is set from the largest gain
    /// the sweep measured (`a = 4h/π · |G|` at the limit cycle, which lies near the peak).
    pub relay_um: f64,
    /// Largest relay amplitude, duty.
    pub relay_duty: f64,
    /// Relay cycles dropped before averaging.
    pub relay_skip_cycles: u32,
    /// Relay cycles averaged.
    pub relay_cycles: u32,
    /// Longest relay experiment, s.
    pub relay_max_s: f64,
    /// Largest |position − operating point| during the excitation, µm.
    pub max_excursion_um: f64,
}

impl Default for IdentifyConfig {
    /// A sweep over 40–2500 Hz (lowest modes of 300–1200 Hz lie well inside), 0.15 µm of
    /// excitation (2.5 encoder counts, averaged over thousands of samples per window: small
    /// enough that the hysteresis stays nearly linear — larger sines overstate the lag),
    /// windows of 8 periods; a relay cycle of ~0.3 µm.
    fn default() -> Self {
        IdentifyConfig {
            settle_s: 0.3,
            min_hz: 40.0,
            max_hz: 2500.0,
            coarse_points: 40,
            fine_points: 24,
            fine_span: 0.12,
            excitation_um: 0.1,
            min_duty: 0.002,
            max_duty: 0.1,
            window_cycles: 8.0,
            window_min_s: 0.01,
            agree: 0.03,
            max_windows: 24,
            relay_um: 0.3,
            relay_duty: 0.1,
            relay_skip_cycles: 6,
            relay_cycles: 24,
            relay_max_s: 0.5,
            max_excursion_um: 2.0,
        }
    }
}

/// Why an [`IdentifyConfig`] is invalid.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("identify.{field} must be {domain}, got {value}")]
pub struct IdentifyConfigError {
    /// The field.
    pub field: &'static str,
    /// The domain it must be in.
    pub domain: &'static str,
    /// The value found.
    pub value: f64,
}

impl IdentifyConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), IdentifyConfigError> {
        let err = |field, domain, value| {
            Err(IdentifyConfigError {
                field,
                domain,
                value,
            })
        };
        for (field, v) in [
            ("settle_s", self.settle_s),
            ("min_hz", self.min_hz),
            ("fine_span", self.fine_span),
            ("excitation_um", self.excitation_um),
            ("min_duty", self.min_duty),
            ("window_cycles", self.window_cycles),
            ("window_min_s", self.window_min_s),
            ("agree", self.agree),
            ("relay_duty", self.relay_duty),
            ("relay_um", self.relay_um),
            ("relay_max_s", self.relay_max_s),
            ("max_excursion_um", self.max_excursion_um),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return err(field, "finite and > 0", v);
            }
        }
        if !(self.max_hz.is_finite() && self.max_hz > self.min_hz) {
            return err("max_hz", "finite and > min_hz", self.max_hz);
        }
        if !(self.max_duty.is_finite() && self.max_duty >= self.min_duty && self.max_duty <= 0.5) {
            return err("max_duty", "in [min_duty, 0.5]", self.max_duty);
        }
        if self.relay_duty > 0.5 {
            return err("relay_duty", "at most 0.5", self.relay_duty);
        }
        for (field, v, lo) in [
            ("coarse_points", self.coarse_points, 8),
            ("fine_points", self.fine_points, 0),
            ("max_windows", self.max_windows, 2),
            ("relay_cycles", self.relay_cycles, 2),
        ] {
            if !(lo..=1000).contains(&v) {
                return err(
                    field,
                    "in range (8 coarse, 2 windows and cycles; at most 1000)",
                    f64::from(v),
                );
            }
        }
        Ok(())
    }
}

/// Why an identification ended before it was complete.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IdentifyStop {
    /// The position left ±`max_excursion_um` of the operating point (or the workspace).
    Excursion,
    /// The duty reached 0 or 1 (the operating point is too near an end of the duty range).
    DutyLimit,
}

/// What one axis's procedure is doing.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    /// Holding before an axis (or before the end).
    Hold,
    /// Sweeping: point `index` (coarse first, then fine).
    Sweep,
    /// The relay experiment.
    Relay,
}

/// The point being measured.
#[derive(Debug, Clone, Copy, Default)]
struct Window {
    /// The position's fit and the duty's, over the current window.
    y: SignalFit,
    u: SignalFit,
    /// Ticks in the current window, and its length.
    ticks: u32,
    len: u32,
    /// Windows finished at this frequency.
    windows: u32,
    /// The last finished window's gain.
    last: Option<Complex<f64>>,
}

/// The relay's running statistics.
#[derive(Debug, Clone, Copy, Default)]
struct Relay {
    sign: f64,
    cycles: u32,
    ticks: u32,
    y_max: f64,
    y_min: f64,
    n: u32,
    period: [f64; 2],
    amplitude: [f64; 2],
}

/// An identification in progress. See the [module docs](self).
#[derive(Debug, Clone, Copy)]
pub struct IdentifyActivity {
    axes: Axes<bool>,
    /// The axis being identified (`AXES`: none left).
    axis: usize,
    phase: Phase,
    /// Time in the phase, s.
    t_s: f64,
    /// The operating point held, µm.
    hold_um: Axes<f64>,
    /// The duty at the start of the sweep (subtracted for conditioning).
    duty0: f64,
    /// Point index (coarse then fine).
    index: u32,
    frequency_hz: f64,
    amplitude_duty: f64,
    /// The excitation's phase this tick and the last, rad.
    theta: f64,
    prev_theta: f64,
    /// Window time of the last tick's excitation, s.
    prev_t_s: f64,
    window: Window,
    /// The coarse sweep's largest |G| and where.
    peak: (f64, f64),
    relay: Relay,
    /// The largest |G| measured on the axis, µm per duty.
    max_gain: f64,
    /// The relay's amplitude, duty.
    relay_duty: f64,
    excitation: f64,
}

impl IdentifyActivity {
    /// An identification of `axes` at the operating point `hold_um` (the stage's reference).
    pub fn new(axes: Axes<bool>, hold_um: Axes<f64>) -> IdentifyActivity {
        let first = (0..AXES).find(|&a| axes[a]).unwrap_or(AXES);
        IdentifyActivity {
            axes,
            axis: first,
            phase: Phase::Hold,
            t_s: 0.0,
            hold_um,
            duty0: 0.0,
            index: 0,
            frequency_hz: 0.0,
            amplitude_duty: 0.0,
            theta: 0.0,
            prev_theta: 0.0,
            prev_t_s: 0.0,
            window: Window::default(),
            peak: (0.0, 0.0),
            relay: Relay::default(),
            max_gain: 0.0,
            relay_duty: 0.0,
            excitation: 0.0,
        }
    }

    /// The axes being identified.
    pub fn axes(&self) -> Axes<bool> {
        self.axes
    }

    /// The operating point, µm.
    pub fn hold_um(&self) -> Axes<f64> {
        self.hold_um
    }

    fn frequency_of(&self, cfg: &IdentifyConfig, index: u32) -> f64 {
        if index < cfg.coarse_points {
            let s = f64::from(index) / f64::from(cfg.coarse_points - 1);
            cfg.min_hz * (cfg.max_hz / cfg.min_hz).powf(s)
        } else {
            let i = f64::from(index - cfg.coarse_points);
            let n = f64::from(cfg.fine_points.max(2) - 1);
            // No gain measured at all (nothing responded): the band's middle.
            let f0 = if self.peak.1 > 0.0 {
                self.peak.1
            } else {
                (cfg.min_hz * cfg.max_hz).sqrt()
            };
            f0 * (1.0 - cfg.fine_span + 2.0 * cfg.fine_span * i / n)
        }
    }

    fn start_point(&mut self, cfg: &IdentifyConfig, dt_s: f64) {
        self.frequency_hz = self.frequency_of(cfg, self.index);
        let w_s = (cfg.window_cycles / self.frequency_hz).max(cfg.window_min_s);
        self.window = Window {
            len: ((w_s / dt_s).round() as u32).max(4),
            ..Window::default()
        };
        self.t_s = 0.0;
    }

    fn next_axis(&mut self) {
        self.axis = (self.axis + 1..AXES)
            .find(|&a| self.axes[a])
            .unwrap_or(AXES);
    }

    /// One tick.
    pub fn advance(&mut self, ctx: &mut Ctx) -> Step {
        let cfg = ctx.cfg.identify;
        let dt = ctx.dt_s;
        let mut step = Step::follow(self.hold_um, self.hold_um);
        step.modes = Some([Mode::Pi; AXES]);
        self.t_s += dt;
        let axis = self.axis;
        if axis < AXES && self.phase != Phase::Hold {
            let y = ctx.position_um[axis];
            let d = ctx.duty[axis];
            if (y - self.hold_um[axis]).abs() > cfg.max_excursion_um
                || !ctx.cfg.workspace.contains(axis, y)
            {
                return self.stop(step, IdentifyStop::Excursion);
            }
            if !(d > 0.0 && d < 1.0) {
                return self.stop(step, IdentifyStop::DutyLimit);
            }
        }
        match self.phase {
            Phase::Hold => {
                if self.t_s >= cfg.settle_s {
                    if axis >= AXES {
                        step.end = Some(StageEvent::IdentifyDone {
                            axes: self.axes,
                            operating_point_um: self.hold_um,
                            stopped: None,
                        });
                        return step;
                    }
                    self.phase = Phase::Sweep;
                    self.index = 0;
                    self.peak = (0.0, 0.0);
                    self.max_gain = 0.0;
                    self.duty0 = ctx.duty[axis];
                    self.amplitude_duty = cfg.max_duty.min(0.4 * cfg.max_duty.max(cfg.min_duty));
                    self.theta = 0.0;
                    self.start_point(&cfg, dt);
                    self.excitation = 0.0;
                } else {
                    self.excitation = 0.0;
                }
            }
            Phase::Sweep => {
                step.event = self.sweep_tick(ctx, &cfg);
            }
            Phase::Relay => {
                step.event = self.relay_tick(ctx, &cfg);
            }
        }
        if axis < AXES {
            step.excitation_duty[axis] = self.excitation;
        }
        step
    }

    fn stop(&mut self, mut step: Step, why: IdentifyStop) -> Step {
        self.excitation = 0.0;
        step.end = Some(StageEvent::IdentifyDone {
            axes: self.axes,
            operating_point_um: self.hold_um,
            stopped: Some(why),
        });
        step
    }

    /// A sweep tick: accounts last tick's excitation against this tick's measurement, and
    /// computes this tick's excitation.
    fn sweep_tick(&mut self, ctx: &Ctx, cfg: &IdentifyConfig) -> Option<StageEvent> {
        let axis = self.axis;
        let dt = ctx.dt_s;
        let mut event = None;
        if self.window.ticks > 0 || self.window.windows > 0 || self.t_s > dt * 1.5 {
            // The position measured now answers the duty written last tick (`ctx.duty`),
            // which carried last tick's phase.
            let (s, c) = self.prev_theta.sin_cos();
            let t = self.prev_t_s;
            self.window
                .y
                .add_sc(t, s, c, ctx.position_um[axis] - self.hold_um[axis]);
            self.window.u.add_sc(t, s, c, ctx.duty[axis] - self.duty0);
            self.window.ticks += 1;
        }
        if (ctx.position_um[axis] - self.hold_um[axis]).abs() > 0.5 * cfg.max_excursion_um
            && self.amplitude_duty > cfg.min_duty
        {
            // Half the allowed excursion: a resonance sharper than the last point's gain
            // foretold. Halve the amplitude and measure this frequency again.
            self.amplitude_duty = (0.5 * self.amplitude_duty).max(cfg.min_duty);
            self.window.y = SignalFit::default();
            self.window.u = SignalFit::default();
            self.window.ticks = 0;
            self.window.windows = 0;
            self.window.last = None;
        } else if self.window.ticks >= self.window.len {
            event = self.finish_window(ctx, cfg);
        }
        if self.phase != Phase::Sweep {
            return event;
        }
        let w = 2.0 * PI * self.frequency_hz;
        self.prev_theta = self.theta;
        self.prev_t_s = self.t_s;
        self.excitation = self.amplitude_duty * self.theta.sin();
        self.theta = (self.theta + w * dt) % (2.0 * PI);
        event
    }

    fn finish_window(&mut self, ctx: &Ctx, cfg: &IdentifyConfig) -> Option<StageEvent> {
        let dt = ctx.dt_s;
        let (yp, y_rms) = self.window.y.phasor()?;
        let (up, _) = self.window.u.phasor()?;
        let n = f64::from(self.window.ticks);
        self.window.y = SignalFit::default();
        self.window.u = SignalFit::default();
        self.window.ticks = 0;
        self.window.windows += 1;
        // The position answers the duty one tick later than the phase it was fitted against.
        // A duty without the sine (the limiter held it) gives no gain: 0, of infinite error.
        let w = 2.0 * PI * self.frequency_hz;
        let excited = up.norm() > 1e-12;
        let g = if excited {
            yp / up * Complex::from_polar(1.0, -w * dt)
        } else {
            Complex::new(0.0, 0.0)
        };
        // A window's noise: the residual over √(n/2) samples per phasor component, and at
        // least half a count: a sine smaller than a count, quantized without enough read
        // noise to dither it, reads as a square wave of about half a count whatever its size.
        let noise = if excited {
            (y_rms * (2.0 / n).sqrt()).max(0.5 * ctx.resolution_um) / up.norm()
        } else {
            f64::INFINITY
        };
        let last = self.window.last.replace(g);
        let agreed = last.is_some_and(|l| (g - l).norm() <= cfg.agree * g.norm() + 2.0 * noise);
        let spent = self.window.windows >= cfg.max_windows;
        let accepted = agreed && self.window.windows >= 2;
        if !(accepted || spent) {
            return None;
        }
        let diff = last.map_or(g.norm(), |l| (g - l).norm());
        let point = ResponsePoint {
            frequency_hz: self.frequency_hz,
            gain_re: g.re,
            gain_im: g.im,
            std_err: (diff / 2f64.sqrt()).max(noise),
            excitation_duty: up.norm(),
            amplitude_um: yp.norm(),
            converged: agreed,
        };
        self.max_gain = self.max_gain.max(g.norm());
        if self.index < cfg.coarse_points && g.norm() > self.peak.0 {
            self.peak = (g.norm(), self.frequency_hz);
        }
        // The next amplitude aims at `excitation_um` from this gain.
        self.amplitude_duty = (cfg.excitation_um / g.norm()).clamp(cfg.min_duty, cfg.max_duty);
        self.index += 1;
        if self.index >= cfg.coarse_points + cfg.fine_points {
            self.phase = Phase::Relay;
            self.t_s = 0.0;
            self.excitation = 0.0;
            self.relay = Relay {
                sign: 1.0,
                ..Relay::default()
            };
            self.relay_duty = (cfg.relay_um * PI / (4.0 * self.max_gain.max(1e-9)))
                .clamp(cfg.min_duty, cfg.relay_duty);
        } else {
            self.start_point(cfg, dt);
        }
        Some(StageEvent::IdentifyPoint {
            axis: self.axis,
            point,
        })
    }

    fn relay_tick(&mut self, ctx: &Ctx, cfg: &IdentifyConfig) -> Option<StageEvent> {
        let axis = self.axis;
        let y = ctx.position_um[axis];
        let e = self.hold_um[axis] - y;
        let r = &mut self.relay;
        let sign = if e > 0.0 {
            1.0
        } else if e < 0.0 {
            -1.0
        } else {
            r.sign
        };
        if sign > 0.0 && r.sign < 0.0 {
            // A cycle ends where the relay switches up.
            if r.cycles >= cfg.relay_skip_cycles && r.ticks > 0 {
                let period = f64::from(r.ticks) * ctx.dt_s;
                let amplitude = 0.5 * (r.y_max - r.y_min);
                r.period[0] += period;
                r.period[1] += period * period;
                r.amplitude[0] += amplitude;
                r.amplitude[1] += amplitude * amplitude;
                r.n += 1;
            }
            r.cycles += 1;
            r.ticks = 0;
            r.y_max = y;
            r.y_min = y;
        }
        r.sign = sign;
        r.ticks += 1;
        r.y_max = r.y_max.max(y);
        r.y_min = r.y_min.min(y);
        self.excitation = sign * self.relay_duty;
        if r.n < cfg.relay_cycles && self.t_s < cfg.relay_max_s {
            return None;
        }
        let n = f64::from(r.n.max(1));
        let sd = |s: [f64; 2]| {
            let m = s[0] / n;
            (s[1] / n - m * m).max(0.0).sqrt()
        };
        let relay = RelayMeasurement {
            relay_duty: self.relay_duty,
            kp_in_loop: ctx.cfg.pi[axis].kp_duty_per_um,
            period_s: r.period[0] / n,
            period_sd_s: sd(r.period),
            amplitude_um: r.amplitude[0] / n,
            amplitude_sd_um: sd(r.amplitude),
            cycles: r.n,
        };
        self.excitation = 0.0;
        self.phase = Phase::Hold;
        self.t_s = 0.0;
        self.next_axis();
        Some(StageEvent::IdentifyRelay { axis, relay })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::activity::testkit::TestPlant;

    /// Runs an identification against the test plant; returns the events and the end.
    fn run(plant: &mut TestPlant, axes: Axes<bool>) -> (Vec<StageEvent>, Option<IdentifyStop>) {
        let mut a = IdentifyActivity::new(axes, plant.reference_um);
        let mut events = Vec::new();
        for _ in 0..2_000_000 {
            let step = plant.advance(|ctx| a.advance(ctx));
            assert_eq!(step.modes, Some([Mode::Pi; AXES]));
            for axis in 0..AXES {
                if !axes[axis] {
                    assert_eq!(step.excitation_duty[axis], 0.0);
                }
            }
            events.extend(step.event);
            if let Some(StageEvent::IdentifyDone {
                axes: done,
                stopped,
                ..
            }) = step.end
            {
                assert_eq!(done, axes);
                return (events, stopped);
            }
        }
        panic!("the identification did not end");
    }

    #[test]
    fn measures_every_point_and_the_relay_of_the_axes_asked_for() {
        let mut plant = TestPlant::at([9.0, 9.0]);
        plant.cfg.identify.coarse_points = 10;
        plant.cfg.identify.fine_points = 4;
        plant.cfg.identify.relay_max_s = 0.05;
        let (events, stopped) = run(&mut plant, [false, true]);
        assert_eq!(stopped, None);
        let points = events
            .iter()
            .filter(|e| matches!(e, StageEvent::IdentifyPoint { axis: 1, .. }))
            .count();
        assert_eq!(points, 14);
        assert!(events
            .iter()
            .all(|e| !matches!(e, StageEvent::IdentifyPoint { axis: 0, .. })));
        assert_eq!(
            events
                .iter()
                .filter(|e| matches!(e, StageEvent::IdentifyRelay { axis: 1, .. }))
                .count(),
            1
        );
    }

    #[test]
    fn an_excursion_stops_the_excitation_at_once() {
        let mut plant = TestPlant::at([9.0, 9.0]);
        let mut a = IdentifyActivity::new([true, false], plant.reference_um);
        let settle = (plant.cfg.identify.settle_s / crate::stage::activity::testkit::DT) as usize;
        for k in 0..settle + 200 {
            let step = plant.advance(|ctx| a.advance(ctx));
            assert!(step.end.is_none(), "tick {k}: {step:?}");
            if k > settle + 10 {
                assert!(step.excitation_duty[0] != 0.0 || k % 50 == 0, "tick {k}");
            }
        }
        // The stage is pushed beyond the allowed excursion (2 µm).
        plant.position_um[0] += 2.5;
        let step = plant.advance(|ctx| a.advance(ctx));
        assert_eq!(
            step.end,
            Some(StageEvent::IdentifyDone {
                axes: [true, false],
                operating_point_um: [9.0, 9.0],
                stopped: Some(IdentifyStop::Excursion)
            })
        );
        assert_eq!(step.excitation_duty, [0.0; AXES]);
        assert_eq!(step.reference_um, [9.0, 9.0]);
    }
}
