//! The simulated stage: two independent axes, each a chain, in the order the signal flows:
//!
//! 1. **driver** — duty 0..1 → −100..+100 V through the PWM filter's first-order low-pass
//!    ([`DriverParams`]);
//! 2. **hysteresis** — a classical Preisach operator of the filtered voltage, in µm
//!    ([`HysteresisParams`], [`preisach`]);
//! 3. **creep** — Kelvin–Voigt elements that deliver a small share of every displacement
//!    change late ([`CreepParams`]);
//! 4. **mechanics** — the flexure's lightly damped mode ([`MechanicsParams`]);
//! 5. **encoder** — quadrature counting at 100 kHz, 0.061 µm counts, read noise
//!    ([`EncoderParams`]).
//!
//! [`Plant`] behaviour: `write_duties` refuses a non-finite duty or one outside [0, 1] with
//! [`PlantErrorKind::OutOfRange`] and then changes nothing (both axes are checked before
//! either moves); `read_positions` returns the encoder readings, or — once per event — a
//! [`PlantErrorKind::Read`] error when a decoder saw the scale move faster than it can
//! count (the counts stay lost). Same seed, same duties: bit-identical readings.
//!
//! Every stage is discretised exactly at the tick period, so the simulator is stable and
//! deterministic at any period; [`SimPlant::write_duties`] advances it by one period. The
//! defaults ([`SimConfig::default`]) are the stage calibrated to the paper's section 2 — see
//! the crate docs for the calibration table and `examples/calibrate.rs` for the fit.
//!
//! Coordinates are the paper's: after negative saturation (duty 0) the stage is at 0 µm, and
//! the major loop's top (duty 1) is `stroke_um` = 30 µm. The simulator starts there: duty 0,
//! every relay down, at rest at 0 µm.

pub mod dynamics;
pub mod encoder;
pub mod preisach;

use crate::plant::{Plant, PlantError, PlantErrorKind};
use dynamics::{Creep, LowPass, Mode2, MAX_CREEP_ELEMENTS};
use pas_core::rng::Rng;
use pas_core::stage::PlantFacts;
use pas_core::Axes;
use preisach::{Anchor, Component, Density, DensityError, Preisach, MAX_COMPONENTS};
use serde::{Deserialize, Serialize};

pub use dynamics::CreepElement;
pub use encoder::EncoderParams;

/// The PWM driver of one axis (paper section 1: a PWM signal filtered to ±10 V, amplified by a
/// bridge of two PA-78 to ±100 V).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DriverParams {
    /// Output voltage at duty 0, V.
    pub voltage_min_v: f64,
    /// Output voltage at duty 1, V.
    pub voltage_max_v: f64,
    /// Time constant of the PWM reconstruction filter, s (0 = none).
    ///
    /// Default 1.25 ms (corner 127 Hz). Why: the filter turns the 100 kHz PWM into the
    /// amplifier's input voltage, and a careful design keeps the carrier's ripple below the
    /// voltage that moves the stage by one encoder count on average — 200 V / (30 µm /
    /// 0.061 µm) = 0.41 V. A first-order filter leaves `ΔV · D(1−D) · T_pwm / τ` peak to peak,
    /// at worst (D = 0.5) 200 V · 0.25 · 10 µs / τ, which is 0.41 V for τ = 1.22 ms. A slower
    /// filter costs more phase in the position loop (1.25 ms costs 17° at 40 Hz, 1° at the
    /// paper's 2 Hz circle); a faster one lets a duty step ring the 600 Hz mode harder and
    /// drive the scale past the encoder's 6.1 mm/s. The ripple itself is not simulated (the
    /// tick is 100 µs): its effect on the position, after the mode, is far below a count.
    pub filter_time_constant_s: f64,
}

impl Default for DriverParams {
    fn default() -> Self {
        DriverParams {
            voltage_min_v: -100.0,
            voltage_max_v: 100.0,
            filter_time_constant_s: 1.25e-3,
        }
    }
}

impl DriverParams {
    /// The voltage the driver settles to at `duty`, V.
    pub fn voltage_v(&self, duty: f64) -> f64 {
        self.voltage_min_v + duty * (self.voltage_max_v - self.voltage_min_v)
    }
}

