//! `pas-daemon` entry point: parse the flags, build the configuration, run.
//!
//! Exit codes: 0 clean stop (SIGINT/SIGTERM), 1 runtime failure, 2 bad command line or
//! configuration (including a weights file that does not validate).

use clap::Parser;
use pas_daemon::config::{Args, DaemonConfig};
use pas_daemon::daemon::{self, ConfigError};
use std::process::ExitCode;

fn main() -> ExitCode {
    let args = Args::parse();
    let cfg = match DaemonConfig::from_args(&args) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("pas-daemon: {e:#}");
            return ExitCode::from(2);
        }
    };
    if args.print_config {
        print!("{}", cfg.to_toml());
        return ExitCode::SUCCESS;
    }
    match daemon::run(cfg) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("pas-daemon: {e:#}");
            if e.downcast_ref::<ConfigError>().is_some() {
                ExitCode::from(2)
            } else {
                ExitCode::from(1)
            }
        }
    }
}
