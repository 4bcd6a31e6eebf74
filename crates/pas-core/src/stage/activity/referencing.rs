//! The reference activity: establishes where zero is on axes whose encoder counts from an
//! arbitrary value at power-up (incremental encoders), the way a commercial controller's
//! reference move does.
//!
//! Per selected axis, open loop:
//! 1. **down** — the duty ramps at `reference.ramp_duty_per_s` to 0, the actuator's negative
//!    saturation. Saturating wipes the hysteresis memory (every Preisach relay is down), so
//!    the state reached is the same whatever the history before;
//! 2. **wait** — the duty holds 0 for `reference.creep_wait_s`: creep delivers part of every
//!    displacement change late (about 1 % per decade of time on the paper's stage), and the
//!    zero must not be taken while the stage still drifts;
//! 3. **average** — the measured position is averaged over `reference.average_s` (the read
//!    noise averages out), and the axis's position is shifted so that this mean reads
//!    `reference.stop_um` (the stop's position in the stage's coordinates: 0 µm on the
//!    paper's stage). From this tick on the axis counts as referenced;
//! 4. **back** — the duty ramps at the same rate to the plant's safe duty, and the activity
//!    ends with [`StageEvent::ReferenceDone`]; the stage then holds the measured position in
//!    the user's mode (engaging bumplessly).
//!
//! An axis not selected holds its reference in the user's mode throughout. Stopped early
//! (`Stop`, `Servo(false)`, a fault), the stage holds the measured position; an axis whose
//! zero was not yet taken stays as it was.

use super::{Aborted, Ctx, Step};
use crate::stage::StageEvent;
use crate::types::{Axes, AXES};
use serde::{Deserialize, Serialize};

impl ReferenceConfig {
    /// The longest a reference run takes, s: a ramp over the whole duty range down, the
    /// wait, the average and a ramp back (the axes run at the same time).
    pub fn longest_run_s(&self) -> f64 {
        2.0 / self.ramp_duty_per_s + self.creep_wait_s + self.average_s
    }
}

/// Settings of the reference procedure (`[stage.reference]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReferenceConfig {
    /// Rate of the open-loop ramps down to duty 0 and back to the safe duty, duty per second.
    pub ramp_duty_per_s: f64,
    /// Time held at duty 0 before the zero is taken, s.
    pub creep_wait_s: f64,
    /// Averaging window of the position at the stop, s.
    pub average_s: f64,
    /// The position the negative stop reads once referenced, per axis, µm.
    pub stop_um: Axes<f64>,
}

impl Default for ReferenceConfig {
    /// 0.5 duty/s (a second from the safe duty to the stop; on the steep part of the
    /// hysteresis ~100 µm/s, far below the encoder's limit); 30 s at the stop: the simulated
    /// stage's slowest creep element (1 % at 10 s) leaves e^-3 of 1 % of an 18 µm change,
    /// 0.009 µm, well inside a count; 0.2 s of averaging; the stop at 0 µm (the paper's
    /// coordinates: after negative saturation the stage is at 0).
    fn default() -> Self {
        ReferenceConfig {
            ramp_duty_per_s: 0.5,
            creep_wait_s: 30.0,
            average_s: 0.2,
            stop_um: [0.0; AXES],
        }
    }
}

/// Why a [`ReferenceConfig`] is invalid.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ReferenceConfigError {
    /// A field outside its domain.
    #[error("reference.{field} must be {domain}, got {value}")]
    Range {
        /// The field.
        field: &'static str,
        /// Its domain.
        domain: &'static str,
        /// The value found.
        value: f64,
    },
}

impl ReferenceConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), ReferenceConfigError> {
        let range = |field, domain, value| ReferenceConfigError::Range {
            field,
            domain,
            value,
        };
        if !(self.ramp_duty_per_s.is_finite() && self.ramp_duty_per_s > 0.0) {
            return Err(range(
                "ramp_duty_per_s",
                "finite and > 0",
                self.ramp_duty_per_s,
            ));
        }
        for (field, v) in [
            ("creep_wait_s", self.creep_wait_s),
            ("average_s", self.average_s),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(range(field, "finite and >= 0", v));
            }
        }
        for v in self.stop_um {
            if !v.is_finite() {
                return Err(range("stop_um", "finite", v));
            }
        }
        Ok(())
    }
}

/// Where a reference run is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Down,
    Wait,
    Average,
    Back,
}

/// A reference run in progress.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceActivity {
    axes: Axes<bool>,
    phase: Phase,
    /// The open-loop duty of the selected axes.
    duty: Axes<f64>,
    t_s: f64,
    sum_um: Axes<f64>,
    samples: u64,
    shift_um: Axes<f64>,
}

impl ReferenceActivity {
    /// A reference run of `axes`, starting from the duty now (`duty`).
    pub fn new(axes: Axes<bool>, duty: Axes<f64>) -> ReferenceActivity {
        ReferenceActivity {
            axes,
            phase: Phase::Down,
            duty,
            t_s: 0.0,
            sum_um: [0.0; AXES],
            samples: 0,
            shift_um: [0.0; AXES],
        }
    }

