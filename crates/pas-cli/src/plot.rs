//! `plot`: reads an MCAP recording (`/pas/sample` and `/pas/event`) and draws, per axis,
//! reference and position vs time, the tracking error vs time with its max and RMS over the
//! whole recording, and duty vs position (the hysteresis loops of the paper's Fig. 4); when
//! both axes move ([`wants_xy_panel`]), the reference and measured paths in the XY plane
//! (equal aspect); the recording's events ([`events`]) as labelled vertical markers on the
//! time panels.
//!
//! A recording whose writer was killed has no footer; it is read up to its last complete
//! record (the daemon flushes periodically), so such a file still plots. Compressed (zstd,
//! lz4) and plain chunks read alike.

pub mod events;

use crate::figure::{self, Figure, Marker, Panel, Series};
use anyhow::{bail, Context, Result};
use events::EventMarker;
use serde::Deserialize;
use std::path::Path;

/// The recording channel of per-tick samples.
pub const SAMPLE_TOPIC: &str = "/pas/sample";

/// The recording channel of events (the daemon's recorder writes it).
pub const EVENT_TOPIC: &str = "/pas/event";

/// Smallest span of an axis's motion that counts as moving for the XY panel, µm: well
/// above encoder noise (a count is 0.061 µm on the default stage) and creep while holding.
pub const XY_MIN_SPAN_UM: f64 = 1.0;

/// Smallest ratio of the smaller axis's span to the larger's for the XY panel: below it the
/// path is nearly a line along one axis, which the time panels already show.
pub const XY_MIN_SPAN_RATIO: f64 = 0.1;

/// Height of a row of panels when the caller gives no height, px.
pub const ROW_HEIGHT_PX: u32 = 300;

/// The fields of a `/pas/sample` message the plot uses (the recording has more; unknown
/// fields are ignored here because a reader must accept newer recordings).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct SampleRow {
    /// Time since the start of the control loop, s.
    pub t_s: f64,
    /// Reference per axis, µm.
    pub reference_um: [f64; 2],
    /// Measured position per axis, µm.
    pub position_um: [f64; 2],
    /// Duty per axis, 0..1.
    pub duty: [f64; 2],
}

/// What `plot` reads of a recording.
#[derive(Debug, Clone, Default)]
pub struct Recording {
    /// The samples, in file order.
    pub samples: Vec<SampleRow>,
    /// The marked events ([`events::marker_of`]), in file order.
    pub markers: Vec<EventMarker>,
}

/// Reads every `/pas/sample` message of the MCAP file at `path`, in file order.
pub fn read_samples(path: &Path) -> Result<Vec<SampleRow>> {
    Ok(read_recording(path)?.samples)
}

/// Reads the samples and the marked events of the MCAP file at `path`.
pub fn read_recording(path: &Path) -> Result<Recording> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    recording_from_bytes(&bytes).with_context(|| format!("decoding {}", path.display()))
}

/// Decodes the `/pas/sample` messages of an MCAP file held in memory.
pub fn samples_from_bytes(bytes: &[u8]) -> Result<Vec<SampleRow>> {
    Ok(recording_from_bytes(bytes)?.samples)
}

/// Decodes the samples and the marked events of an MCAP file held in memory, in one pass.
pub fn recording_from_bytes(bytes: &[u8]) -> Result<Recording> {
    let stream =
        mcap::MessageStream::new_with_options(bytes, mcap::read::Options::IgnoreEndMagic.into())
            .context("not an MCAP file")?;
    let mut rec = Recording::default();
    for (read, message) in stream.enumerate() {
        let message = match message {
            Ok(m) => m,
            // A truncated tail (writer killed between flushes): keep what was complete.
            Err(_) if read > 0 => break,
            Err(e) => return Err(e).context("reading MCAP records"),
        };
        match message.channel.topic.as_str() {
            SAMPLE_TOPIC => {
                let row: SampleRow = serde_json::from_slice(&message.data).with_context(|| {
                    format!(
                        "message {} on {SAMPLE_TOPIC} is not a sample",
                        message.sequence
                    )
                })?;
                rec.samples.push(row);
            }
            EVENT_TOPIC => rec.markers.extend(events::marker_of(&message.data)),
            _ => {}
        }
    }
    Ok(rec)
}

