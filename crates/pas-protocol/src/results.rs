//! The typed result of each command (the `result` member of a successful response), among
//! them the status object that `status` returns and `status` events carry.

use crate::values::{Activity, Axes, Fault, LffcPair, Mode};
use serde::{Deserialize, Serialize};

/// Lateness percentiles of the control loop, µs after the deadline.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LatenessUs {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// 99.9th percentile.
    pub p999: f64,
    /// Largest seen.
    pub max: f64,
}

/// Control loop timing in `status`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LoopStatus {
    /// Loop rate.
    pub rate_hz: f64,
    /// Ticks run since start.
    pub ticks: u64,
    /// Deadlines skipped because a tick ran later than a whole period.
    pub missed_deadlines: u64,
    /// Lateness of the tick starts since start.
    pub lateness_us: LatenessUs,
    /// Host stalls: runs of late ticks that skipped deadlines, each at least 1 ms long.
    #[serde(default)]
    pub stalls: u64,
    /// The longest stall since start, ms (from the first deadline it missed to the tick that
    /// ran at last).
    #[serde(default)]
    pub longest_stall_ms: f64,
    /// With the device backend, a stall this long latches `missed_deadlines`; `null` with the
    /// simulated plant, which advances with the ticks (a stall there is counted, never a fault).
    #[serde(default)]
    pub stall_fault_ms: Option<f64>,
    /// The same timing over the last few seconds (see [`RecentLoop`]).
    #[serde(default)]
    pub recent: RecentLoop,
}

/// Control loop timing over a recent window (the last 10 s; shorter just after start), next
/// to the since-start figures of [`LoopStatus`]: whether the loop is healthy now.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RecentLoop {
    /// Length of the window, s.
    pub window_s: f64,
    /// Ticks run in the window.
    pub ticks: u64,
    /// Deadlines skipped in the window.
    pub missed_deadlines: u64,
    /// Lateness of the tick starts in the window (`max` is the upper edge of the highest
    /// histogram bin that filled, at most the exact maximum since start).
    pub lateness_us: LatenessUs,
}

/// Real-time settings the control thread asked for and what it obtained.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct RtStatus {
    /// `SCHED_FIFO` priority obtained, `null` if not (normal scheduling).
    pub sched_fifo_priority: Option<i32>,
    /// CPU the thread is pinned to, `null` if not pinned.
    pub cpu: Option<usize>,
    /// Whether `mlockall` succeeded.
    pub mlockall: bool,
    /// Timer slack of the control thread, ns (`null` if it could not be set).
    pub timer_slack_ns: Option<u64>,
    /// Busy-wait before each deadline, µs.
    pub spin_us: u32,
    /// The `/dev/cpu_dma_latency` request the daemon holds, µs (`null` if none: not asked for,
    /// or not permitted — see `notes`).
    #[serde(default)]
    pub cpu_dma_latency_us: Option<i32>,
    /// Why a requested setting was not obtained (empty when all were).
    pub notes: Vec<String>,
}

/// Recorder state in `status`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct RecordingStatus {
    /// Path of the open recording, `null` if none.
    pub path: Option<String>,
    /// Samples written to the current (or last) recording.
    pub samples_written: u64,
    /// Samples the control thread could not hand to the recorder (ring full) since start.
    pub dropped_samples: u64,
    /// Why the last recording ended on its own (a write error, e.g. a full disk), `null` if
    /// it did not; cleared by the next `record_start`.
    #[serde(default)]
    pub error: Option<String>,
}

