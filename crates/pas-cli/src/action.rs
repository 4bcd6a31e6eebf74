//! Validated actions: [`crate::args`] parsed into a type whose every value is usable.
//!
//! Non-finite numbers, duties outside [0, 1], non-positive frequencies, radii, tolerances and
//! times are refused here as usage errors (exit 2) before any connection is made. Workspace
//! limits are NOT checked here: the daemon owns the workspace and refuses out-of-range moves
//! itself (exit 1), so the CLI never disagrees with the stage it talks to.

use crate::args::{
    AxisArg, AxisSel, Cli, ModeArg, OnOff, RawCommand, RawMove, RawParam, RawRecord, RawTrack,
    VariantArg,
};
use crate::error::CliError;
use crate::record::RecordAction;
use pas_protocol::{Axes, Mode};
use std::path::PathBuf;

/// Global options shared by all daemon commands.
#[derive(Debug, Clone, PartialEq)]
pub struct Global {
    /// Daemon address HOST:PORT.
    pub addr: String,
    /// Token file, if any.
    pub token_file: Option<PathBuf>,
    /// JSON output.
    pub json: bool,
}

/// Wait-for-target parameters of a move.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wait {
    /// On-target tolerance, µm (> 0; `None`: the daemon's on-target window).
    pub tolerance_um: Option<f64>,
    /// Give-up time, s (> 0).
    pub timeout_s: f64,
}

/// A trajectory to track.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Trajectory {
    /// Circle of `radius_um` at `freq_hz` for `cycles` revolutions around `center_um`
    /// (`None`: the workspace centre).
    Circle {
        /// Radius, µm (> 0).
        radius_um: f64,
        /// Revolutions per second (> 0).
        freq_hz: f64,
        /// Revolutions (≥ 1).
        cycles: u32,
        /// Centre, µm.
        center_um: Option<Axes<f64>>,
    },
    /// Sine `center + amplitude·sin(2π f t)` on the selected axes for `cycles` periods.
    Sine {
        /// Amplitude, µm (> 0).
        amplitude_um: f64,
        /// Frequency, Hz (> 0).
        freq_hz: f64,
        /// Axes that move.
        axes: Axes<bool>,
        /// Centre, µm (`None`: the workspace centre).
        center_um: Option<Axes<f64>>,
        /// Periods (> 0).
        cycles: f64,
    },
}

/// NN layout requested for training.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    /// Two 2-input networks.
    Two,
    /// One 4-input 2-output network.
    One,
    /// Two networks that see the hysteresis state.
    State,
}

impl Variant {
    /// Wire name.
    pub const fn as_str(self) -> &'static str {
        match self {
            Variant::Two => "two",
            Variant::One => "one",
            Variant::State => "state",
        }
    }

    /// The protocol's layout.
    pub const fn nn_variant(self) -> pas_protocol::NnVariant {
        match self {
            Variant::Two => pas_protocol::NnVariant::Two,
            Variant::One => pas_protocol::NnVariant::One,
            Variant::State => pas_protocol::NnVariant::State,
        }
    }
}

