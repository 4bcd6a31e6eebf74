//! The hysteresis sweep (`calibrate --hysteresis`): measures each selected axis's duty →
//! position loop on the live plant for the identified inverse model of mode `pi-pim`
//! ([`crate::hysteresis`]).
//!
//! # Procedure (the selected axes together, mode `pi`; the others hold)
//! The reference ramps at [`SweepConfig::speed_um_per_s`] through the turning points
//! `lo, hi, lo, hi, lo + Δ, hi − Δ, lo + 2Δ, hi − 2Δ, …` (`lo`, `hi` the workspace less
//! [`SweepConfig::margin_um`], `Δ = (hi − lo) / (2·loops)`): two major loops, then nested minor
//! loops of decreasing amplitude closing on the centre — the usual excitation of a hysteresis
//! identification (every reversal curve from both ends, and the return-point memory of the
//! nested loops). The loop is closed with the PI so that the stage stays inside the workspace
//! on any plant; the model needs only the duty written and the position it produced, and the
//! ramps are slow enough (a few µm per second of the PI's lag) that the driver's lag and the
//! mode play no part.
//!
//! # What is recorded (on the control thread: fixed capacity, no heap)
//! Every `decimation`-th tick, the duty written the tick before and the position measured now,
//! both axes, into the stage's [`crate::hysteresis::SweepRecord`]; the decimation is set at the first tick so that
//! the planned sweep fills at most [`SWEEP_CAPACITY`] samples. The record marks, per axis, the
//! first sample after the first arrival at `hi` from `lo`: a full-range excursion has then
//! wiped out the history before the sweep, so the fit starts there (the plays run from the
//! first sample). The sweep ends with [`StageEvent::HysteresisSwept`]; whoever asked for it
//! takes a copy of the record and fits it off the control thread
//! ([`crate::hysteresis::fit_record`]).

use super::{Ctx, Step};
use crate::hysteresis::SWEEP_CAPACITY;
use crate::stage::StageEvent;
use crate::types::{Axes, Mode, AXES};

/// Most loops of a sweep.
pub const MAX_LOOPS: usize = 16;
/// Most turning points of a sweep (four for the major loops, two per nested loop).
const MAX_POINTS: usize = 4 + 2 * MAX_LOOPS;

/// Settings of the sweep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepConfig {
    /// Speed of the reference's ramps, µm/s.
    pub speed_um_per_s: f64,
    /// Distance of the extreme turning points from the workspace's edges, µm.
    pub margin_um: f64,
    /// Loops: the nested ones are `loops − 1`, their amplitude falling by `Δ` each.
    pub loops: usize,
}

impl Default for SweepConfig {
    /// 30 µm/s (on the default stage the PI lags it by well under a µm), 0.5 µm from the
    /// edges, 8 loops: about 6 s on the default 17.5 µm workspace.
    fn default() -> Self {
        SweepConfig {
            speed_um_per_s: 30.0,
            margin_um: 0.5,
            loops: 8,
        }
    }
}

/// A sweep in progress.
#[derive(Debug, Clone, Copy)]
pub struct SweepActivity {
    axes: Axes<bool>,
    points: [Axes<f64>; MAX_POINTS],
    count: usize,
    /// The turning point the current leg ramps to.
    leg: usize,
    from_um: Axes<f64>,
    t_s: f64,
    leg_s: f64,
    decimation: u32,
    counter: u32,
    started: bool,
    speed: f64,
}

impl SweepActivity {
    /// A sweep of the axes in `axes` over `workspace`, from the reference `from_um`.
    pub fn new(
        axes: Axes<bool>,
        from_um: Axes<f64>,
        workspace: &crate::types::Workspace,
        cfg: &SweepConfig,
    ) -> SweepActivity {
        let loops = cfg.loops.clamp(1, MAX_LOOPS);
        let mut points = [from_um; MAX_POINTS];
        let mut count = 0;
        let mut push = |f: &dyn Fn(f64, f64, f64) -> f64| {
            let mut p = from_um;
            for axis in 0..AXES {
                if axes[axis] {
                    let lo = workspace.min_um[axis] + cfg.margin_um;
                    let hi = workspace.max_um[axis] - cfg.margin_um;
                    let delta = (hi - lo) / (2.0 * loops as f64);
                    p[axis] = f(lo, hi, delta);
                }
            }
            points[count] = p;
            count += 1;
        };
        push(&|lo, _, _| lo);
        push(&|_, hi, _| hi);
        push(&|lo, _, _| lo);
        push(&|_, hi, _| hi);
        for k in 1..loops {
            let k = k as f64;
            push(&|lo, _, d| lo + k * d);
            push(&|_, hi, d| hi - k * d);
        }
        let mut s = SweepActivity {
            axes,
            points,
            count,
            leg: 0,
            from_um,
            t_s: 0.0,
            leg_s: 0.0,
            decimation: 1,
            counter: 0,
            started: false,
            speed: cfg.speed_um_per_s,
        };
        s.leg_s = s.leg_duration(cfg.speed_um_per_s, 0, from_um);
        s
    }

