//! The feedforward network of eqs (8)–(15): one sigmoid hidden layer, a linear output layer
//! with the paper's 0.1 gain, and the back-propagation (BPG) update.
//!
//! [`Net`] is a fixed-capacity value: every weight lives in fixed-size arrays sized by
//! [`MAX_INPUTS`], [`MAX_HIDDEN`] and [`MAX_OUTPUTS`], so a net never touches the heap, is
//! `Clone` by plain copy and can be moved in and out of the control thread freely. The shape
//! actually used (inputs, hidden nodes `n`, outputs, bias) is chosen at construction.
//!
//! # The network (eqs 8–11)
//! - hidden node j: `h_j = S_H(netJ_j)`, `S_H(x) = 1 / (1 + e^-x)` (eq 8),
//!   `netJ_j = Σ_i wJ_ij · in_i` (eq 9);
//! - output l: `y_l = S_O(netL_l) = 0.1 · netL_l` (eq 10, [`OUTPUT_GAIN`]),
//!   `netL_l = Σ_j wL_jl · h_j` (eq 11).
//!
//! **Bias (documented option).** The paper's eq (9) has no bias: every hidden hyperplane goes
//! through the origin of the normalized input space, which limits what `n` sigmoids can shape.
//! With `bias = true` a constant input `1` is appended to the inputs (so eq 9 sums over one more
//! weight per hidden node, and eq 13 updates it like any other input weight). `bias = false`
//! is exactly the paper's form.
//!
//! # The BPG update (eqs 12–15)
//! With `S_O' = 0.1` and `S_H' = h (1 − h)`:
//! - `ΔwL_jl = ε · S_O' · e_l · h_j` (eq 12),
//! - `ΔwJ_ij = ε · S_H'(netJ_j) · in_i · Σ_l e_l · S_O' · wL_jl` (eq 13, with the output
//!   weights *before* this step's update, as in standard back-propagation),
//! - `w ← w + Δw` (eqs 14–15).
//!
//! These are exactly `−ε · ∂L/∂w` for `L = ½ Σ_l e_l²` with `e = target − y` (a test checks
//! this against finite differences). In the training configuration of Fig. 6 the error is not
//! `target − y` but is measured at the plant output, `e = ref_n − act_n` (eqs 16–17). Using it
//! in place of `target − y` is the "specialized learning" scheme: it amounts to treating the
//! plant, from NN output (duty) to normalized position, as having unit positive gain. The true
//! gain is positive (more duty, more displacement) but varies along the hysteresis curve, which
//! scales the effective learning rate; see [`crate::train`] for how training copes with that.
//!
//! # Initialization
//! Output weights start at 0, so an untrained net outputs exactly 0 (an untrained `pi-nn` is
//! `pi-lffc`). Hidden weights are random from a seeded [`Rng`]: without bias, `wJ ~ N(0, σ²)`
//! with σ = [`INIT_HIDDEN_SCALE`]; with bias, each hidden node's hyperplane is laid through a
//! uniformly random point of the unit input cube, with a random direction and steepness
//! [`INIT_HIDDEN_SCALE`], so the sigmoids' transitions are spread over the normalized
//! workspace instead of all crossing at the origin.

// Index loops over axes, inputs and nodes mirror the paper's subscripts (eqs 9-19).
#![allow(clippy::needless_range_loop)]

use crate::rng::Rng;

/// Maximum number of hidden nodes a [`Net`] can hold (the fixed capacity of its arrays).
pub const MAX_HIDDEN: usize = 32;
/// Maximum number of (non-bias) inputs: 4, the single network of eq (5).
pub const MAX_INPUTS: usize = 4;
/// Maximum number of outputs: 2, the single network of eq (5) drives both axes.
pub const MAX_OUTPUTS: usize = 2;
/// Capacity of the input vector including the optional bias input.
pub const MAX_INPUTS_WITH_BIAS: usize = MAX_INPUTS + 1;
/// Gain of the linear output activation `S_O(x) = 0.1 · x`, eq (10).
pub const OUTPUT_GAIN: f64 = 0.1;
/// Scale of the random hidden-layer initialization (see the module docs).
pub const INIT_HIDDEN_SCALE: f64 = 6.0;