/// A validated action.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// `status`.
    Status,
    /// `move`: target per axis (`None` = leave that axis alone), optional wait.
    Move {
        /// Target per axis, µm (with `relative`: displacement).
        target_um: Axes<Option<f64>>,
        /// `target_um` is a displacement from the current target.
        relative: bool,
        /// Wait for on-target.
        wait: Option<Wait>,
    },
    /// `drive`: open-loop duties in [0, 1].
    Drive {
        /// Duty per axis.
        duty: Axes<f64>,
    },
    /// `mode`.
    Mode(Mode),
    /// `servo on|off`.
    Servo(bool),
    /// `stop`.
    Stop,
    /// `reset`.
    Reset,
    /// `track`.
    Track(Trajectory),
    /// `track ... --learn N` (learn over N periods) or `--learned` (apply the correction
    /// learned before, unchanged).
    LearnTrack {
        /// The trajectory (with `--learn N`: N periods).
        traj: Trajectory,
        /// Refine the correction (`false`: apply it).
        learn: bool,
    },
    /// `wave`: its parameters (a table file already read).
    Wave(Box<pas_protocol::WaveParams>),
    /// `train`.
    Train {
        /// Budget, s (> 0).
        seconds: f64,
        /// Axes to train.
        axes: Axes<bool>,
        /// NN layout (None: the daemon's configuration).
        variant: Option<Variant>,
    },
    /// `save [PATH]`.
    Save(Option<PathBuf>),
    /// `load PATH`.
    Load(PathBuf),
    /// `record start`.
    RecordStart(Option<String>),
    /// `record stop`.
    RecordStop,
    /// `record list|fetch|delete`, `record stop --fetch`.
    Record(crate::record::RecordAction),
    /// `param list|get|set|save`.
    Param(crate::param::ParamAction),
    /// `calibrate` (the LFFC), or with `hysteresis` the sweep and fit of `pi-pim`'s model.
    Calibrate {
        /// Sweep and fit the hysteresis model instead.
        hysteresis: bool,
        /// Axes to sweep (hysteresis only).
        axes: Axes<bool>,
    },
    /// `identify`.
    Identify {
        /// Axes to identify.
        axes: Axes<bool>,
        /// Apply a plausible result.
        apply: bool,
        /// Directory for the CSV and the Bode figure.
        out: Option<PathBuf>,
    },
    /// `scan`.
    Scan(pas_protocol::ScanParams),
    /// `reference`.
    Reference {
        /// Axes to reference.
        axes: Axes<bool>,
        /// Give-up time, s (`None`: the daemon's default).
        timeout_s: Option<f64>,
    },
    /// `watch`.
    Watch {
        /// Updates per second (> 0, ≤ 1000).
        rate_hz: f64,
        /// Number of updates, or until Ctrl-C.
        count: Option<u64>,
    },
    /// `plot FILE -o OUT`.
    Plot {
        /// Recording.
        file: PathBuf,
        /// Output image.
        out: PathBuf,
        /// Width, px.
        width: u32,
        /// Height, px (`None`: by the number of rows).
        height: Option<u32>,
    },
    /// `experiment`.
    Experiment {
        /// Output directory.
        out: PathBuf,
        /// Training budget per variant, s of simulated time.
        train_s: f64,
        /// Seed.
        seed: u64,
        /// The comparison's plants.
        compare: crate::experiment::compare::Scope,
    },
}

fn finite(name: &str, v: f64) -> Result<f64, CliError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(CliError::Usage(format!(
            "{name} must be a finite number, got {v}"
        )))
    }
}

fn positive(name: &str, v: f64) -> Result<f64, CliError> {
    let v = finite(name, v)?;
    if v > 0.0 {
        Ok(v)
    } else {
        Err(CliError::Usage(format!("{name} must be > 0, got {v}")))
    }
}

fn pair(name: &str, v: &[f64]) -> Result<Axes<f64>, CliError> {
    match v {
        [x, y] => Ok([finite(name, *x)?, finite(name, *y)?]),
        _ => Err(CliError::Usage(format!("{name} takes two values (X Y)"))),
    }
}

fn duty(name: &str, v: f64) -> Result<f64, CliError> {
    let v = finite(name, v)?;
    if (0.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(CliError::Usage(format!(
            "{name} must be a duty in [0, 1], got {v}"
        )))
    }
}

/// A recording name as the daemon takes it (a file name, never a path).
fn recording_name(name: String) -> Result<String, CliError> {
    pas_protocol::validate_file_name(&name).map_err(|e| {
        CliError::Usage(format!(
            "NAME must be a recording's file name (`record list` shows them): {e}"
        ))
    })?;
    Ok(name)
}

fn axis_mask(a: AxisSel) -> Axes<bool> {
    match a {
        AxisSel::X => [true, false],
        AxisSel::Y => [false, true],
        AxisSel::Both => [true, true],
    }
}

