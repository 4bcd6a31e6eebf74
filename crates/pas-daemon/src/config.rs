//! The daemon's configuration: one TOML file in which every field has a default (so the
//! simulator needs no file at all), the command-line flags that override it, and the checks
//! that turn the raw result into a [`DaemonConfig`] the daemon can run.
//!
//! Precedence: built-in defaults < `--config FILE` < flags. `--print-config` prints the
//! effective result as TOML, which is also a complete, commented-by-name starting file.

use crate::rt::RtConfig;
use anyhow::{bail, Context};
use pas_core::stage::StageConfig;
use pas_plant::device::DeviceConfig;
use pas_plant::sim::SimConfig;
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

/// Default listen address: loopback only.
pub const DEFAULT_LISTEN: &str = pas_protocol::DEFAULT_ADDR;

/// Default loop rate, Hz (the paper's CVS samples at 100 kHz but computes far slower; 10 kHz
/// is 16× the flexure's ~600 Hz mode).
pub const DEFAULT_RATE_HZ: f64 = 10_000.0;

/// Slowest and fastest loop rates accepted, Hz.
pub const RATE_HZ_RANGE: (f64, f64) = (100.0, 50_000.0);

/// Which plant backend drives the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum, Default)]
#[serde(rename_all = "snake_case")]
pub enum PlantKind {
    /// The simulated stage (no hardware).
    #[default]
    Sim,
    /// Real I/O: Linux PWM sysfs and the counter subsystem.
    Device,
}

/// `[plant]`: the backend and the parameters of each.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct PlantConfig {
    /// `sim` or `device`.
    pub backend: PlantKind,
    /// The simulated stage (`[plant.sim]`).
    pub sim: SimConfig,
    /// The device I/O (`[plant.device]`): sysfs paths, PWM period, encoder scales.
    pub device: DeviceConfig,
}

/// `[recorder]`: the MCAP recorder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecorderConfig {
    /// Samples the ring between the control thread and the recorder holds. At 10 kHz the
    /// default 65 536 covers 6.5 s of recorder stall (a slow disk) before a sample is dropped.
    pub ring_capacity: usize,
    /// Flush interval, s: a killed daemon leaves a file readable up to the last flush.
    pub flush_interval_s: f64,
    /// Chunk compression of the MCAP files: `zstd` (default: the JSON samples shrink by an
    /// order of magnitude, see docs/protocol.md) or `none`. Readers of the format (the `mcap`
    /// Python package, `pas-cli plot`) read both.
    pub compression: RecordCompression,
}

/// How the recorder compresses its MCAP chunks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RecordCompression {
    /// Uncompressed chunks.
    None,
    /// Zstandard-compressed chunks (the MCAP default).
    Zstd,
}

impl Default for RecorderConfig {
    fn default() -> Self {
        RecorderConfig {
            ring_capacity: 65_536,
            flush_interval_s: 0.5,
            compression: RecordCompression::Zstd,
        }
    }
}

/// `[server]`: client connections and the control lease.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// When the connection holding the lease closes (or dies) while one of its commands waits
    /// (`move` with `wait`, `track`, `calibrate`), stop the activity that command started.
    /// Default true: motion nobody watches any more is halted.
    pub stop_on_disconnect: bool,
    /// With a token: seconds a new connection has to authenticate before it is closed.
    pub auth_timeout_s: f64,
    /// Wrong tokens after which a connection is closed (each also delays the next wrong
    /// answer to the same address, doubling from 50 ms up to 5 s).
    pub max_auth_failures: u32,
    /// Seconds a connection may stay idle before it is closed (0 = never). Idle means: no
    /// request read, none running, and not subscribed — a `subscribe`d observer receiving
    /// status events is not idle (TCP keepalive finds a dead one).
    pub idle_timeout_s: f64,
    /// TCP keepalive: seconds of silence before the first probe (then every 10 s, 3 probes;
    /// a dead peer is found within this + 30 s). 0 = off.
    pub keepalive_s: f64,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            stop_on_disconnect: true,
            auth_timeout_s: 5.0,
            max_auth_failures: 3,
            idle_timeout_s: 300.0,
            keepalive_s: 30.0,
        }
    }
}

