//! The simulated incremental encoder: quadrature counting at a finite sample rate,
//! quantisation to the scale's resolution, optional read noise.
//!
//! An incremental encoder produces a quadrature signal that advances one state per count
//! (0.061 µm for the paper's magnetic scales). The counter samples it at `sample_rate_hz`
//! (100 kHz in the paper) and can follow at most one state change per sample: the maximum
//! speed is `resolution × sample rate` = 0.061 µm × 100 kHz = 6.1 mm/s, the paper's figure.
//! Faster motion makes the counter see a jump of two states (ambiguous: counted as nothing)
//! or more (aliased: three forward look like one back), so counts are lost for good — the
//! reading keeps an offset from the truth afterwards. The reading itself never moves faster
//! than the limit, so a jump check on positions cannot see this; the decoder's error flag
//! can (an illegal two-state transition, [`EncoderParams::overspeed_is_error`]), and the
//! simulator turns it into a read error — the fault signature the controller must act on.
//! [`Encoder::lost_counts`] tells a test how many counts were lost.

use serde::{Deserialize, Serialize};

/// Parameters of one axis's encoder.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EncoderParams {
    /// Length of one count, µm (the paper's scales: 0.061 µm).
    pub resolution_um: f64,
    /// Counter sample rate, Hz (the paper's CVS: 100 kHz).
    pub sample_rate_hz: f64,
    /// Standard deviation of the read noise, counts (0 = none). Each tick's reading is the
    /// count plus this noise rounded to whole counts; the true count is not disturbed.
    pub noise_counts_rms: f64,
    /// Whether the decoder flags an illegal transition (both quadrature channels changed
    /// between two samples: the scale moved two states, faster than the counter follows), as
    /// decoder chips do with an error flag. The simulator then fails the next position read
    /// with a read error, once per event (the flag clears on read); the counts stay lost.
    pub overspeed_is_error: bool,
    /// What the counter reads at the stage's true 0, µm: an incremental encoder starts
    /// counting wherever it is at power-up, so its zero is arbitrary (default 0: the reading
    /// is the true position, as with an absolute sensor). Any value other than 0 makes the
    /// simulated plant ask to be referenced (`Plant::needs_reference`).
    pub offset_um: f64,
}

impl Default for EncoderParams {
    /// The paper's encoder, with half a count of read noise (a reading that flickers by one
    /// count now and then, as a magnetic scale at 0.1 mm gap does).
    fn default() -> Self {
        EncoderParams {
            resolution_um: 0.061,
            sample_rate_hz: 100_000.0,
            noise_counts_rms: 0.5,
            overspeed_is_error: true,
            offset_um: 0.0,
        }
    }
}

impl EncoderParams {
    /// The maximum speed the counter follows, µm/s (resolution × sample rate).
    pub fn max_speed_um_per_s(&self) -> f64 {
        self.resolution_um * self.sample_rate_hz
    }
}

/// The state of one encoder.
#[derive(Debug, Clone, Copy)]
pub struct Encoder {
    resolution_um: f64,
    inv_resolution: f64,
    /// The reading at the true 0, µm (the scale is read shifted by it).
    offset_um: f64,
    samples_per_tick: u32,
    noise_counts_rms: f64,
    /// Index of the scale's state under the sensor (the truth, floor(x / resolution)).
    scale_index: i64,
    /// Position at the end of the previous tick, µm.
    last_um: f64,
    /// What the counter has counted.
    counter: i64,
    /// Read noise of the current tick, counts.
    noise_counts: i64,
    lost_counts: u64,
    illegal_transitions: u64,
    /// An illegal transition happened since the flag was last taken.
    overspeed_flag: bool,
}

impl Encoder {
    /// An encoder at `position_um` with a counter that reads that position.
    pub fn new(p: &EncoderParams, period_s: f64, position_um: f64) -> Encoder {
        let inv = 1.0 / p.resolution_um;
        let position_um = position_um + p.offset_um;
        let index = (position_um * inv).floor() as i64;
        Encoder {
            resolution_um: p.resolution_um,
            inv_resolution: inv,
            offset_um: p.offset_um,
            samples_per_tick: ((p.sample_rate_hz * period_s).round() as u32).max(1),
            noise_counts_rms: p.noise_counts_rms,
            scale_index: index,
            last_um: position_um,
            counter: index,
            noise_counts: 0,
            lost_counts: 0,
            illegal_transitions: 0,
            overspeed_flag: false,
        }
    }

