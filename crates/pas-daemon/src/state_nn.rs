//! The daemon's side of training the `state` NN ([`pas_core::state_nn`]): before a training of
//! a fresh (untrained) `state` compensator, when an identified hysteresis model of both axes is
//! held, the nets are first fitted to the model's inverse minus the LFFC line in use
//! ([`pas_core::state_nn::prefit`]) in a blocking task — computation only, off the control
//! thread, as the hysteresis fit is — and the result is loaded with the weights in use
//! ([`crate::bridge::BridgeCmd::LoadWeights`]); the live loop's training then refines it.

use crate::bridge::BridgeCmd;
use crate::server::ServerState;
use pas_core::compensator::NnVariant;
use pas_core::stage::Weights;
use pas_core::state_nn::{prefit, PrefitConfig};
use pas_protocol::{ErrorBody, ErrorCode};

/// Fits `weights` (the weights in use) to the held model if they are a fresh `state`
/// compensator and a model of both axes is held, loads the result and returns the fit's RMS
/// error per axis (duty); `None` (nothing done) otherwise.
pub(crate) async fn prefit_if_fresh(
    state: &ServerState,
    weights: &Weights,
) -> Result<Option<[f64; 2]>, ErrorBody> {
    let comp = &weights.compensator;
    let model = match weights.hysteresis {
        Some(m) if m.complete() => m,
        _ => return Ok(None),
    };
    if comp.config().variant != NnVariant::State || comp.is_trained() {
        return Ok(None);
    }
    let lffc = state.snapshot().status.lffc;
    let workspace = state.workspace;
    let seed = state.nn_seed;
    let mut fitted = weights.clone();
    let (fitted, report) = tokio::task::spawn_blocking(move || {
        let report = prefit(
            &mut fitted.compensator,
            &model,
            &lffc,
            &workspace,
            &PrefitConfig::default(),
            seed,
        );
        (fitted, report)
    })
    .await
    .map_err(|e| ErrorBody::new(ErrorCode::Internal, e.to_string()))?;
    let Some(report) = report else {
        return Ok(None);
    };
    state
        .stage(BridgeCmd::LoadWeights(Box::new(fitted)))
        .await?;
    Ok(Some(report.rms_duty))
}
