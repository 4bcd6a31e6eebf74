//! The classical Preisach hysteresis operator of the simulated actuator.
//!
//! This module owns the weight density over the Preisach half-plane (in Everett-function
//! form, [`Density`]) and the operator with its memory ([`Preisach`]).
//!
//! # The model
//! A Preisach operator is a weighted continuum of relays `γ(α, β)`, `α ≥ β`: a relay switches
//! up (to 1) when the input reaches `α` and down (to 0) when it falls to `β`. The output is the
//! weight of the relays that are up. With the *Everett function*
//! `E(α, β)` = the weight of the triangle `{β ≤ β' ≤ α' ≤ α}`, and the memory kept as the
//! alternating sequence of dominant extrema `u_min = s₀ < s₁ > s₂ < … ` ending in the current
//! input `s_n`, the output is (relays 0/1, negative saturation as the start)
//!
//! ```text
//! y = Σ_{k=1..n} ±E(max(s_{k-1}, s_k), min(s_{k-1}, s_k))      (+ for rising, − for falling)
//! ```
//!
//! New extrema are pushed on reversals and wiped out in pairs when the input passes the
//! extremum two places back (the *wiping-out* property), so the stack holds only what can still
//! influence the future. The sum over the finished segments is cached as a prefix sum next to
//! each extremum, so a tick costs one Everett evaluation for the current segment (amortised
//! O(1), worst case O(memory length) when a long run of extrema is wiped at once). There is no
//! grid and no allocation.
//!
//! # The density
//! The weight density is a mixture of [`Component`]s. Each is a *logistic bump* in one
//! coordinate — the switch-up threshold `α`, the switch-down threshold `β`, or the loop centre
//! `(α+β)/2` — times a *uniform band of loop widths* `α − β ∈ [width_min_v, width_max_v]`. The
//! logistic distribution is Gaussian-like but has elementary antiderivatives (`σ`, softplus),
//! so every component has a closed-form Everett function and the mixture's is their weighted
//! sum. A centre-anchored component of zero width is a density on the diagonal `α = β`: the
//! reversible (non-hysteretic) part of the actuator. Why these shapes: the paper's numbers need
//! a wide, asymmetric loop with a steep rise on every upward branch near duty 0.75–0.79, i.e. a
//! concentration of switch-up thresholds with switch-down thresholds spread below them — an
//! α-anchored band — plus a broad near-diagonal background; see the crate docs for the fit.
//!
//! # Memory capacity
//! The memory is a fixed array of [`MEMORY_CAPACITY`] extrema. When a reversal would overflow
//! it, the innermost stored minor loop (the two most recent stored extrema before the current
//! one) is forgotten first — exactly what wiping-out does when the input closes that loop. The
//! output then changes by that loop's Everett weight, which is tiny for the 30th nested loop;
//! [`Preisach::overflows`] counts these events.

use serde::{Deserialize, Serialize};

/// Number of extrema (including the start `u_min` and the current input) the memory holds.
pub const MEMORY_CAPACITY: usize = 64;

/// Maximum number of density components (fixed so the operator needs no heap).
pub const MAX_COMPONENTS: usize = 6;

/// Which coordinate of the Preisach half-plane a component's logistic bump is placed on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Anchor {
    /// Bump on the switch-up threshold `α`; `β = α − width`.
    Alpha,
    /// Bump on the switch-down threshold `β`; `α = β + width`.
    Beta,
    /// Bump on the loop centre `(α + β)/2`; the loop extends `width/2` either side.
    #[default]
    Center,
}

/// One component of the Preisach weight density, in input volts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Component {
    /// Relative weight (dimensionless, ≥ 0). The mixture is normalised so that the major loop
    /// spans the whole stroke; a component's share of the stroke is its weight times its
    /// Everett value over the input range, divided by the same sum over all components.
    pub weight: f64,
    /// The coordinate the logistic bump is placed on.
    pub anchor: Anchor,
    /// Location of the bump, V (on the −100..+100 V driver range).
    pub center_v: f64,
    /// Logistic scale of the bump, V (standard deviation = scale·π/√3). Must be > 0.
    pub scale_v: f64,
    /// Smallest loop width `α − β` of the component's relays, V (≥ 0).
    pub width_min_v: f64,
    /// Largest loop width `α − β`, V (≥ `width_min_v`; equal = a single width).
    pub width_max_v: f64,
}