/// Largest |error| and RMS error of a series of errors, µm.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ErrorStats {
    /// Largest absolute error, µm.
    pub max_abs_um: f64,
    /// Root mean square, µm.
    pub rms_um: f64,
}

/// The max |e| and RMS of the finite values of `errors` (zeros when there are none).
pub fn error_stats(errors: impl IntoIterator<Item = f64>) -> ErrorStats {
    let (mut n, mut sum_sq, mut max_abs) = (0usize, 0.0f64, 0.0f64);
    for e in errors.into_iter().filter(|e| e.is_finite()) {
        n += 1;
        sum_sq += e * e;
        max_abs = max_abs.max(e.abs());
    }
    ErrorStats {
        max_abs_um: max_abs,
        rms_um: if n == 0 {
            0.0
        } else {
            (sum_sq / n as f64).sqrt()
        },
    }
}

/// Per axis, the span of its motion: the larger of the reference's and the measured
/// position's max − min over the recording, µm (the position counts too: open-loop drives
/// move the stage without moving the reference).
pub fn axis_spans_um(rows: &[SampleRow]) -> [f64; 2] {
    let span = |v: &mut dyn Iterator<Item = f64>| {
        let (lo, hi) = v
            .filter(|x| x.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
                (lo.min(x), hi.max(x))
            });
        if lo <= hi {
            hi - lo
        } else {
            0.0
        }
    };
    [0, 1].map(|a| {
        span(&mut rows.iter().map(|r| r.reference_um[a]))
            .max(span(&mut rows.iter().map(|r| r.position_um[a])))
    })
}

/// Whether the recording gets an XY panel: both axes move — each spans at least
/// [`XY_MIN_SPAN_UM`], and the smaller span is at least [`XY_MIN_SPAN_RATIO`] of the larger
/// (a circle, a diagonal move, any 2-D path; not a one-axis sine with the other axis
/// holding, not a hold with noise).
pub fn wants_xy_panel(rows: &[SampleRow]) -> bool {
    let [x, y] = axis_spans_um(rows);
    x.min(y) >= XY_MIN_SPAN_UM && x.min(y) >= XY_MIN_SPAN_RATIO * x.max(y)
}

/// What was drawn, for the user and for scripts (`--json`).
#[derive(Debug, Clone)]
pub struct PlotSummary {
    /// Samples drawn.
    pub samples: usize,
    /// Panel titles, in drawing order.
    pub panels: Vec<String>,
    /// Whether the XY panel is among them.
    pub xy: bool,
    /// Markers drawn, with times from the first sample, s.
    pub markers: Vec<EventMarker>,
    /// Tracking error per axis over the whole recording.
    pub error: [ErrorStats; 2],
}

