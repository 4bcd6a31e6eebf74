//! Protocol round-trip latency on loopback: a daemon run in this process
//! (`pas_daemon::daemon::run_until`, simulated stage at 10 kHz) and the blocking client of
//! `pas-protocol` with its typed calls.
//!
//! 1. Criterion: one `status` request → response round trip.
//! 2. 10 000 `status` round trips measured one by one: p50 / p99 / p99.9 / max in µs, printed
//!    with the goal (p99 < 1 ms).
//!
//! `cargo bench --bench protocol`.

use criterion::Criterion;
use pas_daemon::config::DaemonConfig;
use pas_daemon::histogram::LoopStats;
use pas_protocol::client::{Client, ClientOptions};
use pas_protocol::Mode;
use std::time::{Duration, Instant};

fn main() {
    let dir = tempfile::tempdir().expect("temp dir");
    let cfg = DaemonConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        record_dir: dir.path().join("rec"),
        state_dir: dir.path().join("state"),
        ..DaemonConfig::default()
    };
    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let daemon = std::thread::spawn(move || {
        pas_daemon::daemon::run_until(
            cfg,
            async {
                let _ = stop_rx.await;
            },
            move |addr| {
                let _ = addr_tx.send(addr);
            },
        )
    });
    let addr = addr_rx
        .recv_timeout(Duration::from_secs(20))
        .expect("daemon listening");
    let mut client = Client::connect(addr, &ClientOptions::default()).expect("connect");

    let mut c = Criterion::default()
        .configure_from_args()
        .measurement_time(Duration::from_secs(3));
    c.bench_function("status round trip (loopback)", |b| {
        b.iter(|| client.status().expect("status"))
    });
    c.final_summary();

    let stats = LoopStats::new();
    let n = 10_000;
    for _ in 0..n {
        let t0 = Instant::now();
        client.status().expect("status");
        stats.record_lateness(t0.elapsed().as_nanos() as u64);
    }
    let l = stats.lateness_us();
    println!();
    println!("status round trip on loopback, {n} requests, µs");
    println!(
        "p50 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1}   (goal: p99 < 1000)",
        l.p50, l.p99, l.p999, l.max
    );
    // A command that goes through the control thread and back.
    let stats = LoopStats::new();
    for i in 0..2_000 {
        let t0 = Instant::now();
        client
            .set_mode(if i % 2 == 0 { Mode::Pi } else { Mode::PiLffc })
            .expect("mode");
        stats.record_lateness(t0.elapsed().as_nanos() as u64);
    }
    let l = stats.lateness_us();
    println!(
        "mode command round trip (through the control thread), 2000 requests: p50 {:.1}  p99 {:.1}  max {:.1} µs",
        l.p50, l.p99, l.max
    );
    drop(client);
    let _ = stop_tx.send(());
    daemon.join().unwrap().expect("daemon ran");
}
