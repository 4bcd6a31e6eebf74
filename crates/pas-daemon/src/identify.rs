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
use pas_core::shaper::ModeParams;
use pas_core::stage::{AxisTuning, IdentifyStop, Stage};
use pas_protocol as wire;
use pas_protocol::AxisName;
use std::path::Path;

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
            phase_rad: self.phase_rad.to_wire(),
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

/// What an identification of one axis sets when applied.
pub fn tuning_of(id: &Identification) -> Option<AxisTuning> {
    let m = id.model.as_ref()?;
    Some(AxisTuning {
        pi: id.pi?,
        mode: ModeParams {
            frequency_hz: m.frequency_hz.value,
            damping_ratio: m.damping_ratio.value,
        },
        driver_lag_s: m.driver_lag_s.value,
    })
}

fn tuning_to_wire(t: &AxisTuning) -> wire::AxisTuningWire {
    wire::AxisTuningWire {
        pi: t.pi.to_wire(),
        frequency_hz: t.mode.frequency_hz,
        damping_ratio: t.mode.damping_ratio,
        driver_lag_s: t.driver_lag_s,
    }
}

fn tuning_from_wire(t: &wire::AxisTuningWire) -> AxisTuning {
    AxisTuning {
        pi: PiConfig {
            kp_duty_per_um: t.pi.kp_duty_per_um,
            ti_s: t.pi.ti_s,
        },
        mode: ModeParams {
            frequency_hz: t.frequency_hz,
            damping_ratio: t.damping_ratio,
        },
        driver_lag_s: t.driver_lag_s,
    }
}

/// Reads the applied identification kept in `state_dir` (`Ok(None)`: there is none).
pub fn read_applied(state_dir: &Path) -> anyhow::Result<Option<wire::AppliedIdentification>> {
    let path = state_dir.join(IDENTIFY_FILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(anyhow::anyhow!("cannot read {}: {e}", path.display())),
    };
    let doc: wire::AppliedIdentification = serde_json::from_str(&text)
        .map_err(|e| anyhow::anyhow!("invalid {}: {e}", path.display()))?;
    if doc.version != wire::APPLIED_IDENTIFICATION_VERSION {
        anyhow::bail!(
            "{}: version {} (this daemon reads {})",
            path.display(),
            doc.version,
            wire::APPLIED_IDENTIFICATION_VERSION
        );
    }
    Ok(Some(doc))
}

/// Applies at start what `identify --apply` kept in `state_dir`; returns the axes applied. A
/// file that cannot be read or applied is an error: the daemon refuses to start rather than
/// run silently with other gains than the ones the user applied.
pub fn reapply(state_dir: &Path, stage: &mut Stage) -> anyhow::Result<Vec<usize>> {
    let Some(doc) = read_applied(state_dir)? else {
        return Ok(Vec::new());
    };
    let mut applied = Vec::new();
    for (axis, t) in doc.axes.iter().enumerate() {
        if let Some(t) = t {
            stage
                .apply_tuning(axis, tuning_from_wire(t))
                .map_err(|e| anyhow::anyhow!("{}: axis {axis}: {e}", IDENTIFY_FILE))?;
            applied.push(axis);
        }
    }
    Ok(applied)
}

/// Analyses what an identification captured (in a blocking task: the fit allocates and takes
/// milliseconds), applies it if asked and every axis is plausible, keeps the applied tuning in
/// the state directory, and builds the result.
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
    let tunings: Vec<(usize, Option<AxisTuning>)> = ids
        .iter()
        .map(|id| (id.axis, id.plausible().then(|| tuning_of(id)).flatten()))
        .collect();
    let plausible = stopped.is_none() && !ids.is_empty() && tunings.iter().all(|t| t.1.is_some());
    let mut result = wire::IdentifyResult {
        axes,
        stopped: stopped.map(|s| s.to_wire()),
        applied: false,
        state_file: None,
    };
    if !(apply && plausible) {
        return Ok(result);
    }
    // Keep first, then apply: a restart then applies what this one did.
    let dir = state.state_dir.clone();
    let kept: Vec<(usize, AxisTuning)> = tunings
        .iter()
        .filter_map(|(a, t)| t.map(|t| (*a, t)))
        .collect();
    let to_keep = kept.clone();
    let path = tokio::task::spawn_blocking(move || -> anyhow::Result<std::path::PathBuf> {
        let mut doc = read_applied(&dir)?.unwrap_or(wire::AppliedIdentification {
            version: wire::APPLIED_IDENTIFICATION_VERSION,
            axes: [None, None],
        });
        for (axis, t) in &to_keep {
            doc.axes[*axis] = Some(tuning_to_wire(t));
        }
        let text = serde_json::to_string_pretty(&doc)?;
        Ok(crate::state::write_atomic(
            &dir,
            IDENTIFY_FILE,
            text.as_bytes(),
        )?)
    })
    .await
    .map_err(|e| wire::ErrorBody::new(wire::ErrorCode::Internal, e.to_string()))?
    .map_err(|e| {
        wire::ErrorBody::new(
            wire::ErrorCode::Io,
            format!(
                "identification not applied: cannot keep it in {}: {e}",
                state.state_dir.join(IDENTIFY_FILE).display()
            ),
        )
    })?;
    for (axis, tuning) in kept {
        state
            .stage(crate::bridge::BridgeCmd::ApplyTuning { axis, tuning })
            .await?;
    }
    result.applied = true;
    result.state_file = Some(path.display().to_string());
    Ok(result)
}
