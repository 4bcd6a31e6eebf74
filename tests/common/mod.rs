//! Shared helpers of the end-to-end tests: start the real `pas-daemon` binary on a free
//! loopback port with the simulated stage in a scratch directory, talk raw NDJSON to it,
//! stop it with a signal. Every wait is bounded in time.
//!
//! The binary is found next to the test executable (`target/<profile>/`); [`daemon_path`]
//! builds it once per test process with `cargo build -p pas-daemon`, because depending on the
//! crate as a library does not build its binary.
#![allow(dead_code)]

pub mod cli;
pub mod python;
pub mod recording;
pub mod sim;

use serde_json::Value;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// Longest time any helper waits for the daemon.
pub const WAIT: Duration = Duration::from_secs(20);

/// `target/<profile>/`, from `target/<profile>/deps/<this test>`.
fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    exe.parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps/<test>")
        .to_path_buf()
}

/// Path of the `pas-daemon` binary, built once per test process.
pub fn daemon_path() -> &'static PathBuf {
    static BUILT: OnceLock<PathBuf> = OnceLock::new();
    BUILT.get_or_init(|| built_bin("pas-daemon"))
}

/// Path of the `pas-cli` binary, built once per test process.
pub fn cli_bin_path() -> &'static PathBuf {
    static BUILT: OnceLock<PathBuf> = OnceLock::new();
    BUILT.get_or_init(|| built_bin("pas-cli"))
}

/// `target/<profile>/<name>`, built with `cargo build -p <name>` unless it is newer than
/// this test executable.
fn built_bin(name: &str) -> PathBuf {
    let dir = bin_dir();
    let bin = dir.join(name);
    // Built in the same cargo invocation as this test (as `cargo test --workspace` does):
    // a binary newer than the test executable is current.
    let mtime = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    let exe = std::env::current_exe().expect("test executable path");
    if let (Some(b), Some(t)) = (mtime(&bin), mtime(&exe)) {
        if b >= t {
            return bin;
        }
    }
    let target_dir = dir.parent().expect("target dir").to_path_buf();
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut cmd = Command::new(cargo);
    cmd.args(["build", "--quiet", "-p", name, "--bin", name])
        .arg("--target-dir")
        .arg(&target_dir)
        .current_dir(env!("CARGO_MANIFEST_DIR"));
    if dir.file_name().and_then(|n| n.to_str()) == Some("release") {
        cmd.arg("--release");
    }
    let status = cmd.status().expect("running cargo build");
    assert!(status.success(), "cargo build -p {name} failed");
    bin
}

/// Config used by the tests: loop deadlines tolerant of a loaded test machine (the tests are
/// about the protocol, not about the scheduler: with the device backend a stall faults only
/// after a second; the simulated plant never faults on one), no memory locking for many
/// daemons at once.
pub const TEST_CONFIG: &str = "\
stall_fault_ms = 1000.0
[rt]
mlockall = false
";

/// A running daemon in its own scratch directory.
pub struct Daemon {
    child: Option<Child>,
    /// The address it listens on.
    pub addr: SocketAddr,
    /// Scratch directory (config, recordings, state, stderr log).
    pub dir: tempfile::TempDir,
}

impl Daemon {
    /// Starts a daemon with the test config and `extra` flags.
    pub fn start(extra: &[&str]) -> Daemon {
        Self::start_with_config(TEST_CONFIG, extra)
    }

    /// Starts a daemon with `config` (TOML) and `extra` flags; panics with its stderr if it
    /// does not come up within [`WAIT`].
    pub fn start_with_config(config: &str, extra: &[&str]) -> Daemon {
        Self::start_with_env(config, extra, &[])
    }

    /// Like [`Daemon::start_with_config`] with extra environment variables.
    pub fn start_with_env(
        config: &str,
        extra: &[&str],
        env: &[(&str, &std::ffi::OsStr)],
    ) -> Daemon {
        Self::spawn(config, extra, env, None, None)
    }

    /// Like [`Daemon::start`], with the size of every file the daemon writes limited to
    /// `bytes` (`RLIMIT_FSIZE`, SIGXFSZ ignored): a write past it fails with `EFBIG`, the
    /// way a full disk fails it, without needing a small filesystem.
    pub fn start_with_file_size_limit(bytes: u64) -> Daemon {
        Self::spawn(TEST_CONFIG, &[], &[], Some(bytes), None)
    }

    /// Like [`Daemon::start_with_config`] with the state directory `state` (which outlives
    /// the daemon: a restart test starts the next daemon on it).
    pub fn start_with_state(config: &str, extra: &[&str], state: &Path) -> Daemon {
        Self::spawn(config, extra, &[], None, Some(state))
    }

