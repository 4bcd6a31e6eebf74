//! Recordings over the wire: the parameters and results of `record_list`, `record_fetch` and
//! `record_delete`, the chunk encoding of a fetch, and the live sample stream
//! (`stream_start`, the `samples` event, `stream_stop`).
//!
//! # Fetching in chunks
//! The protocol is one JSON object per line of at most [`MAX_LINE_BYTES`], so a file travels
//! as a sequence of `record_fetch {name, offset, max_bytes}` requests, each answered with one
//! [`RecordChunk`]: at most [`MAX_FETCH_BYTES`] bytes of the file from `offset`, base64 (RFC
//! 4648, standard alphabet, padded) in `data_b64`, with the file's size and `eof`. The client
//! asks for the next offset until `eof`; neither side holds more than a chunk, so a file of
//! any size travels in bounded memory. Every chunk carries the file's size: a client that
//! sees it change (the file was deleted and recorded again under the same name) must start
//! over. [`Client::record_fetch_to`](crate::client::Client::record_fetch_to) does all this.
//!
//! # The live stream
//! `stream_start {decimation, fields}` makes the daemon send `samples` events
//! ([`SampleBatch`]): batches of consecutive kept ticks, one array per selected field. A
//! connection that does not read fast enough loses batches, never delays the control loop;
//! each batch says how many samples of this stream were lost so far (`dropped`), and the
//! ticks of the kept samples are `first_tick + k·decimation`, so a reader sees exactly where
//! the gaps are.

use crate::params::{validate_file_name, ParamError, Validate};
use crate::values::{Axes, Fault, Mode};
use crate::MAX_LINE_BYTES;
use serde::{Deserialize, Serialize};

/// Most file bytes in one [`RecordChunk`] (and the default `max_bytes`): its base64 text
/// (4/3 of it, 43 692 characters) and the other members stay well inside [`MAX_LINE_BYTES`].
pub const MAX_FETCH_BYTES: u32 = 32 * 1024;

const _: () = assert!((MAX_FETCH_BYTES as usize).div_ceil(3) * 4 + 1024 < MAX_LINE_BYTES);

/// The file name of the recording `name` in the record directory: `.mcap` appended unless
/// present (the rule of `record_start`).
pub fn recording_file_name(name: &str) -> String {
    if name.ends_with(".mcap") {
        name.to_string()
    } else {
        format!("{name}.mcap")
    }
}

/// `record_fetch` parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordFetchParams {
    /// The recording's name (as `record_list` lists it; `.mcap` may be left out).
    pub name: String,
    /// First byte of the chunk (default 0).
    #[serde(default)]
    pub offset: u64,
    /// Most bytes in the chunk, 1..=[`MAX_FETCH_BYTES`] (default [`MAX_FETCH_BYTES`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_bytes: Option<u32>,
}

impl Validate for RecordFetchParams {
    fn validate(&self) -> Result<(), ParamError> {
        validate_file_name(&self.name)?;
        if let Some(n) = self.max_bytes {
            if n == 0 || n > MAX_FETCH_BYTES {
                return Err(ParamError::OutsideBounds {
                    field: "max_bytes",
                    min: 1.0,
                    max: f64::from(MAX_FETCH_BYTES),
                });
            }
        }
        Ok(())
    }
}

/// `record_delete` parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordDeleteParams {
    /// The recording's name (`.mcap` may be left out).
    pub name: String,
}

impl Validate for RecordDeleteParams {
    fn validate(&self) -> Result<(), ParamError> {
        validate_file_name(&self.name)
    }
}

/// One recording in the record directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordingInfo {
    /// File name (what `record_fetch` and `record_delete` take).
    pub name: String,
    /// Size, bytes.
    pub size_bytes: u64,
    /// Last modification, s since the Unix epoch (the daemon host's clock).
    pub modified_unix_s: f64,
    /// Whether it is the recording being written (it cannot be fetched or deleted yet).
    pub recording: bool,
}

/// Result of `record_list`: the recordings, by name.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordListResult {
    /// The `.mcap` files of the record directory, sorted by name.
    pub recordings: Vec<RecordingInfo>,
}

/// Result of `record_fetch`: one chunk of the file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordChunk {
    /// File name.
    pub name: String,
    /// Offset of the chunk's first byte.
    pub offset: u64,
    /// The file's size, bytes.
    pub size_bytes: u64,
    /// The chunk's bytes, base64 (empty at or past the end).
    pub data_b64: String,
    /// Whether the chunk reaches the end of the file.
    pub eof: bool,
}

impl RecordChunk {
    /// The chunk's bytes.
    pub fn data(&self) -> Result<Vec<u8>, Base64Error> {
        base64_decode(&self.data_b64)
    }
}

/// Result of `record_delete`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordDeleted {
    /// File name.
    pub name: String,
    /// Size it had, bytes.
    pub size_bytes: u64,
}

const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";