fn validate_move(m: RawMove) -> Result<Action, CliError> {
    let target_um = match (m.axis, m.target_um.as_slice()) {
        (None, [x, y]) => [Some(finite("X", *x)?), Some(finite("Y", *y)?)],
        (None, [_]) => {
            return Err(CliError::Usage(
                "move takes two positions X Y, or one with --axis x|y".into(),
            ))
        }
        (Some(AxisArg::X), [v]) => [Some(finite("X", *v)?), None],
        (Some(AxisArg::Y), [v]) => [None, Some(finite("Y", *v)?)],
        (Some(_), _) => {
            return Err(CliError::Usage(
                "with --axis, move takes exactly one position".into(),
            ))
        }
        _ => return Err(CliError::Usage("move takes one or two positions".into())),
    };
    let wait = if m.wait {
        Some(Wait {
            tolerance_um: m
                .tolerance_um
                .map(|t| positive("--tolerance-um", t))
                .transpose()?,
            timeout_s: positive("--timeout-s", m.timeout_s)?,
        })
    } else {
        None
    };
    Ok(Action::Move {
        target_um,
        relative: m.relative,
        wait,
    })
}

fn validate_track(t: RawTrack) -> Result<Trajectory, CliError> {
    Ok(match t {
        RawTrack::Circle {
            radius_um,
            freq_hz,
            cycles,
            center,
            ..
        } => {
            if cycles == 0 {
                return Err(CliError::Usage("--cycles must be at least 1".into()));
            }
            Trajectory::Circle {
                radius_um: positive("--radius-um", radius_um)?,
                freq_hz: positive("--freq-hz", freq_hz)?,
                cycles,
                center_um: center.map(|c| pair("--center", &c)).transpose()?,
            }
        }
        RawTrack::Sine {
            amplitude_um,
            freq_hz,
            axis,
            cycles,
            center,
            ..
        } => Trajectory::Sine {
            amplitude_um: positive("--amplitude-um", amplitude_um)?,
            freq_hz: positive("--freq-hz", freq_hz)?,
            axes: axis_mask(axis),
            center_um: center.map(|c| pair("--center", &c)).transpose()?,
            cycles: positive("--cycles", cycles)?,
        },
    })
}