/// The `status` result (and the body of `status` events).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusResult {
    /// Measured position `[x, y]`, µm.
    pub position_um: Axes<f64>,
    /// Reference `[x, y]`, µm.
    pub reference_um: Axes<f64>,
    /// Final target of the current move (the reference when holding) `[x, y]`, µm.
    pub target_um: Axes<f64>,
    /// Duty sent to the plant `[x, y]`, 0..1.
    pub duty: Axes<f64>,
    /// Controller mode.
    pub mode: Mode,
    /// Whether the servo is on.
    pub servo: bool,
    /// Latched fault, `null` if none.
    pub fault: Option<Fault>,
    /// Whether training runs.
    pub training: bool,
    /// Whether NN weights are trained / loaded.
    pub trained: bool,
    /// Whether each axis is on target: inside its settle window for its settle time, the
    /// motion profile done, the servo on (the stage's on-target rule).
    pub on_target: Axes<bool>,
    /// What the stage is doing.
    pub activity: Activity,
    /// Per axis, whether the position is absolute: referenced (`reference`), or read by a
    /// sensor that needs no referencing (the simulator without an encoder offset, a device
    /// axis configured `absolute`). Until then absolute moves, trajectories, training and
    /// calibration are refused on it.
    #[serde(default = "both_referenced")]
    pub referenced: Axes<bool>,
    /// Per axis, whether a hysteresis model for `pi-pim` is held (`calibrate --hysteresis`
    /// or weights that carry one). Absent in answers of daemons before it.
    #[serde(default)]
    pub hysteresis_model: Axes<bool>,
    /// Per axis, whether the notch is in the servo path now (it filters the feedback
    /// whenever the axis runs closed loop): `x.notch.enabled`, or the
    /// mode's damping below `notch.below_damping` (default 0.03), or a learning trajectory's
    /// `learn.notch`. Read-only; absent (false) in answers of daemons before it.
    #[serde(default)]
    pub notch_on: Axes<bool>,
    /// Loop time (ticks × period), s.
    pub t_s: f64,
    /// Control loop timing.
    #[serde(rename = "loop")]
    pub loop_: LoopStatus,
    /// Real-time settings obtained.
    pub rt: RtStatus,
    /// Recorder.
    pub recording: RecordingStatus,
    /// Plant backend (`sim` or `device`).
    pub plant: String,
    /// Whether some connection holds the control lease.
    pub lease_held: bool,
    /// Whether the asking connection holds it.
    pub lease_yours: bool,
    /// The peer address (`host:port`) of the connection holding the lease, `null` if none.
    #[serde(default)]
    pub lease_holder: Option<String>,
    /// Connected clients.
    pub clients: usize,
}

fn both_referenced() -> Axes<bool> {
    [true, true]
}

/// Result of `move`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MoveResult {
    /// Measured position when answering, µm.
    pub position_um: Axes<f64>,
    /// Target per axis (the reference for an axis not moved), µm.
    pub target_um: Axes<f64>,
    /// Whether the moved axes are within tolerance (always `false` without `wait`).
    pub settled: bool,
    /// Time from queueing to answering, s.
    pub elapsed_s: f64,
    /// The daemon's settle time of the move when `settled`: loop time from the tick that
    /// applied it to the tick the last moved axis entered its settle window and stayed (the
    /// stage's on-target rule, whatever `tolerance_um` asked), s. `None` without `wait` or
    /// when it did not settle in time.
    #[serde(default)]
    pub settle_s: Option<f64>,
}

/// Result of a waiting `track` (and, with `t_s`, the body of the `track_done` event).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackResult {
    /// Largest |reference − position| per axis over the trajectory, µm.
    pub max_error_um: Axes<f64>,
    /// RMS error per axis over the trajectory, µm.
    pub rms_error_um: Axes<f64>,
}

/// Result of `record_start` / `record_stop`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordResult {
    /// Full path of the recording file.
    pub path: String,
    /// Samples written so far (`record_stop`: in total).
    pub samples_written: u64,
    /// Samples dropped during this recording.
    pub dropped_samples: u64,
}

/// Result of `auth`: `{}`, or `{"auth_required": false}` when the daemon has no token.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct AuthResult {
    /// `Some(false)` when the daemon requires no token.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub auth_required: Option<bool>,
}

/// Result of `drive`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DriveResult {
    /// The duties now applied open loop, `[x, y]`.
    pub duty: Axes<f64>,
}

/// Result of `mode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModeResult {
    /// The mode now selected.
    pub mode: Mode,
}

/// Result of `servo`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ServoResult {
    /// Whether the servo is now on.
    pub servo: bool,
}

/// Result of `stop`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StopResult {
    /// Where the stage holds, µm.
    pub position_um: Axes<f64>,
}