/// The Preisach hysteresis of one axis (see [`preisach`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HysteresisParams {
    /// Displacement at the top of the major loop (duty 1 after negative saturation), µm. The
    /// paper: ±15 µm theoretical tip stroke = 30 µm.
    pub stroke_um: f64,
    /// The weight density's components (1..=6), over the driver's voltage range.
    pub components: Vec<Component>,
}

impl Default for HysteresisParams {
    fn default() -> Self {
        x_axis_hysteresis()
    }
}

/// The creep of one axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CreepParams {
    /// The Kelvin–Voigt elements (0..=6). Default: 1 % of a change at each of 0.1, 1 and
    /// 10 s — about 1 % of a step per decade of time from 0.1 s to 10 s, then at rest.
    pub elements: Vec<CreepElement>,
}

impl Default for CreepParams {
    fn default() -> Self {
        CreepParams {
            elements: [0.1, 1.0, 10.0]
                .iter()
                .map(|&tau| CreepElement {
                    fraction: 0.01,
                    time_constant_s: tau,
                })
                .collect(),
        }
    }
}

/// The flexure's dominant mode of one axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MechanicsParams {
    /// Natural frequency, Hz. Default 600 Hz: a 1 mm photo-structured glass parallelogram
    /// carrying two magnetic scales — some hundreds of Hz.
    pub natural_frequency_hz: f64,
    /// Damping ratio (dimensionless). Default 0.05: glass has very little internal damping.
    pub damping_ratio: f64,
}

impl Default for MechanicsParams {
    fn default() -> Self {
        MechanicsParams {
            natural_frequency_hz: 600.0,
            damping_ratio: 0.05,
        }
    }
}

/// Everything about one axis, in signal order. `Default` is the calibrated X axis
/// ([`y_axis_params`] is the Y one).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct AxisParams {
    /// Duty → voltage.
    pub driver: DriverParams,
    /// Voltage → quasi-static displacement.
    pub hysteresis: HysteresisParams,
    /// Late share of every displacement change.
    pub creep: CreepParams,
    /// The flexure's mode.
    pub mechanics: MechanicsParams,
    /// Position → reading.
    pub encoder: EncoderParams,
}

/// The simulated stage's configuration. `Default` is the calibrated stage: X fitted to the
/// paper's section-2 numbers, Y a similar but not identical actuator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// The X axis (PEA A).
    pub x: AxisParams,
    /// The Y axis (PEA B). Fields a config file leaves out keep the Y defaults (not the X
    /// ones that `AxisParams::default()` would give).
    #[serde(deserialize_with = "deserialize_y")]
    pub y: AxisParams,
}

/// Deserializes the Y axis as a patch over [`y_axis_params`]: tables merge key by key, any
/// other value (numbers, the component list) replaces the default.
fn deserialize_y<'de, D: serde::Deserializer<'de>>(d: D) -> Result<AxisParams, D::Error> {
    use serde::de::Error;
    fn merge(base: &mut serde_json::Value, patch: serde_json::Value) {
        match (base, patch) {
            (serde_json::Value::Object(b), serde_json::Value::Object(p)) => {
                for (k, v) in p {
                    match b.get_mut(&k) {
                        Some(slot) => merge(slot, v),
                        None => {
                            b.insert(k, v);
                        }
                    }
                }
            }
            (slot, v) => *slot = v,
        }
    }
    let patch = serde_json::Value::deserialize(d)?;
    let mut base = serde_json::to_value(y_axis_params()).map_err(D::Error::custom)?;
    merge(&mut base, patch);
    AxisParams::deserialize(base).map_err(D::Error::custom)
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            x: AxisParams::default(),
            y: y_axis_params(),
        }
    }
}

