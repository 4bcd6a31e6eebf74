//! Raw command-line arguments as clap parses them (the first of two types: [`crate::action`]
//! validates these into what the commands run on).
//!
//! Every subcommand's help says what it does and in which units. Numbers are parsed as `f64`
//! here (a non-numeric value is a clap usage error, exit 2); finiteness and ranges are checked
//! in [`crate::action`].

use clap::{Args, Parser, Subcommand, ValueEnum};
use std::path::PathBuf;

/// Default daemon address: where the daemon listens by default.
pub const DEFAULT_ADDR: &str = pas_protocol::DEFAULT_ADDR;

/// Checks that `s` is `HOST:PORT` (a usage error otherwise, exit 2, before any connection is
/// tried): a host without a port would otherwise fail later as "cannot connect".
pub fn parse_addr(s: &str) -> Result<String, String> {
    let example = format!("expected HOST:PORT, e.g. {DEFAULT_ADDR}");
    let (host, port) = s
        .rsplit_once(':')
        .ok_or_else(|| format!("`{s}` has no port; {example}"))?;
    if host.is_empty() || (host.contains(':') && !(host.starts_with('[') && host.ends_with(']'))) {
        return Err(format!(
            "`{s}` has no valid host; {example} (IPv6 in brackets: [::1]:PORT)"
        ));
    }
    match port.parse::<u16>() {
        Ok(p) if p > 0 => Ok(s.to_string()),
        _ => Err(format!("`{port}` is not a port (1..65535); {example}")),
    }
}

/// Host command line of the pas piezo stage controller.
#[derive(Debug, Parser)]
#[command(
    name = "pas-cli",
    version,
    about = "Host command line of the pas two-axis piezo stage controller",
    long_about = "Host command line of the pas two-axis piezo stage controller.\n\n\
        Talks to a running pas-daemon over its NDJSON/TCP protocol (status, moves, training, \
        weights, recordings), and works offline on recordings (plot) and on the simulated \
        stage (experiment).\n\n\
        Units: positions in µm, duties as fractions 0..1 of the PWM period, times in s, \
        frequencies in Hz.\n\n\
        Exit codes: 0 success, 1 the daemon refused or failed the command (its error code and \
        message on stderr), 2 usage error, 3 cannot connect or authenticate.",
    after_help = "Examples:\n  pas-cli status\n  pas-cli move 10 12 --wait\n  \
        pas-cli train --seconds 60 && pas-cli save weights.json\n  \
        pas-cli track circle --radius-um 7.5 --freq-hz 2 --cycles 3"
)]
pub struct Cli {
    /// Daemon address HOST:PORT (an IPv6 host in brackets: [::1]:7878).
    #[arg(long, global = true, env = "PAS_ADDR", default_value = DEFAULT_ADDR,
          value_name = "HOST:PORT", value_parser = parse_addr)]
    pub addr: String,

    /// File holding the daemon's access token (needed when the daemon listens beyond loopback).
    #[arg(long, global = true, value_name = "FILE")]
    pub token_file: Option<PathBuf>,

    /// Print exactly one JSON object per result on stdout (JSON lines for streams).
    #[arg(long, global = true)]
    pub json: bool,

    #[command(subcommand)]
    pub command: RawCommand,
}

/// One subcommand per user action.
#[derive(Debug, Subcommand)]
pub enum RawCommand {
    /// Show position, reference and duty per axis (µm, µm, 0..1), mode, servo, fault and the
    /// control loop's timing (rate, ticks, missed deadlines, lateness percentiles in µs).
    Status,

    /// Move to an absolute position in µm (both axes `X Y`, or one axis with `--axis`), or
    /// with `--relative` by a displacement `DX DY` from the current target.
    ///
    /// The daemon refuses targets outside its workspace (exit 1, naming the absolute target
    /// of a relative move) and nothing moves. With
    /// `--wait` the command returns once the stage is on target within `--tolerance-um`, or
    /// fails after `--timeout-s`.
    #[command(allow_negative_numbers = true)]
    Move(RawMove),

