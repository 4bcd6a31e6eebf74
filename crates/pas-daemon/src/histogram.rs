//! The control loop's lateness histogram and counters, shared lock-free between the control
//! thread (the only writer) and `status` readers.
//!
//! Bins are fixed at construction, so recording never allocates: 0.25 µs bins up to 250 µs
//! (where a healthy loop lives), 10 µs bins up to 10 ms, 1 ms bins up to 1 s, one overflow
//! bin. Percentiles report the upper edge of their bin (an upper bound, never flattering);
//! `max` is exact. Each counter has a single writer, which updates it with a relaxed load and
//! store (no read-modify-write instruction needed); readers may see a histogram a few
//! samples behind, which is fine for a status report.

use pas_protocol::LatenessUs;
use std::sync::atomic::{AtomicU64, Ordering};

/// A stall at least this long is counted in `stalls` and logged (by a non-real-time thread).
pub const STALL_REPORT_NS: u64 = 1_000_000;

const FINE_BIN_NS: u64 = 250;
const FINE_LIMIT_NS: u64 = 250_000;
const MID_BIN_NS: u64 = 10_000;
const MID_LIMIT_NS: u64 = 10_000_000;
const COARSE_BIN_NS: u64 = 1_000_000;
const COARSE_LIMIT_NS: u64 = 1_000_000_000;

const FINE_BINS: usize = (FINE_LIMIT_NS / FINE_BIN_NS) as usize;
const MID_BINS: usize = ((MID_LIMIT_NS - FINE_LIMIT_NS) / MID_BIN_NS) as usize;
const COARSE_BINS: usize = ((COARSE_LIMIT_NS - MID_LIMIT_NS) / COARSE_BIN_NS) as usize;
/// Number of bins, overflow included.
pub const BINS: usize = FINE_BINS + MID_BINS + COARSE_BINS + 1;

fn bin_of(ns: u64) -> usize {
    if ns < FINE_LIMIT_NS {
        (ns / FINE_BIN_NS) as usize
    } else if ns < MID_LIMIT_NS {
        FINE_BINS + ((ns - FINE_LIMIT_NS) / MID_BIN_NS) as usize
    } else if ns < COARSE_LIMIT_NS {
        FINE_BINS + MID_BINS + ((ns - MID_LIMIT_NS) / COARSE_BIN_NS) as usize
    } else {
        BINS - 1
    }
}

/// Upper edge of a bin, ns (the overflow bin reports the limit).
fn upper_edge_ns(bin: usize) -> u64 {
    if bin < FINE_BINS {
        (bin as u64 + 1) * FINE_BIN_NS
    } else if bin < FINE_BINS + MID_BINS {
        FINE_LIMIT_NS + ((bin - FINE_BINS) as u64 + 1) * MID_BIN_NS
    } else if bin < BINS - 1 {
        MID_LIMIT_NS + ((bin - FINE_BINS - MID_BINS) as u64 + 1) * COARSE_BIN_NS
    } else {
        COARSE_LIMIT_NS
    }
}

fn bump(c: &AtomicU64, by: u64) {
    c.store(
        c.load(Ordering::Relaxed).wrapping_add(by),
        Ordering::Relaxed,
    );
}

/// Lateness histogram and loop counters. One writer (the control thread), any readers.
pub struct LoopStats {
    bins: Box<[AtomicU64]>,
    max_ns: AtomicU64,
    ticks: AtomicU64,
    missed_deadlines: AtomicU64,
    stalls: AtomicU64,
    longest_stall_ns: AtomicU64,
}

impl Default for LoopStats {
    fn default() -> Self {
        Self::new()
    }
}

impl LoopStats {
    /// Empty statistics.
    pub fn new() -> LoopStats {
        LoopStats {
            bins: (0..BINS).map(|_| AtomicU64::new(0)).collect(),
            max_ns: AtomicU64::new(0),
            ticks: AtomicU64::new(0),
            missed_deadlines: AtomicU64::new(0),
            stalls: AtomicU64::new(0),
            longest_stall_ns: AtomicU64::new(0),
        }
    }

    /// A stall that has lasted `ns` so far (updates the longest). Writer only.
    pub fn record_stall(&self, ns: u64) {
        if ns > self.longest_stall_ns.load(Ordering::Relaxed) {
            self.longest_stall_ns.store(ns, Ordering::Relaxed);
        }
    }

    /// Counts one finished stall of at least [`STALL_REPORT_NS`]. Writer only.
    pub fn count_stall(&self) {
        bump(&self.stalls, 1);
    }

    /// Stalls of at least [`STALL_REPORT_NS`] since start.
    pub fn stalls(&self) -> u64 {
        self.stalls.load(Ordering::Relaxed)
    }

    /// The longest stall since start, ns.
    pub fn longest_stall_ns(&self) -> u64 {
        self.longest_stall_ns.load(Ordering::Relaxed)
    }

    /// Records one tick that started `lateness_ns` after its deadline. Writer only.
    pub fn record_lateness(&self, lateness_ns: u64) {
        bump(&self.bins[bin_of(lateness_ns)], 1);
        if lateness_ns > self.max_ns.load(Ordering::Relaxed) {
            self.max_ns.store(lateness_ns, Ordering::Relaxed);
        }
    }

    /// Counts one tick run (with or without a lateness measurement). Writer only.
    pub fn count_tick(&self) {
        bump(&self.ticks, 1);
    }

