//! The daemon's side of `calibrate` with `hysteresis: true`: after the stage's sweep ended
//! (`hysteresis_swept`), a copy of its record is taken from the control thread (by value, in
//! its own ring: [`crate::bridge::BridgeCmd::SnapshotSweep`]), each swept axis is fitted here
//! in a blocking task ([`pas_core::hysteresis::fit_sweep`] allocates and takes
//! milliseconds), and the models go back to the stage with the weights in use
//! ([`crate::bridge::BridgeCmd::LoadWeights`]: the model is part of the weights document). A
//! fit that fails changes nothing.

use crate::bridge::{Accepted, BridgeCmd};
use crate::server::ServerState;
use pas_core::hysteresis::{fit_sweep, FitConfig};
use pas_core::Axes;
use pas_protocol::{ErrorBody, ErrorCode, HysteresisFit, HysteresisResult};

const AXIS_NAMES: [&str; 2] = ["x", "y"];

/// Fits the swept `axes` of the stage's last sweep (`sweep_samples` recorded), holds the
/// models and builds the result.
pub(crate) async fn finish(
    state: &ServerState,
    axes: Axes<bool>,
    sweep_samples: u32,
) -> Result<HysteresisResult, ErrorBody> {
    let record = match state.stage(BridgeCmd::SnapshotSweep).await?.accepted {
        Accepted::Sweep(r) => r,
        _ => {
            return Err(ErrorBody::new(
                ErrorCode::Internal,
                "the control loop returned no sweep record",
            ))
        }
    };
    let fit = tokio::task::spawn_blocking(move || fit_sweep(&record, axes, &FitConfig::default()))
        .await
        .map_err(|e| ErrorBody::new(ErrorCode::Internal, e.to_string()))?
        .map_err(|e| {
            ErrorBody::new(
                ErrorCode::OutOfRange,
                format!(
                    "{} not fitted: {}; the hysteresis model held is unchanged",
                    AXIS_NAMES[e.axis], e.error
                ),
            )
        })?;
    let fitted = fit.model;
    let wire: Axes<Option<HysteresisFit>> = fit.fits.map(|f| {
        f.map(|f| HysteresisFit {
            rms_um: f.rms_um,
            max_um: f.max_um,
            samples: f.samples as u32,
            grid: f.model.grid() as u32,
        })
    });
    // The model travels with the weights in use: the axes fitted now replace those held.
    let mut weights = match state.stage(BridgeCmd::SnapshotWeights).await?.accepted {
        Accepted::Weights(w) => w,
        _ => {
            return Err(ErrorBody::new(
                ErrorCode::Internal,
                "the control loop returned no weights snapshot",
            ))
        }
    };
    let held = weights.hysteresis.unwrap_or_default().merged(&fitted);
    weights.hysteresis = Some(held);
    state.stage(BridgeCmd::LoadWeights(weights)).await?;
    Ok(HysteresisResult {
        hysteresis: wire,
        sweep_samples,
        applied: true,
        held: held.axes.map(|a| a.is_some()),
    })
}