/// Everything the daemon runs with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DaemonConfig {
    /// TCP address to listen on. Port 0 picks a free port (printed on stdout).
    pub listen: SocketAddr,
    /// Control loop rate, Hz.
    pub rate_hz: f64,
    /// Directory recordings are written into (created when first needed).
    pub record_dir: PathBuf,
    /// Directory the weights are saved into by `save` (created when first needed).
    pub state_dir: PathBuf,
    /// File holding the access token; required to listen on a non-loopback address.
    pub token_file: Option<PathBuf>,
    /// Weights file loaded at start.
    pub weights: Option<PathBuf>,
    /// Most simultaneous client connections.
    pub max_clients: usize,
    /// With the device backend, a host stall this long (ms, from the first deadline the loop
    /// missed to the tick that ran at last) latches a `missed_deadlines` fault. Default 5 ms:
    /// 50 periods at 10 kHz, longer than a VM's or laptop's usual hiccups (a few ms), far
    /// shorter than anything the stage's mechanics would let drift. With the simulated plant a
    /// stall is counted and reported (`status.loop.stalls`, `longest_stall_ms`), never a
    /// fault: the simulator advances with the ticks, so a stall only pauses it.
    pub stall_fault_ms: f64,
    /// Seed of the simulator's noise and the NN initialisation.
    pub seed: u64,
    /// The plant backend.
    pub plant: PlantConfig,
    /// The stage: workspace, controllers, limiter, training.
    pub stage: StageConfig,
    /// Real-time options of the control thread.
    pub rt: RtConfig,
    /// The recorder.
    pub recorder: RecorderConfig,
    /// Client connections and the lease.
    pub server: ServerConfig,
}

impl Default for DaemonConfig {
    fn default() -> Self {
        DaemonConfig {
            listen: DEFAULT_LISTEN.parse().expect("valid default address"),
            rate_hz: DEFAULT_RATE_HZ,
            record_dir: PathBuf::from("recordings"),
            state_dir: PathBuf::from("state"),
            token_file: None,
            weights: None,
            max_clients: 16,
            stall_fault_ms: 5.0,
            seed: 1,
            plant: PlantConfig::default(),
            stage: StageConfig::default(),
            rt: RtConfig::default(),
            recorder: RecorderConfig::default(),
            server: ServerConfig::default(),
        }
    }
}

const LONG_ABOUT: &str = "\
pas-daemon is the stand-alone control unit of a two-axis piezo-actuated micropositioning \
stage. A dedicated real-time thread runs the stage controller (PI feedback, linear and \
neural-network feedforward, output limiter, encoder-fault detection) at a fixed rate against \
either the built-in simulated stage or real device I/O. Host programs (pas-cli, scripts in any \
language) drive it over newline-delimited JSON on TCP: move, track trajectories, train the NN \
compensator, read and write its weights, record loop data as MCAP (see docs/protocol.md).

With no arguments it runs the simulated stage at 10 kHz on 127.0.0.1:7700 and needs no \
file. Configuration comes from built-in defaults, then --config FILE (TOML, every field \
optional), then the flags below. --print-config prints the effective configuration as TOML: \
a complete starting point for a config file.

Safety: moves outside the configured workspace are refused; duties are clamped to [0, 1]; \
an encoder fault or too many missed deadlines turns the servo off into the safe state until \
`reset`. Listening on a non-loopback address requires --token-file. The daemon never opens \
a path a client names: recordings go into --record-dir, weights into --state-dir.

Real time: the control thread asks for SCHED_FIFO, mlockall and (if configured) a CPU, and \
runs unprivileged without them; `status` shows what it obtained. SIGINT/SIGTERM stop it \
cleanly (servo to safe state, recording finished, exit 0). Under systemd it reports READY=1 \
and WATCHDOG=1 through $NOTIFY_SOCKET.