impl Default for Component {
    fn default() -> Self {
        Component {
            weight: 1.0,
            anchor: Anchor::Center,
            center_v: 0.0,
            scale_v: 20.0,
            width_min_v: 0.0,
            width_max_v: 0.0,
        }
    }
}

/// Logistic sigmoid `1/(1+e^{−z})`.
#[inline]
fn sigmoid(z: f64) -> f64 {
    if z >= 0.0 {
        1.0 / (1.0 + (-z).exp())
    } else {
        let e = z.exp();
        e / (1.0 + e)
    }
}

/// Softplus `ln(1+e^z)`, the antiderivative of the sigmoid.
#[inline]
fn softplus(z: f64) -> f64 {
    if z > 0.0 {
        z + (-z).exp().ln_1p()
    } else {
        z.exp().ln_1p()
    }
}

/// Widths below this (V) are treated as a single width (the band's linear ramp degenerates to
/// a step).
const WIDTH_EPS_V: f64 = 1e-9;

impl Component {
    /// CDF of the bump at `x` V.
    #[inline]
    fn cdf(&self, x: f64) -> f64 {
        sigmoid((x - self.center_v) / self.scale_v)
    }

    /// Antiderivative of the CDF at `x`, V.
    #[inline]
    fn cdf_integral(&self, x: f64) -> f64 {
        self.scale_v * softplus((x - self.center_v) / self.scale_v)
    }

    /// The CDF and its antiderivative at `x`, sharing one exponential.
    #[inline]
    fn cdf_and_integral(&self, x: f64) -> (f64, f64) {
        let z = (x - self.center_v) / self.scale_v;
        let e = (-z.abs()).exp();
        let cdf = if z >= 0.0 {
            1.0 / (1.0 + e)
        } else {
            e / (1.0 + e)
        };
        (cdf, self.scale_v * (z.max(0.0) + e.ln_1p()))
    }

    /// Everett function of the (unnormalised) component: its weight over the triangle
    /// `{β ≤ β' ≤ α' ≤ α}`. Zero for `α ≤ β`.
    pub fn everett(&self, alpha: f64, beta: f64) -> f64 {
        let span = alpha - beta;
        if span <= 0.0 || span < self.width_min_v {
            return 0.0;
        }
        let r_lo = self.width_min_v;
        let r_hi = self.width_max_v.max(r_lo);
        let dr = r_hi - r_lo;
        let e = match self.anchor {
            Anchor::Alpha => {
                // ∫_{β}^{α} p(a) F(a − β) da, F the width CDF (ramp over the band).
                let a1 = beta + r_lo;
                let a2 = beta + r_hi;
                if dr < WIDTH_EPS_V {
                    self.cdf(alpha) - self.cdf(a1)
                } else {
                    let top = alpha.min(a2);
                    // J(a) = P(a)(a − a1) − ∫P, so the ramp part is (J(top) − J(a1))/dr.
                    let (p_top, i_top) = self.cdf_and_integral(top);
                    let ramp = (p_top * (top - a1) - i_top + self.cdf_integral(a1)) / dr;
                    let full = if alpha > a2 {
                        self.cdf(alpha) - self.cdf(a2)
                    } else {
                        0.0
                    };
                    ramp + full
                }
            }
            Anchor::Beta => {
                // ∫_{β}^{α} q(b) F(α − b) db.
                let b1 = alpha - r_hi;
                let b2 = alpha - r_lo;
                if dr < WIDTH_EPS_V {
                    self.cdf(b2) - self.cdf(beta)
                } else {
                    let low = beta.max(b1);
                    // K(b) = Q(b)(b2 − b) + ∫Q; the ramp part is (K(b2) − K(low))/dr.
                    let (q_low, i_low) = self.cdf_and_integral(low);
                    let ramp = (self.cdf_integral(b2) - q_low * (b2 - low) - i_low) / dr;
                    let full = if b1 > beta {
                        self.cdf(b1) - self.cdf(beta)
                    } else {
                        0.0
                    };
                    ramp + full
                }
            }
            Anchor::Center => {
                // ∫_{r_lo}^{min(r_hi, α−β)} f(r) [G(α − r/2) − G(β + r/2)] dr.
                if dr < WIDTH_EPS_V {
                    let h = 0.5 * r_lo;
                    self.cdf(alpha - h) - self.cdf(beta + h)
                } else {
                    let at = |r: f64| {
                        self.cdf_integral(alpha - 0.5 * r) + self.cdf_integral(beta + 0.5 * r)
                    };
                    // Up to the full span both ends meet at the midpoint: one evaluation.
                    let at_top = if span <= r_hi {
                        2.0 * self.cdf_integral(0.5 * (alpha + beta))
                    } else {
                        at(r_hi)
                    };
                    2.0 * (at(r_lo) - at_top) / dr
                }
            }
        };
        // Rounding can leave a −1e-17 where the exact value is 0.
        e.max(0.0)
    }
}

