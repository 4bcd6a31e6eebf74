//! The project's one deterministic PRNG: training sets, initial weights, the simulator's
//! encoder noise, the calibration fit's restarts, tests.
//!
//! [`Rng`] is xoshiro256** seeded through SplitMix64 (the seeding its authors recommend), so
//! any `u64` seed — including 0 — gives a well-mixed state. It is `Copy`, allocation-free and
//! reproducible across platforms: the same seed gives the same sequence everywhere, which makes
//! training runs, simulations and tests repeatable. Users that share a seed but must not share
//! a stream (the stage and the simulator are both seeded from `--seed`) mix a constant of their
//! own into it.

/// Deterministic pseudo-random number generator (xoshiro256**).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rng {
    s: [u64; 4],
}

/// One step of SplitMix64, used to expand the seed into the xoshiro state.
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Rng {
    /// A generator whose whole sequence is determined by `seed`.
    pub fn new(seed: u64) -> Rng {
        let mut sm = seed;
        let s = [
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
        ];
        Rng { s }
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let result = self.s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = self.s[1] << 17;
        self.s[2] ^= self.s[0];
        self.s[3] ^= self.s[1];
        self.s[1] ^= self.s[2];
        self.s[0] ^= self.s[3];
        self.s[2] ^= t;
        self.s[3] = self.s[3].rotate_left(45);
        result
    }

    /// Uniform in [0, 1), with 53 random bits (every value a multiple of 2^-53).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn uniform_in(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Standard normal (mean 0, variance 1), by the Box–Muller transform. One of the pair is
    /// discarded so that the generator stays a plain `Copy` state with no cached value.
    pub fn normal(&mut self) -> f64 {
        // 1 - uniform() lies in (0, 1], so the logarithm is finite.
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (core::f64::consts::TAU * u2).cos()
    }

    /// Two independent standard normals, by the Box–Muller transform (both of the pair, for
    /// the cost of one [`Rng::normal`]).
    pub fn normal_pair(&mut self) -> [f64; 2] {
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (core::f64::consts::TAU * u2).sin_cos();
        [r * c, r * s]
    }

    /// Uniform integer in `0..n` (`n` > 0), by Lemire's multiply-shift (bias below 2^-64·n).
    pub fn below(&mut self, n: u64) -> u64 {
        ((self.next_u64() as u128 * n as u128) >> 64) as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_sequence_different_seed_different() {
        let mut a = Rng::new(42);
        let mut b = Rng::new(42);
        let mut c = Rng::new(43);
        let va: Vec<u64> = (0..8).map(|_| a.next_u64()).collect();
        let vb: Vec<u64> = (0..8).map(|_| b.next_u64()).collect();
        let vc: Vec<u64> = (0..8).map(|_| c.next_u64()).collect();
        assert_eq!(va, vb);
        assert_ne!(va, vc);
    }

    #[test]
    fn uniform_is_in_range_with_the_right_moments() {
        let mut r = Rng::new(0);
        let n = 100_000;
        let mut sum = 0.0;
        let mut sum2 = 0.0;
        for _ in 0..n {
            let u = r.uniform();
            assert!((0.0..1.0).contains(&u));
            sum += u;
            sum2 += u * u;
        }
        let mean = sum / n as f64;
        let var = sum2 / n as f64 - mean * mean;
        assert!((mean - 0.5).abs() < 0.01, "mean {mean}");
        assert!((var - 1.0 / 12.0).abs() < 0.005, "var {var}");
    }

    #[test]
    fn normal_has_zero_mean_unit_variance() {
        let mut r = Rng::new(7);
        let n = 100_000;
        let mut sum = 0.0;
        let mut sum2 = 0.0;
        for _ in 0..n {
            let z = r.normal();
            assert!(z.is_finite());
            sum += z;
            sum2 += z * z;
        }
        let mean = sum / n as f64;
        let var = sum2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.02, "mean {mean}");
        assert!((var - 1.0).abs() < 0.03, "var {var}");
    }

    #[test]
    fn normal_pairs_are_standard_and_uncorrelated() {
        let mut r = Rng::new(9);
        let n = 50_000;
        let (mut s, mut s2, mut sxy) = ([0.0; 2], [0.0; 2], 0.0);
        for _ in 0..n {
            let z = r.normal_pair();
            for k in 0..2 {
                assert!(z[k].is_finite());
                s[k] += z[k];
                s2[k] += z[k] * z[k];
            }
            sxy += z[0] * z[1];
        }
        let n = n as f64;
        for k in 0..2 {
            let mean = s[k] / n;
            let var = s2[k] / n - mean * mean;
            assert!(mean.abs() < 0.02, "mean[{k}] {mean}");
            assert!((var - 1.0).abs() < 0.03, "var[{k}] {var}");
        }
        assert!((sxy / n).abs() < 0.02, "correlation {}", sxy / n);
        // The first of a pair is what `normal` gives from the same state.
        assert_eq!(Rng::new(4).normal_pair()[0], Rng::new(4).normal());
    }

    #[test]
    fn below_stays_below() {
        let mut r = Rng::new(1);
        let mut seen = [false; 5];
        for _ in 0..1000 {
            let k = r.below(5);
            assert!(k < 5);
            seen[k as usize] = true;
        }
        assert!(seen.iter().all(|&s| s));
    }
}
