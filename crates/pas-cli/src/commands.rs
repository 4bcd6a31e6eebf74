//! The daemon commands: each validated [`Action`] becomes protocol requests, built from the
//! protocol's own parameter types and read back as its result types ([`pas_protocol`]) so a
//! field name cannot drift, and its result is printed short for people or as exactly one JSON
//! object with `--json`.

use crate::action::{Action, Global, Trajectory, Variant, Wait};
use crate::daemon::Daemon;
use crate::error::CliError;
use crate::{output, sigint};
use anyhow::{anyhow, Context};
use pas_protocol::event::Event;
use pas_protocol::{
    axes_list, Axes, CalibrateParams, CalibrateReply, CommandName, ErrorBody, ErrorCode,
    MoveParams, NoParams, RecordStartParams, Response, ServerLine, TrackParams, TrackReply,
    TrackShape, TrainEndReason, TrainParams, DEFAULT_CALIBRATE_TIMEOUT_S,
};
use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::Value;
use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

/// Extra time granted beyond a command's own duration before the CLI gives up waiting for
/// the response (the daemon answers at the end of a wait, a trajectory or a calibration).
pub(crate) const RESPONSE_MARGIN: Duration = Duration::from_secs(10);

/// How long `train` waits for `train_done` after asking the daemon to stop.
const TRAIN_STOP_GRACE: Duration = Duration::from_secs(10);

/// Poll interval for Ctrl-C while streaming.
const POLL: Duration = Duration::from_millis(200);

/// Prints one JSON object on stdout.
fn print_json<T: Serialize>(v: &T) {
    println!(
        "{}",
        serde_json::to_string(v).expect("results always serialize")
    );
}