/// The Preisach weight density: a normalised mixture of [`Component`]s over the input range
/// `[input_min_v, input_max_v]`, scaled to `stroke_um`. Fixed-size, `Copy`, no heap.
#[derive(Debug, Clone, Copy)]
pub struct Density {
    components: [Component; MAX_COMPONENTS],
    /// Weight of each component divided by the mixture's total over the input range, times
    /// the stroke: multiplying a component's Everett value by this gives µm.
    gain_um: [f64; MAX_COMPONENTS],
    count: usize,
    input_min_v: f64,
    input_max_v: f64,
}

/// Why a density could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DensityError {
    /// No components, or more than [`MAX_COMPONENTS`].
    #[error("the density needs 1..={MAX_COMPONENTS} components, got {0}")]
    Count(usize),
    /// A component's parameter is not finite or out of its range.
    #[error("component {index}: {what}")]
    Component {
        /// Index of the component in the list.
        index: usize,
        /// What is wrong.
        what: &'static str,
    },
    /// The input range or the stroke is not usable.
    #[error("{0}")]
    Range(&'static str),
}

impl Density {
    /// Builds the normalised density. `stroke_um` is the output of the major loop's top
    /// (input at `input_max_v` after negative saturation at `input_min_v`).
    pub fn new(
        components: &[Component],
        input_min_v: f64,
        input_max_v: f64,
        stroke_um: f64,
    ) -> Result<Density, DensityError> {
        if components.is_empty() || components.len() > MAX_COMPONENTS {
            return Err(DensityError::Count(components.len()));
        }
        if !(input_min_v.is_finite() && input_max_v.is_finite() && input_max_v > input_min_v) {
            return Err(DensityError::Range(
                "input range must be finite with max > min",
            ));
        }
        if !(stroke_um.is_finite() && stroke_um > 0.0) {
            return Err(DensityError::Range("stroke_um must be finite and > 0"));
        }
        let mut arr = [Component::default(); MAX_COMPONENTS];
        let mut total = 0.0;
        for (index, c) in components.iter().enumerate() {
            let bad = |what| Err(DensityError::Component { index, what });
            if !(c.weight.is_finite() && c.weight >= 0.0) {
                return bad("weight must be finite and >= 0");
            }
            if !c.center_v.is_finite() {
                return bad("center_v must be finite");
            }
            if !(c.scale_v.is_finite() && c.scale_v > 0.0) {
                return bad("scale_v must be finite and > 0");
            }
            if !(c.width_min_v.is_finite() && c.width_min_v >= 0.0) {
                return bad("width_min_v must be finite and >= 0");
            }
            if !(c.width_max_v.is_finite() && c.width_max_v >= c.width_min_v) {
                return bad("width_max_v must be finite and >= width_min_v");
            }
            arr[index] = *c;
            total += c.weight * c.everett(input_max_v, input_min_v);
        }
        if !(total.is_finite() && total > 0.0) {
            return Err(DensityError::Range(
                "the density has no weight inside the input range",
            ));
        }
        let mut gain_um = [0.0; MAX_COMPONENTS];
        for (g, c) in gain_um.iter_mut().zip(components) {
            *g = stroke_um * c.weight / total;
        }
        Ok(Density {
            components: arr,
            gain_um,
            count: components.len(),
            input_min_v,
            input_max_v,
        })
    }

