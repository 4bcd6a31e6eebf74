//! Reading a daemon's MCAP recording in the end-to-end tests: [`read_recording`] turns it into
//! its samples' columns and its events, in order, with the `mcap` crate (the tests that
//! check the file's own structure — channels, schemas, chunks — read it themselves).

use super::xy;
use serde_json::Value;
use std::path::Path;

/// A recording's `/pas/sample` messages as columns, one entry per recorded tick, and its
/// `/pas/event` messages (JSON), in the order they were written.
pub struct Recording {
    /// Loop time of each sample, s.
    pub t_s: Vec<f64>,
    /// Measured position, µm.
    pub position_um: Vec<[f64; 2]>,
    /// Reference, µm.
    pub reference_um: Vec<[f64; 2]>,
    /// Duty written.
    pub duty: Vec<[f64; 2]>,
    /// Every event, in order.
    pub events: Vec<Value>,
}

impl Recording {
    /// The events named `name`, in order.
    pub fn named(&self, name: &str) -> Vec<&Value> {
        self.events.iter().filter(|e| e["event"] == name).collect()
    }
}

/// Reads the finished recording at `path` (panics, naming what, if it is not one).
pub fn read_recording(path: &Path) -> Recording {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("recording {}: {e}", path.display()));
    let mut r = Recording {
        t_s: Vec::new(),
        position_um: Vec::new(),
        reference_um: Vec::new(),
        duty: Vec::new(),
        events: Vec::new(),
    };
    for m in mcap::MessageStream::new(&bytes).expect("MCAP magic") {
        let m = m.expect("a whole recording");
        let v: Value = serde_json::from_slice(&m.data).expect("JSON message");
        match m.channel.topic.as_str() {
            "/pas/sample" => {
                r.t_s.push(v["t_s"].as_f64().expect("t_s"));
                r.position_um.push(xy(&v["position_um"]));
                r.reference_um.push(xy(&v["reference_um"]));
                r.duty.push(xy(&v["duty"]));
            }
            "/pas/event" => r.events.push(v),
            _ => {}
        }
    }
    r
}
