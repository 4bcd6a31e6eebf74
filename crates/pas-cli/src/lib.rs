//! # pas-cli — the host command line
//!
//! One subcommand per user action on a running `pas-daemon` (status, move, drive, mode, servo,
//! stop, reset, track, scan, train, save, load, record, calibrate, identify, reference, param, watch),
//! plus two offline ones: `plot` (draws an MCAP recording) and `experiment` (runs the paper's
//! experiments on the simulated stage in simulated time and writes figures and `results.md`).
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
//! - [`identify`] — `identify`'s output: the result, its CSV and Bode figure.
//! - [`learn`] — `track ... --learn N | --learned`: learning a trajectory's correction.
//! - [`figure`] — line-chart figures (PNG/SVG) with an embedded font.
//! - [`plot`] — `plot`: draws an MCAP recording.
//! - [`param`] — `param list|get|set|save`: the daemon's runtime parameters.
//! - [`scan`] — `scan`: a raster scan and its per-line error table.
//! - [`record`] — `record list|fetch|delete` and `record stop --fetch`: recordings to this host.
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
//! assert!(matches!(action, Action::Move { target_um: [Some(_), Some(_)], wait: Some(_), .. }));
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
pub mod identify;
pub mod learn;
pub mod output;
pub mod param;
pub mod plot;
pub mod record;
pub mod scan;
pub mod sigint;
pub mod wave;

use clap::Parser;
use error::{CliError, EXIT_OK};
use std::ffi::OsString;

/// Runs the CLI on `args` (including the program name) and returns the process exit code.
pub fn run<I, T>(args: I) -> i32
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    let args: Vec<OsString> = args.into_iter().map(Into::into).collect();
    let cli = match args::Cli::try_parse_from(&args) {
        Ok(cli) => cli,
        Err(e) => {
            // Help and version go to stdout (exit 0); a usage error goes to stderr whole, as
            // clap renders it: the missing argument's name, the valid values, a suggestion
            // for a misspelt command, the usage line (exit 2).
            if !e.use_stderr() {
                let _ = e.print();
                return e.exit_code();
            }
            let text = usage_text(&e);
            eprint!("{text}");
            if wants_json(&args) {
                print_error_json(&CliError::Usage(clap_summary(&text)));
            }
            return e.exit_code();
        }
    };
    let json = cli.json;
    match action::validate(cli).and_then(|(global, action)| execute(&global, action)) {
        Ok(()) => EXIT_OK,
        Err(e) => {
            eprintln!("pas-cli: {e}");
            if json {
                print_error_json(&e);
            }
            e.exit_code()
        }
    }
}

/// Whether `--json` is among the arguments (before a `--`): clap refused the line, so its
/// parse is not there to ask.
fn wants_json(args: &[OsString]) -> bool {
    args.iter()
        .skip(1)
        .take_while(|a| *a != "--")
        .any(|a| a == "--json")
}

/// A failure as `--json` reports it on stdout (beside the line on stderr).
fn print_error_json(e: &CliError) {
    println!("{}", e.json());
}

/// clap's error line (`error: ...`) without its prefix, for the JSON object's message.
fn clap_summary(text: &str) -> String {
    let first = text.lines().next().unwrap_or_default();
    first.strip_prefix("error: ").unwrap_or(first).to_string()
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
            let drawn = plot::plot_file(&file, &out, (width, height))?;
            if global.json {
                println!("{}", drawn.json(&out));
            } else {
                println!("{}", drawn.line(&out));
            }
            Ok(())
        }
        Action::Experiment {
            out,
            train_s,
            seed,
            compare,
        } => {
            let r = experiment::run(&out, train_s, seed, compare, global.json)?;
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

/// A usage error as the CLI prints it: clap's whole message, plain text.
fn usage_text(e: &clap::Error) -> String {
    e.render().to_string()
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    /// What the CLI prints for a usage error: clap's whole message.
    fn usage_error(args: &[&str]) -> String {
        let e = super::args::Cli::try_parse_from(
            std::iter::once("pas-cli").chain(args.iter().copied()),
        )
        .expect_err("a usage error");
        assert_eq!(e.exit_code(), super::error::EXIT_USAGE, "{args:?}");
        super::usage_text(&e)
    }

    #[test]
    fn usage_errors_name_the_argument_the_values_and_a_suggestion() {
        let servo = usage_error(&["servo"]);
        assert!(servo.contains("<STATE>"), "{servo}");
        assert!(servo.contains("Usage: pas-cli servo"), "{servo}");
        let mode = usage_error(&["mode", "pid"]);
        assert!(mode.contains("pi-lffc") && mode.contains("pi-nn"), "{mode}");
        let axis = usage_error(&["train", "--axis", "z"]);
        assert!(axis.contains("both"), "{axis}");
        let addr = usage_error(&["--addr", "127.0.0.1", "status"]);
        assert!(
            addr.contains("has no port") && addr.contains("HOST:PORT"),
            "{addr}"
        );
        let port = usage_error(&["--addr", "localhost:99999", "status"]);
        assert!(port.contains("not a port"), "{port}");
        for good in ["127.0.0.1:7700", "[::1]:7700", "stage.lab:7700"] {
            assert_eq!(super::args::parse_addr(good).as_deref(), Ok(good));
        }
        assert!(super::args::parse_addr("::1:7700").is_err());
        let typo = usage_error(&["moev"]);
        assert!(typo.contains("'move'"), "{typo}");
        // A negative number is a value, which the CLI then checks (not an unknown option).
        let negative = super::args::Cli::try_parse_from(["pas-cli", "train", "--seconds", "-5"])
            .map(|cli| super::action::validate(cli).map(|_| ()));
        match negative {
            Ok(Err(e)) => assert!(e.to_string().contains("--seconds must be > 0"), "{e}"),
            other => panic!("{other:?}"),
        }
    }
}
