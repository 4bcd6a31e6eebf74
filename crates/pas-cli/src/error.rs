//! The CLI's error type and its exit codes.
//!
//! | exit | meaning |
//! | --- | --- |
//! | 0 | success |
//! | 1 | the daemon refused or failed the command (its code and message), or a local operation failed (file I/O, plot) |
//! | 2 | usage error (clap's own errors exit 2 as well) |
//! | 3 | cannot connect to or authenticate with the daemon |
//! | 130 | interrupted by Ctrl-C (`track`, `calibrate`: the daemon confirmed the stop) |
//!
//! Every error prints as one line on stderr: `pas-cli: <detail>`.

use std::fmt;

/// Exit code: success.
pub const EXIT_OK: i32 = 0;
/// Exit code: the daemon refused or failed the command, or a local operation failed.
pub const EXIT_FAILED: i32 = 1;
/// Exit code: usage error.
pub const EXIT_USAGE: i32 = 2;
/// Exit code: cannot connect or authenticate.
pub const EXIT_CONNECT: i32 = 3;
/// Exit code: interrupted by Ctrl-C (128 + SIGINT, as a shell reports a killed process).
pub const EXIT_INTERRUPTED: i32 = 130;

/// Why a CLI run failed.
#[derive(Debug)]
pub enum CliError {
    /// Bad command line (exit 2).
    Usage(String),
    /// The daemon answered with an error (exit 1).
    Refused {
        /// The protocol's stable error code (`out_of_range`, `busy`, ...).
        code: String,
        /// The daemon's human message.
        message: String,
    },
    /// A local failure or a protocol violation (exit 1).
    Failed(anyhow::Error),
    /// Cannot connect or authenticate (exit 3).
    Connect(String),
    /// Ctrl-C stopped the command (exit 130).
    Interrupted(String),
}

impl CliError {
    /// The process exit code for this error.
    pub fn exit_code(&self) -> i32 {
        match self {
            CliError::Usage(_) => EXIT_USAGE,
            CliError::Refused { code, .. } if code == "unauthorized" => EXIT_CONNECT,
            CliError::Refused { .. } | CliError::Failed(_) => EXIT_FAILED,
            CliError::Connect(_) => EXIT_CONNECT,
            CliError::Interrupted(_) => EXIT_INTERRUPTED,
        }
    }
}

impl fmt::Display for CliError {
    /// One line, no trailing newline.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let one_line = |s: &str| s.replace(['\n', '\r'], " ");
        match self {
            CliError::Usage(m) => write!(f, "usage: {}", one_line(m)),
            CliError::Refused { code, message } => {
                write!(f, "daemon refused: {code}: {}", one_line(message))
            }
            CliError::Failed(e) => write!(f, "{}", one_line(&format!("{e:#}"))),
            CliError::Connect(m) => write!(f, "cannot connect: {}", one_line(m)),
            CliError::Interrupted(m) => write!(f, "interrupted: {}", one_line(m)),
        }
    }
}

impl From<anyhow::Error> for CliError {
    fn from(e: anyhow::Error) -> Self {
        CliError::Failed(e)
    }
}

impl From<std::io::Error> for CliError {
    fn from(e: std::io::Error) -> Self {
        CliError::Failed(e.into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exit_codes_and_one_line_messages() {
        let e = CliError::Refused {
            code: "out_of_range".into(),
            message: "x = 40 µm is outside\n0.5..18".into(),
        };
        assert_eq!(e.exit_code(), EXIT_FAILED);
        assert!(!e.to_string().contains('\n'));
        assert_eq!(CliError::Usage("x".into()).exit_code(), EXIT_USAGE);
        assert_eq!(CliError::Connect("x".into()).exit_code(), EXIT_CONNECT);
        let auth = CliError::Refused {
            code: "unauthorized".into(),
            message: "bad token".into(),
        };
        assert_eq!(auth.exit_code(), EXIT_CONNECT);
    }
}