    /// Everett function of the mixture, µm: the output contributed by the relays in the
    /// triangle with vertex `(alpha, beta)`.
    #[inline]
    pub fn everett_um(&self, alpha: f64, beta: f64) -> f64 {
        let mut e = 0.0;
        for i in 0..self.count {
            e += self.gain_um[i] * self.components[i].everett(alpha, beta);
        }
        e
    }

    /// Lower end of the input range, V (negative saturation).
    pub fn input_min_v(&self) -> f64 {
        self.input_min_v
    }

    /// Upper end of the input range, V (positive saturation).
    pub fn input_max_v(&self) -> f64 {
        self.input_max_v
    }
}

/// The Preisach operator with its memory of dominant extrema. `Copy`, fixed size, no heap.
#[derive(Debug, Clone, Copy)]
pub struct Preisach {
    density: Density,
    /// Extrema `s₀ = u_min, s₁, …, s_n` where `s_n` is the current input, V.
    stack: [f64; MEMORY_CAPACITY],
    /// `prefix[k]` = output contributed by the finished segments `s₀→s₁ … s_{k-1}→s_k`, µm.
    prefix: [f64; MEMORY_CAPACITY],
    /// Index of the current input in `stack` (0 = at negative saturation).
    top: usize,
    /// Current output, µm.
    output_um: f64,
    overflows: u64,
}

impl Preisach {
    /// A new operator in negative saturation: input at `u_min`, every relay down, output 0.
    pub fn new(density: Density) -> Preisach {
        let mut stack = [0.0; MEMORY_CAPACITY];
        stack[0] = density.input_min_v;
        Preisach {
            density,
            stack,
            prefix: [0.0; MEMORY_CAPACITY],
            top: 0,
            output_um: 0.0,
            overflows: 0,
        }
    }

    /// The density the operator integrates.
    pub fn density(&self) -> &Density {
        &self.density
    }

    /// Current output, µm.
    pub fn output_um(&self) -> f64 {
        self.output_um
    }

    /// Current input, V.
    pub fn input_v(&self) -> f64 {
        self.stack[self.top]
    }

    /// Number of extrema held, including the start and the current input.
    pub fn memory_len(&self) -> usize {
        self.top + 1
    }

    /// The memory: `u_min`, the dominant extrema, and the current input, V.
    pub fn memory_v(&self) -> &[f64] {
        &self.stack[..=self.top]
    }

    /// How many times a full memory forgot its innermost loop (see the module docs).
    pub fn overflows(&self) -> u64 {
        self.overflows
    }

    /// Signed contribution of the segment `from → to`, µm.
    #[inline]
    fn segment_um(&self, from: f64, to: f64) -> f64 {
        if to > from {
            self.density.everett_um(to, from)
        } else {
            -self.density.everett_um(from, to)
        }
    }

    /// Applies a new input (V, clamped to the input range; a non-finite input is ignored) and
    /// returns the output, µm.
    pub fn apply(&mut self, input_v: f64) -> f64 {
        if !input_v.is_finite() {
            return self.output_um;
        }
        let u = input_v.clamp(self.density.input_min_v, self.density.input_max_v);
        let n = self.top;
        if n == 0 {
            if u > self.stack[0] {
                self.stack[1] = u;
                self.prefix[1] = 0.0;
                self.top = 1;
            } else {
                return self.output_um;
            }
        } else {
            let last = self.stack[n];
            let rising = last > self.stack[n - 1];
            let continues = if rising { u >= last } else { u <= last };
            if continues {
                self.stack[n] = u;
            } else {
                // `last` becomes an extremum; the segment into it is finished.
                if n + 1 >= MEMORY_CAPACITY {
                    self.forget_innermost();
                }
                let n = self.top;
                self.prefix[n] =
                    self.prefix[n - 1] + self.segment_um(self.stack[n - 1], self.stack[n]);
                self.stack[n + 1] = u;
                self.top = n + 1;
            }
            self.wipe_out();
        }
        let n = self.top;
        self.output_um = if n == 0 {
            0.0
        } else {
            self.prefix[n - 1] + self.segment_um(self.stack[n - 1], self.stack[n])
        };
        self.output_um
    }

