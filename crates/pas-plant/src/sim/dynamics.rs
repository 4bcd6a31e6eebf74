//! The linear parts of a simulated axis, each discretised exactly at the tick period: the PWM
//! driver's low-pass, the creep elements and the flexure's mechanical mode.

use serde::{Deserialize, Serialize};

/// Maximum number of creep elements per axis (fixed so the simulator needs no heap).
pub const MAX_CREEP_ELEMENTS: usize = 6;

/// First-order low-pass `τ·v̇ = v_cmd − v`, discretised exactly for a piecewise-constant
/// command (zero-order hold).
#[derive(Debug, Clone, Copy)]
pub struct LowPass {
    /// `1 − e^{−T/τ}`; 1 when τ = 0 (no filter).
    gain: f64,
    /// Filter output.
    pub value: f64,
}

impl LowPass {
    /// A filter with time constant `tau_s` (0 = pass-through) at period `period_s`, starting
    /// at `value`.
    pub fn new(tau_s: f64, period_s: f64, value: f64) -> LowPass {
        let gain = if tau_s > 0.0 {
            -(-period_s / tau_s).exp_m1()
        } else {
            1.0
        };
        LowPass { gain, value }
    }

    /// Advances one period with the command held at `command`; returns the new output.
    #[inline]
    pub fn step(&mut self, command: f64) -> f64 {
        self.value += (command - self.value) * self.gain;
        self.value
    }
}

/// One Kelvin–Voigt creep element: it relaxes towards `fraction` of the hysteresis output with
/// its own time constant.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CreepElement {
    /// Share of a displacement change that this element delivers late (dimensionless, ≥ 0).
    pub fraction: f64,
    /// Its time constant, s (> 0).
    pub time_constant_s: f64,
}

impl Default for CreepElement {
    fn default() -> Self {
        CreepElement {
            fraction: 0.01,
            time_constant_s: 1.0,
        }
    }
}

/// The creep stage: `y = (1 − Σcᵢ)·h + Σxᵢ`, `τᵢ·ẋᵢ = cᵢ·h − xᵢ`, driven by the hysteresis
/// output `h`. At rest `y = h`; after a change of `h` a share `Σcᵢ` of it arrives late, spread
/// over the time constants — with one element per decade and equal shares the drift is about
/// `cᵢ` of the change per decade of time (logarithmic creep), between the shortest and the
/// longest time constant.
#[derive(Debug, Clone, Copy)]
pub struct Creep {
    fraction: [f64; MAX_CREEP_ELEMENTS],
    state: [LowPass; MAX_CREEP_ELEMENTS],
    count: usize,
    instant_share: f64,
}

impl Creep {
    /// Builds the creep stage (at most [`MAX_CREEP_ELEMENTS`] elements; the caller validates).
    pub fn new(elements: &[CreepElement], period_s: f64) -> Creep {
        let mut fraction = [0.0; MAX_CREEP_ELEMENTS];
        let mut state = [LowPass::new(0.0, period_s, 0.0); MAX_CREEP_ELEMENTS];
        let count = elements.len().min(MAX_CREEP_ELEMENTS);
        let mut total = 0.0;
        for (i, e) in elements.iter().take(count).enumerate() {
            fraction[i] = e.fraction;
            state[i] = LowPass::new(e.time_constant_s, period_s, 0.0);
            total += e.fraction;
        }
        Creep {
            fraction,
            state,
            count,
            instant_share: 1.0 - total,
        }
    }

    /// Advances one period with hysteresis output `h_um`; returns the displacement, µm.
    #[inline]
    pub fn step(&mut self, h_um: f64) -> f64 {
        let mut y = self.instant_share * h_um;
        for i in 0..self.count {
            y += self.state[i].step(self.fraction[i] * h_um);
        }
        y
    }
}

/// The flexure's dominant mode, `ẍ + 2ζω·ẋ + ω²·x = ω²·u`, unity static gain, discretised
/// exactly for an input held over the period (zero-order hold), so it is stable and exact at
/// any period.
#[derive(Debug, Clone, Copy)]
pub struct Mode2 {
    /// `e^{A·T}`, row-major.
    phi: [[f64; 2]; 2],
    /// Position, µm.
    pub position_um: f64,
    /// Velocity, µm/s.
    pub velocity_um_per_s: f64,
}