/// Base64 (RFC 4648 §4, padded) of `data`.
pub fn base64_encode(data: &[u8]) -> String {
    let mut out = String::with_capacity(data.len().div_ceil(3) * 4);
    for group in data.chunks(3) {
        let b = [
            group[0],
            group.get(1).copied().unwrap_or(0),
            group.get(2).copied().unwrap_or(0),
        ];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for k in 0..4 {
            if k <= group.len() {
                out.push(ALPHABET[((n >> (18 - 6 * k)) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// A `data_b64` that is not padded standard base64.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid base64 at character {at}")]
pub struct Base64Error {
    /// Index of the offending character.
    pub at: usize,
}

/// Decodes padded standard base64.
pub fn base64_decode(text: &str) -> Result<Vec<u8>, Base64Error> {
    let bytes = text.as_bytes();
    if !bytes.len().is_multiple_of(4) {
        return Err(Base64Error { at: bytes.len() });
    }
    let value = |c: u8| match c {
        b'A'..=b'Z' => Some(c - b'A'),
        b'a'..=b'z' => Some(c - b'a' + 26),
        b'0'..=b'9' => Some(c - b'0' + 52),
        b'+' => Some(62),
        b'/' => Some(63),
        _ => None,
    };
    let mut out = Vec::with_capacity(bytes.len() / 4 * 3);
    let groups = bytes.len() / 4;
    for (g, quad) in bytes.chunks(4).enumerate() {
        let last = g + 1 == groups;
        let pad = if last {
            quad.iter().rev().take_while(|&&c| c == b'=').count()
        } else {
            0
        };
        if pad > 2 {
            return Err(Base64Error {
                at: g * 4 + 4 - pad,
            });
        }
        let mut n = 0u32;
        for (k, &c) in quad.iter().enumerate() {
            let v = if k >= 4 - pad {
                0
            } else {
                value(c).ok_or(Base64Error { at: g * 4 + k })?
            };
            n = (n << 6) | u32::from(v);
        }
        let b = [(n >> 16) as u8, (n >> 8) as u8, n as u8];
        out.extend_from_slice(&b[..3 - pad]);
    }
    Ok(out)
}

/// A field of the stage's sample a stream can carry (`t_s` always comes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StreamField {
    /// `[x, y]` reference, µm.
    ReferenceUm,
    /// `[x, y]` measured position, µm.
    PositionUm,
    /// `[x, y]` duty, 0..1.
    Duty,
    /// `[x, y]` LFFC term.
    Lffc,
    /// `[x, y]` NN term.
    Nn,
    /// `[x, y]` PI proportional term.
    P,
    /// `[x, y]` PI integral term.
    I,
    /// `[x, y]` turning values, µm.
    TurningUm,
    /// Controller mode.
    Mode,
    /// Servo on.
    Servo,
    /// Training running.
    Training,
    /// Latched fault (`null` when none).
    Fault,
}

impl StreamField {
    /// Every field, in the sample's order.
    pub const ALL: [StreamField; 12] = [
        StreamField::ReferenceUm,
        StreamField::PositionUm,
        StreamField::Duty,
        StreamField::Lffc,
        StreamField::Nn,
        StreamField::P,
        StreamField::I,
        StreamField::TurningUm,
        StreamField::Mode,
        StreamField::Servo,
        StreamField::Training,
        StreamField::Fault,
    ];

    /// The wire name (the sample's member name).
    pub const fn as_str(self) -> &'static str {
        match self {
            StreamField::ReferenceUm => "reference_um",
            StreamField::PositionUm => "position_um",
            StreamField::Duty => "duty",
            StreamField::Lffc => "lffc",
            StreamField::Nn => "nn",
            StreamField::P => "p",
            StreamField::I => "i",
            StreamField::TurningUm => "turning_um",
            StreamField::Mode => "mode",
            StreamField::Servo => "servo",
            StreamField::Training => "training",
            StreamField::Fault => "fault",
        }
    }
}

/// Largest `decimation` of a stream (one sample in 100 000 ticks: 10 s at 10 kHz).
pub const MAX_STREAM_DECIMATION: u32 = 100_000;

/// `stream_start` parameters.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamStartParams {
    /// Keep one tick in `decimation` (default 1: every tick).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decimation: Option<u32>,
    /// The fields to send besides `t_s` (default: all).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fields: Option<Vec<StreamField>>,
}

impl Validate for StreamStartParams {
    fn validate(&self) -> Result<(), ParamError> {
        if let Some(d) = self.decimation {
            if d == 0 || d > MAX_STREAM_DECIMATION {
                return Err(ParamError::OutsideBounds {
                    field: "decimation",
                    min: 1.0,
                    max: f64::from(MAX_STREAM_DECIMATION),
                });
            }
        }
        if self.fields.as_ref().is_some_and(Vec::is_empty) {
            return Err(ParamError::OutsideBounds {
                field: "fields (count)",
                min: 1.0,
                max: StreamField::ALL.len() as f64,
            });
        }
        Ok(())
    }
}

/// Result of `stream_start`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StreamStarted {
    /// Ticks per kept sample.
    pub decimation: u32,
    /// The fields sent besides `t_s`, in the sample's order.
    pub fields: Vec<StreamField>,
    /// Kept samples per second (the loop rate / `decimation`).
    pub rate_hz: f64,
}

/// Result of `stream_stop` (a connection without a stream gets zeros).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct StreamStopped {
    /// Samples sent to this connection.
    pub delivered: u64,
    /// Samples of this stream lost (the connection too slow, or the daemon's stream ring
    /// full).
    pub dropped: u64,
}

/// The `samples` event: consecutive kept samples of a stream, one array per field.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct SampleBatch {
    /// Loop tick of the first sample (tick k is at loop time k × the period); sample `j` is
    /// from tick `first_tick + j·decimation`.
    pub first_tick: u64,
    /// Ticks per kept sample.
    pub decimation: u32,
    /// Samples of this stream lost before this batch, in total since `stream_start`.
    pub dropped: u64,
    /// Loop time of each sample, s.
    pub t_s: Vec<f64>,
    /// See [`StreamField::ReferenceUm`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference_um: Option<Vec<Axes<f64>>>,
    /// See [`StreamField::PositionUm`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position_um: Option<Vec<Axes<f64>>>,
    /// See [`StreamField::Duty`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duty: Option<Vec<Axes<f64>>>,
    /// See [`StreamField::Lffc`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lffc: Option<Vec<Axes<f64>>>,
    /// See [`StreamField::Nn`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nn: Option<Vec<Axes<f64>>>,
    /// See [`StreamField::P`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p: Option<Vec<Axes<f64>>>,
    /// See [`StreamField::I`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub i: Option<Vec<Axes<f64>>>,
    /// See [`StreamField::TurningUm`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub turning_um: Option<Vec<Axes<f64>>>,
    /// See [`StreamField::Mode`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mode: Option<Vec<Mode>>,
    /// See [`StreamField::Servo`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub servo: Option<Vec<bool>>,
    /// See [`StreamField::Training`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training: Option<Vec<bool>>,
    /// See [`StreamField::Fault`] (`null` when none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fault: Option<Vec<Option<Fault>>>,
}

impl SampleBatch {
    /// Samples in the batch.
    pub fn len(&self) -> usize {
        self.t_s.len()
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.t_s.is_empty()
    }

    /// The tick of sample `j`.
    pub fn tick(&self, j: usize) -> u64 {
        self.first_tick + j as u64 * u64::from(self.decimation)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_rfc_4648_vectors_and_round_trips() {
        // RFC 4648 §10.
        for (plain, coded) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64_encode(plain.as_bytes()), coded);
            assert_eq!(base64_decode(coded).unwrap(), plain.as_bytes());
        }
        let all: Vec<u8> = (0..=255u8).cycle().take(1000).collect();
        for n in 0..40 {
            assert_eq!(base64_decode(&base64_encode(&all[..n])).unwrap(), &all[..n]);
        }
        assert_eq!(base64_decode(&base64_encode(&all)).unwrap(), all);
        assert!(base64_decode("Zm9").is_err());
        assert!(base64_decode("Zm=v").is_err());
        assert!(base64_decode("Z===").is_err());
        assert!(base64_decode("Zm9v\nYmFy").is_err());
    }

    #[test]
    fn a_full_chunk_fits_a_line() {
        let chunk = RecordChunk {
            name: "x".repeat(crate::params::MAX_RECORD_NAME_BYTES),
            offset: u64::MAX,
            size_bytes: u64::MAX,
            data_b64: base64_encode(&vec![0xff; MAX_FETCH_BYTES as usize]),
            eof: false,
        };
        let line = crate::Response::ok_value(i64::MAX, serde_json::to_value(&chunk).unwrap());
        assert!(line.to_line().len() < MAX_LINE_BYTES);
    }

    #[test]
    fn fetch_and_stream_parameters_are_checked() {
        let fetch = |json: &str| {
            serde_json::from_str::<RecordFetchParams>(json)
                .map_err(|e| e.to_string())
                .and_then(|p| p.validate().map_err(|e| e.to_string()))
        };
        assert!(fetch(r#"{"name":"a.mcap"}"#).is_ok());
        assert!(fetch(r#"{"name":"a","offset":10,"max_bytes":32768}"#).is_ok());
        assert!(fetch(r#"{"name":"a","max_bytes":32769}"#).is_err());
        assert!(fetch(r#"{"name":"a","max_bytes":0}"#).is_err());
        assert!(fetch(r#"{"name":"../a"}"#).is_err());
        assert!(fetch(r#"{"name":"a","length":3}"#).is_err());
        let stream = |json: &str| {
            serde_json::from_str::<StreamStartParams>(json)
                .map_err(|e| e.to_string())
                .and_then(|p| p.validate().map_err(|e| e.to_string()))
        };
        assert!(stream("{}").is_ok());
        assert!(stream(r#"{"decimation":10,"fields":["position_um","mode"]}"#).is_ok());
        assert!(stream(r#"{"decimation":0}"#).is_err());
        assert!(stream(r#"{"fields":[]}"#).is_err());
        assert!(stream(r#"{"fields":["t"]}"#).is_err());
        assert_eq!(recording_file_name("a"), "a.mcap");
        assert_eq!(recording_file_name("a.mcap"), "a.mcap");
    }
}
