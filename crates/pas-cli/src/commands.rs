//! The daemon commands: each validated [`Action`] becomes protocol requests, built from the
//! protocol's own parameter types ([`pas_daemon::protocol`]) so a field name cannot drift, and
//! its result is printed short for people or as exactly one JSON object with `--json`.

use crate::action::{Action, Global, Trajectory, Variant, Wait};
use crate::daemon::Daemon;
use crate::error::CliError;
use crate::{output, sigint};
use anyhow::{anyhow, Context};
use pas_core::Axes;
use pas_daemon::protocol::{
    AxisName, CalibrateParams, DriveParams, ErrorBody, ErrorCode, ModeParams, MoveParams,
    RecordStartParams, Response, ServerLine, ServoParams, SubscribeParams, TrackParams, TrackShape,
    TrainParams, WeightsPutParams, DEFAULT_CALIBRATE_TIMEOUT_S,
};
use serde::Serialize;
use serde_json::{json, Value};
use std::io::Write;
use std::time::{Duration, Instant};

/// Extra time granted beyond a command's own duration before the CLI gives up waiting for
/// the response (the daemon answers at the end of a wait, a trajectory or a calibration).
const RESPONSE_MARGIN: Duration = Duration::from_secs(10);

/// How long `train` waits for `train_done` after asking the daemon to stop.
const TRAIN_STOP_GRACE: Duration = Duration::from_secs(10);

/// Poll interval for Ctrl-C while streaming.
const POLL: Duration = Duration::from_millis(200);

fn to_value<T: Serialize>(p: &T) -> Value {
    serde_json::to_value(p).expect("protocol parameters always serialize")
}

fn axes_list(mask: Axes<bool>) -> Option<Vec<AxisName>> {
    match mask {
        [true, true] => None,
        [true, false] => Some(vec![AxisName::X]),
        [false, true] => Some(vec![AxisName::Y]),
        [false, false] => Some(vec![]),
    }
}

/// Prints one JSON object on stdout.
fn print_json(v: &Value) {
    println!("{v}");
}