Exit codes: 0 clean stop, 1 runtime failure, 2 bad command line or configuration.";

const AFTER_HELP: &str = "\
Examples:
  pas-daemon                                   simulated stage on 127.0.0.1:7700
  pas-daemon --listen 127.0.0.1:0              pick a free port (printed on stdout)
  pas-daemon --print-config > pas.toml         write a full config to edit
  pas-daemon --config pas.toml --weights state/weights.json
  pas-daemon --listen 0.0.0.0:7700 --token-file /etc/pas/token   reachable from the LAN";

/// Command-line flags. Each overrides the matching config field.
#[derive(Debug, Clone, clap::Parser)]
#[command(name = "pas-daemon", version, about = "Real-time controller daemon for a two-axis piezo-actuated stage", long_about = LONG_ABOUT, after_help = AFTER_HELP)]
pub struct Args {
    /// TOML configuration file (every field optional; defaults fill the rest).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Address to listen on [default: 127.0.0.1:7700]; port 0 picks a free one.
    #[arg(long, value_name = "ADDR")]
    pub listen: Option<SocketAddr>,
    /// Plant backend [default: sim].
    #[arg(long, value_enum)]
    pub plant: Option<PlantKind>,
    /// Control loop rate in Hz [default: 10000].
    #[arg(long, value_name = "N")]
    pub rate_hz: Option<f64>,
    /// Weights file to load at start (refuses to start if it does not validate).
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// Directory for recordings [default: ./recordings].
    #[arg(long, value_name = "DIR")]
    pub record_dir: Option<PathBuf>,
    /// Directory where `save` stores the weights [default: ./state].
    #[arg(long, value_name = "DIR")]
    pub state_dir: Option<PathBuf>,
    /// File holding the access token clients must send with `auth`.
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// Most simultaneous clients [default: 16].
    #[arg(long, value_name = "N")]
    pub max_clients: Option<usize>,
    /// SCHED_FIFO priority for the control thread, 0 = normal scheduling [default: 80].
    #[arg(long, value_name = "PRIO")]
    pub rt_priority: Option<i32>,
    /// Pin the control thread to this CPU.
    #[arg(long, value_name = "CPU")]
    pub cpu: Option<usize>,
    /// Busy-wait the last N µs before each deadline [default: 0].
    #[arg(long, value_name = "US")]
    pub spin_us: Option<u32>,
    /// Seed of the simulator noise and NN initialisation [default: 1].
    #[arg(long, value_name = "N")]
    pub seed: Option<u64>,
    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
}

impl DaemonConfig {
    /// Parses a TOML document (strict: unknown keys are errors).
    pub fn from_toml(text: &str) -> anyhow::Result<DaemonConfig> {
        Ok(toml::from_str(text)?)
    }