    /// The axes being referenced.
    pub fn axes(&self) -> Axes<bool> {
        self.axes
    }

    /// Ramps the selected axes' duty towards `to` by one tick; whether all are there.
    fn ramp(&mut self, to: Axes<f64>, rate: f64, dt_s: f64) -> bool {
        let step = rate * dt_s;
        let mut there = true;
        for a in 0..AXES {
            if self.axes[a] {
                self.duty[a] += (to[a] - self.duty[a]).clamp(-step, step);
                there &= self.duty[a] == to[a];
            }
        }
        there
    }

    /// One tick.
    pub fn advance(&mut self, ctx: &mut Ctx) -> Step {
        let cfg = ctx.cfg.reference;
        let mut reference = ctx.reference_um;
        let mut target = ctx.target_um;
        for a in 0..AXES {
            if self.axes[a] {
                reference[a] = ctx.position_um[a];
                target[a] = ctx.position_um[a];
            }
        }
        let mut step = Step::follow(reference, target);
        match self.phase {
            Phase::Down => {
                if self.ramp([0.0; AXES], cfg.ramp_duty_per_s, ctx.dt_s) {
                    self.phase = Phase::Wait;
                    self.t_s = 0.0;
                }
            }
            Phase::Wait => {
                self.t_s += ctx.dt_s;
                if self.t_s >= cfg.creep_wait_s {
                    self.phase = Phase::Average;
                    self.t_s = 0.0;
                }
            }
            Phase::Average => {
                self.t_s += ctx.dt_s;
                for a in 0..AXES {
                    self.sum_um[a] += ctx.position_um[a];
                }
                self.samples += 1;
                if self.t_s >= cfg.average_s {
                    for a in 0..AXES {
                        if self.axes[a] {
                            let mean = self.sum_um[a] / self.samples as f64;
                            self.shift_um[a] = cfg.stop_um[a] - mean;
                            step.reference_shift_um[a] = Some(self.shift_um[a]);
                            step.reference_um[a] += self.shift_um[a];
                            step.target_um[a] += self.shift_um[a];
                        }
                    }
                    self.phase = Phase::Back;
                }
            }
            Phase::Back => {
                if self.ramp(ctx.safe_duty, cfg.ramp_duty_per_s, ctx.dt_s) {
                    step.end = Some(StageEvent::ReferenceDone {
                        axes: self.axes,
                        shift_um: self.shift_um,
                    });
                }
            }
        }
        for a in 0..AXES {
            if self.axes[a] && step.end.is_none() {
                step.duty[a] = Some(self.duty[a]);
            }
        }
        step
    }

    /// Ends the run early: the stage holds where the stage is (the axes ran open loop).
    pub fn abort(&self) -> Aborted {
        Aborted {
            event: None,
            hold_position: true,
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_longest_run_is_both_ramps_the_wait_and_the_average() {
        let c = ReferenceConfig::default();
        let expected = 2.0 / c.ramp_duty_per_s + c.creep_wait_s + c.average_s;
        assert_eq!(c.longest_run_s(), expected);
        assert!(
            (c.longest_run_s() - 34.2).abs() < 1e-9,
            "{}",
            c.longest_run_s()
        );
    }

    use super::*;
    use crate::stage::activity::testkit::{TestPlant, DT};

    #[test]
    fn down_wait_zero_back_in_that_order() {
        let mut plant = TestPlant::at([5.0, 8.0]);
        plant.cfg.reference = ReferenceConfig {
            creep_wait_s: 0.05,
            average_s: 0.01,
            stop_um: [1.5, 0.0],
            ..ReferenceConfig::default()
        };
        let mut r = ReferenceActivity::new([true, false], [0.4, 0.4]);
        let (mut at_zero, mut shifted, mut last) = (None, None, 0.4_f64);
        for tick in 0..100_000u32 {
            let step = plant.advance(|ctx| r.advance(ctx));
            assert_eq!(step.duty[1], None, "Y is not driven");
            assert_eq!(step.reference_um[1], 8.0, "Y holds");
            if let Some(s) = step.reference_shift_um[0] {
                assert!(shifted.is_none(), "one zero");
                assert_eq!(step.duty[0], Some(0.0), "taken at the stop");
                assert!(
                    tick as f64 * DT >= 0.8 + 0.05,
                    "after the ramp and the wait"
                );
                assert!(
                    (s - (1.5 - 5.0)).abs() < 1e-9,
                    "the mean reads stop_um: {s}"
                );
                shifted = Some(s);
            }
            assert_eq!(step.reference_shift_um[1], None);
            if let Some(end) = step.end {
                assert_eq!(
                    end,
                    StageEvent::ReferenceDone {
                        axes: [true, false],
                        shift_um: [shifted.expect("zeroed before the end"), 0.0],
                    }
                );
                assert!((last - 0.5).abs() < 1e-9, "back at the safe duty: {last}");
                return;
            }
            let d = step.duty[0].expect("X is driven");
            assert!((d - last).abs() <= 0.5 * DT + 1e-12, "ramped");
            if d == 0.0 && at_zero.is_none() {
                at_zero = Some(tick);
            }
            last = d;
        }
        panic!("the reference run did not end");
    }
}