/// Runs an action that talks to the daemon.
pub fn run(global: &Global, action: Action) -> Result<(), CliError> {
    let mut d = Daemon::connect(global)?;
    match action {
        Action::Status => {
            let s = d.with(|c| c.status())?;
            if global.json {
                print_json(&s);
            } else {
                print!("{}", output::status_human(&s));
            }
        }
        Action::Move {
            target_um,
            relative,
            wait,
        } => run_move(&mut d, global, target_um, relative, wait)?,
        Action::Drive { duty } => {
            let r = d.with(|c| c.drive(duty))?;
            report(global, &r, || {
                format!("driving open loop, duty {}", fmt_pair(r.duty, 3))
            });
        }
        Action::Mode(mode) => {
            let r = d.with(|c| c.set_mode(mode))?;
            report(global, &r, || format!("mode {}", r.mode));
        }
        Action::Servo(on) => {
            let r = d.with(|c| c.servo(on))?;
            report(global, &r, || {
                format!("servo {}", if r.servo { "on" } else { "off" })
            });
        }
        Action::Stop => {
            let r = d.with(|c| c.stop())?;
            report(global, &r, || {
                format!("stopped at {} µm", fmt_pair(r.position_um, 3))
            });
        }
        Action::Reset => {
            let r = d.with(|c| c.reset())?;
            report(global, &r, || "fault cleared (servo off)".into());
        }
        Action::Track(t) => run_track(&mut d, global, t)?,
        Action::Wave(p) => crate::wave::run(&mut d, global, *p)?,
        Action::Scan(p) => crate::scan::run(&mut d, global, &p)?,
        Action::LearnTrack { traj, learn } => crate::learn::run(&mut d, global, traj, learn)?,
        Action::Train {
            seconds,
            axes,
            variant,
        } => run_train(&mut d, global, seconds, axes, variant)?,
        Action::Save(None) => {
            let r = d.with(|c| c.save())?;
            report(global, &r, || {
                format!("weights saved on the daemon host: {}", r.path)
            });
        }
        Action::Save(Some(path)) => {
            // Refused like the daemon's own `save`: untrained weights are not worth a file.
            let doc = d.with(|c| {
                let doc = c.weights_get()?;
                // Worth a file: trained networks, a learned correction or a hysteresis model
                // (saved with them), as the daemon's own `save` has it.
                if doc["trained"] != serde_json::Value::Bool(true)
                    && doc.get("learned").is_none()
                    && doc.get("hysteresis").is_none()
                {
                    return Err(pas_protocol::client::ClientError::Refused {
                        cmd: CommandName::Save.as_str().into(),
                        code: ErrorCode::NotTrained,
                        message: pas_protocol::error::NOTHING_TO_SAVE.into(),
                        during: None,
                    });
                }
                Ok(doc)
            })?;
            let mut text = serde_json::to_string_pretty(&doc).map_err(anyhow::Error::from)?;
            text.push('\n');
            write_file_atomic(&path, text.as_bytes())
                .with_context(|| format!("writing {}", path.display()))?;
            #[derive(Serialize)]
            struct Written {
                path: String,
                bytes: usize,
            }
            let r = Written {
                path: path.display().to_string(),
                bytes: text.len(),
            };
            report(global, &r, || {
                format!("weights written to {}", path.display())
            });
        }
        Action::Load(path) => {
            let text = std::fs::read_to_string(&path)
                .with_context(|| format!("reading {}", path.display()))?;
            let weights: Value = serde_json::from_str(&text)
                .with_context(|| format!("{} is not a JSON weights document", path.display()))?;
            let residual = output::hysteresis_residual_human(&weights);
            let r = d.with(|c| c.weights_put(weights))?;
            report(global, &r, || {
                let with = if r.learned {
                    " (with a learned correction: `track ... --learned`)"
                } else {
                    ""
                };
                let model = if r.hysteresis {
                    format!(" (with a hysteresis model: `mode pi-pim`; {residual})")
                } else {
                    String::new()
                };
                format!("weights loaded from {}{with}{model}", path.display())
            });
        }
        Action::RecordStart(name) => {
            let name = name.unwrap_or_else(default_record_name);
            let r = d.with(|c| {
                c.record_start(&RecordStartParams {
                    name,
                    decimation: None,
                })
            })?;
            report(global, &r, || format!("recording to {}", r.path));
        }
        Action::RecordStop => {
            let r = d.with(|c| c.record_stop())?;
            report(global, &r, || {
                format!(
                    "recorded {} samples ({} dropped) to {}",
                    r.samples_written, r.dropped_samples, r.path
                )
            });
        }
        Action::Record(a) => crate::record::run(&mut d, global, a)?,
        Action::Param(a) => crate::param::run(&mut d, global, a)?,
        Action::Calibrate { hysteresis, axes } => {
            let timeout_s = DEFAULT_CALIBRATE_TIMEOUT_S;
            let r: CalibrateReply = request_stoppable(
                &mut d,
                CommandName::Calibrate,
                &CalibrateParams {
                    wait: true,
                    timeout_s: Some(timeout_s),
                    hysteresis,
                    axes: if hysteresis { axes_list(axes) } else { None },
                },
                Duration::from_secs_f64(timeout_s) + RESPONSE_MARGIN,
                if hysteresis {
                    "the hysteresis sweep"
                } else {
                    "the calibration"
                },
            )?;
            match r {
                CalibrateReply::Done(r) => report(global, &r, || output::lffc_human(&r.lffc)),
                CalibrateReply::Hysteresis(r) => {
                    report(global, &r, || output::hysteresis_human(&r))
                }
                CalibrateReply::Started(_) => {
                    return Err(CliError::Failed(anyhow!(
                        "the daemon answered a waiting calibrate with a start"
                    )))
                }
            }
        }
        Action::Identify { axes, apply, out } => {
            let timeout_s = pas_protocol::DEFAULT_IDENTIFY_TIMEOUT_S;
            let r: pas_protocol::IdentifyResult = request_stoppable(
                &mut d,
                CommandName::Identify,
                &pas_protocol::IdentifyParams {
                    axes: pas_protocol::axes_list(axes),
                    apply,
                    timeout_s: Some(timeout_s),
                },
                Duration::from_secs_f64(timeout_s) + RESPONSE_MARGIN,
                "the identification",
            )?;
            crate::identify::finish(global, &r, apply, out.as_deref())?;
        }
        Action::Reference { axes, timeout_s } => {
            let r: pas_protocol::ReferenceResult = request_stoppable(
                &mut d,
                CommandName::Reference,
                &pas_protocol::ReferenceParams {
                    axes: pas_protocol::axes_list(axes),
                    timeout_s,
                },
                // The daemon answers when its own limit passes; without one given, it is the
                // daemon's default, at most the longest wait the protocol allows.
                Duration::from_secs_f64(timeout_s.unwrap_or(pas_protocol::params::MAX_WAIT_S))
                    + RESPONSE_MARGIN,
                "the reference run",
            )?;
            report(global, &r, || {
                let names = ["x", "y"];
                let done: Vec<String> = (0..2)
                    .filter(|&a| r.axes[a])
                    .map(|a| format!("{} shifted by {:+.3} µm", names[a], r.shift_um[a]))
                    .collect();
                format!(
                    "referenced: {}; now at {} µm",
                    done.join(", "),
                    fmt_pair(r.position_um, 3)
                )
            });
        }
        Action::Watch { rate_hz, count } => run_watch(&mut d, global, rate_hz, count)?,
        Action::Plot { .. } | Action::Experiment { .. } => {
            unreachable!("offline actions do not connect")
        }
    }
    Ok(())
}

