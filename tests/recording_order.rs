//! The order of a recording's event channel: what a command caused is recorded after the
//! command, each command with the loop time of the tick that applied it, and each channel's
//! MCAP sequence numbers count up by one in the order of the messages' log times.
//!
//! - `commands_are_recorded_at_their_tick_before_what_they_cause` — three short recordings
//!   (servo, mode changes, two waiting moves) read with the `mcap` crate: per channel the
//!   sequences are 0, 1, 2… with non-decreasing log times; a `mode` command and the
//!   `mode_changed` it caused share one tick and come in that order; a waiting `move` is
//!   recorded before its `move_settled`, at an earlier tick.

mod common;

use common::Daemon;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::Path;

/// Every message of the recording: topic → (sequence, log time ns, JSON) in file order.
fn messages(path: &Path) -> BTreeMap<String, Vec<(u32, u64, Value)>> {
    let bytes = std::fs::read(path).expect("recording exists");
    let mut by_topic: BTreeMap<String, Vec<(u32, u64, Value)>> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).expect("MCAP magic") {
        let m = m.expect("a well-formed recording");
        let v: Value = serde_json::from_slice(&m.data).expect("JSON message");
        by_topic
            .entry(m.channel.topic.clone())
            .or_default()
            .push((m.sequence, m.log_time, v));
    }
    by_topic
}

/// What the checks look at: a command by name, or an event by name, with its loop time.
#[derive(Debug, Clone, PartialEq)]
enum Item {
    Command(String, f64),
    Event(String, f64),
}

fn record_one(name: &str) -> std::path::PathBuf {
    let d = Daemon::start(&[]);
    let mut c = d.connect();
    c.ok("record_start", json!({ "name": name }));
    c.ok("servo", json!({"on": true}));
    c.ok("mode", json!({"mode": "pi"}));
    let r = c.ok("move", json!({"x_um": 12.0, "wait": true, "timeout_s": 10}));
    assert_eq!(r["settled"], true, "{r}");
    c.ok("mode", json!({"mode": "pi-lffc"}));
    let r = c.ok(
        "move",
        json!({"x_um": 6.0, "y_um": 8.0, "wait": true, "timeout_s": 10}),
    );
    assert_eq!(r["settled"], true, "{r}");
    let r = c.ok("record_stop", json!({}));
    let path = std::path::PathBuf::from(r["path"].as_str().expect("path"));
    // Keep the file beyond the daemon's scratch directory.
    let kept = std::env::temp_dir().join(format!("pas-order-{}-{name}.mcap", std::process::id()));
    std::fs::copy(&path, &kept).expect("copy the recording");
    kept
}

#[test]
fn commands_are_recorded_at_their_tick_before_what_they_cause() {
    for round in 0..3 {
        let path = record_one(&format!("order-{round}"));
        let topics = messages(&path);
        let _ = std::fs::remove_file(&path);
        for (topic, msgs) in &topics {
            for (i, (seq, _, _)) in msgs.iter().enumerate() {
                assert_eq!(
                    *seq as usize,
                    i,
                    "round {round}: {topic} sequences {:?}",
                    msgs.iter().map(|m| m.0).collect::<Vec<_>>()
                );
            }
            for w in msgs.windows(2) {
                assert!(
                    w[0].1 <= w[1].1,
                    "round {round}: {topic} log times go back: {} then {} ({} then {})",
                    w[0].1,
                    w[1].1,
                    w[0].2,
                    w[1].2
                );
            }
        }
        let events = &topics["/pas/event"];
        let items: Vec<Item> = events
            .iter()
            .map(|(_, log_time, v)| {
                let t_s = v["t_s"].as_f64().expect("every event has t_s");
                assert_eq!(*log_time, (t_s * 1e9) as u64, "{v}");
                let name = v["event"].as_str().expect("event name").to_string();
                if name == "command" {
                    Item::Command(v["cmd"].as_str().expect("cmd").to_string(), t_s)
                } else {
                    Item::Event(name, t_s)
                }
            })
            .collect();
        let relevant: Vec<&Item> = items
            .iter()
            .filter(|i| match i {
                Item::Command(c, _) => c == "move" || c == "mode",
                Item::Event(e, _) => e == "move_settled" || e == "mode_changed",
            })
            .collect();
        let moves = relevant
            .iter()
            .filter(|i| matches!(i, Item::Command(c, _) if c == "move"))
            .count();
        assert_eq!(moves, 2, "round {round}: {items:?}");
        let mut mode_changes = 0;
        for (k, item) in relevant.iter().enumerate() {
            match item {
                Item::Event(e, t) if e == "mode_changed" => {
                    mode_changes += 1;
                    let before = k.checked_sub(1).map(|j| relevant[j]);
                    assert!(
                        matches!(before, Some(Item::Command(c, tc)) if c == "mode" && tc == t),
                        "round {round}: mode_changed at {t} s not right after its `mode` \
                         command of the same tick: {relevant:?}"
                    );
                }
                Item::Command(c, t) if c == "move" => {
                    let next = relevant.get(k + 1);
                    assert!(
                        matches!(next, Some(Item::Event(e, ts)) if e == "move_settled" && ts > t),
                        "round {round}: the `move` at {t} s is not followed by its \
                         move_settled: {relevant:?}"
                    );
                }
                _ => {}
            }
        }
        assert!(mode_changes >= 1, "round {round}: {items:?}");
    }
}