    /// The configuration as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("the configuration always serializes")
    }

    /// Defaults, then the `--config` file, then the flags; then [`DaemonConfig::check`].
    pub fn from_args(args: &Args) -> anyhow::Result<DaemonConfig> {
        let mut cfg = match &args.config {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("cannot read config file {}", path.display()))?;
                DaemonConfig::from_toml(&text)
                    .with_context(|| format!("invalid config file {}", path.display()))?
            }
            None => DaemonConfig::default(),
        };
        if let Some(v) = args.listen {
            cfg.listen = v;
        }
        if let Some(v) = args.plant {
            cfg.plant.backend = v;
        }
        if let Some(v) = args.rate_hz {
            cfg.rate_hz = v;
        }
        if let Some(v) = &args.weights {
            cfg.weights = Some(v.clone());
        }
        if let Some(v) = &args.record_dir {
            cfg.record_dir = v.clone();
        }
        if let Some(v) = &args.state_dir {
            cfg.state_dir = v.clone();
        }
        if let Some(v) = &args.token_file {
            cfg.token_file = Some(v.clone());
        }
        if let Some(v) = args.max_clients {
            cfg.max_clients = v;
        }
        if let Some(v) = args.rt_priority {
            cfg.rt.sched_fifo_priority = v;
        }
        if let Some(v) = args.cpu {
            cfg.rt.cpu = Some(v);
        }
        if let Some(v) = args.spin_us {
            cfg.rt.spin_us = v;
        }
        if let Some(v) = args.seed {
            cfg.seed = v;
        }
        cfg.check()?;
        Ok(cfg)
    }

    /// Checks the values that have no meaningful default-free fallback.
    pub fn check(&self) -> anyhow::Result<()> {
        let (lo, hi) = RATE_HZ_RANGE;
        if !(self.rate_hz.is_finite() && self.rate_hz >= lo && self.rate_hz <= hi) {
            bail!("rate_hz must be within [{lo}, {hi}], got {}", self.rate_hz);
        }
        if !self.listen.ip().is_loopback() && self.token_file.is_none() {
            bail!(
                "refusing to listen on {} without a token: anyone who can reach it could move \
                 the stage. Give --token-file FILE (clients then send {{\"cmd\":\"auth\",\
                 \"token\":...}}), or listen on a loopback address such as 127.0.0.1",
                self.listen
            );
        }
        if self.max_clients == 0 {
            bail!("max_clients must be at least 1");
        }
        let sv = &self.server;
        for (name, v, lo) in [
            ("server.auth_timeout_s", sv.auth_timeout_s, 0.01),
            ("server.idle_timeout_s", sv.idle_timeout_s, 0.0),
            ("server.keepalive_s", sv.keepalive_s, 0.0),
        ] {
            if !(v.is_finite() && v >= lo && v <= 86_400.0) {
                bail!("{name} must be within [{lo}, 86400] s, got {v}");
            }
        }
        if sv.max_auth_failures == 0 {
            bail!("server.max_auth_failures must be at least 1");
        }
        if !(self.stall_fault_ms.is_finite() && self.stall_fault_ms > 0.0) {
            bail!(
                "stall_fault_ms must be finite and > 0, got {}",
                self.stall_fault_ms
            );
        }
        if !(1..=99).contains(&self.rt.sched_fifo_priority) && self.rt.sched_fifo_priority != 0 {
            bail!(
                "rt.sched_fifo_priority must be 0 (off) or 1..=99, got {}",
                self.rt.sched_fifo_priority
            );
        }
        let period_us = 1e6 / self.rate_hz;
        if f64::from(self.rt.spin_us) >= period_us {
            bail!(
                "rt.spin_us ({}) must be shorter than the period ({period_us} µs)",
                self.rt.spin_us
            );
        }
        if self.recorder.ring_capacity < 1024 {
            bail!("recorder.ring_capacity must be at least 1024");
        }
        if !(self.recorder.flush_interval_s.is_finite()
            && self.recorder.flush_interval_s > 0.0
            && self.recorder.flush_interval_s <= 60.0)
        {
            bail!("recorder.flush_interval_s must be in (0, 60]");
        }
        self.plant
            .sim
            .validate()
            .map_err(|e| anyhow::anyhow!("invalid [plant.sim]: {e}"))?;
        if self.plant.backend == PlantKind::Device {
            self.plant
                .device
                .validate()
                .map_err(|e| anyhow::anyhow!("invalid [plant.device]: {e}"))?;
        }
        Ok(())
    }

    /// Loop period, ns (rounded to the nearest ns).
    pub fn period_ns(&self) -> u64 {
        (1e9 / self.rate_hz).round() as u64
    }

    /// The token from `token_file`, trimmed; errors if unreadable or empty.
    pub fn read_token(&self) -> anyhow::Result<Option<String>> {
        let Some(path) = &self.token_file else {
            return Ok(None);
        };
        read_token_file(path).map(Some)
    }
}