/// Writes `bytes` to `path` atomically: a temporary file in the same directory
/// (`tempfile`), `fsync`, rename over `path`, `fsync` of the directory. A crash leaves the old
/// file or the new one, never a torn one.
pub fn write_file_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let mut tmp = tempfile::Builder::new()
        .prefix(".pas-cli.tmp.")
        .tempfile_in(dir)?;
    tmp.write_all(bytes)?;
    tmp.as_file().sync_all()?;
    tmp.persist(path).map_err(|e| e.error)?;
    std::fs::File::open(dir)?.sync_all()
}

/// Prints a result: the object itself with `--json`, else the human line.
pub(crate) fn report<T: Serialize>(global: &Global, r: &T, human: impl FnOnce() -> String) {
    if global.json {
        print_json(r);
    } else {
        println!("{}", human());
    }
}

fn fmt_pair(v: Axes<f64>, decimals: usize) -> String {
    format!("[{:.decimals$}, {:.decimals$}]", v[0], v[1])
}

fn run_move(
    d: &mut Daemon,
    global: &Global,
    target_um: Axes<Option<f64>>,
    relative: bool,
    wait: Option<Wait>,
) -> Result<(), CliError> {
    let mut params = if relative {
        MoveParams::by(target_um)
    } else {
        MoveParams::to(target_um)
    };
    if let Some(w) = wait {
        params = params.waiting(w.tolerance_um, w.timeout_s);
    }
    let timeout = wait.map_or(crate::daemon::RESPONSE_TIMEOUT, |w| {
        Duration::from_secs_f64(w.timeout_s) + RESPONSE_MARGIN
    });
    let r: pas_protocol::MoveResult = d.call_timeout(CommandName::Move, &params, timeout)?;
    let Some(w) = wait else {
        report(global, &r, || {
            // The daemon's targets: a relative move's resolved, absolute ones.
            let moved = [0, 1].map(|a| target_um[a].map(|_| r.target_um[a]));
            format!("moving to {} µm", fmt_target(moved))
        });
        return Ok(());
    };
    let human = || {
        let settle = r
            .settle_s
            .map_or(String::new(), |s| format!(" (settle {:.1} ms)", s * 1e3));
        format!(
            "{} at {} µm after {:.3} s{settle}",
            if r.settled { "settled" } else { "NOT settled" },
            fmt_pair(r.position_um, 3),
            r.elapsed_s
        )
    };
    if r.settled {
        report(global, &r, human);
        return Ok(());
    }
    if !global.json {
        println!("{}", human());
    }
    let window = w
        .tolerance_um
        .map_or("the on-target window".to_string(), |t| format!("{t} µm"));
    Err(CliError::Unmet {
        code: "not_settled",
        message: format!(
            "not on target within {window} after {} s (the move goes on)",
            w.timeout_s
        ),
        result: serde_json::to_value(r).expect("results always serialize"),
    })
}

