//! The file under the recorder's MCAP writer: it keeps everything written since the last
//! commit in memory and puts it on disk in one piece at each commit (the writer's `flush`,
//! which ends the current chunk), followed by a provisional end of file — a `DataEnd` and a
//! `Footer` without summary, and the closing magic — that the next commit overwrites.
//!
//! So the file on disk is at every moment a complete MCAP file ending at a chunk boundary:
//! after a SIGKILL, the standard readers (the Python package's default
//! `make_reader(f).iter_messages()`, which needs a footer, or the Rust crate) read every
//! message up to the last commit. The mcap writer never sees an I/O error while it writes
//! (its chunk bookkeeping stays consistent, so dropping it cannot panic); the errors come out
//! of [`ChunkFile::flush`], and after one the file is cut back to the last commit, given its
//! provisional end again if the disk has room for it, and every later write is discarded.
//!
//! The disk side is a [`Sink`], so tests can inject a full disk.

use std::io::{self, Seek, SeekFrom, Write};

/// Where committed bytes go: positioned writes, truncation, sync (a `File`, or a test double).
pub trait Sink: Send {
    /// Writes all of `data` at `offset`.
    fn write_all_at(&mut self, data: &[u8], offset: u64) -> io::Result<()>;
    /// Truncates (or extends) to `len` bytes.
    fn set_len(&mut self, len: u64) -> io::Result<()>;
    /// Flushes to stable storage.
    fn sync(&mut self) -> io::Result<()>;
}

impl Sink for std::fs::File {
    fn write_all_at(&mut self, data: &[u8], offset: u64) -> io::Result<()> {
        std::os::unix::fs::FileExt::write_all_at(self, data, offset)
    }
    fn set_len(&mut self, len: u64) -> io::Result<()> {
        std::fs::File::set_len(self, len)
    }
    fn sync(&mut self) -> io::Result<()> {
        self.sync_all()
    }
}

impl<S: Sink + ?Sized> Sink for Box<S> {
    fn write_all_at(&mut self, data: &[u8], offset: u64) -> io::Result<()> {
        (**self).write_all_at(data, offset)
    }
    fn set_len(&mut self, len: u64) -> io::Result<()> {
        (**self).set_len(len)
    }
    fn sync(&mut self) -> io::Result<()> {
        (**self).sync()
    }
}

/// `DataEnd` (CRC 0: not computed), `Footer` (no summary), magic: a complete end of file.
const PROVISIONAL_END: [u8; 50] = {
    let mut b = [0u8; 50];
    b[0] = 0x0F; // DataEnd
    b[1] = 4; // record length (u64 LE), then the u32 CRC = 0
    b[13] = 0x02; // Footer
    b[14] = 20; // record length, then summary_start, summary_offset_start (u64) and CRC (u32) = 0
    let magic = *b"\x89MCAP0\r\n";
    let mut i = 0;
    while i < 8 {
        b[42 + i] = magic[i];
        i += 1;
    }
    b
};

/// See the module documentation.
pub struct ChunkFile<S: Sink> {
    sink: S,
    /// Bytes of the file that are on disk (the provisional end follows them).
    committed: u64,
    /// Bytes written since, at `committed..`.
    pending: Vec<u8>,
    /// Write position (absolute).
    pos: u64,
    /// Set by the first failed commit; later writes are discarded.
    failed: Option<io::ErrorKind>,
}

impl<S: Sink> ChunkFile<S> {
    /// A file over `sink`, which must be empty.
    pub fn new(sink: S) -> ChunkFile<S> {
        ChunkFile {
            sink,
            committed: 0,
            pending: Vec::with_capacity(1 << 20),
            pos: 0,
            failed: None,
        }
    }

    /// Bytes on disk, provisional end excluded.
    pub fn committed(&self) -> u64 {
        self.committed
    }

    /// Whether a commit failed (the recording must end).
    pub fn failed(&self) -> bool {
        self.failed.is_some()
    }

    fn end(&self) -> u64 {
        self.committed + self.pending.len() as u64
    }

    /// Puts the pending bytes and the provisional end on disk in one write.
    fn commit(&mut self) -> io::Result<()> {
        if let Some(kind) = self.failed {
            return Err(io::Error::new(
                kind,
                "an earlier write to the recording failed",
            ));
        }
        if self.pending.is_empty() {
            return Ok(());
        }
        let n = self.pending.len();
        self.pending.extend_from_slice(&PROVISIONAL_END);
        let r = self.sink.write_all_at(&self.pending, self.committed);
        self.pending.truncate(n);
        match r {
            Ok(()) => {
                self.committed += n as u64;
                self.pending.clear();
                Ok(())
            }
            Err(e) => {
                self.failed = Some(e.kind());
                self.pending = Vec::new();
                // What was torn off is given up; the file keeps its last complete state
                // (a short write may have overwritten part of the old provisional end).
                let _ = self.sink.set_len(self.committed);
                if self
                    .sink
                    .write_all_at(&PROVISIONAL_END, self.committed)
                    .is_err()
                {
                    let _ = self.sink.set_len(self.committed);
                }
                Err(e)
            }
        }
    }

    /// Ends the file after a finished MCAP (its real footer is the last thing written):
    /// commits, drops the provisional end and syncs. Returns the sink.
    pub fn finish(mut self) -> io::Result<S> {
        self.commit()?;
        self.sink.set_len(self.committed)?;
        self.sink.sync()?;
        Ok(self.sink)
    }
}