/// The calibrated hysteresis of the X axis: the result of `examples/calibrate.rs` (see the
/// crate docs for the table against the paper).
pub fn x_axis_hysteresis() -> HysteresisParams {
    HysteresisParams {
        stroke_um: 30.0,
        components: vec![
            // Concentrated switch-up thresholds near duty 0.78 with switch-down thresholds
            // spread 65–97 V below: the steep part of every upward branch from low down.
            Component {
                weight: 0.039_239_70,
                anchor: Anchor::Alpha,
                center_v: 56.241_321,
                scale_v: 2.011_697,
                width_min_v: 65.133_264,
                width_max_v: 97.025_729,
            },
            // Narrow loops (1–20 V) around duty 0.56: how a branch leaves a turning point.
            Component {
                weight: 0.024_084_15,
                anchor: Anchor::Center,
                center_v: 11.494_716,
                scale_v: 8.231_003,
                width_min_v: 0.899_758,
                width_max_v: 20.023_900,
            },
            // Wide loops (43–85 V) centred at the top of the range: the upper major loop and
            // the wide gap between upward and downward branches.
            Component {
                weight: 0.911_776_22,
                anchor: Anchor::Center,
                center_v: 99.722_552,
                scale_v: 11.223_603,
                width_min_v: 43.101_546,
                width_max_v: 84.874_611,
            },
            // Reversible part (zero width, on the diagonal): 15 % of the stroke.
            Component {
                weight: 0.024_899_92,
                anchor: Anchor::Center,
                center_v: 10.837_936,
                scale_v: 38.763_175,
                width_min_v: 0.0,
                width_max_v: 0.0,
            },
        ],
    }
}

/// The Y axis: the X actuator with its thresholds shifted by +2 V, a 3 % shorter stroke, a
/// stiffer flexure (640 Hz) with slightly less damping.
pub fn y_axis_params() -> AxisParams {
    let mut h = x_axis_hysteresis();
    h.stroke_um = 29.1;
    for c in &mut h.components {
        c.center_v += 2.0;
    }
    AxisParams {
        hysteresis: h,
        mechanics: MechanicsParams {
            natural_frequency_hz: 640.0,
            damping_ratio: 0.045,
        },
        ..AxisParams::default()
    }
}

/// Why a configuration could not be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimConfigError {
    /// The tick period is not finite and positive.
    #[error("period_s must be finite and > 0, got {0}")]
    Period(f64),
    /// A parameter of an axis is out of range.
    #[error("axis {axis}: {what}")]
    Axis {
        /// `"x"` or `"y"`.
        axis: &'static str,
        /// What is wrong.
        what: String,
    },
}

fn check_axis(p: &AxisParams, axis: &'static str) -> Result<Density, SimConfigError> {
    let err = |what: String| SimConfigError::Axis { axis, what };
    let d = &p.driver;
    if !(d.voltage_min_v.is_finite() && d.voltage_max_v.is_finite())
        || d.voltage_max_v <= d.voltage_min_v
    {
        return Err(err("driver: voltage_max_v must exceed voltage_min_v".into()));
    }
    if !(d.filter_time_constant_s.is_finite() && d.filter_time_constant_s >= 0.0) {
        return Err(err("driver: filter_time_constant_s must be >= 0".into()));
    }
    if p.creep.elements.len() > MAX_CREEP_ELEMENTS {
        return Err(err(format!(
            "creep: at most {MAX_CREEP_ELEMENTS} elements, got {}",
            p.creep.elements.len()
        )));
    }
    let mut total = 0.0;
    for (i, e) in p.creep.elements.iter().enumerate() {
        if !(e.fraction.is_finite() && e.fraction >= 0.0) {
            return Err(err(format!("creep element {i}: fraction must be >= 0")));
        }
        if !(e.time_constant_s.is_finite() && e.time_constant_s > 0.0) {
            return Err(err(format!(
                "creep element {i}: time_constant_s must be > 0"
            )));
        }
        total += e.fraction;
    }
    if total >= 1.0 {
        return Err(err("creep: the fractions must sum to less than 1".into()));
    }
    let m = &p.mechanics;
    if !(m.natural_frequency_hz.is_finite() && m.natural_frequency_hz > 0.0) {
        return Err(err("mechanics: natural_frequency_hz must be > 0".into()));
    }
    if !(m.damping_ratio.is_finite() && m.damping_ratio >= 0.0) {
        return Err(err("mechanics: damping_ratio must be >= 0".into()));
    }
    let e = &p.encoder;
    if !(e.resolution_um.is_finite() && e.resolution_um > 0.0) {
        return Err(err("encoder: resolution_um must be > 0".into()));
    }
    if !(e.sample_rate_hz.is_finite() && e.sample_rate_hz > 0.0) {
        return Err(err("encoder: sample_rate_hz must be > 0".into()));
    }
    if !(e.noise_counts_rms.is_finite() && e.noise_counts_rms >= 0.0) {
        return Err(err("encoder: noise_counts_rms must be >= 0".into()));
    }
    if !e.offset_um.is_finite() {
        return Err(err("encoder: offset_um must be finite".into()));
    }
    if p.hysteresis.components.len() > MAX_COMPONENTS {
        return Err(err(format!(
            "hysteresis: at most {MAX_COMPONENTS} components"
        )));
    }
    Density::new(
        &p.hysteresis.components,
        d.voltage_min_v,
        d.voltage_max_v,
        p.hysteresis.stroke_um,
    )
    .map_err(|e: DensityError| err(format!("hysteresis: {e}")))
}

