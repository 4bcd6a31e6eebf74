//! `pas-cli wave`: the wave generator — a waveform per axis (sine, triangle, square with
//! smooth edges, or a table of points read from a CSV or JSON file), both axes on one clock,
//! for a number of cycles or until stopped. The arguments ([`RawWave`]), the table file
//! formats ([`read_table`]), the `wave` parameters they make, and the run: it waits for the
//! wave's end and prints its errors; Ctrl-C (or `pas-cli stop` from elsewhere) ends it early
//! and prints the errors so far, which is how a `--continuous` wave ends.
//!
//! Table files: CSV (or any text of numbers separated by commas, semicolons, tabs or
//! spaces), one column per axis that takes a table (x first when both do), one point per
//! line in µm; blank lines and `#` comments are skipped, and a first line of names (`x_um,
//! y_um`) is a header. JSON: an array of numbers (one column), an array of `[x, y]` pairs,
//! or an object with `x_um` and/or `y_um` arrays. Anything else is refused with the line
//! (CSV) or what was found (JSON), before anything is sent.

use crate::action::Global;
use crate::commands::{report, RESPONSE_MARGIN};
use crate::daemon::Daemon;
use crate::error::CliError;
use crate::sigint;
use anyhow::anyhow;
use clap::{Args, ValueEnum};
use pas_protocol::{
    AxisWaveParams, CommandName, ErrorBody, ErrorCode, NoParams, ParamValue, ServerLine,
    WaveParams, WaveResult, WaveShape, WaveStarted,
};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// A waveform's shape on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ShapeArg {
    /// offset + A·sin(2π f t + phase).
    Sine,
    /// Between offset ± A, 4·A·f µm/s on each slope.
    Triangle,
    /// Between offset ± A, with smooth (minimum-jerk) edges of --X-rise-s.
    Square,
    /// The points of --table at --rate points per second, repeated.
    Table,
}

impl From<ShapeArg> for WaveShape {
    fn from(s: ShapeArg) -> WaveShape {
        match s {
            ShapeArg::Sine => WaveShape::Sine,
            ShapeArg::Triangle => WaveShape::Triangle,
            ShapeArg::Square => WaveShape::Square,
            ShapeArg::Table => WaveShape::Table,
        }
    }
}

/// `wave` arguments.
#[derive(Debug, Args)]
#[command(allow_negative_numbers = true)]
pub struct RawWave {
    /// X's waveform (none: X holds where it is).
    #[arg(long, value_enum, value_name = "SHAPE")]
    pub x: Option<ShapeArg>,
    /// X's amplitude, µm (sine, triangle, square).
    #[arg(long, value_name = "UM", requires = "x")]
    pub x_amplitude_um: Option<f64>,
    /// X's frequency, Hz (sine, triangle, square).
    #[arg(long, value_name = "HZ", requires = "x")]
    pub x_freq_hz: Option<f64>,
    /// X's offset (the centre of a sine, triangle or square), µm [default: the workspace's
    /// centre; 0 for a table, whose points are positions].
    #[arg(long, value_name = "UM", requires = "x")]
    pub x_offset_um: Option<f64>,
    /// X's phase, degrees (0: starts at its offset, rising; 90: at its top).
    #[arg(long, value_name = "DEG", requires = "x")]
    pub x_phase_deg: Option<f64>,
    /// X's square edges, s [default: a tenth of the period; at most half of it].
    #[arg(long, value_name = "S", requires = "x")]
    pub x_rise_s: Option<f64>,
    /// Y's waveform (none: Y holds where it is).
    #[arg(long, value_enum, value_name = "SHAPE")]
    pub y: Option<ShapeArg>,
    /// Y's amplitude, µm.
    #[arg(long, value_name = "UM", requires = "y")]
    pub y_amplitude_um: Option<f64>,
    /// Y's frequency, Hz.
    #[arg(long, value_name = "HZ", requires = "y")]
    pub y_freq_hz: Option<f64>,
    /// Y's offset, µm [default as for X].
    #[arg(long, value_name = "UM", requires = "y")]
    pub y_offset_um: Option<f64>,
    /// Y's phase, degrees.
    #[arg(long, value_name = "DEG", requires = "y")]
    pub y_phase_deg: Option<f64>,
    /// Y's square edges, s.
    #[arg(long, value_name = "S", requires = "y")]
    pub y_rise_s: Option<f64>,
    /// The table of a `table` axis: a CSV (one column per table axis, x first) or JSON file
    /// of points in µm, at most 1024 per axis.
    #[arg(long, value_name = "FILE", requires = "rate")]
    pub table: Option<PathBuf>,
    /// Points per second of the table (both table axes).
    #[arg(long, value_name = "HZ", requires = "table")]
    pub rate: Option<f64>,
    /// Periods to run, in the longest of the axes' periods (fractions allowed).
    #[arg(
        long,
        value_name = "N",
        default_value_t = 1.0,
        conflicts_with = "continuous"
    )]
    pub cycles: f64,
    /// Run until Ctrl-C here or `pas-cli stop` (then print the errors so far).
    #[arg(long)]
    pub continuous: bool,
    /// Return once the wave has started (a `wave_done` event reports its end).
    #[arg(long)]
    pub no_wait: bool,
    /// Give up waiting after this many seconds [default: the daemon's, twice the run time
    /// with its ramps (track.ramp_cycles) plus 60 s; one hour when continuous].
    #[arg(long, value_name = "S")]
    pub timeout_s: Option<f64>,
}