    /// Follows the scale from the previous position to `position_um` over one tick (linear
    /// motion in between, sampled `sample_rate × period` times). `normal` is a standard normal
    /// draw for the read noise.
    #[inline]
    pub fn update(&mut self, position_um: f64, normal: f64) {
        let position_um = position_um + self.offset_um;
        let index = (position_um * self.inv_resolution).floor() as i64;
        let delta = index - self.scale_index;
        if delta.unsigned_abs() < u64::from(self.samples_per_tick) {
            // At most one state change per sample: the counter follows exactly.
            self.counter += delta;
        } else {
            self.follow_fast(position_um);
        }
        self.scale_index = index;
        self.last_um = position_um;
        self.noise_counts = if self.noise_counts_rms > 0.0 {
            (normal * self.noise_counts_rms).round() as i64
        } else {
            0
        };
    }

    /// Sample-by-sample quadrature decoding when the motion may exceed one count per sample.
    #[cold]
    fn follow_fast(&mut self, position_um: f64) {
        let n = self.samples_per_tick;
        let mut prev = self.scale_index;
        for j in 1..=n {
            let x = self.last_um + (position_um - self.last_um) * (f64::from(j) / f64::from(n));
            let idx = (x * self.inv_resolution).floor() as i64;
            let step = idx - prev;
            // The decoder sees only the quadrature state, i.e. the index modulo 4.
            let seen = match step.rem_euclid(4) {
                1 => 1,
                3 => -1,
                2 => {
                    // Both channels changed: ambiguous, not counted, flagged.
                    self.illegal_transitions += 1;
                    self.overspeed_flag = true;
                    0
                }
                _ => 0, // no change (or four states: invisible)
            };
            self.counter += seen;
            self.lost_counts += (step - seen).unsigned_abs();
            prev = idx;
        }
    }

    /// The reading, µm: counted position plus this tick's read noise, quantised.
    #[inline]
    pub fn position_um(&self) -> f64 {
        (self.counter + self.noise_counts) as f64 * self.resolution_um
    }

    /// The count the counter holds (without read noise).
    pub fn counts(&self) -> i64 {
        self.counter
    }

    /// Counts lost or miscounted so far because the scale moved faster than the counter can
    /// follow.
    pub fn lost_counts(&self) -> u64 {
        self.lost_counts
    }

    /// Illegal transitions (two-state jumps) the decoder has seen so far.
    pub fn illegal_transitions(&self) -> u64 {
        self.illegal_transitions
    }

    /// Takes the decoder's error flag: whether an illegal transition happened since the last
    /// call.
    pub fn take_overspeed_flag(&mut self) -> bool {
        std::mem::replace(&mut self.overspeed_flag, false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quiet() -> EncoderParams {
        EncoderParams {
            noise_counts_rms: 0.0,
            ..EncoderParams::default()
        }
    }

    #[test]
    fn quantizes_to_counts() {
        let mut e = Encoder::new(&quiet(), 1e-4, 0.0);
        e.update(0.1, 0.0);
        assert!((e.position_um() - 0.061).abs() < 1e-12);
        e.update(0.12, 0.0);
        assert!((e.position_um() - 0.061).abs() < 1e-12);
        e.update(0.123, 0.0);
        assert!((e.position_um() - 0.122).abs() < 1e-12);
        assert_eq!(e.lost_counts(), 0);
    }

    #[test]
    fn follows_up_to_the_max_speed_and_loses_counts_beyond() {
        let p = quiet();
        assert!((p.max_speed_um_per_s() - 6100.0).abs() < 1e-9);
        let period = 1e-4;
        // 5 mm/s for 100 ticks: exact.
        let mut e = Encoder::new(&p, period, 0.0);
        let mut x = 0.0;
        for _ in 0..100 {
            x += 5000.0 * period;
            e.update(x, 0.0);
        }
        assert_eq!(e.counts(), (x / p.resolution_um).floor() as i64);
        assert_eq!(e.lost_counts(), 0);
        // 15 mm/s: the counter falls behind the truth.
        let mut e = Encoder::new(&p, period, 0.0);
        let mut x = 0.0;
        for _ in 0..100 {
            x += 15_000.0 * period;
            e.update(x, 0.0);
        }
        let truth = (x / p.resolution_um).floor() as i64;
        assert!(e.lost_counts() > 0);
        assert!(
            (e.counts() - truth).abs() > 100,
            "{} vs {truth}",
            e.counts()
        );
    }

    #[test]
    fn noise_is_whole_counts_and_does_not_accumulate() {
        let p = EncoderParams {
            noise_counts_rms: 2.0,
            ..EncoderParams::default()
        };
        let mut e = Encoder::new(&p, 1e-4, 1.0);
        e.update(1.0, 1.3);
        let noisy = e.position_um();
        let k = (noisy / p.resolution_um).round();
        assert!((noisy - k * p.resolution_um).abs() < 1e-9);
        e.update(1.0, 0.0);
        assert_eq!(e.counts(), (1.0f64 / p.resolution_um).floor() as i64);
    }
}
