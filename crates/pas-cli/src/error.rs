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
//! Every error prints as one line on stderr: `pas-cli: <detail>`, in the CLI's words: a
//! refusal names the `pas-cli` command that gets past it (`run \`pas-cli reset\``), a fault
//! that ends an activity says so with the way back. With `--json` the same error is also
//! printed on stdout as one object, `{"ok": false, "error": {"code", "message", "exit"}}`
//! ([`CliError::json`]), so a script learns the code without parsing stderr.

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
    /// The stage faulted while the command's activity ran (exit 1): nothing was refused, the
    /// servo is off and the fault latched.
    Faulted {
        /// What was running (`the trajectory`, `the training`, ...).
        during: String,
        /// The daemon's description of the fault.
        message: String,
    },
    /// The command ran but did not reach its goal (exit 1): a waiting `move` not on target in
    /// time. `--json` prints its result inside the error object (`"result"`).
    Unmet {
        /// The stable code (`not_settled`).
        code: &'static str,
        /// What was not reached.
        message: String,
        /// The command's result as far as it got.
        result: serde_json::Value,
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
            CliError::Refused { .. }
            | CliError::Faulted { .. }
            | CliError::Unmet { .. }
            | CliError::Failed(_) => EXIT_FAILED,
            CliError::Connect(_) => EXIT_CONNECT,
            CliError::Interrupted(_) => EXIT_INTERRUPTED,
        }
    }

    /// The stable code of this error: the daemon's protocol code for a refusal, else one of
    /// `usage`, `fault`, `failed`, `connect`, `interrupted`.
    pub fn code(&self) -> &str {
        match self {
            CliError::Usage(_) => "usage",
            CliError::Refused { code, .. } => code,
            CliError::Faulted { .. } => "fault",
            CliError::Unmet { code, .. } => code,
            CliError::Failed(_) => "failed",
            CliError::Connect(_) => "connect",
            CliError::Interrupted(_) => "interrupted",
        }
    }

    /// The error as `--json` prints it on stdout: `{"ok": false, "error": {"code", "message",
    /// "exit"}}`, the message the same line stderr gets; an [`CliError::Unmet`] adds the
    /// command's `"result"`.
    pub fn json(&self) -> serde_json::Value {
        let mut v = serde_json::json!({
            "ok": false,
            "error": {"code": self.code(), "message": self.to_string(), "exit": self.exit_code()},
        });
        if let CliError::Unmet { result, .. } = self {
            v["result"] = result.clone();
        }
        v
    }
}

/// What gets past a refusal with `code`, in `pas-cli` commands (`None`: the message says it).
pub fn recovery(code: &str) -> Option<&'static str> {
    Some(match code {
        "fault" => "run `pas-cli reset` to clear the fault, then `pas-cli servo on`",
        "not_trained" => "run `pas-cli train` (or `pas-cli load FILE`) first",
        "unauthorized" => "pass the daemon's token with `--token-file FILE`",
        "shutting_down" => "the daemon is stopping; start it again",
        _ => return None,
    })
}

impl fmt::Display for CliError {
    /// One line, no trailing newline.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let one_line = |s: &str| s.replace(['\n', '\r'], " ");
        match self {
            CliError::Usage(m) => write!(f, "usage: {}", one_line(m)),
            CliError::Refused { code, message } => {
                write!(f, "refused ({code}): {}", one_line(message))?;
                match recovery(code) {
                    Some(r) => write!(f, "; {r}"),
                    None => Ok(()),
                }
            }
            CliError::Faulted { during, message } => {
                // The daemon's message may already say where (`fault latched during the
                // trajectory: ...`); say it once.
                let prefix = format!("fault latched during {during}: ");
                let what = message.strip_prefix(&prefix).unwrap_or(message);
                write!(
                    f,
                    "the stage faulted during {during}: {}; the servo is off; {}",
                    one_line(what),
                    recovery("fault").expect("fault has a recovery")
                )
            }
            CliError::Unmet { message, .. } => write!(f, "{}", one_line(message)),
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

    #[test]
    fn refusals_name_the_cli_command_that_gets_past_them() {
        let fault = CliError::Refused {
            code: "fault".into(),
            message: "fault latched (encoder_overspeed); a reset clears it".into(),
        };
        let line = fault.to_string();
        assert!(line.starts_with("refused (fault): fault latched"), "{line}");
        assert!(line.contains("run `pas-cli reset`"), "{line}");
        let untrained = CliError::Refused {
            code: "not_trained".into(),
            message: "nothing to save: the compensator is untrained".into(),
        };
        assert!(
            untrained.to_string().contains("`pas-cli train`"),
            "{untrained}"
        );
        let during = CliError::Faulted {
            during: "the trajectory".into(),
            message: "fault latched during the trajectory: encoder_overspeed".into(),
        };
        let line = during.to_string();
        assert!(!line.contains("refused"), "{line}");
        assert!(
            line.starts_with("the stage faulted during the trajectory: encoder_overspeed;"),
            "{line}"
        );
        assert!(line.contains("`pas-cli reset`"), "{line}");
        assert_eq!(during.exit_code(), EXIT_FAILED);
    }

    #[test]
    fn json_errors_carry_code_message_and_exit() {
        let e = CliError::Refused {
            code: "out_of_range".into(),
            message: "x = 40 µm is outside 0.5..18".into(),
        };
        let v = e.json();
        assert_eq!(v["ok"], false);
        assert_eq!(v["error"]["code"], "out_of_range");
        assert_eq!(v["error"]["exit"], 1);
        assert_eq!(v["error"]["message"], e.to_string());
        assert_eq!(CliError::Usage("x".into()).json()["error"]["code"], "usage");
        assert_eq!(CliError::Connect("x".into()).json()["error"]["exit"], 3);
    }
}
