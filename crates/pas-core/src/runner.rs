//! The closed loop, once: read the plant → tick the [`Stage`] → write the duties.
//!
//! The in-process experiments of `pas-cli`, the examples and the tests run a stage against a
//! plant through [`step`] or [`ClosedLoop`]; [`step_with`] is the form for a loop that applies
//! queued commands between the read and the tick, as the daemon's control thread does (today
//! its `ControlLoop::tick_once` still spells the same three calls out itself). A read failure,
//! a write failure and the order of the three calls mean:
//! - a failed read ticks the stage with no measurement (the stage counts it and, after its
//!   configured number in a row, latches a read fault);
//! - a failed write latches the plant-write fault at once ([`FaultKind::PlantWrite`]): the
//!   next tick ramps the output to the safe duty.
//!
//! pas-core knows no plant backend: a plant is anything that implements the two-method
//! [`LoopIo`] (pas-plant implements it for its `Plant` backends). [`ClosedLoop`] owns a stage
//! and such a plant and steps them in simulated time (tick count × period), with the
//! bounded `run_for` / `run_until` loops the experiments and tests need.
//!
//! Allocation-free: [`step`] adds nothing to [`Stage::tick`] (pas-core's counting-allocator
//! test, `tests/no_alloc.rs`, ticks the stage through it).

use crate::stage::{Command, FaultKind, Stage, Tick};
use crate::types::Axes;

/// The plant as the closed loop sees it: one read and one write per tick.
pub trait LoopIo {
    /// Both axes' positions, µm, or `None` if the read failed.
    fn read_um(&mut self) -> Option<Axes<f64>>;
    /// Applies both axes' duties (each in [0, 1]) for the next period; `false` if the write
    /// failed.
    fn write_duty(&mut self, duty: Axes<f64>) -> bool;
}

/// What one period of the loop did.
#[derive(Debug)]
pub struct Step {
    /// The stage's tick (duties written, sample, event).
    pub tick: Tick,
    /// The measurement the tick used (`None`: the read failed).
    pub measured_um: Option<Axes<f64>>,
    /// Whether the write failed (the plant-write fault is then latched).
    pub write_failed: bool,
}

/// One period: read `plant`, tick `stage` for `dt_s`, write the duties.
#[inline]
pub fn step<P: LoopIo + ?Sized>(stage: &mut Stage, plant: &mut P, dt_s: f64) -> Step {
    step_with(stage, plant, dt_s, |_| {})
}

/// [`step`] with `between` called after the read and before the tick: where the daemon applies
/// the commands that arrived during the period, so that they act on this tick.
#[inline]
pub fn step_with<P: LoopIo + ?Sized>(
    stage: &mut Stage,
    plant: &mut P,
    dt_s: f64,
    between: impl FnOnce(&mut Stage),
) -> Step {
    let measured_um = plant.read_um();
    between(stage);
    let tick = stage.tick(measured_um, dt_s);
    let write_failed = !plant.write_duty(tick.duty);
    if write_failed {
        // Latched now; the next tick ramps the output to the safe duty.
        let _ = stage.apply(Command::Fault(FaultKind::PlantWrite));
    }
    Step {
        tick,
        measured_um,
        write_failed,
    }
}

/// A stage closed around a plant, stepped in simulated time: the loop's time is its tick
/// count times the period, however fast the CPU runs it.
#[derive(Debug)]
pub struct ClosedLoop<P> {
    stage: Stage,
    plant: P,
    dt_s: f64,
    ticks: u64,
    last_measured_um: Axes<f64>,
}

/// [`step`], counted in `ticks`, the measurement kept in `last_um`: [`ClosedLoop::tick`] on
/// the loop's fields (borrowed apart where the stage is lent to a procedure).
fn counted_step<P: LoopIo>(
    stage: &mut Stage,
    plant: &mut P,
    dt_s: f64,
    ticks: &mut u64,
    last_um: &mut Axes<f64>,
) -> Tick {
    let s = step(stage, plant, dt_s);
    if let Some(m) = s.measured_um {
        *last_um = m;
    }
    *ticks += 1;
    s.tick
}