    /// Drive the actuators open loop with fixed PWM duties DX DY (fractions 0..1; the servo is
    /// switched off).
    #[command(allow_negative_numbers = true)]
    Drive {
        /// Duty of the X axis, 0..1.
        dx: f64,
        /// Duty of the Y axis, 0..1.
        dy: f64,
    },

    /// Select the controller: open (fixed duty), lffc (linear feedforward, eqs 1–2), lffc-nn
    /// (LFFC + NN, open loop), pi (PI feedback), pi-lffc (PI + LFFC), pi-nn (PI + LFFC + NN,
    /// the paper's Fig. 8; needs trained weights).
    Mode {
        /// The controller mode.
        #[arg(value_enum)]
        mode: ModeArg,
    },

    /// Switch the servo on (the controller drives the actuators) or off (safe state).
    Servo {
        /// on or off.
        #[arg(value_enum)]
        state: OnOff,
    },

    /// Stop any move, trajectory or training and hold the current position.
    Stop,

    /// Clear a latched fault (encoder fault, missed deadlines) so the servo can be switched on.
    Reset,

    /// Track a trajectory and report the maximum and RMS tracking error per axis (µm).
    #[command(subcommand)]
    Track(RawTrack),

    /// Run the wave generator: a waveform per axis (sine, triangle, square with smooth
    /// edges, or a table of points from a CSV/JSON file at a point rate), each with its
    /// amplitude, offset, frequency and phase; both axes start on the same tick (different
    /// frequencies or phases draw Lissajous figures). The stage first moves to the wave's
    /// first point, ramps the wave in over `track.ramp_cycles` periods (a runtime
    /// parameter), runs --cycles periods (of the slowest axis) and ramps out; prints the max
    /// and RMS error per axis over those periods.
    /// `--continuous` runs until Ctrl-C here or `pas-cli stop`, then prints the errors so
    /// far. The daemon refuses a wave outside the soft limits or faster than half the
    /// encoder's maximum speed (exit 1, naming the numbers and what would pass); nothing
    /// moves then.
    #[command(after_help = "Examples:\n  \
        pas-cli wave --x sine --x-amplitude-um 3 --x-freq-hz 5 \\\n      \
        --y sine --y-amplitude-um 3 --y-freq-hz 10 --y-phase-deg 90 --cycles 4\n  \
        pas-cli wave --x square --x-amplitude-um 2 --x-freq-hz 10 --x-rise-s 0.005 --continuous\n  \
        pas-cli wave --y table --table points.csv --rate 1000 --cycles 3\n\n\
        Table files: CSV, one column per table axis (x first), one point per line in µm, \
        `#` comments and a header line allowed; or JSON: [p, ...], [[x, y], ...] or \
        {\"x_um\": [...], \"y_um\": [...]}. At most 1024 points per axis.")]
    Wave(crate::wave::RawWave),
    /// Raster scan: the fast axis x traces N lines between A and B while y steps from C to
    /// D, with shaped turnarounds beyond the lines' ends; reports the position error along
    /// the useful (constant-velocity) part of each line, max and RMS per axis (µm), and over
    /// all lines. The daemon refuses a scan whose path (turnarounds included) leaves the soft
    /// limits or that moves faster than half the encoder's speed, and nothing moves. Ctrl-C
    /// stops it.
    #[command(allow_negative_numbers = true)]
    Scan(crate::scan::ScanArgs),

    /// Train the NN feedforward online on the stage (the paper's section 3), showing the SSE
    /// per axis (µm², eqs 18–19) on stderr. Ctrl-C stops the training cleanly and keeps the
    /// weights learned so far in the daemon.
    Train(RawTrain),

    /// Save the NN weights: with PATH, fetch them and write the file on this host
    /// (atomically); without PATH, the daemon persists them in its state directory.
    Save {
        /// Host file to write (JSON weights document).
        path: Option<PathBuf>,
    },

    /// Load NN weights from a host file into the daemon (the daemon validates them; on
    /// failure the weights in use stay).
    Load {
        /// Host file to read (JSON weights document written by `save PATH`).
        path: PathBuf,
    },

    /// Start or stop an MCAP recording in the daemon's record directory; list, fetch or
    /// delete the recordings there.
    #[command(subcommand)]
    Record(RawRecord),

    /// Runtime parameters: list them (name, value, unit, range, doc), get or set one (needs
    /// the control lease; refused while an activity that depends on it runs), or save the
    /// current values in the daemon's state directory so that a restart keeps them.
    #[command(subcommand)]
    Param(RawParam),

    /// Measure the LFFC boundary pairs (duty at the workspace bounds, eqs 1–2) on the plant;
    /// with --hysteresis, sweep the axes through nested loops instead and fit the hysteresis
    /// model whose inverse is the feedforward of mode pi-pim (prints the fit's residual).
    Calibrate {
        /// Sweep and fit the hysteresis model (mode pi-pim) instead of the LFFC.
        #[arg(long)]
        hysteresis: bool,
        /// With --hysteresis: the axes to sweep and fit (the other keeps its model).
        #[arg(long, value_enum, default_value_t = AxisSel::Both, requires = "hysteresis")]
        axis: AxisSel,
    },

    /// Identify the axes where the stage holds: small-signal gain, driver lag, lowest
    /// lightly damped mode (a stepped sine) and the PI from a relay test. Prints what was
    /// found with uncertainties; changes nothing unless --apply (and the result is plausible).
    Identify {
        /// Axes to identify.
        #[arg(long, value_enum, default_value_t = AxisSel::Both)]
        axis: AxisSel,
        /// Apply the tempered PI gains, the mode (input shaper) and the driver lag, and keep
        /// them in the daemon's state directory so that a restart applies them again.
        #[arg(long)]
        apply: bool,
        /// Also write the measured frequency response (identify_<axis>.csv) and a Bode
        /// figure (identify_bode.png) into this directory.
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
    },

    /// Reference the axes: find the zero of their incremental encoders at the actuator's
    /// negative stop (an open-loop ramp to duty 0, a wait for creep, the zero taken, a ramp
    /// back to the safe duty). Until an axis that needs it is referenced, absolute moves,
    /// trajectories, training and calibration are refused (status shows `referenced`).
    /// Ctrl-C stops it.
    Reference {
        /// Axes to reference.
        #[arg(long, value_enum, default_value_t = AxisSel::Both)]
        axis: AxisSel,
        /// Give up after this many seconds (exit 1). Default: the daemon's, from its
        /// `[stage.reference]` (at least 120 s, twice the longest run plus 30 s).
        #[arg(long, value_name = "S")]
        timeout_s: Option<f64>,
    },

    /// Show the live status until Ctrl-C (JSON lines with --json).
    Watch {
        /// Status updates per second.
        #[arg(long, default_value_t = 10.0, value_name = "HZ")]
        rate_hz: f64,
        /// Stop after this many updates (default: run until Ctrl-C).
        #[arg(long, value_name = "N")]
        count: Option<u64>,
    },

    /// Plot a recording (MCAP, channels /pas/sample and /pas/event): per axis reference and
    /// position vs time (µm, s), tracking error vs time (µm) with its max and RMS over the
    /// whole recording, and duty vs position (the hysteresis loops of the paper's Fig. 4);
    /// when both axes move, the reference and measured XY paths; mode changes, activity
    /// starts and ends and faults as labelled markers. Prints the panels and markers drawn
    /// (with --json: an object). No daemon needed.
    Plot {
        /// The MCAP recording.
        file: PathBuf,
        /// Output image; the extension chooses the format (.png or .svg).
        #[arg(short, long, value_name = "OUT")]
        out: PathBuf,
        /// Image width in pixels.
        #[arg(long, default_value_t = 1000)]
        width: u32,
        /// Image height in pixels [default: 300 per row of panels: 900, or 1200 with the
        /// XY panel].
        #[arg(long)]
        height: Option<u32>,
    },

    /// Run the paper's experiments in process on the simulated stage at 10 kHz in simulated
    /// time (no daemon) and write figures and results.md into DIR.
    Experiment(RawExperiment),
}

