//! The feedforward network of eqs (8)–(15): one sigmoid hidden layer, a linear output layer
//! with the paper's 0.1 gain, and the back-propagation (BPG) update.
//!
//! [`Net`] is a fixed-capacity value: the weight matrices are stack-allocated nalgebra
//! [`SMatrix`] values sized by [`MAX_INPUTS`], [`MAX_HIDDEN`] and [`MAX_OUTPUTS`], so a net
//! never touches the heap, is `Clone` by plain copy and can be moved in and out of the control
//! thread freely. The shape actually used (inputs, hidden nodes `n`, outputs, bias) is chosen
//! at construction. `wJ` is stored with one column per hidden node and `wL` with one column per
//! output (the paper's `wJ_ij`, `wL_jl` indexing): the forward pass sums over contiguous
//! columns, and the BPG step is nalgebra `axpy` updates of those columns; entries outside the
//! shape are 0 and stay 0.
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

use crate::rng::Rng;
use nalgebra::{SMatrix, SVector};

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

/// The hidden-layer weight matrix `wJ` of eq (9): entry `(i, j)` = `wJ_ij`, input i (bias
/// last) → hidden node j, so column j holds node j's input weights.
pub type HiddenWeights = SMatrix<f64, MAX_INPUTS_WITH_BIAS, MAX_HIDDEN>;
/// The output-layer weight matrix `wL` of eq (11): entry `(j, l)` = `wL_jl`, hidden node j →
/// output l, so column l holds output l's weights.
pub type OutputWeights = SMatrix<f64, MAX_HIDDEN, MAX_OUTPUTS>;

/// Everything a forward pass computed, kept for the BPG step. Entries beyond the net's shape
/// are 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Activations {
    /// The input vector as the hidden layer saw it (with the bias entry if any).
    pub input: SVector<f64, MAX_INPUTS_WITH_BIAS>,
    /// Hidden activations `S_H(netJ_j)`, eq (8).
    pub hidden: SVector<f64, MAX_HIDDEN>,
    /// Outputs `S_O(netL_l)`, eq (10).
    pub output: SVector<f64, MAX_OUTPUTS>,
}