impl Mode2 {
    /// A mode with natural frequency `frequency_hz` and damping ratio `damping`, at rest at
    /// `position_um`, advanced with period `period_s`.
    pub fn new(frequency_hz: f64, damping: f64, period_s: f64, position_um: f64) -> Mode2 {
        let w = 2.0 * std::f64::consts::PI * frequency_hz;
        let a = [[0.0, 1.0], [-w * w, -2.0 * damping * w]];
        Mode2 {
            phi: expm2(a, period_s),
            position_um,
            velocity_um_per_s: 0.0,
        }
    }

    /// Advances one period with the input held at `input_um`; returns the position, µm.
    #[inline]
    pub fn step(&mut self, input_um: f64) -> f64 {
        let e = self.position_um - input_um;
        let v = self.velocity_um_per_s;
        self.position_um = input_um + self.phi[0][0] * e + self.phi[0][1] * v;
        self.velocity_um_per_s = self.phi[1][0] * e + self.phi[1][1] * v;
        self.position_um
    }
}

/// `e^{A·t}` of a 2×2 matrix by scaling and squaring with a Taylor series (done once at
/// construction; accurate to rounding for the well-scaled matrices used here).
fn expm2(a: [[f64; 2]; 2], t: f64) -> [[f64; 2]; 2] {
    let mul = |x: [[f64; 2]; 2], y: [[f64; 2]; 2]| {
        let mut r = [[0.0; 2]; 2];
        for i in 0..2 {
            for j in 0..2 {
                r[i][j] = x[i][0] * y[0][j] + x[i][1] * y[1][j];
            }
        }
        r
    };
    let norm = a
        .iter()
        .flatten()
        .fold(0.0f64, |m, v| m.max(v.abs() * t.abs()));
    let mut squarings = 0;
    let mut scaled_norm = norm;
    let mut scale = t;
    while scaled_norm > 0.25 && squarings < 60 {
        scaled_norm *= 0.5;
        scale *= 0.5;
        squarings += 1;
    }
    let m = [
        [a[0][0] * scale, a[0][1] * scale],
        [a[1][0] * scale, a[1][1] * scale],
    ];
    let mut result = [[1.0, 0.0], [0.0, 1.0]];
    let mut term = [[1.0, 0.0], [0.0, 1.0]];
    for k in 1..=20 {
        term = mul(term, m);
        let inv = 1.0 / k as f64;
        for row in term.iter_mut() {
            for v in row.iter_mut() {
                *v *= inv;
            }
        }
        for i in 0..2 {
            for j in 0..2 {
                result[i][j] += term[i][j];
            }
        }
    }
    for _ in 0..squarings {
        result = mul(result, result);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn low_pass_matches_the_exponential() {
        let mut f = LowPass::new(1e-3, 1e-4, 0.0);
        for _ in 0..10 {
            f.step(1.0);
        }
        assert!((f.value - (1.0 - (-1.0f64).exp())).abs() < 1e-12);
    }

    #[test]
    fn mode_matches_the_analytic_step_response() {
        let (f, z, t) = (600.0, 0.05, 1e-4);
        let mut m = Mode2::new(f, z, t, 0.0);
        let w = 2.0 * std::f64::consts::PI * f;
        let wd = w * (1.0 - z * z).sqrt();
        for k in 1..=50 {
            let x = m.step(1.0);
            let tk = k as f64 * t;
            let exact =
                1.0 - (-z * w * tk).exp() * ((wd * tk).cos() + z * w / wd * (wd * tk).sin());
            assert!((x - exact).abs() < 1e-9, "k={k}: {x} vs {exact}");
        }
    }

    #[test]
    fn creep_settles_to_the_input_and_drifts_logarithmically() {
        let elements = [0.1, 1.0, 10.0].map(|tau| CreepElement {
            fraction: 0.01,
            time_constant_s: tau,
        });
        let period = 1e-3;
        let mut c = Creep::new(&elements, period);
        let y_at = |c: &mut Creep, steps: usize| {
            let mut y = 0.0;
            for _ in 0..steps {
                y = c.step(10.0);
            }
            y
        };
        let y_01 = y_at(&mut c, 100); // t = 0.1 s
        let y_1 = y_at(&mut c, 900); // t = 1 s
        let y_10 = y_at(&mut c, 9000); // t = 10 s
        let per_decade_1 = (y_1 - y_01) / 10.0;
        let per_decade_2 = (y_10 - y_1) / 10.0;
        assert!(
            per_decade_1 > 0.005 && per_decade_1 < 0.015,
            "{per_decade_1}"
        );
        assert!(
            per_decade_2 > 0.005 && per_decade_2 < 0.015,
            "{per_decade_2}"
        );
        let y_inf = y_at(&mut c, 200_000);
        assert!((y_inf - 10.0).abs() < 1e-6);
    }
}