/// Runs an action that talks to the daemon.
pub fn run(global: &Global, action: Action) -> Result<(), CliError> {
    let mut d = Daemon::connect(global)?;
    match action {
        Action::Status => {
            let s = d.request("status", Value::Null)?;
            if global.json {
                print_json(&s);
            } else {
                print!("{}", output::status_human(&s));
            }
        }
        Action::Move { target_um, wait } => run_move(&mut d, global, target_um, wait)?,
        Action::Drive { duty } => {
            let r = d.request("drive", to_value(&DriveParams { duty }))?;
            report(global, &r, || {
                format!("driving open loop, duty {}", fmt_pair(&r["duty"], 3))
            });
        }
        Action::Mode(mode) => {
            let r = d.request("mode", to_value(&ModeParams { mode }))?;
            report(global, &r, || {
                format!("mode {}", r["mode"].as_str().unwrap_or("?"))
            });
        }
        Action::Servo(on) => {
            let r = d.request("servo", to_value(&ServoParams { on }))?;
            report(global, &r, || {
                format!("servo {}", if r["servo"] == true { "on" } else { "off" })
            });
        }
        Action::Stop => {
            let r = d.request("stop", Value::Null)?;
            report(global, &r, || {
                format!("stopped at {} µm", fmt_pair(&r["position_um"], 3))
            });
        }
        Action::Reset => {
            let r = d.request("reset", Value::Null)?;
            report(global, &r, || "fault cleared (servo off)".into());
        }
        Action::Track(t) => run_track(&mut d, global, t)?,
        Action::Train {
            seconds,
            axes,
            variant,
        } => run_train(&mut d, global, seconds, axes, variant)?,
        Action::Save(None) => {
            let r = d.request("save", Value::Null)?;
            report(global, &r, || {
                format!(
                    "weights saved on the daemon host: {}",
                    r["path"].as_str().unwrap_or("?")
                )
            });
        }
        Action::Save(Some(path)) => {
            let doc = d.request("weights_get", Value::Null)?;
            let mut text = serde_json::to_string_pretty(&doc).map_err(anyhow::Error::from)?;
            text.push('\n');
            pas_daemon::state::write_file_atomic(&path, text.as_bytes())
                .with_context(|| format!("writing {}", path.display()))?;
            let r = json!({"path": path.display().to_string(), "bytes": text.len()});
            report(global, &r, || {
                format!("weights written to {}", path.display())
            });
        }
        Action::Load(path) => {
            let text = std::fs::read_to_string(&path)
                .with_context(|| format!("reading {}", path.display()))?;
            let weights: Value = serde_json::from_str(&text)
                .with_context(|| format!("{} is not a JSON weights document", path.display()))?;
            let r = d.request("weights_put", to_value(&WeightsPutParams { weights }))?;
            report(global, &r, || {
                format!("weights loaded from {}", path.display())
            });
        }
        Action::RecordStart(name) => {
            let name = name.unwrap_or_else(default_record_name);
            let r = d.request(
                "record_start",
                to_value(&RecordStartParams {
                    name,
                    decimation: None,
                }),
            )?;
            report(global, &r, || {
                format!("recording to {}", r["path"].as_str().unwrap_or("?"))
            });
        }
        Action::RecordStop => {
            let r = d.request("record_stop", Value::Null)?;
            report(global, &r, || {
                format!(
                    "recorded {} samples ({} dropped) to {}",
                    r["samples_written"],
                    r["dropped_samples"],
                    r["path"].as_str().unwrap_or("?")
                )
            });
        }
        Action::Calibrate => {
            let timeout_s = DEFAULT_CALIBRATE_TIMEOUT_S;
            let r = request_stoppable(
                &mut d,
                "calibrate",
                to_value(&CalibrateParams {
                    wait: true,
                    timeout_s: Some(timeout_s),
                }),
                Duration::from_secs_f64(timeout_s) + RESPONSE_MARGIN,
                "the calibration",
            )?;
            report(global, &r, || output::lffc_human(&r["lffc"]));
        }
        Action::Watch { rate_hz, count } => run_watch(&mut d, global, rate_hz, count)?,
        Action::Plot { .. } | Action::Experiment { .. } => {
            unreachable!("offline actions do not connect")
        }
    }
    Ok(())
}

/// Prints a result: the object itself with `--json`, else the human line.
fn report(global: &Global, r: &Value, human: impl FnOnce() -> String) {
    if global.json {
        print_json(r);
    } else {
        println!("{}", human());
    }
}

fn fmt_pair(v: &Value, decimals: usize) -> String {
    match v.as_array().map(|a| a.as_slice()) {
        Some([x, y]) => match (x.as_f64(), y.as_f64()) {
            (Some(x), Some(y)) => format!("[{x:.decimals$}, {y:.decimals$}]"),
            _ => v.to_string(),
        },
        _ => v.to_string(),
    }
}

fn run_move(
    d: &mut Daemon,
    global: &Global,
    target_um: Axes<Option<f64>>,
    wait: Option<Wait>,
) -> Result<(), CliError> {
    let params = MoveParams {
        x_um: target_um[0],
        y_um: target_um[1],
        wait: wait.is_some(),
        tolerance_um: wait.map(|w| w.tolerance_um),
        timeout_s: wait.map(|w| w.timeout_s),
    };
    let timeout = wait.map_or(crate::daemon::RESPONSE_TIMEOUT, |w| {
        Duration::from_secs_f64(w.timeout_s) + RESPONSE_MARGIN
    });
    let r = d.request_timeout("move", to_value(&params), timeout)?;
    let Some(w) = wait else {
        report(global, &r, || {
            format!("moving to {} µm", fmt_target(target_um))
        });
        return Ok(());
    };
    let settled = r["settled"].as_bool().unwrap_or(false);
    let out = json!({
        "position_um": r["position_um"],
        "target_um": r["target_um"],
        "settled": settled,
        "elapsed_s": r["elapsed_s"],
    });
    report(global, &out, || {
        format!(
            "{} at {} µm after {:.3} s",
            if settled { "settled" } else { "NOT settled" },
            fmt_pair(&r["position_um"], 3),
            r["elapsed_s"].as_f64().unwrap_or(f64::NAN)
        )
    });
    if settled {
        Ok(())
    } else {
        Err(CliError::Failed(anyhow!(
            "not on target within {} µm after {} s (the move goes on)",
            w.tolerance_um,
            w.timeout_s
        )))
    }
}

