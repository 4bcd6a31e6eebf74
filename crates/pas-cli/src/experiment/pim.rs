//! The identified inverse hysteresis model (`pi-pim`) on the simulated stage: the stage's own
//! hysteresis sweep (`calibrate --hysteresis`), the fit off the tick (as the daemon does it,
//! [`pas_core::hysteresis::fit_record`]), then the paper's circle in `pi-pim`.

use super::bench::Bench;
use super::runs::{circle, CircleRun};
use anyhow::{anyhow, Context, Result};
use pas_core::hysteresis::{fit_record, FitConfig, HysteresisModel};
use pas_core::stage::{Command, StageConfig, StageEvent};
use pas_core::{Axes, Mode, AXES};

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

/// Sweeps both axes of `b` (servo on, mode `pi`), fits, and loads the model into the stage.
pub fn sweep_and_fit(b: &mut Bench) -> Result<PimFit> {
    b.apply(Command::Servo(true))?;
    b.apply(Command::CalibrateHysteresis { axes: [true; AXES] })?;
    let t0 = b.t_s();
    let done = b.run_until(SWEEP_MAX_S, |t| {
        matches!(t.event, Some(StageEvent::HysteresisSwept { .. }))
    });
    if !done {
        return Err(anyhow!(
            "the hysteresis sweep did not end within {SWEEP_MAX_S} s"
        ));
    }
    let sweep_s = b.t_s() - t0;
    let record = b.stage().sweep().clone();
    let mut model = HysteresisModel::default();
    let mut residual_um = [(0.0, 0.0); AXES];
    for (axis, residual) in residual_um.iter_mut().enumerate() {
        let fit = fit_record(&record, axis, &FitConfig::default())
            .with_context(|| format!("hysteresis fit of axis {axis}"))?;
        model.axes[axis] = Some(fit.model);
        model.residual_um[axis] = Some((fit.rms_um, fit.max_um));
        model.swept_state[axis] = Some(fit.end_state);
        *residual = (fit.rms_um, fit.max_um);
    }
    b.load_hysteresis(model)?;
    Ok(PimFit {
        samples: record.len(),
        sweep_s,
        residual_um,
    })
}

/// The paper's circle in `pi-pim` on a fresh calibrated bench, after its sweep and fit.
pub fn circle_pim(cfg: &StageConfig, seed: u64) -> Result<(CircleRun, PimFit)> {
    let mut b = Bench::calibrated(cfg, seed)?;
    let fit = sweep_and_fit(&mut b)?;
    let run = circle(&mut b, cfg, Mode::PiPim)?;
    Ok((run, fit))
}