/// The sigmoid activation of the hidden layer, eq (8).
#[inline]
pub fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// The shape of a [`Net`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NetShape {
    /// Number of (non-bias) inputs, 1..=[`MAX_INPUTS`].
    pub inputs: usize,
    /// Number of hidden nodes `n`, 1..=[`MAX_HIDDEN`].
    pub hidden: usize,
    /// Number of outputs, 1..=[`MAX_OUTPUTS`].
    pub outputs: usize,
    /// Whether a constant-1 bias input is appended to the inputs.
    pub bias: bool,
}

impl NetShape {
    /// Whether every dimension is within the fixed capacity (and non-zero).
    pub fn is_valid(&self) -> bool {
        (1..=MAX_INPUTS).contains(&self.inputs)
            && (1..=MAX_HIDDEN).contains(&self.hidden)
            && (1..=MAX_OUTPUTS).contains(&self.outputs)
    }

    /// Number of entries of the input vector the hidden layer sees (inputs + bias).
    pub fn hidden_fan_in(&self) -> usize {
        self.inputs + usize::from(self.bias)
    }

    /// Number of hidden-layer weights (`wJ`).
    pub fn hidden_weight_count(&self) -> usize {
        self.hidden * self.hidden_fan_in()
    }

    /// Number of output-layer weights (`wL`).
    pub fn output_weight_count(&self) -> usize {
        self.outputs * self.hidden
    }
}

/// Everything a forward pass computed, kept for the BPG step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Activations {
    /// The input vector as the hidden layer saw it (with the bias entry if any).
    pub input: [f64; MAX_INPUTS_WITH_BIAS],
    /// Hidden activations `S_H(netJ_j)`, eq (8).
    pub hidden: [f64; MAX_HIDDEN],
    /// Outputs `S_O(netL_l)`, eq (10).
    pub output: [f64; MAX_OUTPUTS],
}

/// A fixed-capacity 3-layer network (eqs 8–11) with its BPG update (eqs 12–15).
#[derive(Debug, Clone, PartialEq)]
pub struct Net {
    shape: NetShape,
    /// Hidden-layer weights, `w_j[j][i]` = `wJ_ij` of eq (9) (input i → hidden node j).
    w_j: [[f64; MAX_INPUTS_WITH_BIAS]; MAX_HIDDEN],
    /// Output-layer weights, `w_l[l][j]` = `wL_jl` of eq (11) (hidden node j → output l).
    w_l: [[f64; MAX_HIDDEN]; MAX_OUTPUTS],
}

impl Net {
    /// A new net with random hidden weights drawn from `rng` and zero output weights (so it
    /// outputs 0). An invalid shape is clamped into the capacity.
    pub fn new(shape: NetShape, rng: &mut Rng) -> Net {
        let shape = NetShape {
            inputs: shape.inputs.clamp(1, MAX_INPUTS),
            hidden: shape.hidden.clamp(1, MAX_HIDDEN),
            outputs: shape.outputs.clamp(1, MAX_OUTPUTS),
            bias: shape.bias,
        };
        let mut w_j = [[0.0; MAX_INPUTS_WITH_BIAS]; MAX_HIDDEN];
        for row in w_j.iter_mut().take(shape.hidden) {
            if shape.bias {
                // Random direction, fixed steepness, hyperplane through a random point of the
                // unit cube: sigmoid(k·u·(x − p)).
                let mut dir = [0.0; MAX_INPUTS];
                let mut norm2 = 0.0;
                for d in dir.iter_mut().take(shape.inputs) {
                    *d = rng.normal();
                    norm2 += *d * *d;
                }
                let norm = norm2.sqrt().max(1e-12);
                let mut offset = 0.0;
                for i in 0..shape.inputs {
                    let w = INIT_HIDDEN_SCALE * dir[i] / norm;
                    row[i] = w;
                    offset += w * rng.uniform();
                }
                row[shape.inputs] = -offset;
            } else {
                for w in row.iter_mut().take(shape.inputs) {
                    *w = INIT_HIDDEN_SCALE * rng.normal();
                }
            }
        }
        Net {
            shape,
            w_j,
            w_l: [[0.0; MAX_HIDDEN]; MAX_OUTPUTS],
        }
    }

