//! # pas-plant — the plant backends
//!
//! The [`Plant`] trait is what the control loop talks to, once per tick: read both axes'
//! positions (µm, from encoder counts), write both axes' duties (0..1). Two backends implement
//! it: the simulated stage ([`sim::SimPlant`]) and the real device I/O
//! ([`device::DevicePlant`]).
//!
//! # Layout
//! - [`plant`] — the [`Plant`] trait and its error type [`PlantError`] with a matchable
//!   [`PlantErrorKind`].
//! - [`sim`] — the simulated stage: per axis a PWM driver with its low-pass, a classical
//!   Preisach operator ([`sim::preisach`]), creep, the flexure's mode and an incremental
//!   encoder ([`sim::encoder`]); linear parts in [`sim::dynamics`].
//! - [`calibration`] — the paper's section-2 numbers, the quasi-static procedures that
//!   measure them on a model, and the Nelder–Mead fit (`examples/calibrate.rs` re-runs it).
//! - [`device`] — Linux sysfs PWM + counter device backend.
//!
//! # Example
//! ```
//! use pas_plant::sim::{SimConfig, SimPlant};
//! use pas_plant::Plant;
//!
//! // The calibrated stage at 10 kHz, read noise seeded with 1.
//! let mut plant = SimPlant::new(&SimConfig::default(), 1e-4, 1);
//! for _ in 0..10_000 {
//!     plant.write_duties([0.7, 0.7])?; // one tick each
//! }
//! let [x, _y] = plant.read_positions()?;
//! assert!(x > 6.0 && x < 10.0); // the virgin upward branch at duty 0.7
//! # Ok::<(), pas_plant::PlantError>(())
//! ```
//!
//! # The simulated stage and its calibration
//! Coordinates are the paper's: 0 µm at duty 0 (negative saturation), 30 µm at duty 1 on the
//! major loop. Per axis, in signal order:
//!
//! | stage | model | default (X) |
//! | --- | --- | --- |
//! | driver | duty → −100..+100 V, first-order PWM filter | τ = 1.25 ms |
//! | hysteresis | classical Preisach, Everett form, memory of dominant extrema (64) | fitted mixture, below |
//! | creep | Kelvin–Voigt elements driven by the hysteresis output | 1 % at τ = 0.1, 1, 10 s |
//! | mechanics | second-order mode, exact discretisation | 600 Hz, ζ = 0.05 |
//! | encoder | quadrature counter at 100 kHz (6.1 mm/s; an illegal transition fails the next read), floor to counts, read noise | 0.061 µm, 0.5 count rms |
//!
//! The Preisach density is a mixture of four components ([`sim::preisach::Component`]),
//! each a logistic bump in one coordinate of the half-plane times a uniform band of loop
//! widths, with closed-form Everett functions:
//!
//! | component | anchor, location | scale | loop widths | share of weight |
//! | --- | --- | --- | --- | --- |
//! | steep switch-up band | α at 56.2 V (duty 0.78) | 2.0 V | 65–97 V | 0.039 |
//! | narrow loops | centre at 11.5 V (duty 0.56) | 8.2 V | 0.9–20 V | 0.024 |
//! | wide loops | centre at 99.7 V (duty 1.0) | 11.2 V | 43–85 V | 0.912 |
//! | reversible | centre at 10.8 V | 38.8 V | 0 (diagonal) | 0.025 (15 % of the stroke) |
//!
//! It was fitted ([`calibration::fit`]: Nelder–Mead with seeded restarts from
//! [`calibration::initial_guess`], floors on the scales so that no component collapses into a
//! cliff, at least 15 % reversible) to the paper's section-2 numbers. "Static fit" is the
//! fitted operator by the quasi-static procedures of [`calibration`]; "simulator" is the full
//! default simulator (filter, creep, mode, encoder noise) in `tests/sim.rs` — slow duty ramps
//! for branches, a PI servo for the duties that hold a position; the tests require ±0.05 duty
//! and ±1 µm on both axes.
//!
//! | paper, section 2 | paper | static fit | simulator X | simulator Y |
//! | --- | --- | --- | --- | --- |
//! | Fig. 4: duty reaching 15 µm from below (0 → 15) | 0.79 | 0.790 | 0.783 | 0.790 |
//! | Fig. 4: duty reaching 15 µm from the top (30 → 15) | 0.55 | 0.550 | 0.554 | 0.555 |
//! | Fig. 4: duty reaching 15 µm from 10 µm | 0.65 | 0.650 | 0.650 | 0.649 |
//! | Fig. 5: position at LFFC duty 0.59, trajectory 1 (2 → 16 µm) | 6.4 µm | 6.40 µm | 6.34 µm | 6.10 µm |
//! | Fig. 5: position at LFFC duty 0.59, trajectory 2 (16 → 2 µm) | 13.8 µm | 13.80 µm | 13.91 µm | 13.48 µm |
//! | Fig. 5: duty holding 10 µm, trajectory 1 | 0.75 | 0.750 | 0.747 | 0.749 |
//! | Fig. 5: duty holding 10 µm, trajectory 2 | 0.48 | 0.480 | 0.476 | 0.491 |
//! | LFFC line (2 µm from above, 16 µm from below) at 10 µm | 0.59 | 0.590 | 0.590 | 0.598 |
//!
//! Applying the LFFC's 0.59 as a step from the turning points (the paper's reading of Fig. 5)
//! instead of a ramp gives 6.34 / 13.91 µm on X and 6.16 / 13.48 µm on Y after 1 s.
//!
//! Fewer bands do not fit (`calibrate -- --ablation`): one α band + reversible misses by
//! up to 0.066 duty, α band + narrow loops + reversible by 0.038 duty; the wide-loop band
//! closes the gap. The fit has more parameters (18) than the paper has numbers (8), so it is
//! exact and not unique: the shape between the measured points (e.g. the steepest upward slope, about
//! 215 µm per unit duty near duty 0.78, against 2–30 µm per unit duty elsewhere) comes from
//! the floors and the starting point, not from the paper. The Y axis is the X actuator with
//! its thresholds 2 V higher, a 3 % shorter stroke and a 640 Hz, ζ = 0.045 mode.

pub mod calibration;
pub mod device;
pub mod plant;
pub mod sim;

pub use plant::{Plant, PlantError, PlantErrorKind};