    fn leg_duration(&self, speed: f64, leg: usize, from: Axes<f64>) -> f64 {
        let to = self.points[leg];
        let d = (0..AXES)
            .map(|a| (to[a] - from[a]).abs())
            .fold(0.0, f64::max);
        d / speed.max(1e-9)
    }

    /// The planned duration, s.
    pub fn duration_s(&self) -> f64 {
        let mut from = self.from_um;
        let mut total = 0.0;
        for leg in 0..self.count {
            total += self.leg_duration(self.speed, leg, from);
            from = self.points[leg];
        }
        total
    }

    /// One tick.
    pub fn advance(&mut self, ctx: &mut Ctx) -> Step {
        if !self.started {
            self.started = true;
            ctx.sweep.clear();
            let ticks = self.duration_s() / ctx.dt_s.max(1e-9);
            self.decimation = (ticks / SWEEP_CAPACITY as f64).ceil().max(1.0) as u32;
        }
        self.counter += 1;
        if self.counter >= self.decimation {
            self.counter = 0;
            ctx.sweep.push(ctx.duty, ctx.position_um);
        }
        self.t_s += ctx.dt_s;
        let to = self.points[self.leg];
        let s = if self.leg_s > 0.0 {
            (self.t_s / self.leg_s).min(1.0)
        } else {
            1.0
        };
        let mut reference = [0.0; AXES];
        let mut velocity = [0.0; AXES];
        for axis in 0..AXES {
            reference[axis] = self.from_um[axis] + s * (to[axis] - self.from_um[axis]);
            if s < 1.0 {
                velocity[axis] = (to[axis] - self.from_um[axis]) / self.leg_s;
            }
        }
        let mut step = Step::follow(reference, to);
        step.velocity_um_per_s = velocity;
        step.modes = Some([Mode::Pi; AXES]);
        if s >= 1.0 {
            // The leg is done: the next one starts from here.
            if self.leg == 1 {
                for axis in 0..AXES {
                    if self.axes[axis] {
                        ctx.sweep.mark_fit_from(axis);
                    }
                }
            }
            self.leg += 1;
            self.from_um = to;
            self.t_s = 0.0;
            if self.leg >= self.count {
                step.end = Some(StageEvent::HysteresisSwept {
                    axes: self.axes,
                    samples: ctx.sweep.len() as u32,
                });
            } else {
                self.leg_s = self.leg_duration(self.speed, self.leg, to);
            }
        }
        step
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::activity::testkit::TestPlant;

    #[test]
    fn the_sweep_visits_its_turning_points_and_fills_the_record() {
        let mut plant = TestPlant::at([9.0, 9.0]);
        let ws = plant.cfg.workspace;
        let cfg = SweepConfig::default();
        let mut s = SweepActivity::new([true, false], [9.0, 9.0], &ws, &cfg);
        let planned = s.duration_s();
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        let mut reversals = 0;
        let mut last_dir = 0.0;
        let mut last_ref = 9.0;
        let mut ticks = 0u64;
        let end = loop {
            ticks += 1;
            assert!(ticks < 10_000_000, "the sweep did not end");
            let step = plant.advance(|ctx| s.advance(ctx));
            assert_eq!(step.modes, Some([Mode::Pi; AXES]));
            assert_eq!(step.reference_um[1], 9.0, "y is not swept");
            let r = step.reference_um[0];
            lo = lo.min(r);
            hi = hi.max(r);
            let dir = (r - last_ref).signum();
            if dir != 0.0 && last_dir != 0.0 && dir != last_dir {
                reversals += 1;
            }
            if dir != 0.0 {
                last_dir = dir;
            }
            last_ref = r;
            if let Some(e) = step.end {
                break e;
            }
        };
        assert!((lo - (ws.min_um[0] + cfg.margin_um)).abs() < 1e-9, "{lo}");
        assert!((hi - (ws.max_um[0] - cfg.margin_um)).abs() < 1e-9, "{hi}");
        // lo, hi, lo, hi, then 2·(loops − 1) nested points: one reversal at each but the last.
        assert_eq!(reversals, 3 + 2 * (cfg.loops - 1));
        let t = ticks as f64 * crate::stage::activity::testkit::DT;
        assert!((t - planned).abs() < 0.01, "{t} vs {planned}");
        let StageEvent::HysteresisSwept { axes, samples } = end else {
            panic!("{end:?}")
        };
        assert_eq!(axes, [true, false]);
        assert_eq!(samples as usize, plant.sweep.len());
        assert!(plant.sweep.len() > SWEEP_CAPACITY / 2 && !plant.sweep.is_full());
        // The fit starts after the first lo → hi excursion (about a third of the way).
        let from = plant.sweep.fit_from(0);
        assert!(from > 0 && from < plant.sweep.len() / 2, "{from}");
        assert_eq!(plant.sweep.fit_from(1), 0);
        let d = plant.sweep.duty(0);
        // The test plant's duty is sqrt(pos / 30): the record holds what was written.
        let p = plant.sweep.position_um(0);
        let k = plant.sweep.len() / 2;
        assert!(d[k] > 0.0 && p[k] > 0.0);
    }
}