fn fmt_target(t: Axes<Option<f64>>) -> String {
    let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v}"));
    format!("[{}, {}]", f(t[0]), f(t[1]))
}

fn run_track(d: &mut Daemon, global: &Global, t: Trajectory) -> Result<(), CliError> {
    let params = track_params(t);
    let timeout = Duration::from_secs_f64(params.duration_s().min(3600.0)) + RESPONSE_MARGIN;
    let r: TrackReply =
        request_stoppable(d, CommandName::Track, &params, timeout, "the trajectory")?;
    let TrackReply::Done(r) = r else {
        return Err(CliError::Failed(anyhow!(
            "the daemon answered a waiting track with a start"
        )));
    };
    report(global, &r, || {
        format!(
            "tracking error max {} µm, rms {} µm (x, y)",
            fmt_pair(r.max_error_um, 3),
            fmt_pair(r.rms_error_um, 3)
        )
    });
    Ok(())
}

/// The `track` parameters of a trajectory (waiting, no learning).
pub(crate) fn track_params(t: Trajectory) -> TrackParams {
    match t {
        Trajectory::Circle {
            radius_um,
            freq_hz,
            cycles,
            center_um,
        } => TrackParams {
            shape: TrackShape::Circle,
            center_um,
            radius_um: Some(radius_um),
            amplitude_um: None,
            frequency_hz: freq_hz,
            cycles: Some(f64::from(cycles)),
            axes: None,
            wait: true,
            learn: false,
            learned: false,
        },
        Trajectory::Sine {
            amplitude_um,
            freq_hz,
            axes,
            center_um,
            cycles,
        } => TrackParams {
            shape: TrackShape::Sine,
            center_um,
            radius_um: None,
            amplitude_um: Some(amplitude_um),
            frequency_hz: freq_hz,
            cycles: Some(cycles),
            axes: axes_list(axes),
            wait: true,
            learn: false,
            learned: false,
        },
    }
}

/// Sends a command that waits in the daemon (`track`, `calibrate`) and waits up to `timeout`
/// for its result. Ctrl-C sends `stop` on the same connection (the daemon reads it while
/// the command waits, and it ends the command); the run then ends with
/// [`CliError::Interrupted`] (exit 130) once the daemon has confirmed the stop.
pub(crate) fn request_stoppable<T: DeserializeOwned>(
    d: &mut Daemon,
    name: CommandName,
    params: &impl Serialize,
    timeout: Duration,
    what: &str,
) -> Result<T, CliError> {
    request_stoppable_with(d, name, params, timeout, what, |_| {})
}

/// [`request_stoppable`], with `on_event` called on every event line that arrives while
/// the command waits.
pub(crate) fn request_stoppable_with<T: DeserializeOwned>(
    d: &mut Daemon,
    name: CommandName,
    params: &impl Serialize,
    timeout: Duration,
    what: &str,
    mut on_event: impl FnMut(&Event),
) -> Result<T, CliError> {
    sigint::install();
    let id = d.send(name, params)?;
    let give_up = Instant::now() + timeout;
    let mut stop: Option<(i64, Instant)> = None;
    let mut result: Option<Result<Value, CliError>> = None;
    loop {
        if sigint::interrupted() && stop.is_none() {
            eprintln!();
            eprintln!("pas-cli: Ctrl-C: stopping {what}");
            stop = Some((d.send(CommandName::Stop, &NoParams {})?, Instant::now()));
        }
        match (&result, stop) {
            (Some(_), None) => break,
            (_, Some((_, at))) if at.elapsed() > RESPONSE_MARGIN => {
                return Err(CliError::Failed(anyhow!(
                    "the daemon did not confirm the stop of {what}"
                )))
            }
            (None, None) if Instant::now() > give_up => {
                return Err(CliError::Failed(anyhow!(
                    "no response from the daemon within {:.0} s",
                    timeout.as_secs_f64()
                )))
            }
            _ => {}
        }
        let Some(line) = d.next_line(POLL)? else {
            continue;
        };
        let r = match line {
            ServerLine::Response(r) => r,
            ServerLine::Event(e) => {
                on_event(&e);
                continue;
            }
            _ => continue,
        };
        if r.id == Some(id) {
            result = Some(response_result(r));
        } else if stop.is_some_and(|(s, _)| r.id == Some(s)) {
            response_result(r)?;
            return Err(CliError::Interrupted(format!("{what} was stopped")));
        }
    }
    let value = result.expect("the loop ends with a result")?;
    serde_json::from_value(value)
        .map_err(|e| CliError::Failed(anyhow!("the daemon's result of `{name}` is malformed: {e}")))
}

