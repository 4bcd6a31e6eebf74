//! The [`Plant`] trait: the small surface the control loop needs from a stage, shared by the
//! simulator and the device backend.

use pas_core::stage::PlantFacts;
use pas_core::Axes;
use std::borrow::Cow;
use std::fmt;

/// What kind of failure a backend reported, for generic code (the control loop) to match on,
/// while the backend keeps the detail in [`PlantError::detail`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PlantErrorKind {
    /// Reading a position failed (encoder file unreadable, garbage count...).
    Read,
    /// Writing a duty failed.
    Write,
    /// A value handed to the backend is outside what it accepts (a duty outside [0, 1], NaN).
    OutOfRange,
    /// The backend could not be set up (missing path, permission, bad configuration).
    Setup,
}

impl PlantErrorKind {
    /// Stable lowercase name, for status and logs.
    pub const fn as_str(self) -> &'static str {
        match self {
            PlantErrorKind::Read => "read",
            PlantErrorKind::Write => "write",
            PlantErrorKind::OutOfRange => "out_of_range",
            PlantErrorKind::Setup => "setup",
        }
    }
}

/// A backend error: a kind to match on, the axis concerned (if any) and a human detail that
/// names the file or value. Building the detail may allocate, which is acceptable only because
/// an error ends the servo (the loop goes to its safe state); the error-free path never does.
#[derive(Debug, Clone, PartialEq)]
pub struct PlantError {
    /// What went wrong, for generic code.
    pub kind: PlantErrorKind,
    /// The axis concerned, 0 = X, 1 = Y, if the error is about one axis.
    pub axis: Option<usize>,
    /// Human-readable detail naming the file or the value.
    pub detail: Cow<'static, str>,
}

impl PlantError {
    /// A new error.
    pub fn new(
        kind: PlantErrorKind,
        axis: Option<usize>,
        detail: impl Into<Cow<'static, str>>,
    ) -> Self {
        PlantError {
            kind,
            axis,
            detail: detail.into(),
        }
    }

    /// The kind of failure, for generic code to match on.
    pub fn kind(&self) -> PlantErrorKind {
        self.kind
    }
}

impl fmt::Display for PlantError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.axis {
            Some(a) => write!(
                f,
                "{} error on axis {}: {}",
                self.kind.as_str(),
                ["x", "y"].get(a).copied().unwrap_or("?"),
                self.detail
            ),
            None => write!(f, "{} error: {}", self.kind.as_str(), self.detail),
        }
    }
}

impl std::error::Error for PlantError {}

/// A two-axis stage as the control loop sees it.
///
/// Each tick the loop calls [`Plant::read_positions`] once, computes, then calls
/// [`Plant::write_duties`] once. A simulated plant advances its physics by exactly one tick
/// period inside `write_duties`, so the loop's time is its tick count times the period whether
/// it runs in real time (the daemon) or as fast as the CPU allows (tests, experiments).
///
/// Implementations must not allocate, lock or log on the error-free path.
pub trait Plant: Send {
    /// Positions of both axes in µm, as the encoders report them (quantized).
    fn read_positions(&mut self) -> Result<Axes<f64>, PlantError>;

    /// Applies both axes' duties (each in [0, 1]) for the next tick period.
    fn write_duties(&mut self, duty: Axes<f64>) -> Result<(), PlantError>;

    /// What the stage takes from the backend, which owns these facts: the safe duty (the
    /// duty that gives 0 V, where faults and shutdown ramp to) and the position resolution
    /// (µm per count; the coarser axis's if they differ).
    fn facts(&self) -> PlantFacts;

    /// Puts the actuators into their safe state: writes [`PlantFacts::safe_duty`]. Called at
    /// shutdown after the stage has ramped the output there, so it steps nothing.
    fn safe_state(&mut self) -> Result<(), PlantError> {
        self.write_duties(self.facts().safe_duty)
    }

    /// Short name of the backend for status (`"sim"`, `"device"`).
    fn name(&self) -> &'static str;

    /// Per axis: whether the reading starts from an arbitrary zero (an incremental encoder)
    /// and the axis must be referenced before absolute positions mean anything. Default: no.
    fn needs_reference(&self) -> Axes<bool> {
        [false; 2]
    }
}

impl<P: Plant + ?Sized> Plant for Box<P> {
    fn read_positions(&mut self) -> Result<Axes<f64>, PlantError> {
        (**self).read_positions()
    }
    fn write_duties(&mut self, duty: Axes<f64>) -> Result<(), PlantError> {
        (**self).write_duties(duty)
    }
    fn facts(&self) -> PlantFacts {
        (**self).facts()
    }
    fn safe_state(&mut self) -> Result<(), PlantError> {
        (**self).safe_state()
    }
    fn name(&self) -> &'static str {
        (**self).name()
    }
    fn needs_reference(&self) -> Axes<bool> {
        (**self).needs_reference()
    }
}

/// Every backend drives pas-core's closed loop ([`pas_core::runner`]): a failed read is no
/// measurement, a failed write is `false` (the loop latches the plant-write fault). A new
/// backend adds its type to the list.
macro_rules! loop_io {
    ($($t:ty),* $(,)?) => {$(
        impl pas_core::runner::LoopIo for $t {
            #[inline]
            fn read_um(&mut self) -> Option<Axes<f64>> {
                Plant::read_positions(self).ok()
            }
            #[inline]
            fn write_duty(&mut self, duty: Axes<f64>) -> bool {
                Plant::write_duties(self, duty).is_ok()
            }
        }
    )*};
}

loop_io!(
    dyn Plant,
    Box<dyn Plant>,
    crate::sim::SimPlant,
    crate::device::DevicePlant,
);