    fn spawn(
        config: &str,
        extra: &[&str],
        env: &[(&str, &std::ffi::OsStr)],
        file_size_limit: Option<u64>,
        state: Option<&Path>,
    ) -> Daemon {
        let dir = tempfile::tempdir().expect("temp dir");
        let state = state.map_or_else(|| dir.path().join("state"), Path::to_path_buf);
        let cfg_path = dir.path().join("pas.toml");
        std::fs::write(&cfg_path, config).unwrap();
        let stderr = std::fs::File::create(dir.path().join("stderr.log")).unwrap();
        let mut cmd = Command::new(daemon_path());
        if let Some(bytes) = file_size_limit {
            limit_file_size(&mut cmd, bytes);
        }
        let mut child = cmd
            .arg("--listen")
            .arg("127.0.0.1:0")
            .arg("--config")
            .arg(&cfg_path)
            .arg("--record-dir")
            .arg(dir.path().join("rec"))
            .arg("--state-dir")
            .arg(&state)
            .args(extra)
            .envs(env.iter().copied())
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(stderr)
            .spawn()
            .expect("spawn pas-daemon");
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut r = BufReader::new(stdout);
            let mut line = String::new();
            let _ = r.read_line(&mut line);
            let _ = tx.send(line);
            // Keep draining so the daemon never blocks on a full pipe.
            let mut sink = Vec::new();
            let _ = r.read_to_end(&mut sink);
        });
        let line = rx.recv_timeout(WAIT).unwrap_or_default();
        let addr = line
            .trim()
            .strip_prefix("pas-daemon listening on ")
            .and_then(|a| a.parse().ok());
        let Some(addr) = addr else {
            let _ = child.kill();
            let _ = child.wait();
            let log = std::fs::read_to_string(dir.path().join("stderr.log")).unwrap_or_default();
            panic!("daemon did not start (stdout {line:?}); stderr:\n{log}");
        };
        Daemon {
            child: Some(child),
            addr,
            dir,
        }
    }

    /// A raw NDJSON connection, hello already read.
    pub fn connect(&self) -> Raw {
        let mut raw = Raw::connect(self.addr);
        let hello = raw.read_json();
        assert_eq!(hello["protocol"], "pas", "hello: {hello}");
        raw.hello = hello;
        raw
    }

    /// The daemon's process id.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().expect("daemon running").id()
    }

    /// The daemon's stderr so far.
    pub fn stderr(&self) -> String {
        std::fs::read_to_string(self.dir.path().join("stderr.log")).unwrap_or_default()
    }

    /// Sends `signal` and waits (bounded) for the exit.
    pub fn stop_with(&mut self, signal: i32) -> ExitStatus {
        let child = self.child.as_mut().expect("daemon running");
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(child.id() as i32, signal) };
        let start = Instant::now();
        loop {
            if let Some(st) = child.try_wait().unwrap() {
                self.child = None;
                return st;
            }
            if start.elapsed() > WAIT {
                let _ = child.kill();
                panic!("daemon did not exit within {WAIT:?} of signal {signal}");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// A raw NDJSON connection.
pub struct Raw {
    /// The socket.
    pub stream: TcpStream,
    buf: Vec<u8>,
    /// The hello line, once read.
    pub hello: Value,
    /// Events read while waiting for a response (an event may overtake the response to the
    /// command that caused it), oldest first.
    pub events: std::collections::VecDeque<Value>,
    next_id: i64,
}

impl Raw {
    /// Connects (no hello read).
    pub fn connect(addr: SocketAddr) -> Raw {
        let stream = TcpStream::connect_timeout(&addr, WAIT).expect("connect");
        stream.set_read_timeout(Some(WAIT)).unwrap();
        stream.set_nodelay(true).unwrap();
        Raw {
            stream,
            buf: Vec::new(),
            hello: Value::Null,
            events: std::collections::VecDeque::new(),
            next_id: 1000,
        }
    }

    /// Sends raw bytes (a newline is not added).
    pub fn send_raw(&mut self, bytes: &[u8]) {
        self.stream.write_all(bytes).expect("send");
    }

    /// Sends one JSON value as a line.
    pub fn send(&mut self, v: &Value) {
        let mut line = serde_json::to_vec(v).unwrap();
        line.push(b'\n');
        self.send_raw(&line);
    }

    /// Reads the next line as JSON (any kind), within [`WAIT`].
    pub fn read_json(&mut self) -> Value {
        self.try_read_json(WAIT).expect("a line from the daemon")
    }

    /// Reads the next line as JSON within `timeout`; `None` on timeout or end of stream.
    pub fn try_read_json(&mut self, timeout: Duration) -> Option<Value> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(pos) = self.buf.iter().position(|&b| b == b'\n') {
                let line: Vec<u8> = self.buf.drain(..=pos).collect();
                return Some(serde_json::from_slice(&line).expect("daemon sent valid JSON"));
            }
            let left = deadline.checked_duration_since(Instant::now())?;
            self.stream
                .set_read_timeout(Some(left.max(Duration::from_millis(1))))
                .unwrap();
            let mut chunk = [0u8; 8192];
            match self.stream.read(&mut chunk) {
                Ok(0) => return None,
                Ok(n) => self.buf.extend_from_slice(&chunk[..n]),
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) => {}
                Err(_) => return None,
            }
        }
    }

    /// Reads lines until a response (a line with `ok`), queueing events in
    /// [`Raw::events`]; bounded by [`WAIT`].
    pub fn read_response(&mut self) -> Value {
        let deadline = Instant::now() + WAIT;
        while Instant::now() < deadline {
            let v = self.read_json();
            if v.get("ok").is_some() {
                return v;
            }
            if self.events.len() < 10_000 {
                self.events.push_back(v);
            }
        }
        panic!("no response within {WAIT:?}");
    }

    /// The next event: a queued one first, else one read within `timeout`.
    pub fn next_event(&mut self, timeout: Duration) -> Option<Value> {
        if let Some(v) = self.events.pop_front() {
            return Some(v);
        }
        self.try_read_json(timeout)
    }

    /// Sends `{"id", "cmd", ...params}` and returns its response (events skipped); checks the
    /// id is echoed.
    pub fn request(&mut self, cmd: &str, params: Value) -> Value {
        self.next_id += 1;
        let id = self.next_id;
        let mut obj = match params {
            Value::Object(m) => m,
            _ => serde_json::Map::new(),
        };
        obj.insert("id".into(), id.into());
        obj.insert("cmd".into(), cmd.into());
        self.send(&Value::Object(obj));
        let r = self.read_response();
        assert_eq!(r["id"], id, "response id for {cmd}: {r}");
        r
    }

    /// Like [`Raw::request`], asserting success; returns the result.
    pub fn ok(&mut self, cmd: &str, params: Value) -> Value {
        let r = self.request(cmd, params);
        assert_eq!(r["ok"], true, "{cmd} failed: {r}");
        r["result"].clone()
    }

    /// Like [`Raw::request`], asserting failure with `code`; returns the message.
    pub fn err(&mut self, cmd: &str, params: Value, code: &str) -> String {
        let r = self.request(cmd, params);
        assert_eq!(r["ok"], false, "{cmd} should fail with {code}: {r}");
        assert_eq!(r["error"]["code"], code, "{cmd}: {r}");
        r["error"]["message"]
            .as_str()
            .unwrap_or_default()
            .to_string()
    }
}

