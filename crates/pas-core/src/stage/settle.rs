//! The on-target rule, as commercial piezo controllers define it: an axis is on target once
//! its measured position has stayed inside a settle window around its target for a settle
//! time. This module owns the rule's configuration ([`SettleConfig`], per axis), the rule with
//! its window resolved against the plant ([`SettleRule`]) and the per-axis clock that applies
//! it tick by tick ([`SettleClock`]).
//!
//! The stage keeps one clock per axis, restarts it when a move (or any other activity) starts
//! and when the servo goes on, and updates it in every closed-loop tick with the measured
//! position and the target; `status.on_target` and the move's `MoveSettled` both ask it, so
//! the two can never disagree. The clock also measures the settle time of the move: the
//! time from the tick that applied the move (the tick of the restart) to the tick the
//! position entered the window for the last time, i.e. the entry it then stayed in for
//! the whole settle time. It counts ticks and sums their `dt_s`, so the figure is the
//! control loop's, not a wall clock's.

use serde::{Deserialize, Serialize};

/// The on-target rule of one axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SettleConfig {
    /// Half-width of the window around the target, µm. `None` (the default): two counts of
    /// the plant's position resolution (0.122 µm on the default stage), the smallest window
    /// that encoder noise of half a count RMS does not leave every few ticks.
    pub window_um: Option<f64>,
    /// How long the position must stay inside the window, s (0: on target in the tick it
    /// enters).
    pub time_s: f64,
}

impl Default for SettleConfig {
    /// The plant's two counts, held for 10 ms: many periods of the stage's lowest resonance
    /// (600 Hz), so a ring-down that is still leaving the window is not taken as settled.
    fn default() -> Self {
        SettleConfig {
            window_um: None,
            time_s: 0.01,
        }
    }
}

impl SettleConfig {
    /// The rule on a plant whose position resolution is `resolution_um`.
    pub fn rule(&self, resolution_um: f64) -> SettleRule {
        SettleRule {
            window_um: self.window_um.unwrap_or(2.0 * resolution_um),
            time_s: self.time_s,
        }
    }
}

/// The on-target rule of one axis with its window resolved.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SettleRule {
    /// Half-width of the window around the target, µm.
    pub window_um: f64,
    /// How long the position must stay inside the window, s.
    pub time_s: f64,
}

/// How long a settled axis took: from the tick that applied the move to the tick its
/// position entered the window and stayed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settled {
    /// Ticks after the applying tick (0: in the window from the applying tick on).
    pub ticks: u64,
    /// The same in loop time (the sum of those ticks' `dt_s`), s.
    pub s: f64,
}

/// One axis's settle clock (plain data, no heap). See the [module docs](self).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SettleClock {
    rule: SettleRule,
    /// Whether the applying tick has been seen since the last restart.
    running: bool,
    /// Ticks and loop time since the applying tick.
    since: Settled,
    /// When the position entered the window it is in now (`None`: outside).
    entered: Option<Settled>,
    /// Loop time inside the window since `entered`, s.
    inside_s: f64,
}

impl SettleClock {
    /// A clock applying `rule`, not settled until it has been updated.
    pub fn new(rule: SettleRule) -> SettleClock {
        SettleClock {
            rule,
            running: false,
            since: Settled { ticks: 0, s: 0.0 },
            entered: None,
            inside_s: 0.0,
        }
    }

    /// The rule it applies.
    pub fn rule(&self) -> SettleRule {
        self.rule
    }

    /// Applies `rule` from the next update on, keeping the clock's state (a runtime change
    /// of the window or the settle time: the next tick judges with the new rule).
    pub fn set_rule(&mut self, rule: SettleRule) {
        self.rule = rule;
    }

    /// Starts over: the next update is the applying tick of a new move, and the axis is not
    /// on target until it has been inside the window for the settle time again.
    pub fn restart(&mut self) {
        *self = SettleClock::new(self.rule);
    }