impl<S: Sink> Write for ChunkFile<S> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        if self.failed.is_some() {
            // Never an error to the mcap writer (see the module documentation).
            self.pos += buf.len() as u64;
            return Ok(buf.len());
        }
        if self.pos < self.committed {
            // The mcap writer only seeks back inside the chunk it is writing, which is never
            // committed; should it ever, the bytes go straight to disk.
            let on_disk = ((self.committed - self.pos) as usize).min(buf.len());
            if let Err(e) = self.sink.write_all_at(&buf[..on_disk], self.pos) {
                self.failed = Some(e.kind());
            }
            self.pos += on_disk as u64;
            return Ok(on_disk);
        }
        let at = (self.pos - self.committed) as usize;
        if at > self.pending.len() {
            self.pending.resize(at, 0);
        }
        let overlap = (self.pending.len() - at).min(buf.len());
        self.pending[at..at + overlap].copy_from_slice(&buf[..overlap]);
        self.pending.extend_from_slice(&buf[overlap..]);
        self.pos += buf.len() as u64;
        Ok(buf.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        self.commit()
    }
}

impl<S: Sink> Seek for ChunkFile<S> {
    fn seek(&mut self, to: SeekFrom) -> io::Result<u64> {
        let base = match to {
            SeekFrom::Start(p) => {
                self.pos = p;
                return Ok(p);
            }
            SeekFrom::End(d) => (self.end(), d),
            SeekFrom::Current(d) => (self.pos, d),
        };
        let p = base
            .0
            .checked_add_signed(base.1)
            .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "seek out of range"))?;
        self.pos = p;
        Ok(p)
    }
}

#[cfg(test)]
pub mod tests {
    use super::*;
    use std::sync::atomic::{AtomicI64, Ordering};
    use std::sync::Arc;

    /// A file on a disk with `space` bytes free (shared, so a test can free space): writes
    /// beyond it fail with "no space" after writing what fits, like a full filesystem.
    pub struct TinyDisk {
        /// The real file.
        pub file: std::fs::File,
        /// Bytes the disk may still take.
        pub space: Arc<AtomicI64>,
    }

    impl Sink for TinyDisk {
        fn write_all_at(&mut self, data: &[u8], offset: u64) -> io::Result<()> {
            let len = self.file.metadata()?.len();
            let end = offset + data.len() as u64;
            let grow = end.saturating_sub(len) as i64;
            let left = self.space.load(Ordering::SeqCst);
            if grow > left {
                let fits = (len.saturating_sub(offset) as i64 + left.max(0)) as usize;
                std::os::unix::fs::FileExt::write_all_at(&self.file, &data[..fits], offset)?;
                self.space.fetch_sub(left.max(0), Ordering::SeqCst);
                return Err(io::Error::from_raw_os_error(libc::ENOSPC));
            }
            std::os::unix::fs::FileExt::write_all_at(&self.file, data, offset)?;
            self.space.fetch_sub(grow, Ordering::SeqCst);
            Ok(())
        }
        fn set_len(&mut self, len: u64) -> io::Result<()> {
            let old = self.file.metadata()?.len();
            self.file.set_len(len)?;
            self.space
                .fetch_add(old as i64 - len as i64, Ordering::SeqCst);
            Ok(())
        }
        fn sync(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn the_provisional_end_is_a_data_end_a_footer_and_the_magic() {
        let end = &PROVISIONAL_END;
        assert_eq!(end[0], 0x0F);
        assert_eq!(u64::from_le_bytes(end[1..9].try_into().unwrap()), 4);
        assert_eq!(end[13], 0x02);
        assert_eq!(u64::from_le_bytes(end[14..22].try_into().unwrap()), 20);
        assert!(end[22..42].iter().all(|&b| b == 0));
        assert_eq!(&end[42..], b"\x89MCAP0\r\n");
    }

    #[test]
    fn writes_reach_the_disk_only_at_commits_with_a_provisional_end() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f");
        let mut f = ChunkFile::new(std::fs::File::create(&path).unwrap());
        f.write_all(b"hello world").unwrap();
        f.seek(SeekFrom::Start(6)).unwrap();
        f.write_all(b"W").unwrap();
        assert_eq!(f.seek(SeekFrom::End(0)).unwrap(), 11);
        assert_eq!(std::fs::read(&path).unwrap(), b"");
        f.flush().unwrap();
        let mut want = b"hello World".to_vec();
        want.extend_from_slice(&PROVISIONAL_END);
        assert_eq!(std::fs::read(&path).unwrap(), want);
        f.write_all(b"!").unwrap();
        f.flush().unwrap();
        want.truncate(11);
        want.push(b'!');
        want.extend_from_slice(&PROVISIONAL_END);
        assert_eq!(std::fs::read(&path).unwrap(), want);
        f.write_all(b"?").unwrap();
        f.finish().unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"hello World!?");
    }

    #[test]
    fn a_failed_commit_leaves_the_last_complete_state() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f");
        let space = Arc::new(AtomicI64::new(100));
        let mut f = ChunkFile::new(TinyDisk {
            file: std::fs::File::create(&path).unwrap(),
            space: space.clone(),
        });
        f.write_all(&[1u8; 20]).unwrap();
        f.flush().unwrap();
        f.write_all(&[2u8; 200]).unwrap();
        assert_eq!(f.flush().unwrap_err().raw_os_error(), Some(libc::ENOSPC));
        assert!(f.failed());
        let mut want = vec![1u8; 20];
        want.extend_from_slice(&PROVISIONAL_END);
        assert_eq!(std::fs::read(&path).unwrap(), want);
        // Later writes are swallowed, flushes keep failing, nothing changes on disk.
        f.write_all(&[3u8; 10]).unwrap();
        assert!(f.flush().is_err());
        assert_eq!(std::fs::read(&path).unwrap(), want);
    }
}
