//! `record list`, `record fetch NAME [-o FILE]`, `record delete NAME` and `record stop
//! --fetch`: the daemon's recordings brought to this host.
//!
//! A fetch writes into a temporary file beside the output (`.NAME.part`), chunk by chunk as
//! the daemon sends them (so memory stays at one chunk whatever the recording's size), and
//! renames it into place only once the whole file arrived: an interrupted fetch never leaves
//! a truncated recording under the real name. An existing output file is not overwritten
//! unless `--force` is given. A write that fails here (a full disk) is reported as this
//! host's, naming the file ([`PartFile`]), not as a connection error.

use crate::action::Global;
use crate::daemon::Daemon;
use crate::error::CliError;
use anyhow::{anyhow, Context};
use pas_protocol::recordings::recording_file_name;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// What a `record` subcommand beyond start/stop asks.
#[derive(Debug, Clone, PartialEq)]
pub enum RecordAction {
    /// `record list`.
    List,
    /// `record fetch NAME`.
    Fetch {
        /// The recording's name on the daemon.
        name: String,
        /// Where to write it (default: its name in the current directory).
        out: Option<PathBuf>,
        /// Replace an existing output file.
        force: bool,
    },
    /// `record delete NAME`.
    Delete {
        /// The recording's name on the daemon.
        name: String,
    },
    /// `record stop --fetch`.
    StopAndFetch {
        /// Where to write it (default: its name in the current directory).
        out: Option<PathBuf>,
        /// Replace an existing output file.
        force: bool,
    },
}

/// What `record fetch` prints with `--json`.
#[derive(Debug, Serialize)]
struct Fetched {
    name: String,
    path: String,
    size_bytes: u64,
}

/// `record stop --fetch` with `--json`: the stop's result and the fetch's.
#[derive(Debug, Serialize)]
struct StoppedAndFetched {
    stopped: pas_protocol::RecordResult,
    fetched: Fetched,
}

/// Runs a [`RecordAction`].
pub fn run(d: &mut Daemon, global: &Global, action: RecordAction) -> Result<(), CliError> {
    match action {
        RecordAction::List => {
            let r = d.with(|c| c.record_list())?;
            if global.json {
                println!("{}", serde_json::to_string(&r).expect("serializes"));
            } else if r.recordings.is_empty() {
                println!("no recordings");
            } else {
                for rec in &r.recordings {
                    println!(
                        "{:>12} bytes  {}{}",
                        rec.size_bytes,
                        rec.name,
                        if rec.recording { "  (recording)" } else { "" }
                    );
                }
            }
        }
        RecordAction::Fetch { name, out, force } => {
            let f = fetch(d, &name, out, force)?;
            print_fetched(global, &f);
        }
        RecordAction::Delete { name } => {
            let r = d.with(|c| c.record_delete(&name))?;
            if global.json {
                println!("{}", serde_json::to_string(&r).expect("serializes"));
            } else {
                println!("deleted {} ({} bytes)", r.name, r.size_bytes);
            }
        }
        RecordAction::StopAndFetch { out, force } => {
            let stopped = d.with(|c| c.record_stop())?;
            let name = Path::new(&stopped.path)
                .file_name()
                .and_then(|n| n.to_str())
                .ok_or_else(|| anyhow!("the daemon returned no file name: {}", stopped.path))?
                .to_string();
            let fetched = fetch(d, &name, out, force)?;
            if global.json {
                let both = StoppedAndFetched { stopped, fetched };
                println!("{}", serde_json::to_string(&both).expect("serializes"));
            } else {
                println!(
                    "recorded {} samples ({} dropped)",
                    stopped.samples_written, stopped.dropped_samples
                );
                print_fetched(global, &fetched);
            }
        }
    }
    Ok(())
}

fn print_fetched(global: &Global, f: &Fetched) {
    if global.json {
        println!("{}", serde_json::to_string(f).expect("serializes"));
    } else {
        println!("fetched {} ({} bytes) to {}", f.name, f.size_bytes, f.path);
    }
}

/// The temporary file of a fetch, remembering its own write error: the client reports every
/// I/O error as the connection's, and a full disk on this host is not the daemon's.
struct PartFile {
    file: std::fs::File,
    error: Option<std::io::Error>,
}

impl std::io::Write for PartFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        std::io::Write::write(&mut self.file, buf).inspect_err(|e| {
            self.error = Some(std::io::Error::new(e.kind(), e.to_string()));
        })
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::Write::flush(&mut self.file).inspect_err(|e| {
            self.error = Some(std::io::Error::new(e.kind(), e.to_string()));
        })
    }
}

/// Fetches `name` into `out` (default: the file name in the current directory).
fn fetch(
    d: &mut Daemon,
    name: &str,
    out: Option<PathBuf>,
    force: bool,
) -> Result<Fetched, CliError> {
    let file = recording_file_name(name);
    let out = out.unwrap_or_else(|| PathBuf::from(&file));
    if out.exists() && !force {
        return Err(CliError::Usage(format!(
            "{} exists; give another -o FILE or --force to replace it",
            out.display()
        )));
    }
    let dir = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let base = out
        .file_name()
        .ok_or_else(|| CliError::Usage(format!("-o {} names no file", out.display())))?;
    let part = dir.join(format!(".{}.part", base.to_string_lossy()));
    let mut w = PartFile {
        file: std::fs::File::create(&part)
            .with_context(|| format!("cannot write {}", part.display()))
            .map_err(CliError::Failed)?,
        error: None,
    };
    let fetched = d
        .with(|c| c.record_fetch_to(&file, &mut w))
        .map_err(|e| match w.error.take() {
            Some(local) => CliError::Failed(anyhow!(
                "cannot write {}: {local}; {} was not written",
                part.display(),
                out.display()
            )),
            None => e,
        });
    let done = fetched.and_then(|size| {
        w.file
            .sync_all()
            .with_context(|| format!("cannot write {}", part.display()))
            .map_err(CliError::Failed)?;
        std::fs::rename(&part, &out)
            .with_context(|| format!("cannot move {} to {}", part.display(), out.display()))
            .map_err(CliError::Failed)?;
        Ok(size)
    });
    let size_bytes = match done {
        Ok(size) => size,
        Err(e) => {
            let _ = std::fs::remove_file(&part);
            return Err(e);
        }
    };
    Ok(Fetched {
        name: file,
        path: out.display().to_string(),
        size_bytes,
    })
}