    /// Counts skipped deadlines. Writer only.
    pub fn count_missed(&self, n: u64) {
        bump(&self.missed_deadlines, n);
    }

    /// Ticks run.
    pub fn ticks(&self) -> u64 {
        self.ticks.load(Ordering::Relaxed)
    }

    /// Deadlines skipped.
    pub fn missed_deadlines(&self) -> u64 {
        self.missed_deadlines.load(Ordering::Relaxed)
    }

    /// Number of lateness measurements.
    pub fn samples(&self) -> u64 {
        self.bins.iter().map(|b| b.load(Ordering::Relaxed)).sum()
    }

    /// Lateness percentiles in µs since start (all zero before the first measurement).
    pub fn lateness_us(&self) -> LatenessUs {
        self.counts().lateness_us()
    }

    /// A copy of the counts (allocates: for readers off the control thread).
    pub fn counts(&self) -> Counts {
        Counts {
            bins: self
                .bins
                .iter()
                .map(|b| b.load(Ordering::Relaxed))
                .collect(),
            ticks: self.ticks(),
            missed_deadlines: self.missed_deadlines(),
            max_ns: self.max_ns.load(Ordering::Relaxed),
        }
    }
}

/// The histogram and counters at one moment, or the difference of two moments.
#[derive(Debug, Clone, PartialEq)]
pub struct Counts {
    bins: Vec<u64>,
    /// Ticks run.
    pub ticks: u64,
    /// Deadlines skipped.
    pub missed_deadlines: u64,
    /// The largest lateness, ns: exact since start; over a difference, the upper edge of the
    /// highest bin that filled in between (never flattering), at most the exact maximum.
    max_ns: u64,
}

impl Counts {
    /// What was counted after `earlier` up to `self` (`earlier` must be an older copy of the
    /// same statistics).
    pub fn since(&self, earlier: &Counts) -> Counts {
        let bins: Vec<u64> = self
            .bins
            .iter()
            .zip(&earlier.bins)
            .map(|(now, then)| now.saturating_sub(*then))
            .collect();
        let max_ns = bins
            .iter()
            .rposition(|&c| c > 0)
            .map_or(0, |b| upper_edge_ns(b).min(self.max_ns));
        Counts {
            bins,
            ticks: self.ticks.saturating_sub(earlier.ticks),
            missed_deadlines: self
                .missed_deadlines
                .saturating_sub(earlier.missed_deadlines),
            max_ns,
        }
    }

    /// Lateness percentiles in µs (all zero without a measurement).
    pub fn lateness_us(&self) -> LatenessUs {
        let total: u64 = self.bins.iter().sum();
        if total == 0 {
            return LatenessUs::default();
        }
        let max_ns = self.max_ns;
        let pct = |q: f64| -> f64 {
            let rank = ((q * total as f64).ceil() as u64).clamp(1, total);
            let mut seen = 0;
            for (bin, &c) in self.bins.iter().enumerate() {
                seen += c;
                if seen >= rank {
                    return upper_edge_ns(bin).min(max_ns.max(1)) as f64 / 1000.0;
                }
            }
            max_ns as f64 / 1000.0
        };
        LatenessUs {
            p50: pct(0.50),
            p99: pct(0.99),
            p999: pct(0.999),
            max: max_ns as f64 / 1000.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bins_are_contiguous() {
        let mut last = 0;
        for ns in [
            0,
            249,
            250,
            249_999,
            250_000,
            9_999_999,
            10_000_000,
            999_999_999,
        ] {
            let b = bin_of(ns);
            assert!(b >= last);
            assert!(upper_edge_ns(b) > ns, "{ns}");
            last = b;
        }
        assert_eq!(bin_of(5_000_000_000), BINS - 1);
    }

    #[test]
    fn percentiles_of_a_known_distribution() {
        let s = LoopStats::new();
        // 1000 samples: 990 at 2 µs, 9 at 40 µs, 1 at 3 ms.
        for _ in 0..990 {
            s.record_lateness(2_000);
        }
        for _ in 0..9 {
            s.record_lateness(40_000);
        }
        s.record_lateness(3_000_000);
        let l = s.lateness_us();
        assert_eq!(l.p50, 2.25);
        assert_eq!(l.p99, 2.25);
        assert_eq!(l.p999, 40.25);
        assert_eq!(l.max, 3000.0);
        assert_eq!(s.samples(), 1000);
    }

    #[test]
    fn empty_is_zero() {
        assert_eq!(LoopStats::new().lateness_us(), LatenessUs::default());
    }

    #[test]
    fn a_difference_counts_only_what_came_between() {
        let s = LoopStats::new();
        for _ in 0..100 {
            s.record_lateness(3_000_000);
            s.count_tick();
        }
        s.count_missed(30);
        let then = s.counts();
        for _ in 0..1000 {
            s.record_lateness(2_000);
            s.count_tick();
        }
        s.count_missed(2);
        let d = s.counts().since(&then);
        assert_eq!((d.ticks, d.missed_deadlines), (1000, 2));
        let l = d.lateness_us();
        assert_eq!((l.p50, l.p999), (2.25, 2.25));
        // The 3 ms ticks before the window do not count in its maximum; since start they do.
        assert_eq!(l.max, 2.25);
        assert_eq!(s.lateness_us().max, 3000.0);
        assert_eq!(
            s.counts().since(&s.counts()).lateness_us(),
            LatenessUs::default()
        );
    }
}