    /// One tick: the position measured in it and the target it is judged against.
    pub fn update(&mut self, target_um: f64, position_um: f64, dt_s: f64) {
        if self.running {
            self.since.ticks += 1;
            self.since.s += dt_s;
        }
        let inside = (target_um - position_um).abs() <= self.rule.window_um;
        match (inside, self.entered) {
            (false, _) => {
                self.entered = None;
                self.inside_s = 0.0;
            }
            (true, None) => {
                self.entered = Some(self.since);
                self.inside_s = 0.0;
            }
            (true, Some(_)) if self.running => self.inside_s += dt_s,
            (true, Some(_)) => {}
        }
        self.running = true;
    }

    /// Whether the position has been inside the window for the settle time. Half a tick of
    /// slack, so that a sum of `dt_s` rounding just below the settle time does not cost a
    /// tick.
    pub fn on_target(&self, dt_s: f64) -> bool {
        self.entered.is_some() && self.inside_s + 0.5 * dt_s >= self.rule.time_s
    }

    /// When the axis settled, once it is on target (see [`SettleClock::on_target`]).
    pub fn settled(&self, dt_s: f64) -> Option<Settled> {
        if self.on_target(dt_s) {
            self.entered
        } else {
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 1e-4;

    fn clock() -> SettleClock {
        SettleConfig::default().rule(0.061).into_clock()
    }

    impl SettleRule {
        fn into_clock(self) -> SettleClock {
            SettleClock::new(self)
        }
    }

    #[test]
    fn the_default_window_is_two_counts_and_a_configured_one_wins() {
        let r = SettleConfig::default().rule(0.061);
        assert!((r.window_um - 0.122).abs() < 1e-12);
        assert_eq!(r.time_s, 0.01);
        let c = SettleConfig {
            window_um: Some(0.5),
            time_s: 0.002,
        };
        assert_eq!(c.rule(0.061).window_um, 0.5);
    }

    #[test]
    fn settles_at_the_last_entry_after_the_hold_time() {
        let mut c = clock();
        c.restart();
        // Ticks 0..=49 outside, 50..=59 inside, 60 outside (a ring-down leaving the window),
        // inside again from 61 on.
        let mut on_at = None;
        for tick in 0..400u64 {
            let pos = match tick {
                0..=49 => 5.0,
                50..=59 => 9.95,
                60 => 10.2,
                _ => 10.05,
            };
            c.update(10.0, pos, DT);
            if on_at.is_none() && c.on_target(DT) {
                on_at = Some(tick);
            }
        }
        let s = c.settled(DT).expect("settled");
        assert_eq!(s.ticks, 61);
        assert!((s.s - 61.0 * DT).abs() < 1e-12);
        // 10 ms = 100 ticks after the entry at tick 61.
        assert_eq!(on_at, Some(161));
    }

    #[test]
    fn inside_from_the_applying_tick_is_a_settle_time_of_zero() {
        let mut c = clock();
        for tick in 0..100u64 {
            c.update(10.0, 10.0, DT);
            assert_eq!(c.on_target(DT), tick >= 100, "{tick}");
        }
        c.update(10.0, 10.0, DT);
        assert_eq!(c.settled(DT), Some(Settled { ticks: 0, s: 0.0 }));
    }

    #[test]
    fn a_restart_clears_on_target_and_the_window_edge_counts_as_inside() {
        let mut c = clock();
        for _ in 0..200 {
            c.update(0.0, c.rule().window_um, DT);
        }
        assert!(c.on_target(DT));
        c.restart();
        assert!(!c.on_target(DT));
        assert_eq!(c.settled(DT), None);
        c.update(0.0, 0.13, DT);
        assert!(!c.on_target(DT));
    }

    #[test]
    fn a_zero_hold_is_on_target_in_the_tick_it_enters() {
        let mut c = SettleClock::new(SettleRule {
            window_um: 0.1,
            time_s: 0.0,
        });
        c.update(1.0, 0.0, DT);
        assert!(!c.on_target(DT));
        c.update(1.0, 0.95, DT);
        assert_eq!(c.settled(DT).map(|s| s.ticks), Some(1));
    }
}
