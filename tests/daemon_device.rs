//! End-to-end test of `pas-daemon --plant device` against a fake sysfs tree (PWM class
//! directory and counter devices as plain files in a temp dir): positions come from the
//! counter files, duties land in the PWM `duty_cycle` files, the incremental axes start
//! unreferenced and an absolute move is refused until they are, an unreadable encoder latches
//! an `encoder_read` fault and the output ramps to the safe duty, SIGTERM exits 0; and, with a
//! device safe duty other than 0.5, SIGTERM ramps every written duty to the device's safe duty
//! without a step.

mod common;

use common::{xy, Daemon, Raw, WAIT};
use serde_json::{json, Value};
use std::os::unix::fs::FileExt;
use std::path::PathBuf;
use std::time::{Duration, Instant};

const PERIOD_NS: u64 = 10_000;

struct Tree {
    root: tempfile::TempDir,
}

impl Tree {
    fn new() -> Tree {
        Tree {
            root: common::fake_device_tree(),
        }
    }

    fn duty_ns(&self, ch: usize) -> Option<u64> {
        let p = self
            .root
            .path()
            .join(format!("sys/class/pwm/pwmchip0/pwm{ch}/duty_cycle"));
        std::fs::read_to_string(p).ok()?.trim().parse().ok()
    }

    fn count_path(&self, i: usize) -> PathBuf {
        self.root
            .path()
            .join(format!("sys/bus/counter/devices/counter0/count{i}/count"))
    }

    /// Rewrites a count file in place (same length, no truncation), as the kernel would
    /// present a new value behind the same open file.
    fn set_count(&self, i: usize, text: &str) {
        let f = std::fs::OpenOptions::new()
            .write(true)
            .open(self.count_path(i))
            .unwrap();
        f.write_all_at(text.as_bytes(), 0).unwrap();
    }
}