fn usage(m: impl Into<String>) -> CliError {
    CliError::Usage(m.into())
}

/// The columns of a table file: one `Vec` per column, µm.
pub fn read_table(path: &Path) -> Result<Vec<Vec<f64>>, CliError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| usage(format!("cannot read the table {}: {e}", path.display())))?;
    let name = path.display();
    let is_json = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("json"))
        || text.trim_start().starts_with(['[', '{']);
    if is_json {
        let v: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| usage(format!("the table {name} is not valid JSON: {e}")))?;
        return json_columns(&v).map_err(|e| usage(format!("the table {name}: {e}")));
    }
    let mut cols: Vec<Vec<f64>> = Vec::new();
    let mut first = true;
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line
            .split([',', ';', '\t', ' '])
            .map(str::trim)
            .filter(|f| !f.is_empty())
            .collect();
        let nums: Vec<Option<f64>> = fields
            .iter()
            .map(|f| f.parse::<f64>().ok().filter(|v| v.is_finite()))
            .collect();
        if first && fields.iter().all(|f| f.parse::<f64>().is_err()) {
            // A header of names.
            first = false;
            cols = vec![Vec::new(); fields.len()];
            continue;
        }
        if first {
            cols = vec![Vec::new(); fields.len()];
            first = false;
        }
        if fields.len() != cols.len() {
            return Err(usage(format!(
                "the table {name}, line {}: {} columns, the first row has {}",
                i + 1,
                fields.len(),
                cols.len()
            )));
        }
        for (c, (n, f)) in nums.iter().zip(&fields).enumerate() {
            let Some(v) = n else {
                return Err(usage(format!(
                    "the table {name}, line {}: `{f}` is not a finite number (µm)",
                    i + 1
                )));
            };
            cols[c].push(*v);
        }
    }
    if cols.iter().all(Vec::is_empty) {
        return Err(usage(format!("the table {name} has no points")));
    }
    Ok(cols)
}

fn json_columns(v: &serde_json::Value) -> Result<Vec<Vec<f64>>, String> {
    use serde_json::Value;
    let nums = |a: &Value, what: &str| -> Result<Vec<f64>, String> {
        let arr = a
            .as_array()
            .ok_or_else(|| format!("`{what}` is not an array of numbers"))?;
        arr.iter()
            .enumerate()
            .map(|(i, p)| {
                p.as_f64()
                    .ok_or_else(|| format!("{what}[{i}] = {p} is not a number (µm)"))
            })
            .collect()
    };
    match v {
        Value::Array(a) if a.first().is_some_and(Value::is_array) => {
            let mut cols = vec![Vec::new(), Vec::new()];
            for (i, p) in a.iter().enumerate() {
                let pair = nums(p, &format!("point {i}"))?;
                if pair.len() != 2 {
                    return Err(format!("point {i} has {} values, not [x, y]", pair.len()));
                }
                cols[0].push(pair[0]);
                cols[1].push(pair[1]);
            }
            Ok(cols)
        }
        Value::Array(_) => Ok(vec![nums(v, "the points")?]),
        Value::Object(m) => {
            if let Some(k) = m.keys().find(|k| *k != "x_um" && *k != "y_um") {
                return Err(format!("unknown member `{k}` (x_um, y_um)"));
            }
            let mut cols = Vec::new();
            for k in ["x_um", "y_um"] {
                if let Some(a) = m.get(k) {
                    cols.push(nums(a, k)?);
                }
            }
            if cols.is_empty() {
                return Err("neither `x_um` nor `y_um`".into());
            }
            Ok(cols)
        }
        _ => Err("expected an array of points or an object with x_um / y_um".into()),
    }
}