impl<P: LoopIo> ClosedLoop<P> {
    /// `stage` driving `plant`, one tick every `dt_s` seconds.
    pub fn new(stage: Stage, plant: P, dt_s: f64) -> ClosedLoop<P> {
        ClosedLoop {
            stage,
            plant,
            dt_s,
            ticks: 0,
            last_measured_um: [0.0; 2],
        }
    }

    /// One period (see [`step`]).
    pub fn tick(&mut self) -> Tick {
        let (ticks, last) = (&mut self.ticks, &mut self.last_measured_um);
        counted_step(&mut self.stage, &mut self.plant, self.dt_s, ticks, last)
    }

    /// The stage's hysteresis sweep and fit on this loop, at most `max_s` of loop time
    /// ([`crate::hysteresis::sweep_and_fit`]: the model is loaded into the stage).
    pub fn sweep_and_fit(
        &mut self,
        max_s: f64,
        cfg: &crate::hysteresis::FitConfig,
    ) -> Result<crate::hysteresis::Swept, crate::hysteresis::SweepError> {
        let max_ticks = self.ticks_in(max_s);
        let (plant, dt_s) = (&mut self.plant, self.dt_s);
        let (ticks, last) = (&mut self.ticks, &mut self.last_measured_um);
        crate::hysteresis::sweep_and_fit(&mut self.stage, max_ticks, cfg, |stage| {
            counted_step(stage, plant, dt_s, ticks, last).event
        })
    }

    /// Runs `seconds` of ticks (rounded to whole ticks), calling `f` on each.
    pub fn run_for(&mut self, seconds: f64, mut f: impl FnMut(&Tick)) {
        for _ in 0..self.ticks_in(seconds) {
            let t = self.tick();
            f(&t);
        }
    }

    /// Runs until `f` returns `Some` or `max_s` of loop time passes; returns what `f` did.
    pub fn run_until<T>(&mut self, max_s: f64, mut f: impl FnMut(&Tick) -> Option<T>) -> Option<T> {
        for _ in 0..self.ticks_in(max_s) {
            let t = self.tick();
            if let Some(v) = f(&t) {
                return Some(v);
            }
        }
        None
    }

    fn ticks_in(&self, seconds: f64) -> u64 {
        let n = (seconds / self.dt_s).round();
        if n.is_finite() && n > 0.0 {
            n as u64
        } else {
            0
        }
    }

    /// Loop time, s (ticks × period).
    pub fn t_s(&self) -> f64 {
        self.ticks as f64 * self.dt_s
    }