fn wait_until(what: &str, mut f: impl FnMut() -> bool) {
    let deadline = Instant::now() + WAIT;
    while !f() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn status(c: &mut Raw) -> Value {
    c.ok("status", json!({}))
}

#[test]
fn device_backend_end_to_end() {
    let tree = Tree::new();
    let config = format!(
        "{}\n[plant]\nbackend = \"device\"\n[plant.device]\nroot = {:?}\n",
        common::TEST_CONFIG,
        tree.root.path()
    );
    let mut d = Daemon::start_with_config(&config, &[]);
    let mut c = d.connect();
    let st = status(&mut c);
    assert_eq!(st["plant"], "device");
    // Regression: the device holds its safe duty from open on, and the stage starts from
    // there; it used to start from `initial_duty` 0, stepping the output to −100 V.
    assert_eq!(st["duty"], json!([0.5, 0.5]), "{st}");
    assert_eq!((tree.duty_ns(0), tree.duty_ns(1)), (Some(5000), Some(5000)));
    let p = xy(&st["position_um"]);
    assert!(
        (p[0] - 6.1).abs() < 1e-9 && (p[1] - 12.2).abs() < 1e-9,
        "{st}"
    );
    // Incremental encoders: nothing absolute is accepted until the axes are referenced.
    assert_eq!(st["referenced"], json!([false, false]), "{st}");
    c.ok("servo", json!({"on": true}));
    let msg = c.err("move", json!({"x_um": 5.0}), "bad_request");
    assert!(msg.contains("not referenced"), "{msg}");
    c.ok("servo", json!({"on": false}));
    // The period was written.
    let period =
        std::fs::read_to_string(tree.root.path().join("sys/class/pwm/pwmchip0/pwm0/period"))
            .unwrap();
    assert_eq!(period.trim().parse::<u64>().unwrap(), PERIOD_NS);

    // Open-loop duties reach the PWM files (after the stage's drive ramp).
    c.ok("drive", json!({"duty": [0.3, 0.7]}));
    wait_until("duties 0.3 / 0.7 in duty_cycle", || {
        tree.duty_ns(0) == Some(3000) && tree.duty_ns(1) == Some(7000)
    });
    // A small encoder change is followed.
    tree.set_count(0, "105");
    wait_until("position from the new count", || {
        (xy(&status(&mut c)["position_um"])[0] - 105.0 * 0.061).abs() < 1e-9
    });

    // An unreadable encoder: fault latched, output ramps to the safe duty (0.5).
    tree.set_count(1, "xyz");
    wait_until("encoder fault", || {
        status(&mut c)["fault"] == "encoder_read"
    });
    c.err("move", json!({"x_um": 5.0}), "fault");
    wait_until("safe duty after the fault", || {
        tree.duty_ns(0) == Some(5000) && tree.duty_ns(1) == Some(5000)
    });
    tree.set_count(1, "200");
    c.ok("reset", json!({}));
    assert!(status(&mut c)["fault"].is_null());

    // (Here the duty is at the safe duty already; `shutdown_ramps_to_the_device_safe_duty`
    // checks the shutdown from elsewhere.)
    let st = d.stop_with(libc::SIGTERM);
    assert_eq!(st.code(), Some(0), "stderr:\n{}", d.stderr());
}

/// Every duty a recording saw, per tick: (t_s, duty).
fn recorded_duties(path: &std::path::Path) -> Vec<(f64, [f64; 2])> {
    let bytes = std::fs::read(path).expect("recording exists");
    let mut out = Vec::new();
    for m in mcap::MessageStream::new(&bytes).expect("MCAP magic") {
        let m = m.expect("a finished recording");
        if m.channel.topic == "/pas/sample" {
            let v: Value = serde_json::from_slice(&m.data).expect("JSON sample");
            out.push((v["t_s"].as_f64().expect("t_s"), xy(&v["duty"])));
        }
    }
    out
}

/// Regression (one owner per fact): the stage's own `safe_duty` (0.5) and the device's
/// (`plant.device.safe_duty`) used to differ; at SIGTERM the output was ramped to 0.5 and then
/// the device backend wrote 0.3 — a 0.2-duty (40 V) step. Now the stage ramps to the device's
/// safe duty. Starting from duties far from it, every duty written on the way out (each tick's
/// recorded sample, then the device's final safe-state write) differs from the previous one
/// by at most one ramp step (plus the PWM's 1 ns quantum).
#[test]
fn shutdown_ramps_to_the_device_safe_duty() {
    let tree = Tree::new();
    let config = format!(
        "{}\n[plant]\nbackend = \"device\"\n[plant.device]\nroot = {:?}\nsafe_duty = 0.3\n",
        common::TEST_CONFIG,
        tree.root.path()
    );
    let mut d = Daemon::start_with_config(&config, &[]);
    let mut c = d.connect();
    // The stage starts at the device's safe duty, which the device wrote at open.
    assert_eq!(status(&mut c)["duty"], json!([0.3, 0.3]));
    assert_eq!((tree.duty_ns(0), tree.duty_ns(1)), (Some(3000), Some(3000)));
    let r = c.ok("record_start", json!({"name": "shutdown.mcap"}));
    let path = PathBuf::from(r["path"].as_str().expect("path"));
    c.ok("drive", json!({"duty": [0.8, 0.1]}));
    wait_until("duties 0.8 / 0.1 in duty_cycle", || {
        tree.duty_ns(0) == Some(8000) && tree.duty_ns(1) == Some(1000)
    });
    let st = d.stop_with(libc::SIGTERM);
    assert_eq!(st.code(), Some(0), "stderr:\n{}", d.stderr());
    // The device's last write: its safe duty.
    assert_eq!((tree.duty_ns(0), tree.duty_ns(1)), (Some(3000), Some(3000)));

    let duties = recorded_duties(&path);
    assert!(duties.len() > 1000, "only {} samples", duties.len());
    let dt = duties[1].0 - duties[0].0;
    assert!(dt > 0.0, "{dt}");
    // The largest rate of the stage's ramps (drive 2 duty/s, safe state 0.5 duty/s).
    let step = 2.0 * dt + 1e-9;
    let quantum = 1.0 / PERIOD_NS as f64;
    for w in duties.windows(2) {
        let ticks = ((w[1].0 - w[0].0) / dt).round().max(1.0);
        for a in 0..2 {
            let jump = (w[1].1[a] - w[0].1[a]).abs();
            assert!(jump <= ticks * step, "step of {jump} at t {} s", w[1].0);
        }
    }
    // The shutdown ramp reached the device's safe duty (0.5 duty/s), so the final write of
    // the device's safe state steps nothing.
    let last = duties.last().expect("samples").1;
    let safe_step = 0.5 * dt + quantum + 1e-9;
    for a in 0..2 {
        assert!(
            (last[a] - 0.3).abs() <= safe_step,
            "the ramp ended at {last:?}, the device then wrote 0.3"
        );
    }
    // The ramp came from far away: it took many ticks, not one.
    let from = duties
        .iter()
        .rposition(|(_, d)| (d[0] - 0.8).abs() < 1e-9)
        .expect("the drive duty was held");
    assert!(
        duties.len() - from > (0.4 / (0.5 * dt)) as usize,
        "{} ticks of ramp",
        duties.len() - from
    );
}