fn response_result(r: Response) -> Result<Value, CliError> {
    if r.ok {
        Ok(r.result.unwrap_or(Value::Null))
    } else {
        let e = r.error.unwrap_or_else(|| {
            ErrorBody::new(ErrorCode::Internal, "failed response without error")
        });
        Err(match e.during {
            Some(during) if e.code == ErrorCode::Fault => CliError::Faulted {
                during,
                message: e.message,
            },
            _ => CliError::Refused {
                code: e.code.as_str().to_string(),
                message: e.message,
            },
        })
    }
}

/// One line of training progress on stderr (overwritten in place on a terminal).
fn progress_line(
    sse: Option<Axes<f64>>,
    measurements: u64,
    elapsed_s: f64,
    budget_s: f64,
) -> String {
    const WIDTH: usize = 24;
    let frac = (elapsed_s / budget_s).clamp(0.0, 1.0);
    let filled = (frac * WIDTH as f64).round() as usize;
    format!(
        "[{}{}] {:5.1}/{:.0} s  SSE x {}  y {}  ({measurements} measurements)",
        "#".repeat(filled),
        ".".repeat(WIDTH - filled),
        elapsed_s,
        budget_s,
        fmt_sse(sse.map(|s| s[0])),
        fmt_sse(sse.map(|s| s[1])),
    )
}

fn fmt_sse(v: Option<f64>) -> String {
    v.map_or_else(|| "-".into(), |s| format!("{s:.4} µm²"))
}

/// What `train` prints at the end (`--json`: this object).
#[derive(Debug, Serialize)]
struct TrainSummary {
    /// The last SSE per axis.
    sse: Axes<f64>,
    /// Measurements, from the last `train_progress` (`train_done` does not carry them).
    measurements: u64,
    /// Why training ended.
    reason: TrainEndReason,
}