/// Builds the figure of a recording: three rows (reference/position, error, duty vs
/// position) by two columns (X, Y), and the XY panel when [`wants_xy_panel`]. Returns the
/// figure and its summary.
pub fn recording_figure(title: &str, rec: &Recording) -> (Figure, PlotSummary) {
    let rows = &rec.samples;
    let t0 = rows.first().map_or(0.0, |r| r.t_s);
    let t_end = rows.last().map_or(0.0, |r| r.t_s);
    // Markers within the samples' time (an event may precede the first flushed sample by a
    // tick), on the plot's clock.
    let slack_s = 1e-6;
    let markers: Vec<EventMarker> = rec
        .markers
        .iter()
        .filter(|m| m.t_s >= t0 - slack_s && m.t_s <= t_end + slack_s)
        .map(|m| EventMarker {
            t_s: (m.t_s - t0).max(0.0),
            ..m.clone()
        })
        .collect();
    let fig_markers: Vec<Marker> = markers
        .iter()
        .map(|m| Marker {
            x: m.t_s,
            label: m.label.clone(),
            kind: m.kind,
        })
        .collect();
    let duration_s = t_end - t0;
    let mut panels = Vec::new();
    // "X axis:", not "X:": the text layout kerns a colon after "Y" into the letter.
    let names = ["X", "Y"];
    for (axis, name) in names.iter().enumerate() {
        panels.push(Panel {
            title: format!("{name} axis: reference and position"),
            x_label: "t [s]".into(),
            y_label: format!("{} [µm]", name.to_lowercase()),
            series: vec![
                Series::new(
                    "reference",
                    rows.iter()
                        .map(|r| (r.t_s - t0, r.reference_um[axis]))
                        .collect(),
                ),
                Series::new(
                    "position",
                    rows.iter()
                        .map(|r| (r.t_s - t0, r.position_um[axis]))
                        .collect(),
                ),
            ],
            markers: fig_markers.clone(),
            ..Panel::default()
        });
    }
    let mut error = [ErrorStats::default(); 2];
    for (axis, name) in names.iter().enumerate() {
        let e: Vec<(f64, f64)> = rows
            .iter()
            .map(|r| (r.t_s - t0, r.reference_um[axis] - r.position_um[axis]))
            .collect();
        error[axis] = error_stats(e.iter().map(|p| p.1));
        panels.push(Panel {
            title: format!("{name} axis: tracking error (reference − position)"),
            note: error_note(error[axis], duration_s),
            x_label: "t [s]".into(),
            y_label: "error [µm]".into(),
            series: vec![Series::new("", e)],
            markers: fig_markers.clone(),
            ..Panel::default()
        });
    }
    for (axis, name) in names.iter().enumerate() {
        panels.push(Panel {
            title: format!("{name} axis: duty vs position"),
            x_label: format!("{} [µm]", name.to_lowercase()),
            y_label: "duty".into(),
            series: vec![Series::new(
                "",
                rows.iter()
                    .map(|r| (r.position_um[axis], r.duty[axis]))
                    .collect(),
            )],
            ..Panel::default()
        });
    }
    let xy = wants_xy_panel(rows);
    if xy {
        panels.push(Panel {
            title: "XY path: reference and measured".into(),
            x_label: "x [µm]".into(),
            y_label: "y [µm]".into(),
            series: vec![
                Series::new(
                    "reference",
                    rows.iter()
                        .map(|r| (r.reference_um[0], r.reference_um[1]))
                        .collect(),
                ),
                Series::new(
                    "position",
                    rows.iter()
                        .map(|r| (r.position_um[0], r.position_um[1]))
                        .collect(),
                ),
            ],
            equal_aspect: true,
            ..Panel::default()
        });
    }
    let summary = PlotSummary {
        samples: rows.len(),
        panels: panels.iter().map(|p| p.title.clone()).collect(),
        xy,
        markers,
        error,
    };
    let fig = Figure {
        title: title.to_string(),
        cols: 2,
        panels,
    };
    (fig, summary)
}

/// The caption of an error panel: max and RMS, and what they are taken over.
pub fn error_note(s: ErrorStats, duration_s: f64) -> String {
    format!(
        "max |e| {:.3} µm, RMS {:.3} µm (whole recording, {duration_s:.2} s)",
        s.max_abs_um, s.rms_um
    )
}

/// `plot FILE -o OUT`: reads the recording and draws its figure, `size.1` defaulting to
/// [`ROW_HEIGHT_PX`] per row of panels. Returns what was drawn.
pub fn plot_file(file: &Path, out: &Path, size: (u32, Option<u32>)) -> Result<PlotSummary> {
    let rec = read_recording(file)?;
    if rec.samples.is_empty() {
        bail!("{} has no {SAMPLE_TOPIC} messages", file.display());
    }
    let title = file
        .file_name()
        .map_or_else(|| "recording".into(), |n| n.to_string_lossy().into_owned());
    let (fig, summary) = recording_figure(&title, &rec);
    let rows = fig.panels.len().div_ceil(fig.cols.max(1)) as u32;
    let height = size.1.unwrap_or(ROW_HEIGHT_PX * rows);
    figure::draw(&fig, out, (size.0, height))?;
    Ok(summary)
}

