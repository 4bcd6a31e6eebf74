//! # pas-cli — the host command line
//!
//! One subcommand per user action on a running `pas-daemon` (status, move, drive, mode, servo,
//! stop, reset, track, train, save, load, record, calibrate, watch), plus two offline ones:
//! `plot` (draws an MCAP recording) and `experiment` (runs the paper's experiments on the
//! simulated stage in simulated time and writes figures and `results.md`).
//!
//! Raw arguments ([`args`]) are validated into [`action::Action`] before anything else
//! happens; errors map to the exit codes documented in [`error`].
//!
//! # Layout
//! - [`args`] — clap's raw command line.
//! - [`action`] — validated actions (finite numbers, duties in [0, 1], ...).
//! - [`error`] — [`error::CliError`] and the exit codes.
//! - [`daemon`] — the connection ([`pas_protocol::client::Client`]) and its error mapping.
//! - [`commands`] — the daemon commands: requests built from the protocol's types, output.
//! - [`output`] — human renderings of results.
//! - [`sigint`] — Ctrl-C as a flag for `train` and `watch`.
//! - [`experiment`] — `experiment`: the paper's experiments on the simulated stage
//!   ([`experiment::bench`], [`experiment::runs`], [`experiment::report`]).
//! - [`figure`] — line-chart figures (PNG/SVG) with an embedded font.
//! - [`plot`] — `plot`: draws an MCAP recording.
//!
//! # Example
//! ```
//! use clap::Parser;
//! use pas_cli::action::{validate, Action};
//! use pas_cli::args::Cli;
//!
//! let cli = Cli::try_parse_from(["pas-cli", "--json", "move", "10", "5", "--wait"]).unwrap();
//! let (global, action) = validate(cli).unwrap();
//! assert!(global.json);
//! assert!(matches!(action, Action::Move { target_um: [Some(_), Some(_)], wait: Some(_) }));
//! // A duty outside [0, 1] is a usage error (exit 2) before any connection is made.
//! let cli = Cli::try_parse_from(["pas-cli", "drive", "1.5", "0.5"]).unwrap();
//! assert_eq!(validate(cli).unwrap_err().exit_code(), 2);
//! ```

pub mod action;
pub mod args;
pub mod commands;
pub mod daemon;
pub mod error;
pub mod experiment;
pub mod figure;
pub mod output;
pub mod plot;
pub mod sigint;

use clap::Parser;
use error::{CliError, EXIT_OK};
use std::ffi::OsString;

/// Runs the CLI on `args` (including the program name) and returns the process exit code.
pub fn run<I, T>(args: I) -> i32
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    let cli = match args::Cli::try_parse_from(args) {
        Ok(cli) => cli,
        Err(e) => {
            use clap::error::ErrorKind;
            // Help and version go to stdout as clap renders them (exit 0); usage errors are
            // reduced to one line on stderr (exit 2), like every other error of the CLI.
            if matches!(
                e.kind(),
                ErrorKind::DisplayHelp
                    | ErrorKind::DisplayVersion
                    | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
            ) {
                let _ = e.print();
            } else {
                eprintln!("pas-cli: usage: {} (see --help)", clap_first_line(&e));
            }
            return e.exit_code();
        }
    };
    match action::validate(cli).and_then(|(global, action)| execute(&global, action)) {
        Ok(()) => EXIT_OK,
        Err(e) => {
            eprintln!("pas-cli: {e}");
            e.exit_code()
        }
    }
}

fn execute(global: &action::Global, action: action::Action) -> Result<(), CliError> {
    use action::Action;
    match action {
        Action::Plot {
            file,
            out,
            width,
            height,
        } => {
            let n = plot::plot_file(&file, &out, (width, height))?;
            if global.json {
                println!(
                    "{}",
                    serde_json::json!({"path": out.display().to_string(), "samples": n})
                );
            } else {
                println!("wrote {} ({n} samples)", out.display());
            }
            Ok(())
        }
        Action::Experiment { out, train_s, seed } => {
            let r = experiment::run(&out, train_s, seed, global.json)?;
            let results = out.join("results.md");
            if global.json {
                let circle: Vec<_> = r
                    .circle
                    .iter()
                    .map(|c| {
                        serde_json::json!({"mode": c.mode, "trained_s": c.trained_s,
                            "max_error_um": c.max_error_um, "rms_error_um": c.rms_error_um})
                    })
                    .collect();
                println!(
                    "{}",
                    serde_json::json!({"results": results.display().to_string(), "circle": circle})
                );
            } else {
                println!("wrote {} and its figures", results.display());
            }
            Ok(())
        }
        other => commands::run(global, other),
    }
}

/// The first meaningful line of a clap error, without clap's `error: ` prefix.
fn clap_first_line(e: &clap::Error) -> String {
    let rendered = e.render().to_string();
    let line = rendered
        .lines()
        .map(str::trim)
        .find(|l| !l.is_empty())
        .unwrap_or("invalid arguments");
    line.strip_prefix("error: ").unwrap_or(line).to_string()
}
