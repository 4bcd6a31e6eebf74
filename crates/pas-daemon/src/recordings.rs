//! The record directory as clients see it: `record_list`, `record_fetch` (one chunk per
//! request, see [`pas_protocol::recordings`]) and `record_delete`.
//!
//! - Only the directory's regular `.mcap` files with a name `record_start` could have given
//!   are visible; a client names a file, never a path ([`validate_file_name`]).
//! - The recording being written is listed (`recording: true`) but cannot be fetched or
//!   deleted (`busy`): its file changes at every flush. Stop it first.
//! - A fetch reads at most one chunk ([`MAX_FETCH_BYTES`]) with a positioned read on a
//!   blocking thread: the daemon holds no more than a chunk per request, whatever the size
//!   of the file.

use crate::server::ServerState;
use pas_protocol::recordings::{
    base64_encode, recording_file_name, RecordChunk, RecordDeleteParams, RecordDeleted,
    RecordFetchParams, RecordListResult, RecordingInfo, MAX_FETCH_BYTES,
};
use pas_protocol::{validate_file_name, ErrorBody, ErrorCode};
use std::path::{Path, PathBuf};
use std::time::UNIX_EPOCH;

fn io_error(what: &str, path: &Path, e: std::io::Error) -> ErrorBody {
    ErrorBody::new(ErrorCode::Io, format!("{what} {}: {e}", path.display()))
}

fn not_found(name: &str) -> ErrorBody {
    ErrorBody::new(
        ErrorCode::NotFound,
        format!("no recording `{name}` in the record directory (`record_list` lists them)"),
    )
}

/// The full path of the recording being written, if any.
fn open_path(state: &ServerState) -> Option<PathBuf> {
    state
        .recorder_shared
        .path
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .as_ref()
        .map(PathBuf::from)
}

/// The path of recording `name` (validated by the parameters' check), refused with `busy`
/// while it is being written.
fn closed_recording(state: &ServerState, name: &str, what: &str) -> Result<PathBuf, ErrorBody> {
    let file = recording_file_name(name);
    let path = state.record_dir.join(&file);
    if open_path(state).as_deref() == Some(path.as_path()) {
        return Err(ErrorBody::new(
            ErrorCode::Busy,
            format!("`{file}` is being recorded; `record_stop` it before you {what} it"),
        ));
    }
    Ok(path)
}

async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, ErrorBody> + Send + 'static,
) -> Result<T, ErrorBody> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| ErrorBody::new(ErrorCode::Internal, e.to_string()))?
}

/// `record_list`.
pub async fn list(state: &ServerState) -> Result<RecordListResult, ErrorBody> {
    let dir = state.record_dir.clone();
    let open = open_path(state);
    blocking(move || {
        let entries = match std::fs::read_dir(&dir) {
            Ok(e) => e,
            // Created by the first recording.
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Ok(RecordListResult {
                    recordings: Vec::new(),
                })
            }
            Err(e) => return Err(io_error("cannot list", &dir, e)),
        };
        let mut recordings = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|e| io_error("cannot list", &dir, e))?;
            let Ok(name) = entry.file_name().into_string() else {
                continue;
            };
            if !name.ends_with(".mcap") || validate_file_name(&name).is_err() {
                continue;
            }
            // Not following links: what is listed is what `record_fetch` opens.
            let Ok(meta) = std::fs::symlink_metadata(entry.path()) else {
                continue;
            };
            if !meta.is_file() {
                continue;
            }
            let modified_unix_s = meta
                .modified()
                .ok()
                .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
                .map_or(0.0, |d| d.as_secs_f64());
            recordings.push(RecordingInfo {
                recording: open.as_deref() == Some(entry.path().as_path()),
                name,
                size_bytes: meta.len(),
                modified_unix_s,
            });
        }
        recordings.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(RecordListResult { recordings })
    })
    .await
}

/// Opens a recording for reading: a regular file (no link), or `not_found`.
fn open_regular(path: &Path, file: &str) -> Result<std::fs::File, ErrorBody> {
    use std::os::unix::fs::OpenOptionsExt;
    let f = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NOFOLLOW)
        .open(path)
        .map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => not_found(file),
            _ if e.raw_os_error() == Some(libc::ELOOP) => not_found(file),
            _ => io_error("cannot open", path, e),
        })?;
    let meta = f.metadata().map_err(|e| io_error("cannot open", path, e))?;
    if !meta.is_file() {
        return Err(not_found(file));
    }
    Ok(f)
}

/// `record_fetch`: one chunk.
pub async fn fetch(state: &ServerState, p: RecordFetchParams) -> Result<RecordChunk, ErrorBody> {
    let path = closed_recording(state, &p.name, "fetch")?;
    let file = recording_file_name(&p.name);
    let max = p.max_bytes.unwrap_or(MAX_FETCH_BYTES).min(MAX_FETCH_BYTES) as u64;
    blocking(move || {
        use std::os::unix::fs::FileExt;
        let f = open_regular(&path, &file)?;
        let size_bytes = f
            .metadata()
            .map_err(|e| io_error("cannot read", &path, e))?
            .len();
        let want = size_bytes.saturating_sub(p.offset).min(max) as usize;
        let mut data = vec![0u8; want];
        let mut got = 0;
        while got < want {
            match f.read_at(&mut data[got..], p.offset + got as u64) {
                Ok(0) => break,
                Ok(n) => got += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(io_error("cannot read", &path, e)),
            }
        }
        data.truncate(got);
        Ok(RecordChunk {
            eof: p.offset + got as u64 >= size_bytes,
            name: file,
            offset: p.offset,
            size_bytes,
            data_b64: base64_encode(&data),
        })
    })
    .await
}

/// `record_delete`.
pub async fn delete(
    state: &ServerState,
    p: RecordDeleteParams,
) -> Result<RecordDeleted, ErrorBody> {
    let path = closed_recording(state, &p.name, "delete")?;
    let file = recording_file_name(&p.name);
    blocking(move || {
        let meta = match std::fs::symlink_metadata(&path) {
            Ok(m) if m.is_file() => m,
            Ok(_) => return Err(not_found(&file)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err(not_found(&file)),
            Err(e) => return Err(io_error("cannot delete", &path, e)),
        };
        std::fs::remove_file(&path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => not_found(&file),
            _ => io_error("cannot delete", &path, e),
        })?;
        Ok(RecordDeleted {
            name: file,
            size_bytes: meta.len(),
        })
    })
    .await
}
