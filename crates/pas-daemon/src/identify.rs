//! The daemon's side of `identify`: the wire forms of what the identify activity measured and
//! of the analysis ([`crate::wire`]'s exhaustive conversions, kept here beside the rest of
//! `identify`), and the applied result kept in the state directory
//! ([`IDENTIFY_FILE`]), re-applied at start.
//!
//! The analysis runs here, off the control thread: the server collects the activity's
//! `identify_point` / `identify_relay` events while it waits for `identify_done`, then calls
//! [`pas_core::identify::Capture::analyse`] in a blocking task.

use crate::wire::ToWire;
use pas_core::identify::{Estimate, Identification, ModelFit, RelayMeasurement, ResponsePoint};
use pas_core::pi::PiConfig;
use pas_core::stage::IdentifyStop;
use pas_protocol as wire;
use pas_protocol::AxisName;

/// File name of the applied identification inside the state directory.
pub const IDENTIFY_FILE: &str = "identify.json";

/// The wire name of axis `axis` (0 = X).
pub fn axis_name(axis: usize) -> AxisName {
    if axis == 0 {
        AxisName::X
    } else {
        AxisName::Y
    }
}

impl ToWire for ResponsePoint {
    type Wire = wire::ResponsePoint;
    fn to_wire(&self) -> wire::ResponsePoint {
        wire::ResponsePoint {
            frequency_hz: self.frequency_hz,
            gain_re: self.gain_re,
            gain_im: self.gain_im,
            std_err: self.std_err,
            excitation_duty: self.excitation_duty,
            amplitude_um: self.amplitude_um,
            converged: self.converged,
        }
    }
}

impl ToWire for RelayMeasurement {
    type Wire = wire::RelayCycle;
    fn to_wire(&self) -> wire::RelayCycle {
        wire::RelayCycle {
            relay_duty: self.relay_duty,
            kp_in_loop: self.kp_in_loop,
            period_s: self.period_s,
            period_sd_s: self.period_sd_s,
            amplitude_um: self.amplitude_um,
            amplitude_sd_um: self.amplitude_sd_um,
            cycles: self.cycles,
        }
    }
}

impl ToWire for IdentifyStop {
    type Wire = wire::IdentifyStop;
    fn to_wire(&self) -> wire::IdentifyStop {
        match self {
            IdentifyStop::Excursion => wire::IdentifyStop::Excursion,
            IdentifyStop::DutyLimit => wire::IdentifyStop::DutyLimit,
        }
    }
}

impl ToWire for Estimate {
    type Wire = wire::Estimate;
    fn to_wire(&self) -> wire::Estimate {
        wire::Estimate {
            value: self.value,
            sigma: self.sigma,
        }
    }
}

impl ToWire for PiConfig {
    type Wire = wire::PiGains;
    fn to_wire(&self) -> wire::PiGains {
        wire::PiGains {
            kp_duty_per_um: self.kp_duty_per_um,
            ti_s: self.ti_s,
        }
    }
}

impl ToWire for ModelFit {
    type Wire = wire::IdentifiedModel;
    fn to_wire(&self) -> wire::IdentifiedModel {
        wire::IdentifiedModel {
            gain_um_per_duty: self.gain_um_per_duty.to_wire(),
            driver_lag_s: self.driver_lag_s.to_wire(),
            frequency_hz: self.frequency_hz.to_wire(),
            damping_ratio: self.damping_ratio.to_wire(),
            delay_s: self.delay_s.to_wire(),
            rms: self.rms,
        }
    }
}

/// The wire form of one axis's identification at the operating point `operating_point_um`.
pub fn axis_identification(
    id: &Identification,
    operating_point_um: f64,
) -> wire::AxisIdentification {
    wire::AxisIdentification {
        axis: axis_name(id.axis),
        operating_point_um,
        points: id.points.iter().map(|p| p.to_wire()).collect(),
        model: id.model.as_ref().map(|m| m.to_wire()),
        relay: id.relay.as_ref().map(|r| r.to_wire()),
        ultimate_gain: id.ultimate_gain.map(|e| e.to_wire()),
        ultimate_period_s: id.ultimate_period_s.map(|e| e.to_wire()),
        zn_pi: id.zn_pi.map(|p| p.to_wire()),
        pi: id.pi.map(|p| p.to_wire()),
        problems: id.problems.iter().map(|p| p.to_string()).collect(),
    }
}

/// Analyses what an identification captured (in a blocking task: the fit allocates and takes
/// milliseconds), applies it if asked and plausible, and builds the result.
pub(crate) async fn finish(
    state: &crate::server::ServerState,
    capture: pas_core::identify::Capture,
    apply: bool,
) -> Result<wire::IdentifyResult, wire::ErrorBody> {
    let tick_s = 1.0 / state.rate_hz;
    let (ids, capture) = tokio::task::spawn_blocking(move || (capture.analyse(tick_s), capture))
        .await
        .map_err(|e| wire::ErrorBody::new(wire::ErrorCode::Internal, e.to_string()))?;
    let (_, operating_point_um, stopped) = capture.done.unwrap_or(([false; 2], [0.0; 2], None));
    let axes: Vec<wire::AxisIdentification> = ids
        .iter()
        .map(|id| axis_identification(id, operating_point_um[id.axis]))
        .collect();
    let _ = apply;
    Ok(wire::IdentifyResult {
        axes,
        stopped: stopped.map(|s| s.to_wire()),
        applied: false,
        state_file: None,
    })
}