/// The `wave` parameters of the arguments (the table file read now).
pub fn params(w: RawWave) -> Result<WaveParams, CliError> {
    if w.x.is_none() && w.y.is_none() {
        return Err(usage(
            "give a waveform: --x SHAPE and/or --y SHAPE (sine, triangle, square, table)",
        ));
    }
    let tables = [w.x, w.y]
        .iter()
        .filter(|s| **s == Some(ShapeArg::Table))
        .count();
    let mut columns = match (&w.table, tables) {
        (Some(_), 0) => return Err(usage("--table needs an axis of shape table (--x table)")),
        (None, n) if n > 0 => {
            return Err(usage(
                "a table axis needs --table FILE and --rate HZ (points per second)",
            ))
        }
        (Some(p), n) => {
            let cols = read_table(p)?;
            if cols.len() != n {
                return Err(usage(format!(
                    "the table {} has {} column(s); {n} axis(es) take a table (x first)",
                    p.display(),
                    cols.len()
                )));
            }
            cols.into_iter()
        }
        (None, _) => Vec::new().into_iter(),
    };
    let mut axis = |shape: Option<ShapeArg>,
                    name: &str,
                    amplitude: Option<f64>,
                    freq: Option<f64>,
                    offset: Option<f64>,
                    phase: Option<f64>,
                    rise: Option<f64>|
     -> Result<Option<AxisWaveParams>, CliError> {
        let Some(shape) = shape else {
            return Ok(None);
        };
        let table = shape == ShapeArg::Table;
        if table && (amplitude.is_some() || freq.is_some()) {
            return Err(usage(format!(
                "a table takes --table and --rate, not --{name}-amplitude-um or --{name}-freq-hz"
            )));
        }
        if !table && (amplitude.is_none() || freq.is_none()) {
            return Err(usage(format!(
                "--{name} {} needs --{name}-amplitude-um and --{name}-freq-hz",
                WaveShape::from(shape).as_str()
            )));
        }
        if rise.is_some() && shape != ShapeArg::Square {
            return Err(usage(format!("--{name}-rise-s is for a square")));
        }
        Ok(Some(AxisWaveParams {
            shape: shape.into(),
            amplitude_um: amplitude,
            frequency_hz: freq,
            rise_s: rise,
            points_um: if table { columns.next() } else { None },
            rate_hz: if table { w.rate } else { None },
            offset_um: offset,
            phase_deg: phase,
        }))
    };
    let x = axis(
        w.x,
        "x",
        w.x_amplitude_um,
        w.x_freq_hz,
        w.x_offset_um,
        w.x_phase_deg,
        w.x_rise_s,
    )?;
    let y = axis(
        w.y,
        "y",
        w.y_amplitude_um,
        w.y_freq_hz,
        w.y_offset_um,
        w.y_phase_deg,
        w.y_rise_s,
    )?;
    let p = WaveParams {
        x,
        y,
        cycles: (!w.continuous).then_some(w.cycles),
        continuous: w.continuous,
        wait: !w.no_wait,
        timeout_s: w.timeout_s,
    };
    pas_protocol::params::Validate::validate(&p).map_err(|e| usage(e.to_string()))?;
    Ok(p)
}