/// `move` arguments.
#[derive(Debug, Args)]
pub struct RawMove {
    /// Target in µm: `X Y`, or one value with `--axis`.
    #[arg(num_args = 1..=2, required = true, value_name = "UM")]
    pub target_um: Vec<f64>,
    /// Move only this axis (then give exactly one value).
    #[arg(long, value_enum)]
    pub axis: Option<AxisArg>,
    /// The values are displacements from the current target (the target of a move in
    /// progress, else where the stage holds), µm.
    #[arg(long)]
    pub relative: bool,
    /// Wait until the stage is on target.
    #[arg(long)]
    pub wait: bool,
    /// On-target tolerance for --wait, µm [default: the daemon's on-target window, two
    /// encoder counts: 0.122 on the default stage].
    #[arg(long, value_name = "UM")]
    pub tolerance_um: Option<f64>,
    /// Give up waiting after this many seconds (exit 1).
    #[arg(long, default_value_t = 5.0, value_name = "S")]
    pub timeout_s: f64,
}

/// `track` shapes.
#[derive(Debug, Subcommand)]
pub enum RawTrack {
    /// Circle: x = cx + r·cos(2π f t), y = cy + r·sin(2π f t) (the paper's Figs. 11–12 use
    /// r = 7.5 µm at 2 Hz).
    #[command(allow_negative_numbers = true)]
    Circle {
        /// Radius, µm.
        #[arg(long, value_name = "UM")]
        radius_um: f64,
        /// Circular frequency, Hz (revolutions per second).
        #[arg(long, value_name = "HZ")]
        freq_hz: f64,
        /// Number of revolutions.
        #[arg(long, default_value_t = 3, value_name = "N")]
        cycles: u32,
        /// Centre X Y in µm (default: the centre of the workspace).
        #[arg(long, num_args = 2, value_names = ["X", "Y"])]
        center: Option<Vec<f64>>,
        #[command(flatten)]
        learn: crate::learn::LearnArgs,
    },
    /// Sine on one or both axes: p = c + A·sin(2π f t), the same amplitude and frequency on
    /// every selected axis (an unselected axis holds its centre). The protocol's sine carries
    /// one amplitude and one frequency; per-axis centres come from --center.
    #[command(allow_negative_numbers = true)]
    Sine {
        /// Amplitude, µm.
        #[arg(long, value_name = "UM")]
        amplitude_um: f64,
        /// Frequency, Hz.
        #[arg(long, value_name = "HZ")]
        freq_hz: f64,
        /// Axes that move.
        #[arg(long, value_enum, default_value_t = AxisSel::Both)]
        axis: AxisSel,
        /// Number of periods.
        #[arg(long, default_value_t = 3.0, value_name = "N")]
        cycles: f64,
        /// Centre X Y in µm (default: the centre of the workspace).
        #[arg(long, num_args = 2, value_names = ["X", "Y"])]
        center: Option<Vec<f64>>,
        #[command(flatten)]
        learn: crate::learn::LearnArgs,
    },
}

