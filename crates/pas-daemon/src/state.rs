//! The daemon's state directory: where `save` persists the weights, written atomically so a
//! crash or power loss leaves either the old file or the new one, never a torn one.
//!
//! The sequence is the classic one: write a temporary file in the same directory, `fsync`
//! it, `rename` it over the target (atomic within a file system), `fsync` the directory so
//! the rename itself is durable. The temporary is `tempfile`'s `NamedTempFile` (created
//! exclusively with a random name, so two saves at once never share one, and removed if the
//! write fails); `persist` is the rename. A process killed in between leaves its temporary:
//! [`remove_stale_temporaries`] clears those at daemon start.

use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// File name of the saved weights inside the state directory.
pub const WEIGHTS_FILE: &str = "weights.json";

/// Writes `bytes` to `dir/name` atomically; creates `dir` if needed. Returns the full path.
pub fn write_atomic(dir: &Path, name: &str, bytes: &[u8]) -> io::Result<PathBuf> {
    fs::create_dir_all(dir)?;
    let target = dir.join(name);
    write_file_atomic(&target, bytes)?;
    Ok(target)
}

/// Writes `bytes` to `path` atomically (the sequence above). The directory must exist.
pub fn write_file_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let name = path
        .file_name()
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "path has no file name"))?
        .to_string_lossy();
    let mut tmp = tempfile::Builder::new()
        .prefix(&format!(".{name}.tmp."))
        .tempfile_in(dir)?;
    tmp.write_all(bytes)?;
    tmp.as_file().sync_all()?;
    tmp.persist(path).map_err(|e| e.error)?;
    File::open(dir)?.sync_all()
}

/// Removes what interrupted saves left in `dir`: the temporaries of [`write_file_atomic`]
/// for `name` (`.{name}.tmp.*`; a process killed between creating and renaming one leaves it
/// behind). Returns how many were removed; a missing `dir` is none. Run at daemon start, when
/// no save of this daemon can be in progress.
pub fn remove_stale_temporaries(dir: &Path, name: &str) -> io::Result<usize> {
    let prefix = format!(".{name}.tmp.");
    let entries = match fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(e),
    };
    let mut removed = 0;
    for entry in entries {
        let entry = entry?;
        let stale = entry
            .file_name()
            .to_str()
            .is_some_and(|n| n.starts_with(&prefix))
            && entry.file_type()?.is_file();
        if stale {
            fs::remove_file(entry.path())?;
            removed += 1;
        }
    }
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stale_temporaries_of_interrupted_saves_are_removed() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(
            remove_stale_temporaries(&dir.path().join("missing"), WEIGHTS_FILE).unwrap(),
            0
        );
        for n in [
            ".weights.json.tmp.a1B2c3",
            ".weights.json.tmp.zz",
            "weights.json",
            "keep.tmp.x",
        ] {
            fs::write(dir.path().join(n), "x").unwrap();
        }
        // A real temporary of an interrupted write (created, never persisted).
        let (_, tmp) = tempfile::Builder::new()
            .prefix(&format!(".{WEIGHTS_FILE}.tmp."))
            .tempfile_in(dir.path())
            .unwrap()
            .keep()
            .unwrap();
        assert_eq!(
            remove_stale_temporaries(dir.path(), WEIGHTS_FILE).unwrap(),
            3
        );
        assert!(!tmp.exists());
        let mut left: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        left.sort();
        assert_eq!(left, ["keep.tmp.x", "weights.json"]);
    }

    #[test]
    fn a_file_path_in_a_missing_directory_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        assert!(write_file_atomic(&dir.path().join("no/such/w.json"), b"x").is_err());
        let p = dir.path().join("w.json");
        fs::write(&p, "old").unwrap();
        write_file_atomic(&p, b"new").unwrap();
        assert_eq!(fs::read_to_string(&p).unwrap(), "new");
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn replaces_the_file_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let sub = dir.path().join("state");
        let p = write_atomic(&sub, "w.json", b"one").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"one");
        write_atomic(&sub, "w.json", b"two").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"two");
        let names: Vec<_> = fs::read_dir(&sub)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("w.json")]);
    }

    /// Regression: the temporary file was named after the process only, so two saves at
    /// once shared it: one renamed the other's half-written file or failed on a vanished one.
    #[test]
    fn concurrent_writes_each_succeed_whole() {
        let dir = tempfile::tempdir().unwrap();
        let sub = dir.path().join("state");
        let contents: Vec<Vec<u8>> = (0..4u8).map(|k| vec![b'a' + k; 64 * 1024]).collect();
        std::thread::scope(|s| {
            for c in &contents {
                let sub = &sub;
                s.spawn(move || {
                    for _ in 0..25 {
                        write_atomic(sub, "w.json", c).expect("every save succeeds");
                    }
                });
            }
        });
        let last = fs::read(sub.join("w.json")).unwrap();
        assert!(contents.contains(&last), "a torn file");
        assert_eq!(
            fs::read_dir(&sub).unwrap().count(),
            1,
            "a temporary was left"
        );
    }

    #[test]
    fn failure_is_reported() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("plain");
        fs::write(&file, b"x").unwrap();
        // A file where the directory should be.
        assert!(write_atomic(&file, "w.json", b"one").is_err());
    }
}
