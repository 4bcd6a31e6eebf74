//! The identified inverse hysteresis model (`pi-pim`) on the simulated stage: the stage's own
//! hysteresis sweep (`calibrate --hysteresis`), the fit off the tick (as the daemon does it,
//! [`pas_core::hysteresis::sweep_and_fit`]), then the paper's circle in `pi-pim`.

use super::bench::Bench;
use super::runs::{circle, CircleRun};
use anyhow::Result;
use pas_core::stage::{Command, StageConfig};
use pas_core::{Axes, Mode};

/// Longest sweep the experiment waits for, s of plant time.
const SWEEP_MAX_S: f64 = 60.0;

/// What the sweep and the fit gave.
#[derive(Debug, Clone, Copy)]
pub struct PimFit {
    /// Samples recorded by the sweep.
    pub samples: usize,
    /// Plant time of the sweep, s.
    pub sweep_s: f64,
    /// The fit's residual per axis, µm (RMS, max).
    pub residual_um: Axes<(f64, f64)>,
}

/// Sweeps both axes of `b` (servo on, mode `pi`), fits, and loads the model into the stage
/// ([`Bench::sweep_and_fit`]).
pub fn sweep_and_fit(b: &mut Bench) -> Result<PimFit> {
    b.apply(Command::Servo(true))?;
    let t0 = b.t_s();
    let swept = b.sweep_and_fit(SWEEP_MAX_S)?;
    let sweep_s = b.t_s() - t0;
    Ok(PimFit {
        samples: swept.samples,
        sweep_s,
        residual_um: swept.fit.model.residual_um.map(|r| r.unwrap_or_default()),
    })
}

/// The paper's circle in `pi-pim` on a fresh calibrated bench, after its sweep and fit.
pub fn circle_pim(cfg: &StageConfig, seed: u64) -> Result<(CircleRun, PimFit)> {
    let mut b = Bench::calibrated(cfg, seed)?;
    let fit = sweep_and_fit(&mut b)?;
    let run = circle(&mut b, cfg, Mode::PiPim)?;
    Ok((run, fit))
}