/// Result of `reset`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct ResetResult {
    /// Always `null`: no fault is latched any more.
    pub fault: Option<Fault>,
}

/// Result of `track` with `wait: false`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackStarted {
    /// Always `true`.
    pub started: bool,
    /// How long the trajectory lasts, s; a `track_done` event follows.
    pub duration_s: f64,
}

/// Result of `track`: the errors at the end (`wait: true`, the default) or the start.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum TrackReply {
    /// The trajectory is done.
    Done(TrackResult),
    /// The trajectory started.
    Started(TrackStarted),
}

/// Result of `train`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrainStarted {
    /// Always `true`; `train_progress` and `train_done` events follow.
    pub started: bool,
    /// The time budget, s of loop time.
    pub budget_s: f64,
    /// Whether the daemon switched the NN layout, so training starts from untrained weights.
    pub fresh_layout: bool,
    /// Variant `state`, fresh, with a hysteresis model held: the first fit to the model's
    /// inverse was made before the training; its RMS error per axis, duty (absent otherwise).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prefit_rms_duty: Option<[f64; 2]>,
}

/// Result of `train_stop`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TrainStopped {
    /// Always `true`; a `train_done` event follows.
    pub stopped: bool,
}

/// Result of `weights_put`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct WeightsPutResult {
    /// Whether the loaded weights are trained.
    pub trained: bool,
    /// Whether the document carried a learned correction, now held (`false`: none is held
    /// any more). Absent in answers of daemons before it.
    #[serde(default)]
    pub learned: bool,
    /// Whether the document carried a hysteresis model, now held (`false`: the model held,
    /// if any, stays). Absent in answers of daemons before it.
    #[serde(default)]
    pub hysteresis: bool,
}

/// Result of `save`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SaveResult {
    /// Full path of the weights file on the daemon's host.
    pub path: String,
}

/// Result of a waiting `calibrate` (and, with `t_s`, the body of `calibration_done`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CalibrateResult {
    /// The measured boundary pairs per axis.
    pub lffc: Axes<LffcPair>,
    /// Whether the measurement is now the LFFC in use (always `true` in a result: a
    /// calibration not applied is refused with `out_of_range`).
    pub applied: bool,
    /// Largest |reference − position| while averaging at the boundaries, per axis, µm.
    pub max_error_um: Axes<f64>,
}

/// Result of `calibrate` with `wait: false`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Started {
    /// Always `true`; a `calibration_done` event follows.
    pub started: bool,
}

/// Result of `calibrate`: the measurement (`wait: true`, the default) or the start.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum CalibrateReply {
    /// The hysteresis sweep and fit are done (`hysteresis: true`).
    Hysteresis(crate::hysteresis::HysteresisResult),
    /// Calibration is done and applied.
    Done(CalibrateResult),
    /// Calibration started.
    Started(Started),
}

/// Result of `subscribe`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SubscribeResult {
    /// Status events per second from now on.
    pub rate_hz: f64,
}

/// The empty result `{}` (`unsubscribe`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Empty {}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn replies_with_two_shapes_are_told_apart() {
        let done: TrackReply =
            serde_json::from_value(json!({"max_error_um": [1.0, 2.0], "rms_error_um": [0.5, 1]}))
                .unwrap();
        assert!(matches!(done, TrackReply::Done(_)));
        let started: TrackReply =
            serde_json::from_value(json!({"started": true, "duration_s": 0.5})).unwrap();
        assert!(matches!(started, TrackReply::Started(s) if s.duration_s == 0.5));
        let c: CalibrateReply = serde_json::from_value(json!({"started": true})).unwrap();
        assert!(matches!(c, CalibrateReply::Started(_)));
    }

    #[test]
    fn auth_and_reset_keep_their_wire_shape() {
        assert_eq!(
            serde_json::to_value(AuthResult::default()).unwrap(),
            json!({})
        );
        assert_eq!(
            serde_json::to_value(ResetResult::default()).unwrap(),
            json!({"fault": null})
        );
        assert_eq!(serde_json::to_value(Empty {}).unwrap(), json!({}));
    }
}