/// `train` arguments.
#[derive(Debug, Args)]
pub struct RawTrain {
    /// Training time budget, s of plant time (the paper stops after about 60 s).
    #[arg(
        long,
        default_value_t = 60.0,
        value_name = "S",
        allow_negative_numbers = true
    )]
    pub seconds: f64,
    /// Axes to train.
    #[arg(long, value_enum, default_value_t = AxisSel::Both)]
    pub axis: AxisSel,
    /// Network layout: two 2-input nets (one per axis, eqs 6–7), one 4-input 2-output net
    /// (eq 5), or `state` (nets that see the hysteresis state; with a model from
    /// `calibrate --hysteresis` held, a fresh one is first fitted to its inverse). Default:
    /// the layout in use. Another layout than the one in use starts from
    /// fresh, untrained weights.
    #[arg(long, value_enum)]
    pub variant: Option<VariantArg>,
}

/// `param` subcommands.
#[derive(Debug, Subcommand)]
pub enum RawParam {
    /// Print every parameter as a table (name, value, unit, range, doc).
    List,
    /// Print one parameter (value, range, doc, the activities that refuse a set).
    Get {
        /// Dotted name, e.g. x.pi.kp.
        name: String,
    },
    /// Set a parameter (at a tick boundary, bumplessly); prints old -> new.
    Set {
        /// Dotted name, e.g. move.speed_um_s.
        name: String,
        /// The value: a number, true/false, or a choice (shaper.kind: off|zv|zvd|ei).
        #[arg(allow_hyphen_values = true)]
        value: String,
    },
    /// Keep the current values in the daemon's state directory (loaded at its next start,
    /// over the config file).
    Save,
}

