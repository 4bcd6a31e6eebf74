//! Sweep → fitted model, once: what `pas-cli calibrate --hysteresis` does, for everything that
//! runs a [`Stage`] in-process (the experiments of `pas-cli`, the examples, the end-to-end
//! tests, the benchmarks).
//!
//! - [`fit_sweep`] fits the chosen axes of a [`SweepRecord`] ([`fit_record`]) and builds the
//!   [`HysteresisModel`] they make, with each axis's residual and end state (the state the
//!   stage starts the model in, [`HysteresisModel::swept_state`]). The daemon's own
//!   `calibrate` fits with it off the control thread.
//! - [`sweep_and_fit`] runs the stage's sweep (`Command::CalibrateHysteresis` on both axes,
//!   ticked until `hysteresis_swept`), fits it with [`fit_sweep`] and loads the model into the
//!   stage. It lives in pas-core and not beside the simulator: pas-core has no plant, so the
//!   caller passes its own tick (read, tick, write: [`crate::runner::step`] on any
//!   [`crate::runner::LoopIo`], or a test's tick that also panics on a fault);
//!   [`crate::runner::ClosedLoop::sweep_and_fit`] is the same on a closed loop.
//!
//! Both allocate (the fit does): never on the control thread.

use super::{fit_record, AxisFit, FitConfig, FitError, HysteresisModel, SweepRecord};
use crate::stage::{Command, CommandError, FaultKind, Stage, StageEvent};
use crate::types::{Axes, AXES};

/// A fit of one axis that failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("hysteresis fit of axis {axis}: {error}")]
pub struct SweepFitError {
    /// The axis (0 = x).
    pub axis: usize,
    /// Why its fit was refused.
    pub error: FitError,
}

/// The fits of a sweep's axes and the model they make.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepFit {
    /// The fitted axes' models with their residuals and end states (an axis not fitted is
    /// `None`).
    pub model: HysteresisModel,
    /// Per axis, its fit (`None`: not asked for).
    pub fits: Axes<Option<AxisFit>>,
}

/// Fits the `axes` of `record` with `cfg` ([`fit_record`]); the first axis that fails ends it.
pub fn fit_sweep(
    record: &SweepRecord,
    axes: Axes<bool>,
    cfg: &FitConfig,
) -> Result<SweepFit, SweepFitError> {
    let mut out = SweepFit {
        model: HysteresisModel::default(),
        fits: [None; AXES],
    };
    for axis in 0..AXES {
        if !axes[axis] {
            continue;
        }
        let fit = fit_record(record, axis, cfg).map_err(|error| SweepFitError { axis, error })?;
        out.model.axes[axis] = Some(fit.model);
        out.model.residual_um[axis] = Some((fit.rms_um, fit.max_um));
        out.model.swept_state[axis] = Some(fit.end_state);
        out.fits[axis] = Some(fit);
    }
    Ok(out)
}

/// Why [`sweep_and_fit`] did not load a model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SweepError {
    /// The stage refused to start the sweep, or the model.
    #[error("the stage refused the hysteresis sweep or its model: {0}")]
    Refused(#[from] CommandError),
    /// A fault ended the sweep.
    #[error("a {0} fault ended the hysteresis sweep")]
    Fault(FaultKind),
    /// The sweep had not ended after this many ticks.
    #[error("the hysteresis sweep did not end within {0} ticks")]
    NotSwept(u64),
    /// An axis's fit failed.
    #[error(transparent)]
    Fit(#[from] SweepFitError),
}

/// What [`sweep_and_fit`] swept, fitted and loaded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Swept {
    /// The model loaded and both axes' fits.
    pub fit: SweepFit,
    /// Samples the sweep recorded.
    pub samples: usize,
    /// Ticks the sweep took (to its `hysteresis_swept`, included).
    pub ticks: u64,
}

/// Starts the stage's hysteresis sweep on both axes, calls `tick` (one loop period: read,
/// tick the stage, write; its event) until the sweep's `hysteresis_swept`, at most
/// `max_ticks` times, fits both axes with `cfg` ([`fit_sweep`]) and loads the model into
/// `stage` ([`Stage::load_hysteresis`]). The stage's mode and servo are the caller's (the
/// sweep runs in a closed-loop mode with the servo on); a fault event ends it with
/// [`SweepError::Fault`].
pub fn sweep_and_fit(
    stage: &mut Stage,
    max_ticks: u64,
    cfg: &FitConfig,
    mut tick: impl FnMut(&mut Stage) -> Option<StageEvent>,
) -> Result<Swept, SweepError> {
    stage.apply(Command::CalibrateHysteresis { axes: [true; AXES] })?;
    let mut ticks = 0;
    let mut swept = false;
    while ticks < max_ticks {
        ticks += 1;
        match tick(stage) {
            Some(StageEvent::HysteresisSwept { .. }) => {
                swept = true;
                break;
            }
            Some(StageEvent::Fault(f)) => return Err(SweepError::Fault(f)),
            _ => {}
        }
    }
    if !swept {
        return Err(SweepError::NotSwept(max_ticks));
    }
    let record = stage.sweep();
    let samples = record.len();
    let fit = fit_sweep(record, [true; AXES], cfg)?;
    stage.load_hysteresis(fit.model)?;
    Ok(Swept {
        fit,
        samples,
        ticks,
    })
}