/// Runs the wave: waits for its end (Ctrl-C stops it) and prints its errors.
pub fn run(d: &mut Daemon, global: &Global, p: WaveParams) -> Result<(), CliError> {
    // A table faster than the daemon's loop: refused before anything is sent.
    p.check_loop_rate(d.rate_hz())
        .map_err(|e| usage(format!("--rate: {e}")))?;
    if !p.wait {
        let r: WaveStarted = d.call_timeout(CommandName::Wave, &p, RESPONSE_MARGIN)?;
        report(global, &r, || match r.duration_s {
            Some(s) => format!("wave started: {s} s of cycles (a wave_done event ends it)"),
            None => "continuous wave started: it runs until `pas-cli stop`".into(),
        });
        return Ok(());
    }
    let timeout_s = match p.timeout_s {
        Some(t) => t,
        None => {
            // The daemon's own default: it ramps the wave over its track.ramp_cycles.
            let ramp_cycles = match p.cycles() {
                Some(_) => match d.with(|c| c.param_get("track.ramp_cycles"))?.value {
                    ParamValue::Number(v) => v,
                    other => {
                        return Err(CliError::Failed(anyhow!(
                            "the daemon's track.ramp_cycles is {other}, not a number"
                        )))
                    }
                },
                None => 0.0,
            };
            pas_protocol::default_wave_timeout_s(p.cycles(), p.period_s(), ramp_cycles)
        }
    };
    let timeout = Duration::from_secs_f64(timeout_s) + RESPONSE_MARGIN;
    sigint::install();
    let id = d.send(CommandName::Wave, &p)?;
    let give_up = Instant::now() + timeout;
    let mut stop_sent = false;
    if !global.json && p.continuous {
        eprintln!("pas-cli: the wave runs until Ctrl-C (or `pas-cli stop`)");
    }
    let r = loop {
        if sigint::interrupted() && !stop_sent {
            eprintln!();
            eprintln!("pas-cli: Ctrl-C: stopping the wave");
            d.send(CommandName::Stop, &NoParams {})?;
            stop_sent = true;
        }
        if Instant::now() > give_up {
            return Err(CliError::Failed(anyhow!(
                "no response from the daemon within {:.0} s",
                timeout.as_secs_f64()
            )));
        }
        let Some(ServerLine::Response(r)) = d.next_line(Duration::from_millis(200))? else {
            continue;
        };
        if r.id != Some(id) {
            continue;
        }
        if !r.ok {
            let e = r.error.unwrap_or_else(|| {
                ErrorBody::new(ErrorCode::Internal, "failed response without error")
            });
            return Err(CliError::Refused {
                code: e.code.as_str().to_string(),
                message: e.message,
            });
        }
        let v = r.result.unwrap_or_default();
        break serde_json::from_value::<WaveResult>(v).map_err(|e| {
            CliError::Failed(anyhow!("the daemon's result of `wave` is malformed: {e}"))
        })?;
    };
    report(global, &r, || {
        format!(
            "wave {} after {:.2} cycles: error max [{:.3}, {:.3}] µm, rms [{:.3}, {:.3}] µm (x, y)",
            if r.stopped { "stopped" } else { "done" },
            r.cycles,
            r.max_error_um[0],
            r.max_error_um[1],
            r.rms_error_um[0],
            r.rms_error_um[1]
        )
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table_of(name: &str, text: &str) -> Result<Vec<Vec<f64>>, CliError> {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        read_table(&p)
    }

    #[test]
    fn tables_are_read_from_csv_and_json_or_refused_with_the_line() {
        assert_eq!(
            table_of("t.csv", "# a comment\nx_um, y_um\n1, 2\n\n3;4\n").unwrap(),
            vec![vec![1.0, 3.0], vec![2.0, 4.0]]
        );
        assert_eq!(
            table_of("t.csv", "9.5\n10\n").unwrap(),
            vec![vec![9.5, 10.0]]
        );
        assert_eq!(
            table_of("t.json", "[[1, 2], [3, 4]]").unwrap(),
            vec![vec![1.0, 3.0], vec![2.0, 4.0]]
        );
        assert_eq!(
            table_of("t.json", r#"{"y_um": [5, 6]}"#).unwrap(),
            vec![vec![5.0, 6.0]]
        );
        let e = table_of("t.csv", "1\n2\nten\n").unwrap_err().to_string();
        assert!(e.contains("line 3: `ten` is not a finite number"), "{e}");
        let e = table_of("t.csv", "1,2\n3\n").unwrap_err().to_string();
        assert!(e.contains("line 2: 1 columns, the first row has 2"), "{e}");
        let e = table_of("t.csv", "1\nnan\n").unwrap_err().to_string();
        assert!(e.contains("line 2"), "{e}");
        let e = table_of("t.json", r#"[1, "a"]"#).unwrap_err().to_string();
        assert!(e.contains("the points[1]"), "{e}");
    }
}