impl PlotSummary {
    /// The one line `plot` prints: what was drawn into `out`.
    pub fn line(&self, out: &Path) -> String {
        const SHOWN: usize = 8;
        // A scan's line starts are counted apart: listed, they would hide the rest.
        let (lines, markers): (Vec<&EventMarker>, Vec<&EventMarker>) = self
            .markers
            .iter()
            .partition(|m| m.kind == figure::MarkerKind::Line);
        let mut s = format!(
            "wrote {} ({} samples): {} panels{}, {} marker{}",
            out.display(),
            self.samples,
            self.panels.len(),
            if self.xy { " with the XY path" } else { "" },
            markers.len(),
            if markers.len() == 1 { "" } else { "s" }
        );
        if !markers.is_empty() {
            let listed: Vec<String> = markers
                .iter()
                .take(SHOWN)
                .map(|m| format!("{} @ {:.2} s", m.label, m.t_s))
                .collect();
            s.push_str(&format!(" ({}", listed.join(", ")));
            if markers.len() > SHOWN {
                s.push_str(&format!(", {} more", markers.len() - SHOWN));
            }
            s.push(')');
        }
        if !lines.is_empty() {
            s.push_str(&format!(
                ", {} scan line start{}",
                lines.len(),
                if lines.len() == 1 { "" } else { "s" }
            ));
        }
        s
    }

