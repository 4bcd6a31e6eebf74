//! Real-time plumbing of the control thread: the monotonic clock, absolute-deadline sleeps
//! (`clock_nanosleep` with `TIMER_ABSTIME`, optionally finished by a short spin), and the
//! thread settings the OS may grant — timer slack, `SCHED_FIFO`, CPU affinity, `mlockall`.
//!
//! Each setting is attempted when configured and skipped with a note when the OS refuses it
//! (an unprivileged user, a container); [`RtStatus`] says what was obtained. Why these:
//! - Timer slack: a normal thread's sleeps are rounded up by the kernel's default 50 µs slack,
//!   which is half a period at 10 kHz. `PR_SET_TIMERSLACK` to 1 ns removes it (no privilege
//!   needed). `SCHED_FIFO` threads get no slack anyway.
//! - `SCHED_FIFO`: the thread preempts normal work when its deadline comes.
//! - `mlockall`: no page fault (a disk read) in the middle of a tick.
//! - `/dev/cpu_dma_latency`: a PM QoS request that keeps the CPUs out of idle states whose
//!   exit latency exceeds the value (0 = no deep idle). Without it a sleeping CPU's wake-up
//!   costs tens of µs and the loop misses several times more deadlines than the machine
//!   allows (cyclictest holds this request too). The request lasts as long as the
//!   file stays open, so the control thread holds it for its life ([`hold_cpu_dma_latency`]).
//!   Needs root (or the device's permission); skipped with a note otherwise.
//! - Spinning: the last `spin_us` before a deadline are busy-waited to hide the wake-up
//!   latency. Only the last few tens of µs: a `SCHED_FIFO` thread that spins all the time is
//!   throttled by the kernel (`sched_rt_runtime_us`) and starves the rest of the machine.

use pas_protocol::RtStatus;
use serde::{Deserialize, Serialize};

/// Nanoseconds per second.
pub const NS_PER_S: u64 = 1_000_000_000;

/// Real-time options of the control thread (`[rt]` in the config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RtConfig {
    /// `SCHED_FIFO` priority (1–99) to ask for; 0 = do not ask (normal scheduling).
    /// Default 80: above interrupt threads' default 50, below the kernel's watchdogs (99).
    pub sched_fifo_priority: i32,
    /// CPU to pin the control thread to; absent = not pinned.
    pub cpu: Option<usize>,
    /// Lock all current and future memory (`mlockall`).
    pub mlockall: bool,
    /// Busy-wait the last `spin_us` µs before each deadline (0 = sleep all the way).
    /// Default 0: on a shared machine spinning costs a fraction of a core; raise it (e.g. 20)
    /// on a dedicated controller for lower wake-up jitter.
    pub spin_us: u32,
    /// Set the thread's timer slack to 1 ns.
    pub timer_slack: bool,
    /// Hold a `/dev/cpu_dma_latency` request of this many µs while the loop runs (`None` =
    /// do not ask). Default 0: no deep CPU idle states, the wake-up latency cyclictest gets.
    pub cpu_dma_latency_us: Option<i32>,
}

impl Default for RtConfig {
    fn default() -> Self {
        RtConfig {
            sched_fifo_priority: 80,
            cpu: None,
            mlockall: true,
            spin_us: 0,
            timer_slack: true,
            cpu_dma_latency_us: Some(0),
        }
    }
}

fn errno_text() -> String {
    std::io::Error::last_os_error().to_string()
}