/// `record` subcommands.
#[derive(Debug, Subcommand)]
pub enum RawRecord {
    /// Start recording every sample (/pas/sample) and event (/pas/event) to MCAP.
    Start {
        /// File name in the daemon's record directory (no path separators; default: a
        /// timestamped name).
        #[arg(long)]
        name: Option<String>,
    },
    /// Stop the recording and print the file's path on the daemon host (with --fetch: and
    /// bring the file here).
    Stop {
        /// Fetch the finished recording to this host (to -o FILE, default its name here).
        #[arg(long)]
        fetch: bool,
        /// With --fetch: where to write it.
        #[arg(short = 'o', long = "out", value_name = "FILE", requires = "fetch")]
        out: Option<PathBuf>,
        /// With --fetch: replace an existing FILE.
        #[arg(long, requires = "fetch")]
        force: bool,
    },
    /// List the recordings in the daemon's record directory (name, size).
    List,
    /// Fetch a recording from the daemon (in chunks, any size) into a local file.
    Fetch {
        /// The recording's name (as `record list` shows it; `.mcap` may be left out).
        name: String,
        /// Where to write it [default: its name in the current directory].
        #[arg(short = 'o', long = "out", value_name = "FILE")]
        out: Option<PathBuf>,
        /// Replace an existing FILE.
        #[arg(long)]
        force: bool,
    },
    /// Delete a recording in the daemon's record directory.
    Delete {
        /// The recording's name (`.mcap` may be left out).
        name: String,
    },
}

/// `experiment` arguments.
#[derive(Debug, Args)]
pub struct RawExperiment {
    /// Output directory for the figures and results.md (created if missing; `--out docs`
    /// rewrites the repository's committed results).
    #[arg(long, value_name = "DIR", default_value = "experiment")]
    pub out: PathBuf,
    /// Training budget per NN variant, s of simulated time.
    #[arg(long, default_value_t = 300.0, value_name = "S")]
    pub train_s: f64,
    /// Seed of the simulated plant and of the NN initialisation.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The comparison of the compensators: on the default stage and two other simulated
    /// plants (`all`), the default stage only, or `off`.
    #[arg(long, value_enum, default_value = "all")]
    pub compare: crate::experiment::compare::Scope,
}

/// Controller mode names (the wire names of `pas_protocol::Mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ModeArg {
    /// Fixed duty set by `drive`.
    Open,
    /// Linear feedforward only.
    Lffc,
    /// LFFC + NN feedforward, open loop.
    LffcNn,
    /// PI feedback.
    Pi,
    /// PI + LFFC.
    PiLffc,
    /// PI + LFFC + NN.
    PiNn,
    /// PI + the inverse of the identified hysteresis model (`calibrate --hysteresis`).
    PiPim,
}

/// on / off.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OnOff {
    /// Servo on.
    On,
    /// Servo off (safe state).
    Off,
}

/// One axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum AxisArg {
    /// X axis.
    X,
    /// Y axis.
    Y,
}

/// Axis selection for training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum AxisSel {
    /// X only.
    X,
    /// Y only.
    Y,
    /// Both axes.
    Both,
}

/// NN layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum VariantArg {
    /// Two 2-input networks, one per axis (eqs 6–7).
    Two,
    /// One 4-input, 2-output network (eq 5).
    One,
    /// Two networks whose inputs carry the hysteresis state (the reference and play offsets
    /// of it; a fresh one is first fitted to the identified model's inverse when one is held).
    State,
}