    /// Ticks run so far.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// The period, s.
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }

    /// The last successful measurement, µm (0 before the first).
    pub fn position_um(&self) -> Axes<f64> {
        self.last_measured_um
    }

    /// The stage.
    pub fn stage(&self) -> &Stage {
        &self.stage
    }

    /// The stage, to apply commands between ticks.
    pub fn stage_mut(&mut self) -> &mut Stage {
        &mut self.stage
    }

    /// The plant.
    pub fn plant(&self) -> &P {
        &self.plant
    }

    /// The plant, mutably.
    pub fn plant_mut(&mut self) -> &mut P {
        &mut self.plant
    }

    /// The stage and the plant, taken apart.
    pub fn into_parts(self) -> (Stage, P) {
        (self.stage, self.plant)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::{FaultKind, StageConfig};

    /// A first-order plant: the position follows 20 µm per unit duty; reads and writes can
    /// be made to fail.
    struct Toy {
        pos: Axes<f64>,
        fail_reads: bool,
        fail_writes: bool,
        writes: u64,
    }

    impl LoopIo for Toy {
        fn read_um(&mut self) -> Option<Axes<f64>> {
            (!self.fail_reads).then_some(self.pos)
        }
        fn write_duty(&mut self, duty: Axes<f64>) -> bool {
            self.writes += 1;
            for (p, d) in self.pos.iter_mut().zip(duty) {
                *p += 0.05 * (20.0 * d - *p);
            }
            !self.fail_writes
        }
    }

    fn toy() -> Toy {
        Toy {
            pos: [10.0, 10.0],
            fail_reads: false,
            fail_writes: false,
            writes: 0,
        }
    }

    /// The toy plant's facts: a 0 V safe duty of 0.5 and the paper's encoder count.
    const TOY_FACTS: crate::stage::PlantFacts = crate::stage::PlantFacts {
        safe_duty: [0.5; crate::AXES],
        resolution_um: 0.061,
    };

    fn closed() -> ClosedLoop<Toy> {
        ClosedLoop::new(
            Stage::new(&StageConfig::default(), TOY_FACTS, 1),
            toy(),
            1e-4,
        )
    }

    #[test]
    fn time_is_ticks_times_the_period_and_runs_are_bounded() {
        let mut l = closed();
        let mut seen = 0;
        l.run_for(0.01, |_| seen += 1);
        assert_eq!(seen, 100);
        assert_eq!(l.ticks(), 100);
        assert!((l.t_s() - 0.01).abs() < 1e-12);
        assert_eq!(l.plant().writes, 100);
        assert_eq!(l.position_um(), l.stage().status().position_um);
        // A condition that never holds stops at the bound; one that holds stops at once.
        assert_eq!(l.run_until(0.005, |_| None::<()>), None);
        assert_eq!(l.ticks(), 150);
        assert_eq!(l.run_until(1.0, |_| Some(7)), Some(7));
        assert_eq!(l.ticks(), 151);
        // Non-finite or negative durations run nothing.
        l.run_for(f64::NAN, |_| panic!("no tick"));
        l.run_for(-1.0, |_| panic!("no tick"));
        assert_eq!(l.ticks(), 151);
    }

    #[test]
    fn the_measurement_reaches_the_stage_and_a_failed_read_does_not() {
        let mut l = closed();
        l.tick();
        assert_eq!(l.position_um(), [10.0, 10.0]);
        assert_eq!(l.stage().status().position_um, [10.0, 10.0]);
        l.plant_mut().fail_reads = true;
        let mut stage = Stage::new(&StageConfig::default(), TOY_FACTS, 1);
        let s = step(&mut stage, l.plant_mut(), 1e-4);
        assert_eq!(s.measured_um, None);
        assert!(!s.write_failed);
        // Failed reads in a row latch the read fault (the stage's rule, reached through here).
        let f = l.run_until(1.0, |t| match t.event {
            Some(crate::stage::StageEvent::Fault(f)) => Some(f),
            _ => None,
        });
        assert_eq!(f, Some(FaultKind::EncoderRead));
    }

    #[test]
    fn a_failed_write_latches_the_plant_write_fault_at_once() {
        let mut l = closed();
        l.tick();
        assert_eq!(l.stage().status().fault, None);
        l.plant_mut().fail_writes = true;
        let s = step(&mut l.stage, &mut l.plant, 1e-4);
        assert!(s.write_failed);
        assert_eq!(l.stage().status().fault, Some(FaultKind::PlantWrite));
    }

    #[test]
    fn step_with_runs_its_hook_after_the_read_and_before_the_tick() {
        let mut stage = Stage::new(&StageConfig::default(), TOY_FACTS, 1);
        let mut plant = toy();
        let mut order = Vec::new();
        let s = step_with(&mut stage, &mut plant, 1e-4, |st| {
            order.push(("hook", st.status().position_um));
        });
        order.push(("after", stage.status().position_um));
        // The hook saw the stage before this tick's measurement; the tick applied it.
        assert_eq!(order[0].0, "hook");
        assert_eq!(order[1].1, [10.0, 10.0]);
        assert_ne!(order[0].1, order[1].1);
        assert_eq!(s.measured_um, Some([10.0, 10.0]));
        assert_eq!(plant.writes, 1);
    }
}