/// Validates the raw command line into the global options and one action.
pub fn validate(cli: Cli) -> Result<(Global, Action), CliError> {
    let global = Global {
        addr: cli.addr,
        token_file: cli.token_file,
        json: cli.json,
    };
    let action = match cli.command {
        RawCommand::Status => Action::Status,
        RawCommand::Move(m) => validate_move(m)?,
        RawCommand::Drive { dx, dy } => Action::Drive {
            duty: [duty("DX", dx)?, duty("DY", dy)?],
        },
        RawCommand::Mode { mode } => Action::Mode(match mode {
            ModeArg::Open => Mode::Open,
            ModeArg::Lffc => Mode::Lffc,
            ModeArg::LffcNn => Mode::LffcNn,
            ModeArg::Pi => Mode::Pi,
            ModeArg::PiLffc => Mode::PiLffc,
            ModeArg::PiNn => Mode::PiNn,
            ModeArg::PiPim => Mode::PiPim,
        }),
        RawCommand::Servo { state } => Action::Servo(state == OnOff::On),
        RawCommand::Stop => Action::Stop,
        RawCommand::Reset => Action::Reset,
        RawCommand::Track(t) => {
            let learn = match &t {
                RawTrack::Circle { learn, .. } | RawTrack::Sine { learn, .. } => *learn,
            };
            crate::learn::action(validate_track(t)?, learn)?
        }
        RawCommand::Wave(w) => Action::Wave(Box::new(crate::wave::params(w)?)),
        RawCommand::Train(t) => Action::Train {
            seconds: positive("--seconds", t.seconds)?,
            axes: axis_mask(t.axis),
            variant: t.variant.map(|v| match v {
                VariantArg::Two => Variant::Two,
                VariantArg::One => Variant::One,
                VariantArg::State => Variant::State,
            }),
        },
        RawCommand::Save { path } => Action::Save(path),
        RawCommand::Load { path } => Action::Load(path),
        RawCommand::Record(RawRecord::Start { name }) => {
            if let Some(n) = &name {
                if n.is_empty() || n.contains(['/', '\\']) || n == "." || n == ".." {
                    return Err(CliError::Usage(format!(
                        "--name must be a plain file name without path separators, got `{n}`"
                    )));
                }
            }
            Action::RecordStart(name)
        }
        RawCommand::Record(RawRecord::Stop { fetch: false, .. }) => Action::RecordStop,
        RawCommand::Record(RawRecord::Stop { out, force, .. }) => {
            Action::Record(RecordAction::StopAndFetch { out, force })
        }
        RawCommand::Record(RawRecord::List) => Action::Record(RecordAction::List),
        RawCommand::Record(RawRecord::Fetch { name, out, force }) => {
            Action::Record(RecordAction::Fetch {
                name: recording_name(name)?,
                out,
                force,
            })
        }
        RawCommand::Record(RawRecord::Delete { name }) => Action::Record(RecordAction::Delete {
            name: recording_name(name)?,
        }),
        RawCommand::Param(p) => Action::Param(match p {
            RawParam::List => crate::param::ParamAction::List,
            RawParam::Get { name } => crate::param::ParamAction::Get { name },
            RawParam::Set { name, value } => crate::param::ParamAction::Set { name, value },
            RawParam::Save => crate::param::ParamAction::Save,
        }),
        RawCommand::Calibrate { hysteresis, axis } => Action::Calibrate {
            hysteresis,
            axes: axis_mask(axis),
        },
        RawCommand::Identify { axis, apply, out } => Action::Identify {
            axes: axis_mask(axis),
            apply,
            out,
        },
        RawCommand::Scan(a) => Action::Scan(crate::scan::params(&a)?),
        RawCommand::Reference { axis, timeout_s } => Action::Reference {
            axes: axis_mask(axis),
            timeout_s: timeout_s.map(|t| positive("--timeout-s", t)).transpose()?,
        },
        RawCommand::Watch { rate_hz, count } => {
            let rate_hz = positive("--rate-hz", rate_hz)?;
            if rate_hz > 1000.0 {
                return Err(CliError::Usage("--rate-hz must be ≤ 1000".into()));
            }
            Action::Watch { rate_hz, count }
        }
        RawCommand::Plot {
            file,
            out,
            width,
            height,
        } => {
            let ext = out
                .extension()
                .and_then(|e| e.to_str())
                .map(str::to_ascii_lowercase);
            if !matches!(ext.as_deref(), Some("png") | Some("svg")) {
                return Err(CliError::Usage(format!(
                    "-o must end in .png or .svg, got `{}`",
                    out.display()
                )));
            }
            if !(200..=8000).contains(&width) || height.is_some_and(|h| !(200..=8000).contains(&h))
            {
                return Err(CliError::Usage(
                    "--width and --height must be within 200..8000 px".into(),
                ));
            }
            Action::Plot {
                file,
                out,
                width,
                height,
            }
        }
        RawCommand::Experiment(e) => Action::Experiment {
            out: e.out,
            train_s: positive("--train-s", e.train_s)?,
            seed: e.seed,
            compare: e.compare,
        },
    };
    Ok((global, action))
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    fn parse(args: &[&str]) -> Result<Action, CliError> {
        let mut v = vec!["pas-cli"];
        v.extend_from_slice(args);
        let cli = Cli::try_parse_from(v).map_err(|e| CliError::Usage(e.to_string()))?;
        validate(cli).map(|(_, a)| a)
    }

    #[test]
    fn move_both_axes_and_one_axis() {
        assert_eq!(
            parse(&["move", "10", "12.5"]).unwrap(),
            Action::Move {
                target_um: [Some(10.0), Some(12.5)],
                relative: false,
                wait: None
            }
        );
        assert_eq!(
            parse(&["move", "--relative", "-1.5", "2"]).unwrap(),
            Action::Move {
                target_um: [Some(-1.5), Some(2.0)],
                relative: true,
                wait: None
            }
        );
        assert_eq!(
            parse(&["move", "--axis", "y", "3", "--wait"]).unwrap(),
            Action::Move {
                target_um: [None, Some(3.0)],
                relative: false,
                wait: Some(Wait {
                    tolerance_um: None,
                    timeout_s: 5.0
                })
            }
        );
    }

    #[test]
    fn move_refuses_non_finite_and_wrong_arity() {
        for bad in [
            &["move", "NaN", "1"][..],
            &["move", "inf", "1"],
            &["move", "1"],
            &["move", "--axis", "x", "1", "2"],
            &["move", "abc", "1"],
            &["move", "1", "2", "--wait", "--tolerance-um", "0"],
        ] {
            assert!(
                matches!(parse(bad), Err(CliError::Usage(_))),
                "{bad:?} should be a usage error"
            );
        }
        // Negative numbers parse (the daemon refuses them as out of range, not the CLI).
        assert!(parse(&["move", "-1", "2"]).is_ok());
    }

    #[test]
    fn drive_duty_must_be_in_unit_interval() {
        assert!(parse(&["drive", "0", "1"]).is_ok());
        assert!(matches!(
            parse(&["drive", "1.01", "0.5"]),
            Err(CliError::Usage(_))
        ));
        assert!(matches!(
            parse(&["drive", "-0.1", "0.5"]),
            Err(CliError::Usage(_))
        ));
        assert!(matches!(
            parse(&["drive", "0.5", "NaN"]),
            Err(CliError::Usage(_))
        ));
    }

    #[test]
    fn track_and_train_parameters() {
        assert_eq!(
            parse(&[
                "track",
                "circle",
                "--radius-um",
                "7.5",
                "--freq-hz",
                "2",
                "--cycles",
                "2",
                "--center",
                "9",
                "9"
            ])
            .unwrap(),
            Action::Track(Trajectory::Circle {
                radius_um: 7.5,
                freq_hz: 2.0,
                cycles: 2,
                center_um: Some([9.0, 9.0])
            })
        );
        assert!(parse(&["track", "circle", "--radius-um", "0", "--freq-hz", "2"]).is_err());
        assert!(parse(&["track", "sine", "--amplitude-um", "5", "--freq-hz", "0"]).is_err());
        assert!(parse(&["track", "sine", "--amplitude-um", "5", "--freq-hz", "1"]).is_ok());
        assert_eq!(
            parse(&[
                "train",
                "--seconds",
                "20",
                "--axis",
                "x",
                "--variant",
                "one"
            ])
            .unwrap(),
            Action::Train {
                seconds: 20.0,
                axes: [true, false],
                variant: Some(Variant::One)
            }
        );
        assert!(parse(&["train", "--seconds", "-1"]).is_err());
    }

    #[test]
    fn record_name_and_plot_output_are_checked() {
        assert!(parse(&["record", "start", "--name", "../x"]).is_err());
        assert!(parse(&["record", "start", "--name", "run1"]).is_ok());
        assert!(parse(&["plot", "a.mcap", "-o", "a.jpg"]).is_err());
        assert!(parse(&["plot", "a.mcap", "-o", "a.PNG"]).is_ok());
    }

    #[test]
    fn modes_map_to_core_modes() {
        assert_eq!(parse(&["mode", "pi-nn"]).unwrap(), Action::Mode(Mode::PiNn));
        assert_eq!(
            parse(&["mode", "lffc-nn"]).unwrap(),
            Action::Mode(Mode::LffcNn)
        );
        assert!(parse(&["mode", "pid"]).is_err());
    }
}
