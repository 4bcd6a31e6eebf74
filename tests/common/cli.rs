//! Runs the real `pas-cli` binary: with a hang guard, stdout and stderr captured to files
//! (no pipe to fill), never reading `PAS_ADDR` from the environment.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// What one `pas-cli` run produced.
pub struct CliOut {
    /// Exit code (-1: killed by a signal).
    pub code: i32,
    /// What it wrote on stdout.
    pub stdout: String,
    /// What it wrote on stderr.
    pub stderr: String,
}

impl CliOut {
    /// stdout as exactly one JSON object (what `--json` prints).
    pub fn json(&self) -> serde_json::Value {
        let lines: Vec<&str> = self.stdout.lines().filter(|l| !l.is_empty()).collect();
        assert_eq!(
            lines.len(),
            1,
            "exactly one JSON object expected: {}",
            self.stdout
        );
        serde_json::from_str(lines[0]).unwrap_or_else(|e| panic!("{e}: {}", self.stdout))
    }

    /// The first line of stdout that is a JSON object (commands that print progress first).
    pub fn first_json(&self) -> serde_json::Value {
        let line = self.stdout.lines().find(|l| l.starts_with('{'));
        serde_json::from_str(line.unwrap_or("")).unwrap_or_else(|e| panic!("{e}: {}", self.stdout))
    }

    /// Exit `code` with one line on stderr, prefixed `pas-cli: `.
    pub fn assert_one_line_error(&self, code: i32) {
        assert_eq!(
            self.code, code,
            "stdout {} stderr {}",
            self.stdout, self.stderr
        );
        assert_eq!(
            self.stderr.trim_end().lines().count(),
            1,
            "one-line error expected: {:?}",
            self.stderr
        );
        assert!(self.stderr.starts_with("pas-cli: "), "{:?}", self.stderr);
    }
}

/// Runs `pas-cli` with `args` (plus `--addr` if given), killed after `timeout`.
pub fn cli(addr: Option<&str>, args: &[&str], timeout: Duration) -> CliOut {
    cli_limited(addr, args, timeout, None)
}

/// [`cli`] with the size of the files it writes limited to `file_size_limit` bytes, if given
/// ([`super::limit_file_size`]: a full disk, for this process only).
pub fn cli_limited(
    addr: Option<&str>,
    args: &[&str],
    timeout: Duration,
    file_size_limit: Option<u64>,
) -> CliOut {
    let dir = tempfile::tempdir().unwrap();
    let (so, se) = (dir.path().join("out"), dir.path().join("err"));
    let mut cmd = Command::new(super::cli_bin_path());
    if let Some(bytes) = file_size_limit {
        super::limit_file_size(&mut cmd, bytes);
    }
    if let Some(a) = addr {
        cmd.arg("--addr").arg(a);
    }
    let mut child = cmd
        .args(args)
        .env_remove("PAS_ADDR")
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&so).unwrap())
        .stderr(std::fs::File::create(&se).unwrap())
        .spawn()
        .expect("spawning pas-cli");
    let deadline = Instant::now() + timeout;
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "pas-cli {args:?} did not finish within {timeout:?}; stderr: {}",
                std::fs::read_to_string(&se).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    CliOut {
        code: status.code().unwrap_or(-1),
        stdout: std::fs::read_to_string(&so).unwrap(),
        stderr: std::fs::read_to_string(&se).unwrap(),
    }
}

/// Starts `pas-cli --addr ADDR ARGS` in the background with stdout and stderr into the files
/// `out` and `err` in `dir` (for tests that act on the process while it runs: a signal, a
/// fault injected meanwhile).
pub fn spawn_logged(addr: &str, args: &[&str], dir: &Path) -> Child {
    Command::new(super::cli_bin_path())
        .arg("--addr")
        .arg(addr)
        .args(args)
        .env_remove("PAS_ADDR")
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(dir.join("out")).unwrap())
        .stderr(std::fs::File::create(dir.join("err")).unwrap())
        .spawn()
        .expect("spawning pas-cli")
}
