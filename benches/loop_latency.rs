//! Control loop timing.
//!
//! 1. Criterion: the cost of one control tick (`ControlLoop::tick_once`: plant read, command
//!    drain, stage tick in `pi-lffc` during a move, plant write, snapshot, sample push) on the
//!    simulated stage.
//! 2. Lateness at 10 kHz, measured in this process: first a bare `clock_nanosleep`
//!    absolute-deadline loop with the same real-time settings and no work (the machine's own
//!    reference), then the real control thread (`ControlLoop::spawn` with the simulator), each
//!    for `PAS_BENCH_SECONDS` (default 3) seconds; printed side by side with the goals
//!    (p99.9 within 1.5× the bare loop's, ≤ 1 missed deadline per 10 000 ticks).
//!    `PAS_BENCH_SPIN_US=20` makes both loops sleep-then-spin for the last 20 µs.
//!
//! `cargo bench --bench loop_latency`. The lateness figures depend on the machine and on
//! what else runs on it; SCHED_FIFO and mlockall are used when permitted (shown).

use criterion::{black_box, Criterion};
use pas_core::stage::{Command, Stage, StageConfig};
use pas_daemon::control::{ControlLoop, ControlMsg, LoopConfig};
use pas_daemon::histogram::LoopStats;
use pas_daemon::rt::{self, RtConfig};
use pas_plant::sim::{SimConfig, SimPlant};
use pas_plant::Plant;
use pas_protocol::{LatenessUs, RtStatus};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

const PERIOD_NS: u64 = 100_000;

fn make_loop(sample_ring: usize) -> (ControlLoop, pas_daemon::control::ControlEnds) {
    let plant = SimPlant::new(&SimConfig::default(), PERIOD_NS as f64 * 1e-9, 1);
    let stage = Stage::new(&StageConfig::default(), plant.facts(), 1);
    ControlLoop::new(
        Box::new(plant),
        stage,
        LoopConfig {
            period_ns: PERIOD_NS,
            stall_fault_ns: None,
            sample_ring,
        },
    )
}

fn bench_tick(c: &mut Criterion) {
    let (mut lp, mut ends) = make_loop(1024);
    for (seq, cmd) in [
        (1, Command::Servo(true)),
        (
            2,
            Command::Move {
                target_um: [Some(12.0), Some(7.0)],
            },
        ),
    ] {
        ends.commands
            .push(ControlMsg {
                seq,
                cmd: cmd.into(),
            })
            .unwrap();
    }
    lp.run_ticks(10);
    ends.shared.recording.store(true, Ordering::Relaxed);
    let mut n = 0u64;
    c.bench_function("control tick (sim plant, pi-lffc, recording)", |b| {
        b.iter(|| {
            lp.tick_once();
            // Keep the rings from filling; the pops are outside the loop's cost in reality.
            n += 1;
            if n & 511 == 0 {
                while ends.samples.pop().is_some() {}
                while ends.out.pop().is_some() {}
            }
            black_box(&lp);
        })
    });
}

/// A bare absolute-deadline loop: no work, lateness only.
fn bare_loop(seconds: f64, cfg: &RtConfig) -> (LatenessUs, u64, u64, RtStatus) {
    let stats = Arc::new(LoopStats::new());
    let s = stats.clone();
    let cfg = cfg.clone();
    let ticks = (seconds * 1e9 / PERIOD_NS as f64) as u64;
    let rt_status = std::thread::spawn(move || {
        let st = rt::apply_to_current_thread(&cfg);
        let spin_ns = u64::from(cfg.spin_us) * 1000;
        let mut deadline = rt::now_ns() + PERIOD_NS;
        for _ in 0..ticks {
            rt::wait_until_ns(deadline, spin_ns);
            let now = rt::now_ns();
            s.record_lateness(now.saturating_sub(deadline));
            s.count_tick();
            deadline += PERIOD_NS;
            let now = rt::now_ns();
            if now > deadline {
                let skipped = (now - deadline) / PERIOD_NS + 1;
                deadline += skipped * PERIOD_NS;
                s.count_missed(skipped);
            }
        }
        st
    })
    .join()
    .unwrap();
    (
        stats.lateness_us(),
        stats.ticks(),
        stats.missed_deadlines(),
        rt_status,
    )
}

/// The real control thread with the simulator.
fn control_thread(seconds: f64, cfg: &RtConfig) -> (LatenessUs, u64, u64, RtStatus) {
    let (lp, mut ends) = make_loop(1 << 16);
    ends.commands
        .push(ControlMsg {
            seq: 1,
            cmd: Command::Servo(true).into(),
        })
        .unwrap();
    let (h, st) = lp.spawn(cfg.clone()).expect("control thread");
    // Drain the out ring like the daemon's bridge does.
    let deadline = std::time::Instant::now() + Duration::from_secs_f64(seconds);
    while std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(1));
        while ends.out.pop().is_some() {}
    }
    ends.shared.stop.store(true, Ordering::Relaxed);
    h.join().unwrap();
    let s = &ends.shared.stats;
    (s.lateness_us(), s.ticks(), s.missed_deadlines(), st)
}

fn print_row(name: &str, l: &LatenessUs, ticks: u64, missed: u64) {
    println!(
        "{name:<16} {:>8.2} {:>8.2} {:>8.2} {:>9.2} {:>9} {:>7} {:>12.2}",
        l.p50,
        l.p99,
        l.p999,
        l.max,
        ticks,
        missed,
        missed as f64 * 10_000.0 / ticks.max(1) as f64
    );
}

fn main() {
    let mut c = Criterion::default()
        .configure_from_args()
        .measurement_time(Duration::from_secs(3));
    bench_tick(&mut c);
    c.final_summary();

    let seconds: f64 = std::env::var("PAS_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3.0);
    // `PAS_BENCH_SPIN_US` sets the sleep-then-spin margin of both loops (default 0).
    let cfg = RtConfig {
        spin_us: std::env::var("PAS_BENCH_SPIN_US")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(0),
        ..RtConfig::default()
    };
    let (bare, bare_ticks, bare_missed, st) = bare_loop(seconds, &cfg);
    let (ctl, ctl_ticks, ctl_missed, _) = control_thread(seconds, &cfg);
    println!();
    println!("lateness at 10 kHz, {seconds} s each, µs after the deadline");
    println!(
        "rt obtained: SCHED_FIFO {:?}, mlockall {}, timer slack {:?} ns, spin {} µs {:?}",
        st.sched_fifo_priority, st.mlockall, st.timer_slack_ns, st.spin_us, st.notes
    );
    println!(
        "{:<16} {:>8} {:>8} {:>8} {:>9} {:>9} {:>7} {:>12}",
        "loop", "p50", "p99", "p99.9", "max", "ticks", "missed", "missed/10k"
    );
    print_row("bare nanosleep", &bare, bare_ticks, bare_missed);
    print_row("control thread", &ctl, ctl_ticks, ctl_missed);
    println!(
        "p99.9 ratio control/bare: {:.2} (goal ≤ 1.5); missed per 10k ticks: {:.2} (goal ≤ 1)",
        ctl.p999 / bare.p999.max(1e-3),
        ctl_missed as f64 * 10_000.0 / ctl_ticks.max(1) as f64
    );
}