/// A fixed-capacity 3-layer network (eqs 8–11) with its BPG update (eqs 12–15).
///
/// The weights are stack-allocated nalgebra matrices of the full capacity; the shape in use is
/// their top-left block, and everything outside it is 0 (and stays 0 through [`Net::learn`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Net {
    shape: NetShape,
    /// Hidden-layer weights `wJ` (see [`HiddenWeights`]).
    w_j: HiddenWeights,
    /// Output-layer weights `wL` (see [`OutputWeights`]).
    w_l: OutputWeights,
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
        let mut w_j = HiddenWeights::zeros();
        for mut node in w_j.column_iter_mut().take(shape.hidden) {
            if shape.bias {
                // Random direction, fixed steepness, hyperplane through a random point of the
                // unit cube: sigmoid(k·u·(x − p)).
                let mut dir = SVector::<f64, MAX_INPUTS>::zeros();
                for d in dir.iter_mut().take(shape.inputs) {
                    *d = rng.normal();
                }
                let norm = dir.norm().max(1e-12);
                let mut offset = 0.0;
                for i in 0..shape.inputs {
                    let w = INIT_HIDDEN_SCALE * dir[i] / norm;
                    node[i] = w;
                    offset += w * rng.uniform();
                }
                node[shape.inputs] = -offset;
            } else {
                for w in node.iter_mut().take(shape.inputs) {
                    *w = INIT_HIDDEN_SCALE * rng.normal();
                }
            }
        }
        Net {
            shape,
            w_j,
            w_l: OutputWeights::zeros(),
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
        // Node by node and output by output: the columns of the matrices.
        let mut w_j = HiddenWeights::zeros();
        w_j.view_mut((0, 0), (fan_in, shape.hidden))
            .copy_from_slice(hidden);
        let mut w_l = OutputWeights::zeros();
        w_l.view_mut((0, 0), (shape.hidden, shape.outputs))
            .copy_from_slice(output);
        Some(Net { shape, w_j, w_l })
    }

    /// The shape of this net.
    pub fn shape(&self) -> NetShape {
        self.shape
    }

    /// The hidden-layer weight matrix (full capacity; entries outside the shape are 0).
    pub fn hidden_weights(&self) -> &HiddenWeights {
        &self.w_j
    }

    /// The output-layer weight matrix (full capacity; entries outside the shape are 0).
    pub fn output_weights(&self) -> &OutputWeights {
        &self.w_l
    }

    /// The hidden weight `wJ_ij` (input `i`, bias = index `inputs`; hidden node `j`).
    pub fn hidden_weight(&self, i: usize, j: usize) -> f64 {
        self.w_j[(i, j)]
    }

    /// The output weight `wL_jl` (hidden node `j` → output `l`).
    pub fn output_weight(&self, j: usize, l: usize) -> f64 {
        self.w_l[(j, l)]
    }

    /// Mutable access to one hidden weight (tests, finite differences).
    pub fn hidden_weight_mut(&mut self, i: usize, j: usize) -> &mut f64 {
        &mut self.w_j[(i, j)]
    }

    /// Mutable access to one output weight (tests, finite differences).
    pub fn output_weight_mut(&mut self, j: usize, l: usize) -> &mut f64 {
        &mut self.w_l[(j, l)]
    }

    /// The columns of `wJ` in use (one per hidden node, `hidden_fan_in` weights each), as
    /// slices of the contiguous column-major storage.
    fn hidden_columns(&self) -> impl Iterator<Item = &[f64]> {
        let fan_in = self.shape.hidden_fan_in();
        self.w_j
            .as_slice()
            .chunks_exact(MAX_INPUTS_WITH_BIAS)
            .take(self.shape.hidden)
            .map(move |c| &c[..fan_in])
    }

    /// The columns of `wL` in use (one per output, `hidden` weights each).
    fn output_columns(&self) -> impl Iterator<Item = &[f64]> {
        let hidden = self.shape.hidden;
        self.w_l
            .as_slice()
            .chunks_exact(MAX_HIDDEN)
            .take(self.shape.outputs)
            .map(move |c| &c[..hidden])
    }

    /// Calls `f` on every hidden weight in canonical order (node by node, bias last).
    pub fn for_each_hidden_weight(&self, mut f: impl FnMut(f64)) {
        self.hidden_columns().flatten().for_each(|&w| f(w));
    }

    /// Calls `f` on every output weight in canonical order (output by output).
    pub fn for_each_output_weight(&self, mut f: impl FnMut(f64)) {
        self.output_columns().flatten().for_each(|&w| f(w));
    }

    /// Whether every weight in use is finite.
    pub fn is_finite(&self) -> bool {
        self.hidden_columns()
            .chain(self.output_columns())
            .all(|c| c.iter().all(|w| w.is_finite()))
    }

    /// Forward pass, eqs (8)–(11). `input` holds the first `shape.inputs` values (missing
    /// entries count as 0, extra ones are ignored); the bias entry is added here.
    pub fn forward(&self, input: &[f64]) -> Activations {
        let s = self.shape;
        let mut x = SVector::<f64, MAX_INPUTS_WITH_BIAS>::zeros();
        for (xi, &v) in x.as_mut_slice().iter_mut().zip(input).take(s.inputs) {
            *xi = v;
        }
        if s.bias {
            x[s.inputs] = 1.0;
        }
        // Eq (9), netJ_j = Σ_i wJ_ij · in_i over node j's column, and eq (8); the hidden
        // nodes not in use stay 0. The sums run over slices of the matrices' storage: for
        // these few entries nalgebra's generic dot products measured slower in the tick.
        let xs = &x.as_slice()[..s.hidden_fan_in()];
        let mut hidden = SVector::<f64, MAX_HIDDEN>::zeros();
        for (h, node) in hidden.as_mut_slice().iter_mut().zip(self.hidden_columns()) {
            *h = sigmoid(node.iter().zip(xs).map(|(w, v)| w * v).sum());
        }
        // Eq (11), netL_l = Σ_j wL_jl · h_j, then eq (10), y = 0.1 · netL.
        let hs = &hidden.as_slice()[..s.hidden];
        let mut output = SVector::<f64, MAX_OUTPUTS>::zeros();
        for (y, out) in output.as_mut_slice().iter_mut().zip(self.output_columns()) {
            *y = OUTPUT_GAIN * out.iter().zip(hs).map(|(w, h)| w * h).sum::<f64>();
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
        // The output error times S_O' (eq 13's factor) and times ε · S_O' (eq 12's); 0 for
        // the outputs not in use.
        let mut e_back = SVector::<f64, MAX_OUTPUTS>::zeros();
        let mut e_step = SVector::<f64, MAX_OUTPUTS>::zeros();
        for (l, &v) in error.iter().enumerate().take(s.outputs) {
            e_back[l] = v * OUTPUT_GAIN;
            e_step[l] = learning_rate * OUTPUT_GAIN * v;
        }
        // Eq (13) first, with the output weights of step p: the error back-propagated to each
        // hidden node, `Σ_l e_l · S_O' · wL_jl` (row j of wL times e_back), times
        // ε · S_H'(netJ_j) = ε · h_j (1 − h_j); then eq (15), wJ_j ← wJ_j + δ_j · in.
        for j in 0..s.hidden {
            let h = act.hidden[j];
            let back = self.w_l.row(j).tr_dot(&e_back);
            let delta = learning_rate * h * (1.0 - h) * back;
            self.w_j.column_mut(j).axpy(delta, &act.input, 1.0);
        }
        // Eqs (12) and (14): wL_l ← wL_l + ε · S_O' · e_l · h (h is 0 on the unused nodes).
        for (l, &g) in e_step.iter().enumerate().take(s.outputs) {
            self.w_l.column_mut(l).axpy(g, &act.hidden, 1.0);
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
            assert_eq!(y, SVector::<f64, MAX_OUTPUTS>::zeros());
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

    /// The fixed-size products run over the whole capacity: the weights and activations
    /// outside the shape must be 0 after any number of steps.
    #[test]
    fn entries_outside_the_shape_stay_zero() {
        for (k, shape) in shapes().into_iter().enumerate() {
            let mut net = random_net(shape, 20 + k as u64);
            let mut rng = Rng::new(30 + k as u64);
            let mut last = None;
            for _ in 0..200 {
                let x = [rng.uniform(), rng.uniform(), rng.uniform(), rng.uniform()];
                let act = net.forward(&x);
                net.learn(&act, &[rng.normal(), rng.normal()], 0.5);
                last = Some(act);
            }
            let act = last.unwrap();
            let fan_in = shape.hidden_fan_in();
            for j in 0..MAX_HIDDEN {
                for i in 0..MAX_INPUTS_WITH_BIAS {
                    if j >= shape.hidden || i >= fan_in {
                        assert_eq!(net.hidden_weights()[(i, j)], 0.0, "{shape:?} wJ[{i}][{j}]");
                    }
                }
                for l in 0..MAX_OUTPUTS {
                    if j >= shape.hidden || l >= shape.outputs {
                        assert_eq!(net.output_weights()[(j, l)], 0.0, "{shape:?} wL[{j}][{l}]");
                    }
                }
                if j >= shape.hidden {
                    assert_eq!(act.hidden[j], 0.0);
                }
            }
            assert!(act.input.iter().skip(fan_in).all(|&v| v == 0.0));
            assert!(act.output.iter().skip(shape.outputs).all(|&v| v == 0.0));
            assert!(net.is_finite());
            // Some weights in use did move.
            assert_ne!(net, random_net(shape, 20 + k as u64));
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