    /// A net from explicit weights: `hidden` holds `wJ` row by row (`hidden_fan_in` entries
    /// per hidden node, bias last), `output` holds `wL` row by row (`hidden` entries per
    /// output). `None` if the shape is invalid, a length is wrong or a weight is not finite.
    pub fn from_weights(shape: NetShape, hidden: &[f64], output: &[f64]) -> Option<Net> {
        if !shape.is_valid()
            || hidden.len() != shape.hidden_weight_count()
            || output.len() != shape.output_weight_count()
            || !hidden.iter().chain(output).all(|w| w.is_finite())
        {
            return None;
        }
        let fan_in = shape.hidden_fan_in();
        let mut w_j = [[0.0; MAX_INPUTS_WITH_BIAS]; MAX_HIDDEN];
        for (j, row) in w_j.iter_mut().take(shape.hidden).enumerate() {
            row[..fan_in].copy_from_slice(&hidden[j * fan_in..(j + 1) * fan_in]);
        }
        let mut w_l = [[0.0; MAX_HIDDEN]; MAX_OUTPUTS];
        for (l, row) in w_l.iter_mut().take(shape.outputs).enumerate() {
            row[..shape.hidden].copy_from_slice(&output[l * shape.hidden..(l + 1) * shape.hidden]);
        }
        Some(Net { shape, w_j, w_l })
    }

    /// The shape of this net.
    pub fn shape(&self) -> NetShape {
        self.shape
    }

    /// The hidden weight `wJ_ij` (input `i`, bias = index `inputs`; hidden node `j`).
    pub fn hidden_weight(&self, i: usize, j: usize) -> f64 {
        self.w_j[j][i]
    }

    /// The output weight `wL_jl` (hidden node `j` → output `l`).
    pub fn output_weight(&self, j: usize, l: usize) -> f64 {
        self.w_l[l][j]
    }

    /// Mutable access to one hidden weight (tests, finite differences).
    pub fn hidden_weight_mut(&mut self, i: usize, j: usize) -> &mut f64 {
        &mut self.w_j[j][i]
    }

    /// Mutable access to one output weight (tests, finite differences).
    pub fn output_weight_mut(&mut self, j: usize, l: usize) -> &mut f64 {
        &mut self.w_l[l][j]
    }

    /// Calls `f` on every hidden weight in canonical order (node by node, bias last).
    pub fn for_each_hidden_weight(&self, mut f: impl FnMut(f64)) {
        let fan_in = self.shape.hidden_fan_in();
        for row in self.w_j.iter().take(self.shape.hidden) {
            for &w in &row[..fan_in] {
                f(w);
            }
        }
    }

    /// Calls `f` on every output weight in canonical order (output by output).
    pub fn for_each_output_weight(&self, mut f: impl FnMut(f64)) {
        for row in self.w_l.iter().take(self.shape.outputs) {
            for &w in &row[..self.shape.hidden] {
                f(w);
            }
        }
    }

    /// Whether every weight in use is finite.
    pub fn is_finite(&self) -> bool {
        let mut ok = true;
        self.for_each_hidden_weight(|w| ok &= w.is_finite());
        self.for_each_output_weight(|w| ok &= w.is_finite());
        ok
    }

    /// Forward pass, eqs (8)–(11). `input` holds the first `shape.inputs` values (missing
    /// entries count as 0, extra ones are ignored); the bias entry is added here.
    pub fn forward(&self, input: &[f64]) -> Activations {
        let s = self.shape;
        let mut x = [0.0; MAX_INPUTS_WITH_BIAS];
        for (xi, &v) in x.iter_mut().zip(input.iter()).take(s.inputs) {
            *xi = v;
        }
        if s.bias {
            x[s.inputs] = 1.0;
        }
        let fan_in = s.hidden_fan_in();
        let mut hidden = [0.0; MAX_HIDDEN];
        for (h, row) in hidden.iter_mut().zip(self.w_j.iter()).take(s.hidden) {
            let net_j: f64 = row[..fan_in]
                .iter()
                .zip(&x[..fan_in])
                .map(|(w, v)| w * v)
                .sum();
            *h = sigmoid(net_j);
        }
        let mut output = [0.0; MAX_OUTPUTS];
        for (y, row) in output.iter_mut().zip(self.w_l.iter()).take(s.outputs) {
            let net_l: f64 = row[..s.hidden]
                .iter()
                .zip(&hidden[..s.hidden])
                .map(|(w, h)| w * h)
                .sum();
            *y = OUTPUT_GAIN * net_l;
        }
        Activations {
            input: x,
            hidden,
            output,
        }
    }