impl SimConfig {
    /// Checks every parameter (the same checks [`SimPlant::try_new`] makes).
    pub fn validate(&self) -> Result<(), SimConfigError> {
        check_axis(&self.x, "x")?;
        check_axis(&self.y, "y")?;
        Ok(())
    }

    /// The parameters of axis `i` (0 = X, 1 = Y).
    pub fn axis(&self, i: usize) -> &AxisParams {
        if i == 0 {
            &self.x
        } else {
            &self.y
        }
    }
}

/// The state of one simulated axis.
#[derive(Debug, Clone, Copy)]
struct AxisSim {
    voltage_min_v: f64,
    voltage_span_v: f64,
    driver: LowPass,
    hysteresis: Preisach,
    creep: Creep,
    mechanics: Mode2,
    encoder: encoder::Encoder,
    overspeed_is_error: bool,
    duty: f64,
}

impl AxisSim {
    fn new(p: &AxisParams, density: Density, period_s: f64) -> AxisSim {
        let d = &p.driver;
        AxisSim {
            voltage_min_v: d.voltage_min_v,
            voltage_span_v: d.voltage_max_v - d.voltage_min_v,
            driver: LowPass::new(d.filter_time_constant_s, period_s, d.voltage_min_v),
            hysteresis: Preisach::new(density),
            creep: Creep::new(&p.creep.elements, period_s),
            mechanics: Mode2::new(
                p.mechanics.natural_frequency_hz,
                p.mechanics.damping_ratio,
                period_s,
                0.0,
            ),
            encoder: encoder::Encoder::new(&p.encoder, period_s, 0.0),
            overspeed_is_error: p.encoder.overspeed_is_error,
            duty: 0.0,
        }
    }

    #[inline]
    fn step(&mut self, duty: f64, normal: f64) {
        self.duty = duty;
        let v = self
            .driver
            .step(self.voltage_min_v + duty * self.voltage_span_v);
        let h = self.hysteresis.apply(v);
        let s = self.creep.step(h);
        let x = self.mechanics.step(s);
        self.encoder.update(x, normal);
    }
}

/// Mixed into the seed of the simulator's noise, so that a stage and a simulator built from the
/// same seed do not draw the same stream.
const NOISE_SEED_MIX: u64 = 0x5DEE_CE66_D1CE_4E5B;

/// The simulated two-axis stage. See the [module docs](self).
#[derive(Debug, Clone)]
pub struct SimPlant {
    axes: [AxisSim; 2],
    facts: PlantFacts,
    needs_reference: Axes<bool>,
    period_s: f64,
    ticks: u64,
    /// The encoder read noise: one standard normal per axis per tick.
    noise: Rng,
}

impl SimPlant {
    /// A simulated stage advanced `period_s` per [`Plant::write_duties`], with read noise
    /// seeded by `seed`.
    ///
    /// # Panics
    /// If the configuration is invalid or the period is not finite and positive; use
    /// [`SimPlant::try_new`] for configuration from a user.
    pub fn new(cfg: &SimConfig, period_s: f64, seed: u64) -> SimPlant {
        match SimPlant::try_new(cfg, period_s, seed) {
            Ok(p) => p,
            Err(e) => panic!("invalid simulator configuration: {e}"),
        }
    }