    /// Wiping-out: while the current input passes the extremum two places back in its own
    /// direction, the pair of extrema before it is removed.
    fn wipe_out(&mut self) {
        while self.top >= 2 {
            let n = self.top;
            let u = self.stack[n];
            let rising = u > self.stack[n - 1];
            let passed = if rising {
                u >= self.stack[n - 2]
            } else {
                u <= self.stack[n - 2]
            };
            if !passed {
                break;
            }
            // Remove s[n-2], s[n-1]: the current segment now starts at s[n-3].
            if n == 2 {
                // Fell back to u_min: negative saturation, every relay down.
                self.stack[0] = self.density.input_min_v;
                self.top = 0;
                return;
            }
            self.stack[n - 2] = u;
            self.top = n - 2;
        }
    }

    /// Frees two slots by dropping the innermost stored loop: the two extrema just before
    /// the current input's start. Keeps the alternation and the nesting.
    fn forget_innermost(&mut self) {
        let n = self.top;
        // stack[n] is the extremum being finished; drop stack[n-2] and stack[n-1].
        debug_assert!(n >= 3);
        self.stack[n - 2] = self.stack[n];
        self.top = n - 2;
        self.overflows += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn band(anchor: Anchor, center_v: f64, width: (f64, f64)) -> Component {
        Component {
            weight: 1.0,
            anchor,
            center_v,
            scale_v: 7.0,
            width_min_v: width.0,
            width_max_v: width.1,
        }
    }

    /// The density of a component at (α, β), written directly from its definition.
    fn density_at(c: &Component, alpha: f64, beta: f64) -> f64 {
        let r = alpha - beta;
        let dr = c.width_max_v - c.width_min_v;
        if r < c.width_min_v || r > c.width_max_v || dr <= 0.0 {
            return 0.0;
        }
        let x = match c.anchor {
            Anchor::Alpha => alpha,
            Anchor::Beta => beta,
            Anchor::Center => 0.5 * (alpha + beta),
        };
        let s = sigmoid((x - c.center_v) / c.scale_v);
        s * (1.0 - s) / c.scale_v / dr
    }

    #[test]
    fn everett_matches_quadrature_of_the_density() {
        for c in [
            band(Anchor::Alpha, 20.0, (10.0, 60.0)),
            band(Anchor::Beta, -10.0, (5.0, 40.0)),
            band(Anchor::Center, 5.0, (0.0, 50.0)),
            band(Anchor::Center, 5.0, (20.0, 30.0)),
        ] {
            for (alpha, beta) in [(60.0, -60.0), (25.0, -5.0), (40.0, 10.0), (0.0, -30.0)] {
                // Midpoint rule over the triangle β ≤ b ≤ a ≤ α.
                let n = 800;
                let h = (alpha - beta) / n as f64;
                let mut sum = 0.0;
                for i in 0..n {
                    let a = beta + (i as f64 + 0.5) * h;
                    for j in 0..n {
                        let b = beta + (j as f64 + 0.5) * h;
                        if b <= a {
                            sum += density_at(&c, a, b) * h * h;
                        }
                    }
                }
                let e = c.everett(alpha, beta);
                // The band edges cut the grid cells: a first-order quadrature error.
                assert!(
                    (e - sum).abs() < 3e-3 * sum.max(0.05),
                    "{:?} at ({alpha}, {beta}): closed form {e}, quadrature {sum}",
                    c.anchor
                );
                // In (width, anchor coordinate) the domain has straight edges along the grid
                // and the integrand is smooth: a tight check of the antiderivatives.
                let (r_lo, r_hi) = (c.width_min_v, c.width_max_v.min(alpha - beta));
                let mut sum2 = 0.0;
                if r_hi > r_lo {
                    let m = 400;
                    let hr = (r_hi - r_lo) / m as f64;
                    for i in 0..m {
                        let r = r_lo + (i as f64 + 0.5) * hr;
                        let (x0, x1) = match c.anchor {
                            Anchor::Alpha => (beta + r, alpha),
                            Anchor::Beta => (beta, alpha - r),
                            Anchor::Center => (beta + 0.5 * r, alpha - 0.5 * r),
                        };
                        let hx = (x1 - x0) / m as f64;
                        for j in 0..m {
                            let x = x0 + (j as f64 + 0.5) * hx;
                            let sg = sigmoid((x - c.center_v) / c.scale_v);
                            sum2 += sg * (1.0 - sg) / c.scale_v / (c.width_max_v - c.width_min_v)
                                * hr
                                * hx;
                        }
                    }
                }
                assert!(
                    (e - sum2).abs() < 1e-5 * sum2.max(0.05),
                    "{:?} at ({alpha}, {beta}): closed form {e}, quadrature {sum2}",
                    c.anchor
                );
            }
        }
    }

    #[test]
    fn single_width_components_are_limits_of_bands() {
        let narrow = |anchor| band(anchor, 10.0, (20.0, 20.0 + 1e-6));
        let single = |anchor| band(anchor, 10.0, (20.0, 20.0));
        for anchor in [Anchor::Alpha, Anchor::Beta, Anchor::Center] {
            for (a, b) in [(50.0, -50.0), (30.0, 5.0), (25.0, 0.0)] {
                let x = narrow(anchor).everett(a, b);
                let y = single(anchor).everett(a, b);
                assert!((x - y).abs() < 1e-5, "{anchor:?} ({a},{b}): {x} vs {y}");
            }
        }
    }

    fn test_density() -> Density {
        Density::new(
            &[
                band(Anchor::Alpha, 50.0, (40.0, 100.0)),
                band(Anchor::Center, 0.0, (0.0, 60.0)),
                Component {
                    weight: 0.3,
                    anchor: Anchor::Center,
                    center_v: 0.0,
                    scale_v: 40.0,
                    width_min_v: 0.0,
                    width_max_v: 0.0,
                },
            ],
            -100.0,
            100.0,
            30.0,
        )
        .unwrap()
    }

    fn run(op: &mut Preisach, inputs: &[f64]) -> Vec<f64> {
        inputs.iter().map(|&u| op.apply(u)).collect()
    }

    /// The memory is `u_min`, then strictly alternating, strictly nested extrema.
    fn assert_memory_invariant(op: &Preisach) {
        let m = op.memory_v();
        assert_eq!(m[0], -100.0);
        for k in 1..m.len() {
            assert!(m[k] != m[k - 1], "zero-length segment in {m:?}");
            if k >= 2 {
                assert!(
                    (m[k] - m[k - 1]) * (m[k - 1] - m[k - 2]) < 0.0,
                    "not alternating: {m:?}"
                );
                assert!(
                    (m[k] - m[k - 1]).abs() < (m[k - 1] - m[k - 2]).abs(),
                    "not nested: {m:?}"
                );
            }
        }
    }

    #[test]
    fn major_loop_spans_the_stroke_and_saturation_resets() {
        let mut op = Preisach::new(test_density());
        assert_eq!(op.apply(-100.0), 0.0);
        assert!((op.apply(100.0) - 30.0).abs() < 1e-9);
        let mid = op.apply(0.0);
        assert!(mid > 0.0 && mid < 30.0);
        assert_eq!(op.apply(-100.0), 0.0);
        assert_eq!(op.memory_len(), 1);
        // Rising from saturation again retraces the virgin curve.
        let mut fresh = Preisach::new(test_density());
        assert_eq!(op.apply(20.0), fresh.apply(20.0));
    }

    #[test]
    fn full_memory_forgets_the_innermost_loop() {
        let mut op = Preisach::new(test_density());
        // A slowly decaying oscillation nests more loops than the memory holds.
        for k in 0..200 {
            let amp = 90.0 * 0.995f64.powi(k);
            op.apply(if k % 2 == 0 { amp } else { -amp });
            assert!(op.memory_len() <= MEMORY_CAPACITY);
            assert!(op.output_um().is_finite());
            assert_memory_invariant(&op);
        }
        assert!(op.overflows() > 0);
    }

    fn input() -> impl Strategy<Value = f64> {
        -100.0f64..100.0
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(200))]