/// `[x, y]` of a JSON array of numbers.
pub fn xy(v: &Value) -> [f64; 2] {
    [
        v[0].as_f64().expect("number"),
        v[1].as_f64().expect("number"),
    ]
}

/// Limits the size of every file `cmd`'s process writes to `bytes` (`RLIMIT_FSIZE`, SIGXFSZ
/// ignored): a write past it fails with `EFBIG`, the way a full disk fails it, without
/// needing a small filesystem.
pub fn limit_file_size(cmd: &mut Command, bytes: u64) {
    use std::os::unix::process::CommandExt;
    // SAFETY: between fork and exec only async-signal-safe calls (setrlimit, signal).
    unsafe {
        cmd.pre_exec(move || {
            let lim = libc::rlimit {
                rlim_cur: bytes as libc::rlim_t,
                rlim_max: bytes as libc::rlim_t,
            };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // Ignored dispositions survive exec: the write fails instead of killing.
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            Ok(())
        });
    }
}

/// Polls `probe` (every 10 ms, for at most [`WAIT`]) until it returns `Some`; panics naming
/// `what` and the last value seen otherwise. The condition-based wait the tests use instead
/// of sleeping for a wall-clock time and asserting on what happened meanwhile.
pub fn wait_until<T, S: std::fmt::Debug>(what: &str, mut probe: impl FnMut() -> Result<T, S>) -> T {
    let deadline = Instant::now() + WAIT;
    loop {
        match probe() {
            Ok(v) => return v,
            Err(last) if Instant::now() > deadline => {
                panic!("{what}: not within {WAIT:?}; last seen {last:?}")
            }
            Err(_) => std::thread::sleep(Duration::from_millis(10)),
        }
    }
}

/// Device-backend config lines that declare both axes' sensors absolute, for tests that
/// track or train on a [`fake_device_tree`] without referencing it first.
pub const ABSOLUTE_DEVICE_AXES: &str =
    "[plant.device.x]\nabsolute = true\n[plant.device.y]\nabsolute = true\n";

/// A fake sysfs tree for `--plant device`: PWM channels and counters as plain files (what
/// the device backend opens); the counters read 100 and 200 counts.
pub fn fake_device_tree() -> tempfile::TempDir {
    let root = tempfile::tempdir().unwrap();
    let chip = root.path().join("sys/class/pwm/pwmchip0");
    for ch in 0..2 {
        let d = chip.join(format!("pwm{ch}"));
        std::fs::create_dir_all(&d).unwrap();
        for f in ["duty_cycle", "period", "enable"] {
            std::fs::write(d.join(f), "0\n").unwrap();
        }
    }
    std::fs::write(chip.join("export"), "").unwrap();
    for (i, count) in ["100", "200"].iter().enumerate() {
        let d = root
            .path()
            .join(format!("sys/bus/counter/devices/counter0/count{i}"));
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("count"), format!("{count}\n")).unwrap();
    }
    root
}
