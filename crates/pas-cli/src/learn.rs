//! `track circle|sine ... --learn N` and `--learned`: a trajectory with a learned duty
//! correction (the daemon's iterative learning, `pas_core::ilc`).
//!
//! `--learn N` runs N periods and refines the correction after each (starting from the one
//! the daemon holds for this trajectory and mode, else from zero); the daemon keeps it.
//! Every period's max and RMS error per axis is printed as its `learn_cycle` event arrives
//! (on stderr, so that stdout carries the summary only; `--json`: one object with every
//! period). `--learned` applies the correction held, unchanged, for the trajectory's
//! `--cycles`; the daemon refuses it for another trajectory or mode.

use crate::action::{Action, Global, Trajectory};
use crate::commands::{report, request_stoppable_with, track_params, RESPONSE_MARGIN};
use crate::daemon::Daemon;
use crate::error::CliError;
use anyhow::anyhow;
use clap::Args;
use pas_protocol::event::Event;
use pas_protocol::{Axes, CommandName, LearnCycle, TrackReply};
use serde::Serialize;
use std::time::Duration;

/// The learning options of `track circle` and `track sine`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Args)]
pub struct LearnArgs {
    /// Learn a correction over N periods (iterative learning; replaces --cycles): each
    /// period's errors are printed, the daemon keeps the correction for this trajectory.
    #[arg(long, value_name = "N", conflicts_with = "learned")]
    pub learn: Option<u32>,
    /// Apply the correction learned before for this trajectory (same shape, size, centre,
    /// frequency and mode), unchanged.
    #[arg(long)]
    pub learned: bool,
}

/// The action of a validated trajectory with its learning options.
pub fn action(traj: Trajectory, args: LearnArgs) -> Result<Action, CliError> {
    match (args.learn, args.learned) {
        (None, false) => Ok(Action::Track(traj)),
        (Some(0), _) => Err(CliError::Usage("--learn must be at least 1 period".into())),
        (Some(n), _) => Ok(Action::LearnTrack {
            traj: with_cycles(traj, n),
            learn: true,
        }),
        (None, true) => Ok(Action::LearnTrack { traj, learn: false }),
    }
}

fn with_cycles(traj: Trajectory, n: u32) -> Trajectory {
    match traj {
        Trajectory::Circle {
            radius_um,
            freq_hz,
            center_um,
            ..
        } => Trajectory::Circle {
            radius_um,
            freq_hz,
            cycles: n,
            center_um,
        },
        Trajectory::Sine {
            amplitude_um,
            freq_hz,
            axes,
            center_um,
            ..
        } => Trajectory::Sine {
            amplitude_um,
            freq_hz,
            axes,
            center_um,
            cycles: f64::from(n),
        },
    }
}

/// One period as printed with `--json`.
#[derive(Debug, Serialize)]
struct Period {
    cycle: u64,
    max_error_um: Axes<f64>,
    rms_error_um: Axes<f64>,
    peak_correction_duty: Axes<f64>,
}

/// What `track --learn` prints at the end with `--json`.
#[derive(Debug, Serialize)]
struct Summary {
    /// Over all the measured periods.
    max_error_um: Axes<f64>,
    rms_error_um: Axes<f64>,
    /// Each period.
    periods: Vec<Period>,
}

fn line(c: &LearnCycle) -> String {
    format!(
        "period {:3}: max error [{:.3}, {:.3}] µm, rms [{:.3}, {:.3}] µm, correction up to \
         [{:.4}, {:.4}] duty",
        c.cycle,
        c.max_error_um[0],
        c.max_error_um[1],
        c.rms_error_um[0],
        c.rms_error_um[1],
        c.peak_correction_duty[0],
        c.peak_correction_duty[1]
    )
}

/// Runs the trajectory learning (`learn`) or applying the correction held.
pub fn run(d: &mut Daemon, global: &Global, traj: Trajectory, learn: bool) -> Result<(), CliError> {
    let mut params = track_params(traj);
    params.learn = learn;
    params.learned = !learn;
    let timeout = Duration::from_secs_f64(params.duration_s().min(3600.0)) + RESPONSE_MARGIN;
    let mut periods = Vec::new();
    let json = global.json;
    let r: TrackReply = request_stoppable_with(
        d,
        CommandName::Track,
        &params,
        timeout,
        "the trajectory",
        |e| {
            if let Event::LearnCycle(c) = e {
                if !json {
                    eprintln!("{}", line(c));
                }
                periods.push(Period {
                    cycle: c.cycle,
                    max_error_um: c.max_error_um,
                    rms_error_um: c.rms_error_um,
                    peak_correction_duty: c.peak_correction_duty,
                });
            }
        },
    )?;
    let TrackReply::Done(r) = r else {
        return Err(CliError::Failed(anyhow!(
            "the daemon answered a waiting track with a start"
        )));
    };
    let last = periods.last().map(|p| p.max_error_um);
    let summary = Summary {
        max_error_um: r.max_error_um,
        rms_error_um: r.rms_error_um,
        periods,
    };
    report(global, &summary, || {
        let what = if learn { "learned" } else { "applied" };
        let last = last.map_or(String::new(), |m| {
            format!("; last period max [{:.3}, {:.3}] µm", m[0], m[1])
        });
        format!(
            "{what} over {} periods: tracking error max [{:.3}, {:.3}] µm, rms [{:.3}, {:.3}] \
             µm (x, y){last}",
            summary.periods.len(),
            r.max_error_um[0],
            r.max_error_um[1],
            r.rms_error_um[0],
            r.rms_error_um[1]
        )
    });
    Ok(())
}