    /// The `--json` object.
    pub fn json(&self, out: &Path) -> serde_json::Value {
        let markers: Vec<serde_json::Value> = self
            .markers
            .iter()
            .map(|m| serde_json::json!({"t_s": m.t_s, "label": m.label, "kind": m.kind.as_str()}))
            .collect();
        serde_json::json!({
            "path": out.display().to_string(),
            "samples": self.samples,
            "panels": self.panels,
            "xy": self.xy,
            "markers": markers,
            "error": {
                "over": "whole recording",
                "max_um": self.error.map(|e| e.max_abs_um),
                "rms_um": self.error.map(|e| e.rms_um),
            },
        })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::collections::BTreeMap;
    use std::f64::consts::PI;

    /// A 1 Hz sine of X around 9 µm, Y holding at 9 µm: one axis moves.
    pub(crate) fn x_sine(t: f64) -> ([f64; 2], [f64; 2]) {
        let r = 9.0 + 5.0 * (2.0 * PI * t).sin();
        let x = r - 0.3 * (2.0 * PI * t).cos();
        ([r, 9.0], [x, 9.01])
    }

    /// A 1 Hz circle of radius 5 µm around (9, 9) µm, followed with a small lag.
    fn circle(t: f64) -> ([f64; 2], [f64; 2]) {
        let (s, c) = (2.0 * PI * t).sin_cos();
        let (sl, cl) = (2.0 * PI * (t - 0.002)).sin_cos();
        (
            [9.0 + 5.0 * c, 9.0 + 5.0 * s],
            [9.0 + 5.0 * cl, 9.0 + 5.0 * sl],
        )
    }

    /// Writes an MCAP file shaped like the daemon's: a JSON-schema'd `/pas/sample` channel
    /// and a `/pas/event` channel, `n` samples of `path(t)` (reference, position) at 1 kHz
    /// from t = 1 s, and `events` (JSON lines) each written before the sample at its `t_s`.
    pub(crate) fn write_recording_with(
        file: &Path,
        n: usize,
        path: fn(f64) -> ([f64; 2], [f64; 2]),
        events: &[&str],
        compression: Option<mcap::Compression>,
        finish: bool,
    ) {
        let out = std::fs::File::create(file).unwrap();
        let mut w = mcap::WriteOptions::new()
            .compression(compression)
            .create(std::io::BufWriter::new(out))
            .unwrap();
        let schema = w
            .add_schema("pas.Sample", "jsonschema", br#"{"type":"object"}"#)
            .unwrap();
        let ch = w
            .add_channel(schema, SAMPLE_TOPIC, "json", &BTreeMap::new())
            .unwrap();
        let ev_schema = w
            .add_schema("pas.Event", "jsonschema", br#"{"type":"object"}"#)
            .unwrap();
        let ev = w
            .add_channel(ev_schema, EVENT_TOPIC, "json", &BTreeMap::new())
            .unwrap();
        let event_t = |line: &str| -> f64 {
            let v: serde_json::Value = serde_json::from_str(line).unwrap();
            v["t_s"].as_f64().unwrap_or(0.0)
        };
        let mut pending: Vec<&str> = events.to_vec();
        pending.sort_by(|a, b| event_t(a).total_cmp(&event_t(b)));
        let mut pending = pending.into_iter().peekable();
        let mut ev_seq = 0;
        for k in 0..n {
            let t = 1.0 + k as f64 * 1e-3;
            while let Some(line) = pending.next_if(|l| event_t(l) <= t + 1e-9) {
                w.write_to_known_channel(
                    &mcap::records::MessageHeader {
                        channel_id: ev,
                        sequence: ev_seq,
                        log_time: (t * 1e9) as u64,
                        publish_time: (t * 1e9) as u64,
                    },
                    line.as_bytes(),
                )
                .unwrap();
                ev_seq += 1;
            }
            let (r, x) = path(t - 1.0);
            let msg = serde_json::json!({
                "t_s": t, "reference_um": r, "position_um": x,
                "duty": [0.3 + x[0] / 40.0, 0.3 + x[1] / 40.0], "lffc": [0.3, 0.5],
                "nn": [0.0, 0.0], "p": [0.0, 0.0], "i": [0.0, 0.0], "turning_um": [4.0, 9.0],
                "mode": "pi", "servo": true, "training": false, "fault": null
            });
            w.write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: ch,
                    sequence: k as u32,
                    log_time: (t * 1e9) as u64,
                    publish_time: (t * 1e9) as u64,
                },
                msg.to_string().as_bytes(),
            )
            .unwrap();
        }
        if finish {
            w.finish().unwrap();
        } else {
            w.flush().unwrap();
            std::mem::forget(w);
        }
    }

    /// [`write_recording_with`] of the X sine, with one mode change at the start, zstd.
    pub(crate) fn write_recording(path: &Path, n: usize, finish: bool) {
        write_recording_with(
            path,
            n,
            x_sine,
            &[r#"{"event":"mode_changed","t_s":1.0,"mode":"pi"}"#],
            Some(mcap::Compression::Zstd),
            finish,
        );
    }

    /// Samples of `path` at 1 kHz for `n` ticks, as the plot reads them.
    fn rows(n: usize, path: fn(f64) -> ([f64; 2], [f64; 2])) -> Vec<SampleRow> {
        (0..n)
            .map(|k| {
                let t = k as f64 * 1e-3;
                let (r, x) = path(t);
                SampleRow {
                    t_s: t,
                    reference_um: r,
                    position_um: x,
                    duty: [0.5, 0.5],
                }
            })
            .collect()
    }

    #[test]
    fn the_xy_panel_is_for_recordings_in_which_both_axes_move() {
        assert!(wants_xy_panel(&rows(1000, circle)));
        // One axis moves, the other holds (with a count of noise).
        assert!(!wants_xy_panel(&rows(1000, x_sine)));
        // Nothing moves: a hold with noise of a few counts on both axes.
        let hold = |t: f64| {
            let n = 0.1 * (977.0 * t).sin();
            ([9.0, 9.0], [9.0 + n, 9.0 - n])
        };
        assert!(!wants_xy_panel(&rows(1000, hold)));
        // A diagonal move (5, 5) → (15, 8): both axes move.
        let diagonal = |t: f64| {
            let p = [5.0 + 10.0 * t, 5.0 + 3.0 * t];
            (p, p)
        };
        assert!(wants_xy_panel(&rows(1000, diagonal)));
        // A long X sweep with Y moving 2 µm: more than the minimum span, but the path is
        // nearly a line (2 / 30 below the ratio).
        let sweep = |t: f64| {
            let p = [30.0 * t, 2.0 * t];
            (p, p)
        };
        assert_eq!(axis_spans_um(&rows(1001, sweep)), [30.0, 2.0]);
        assert!(!wants_xy_panel(&rows(1001, sweep)));
        // An open-loop drive: the reference holds, the position moves on both axes.
        let drive = |t: f64| ([9.0, 9.0], [9.0 + 4.0 * t, 9.0 + 4.0 * t]);
        assert!(wants_xy_panel(&rows(1001, drive)));
        assert!(!wants_xy_panel(&[]));
    }

    #[test]
    fn error_figures_are_the_max_and_rms_of_the_errors() {
        let s = error_stats([3.0, -4.0, 0.0, 1.0]);
        assert_eq!(s.max_abs_um, 4.0);
        // sqrt((9 + 16 + 0 + 1) / 4) = sqrt(6.5)
        assert!((s.rms_um - 6.5f64.sqrt()).abs() < 1e-12, "{s:?}");
        // Non-finite values are left out; no values give zeros.
        assert_eq!(error_stats([f64::NAN, -2.0]).rms_um, 2.0);
        assert_eq!(error_stats([]), ErrorStats::default());
        // In the figure: the error panels' captions carry them, per axis, over the whole
        // recording (here a constant lag of X: 0.25 µm everywhere, Y none).
        let lag = |_t: f64| ([10.0, 9.0], [9.75, 9.0]);
        let rec = Recording {
            samples: rows(2001, lag),
            markers: vec![],
        };
        let (fig, summary) = recording_figure("t", &rec);
        assert_eq!(summary.error[0].max_abs_um, 0.25);
        assert!((summary.error[0].rms_um - 0.25).abs() < 1e-12);
        assert_eq!(summary.error[1], ErrorStats::default());
        let notes: Vec<&str> = fig
            .panels
            .iter()
            .filter(|p| p.title.contains("tracking error"))
            .map(|p| p.note.as_str())
            .collect();
        assert_eq!(
            notes,
            [
                "max |e| 0.250 µm, RMS 0.250 µm (whole recording, 2.00 s)",
                "max |e| 0.000 µm, RMS 0.000 µm (whole recording, 2.00 s)"
            ]
        );
    }

    /// The events of a circle track as the daemon records them, and some it does not mark.
    const CIRCLE_EVENTS: [&str; 7] = [
        r#"{"event":"command","t_s":1.0,"cmd":"servo","params":{"on":true}}"#,
        r#"{"event":"mode_changed","t_s":1.1,"mode":"pi-nn"}"#,
        r#"{"event":"command","t_s":1.1,"cmd":"mode","params":{"mode":"pi-nn"}}"#,
        r#"{"event":"command","t_s":1.2,"cmd":"track","params":{"shape":"circle","radius_um":5.0,"frequency_hz":1.0}}"#,
        r#"{"event":"train_progress","t_s":1.5,"sse":[1,1],"measurements":5,"elapsed_s":1}"#,
        r#"{"event":"fault","t_s":2.5,"fault":"encoder_jump"}"#,
        r#"{"event":"track_done","t_s":2.2,"max_error_um":[0.1,0.1],"rms_error_um":[0.05,0.05]}"#,
    ];

    #[test]
    fn events_become_markers_in_compressed_and_plain_recordings() {
        let dir = tempfile::tempdir().unwrap();
        let want = [
            (0.0, "servo on", figure::MarkerKind::Start),
            (0.1, "mode pi-nn", figure::MarkerKind::Mode),
            (0.2, "track circle", figure::MarkerKind::Start),
            (1.2, "track done", figure::MarkerKind::End),
            (1.5, "fault encoder_jump", figure::MarkerKind::Fault),
        ];
        for (name, compression) in [
            ("zstd.mcap", Some(mcap::Compression::Zstd)),
            ("plain.mcap", None),
        ] {
            let file = dir.path().join(name);
            write_recording_with(&file, 3000, circle, &CIRCLE_EVENTS, compression, true);
            let rec = read_recording(&file).unwrap();
            assert_eq!(rec.samples.len(), 3000, "{name}");
            let (_, summary) = recording_figure(name, &rec);
            let got: Vec<(f64, &str, figure::MarkerKind)> = summary
                .markers
                .iter()
                .map(|m| ((m.t_s * 1e3).round() / 1e3, m.label.as_str(), m.kind))
                .collect();
            assert_eq!(got, want, "{name}");
        }
        // Markers go on the time panels, not on duty vs position or XY.
        let file = dir.path().join("zstd.mcap");
        let (fig, summary) = recording_figure("c", &read_recording(&file).unwrap());
        let marked: Vec<&str> = fig
            .panels
            .iter()
            .filter(|p| p.markers.len() == want.len())
            .map(|p| p.title.as_str())
            .collect();
        assert_eq!(marked.len(), 4, "{marked:?}");
        assert!(marked
            .iter()
            .all(|t| !t.contains("duty") && !t.starts_with("XY")));
        assert!(summary.xy);
    }

    #[test]
    fn a_recording_without_events_still_plots() {
        let dir = tempfile::tempdir().unwrap();
        let rec = dir.path().join("quiet.mcap");
        write_recording_with(&rec, 500, x_sine, &[], None, true);
        let png = dir.path().join("quiet.png");
        let summary = plot_file(&rec, &png, (800, None)).unwrap();
        assert_eq!((summary.samples, summary.markers.len()), (500, 0));
        assert!(!summary.xy);
        assert_eq!(summary.panels.len(), 6);
        assert!(std::fs::metadata(&png).unwrap().len() > 1000);
        assert!(
            summary.line(&png).ends_with("6 panels, 0 markers"),
            "{}",
            summary.line(&png)
        );
    }

    #[test]
    fn a_circle_plots_with_its_xy_panel_and_says_what_it_drew() {
        let dir = tempfile::tempdir().unwrap();
        let rec = dir.path().join("circle.mcap");
        write_recording_with(&rec, 2500, circle, &CIRCLE_EVENTS, None, true);
        let png = dir.path().join("circle.png");
        let summary = plot_file(&rec, &png, (1000, None)).unwrap();
        assert_eq!(summary.panels.len(), 7);
        assert_eq!(
            summary.panels.last().map(String::as_str),
            Some("XY path: reference and measured")
        );
        let line = summary.line(&png);
        assert!(
            line.contains("(2500 samples): 7 panels with the XY path, 5 markers (servo on @ 0.00 s, mode pi-nn @ 0.10 s"),
            "{line}"
        );
        let j = summary.json(&png);
        assert_eq!(j["xy"], true);
        assert_eq!(j["markers"][4]["label"], "fault encoder_jump");
        assert_eq!(j["markers"][4]["kind"], "fault");
        assert_eq!(j["error"]["over"], "whole recording");
        // Four rows at the default height per row.
        let png_bytes = std::fs::read(&png).unwrap();
        let height = u32::from_be_bytes(png_bytes[20..24].try_into().unwrap());
        assert_eq!(height, 4 * ROW_HEIGHT_PX);
    }

    #[test]
    fn reads_and_plots_a_recording() {
        let dir = tempfile::tempdir().unwrap();
        let rec = dir.path().join("r.mcap");
        write_recording(&rec, 3000, true);
        let rows = read_samples(&rec).unwrap();
        assert_eq!(rows.len(), 3000);
        assert!((rows[250].reference_um[0] - 14.0).abs() < 1e-9);
        let png = dir.path().join("r.png");
        assert_eq!(
            plot_file(&rec, &png, (900, Some(800))).unwrap().samples,
            3000
        );
        let bytes = std::fs::read(&png).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        let svg = dir.path().join("r.svg");
        plot_file(&rec, &svg, (900, Some(800))).unwrap();
        assert!(std::fs::read_to_string(&svg).unwrap().contains("<svg"));
    }

    #[test]
    fn truncated_recording_still_reads() {
        let dir = tempfile::tempdir().unwrap();
        let rec = dir.path().join("t.mcap");
        write_recording(&rec, 500, false);
        // What a writer killed mid-chunk leaves after the flushed part: a chunk record whose
        // length was never filled in (all ones) and a few of its bytes.
        let mut tail = vec![0x06u8];
        tail.extend_from_slice(&u64::MAX.to_le_bytes());
        tail.extend_from_slice(&[0x5a; 40]);
        let mut f = std::fs::OpenOptions::new().append(true).open(&rec).unwrap();
        std::io::Write::write_all(&mut f, &tail).unwrap();
        drop(f);
        // Every flushed sample is read, in order; the torn tail is dropped.
        let rows = read_samples(&rec).unwrap();
        assert_eq!(rows.len(), 500);
        for (k, row) in rows.iter().enumerate() {
            assert!(
                (row.t_s - (1.0 + k as f64 * 1e-3)).abs() < 1e-12,
                "row {k}: {}",
                row.t_s
            );
        }
    }

    #[test]
    fn garbage_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("g.mcap");
        std::fs::write(&p, b"not an mcap").unwrap();
        assert!(read_samples(&p).is_err());
        assert!(plot_file(&p, &dir.path().join("g.png"), (400, Some(400))).is_err());
    }
}