fn run_train(
    d: &mut Daemon,
    global: &Global,
    seconds: f64,
    axes: Axes<bool>,
    variant: Option<Variant>,
) -> Result<(), CliError> {
    sigint::install();
    let params = TrainParams {
        budget_s: seconds,
        axes: axes_list(axes),
        variant: variant.map(Variant::nn_variant),
    };
    let started = d.with(|c| c.train(&params))?;
    if started.fresh_layout {
        eprintln!(
            "pas-cli: the daemon switched to the `{}` NN layout; training starts from untrained weights",
            variant.map_or("?", Variant::as_str)
        );
    }
    if let Some(rms) = started.prefit_rms_duty {
        eprintln!(
            "pas-cli: the `state` NN was first fitted to the hysteresis model's inverse (RMS x {:.4}, y {:.4} duty); the training refines it",
            rms[0], rms[1]
        );
    }
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut measurements = 0u64;
    let mut stop_sent: Option<Instant> = None;
    // The daemon's budget is in plant time, which runs with the wall clock in the daemon;
    // give it the budget plus a margin before concluding the daemon went quiet.
    let give_up = Instant::now() + Duration::from_secs_f64(seconds) + Duration::from_secs(60);
    let done = loop {
        if sigint::interrupted() && stop_sent.is_none() {
            eprintln!();
            eprintln!("pas-cli: stopping the training (weights learned so far are kept)");
            d.with(|c| c.train_stop())?;
            stop_sent = Some(Instant::now());
        }
        if let Some(t) = stop_sent {
            if t.elapsed() > TRAIN_STOP_GRACE {
                return Err(CliError::Failed(anyhow!(
                    "the daemon did not confirm the end of the training"
                )));
            }
        }
        if Instant::now() > give_up {
            return Err(CliError::Failed(anyhow!(
                "no end of training from the daemon within the budget"
            )));
        }
        let Some(ev) = d.next_event(POLL)? else {
            continue;
        };
        match ev {
            Event::TrainProgress(p) => {
                measurements = p.measurements;
                let line = progress_line(Some(p.sse), measurements, p.elapsed_s, seconds);
                let mut err = std::io::stderr().lock();
                if tty {
                    let _ = write!(err, "\r{line}");
                } else {
                    let _ = writeln!(err, "{line}");
                }
                let _ = err.flush();
            }
            Event::TrainDone(done) => break done,
            Event::Fault(f) => {
                return Err(CliError::Faulted {
                    during: "training".into(),
                    message: f.fault.to_string(),
                })
            }
            _ => {}
        }
    };
    if tty {
        eprintln!();
    }
    let out = TrainSummary {
        sse: done.sse,
        measurements,
        reason: done.reason,
    };
    report(global, &out, || {
        format!(
            "training done ({}): SSE x {}  y {}, {measurements} measurements",
            done.reason,
            fmt_sse(Some(done.sse[0])),
            fmt_sse(Some(done.sse[1])),
        )
    });
    Ok(())
}

fn run_watch(
    d: &mut Daemon,
    global: &Global,
    rate_hz: f64,
    count: Option<u64>,
) -> Result<(), CliError> {
    sigint::install();
    d.with(|c| c.subscribe(rate_hz))?;
    let mut seen = 0u64;
    let quiet_limit = Duration::from_secs_f64(5.0 + 3.0 / rate_hz);
    let mut last = Instant::now();
    while !sigint::interrupted() && count.is_none_or(|c| seen < c) {
        let Some(ev) = d.next_event(POLL)? else {
            if last.elapsed() > quiet_limit {
                return Err(CliError::Failed(anyhow!(
                    "no status from the daemon for {:.0} s",
                    quiet_limit.as_secs_f64()
                )));
            }
            continue;
        };
        let Event::Status(status) = ev else {
            continue;
        };
        last = Instant::now();
        seen += 1;
        if global.json {
            print_json(&status);
        } else {
            println!("{}", output::status_line(&status));
        }
    }
    Ok(())
}

/// A default recording name: `rec-YYYYMMDD-HHMMSS` (UTC).
pub fn default_record_name() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (y, m, day) = civil_from_days((secs / 86_400) as i64);
    let s = secs % 86_400;
    format!(
        "rec-{y:04}{m:02}{day:02}-{:02}{:02}{:02}",
        s / 3600,
        (s / 60) % 60,
        s % 60
    )
}

/// Gregorian date from days since 1970-01-01 (H. Hinnant's algorithm).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn civil_dates() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(19_723), (2024, 1, 1));
        assert_eq!(civil_from_days(11_016), (2000, 2, 29));
        let n = default_record_name();
        assert!(pas_protocol::validate_file_name(&n).is_ok(), "{n}");
    }

    #[test]
    fn progress_line_shows_sse_per_axis() {
        let l = progress_line(Some([0.5, 0.25]), 1500, 30.0, 60.0);
        assert!(l.contains("SSE x 0.5000 µm²  y 0.2500 µm²"), "{l}");
        assert!(l.contains("############............"), "{l}");
        assert!(l.contains("1500 measurements"));
    }
}
