//! `plot`: reads the `/pas/sample` channel of an MCAP recording and draws, per axis, reference
//! and position vs time, the tracking error vs time, and duty vs position (the hysteresis
//! loops of the paper's Fig. 4).
//!
//! A recording whose writer was killed has no footer; it is read up to its last complete
//! record (the daemon flushes periodically), so such a file still plots.

use crate::figure::{self, Figure, Panel, Series};
use anyhow::{bail, Context, Result};
use serde::Deserialize;
use std::path::Path;

/// The recording channel of per-tick samples.
pub const SAMPLE_TOPIC: &str = "/pas/sample";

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

/// Reads every `/pas/sample` message of the MCAP file at `path`, in file order.
pub fn read_samples(path: &Path) -> Result<Vec<SampleRow>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    samples_from_bytes(&bytes).with_context(|| format!("decoding {}", path.display()))
}

/// Decodes the `/pas/sample` messages of an MCAP file held in memory.
pub fn samples_from_bytes(bytes: &[u8]) -> Result<Vec<SampleRow>> {
    let stream =
        mcap::MessageStream::new_with_options(bytes, mcap::read::Options::IgnoreEndMagic.into())
            .context("not an MCAP file")?;
    let mut rows = Vec::new();
    for message in stream {
        let message = match message {
            Ok(m) => m,
            // A truncated tail (writer killed between flushes): keep what was complete.
            Err(_) if !rows.is_empty() => break,
            Err(e) => return Err(e).context("reading MCAP records"),
        };
        if message.channel.topic != SAMPLE_TOPIC {
            continue;
        }
        let row: SampleRow = serde_json::from_slice(&message.data).with_context(|| {
            format!(
                "message {} on {SAMPLE_TOPIC} is not a sample",
                message.sequence
            )
        })?;
        rows.push(row);
    }
    Ok(rows)
}

/// Builds the figure of a recording: three rows (reference/position, error, duty vs
/// position) by two columns (X, Y).
pub fn recording_figure(title: &str, rows: &[SampleRow]) -> Figure {
    let t0 = rows.first().map_or(0.0, |r| r.t_s);
    let mut panels = Vec::new();
    let names = ["X", "Y"];
    for (axis, name) in names.iter().enumerate() {
        panels.push(Panel {
            title: format!("{name}: reference and position"),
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
        });
    }
    for (axis, name) in names.iter().enumerate() {
        panels.push(Panel {
            title: format!("{name}: tracking error (reference − position)"),
            x_label: "t [s]".into(),
            y_label: "error [µm]".into(),
            series: vec![Series::new(
                "",
                rows.iter()
                    .map(|r| (r.t_s - t0, r.reference_um[axis] - r.position_um[axis]))
                    .collect(),
            )],
        });
    }
    for (axis, name) in names.iter().enumerate() {
        panels.push(Panel {
            title: format!("{name}: duty vs position"),
            x_label: format!("{} [µm]", name.to_lowercase()),
            y_label: "duty".into(),
            series: vec![Series::new(
                "",
                rows.iter()
                    .map(|r| (r.position_um[axis], r.duty[axis]))
                    .collect(),
            )],
        });
    }
    Figure {
        title: title.to_string(),
        cols: 2,
        panels,
    }
}

/// `plot FILE -o OUT`: reads the recording and draws its figure. Returns the number of
/// samples drawn.
pub fn plot_file(file: &Path, out: &Path, size: (u32, u32)) -> Result<usize> {
    let rows = read_samples(file)?;
    if rows.is_empty() {
        bail!("{} has no {SAMPLE_TOPIC} messages", file.display());
    }
    let title = file
        .file_name()
        .map_or_else(|| "recording".into(), |n| n.to_string_lossy().into_owned());
    figure::draw(&recording_figure(&title, &rows), out, size)?;
    Ok(rows.len())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::collections::BTreeMap;

    /// Writes an MCAP file shaped like the daemon's: a JSON-schema'd `/pas/sample` channel
    /// and a `/pas/event` channel, `n` samples of a 1 Hz sine at 1 kHz.
    pub(crate) fn write_recording(path: &Path, n: usize, finish: bool) {
        let file = std::fs::File::create(path).unwrap();
        let mut w = mcap::Writer::new(std::io::BufWriter::new(file)).unwrap();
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
            .add_channel(ev_schema, "/pas/event", "json", &BTreeMap::new())
            .unwrap();
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: ev,
                sequence: 0,
                log_time: 0,
                publish_time: 0,
            },
            br#"{"event":"mode_changed","mode":"pi"}"#,
        )
        .unwrap();
        for k in 0..n {
            let t = k as f64 * 1e-3;
            let r = 9.0 + 5.0 * (2.0 * std::f64::consts::PI * t).sin();
            let x = r - 0.3 * (2.0 * std::f64::consts::PI * t).cos();
            let msg = serde_json::json!({
                "t_s": t, "reference_um": [r, 9.0], "position_um": [x, 9.01],
                "duty": [0.3 + x / 40.0, 0.5], "lffc": [0.3, 0.5], "nn": [0.0, 0.0],
                "p": [0.0, 0.0], "i": [0.0, 0.0], "turning_um": [4.0, 9.0], "mode": "pi",
                "servo": true, "training": false, "fault": null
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

    #[test]
    fn reads_and_plots_a_recording() {
        let dir = tempfile::tempdir().unwrap();
        let rec = dir.path().join("r.mcap");
        write_recording(&rec, 3000, true);
        let rows = read_samples(&rec).unwrap();
        assert_eq!(rows.len(), 3000);
        assert!((rows[250].reference_um[0] - 14.0).abs() < 1e-9);
        let png = dir.path().join("r.png");
        assert_eq!(plot_file(&rec, &png, (900, 800)).unwrap(), 3000);
        let bytes = std::fs::read(&png).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        let svg = dir.path().join("r.svg");
        plot_file(&rec, &svg, (900, 800)).unwrap();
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
                (row.t_s - k as f64 * 1e-3).abs() < 1e-12,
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
        assert!(plot_file(&p, &dir.path().join("g.png"), (400, 400)).is_err());
    }
}