fn fmt_target(t: Axes<Option<f64>>) -> String {
    let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v}"));
    format!("[{}, {}]", f(t[0]), f(t[1]))
}

fn run_track(d: &mut Daemon, global: &Global, t: Trajectory) -> Result<(), CliError> {
    let params = match t {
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
        },
    };
    let timeout = Duration::from_secs_f64(params.duration_s().min(3600.0)) + RESPONSE_MARGIN;
    let r = request_stoppable(d, "track", to_value(&params), timeout, "the trajectory")?;
    let out = json!({"max_error_um": r["max_error_um"], "rms_error_um": r["rms_error_um"]});
    report(global, &out, || {
        format!(
            "tracking error max {} µm, rms {} µm (x, y)",
            fmt_pair(&r["max_error_um"], 3),
            fmt_pair(&r["rms_error_um"], 3)
        )
    });
    Ok(())
}

/// Sends a command that waits in the daemon (`track`, `calibrate`) and waits up to `timeout`
/// for its response. Ctrl-C sends `stop` on the same connection (the daemon reads it while
/// the command waits, and it ends the command); the run then ends with
/// [`CliError::Interrupted`] (exit 130) once the daemon has confirmed the stop.
fn request_stoppable(
    d: &mut Daemon,
    cmd: &str,
    params: Value,
    timeout: Duration,
    what: &str,
) -> Result<Value, CliError> {
    sigint::install();
    let id = d.send(cmd, params)?;
    let give_up = Instant::now() + timeout;
    let mut stop: Option<(i64, Instant)> = None;
    let mut result: Option<Result<Value, CliError>> = None;
    loop {
        if sigint::interrupted() && stop.is_none() {
            eprintln!();
            eprintln!("pas-cli: Ctrl-C: stopping {what}");
            stop = Some((d.send("stop", Value::Null)?, Instant::now()));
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
        let ServerLine::Response(r) = line else {
            continue;
        };
        if r.id == Some(id) {
            result = Some(response_result(r));
        } else if stop.is_some_and(|(s, _)| r.id == Some(s)) {
            response_result(r)?;
            return Err(CliError::Interrupted(format!("{what} was stopped")));
        }
    }
    result.expect("the loop ends with a result")
}

fn response_result(r: Response) -> Result<Value, CliError> {
    if r.ok {
        Ok(r.result.unwrap_or(Value::Null))
    } else {
        let e = r.error.unwrap_or_else(|| {
            ErrorBody::new(ErrorCode::Internal, "failed response without error")
        });
        Err(CliError::Refused {
            code: e.code.as_str().to_string(),
            message: e.message,
        })
    }
}

/// One line of training progress on stderr (overwritten in place on a terminal).
fn progress_line(sse: &Value, measurements: u64, elapsed_s: f64, budget_s: f64) -> String {
    const WIDTH: usize = 24;
    let frac = (elapsed_s / budget_s).clamp(0.0, 1.0);
    let filled = (frac * WIDTH as f64).round() as usize;
    format!(
        "[{}{}] {:5.1}/{:.0} s  SSE x {}  y {}  ({measurements} measurements)",
        "#".repeat(filled),
        ".".repeat(WIDTH - filled),
        elapsed_s,
        budget_s,
        fmt_sse(&sse[0]),
        fmt_sse(&sse[1]),
    )
}

fn fmt_sse(v: &Value) -> String {
    v.as_f64()
        .map_or_else(|| "-".into(), |s| format!("{s:.4} µm²"))
}

fn run_train(
    d: &mut Daemon,
    global: &Global,
    seconds: f64,
    axes: Axes<bool>,
    variant: Option<Variant>,
) -> Result<(), CliError> {
    sigint::install();
    let started = d.request(
        "train",
        to_value(&TrainParams {
            budget_s: seconds,
            axes: axes_list(axes),
            variant: variant.map(Variant::nn_variant),
        }),
    )?;
    if started.get("fresh_layout").and_then(Value::as_bool) == Some(true) {
        eprintln!(
            "pas-cli: the daemon switched to the `{}` NN layout; training starts from untrained weights",
            variant.map_or("?", Variant::as_str)
        );
    }
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut last_sse = json!([null, null]);
    let mut measurements = 0u64;
    let mut stop_sent: Option<Instant> = None;
    // The daemon's budget is in plant time, which runs with the wall clock in the daemon;
    // give it the budget plus a margin before concluding the daemon went quiet.
    let give_up = Instant::now() + Duration::from_secs_f64(seconds) + Duration::from_secs(60);
    let reason = loop {
        if sigint::interrupted() && stop_sent.is_none() {
            eprintln!();
            eprintln!("pas-cli: stopping the training (weights learned so far are kept)");
            d.request("train_stop", Value::Null)?;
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
        match ev.event.as_str() {
            "train_progress" => {
                last_sse = ev.body.get("sse").cloned().unwrap_or(Value::Null);
                measurements = ev
                    .body
                    .get("measurements")
                    .and_then(Value::as_u64)
                    .unwrap_or(measurements);
                let elapsed_s = ev
                    .body
                    .get("elapsed_s")
                    .and_then(Value::as_f64)
                    .unwrap_or(0.0);
                let line = progress_line(&last_sse, measurements, elapsed_s, seconds);
                let mut err = std::io::stderr().lock();
                if tty {
                    let _ = write!(err, "\r{line}");
                } else {
                    let _ = writeln!(err, "{line}");
                }
                let _ = err.flush();
            }
            "train_done" => {
                if let Some(sse) = ev.body.get("sse") {
                    if !sse.is_null() {
                        last_sse = sse.clone();
                    }
                }
                if let Some(m) = ev.body.get("measurements").and_then(Value::as_u64) {
                    measurements = m;
                }
                break ev.body.get("reason").cloned().unwrap_or(Value::Null);
            }
            "fault" => {
                return Err(CliError::Failed(anyhow!(
                    "the stage faulted during training: {}",
                    ev.body.get("fault").cloned().unwrap_or(Value::Null)
                )))
            }
            _ => {}
        }
    };
    if tty {
        eprintln!();
    }
    let out = json!({"sse": last_sse, "measurements": measurements, "reason": reason});
    report(global, &out, || {
        format!(
            "training done ({}): SSE x {}  y {}, {measurements} measurements",
            reason.as_str().unwrap_or("?"),
            fmt_sse(&last_sse[0]),
            fmt_sse(&last_sse[1]),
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
    d.request("subscribe", to_value(&SubscribeParams { rate_hz }))?;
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
        if ev.event != "status" {
            continue;
        }
        last = Instant::now();
        seen += 1;
        let body = Value::Object(ev.body);
        if global.json {
            print_json(&body);
        } else {
            println!("{}", output::status_line(&body));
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
        assert!(pas_daemon::protocol::validate_file_name(&n).is_ok(), "{n}");
    }

    #[test]
    fn progress_line_shows_sse_per_axis() {
        let l = progress_line(&json!([0.5, 0.25]), 1500, 30.0, 60.0);
        assert!(l.contains("SSE x 0.5000 µm²  y 0.2500 µm²"), "{l}");
        assert!(l.contains("############............"), "{l}");
        assert!(l.contains("1500 measurements"));
    }
}
