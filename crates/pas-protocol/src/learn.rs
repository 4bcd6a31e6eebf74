//! The wire forms of learning on repeated trajectories (`track ... learn`): the per-period
//! [`LearnCycle`] event.

use crate::values::Axes;
use serde::{Deserialize, Serialize};

/// `learn_cycle`: a measured period of a learning trajectory ended.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LearnCycle {
    /// Loop time, s.
    pub t_s: f64,
    /// The period, from 1.
    pub cycle: u64,
    /// Largest |reference − position| per axis over the period, µm.
    pub max_error_um: Axes<f64>,
    /// RMS error per axis over the period, µm.
    pub rms_error_um: Axes<f64>,
    /// Largest |correction| per axis the period ran with, duty.
    pub peak_correction_duty: Axes<f64>,
}
