//! The loop timing `status` reports: since start, and over a recent window.
//!
//! [`LoopStats`](crate::histogram::LoopStats) counts since start, lock-free, written by the
//! control thread. Off the control thread, [`LoopWindow`] keeps a ring of copies of those
//! counts, one per [`SAMPLE_EVERY`] (taken by [`run_sampler`], a task of the server's
//! runtime), so `status` can also say how the loop did over the last [`WINDOW`]: an operator
//! looking at a running stage wants to know whether it is fine *now* — a stall an hour ago
//! should neither hide a loop that misses deadlines at this moment nor make a healthy one look
//! sick. The window is the span from the oldest copy younger than `WINDOW` to now (shorter
//! just after start), and `status` says how long it is.
//!
//! Percentiles need a scan of the whole histogram (a few thousand bins); `status` may be
//! polled at kHz rates, so they are computed at most once per [`REFRESH`] and served from a
//! cache in between. Tick and miss counts since start are read live.

use crate::control::LoopShared;
use crate::histogram::Counts;
use pas_protocol::{LatenessUs, RecentLoop};
use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The span `status` calls recent.
pub const WINDOW: Duration = Duration::from_secs(10);
/// How often a copy of the counts is kept.
pub const SAMPLE_EVERY: Duration = Duration::from_secs(1);
/// How long computed percentiles are served before they are computed again.
pub const REFRESH: Duration = Duration::from_millis(100);

/// Loop timing over a recent window and since start.
pub struct LoopWindow {
    shared: Arc<LoopShared>,
    inner: Mutex<Inner>,
}

struct Inner {
    /// Copies of the counts, oldest first.
    ring: VecDeque<(Instant, Counts)>,
    /// The last report and when it was computed.
    cached: Option<(Instant, LatenessUs, RecentLoop)>,
}

impl LoopWindow {
    /// A window over `shared`'s statistics, starting now.
    pub fn new(shared: Arc<LoopShared>) -> LoopWindow {
        let first = (Instant::now(), shared.stats.counts());
        LoopWindow {
            shared,
            inner: Mutex::new(Inner {
                ring: VecDeque::from([first]),
                cached: None,
            }),
        }
    }

    /// Keeps a copy of the counts as they are now and forgets copies older than the window.
    pub fn sample(&self) {
        self.sample_at(Instant::now());
    }

    fn sample_at(&self, now: Instant) {
        let counts = self.shared.stats.counts();
        let mut inner = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        inner.ring.push_back((now, counts));
        // Keep the newest copy at least `WINDOW` old, so that the window is full.
        while inner.ring.len() > 1 && now.duration_since(inner.ring[1].0) >= WINDOW {
            inner.ring.pop_front();
        }
    }

    /// Lateness since start and the recent window's timing (cached up to [`REFRESH`]).
    pub fn report(&self) -> (LatenessUs, RecentLoop) {
        self.report_at(Instant::now())
    }

    fn report_at(&self, now: Instant) -> (LatenessUs, RecentLoop) {
        let mut inner = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((at, since_start, recent)) = &inner.cached {
            if now.saturating_duration_since(*at) < REFRESH {
                return (*since_start, *recent);
            }
        }
        let counts = self.shared.stats.counts();
        let (then, older) = inner
            .ring
            .iter()
            .find(|(t, _)| now.saturating_duration_since(*t) <= WINDOW)
            .or(inner.ring.back())
            .expect("the ring is never empty");
        let d = counts.since(older);
        let recent = RecentLoop {
            window_s: now.saturating_duration_since(*then).as_secs_f64(),
            ticks: d.ticks,
            missed_deadlines: d.missed_deadlines,
            lateness_us: d.lateness_us(),
        };
        let since_start = counts.lateness_us();
        inner.cached = Some((now, since_start, recent));
        (since_start, recent)
    }
}

/// Keeps `window` sampled every [`SAMPLE_EVERY`], for as long as the runtime runs.
pub async fn run_sampler(window: Arc<LoopWindow>) {
    let mut t = tokio::time::interval(SAMPLE_EVERY);
    t.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        t.tick().await;
        window.sample();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ticks(shared: &LoopShared, n: u64, lateness_ns: u64) {
        for _ in 0..n {
            shared.stats.record_lateness(lateness_ns);
            shared.stats.count_tick();
        }
    }

    #[test]
    fn the_window_forgets_what_is_older_than_it() {
        let shared = Arc::new(LoopShared::default());
        let t0 = Instant::now();
        let w = LoopWindow::new(shared.clone());
        // A bad first second: 3 ms late ticks and 50 missed deadlines.
        ticks(&shared, 100, 3_000_000);
        shared.stats.count_missed(50);
        w.sample_at(t0 + Duration::from_secs(1));
        // Then 20 healthy seconds.
        for s in 2..=21 {
            ticks(&shared, 1000, 2_000);
            w.sample_at(t0 + Duration::from_secs(s));
        }
        let (since_start, recent) = w.report_at(t0 + Duration::from_secs(21));
        assert_eq!(since_start.max, 3000.0);
        assert_eq!(recent.missed_deadlines, 0);
        assert_eq!(recent.ticks, 10_000);
        assert_eq!(recent.lateness_us.max, 2.25);
        assert!((recent.window_s - 10.0).abs() < 1e-9, "{}", recent.window_s);
        // The ring holds one window of copies, not the daemon's whole life.
        let kept = w.inner.lock().unwrap().ring.len();
        assert!(kept <= 11, "{kept} copies kept");
    }

    #[test]
    fn just_after_start_the_window_is_what_there_is_and_reports_are_cached() {
        let shared = Arc::new(LoopShared::default());
        let w = LoopWindow::new(shared.clone());
        ticks(&shared, 10, 5_000);
        shared.stats.count_missed(3);
        let now = Instant::now() + Duration::from_millis(500);
        let (_, recent) = w.report_at(now);
        assert_eq!((recent.ticks, recent.missed_deadlines), (10, 3));
        assert!(recent.window_s > 0.4 && recent.window_s <= WINDOW.as_secs_f64());
        // Within `REFRESH` the cached report is served; after it, new counts show.
        ticks(&shared, 10, 5_000);
        assert_eq!(w.report_at(now + REFRESH / 2).1.ticks, 10);
        assert_eq!(w.report_at(now + REFRESH).1.ticks, 20);
    }
}