/// Reads a token file: surrounding whitespace trimmed, must not be empty, and readable by
/// its owner only (the daemon refuses to start otherwise: a secret every local user can read
/// protects nothing).
pub fn read_token_file(path: &Path) -> anyhow::Result<String> {
    use std::os::unix::fs::PermissionsExt;
    let meta = std::fs::metadata(path)
        .with_context(|| format!("cannot read token file {}", path.display()))?;
    let mode = meta.permissions().mode() & 0o777;
    if mode & 0o077 != 0 {
        bail!(
            "token file {} is accessible by group or others (mode {mode:04o});              `chmod 600 {}` it",
            path.display(),
            path.display()
        );
    }
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read token file {}", path.display()))?;
    let token = text.trim();
    if token.is_empty() {
        bail!("token file {} is empty", path.display());
    }
    Ok(token.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[test]
    fn empty_file_is_the_default_and_print_round_trips() {
        let cfg = DaemonConfig::from_toml("").unwrap();
        assert_eq!(cfg, DaemonConfig::default());
        let text = cfg.to_toml();
        assert_eq!(DaemonConfig::from_toml(&text).unwrap(), cfg);
        cfg.check().unwrap();
        assert_eq!(cfg.period_ns(), 100_000);
    }

    #[test]
    fn recordings_are_compressed_unless_configured_plain() {
        let cfg = DaemonConfig::from_toml("").unwrap();
        assert_eq!(cfg.recorder.compression, RecordCompression::Zstd);
        let cfg = DaemonConfig::from_toml("[recorder]\ncompression = \"none\"").unwrap();
        assert_eq!(cfg.recorder.compression, RecordCompression::None);
        assert!(DaemonConfig::from_toml("[recorder]\ncompression = \"gzip\"").is_err());
    }

    #[test]
    fn unknown_keys_are_refused() {
        assert!(DaemonConfig::from_toml("rate_hz = 1000\nlisten_addr = \"x\"").is_err());
        assert!(DaemonConfig::from_toml("[rt]\nspin = 3").is_err());
    }

    #[test]
    fn flags_override_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pas.toml");
        std::fs::write(&path, "rate_hz = 2000\nmax_clients = 3\n").unwrap();
        let args = Args::parse_from([
            "pas-daemon",
            "--config",
            path.to_str().unwrap(),
            "--rate-hz",
            "5000",
        ]);
        let cfg = DaemonConfig::from_args(&args).unwrap();
        assert_eq!(cfg.rate_hz, 5000.0);
        assert_eq!(cfg.max_clients, 3);
    }

    #[test]
    fn non_loopback_needs_a_token() {
        let args = Args::parse_from(["pas-daemon", "--listen", "0.0.0.0:7700"]);
        let err = DaemonConfig::from_args(&args).unwrap_err().to_string();
        assert!(err.contains("token"), "{err}");
        let args = Args::parse_from([
            "pas-daemon",
            "--listen",
            "0.0.0.0:7700",
            "--token-file",
            "/nonexistent",
        ]);
        assert!(DaemonConfig::from_args(&args).is_ok());
        let args = Args::parse_from(["pas-daemon", "--listen", "[::1]:0"]);
        assert!(DaemonConfig::from_args(&args).is_ok());
    }

    #[test]
    fn bad_values_are_refused() {
        for toml in [
            "rate_hz = 0",
            "rate_hz = 1e9",
            "max_clients = 0",
            "[rt]\nsched_fifo_priority = 120",
            "[rt]\nspin_us = 100",
        ] {
            let cfg = DaemonConfig::from_toml(toml).unwrap();
            assert!(cfg.check().is_err(), "{toml}");
        }
    }

    #[test]
    fn token_file_is_trimmed_and_non_empty() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("token");
        std::fs::write(&p, "  s3cret\n").unwrap();
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
        assert_eq!(read_token_file(&p).unwrap(), "s3cret");
        for mode in [0o640, 0o604, 0o666] {
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
            let e = read_token_file(&p).unwrap_err().to_string();
            assert!(e.contains("chmod 600"), "{mode:o}: {e}");
        }
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
        std::fs::write(&p, "\n").unwrap();
        assert!(read_token_file(&p).is_err());
    }
}
