//! `wave`: the protocol's waveforms turned into the stage's ([`pas_core::wave::Wave`], a
//! table's points copied into its fixed-capacity array here, off the control thread), sent
//! through the wave ring, and the wait for its `wave_done`.
//!
//! The stage checks the wave (soft limits, speed, numbers) in the tick that would start it
//! and refuses it with its numbers ([`pas_core::wave::WaveError`], formatted here); a table
//! faster than the control loop (more than a point per tick) is refused here
//! ([`WaveParams::check_loop_rate`]); a refusal changes nothing. A wait ends with the wave's errors at its end, or — with
//! `stopped` — when a `stop` or `servo off` ends it (how a continuous wave ends): the stage
//! reports `wave_done` in the tick that stopped it, and every event of a tick comes before
//! its snapshot, so the wait takes it ([`super::wait_end`], the wait of every activity).
//! Its own connection closing stops it (`server.stop_on_disconnect`), as for a trajectory.
//! The end of the wait (`timeout_s`, default [`protocol::default_wave_timeout_s`], which
//! `pas-cli wave` and the Python package wait for too) stops it as well, and the answer is
//! its errors so far with `stopped`: a wave someone
//! waits for never outlives the wait.

use super::{typed, wait_end, AtTimeout, Follow, Recorded, ServerState, Waited, Waits};
use crate::bridge::BridgeCmd;
use crate::wire::ToWire;
use pas_core::stage::{ActivityKind, Param, ParamValue, StageEvent};
use pas_core::wave::{AxisWave, Shape, Table, Wave};
use pas_protocol::{
    self as protocol, ErrorBody, ErrorCode, WaveParams, WaveResult, WaveShape, WaveStarted,
};
use serde_json::Value;
use std::time::Duration;

/// The stage's wave for `p`; an offset defaults to `centre_um` (a table's to 0).
pub(crate) fn to_stage(p: &WaveParams, centre_um: [f64; 2]) -> Result<Wave, ErrorBody> {
    let mut axes = [None; 2];
    for (axis, a) in p.axes().into_iter().enumerate() {
        let Some(a) = a else { continue };
        let amplitude_um = a.amplitude_um.unwrap_or_default();
        let freq_hz = a.frequency_hz.unwrap_or_default();
        let (shape, offset) = match a.shape {
            WaveShape::Sine => (
                Shape::Sine {
                    amplitude_um,
                    freq_hz,
                },
                centre_um[axis],
            ),
            WaveShape::Triangle => (
                Shape::Triangle {
                    amplitude_um,
                    freq_hz,
                },
                centre_um[axis],
            ),
            WaveShape::Square => (
                Shape::Square {
                    amplitude_um,
                    freq_hz,
                    rise_s: a.rise_s,
                },
                centre_um[axis],
            ),
            WaveShape::Table => {
                let points = a.points_um.as_deref().unwrap_or_default();
                let t = Table::new(axis, points, a.rate_hz.unwrap_or_default()).map_err(|e| {
                    ErrorBody::new(ErrorCode::BadRequest, format!("{e}; nothing moved"))
                })?;
                (Shape::Table(t), 0.0)
            }
        };
        axes[axis] = Some(AxisWave {
            shape,
            offset_um: a.offset_um.unwrap_or(offset),
            phase_rad: a.phase_deg.unwrap_or_default().to_radians(),
        });
    }
    Ok(Wave {
        axes,
        cycles: p.cycles(),
    })
}

/// Runs `wave`.
pub(crate) async fn run(
    state: &ServerState,
    p: WaveParams,
    waits: &Waits,
    record: &mut Option<Recorded>,
) -> Result<Value, ErrorBody> {
    p.check_loop_rate(state.rate_hz)
        .map_err(|e| ErrorBody::new(ErrorCode::OutOfRange, format!("{e}; nothing moved")))?;
    let wave = to_stage(&p, state.workspace.to_wire().center_um())?;
    let period_s = wave.period_s();
    let ramp_cycles = match state.snapshot().params[Param::TrackRampCycles.index()] {
        ParamValue::Number(v) => v,
        _ => 1.0,
    };
    // Follow before queueing so the end cannot be missed.
    let mut follow: Follow = state.follow();
    let mut armed = waits.arm(&state.stops);
    let applied = state
        .stage_as(BridgeCmd::Wave(Box::new(wave)), record)
        .await?;
    armed.accepted(&applied);
    follow.applied(applied.t_s);
    let duration_s = wave.cycles.map(|c| c * period_s);
    if !p.wait {
        return Ok(typed(&WaveStarted {
            started: true,
            period_s,
            duration_s,
        }));
    }
    let timeout_s = p
        .timeout_s
        .unwrap_or_else(|| protocol::default_wave_timeout_s(wave.cycles, period_s, ramp_cycles));
    let timeout = Duration::from_secs_f64(timeout_s);
    let at_timeout = AtTimeout::Stop("the wave's wait ended (timeout_s)");
    let waited = wait_end(
        state,
        &mut follow,
        &mut armed,
        (timeout, at_timeout),
        "the wave",
        |e| match *e {
            StageEvent::WaveDone {
                max_error_um,
                rms_error_um,
                cycles,
                stopped,
            } => Some(WaveResult {
                max_error_um,
                rms_error_um,
                cycles,
                stopped,
            }),
            _ => None,
        },
        |s| s.status.activity != ActivityKind::Waving,
    )
    .await?;
    match waited {
        Waited::Event(r) => Ok(typed(&r)),
        // The stage reports every end of a wave: this is not one.
        Waited::Ended { .. } => Err(ErrorBody::new(
            ErrorCode::Internal,
            "the wave ended without its wave_done",
        )),
    }
}
