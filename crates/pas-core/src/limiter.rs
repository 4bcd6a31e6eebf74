//! Output limiter: duty in [0, 1], optional slew limit, non-finite values held off.
//!
//! The last stage before the plant. Whatever the controller computes, the duty written is
//! finite and in [0, 1]:
//! - a non-finite input is never passed on: the limiter holds the last duty it emitted (the
//!   *last safe duty*) and reports it, so the stage can latch a fault;
//! - the duty is clamped to [0, 1];
//! - optionally the change per second is limited (`max_slew_duty_per_s`), which caps how hard
//!   a duty step can hit the lightly damped flexure mode.

use serde::{Deserialize, Serialize};

/// Limiter settings (one for all axes).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LimiterConfig {
    /// Largest duty change per second; `None` (the default) = no slew limit. The setpoint
    /// profile already shapes moves, and a slew limit inside the PI loop adds lag.
    pub max_slew_duty_per_s: Option<f64>,
}

/// Why a [`LimiterConfig`] was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("max_slew_duty_per_s must be finite and > 0 (got {0})")]
pub struct LimiterError(pub f64);

impl LimiterConfig {
    /// Checks the settings.
    pub fn validate(&self) -> Result<(), LimiterError> {
        match self.max_slew_duty_per_s {
            Some(s) if !(s.is_finite() && s > 0.0) => Err(LimiterError(s)),
            _ => Ok(()),
        }
    }
}

/// Result of one limiter step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limited {
    /// The duty to write, finite and in [0, 1].
    pub duty: f64,
    /// The input was not finite; `duty` is the last safe duty.
    pub non_finite: bool,
}

/// Limiter state of one axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limiter {
    cfg: LimiterConfig,
    last_duty: f64,
}

impl Limiter {
    /// A limiter whose last safe duty starts at `initial_duty` (clamped to [0, 1]; 0.5 if
    /// not finite).
    pub fn new(cfg: LimiterConfig, initial_duty: f64) -> Limiter {
        Limiter {
            cfg,
            last_duty: sanitize(initial_duty, 0.5),
        }
    }

    /// The last duty emitted.
    pub fn last_duty(&self) -> f64 {
        self.last_duty
    }

    /// Limits `raw` for a tick of `dt_s`.
    #[inline]
    pub fn apply(&mut self, raw: f64, dt_s: f64) -> Limited {
        if !raw.is_finite() {
            return Limited {
                duty: self.last_duty,
                non_finite: true,
            };
        }
        let mut duty = raw.clamp(0.0, 1.0);
        if let Some(rate) = self.cfg.max_slew_duty_per_s {
            let step = rate * dt_s;
            if step.is_finite() && step >= 0.0 {
                duty = duty.clamp(self.last_duty - step, self.last_duty + step);
            }
        }
        // Belt and braces: the clamp above cannot leave [0, 1] from a finite last duty.
        let duty = sanitize(duty, self.last_duty);
        self.last_duty = duty;
        Limited {
            duty,
            non_finite: false,
        }
    }
}

fn sanitize(duty: f64, fallback: f64) -> f64 {
    if duty.is_finite() {
        duty.clamp(0.0, 1.0)
    } else {
        fallback.clamp(0.0, 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn any_f64() -> impl Strategy<Value = f64> {
        prop_oneof![
            any::<f64>(),
            Just(f64::NAN),
            Just(f64::INFINITY),
            Just(f64::NEG_INFINITY),
            -2.0..3.0f64,
        ]
    }

    proptest! {
        #[test]
        fn never_emits_non_finite_or_out_of_range(
            inputs in proptest::collection::vec(any_f64(), 1..64),
            slew in proptest::option::of(prop_oneof![0.01..100.0f64, Just(1e300)]),
            dt in prop_oneof![0.0..1e-2f64, Just(1e-4)],
            initial in any_f64(),
        ) {
            let mut lim = Limiter::new(LimiterConfig { max_slew_duty_per_s: slew }, initial);
            for raw in inputs {
                let before = lim.last_duty();
                let out = lim.apply(raw, dt);
                prop_assert!(out.duty.is_finite());
                prop_assert!((0.0..=1.0).contains(&out.duty));
                prop_assert_eq!(out.non_finite, !raw.is_finite());
                if out.non_finite {
                    prop_assert_eq!(out.duty, before);
                }
            }
        }
    }

    #[test]
    fn slew_limit_is_respected() {
        let mut lim = Limiter::new(
            LimiterConfig {
                max_slew_duty_per_s: Some(10.0),
            },
            0.0,
        );
        let out = lim.apply(1.0, 1e-3);
        assert!((out.duty - 0.01).abs() < 1e-12);
    }

    #[test]
    fn non_finite_holds_the_last_safe_duty() {
        let mut lim = Limiter::new(LimiterConfig::default(), 0.5);
        assert_eq!(lim.apply(0.7, 1e-4).duty, 0.7);
        let out = lim.apply(f64::NAN, 1e-4);
        assert!(out.non_finite);
        assert_eq!(out.duty, 0.7);
        assert_eq!(lim.apply(2.0, 1e-4).duty, 1.0);
    }
}