    /// One BPG step, eqs (12)–(15), from the activations of a forward pass and the error per
    /// output (`error[l]`, missing entries count as 0) with learning rate `learning_rate` (ε).
    pub fn learn(&mut self, act: &Activations, error: &[f64], learning_rate: f64) {
        let s = self.shape;
        let mut e = [0.0; MAX_OUTPUTS];
        for (el, &v) in e.iter_mut().zip(error.iter()).take(s.outputs) {
            *el = v;
        }
        let fan_in = s.hidden_fan_in();
        // Eq (13) first, with the output weights of step p.
        for j in 0..s.hidden {
            let h = act.hidden[j];
            let back: f64 = (0..s.outputs)
                .map(|l| e[l] * OUTPUT_GAIN * self.w_l[l][j])
                .sum();
            let delta = learning_rate * h * (1.0 - h) * back;
            for i in 0..fan_in {
                self.w_j[j][i] += delta * act.input[i];
            }
        }
        // Eq (12) and (14).
        for l in 0..s.outputs {
            let g = learning_rate * OUTPUT_GAIN * e[l];
            for j in 0..s.hidden {
                self.w_l[l][j] += g * act.hidden[j];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shapes() -> [NetShape; 4] {
        [
            NetShape {
                inputs: 2,
                hidden: 5,
                outputs: 1,
                bias: false,
            },
            NetShape {
                inputs: 2,
                hidden: 7,
                outputs: 1,
                bias: true,
            },
            NetShape {
                inputs: 4,
                hidden: 6,
                outputs: 2,
                bias: false,
            },
            NetShape {
                inputs: 4,
                hidden: MAX_HIDDEN,
                outputs: 2,
                bias: true,
            },
        ]
    }

    /// A net with random (non-zero) output weights too, so eq (13) is exercised.
    fn random_net(shape: NetShape, seed: u64) -> Net {
        let mut rng = Rng::new(seed);
        let mut net = Net::new(shape, &mut rng);
        for l in 0..shape.outputs {
            for j in 0..shape.hidden {
                *net.output_weight_mut(j, l) = rng.normal();
            }
        }
        net
    }

    fn loss(net: &Net, x: &[f64], target: &[f64]) -> f64 {
        let y = net.forward(x).output;
        (0..net.shape().outputs)
            .map(|l| 0.5 * (target[l] - y[l]).powi(2))
            .sum()
    }

    #[test]
    fn untrained_net_outputs_zero() {
        let mut rng = Rng::new(3);
        for shape in shapes() {
            let net = Net::new(shape, &mut rng);
            let y = net.forward(&[0.3, 0.8, 0.1, 0.9]).output;
            assert_eq!(y, [0.0; MAX_OUTPUTS]);
        }
    }

    #[test]
    fn forward_matches_the_equations() {
        let shape = NetShape {
            inputs: 2,
            hidden: 3,
            outputs: 1,
            bias: true,
        };
        let hidden = [1.0, -2.0, 0.5, 0.3, 0.7, -0.1, -1.5, 2.5, 0.0];
        let output = [0.4, -0.6, 1.2];
        let net = Net::from_weights(shape, &hidden, &output).unwrap();
        let x = [0.25, 0.75];
        let mut expect = 0.0;
        for j in 0..3 {
            let netj = hidden[3 * j] * x[0] + hidden[3 * j + 1] * x[1] + hidden[3 * j + 2];
            expect += output[j] / (1.0 + (-netj).exp());
        }
        expect *= 0.1;
        assert!((net.forward(&x).output[0] - expect).abs() < 1e-15);
    }

    /// The BPG step of eqs (12)–(13) is −ε times the gradient of ½e², e = target − y, for
    /// every weight, checked against central finite differences.
    #[test]
    fn bpg_update_equals_finite_difference_gradient() {
        let eps = 1e-3;
        let h = 1e-6;
        for (k, shape) in shapes().into_iter().enumerate() {
            let net = random_net(shape, 10 + k as u64);
            let x = [0.3, 0.7, 0.55, 0.1];
            let target = [0.8, -0.35];
            let act = net.forward(&x);
            let e: Vec<f64> = (0..shape.outputs)
                .map(|l| target[l] - act.output[l])
                .collect();
            let mut updated = net.clone();
            updated.learn(&act, &e, eps);
            let check = |delta: f64, grad: f64, what: &str| {
                let expect = -eps * grad;
                let tol = 1e-7 * eps.max(expect.abs()) + 1e-12;
                assert!(
                    (delta - expect).abs() <= tol,
                    "{what}: BPG step {delta:e}, −ε·∂L/∂w {expect:e} (shape {shape:?})"
                );
            };
            for j in 0..shape.hidden {
                for i in 0..shape.hidden_fan_in() {
                    let mut p = net.clone();
                    *p.hidden_weight_mut(i, j) += h;
                    let mut m = net.clone();
                    *m.hidden_weight_mut(i, j) -= h;
                    let grad = (loss(&p, &x, &target) - loss(&m, &x, &target)) / (2.0 * h);
                    let delta = updated.hidden_weight(i, j) - net.hidden_weight(i, j);
                    check(delta, grad, &format!("wJ[{i}][{j}]"));
                }
                for l in 0..shape.outputs {
                    let mut p = net.clone();
                    *p.output_weight_mut(j, l) += h;
                    let mut m = net.clone();
                    *m.output_weight_mut(j, l) -= h;
                    let grad = (loss(&p, &x, &target) - loss(&m, &x, &target)) / (2.0 * h);
                    let delta = updated.output_weight(j, l) - net.output_weight(j, l);
                    check(delta, grad, &format!("wL[{j}][{l}]"));
                }
            }
        }
    }

    #[test]
    fn repeated_bpg_fits_a_direct_target() {
        // Supervised use of eqs 12–15 on a smooth 2-D function: the loss must fall a lot.
        let shape = NetShape {
            inputs: 2,
            hidden: 12,
            outputs: 1,
            bias: true,
        };
        let mut rng = Rng::new(5);
        let mut net = Net::new(shape, &mut rng);
        let f = |a: f64, b: f64| 0.2 * (a - 0.5) + 0.1 * (3.0 * b).sin() * a;
        let mse = |net: &Net| {
            let mut s = 0.0;
            for a in 0..10 {
                for b in 0..10 {
                    let (a, b) = (a as f64 / 9.0, b as f64 / 9.0);
                    s += (f(a, b) - net.forward(&[a, b]).output[0]).powi(2);
                }
            }
            s / 100.0
        };
        let before = mse(&net);
        for _ in 0..40_000 {
            let (a, b) = (rng.uniform(), rng.uniform());
            let act = net.forward(&[a, b]);
            net.learn(&act, &[f(a, b) - act.output[0]], 20.0);
        }
        let after = mse(&net);
        assert!(after < before / 20.0, "mse {before:e} -> {after:e}");
    }

    #[test]
    fn from_weights_refuses_bad_shapes_and_values() {
        let shape = NetShape {
            inputs: 2,
            hidden: 2,
            outputs: 1,
            bias: false,
        };
        assert!(Net::from_weights(shape, &[0.0; 4], &[0.0; 2]).is_some());
        assert!(Net::from_weights(shape, &[0.0; 3], &[0.0; 2]).is_none());
        assert!(Net::from_weights(shape, &[0.0; 4], &[0.0; 3]).is_none());
        assert!(Net::from_weights(shape, &[0.0, f64::NAN, 0.0, 0.0], &[0.0; 2]).is_none());
        let bad = NetShape {
            hidden: MAX_HIDDEN + 1,
            ..shape
        };
        assert!(
            Net::from_weights(bad, &[0.0; 2 * (MAX_HIDDEN + 1)], &[0.0; MAX_HIDDEN + 1]).is_none()
        );
    }
}