        /// Wiping-out: an input above every earlier input erases the whole history; what
        /// follows is the same as from negative saturation.
        #[test]
        fn wiping_out(h1 in prop::collection::vec(input(), 0..30),
                      h2 in prop::collection::vec(input(), 0..30),
                      after in prop::collection::vec(input(), 1..20),
                      top in 0.0f64..1.0) {
            let max = h1.iter().chain(&h2).fold(-100.0f64, |m, &x| m.max(x));
            let peak = max + top * (100.0 - max);
            let (mut a, mut b) = (Preisach::new(test_density()), Preisach::new(test_density()));
            run(&mut a, &h1);
            run(&mut b, &h2);
            a.apply(peak);
            b.apply(peak);
            assert_memory_invariant(&a);
            let wiped: &[f64] = if peak > -100.0 { &[-100.0, peak] } else { &[-100.0] };
            prop_assert_eq!(a.memory_v(), wiped);
            prop_assert_eq!(b.memory_v(), wiped);
            let ya = run(&mut a, &after);
            let yb = run(&mut b, &after);
            for (x, y) in ya.iter().zip(&yb) {
                prop_assert!((x - y).abs() < 1e-9, "{} vs {}", x, y);
            }
        }

        /// Congruency: minor loops between the same two inputs have the same shape after any
        /// history.
        #[test]
        fn congruent_minor_loops(h1 in prop::collection::vec(input(), 0..30),
                                 h2 in prop::collection::vec(input(), 0..30),
                                 lo in -90.0f64..80.0, gap in 1.0f64..60.0) {
            let hi = (lo + gap).min(100.0);
            let path: Vec<f64> = (0..=20).map(|i| lo + (hi - lo) * i as f64 / 20.0)
                .chain((0..=20).map(|i| hi - (hi - lo) * i as f64 / 20.0))
                .collect();
            let loop_of = |h: &[f64]| {
                let mut op = Preisach::new(test_density());
                run(&mut op, h);
                op.apply(hi);
                let y0 = op.apply(lo);
                run(&mut op, &path).into_iter().map(|y| y - y0).collect::<Vec<_>>()
            };
            let (a, b) = (loop_of(&h1), loop_of(&h2));
            for (x, y) in a.iter().zip(&b) {
                prop_assert!((x - y).abs() < 1e-9, "{} vs {}", x, y);
            }
            // A closed loop: back at `lo` the output is where it started.
            prop_assert!(a.last().unwrap().abs() < 1e-9);
        }