    /// Like [`SimPlant::new`], returning an error for an invalid configuration.
    pub fn try_new(cfg: &SimConfig, period_s: f64, seed: u64) -> Result<SimPlant, SimConfigError> {
        if !(period_s.is_finite() && period_s > 0.0) {
            return Err(SimConfigError::Period(period_s));
        }
        let dx = check_axis(&cfg.x, "x")?;
        let dy = check_axis(&cfg.y, "y")?;
        // The duty that gives 0 V on each axis's driver.
        let zero_volt = |p: &AxisParams| {
            let d = &p.driver;
            (-d.voltage_min_v / (d.voltage_max_v - d.voltage_min_v)).clamp(0.0, 1.0)
        };
        let facts = PlantFacts {
            safe_duty: [zero_volt(&cfg.x), zero_volt(&cfg.y)],
            resolution_um: cfg.x.encoder.resolution_um.max(cfg.y.encoder.resolution_um),
        };
        Ok(SimPlant {
            axes: [
                AxisSim::new(&cfg.x, dx, period_s),
                AxisSim::new(&cfg.y, dy, period_s),
            ],
            facts,
            needs_reference: [
                cfg.x.encoder.offset_um != 0.0,
                cfg.y.encoder.offset_um != 0.0,
            ],
            period_s,
            ticks: 0,
            noise: Rng::new(seed ^ NOISE_SEED_MIX),
        })
    }

    /// The true positions, µm: noise-free, unquantised, unaffected by lost counts.
    pub fn true_position_um(&self) -> Axes<f64> {
        [
            self.axes[0].mechanics.position_um,
            self.axes[1].mechanics.position_um,
        ]
    }

    /// The duties applied in the last period.
    pub fn duty(&self) -> Axes<f64> {
        [self.axes[0].duty, self.axes[1].duty]
    }

    /// The filtered driver voltages, V.
    pub fn voltage_v(&self) -> Axes<f64> {
        [self.axes[0].driver.value, self.axes[1].driver.value]
    }

    /// The hysteresis operators' outputs (quasi-static displacement before creep), µm.
    pub fn hysteresis_um(&self) -> Axes<f64> {
        [
            self.axes[0].hysteresis.output_um(),
            self.axes[1].hysteresis.output_um(),
        ]
    }

    /// The hysteresis operator of `axis` (its memory, for diagnostics).
    pub fn hysteresis(&self, axis: usize) -> &Preisach {
        &self.axes[axis].hysteresis
    }

    /// Counts each encoder has lost by overspeed so far.
    pub fn lost_counts(&self) -> Axes<u64> {
        [
            self.axes[0].encoder.lost_counts(),
            self.axes[1].encoder.lost_counts(),
        ]
    }

    /// Illegal quadrature transitions each decoder has seen so far (overspeed events).
    pub fn illegal_transitions(&self) -> Axes<u64> {
        [
            self.axes[0].encoder.illegal_transitions(),
            self.axes[1].encoder.illegal_transitions(),
        ]
    }

    /// Simulated time, s (ticks × period).
    pub fn time_s(&self) -> f64 {
        self.ticks as f64 * self.period_s
    }

    /// The tick period, s.
    pub fn period_s(&self) -> f64 {
        self.period_s
    }
}

impl Plant for SimPlant {
    fn read_positions(&mut self) -> Result<Axes<f64>, PlantError> {
        for (axis, a) in self.axes.iter_mut().enumerate() {
            if a.overspeed_is_error && a.encoder.take_overspeed_flag() {
                return Err(PlantError::new(
                    PlantErrorKind::Read,
                    Some(axis),
                    "encoder overspeed: the decoder saw an illegal quadrature transition \
                     (motion faster than resolution × sample rate); counts were lost",
                ));
            }
        }
        Ok([
            self.axes[0].encoder.position_um(),
            self.axes[1].encoder.position_um(),
        ])
    }

    fn write_duties(&mut self, duty: Axes<f64>) -> Result<(), PlantError> {
        for (axis, d) in duty.iter().enumerate() {
            if !d.is_finite() {
                return Err(PlantError::new(
                    PlantErrorKind::OutOfRange,
                    Some(axis),
                    "duty is not finite",
                ));
            }
            if !(0.0..=1.0).contains(d) {
                return Err(PlantError::new(
                    PlantErrorKind::OutOfRange,
                    Some(axis),
                    "duty is outside [0, 1]",
                ));
            }
        }
        let noise = self.noise.normal_pair();
        for (axis, d) in duty.iter().enumerate() {
            self.axes[axis].step(*d, noise[axis]);
        }
        self.ticks += 1;
        Ok(())
    }

    fn facts(&self) -> PlantFacts {
        self.facts
    }

    fn name(&self) -> &'static str {
        "sim"
    }

    /// An axis whose encoder starts at an offset (`encoder.offset_um` ≠ 0) must be
    /// referenced.
    fn needs_reference(&self) -> Axes<bool> {
        self.needs_reference
    }
}