/// Applies `cfg` to the calling thread (and `mlockall` to the process); returns what was
/// obtained. Allocates (notes); call before the loop.
pub fn apply_to_current_thread(cfg: &RtConfig) -> RtStatus {
    let mut st = RtStatus {
        spin_us: cfg.spin_us,
        ..RtStatus::default()
    };
    if cfg.timer_slack {
        // SAFETY: prctl with PR_SET_TIMERSLACK takes an unsigned long and no pointers.
        let r = unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0) };
        if r == 0 {
            st.timer_slack_ns = Some(1);
        } else {
            st.notes.push(format!("timer slack 1 ns: {}", errno_text()));
        }
    }
    if let Some(cpu) = cfg.cpu {
        // SAFETY: cpu_set_t is plain data; CPU_SET bounds-checks against the set size.
        let r = unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            if cpu < libc::CPU_SETSIZE as usize {
                libc::CPU_SET(cpu, &mut set);
                libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
            } else {
                -1
            }
        };
        if r == 0 {
            st.cpu = Some(cpu);
        } else {
            st.notes
                .push(format!("CPU affinity {cpu}: {}", errno_text()));
        }
    }
    if cfg.mlockall {
        // SAFETY: plain flags.
        let r = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if r == 0 {
            st.mlockall = true;
        } else {
            st.notes.push(format!("mlockall: {}", errno_text()));
        }
    }
    if cfg.sched_fifo_priority > 0 {
        let param = libc::sched_param {
            sched_priority: cfg.sched_fifo_priority,
        };
        // SAFETY: `param` outlives the call; 0 = the calling thread.
        let r = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
        if r == 0 {
            st.sched_fifo_priority = Some(cfg.sched_fifo_priority);
        } else {
            st.notes.push(format!(
                "SCHED_FIFO priority {}: {}",
                cfg.sched_fifo_priority,
                errno_text()
            ));
        }
    }
    st
}

/// Asks the kernel (PM QoS) to keep CPU wake-up latency at most `us` µs for as long as the
/// returned file stays open. Records the outcome in `st`.
pub fn hold_cpu_dma_latency(us: i32, st: &mut RtStatus) -> Option<std::fs::File> {
    use std::io::Write;
    let held = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/cpu_dma_latency")
        .and_then(|mut f| {
            f.write_all(&us.to_ne_bytes())?;
            Ok(f)
        });
    match held {
        Ok(f) => {
            st.cpu_dma_latency_us = Some(us);
            Some(f)
        }
        Err(e) => {
            st.notes.push(format!("/dev/cpu_dma_latency {us} µs: {e}"));
            None
        }
    }
}

/// Monotonic time, ns (a vDSO call: no system call, no allocation).
#[inline]
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid out pointer.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * NS_PER_S + ts.tv_nsec as u64
}

/// Sleeps until the absolute monotonic time `deadline_ns` (restarting after signals).
#[inline]
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / NS_PER_S) as libc::time_t,
        tv_nsec: (deadline_ns % NS_PER_S) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is valid; the remaining-time pointer may be null with TIMER_ABSTIME.
        let r = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if r != libc::EINTR {
            return;
        }
    }
}

/// Waits until `deadline_ns`: sleeps until `spin_ns` before it, then busy-waits.
#[inline]
pub fn wait_until_ns(deadline_ns: u64, spin_ns: u64) {
    if spin_ns == 0 {
        sleep_until_ns(deadline_ns);
        return;
    }
    let wake = deadline_ns.saturating_sub(spin_ns);
    if now_ns() < wake {
        sleep_until_ns(wake);
    }
    while now_ns() < deadline_ns {
        std::hint::spin_loop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sleeps_until_an_absolute_deadline() {
        let start = now_ns();
        let deadline = start + 2_000_000;
        sleep_until_ns(deadline);
        assert!(now_ns() >= deadline);
        let d2 = now_ns() + 300_000;
        wait_until_ns(d2, 100_000);
        assert!(now_ns() >= d2);
        // A deadline in the past returns at once.
        sleep_until_ns(start);
    }

    #[test]
    fn unobtainable_settings_are_noted_not_fatal() {
        let cfg = RtConfig {
            sched_fifo_priority: 0,
            cpu: Some(100_000),
            mlockall: false,
            spin_us: 5,
            timer_slack: true,
            cpu_dma_latency_us: None,
        };
        // Run in a scratch thread so the test runner's thread keeps its settings.
        let st = std::thread::spawn(move || apply_to_current_thread(&cfg))
            .join()
            .unwrap();
        assert_eq!(st.cpu, None);
        assert!(st.notes.iter().any(|n| n.contains("CPU affinity")));
        assert_eq!(st.timer_slack_ns, Some(1));
        assert_eq!(st.spin_us, 5);
    }
}