        /// Return-point memory: after a rise to `peak`, any excursion that stays between the
        /// rise's start and `peak` returns the output exactly when the input returns to `peak`.
        #[test]
        fn return_point_memory(h in prop::collection::vec(input(), 0..30),
                               rise in 0.01f64..1.0,
                               excursion in prop::collection::vec(0.0f64..1.0, 0..30)) {
            let mut op = Preisach::new(test_density());
            run(&mut op, &h);
            let start = op.input_v();
            let peak = start + rise * (100.0 - start);
            let y_peak = op.apply(peak);
            for e in &excursion {
                op.apply(start + e * (peak - start));
                assert_memory_invariant(&op);
            }
            prop_assert!((op.apply(peak) - y_peak).abs() < 1e-9);
        }

        /// Monotone input gives monotone output, up or down, after any history.
        #[test]
        fn monotone(h in prop::collection::vec(input(), 0..30),
                    mut steps in prop::collection::vec(input(), 2..40), up in any::<bool>()) {
            steps.sort_by(f64::total_cmp);
            if !up { steps.reverse(); }
            let mut op = Preisach::new(test_density());
            run(&mut op, &h);
            let mut last = op.apply(steps[0]);
            for &u in &steps[1..] {
                let y = op.apply(u);
                if up { prop_assert!(y >= last - 1e-12); } else { prop_assert!(y <= last + 1e-12); }
                last = y;
            }
        }

        /// Rate independence: the output depends on the path, not on how finely (how slowly)
        /// it is sampled.
        #[test]
        fn rate_independent(points in prop::collection::vec(input(), 1..25), substeps in 2usize..15) {
            let mut coarse = Preisach::new(test_density());
            let mut fine = Preisach::new(test_density());
            let mut prev = -100.0;
            for &p in &points {
                for k in 1..=substeps {
                    fine.apply(prev + (p - prev) * k as f64 / substeps as f64);
                }
                let yc = coarse.apply(p);
                prop_assert!((yc - fine.output_um()).abs() < 1e-9, "{} vs {}", yc, fine.output_um());
                prev = p;
            }
            prop_assert_eq!(coarse.memory_len(), fine.memory_len());
        }
    }
}
