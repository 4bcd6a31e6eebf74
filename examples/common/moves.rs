//! What the move studies share (`ptp_fast`, `ff_ceiling`): how the next random target is
//! drawn, and the settle rule — a move has settled at the first tick that starts
//! `hold_ticks` encoder readings in a row within `window_um` of the target, on every axis;
//! the move's settle time is its slowest axis's.

use pas::core::rng::Rng;
use pas::core::types::Workspace;
use pas::core::AXES;

/// The next target: per axis 1–15 µm away from `here` in a random direction, at least
/// 0.5 µm inside the workspace.
pub fn random_target(rng: &mut Rng, here: [f64; AXES], ws: &Workspace) -> [f64; AXES] {
    let mut target = [0.0; AXES];
    for a in 0..AXES {
        loop {
            let len = 1.0 + 14.0 * rng.uniform();
            let sign = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
            let t = here[a] + sign * len;
            if t >= ws.min_um[a] + 0.5 && t <= ws.max_um[a] - 0.5 {
                target[a] = t;
                break;
            }
        }
    }
    target
}

/// The settle time of a move from the readings of its ticks (`readings[k]` after tick
/// `k + 1` from the command, `dt_s` apart), s; `None` if an axis never held the window.
pub fn settle_time(
    readings: &[[f64; AXES]],
    target_um: [f64; AXES],
    window_um: f64,
    hold_ticks: usize,
    dt_s: f64,
) -> Option<f64> {
    let mut slowest = 0.0f64;
    for a in 0..AXES {
        let mut run = 0;
        let mut settled = None;
        for (k, e) in readings.iter().enumerate() {
            run = if (e[a] - target_um[a]).abs() <= window_um {
                run + 1
            } else {
                0
            };
            if run == hold_ticks {
                settled = Some((k + 2 - hold_ticks) as f64 * dt_s);
                break;
            }
        }
        slowest = slowest.max(settled?);
    }
    Some(slowest)
}
