//! The wire types of `wave`: its parameters ([`WaveParams`], one [`AxisWaveParams`] per
//! axis), its results ([`WaveResult`], [`WaveStarted`]) and its event ([`WaveDone`]).
//!
//! The shapes' formulas, the limits and the timing are the daemon's (`pas_core::wave`); the
//! checks here are the parameters' presence per shape and their finiteness.

use crate::params::{at_most, finite, positive, wait_limit, ParamError, Validate};
use crate::values::Axes;
use serde::{Deserialize, Serialize};

/// A waveform's shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WaveShape {
    /// `offset + A·sin(2πft + φ)`.
    Sine,
    /// A symmetric triangle between `offset ± A`.
    Triangle,
    /// A square between `offset ± A` with smooth (minimum-jerk) edges of `rise_s`.
    Square,
    /// A table of points (µm) at `rate_hz` points per second, repeated.
    Table,
}

impl WaveShape {
    /// The wire name.
    pub const fn as_str(self) -> &'static str {
        match self {
            WaveShape::Sine => "sine",
            WaveShape::Triangle => "triangle",
            WaveShape::Square => "square",
            WaveShape::Table => "table",
        }
    }
}

/// One axis's waveform.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxisWaveParams {
    /// The shape.
    pub shape: WaveShape,
    /// Amplitude, µm (sine, triangle, square).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub amplitude_um: Option<f64>,
    /// Frequency, Hz (sine, triangle, square).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frequency_hz: Option<f64>,
    /// Edge duration of a square, s (default a tenth of its period; at most half of it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rise_s: Option<f64>,
    /// The table's points, µm (table).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub points_um: Option<Vec<f64>>,
    /// Points per second (table).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rate_hz: Option<f64>,
    /// Added to the shape, µm (default: the workspace's centre for a sine, triangle or
    /// square; 0 for a table, whose points are positions).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub offset_um: Option<f64>,
    /// Phase, degrees (default 0: the wave starts at its offset, rising; a table is shifted
    /// by phase/360 of its period).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phase_deg: Option<f64>,
}

impl AxisWaveParams {
    /// A sine of `amplitude_um` at `frequency_hz` (offset and phase default).
    pub fn sine(amplitude_um: f64, frequency_hz: f64) -> AxisWaveParams {
        AxisWaveParams {
            shape: WaveShape::Sine,
            amplitude_um: Some(amplitude_um),
            frequency_hz: Some(frequency_hz),
            rise_s: None,
            points_um: None,
            rate_hz: None,
            offset_um: None,
            phase_deg: None,
        }
    }

    /// A table of `points_um` at `rate_hz`.
    pub fn table(points_um: Vec<f64>, rate_hz: f64) -> AxisWaveParams {
        AxisWaveParams {
            shape: WaveShape::Table,
            amplitude_um: None,
            frequency_hz: None,
            rise_s: None,
            points_um: Some(points_um),
            rate_hz: Some(rate_hz),
            offset_um: None,
            phase_deg: None,
        }
    }

    /// The period, s (for a valid waveform).
    pub fn period_s(&self) -> f64 {
        match self.shape {
            WaveShape::Table => {
                self.points_um.as_ref().map_or(0, |p| p.len()) as f64
                    / self.rate_hz.unwrap_or(f64::NAN)
            }
            _ => 1.0 / self.frequency_hz.unwrap_or(f64::NAN),
        }
    }

    fn check(&self, axis: &str) -> Result<(), ParamError> {
        let shape = self.shape.as_str();
        let needs = |field: &str, given: bool| {
            if given {
                Ok(())
            } else {
                Err(ParamError::Wave(format!(
                    "{axis}: a {shape} needs `{field}`"
                )))
            }
        };
        let takes_not = |field: &str, given: bool| {
            if given {
                Err(ParamError::Wave(format!(
                    "{axis}: a {shape} does not take `{field}`"
                )))
            } else {
                Ok(())
            }
        };
        let table = self.shape == WaveShape::Table;
        if table {
            needs("points_um", self.points_um.is_some())?;
            needs("rate_hz", self.rate_hz.is_some())?;
            takes_not("amplitude_um", self.amplitude_um.is_some())?;
            takes_not("frequency_hz", self.frequency_hz.is_some())?;
        } else {
            needs("amplitude_um", self.amplitude_um.is_some())?;
            needs("frequency_hz", self.frequency_hz.is_some())?;
            takes_not("points_um", self.points_um.is_some())?;
            takes_not("rate_hz", self.rate_hz.is_some())?;
        }
        if self.shape != WaveShape::Square {
            takes_not("rise_s", self.rise_s.is_some())?;
        }
        for (field, v) in [
            ("amplitude_um", self.amplitude_um),
            ("offset_um", self.offset_um),
            ("phase_deg", self.phase_deg),
        ] {
            if let Some(v) = v {
                finite(field, v)?;
            }
        }
        for (field, v) in [
            ("frequency_hz", self.frequency_hz),
            ("rise_s", self.rise_s),
            ("rate_hz", self.rate_hz),
        ] {
            if let Some(v) = v {
                positive(field, v)?;
            }
        }
        if let Some(a) = self.amplitude_um {
            if a < 0.0 {
                return Err(ParamError::Wave(format!(
                    "{axis}: `amplitude_um` must be >= 0 (a phase of 180 inverts the wave), got \
                     {a}"
                )));
            }
        }
        Ok(())
    }
}

/// `wave` parameters.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WaveParams {
    /// X's waveform (absent: X holds where it is).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub x: Option<AxisWaveParams>,
    /// Y's waveform (absent: Y holds where it is).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub y: Option<AxisWaveParams>,
    /// Periods to run, counted in the longest of the axes' periods (default 1; fractions
    /// allowed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cycles: Option<f64>,
    /// Run until `stop` (excludes `cycles`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub continuous: bool,
    /// `true` (default): answer at the end with the errors (a continuous wave: when it is
    /// stopped); `false`: answer at once, a `wave_done` event follows.
    #[serde(default = "default_true")]
    pub wait: bool,
    /// Time limit of the wait, s (default [`default_wave_timeout_s`]: twice the wave's run
    /// time with its ramps plus 60 s; a continuous wave: the longest wait, one hour).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timeout_s: Option<f64>,
}

fn default_true() -> bool {
    true
}

impl WaveParams {
    /// The waveforms, `[x, y]`.
    pub fn axes(&self) -> Axes<Option<&AxisWaveParams>> {
        [self.x.as_ref(), self.y.as_ref()]
    }

    /// Periods to run; `None` when continuous.
    pub fn cycles(&self) -> Option<f64> {
        (!self.continuous).then(|| self.cycles.unwrap_or(1.0))
    }

    /// The wave's period: the longest of its axes', s.
    pub fn period_s(&self) -> f64 {
        self.axes()
            .iter()
            .flatten()
            .fold(0.0f64, |m, a| m.max(a.period_s()))
    }
}

impl Validate for WaveParams {
    fn validate(&self) -> Result<(), ParamError> {
        if self.x.is_none() && self.y.is_none() {
            return Err(ParamError::Wave(
                "give a waveform for `x`, `y` or both".into(),
            ));
        }
        for (name, a) in ["x", "y"].iter().zip(self.axes()) {
            if let Some(a) = a {
                a.check(name)?;
            }
        }
        if let Some(c) = self.cycles {
            if self.continuous {
                return Err(ParamError::Wave(
                    "`cycles` and `continuous` exclude each other".into(),
                ));
            }
            positive("cycles", c)?;
        }
        wait_limit(self.timeout_s)?;
        if let Some(c) = self.cycles() {
            let d = c * self.period_s();
            at_most("cycles", d, crate::params::MAX_TRACK_S).map_err(|_| {
                ParamError::Wave(format!(
                    "the wave lasts {d} s; at most {} s (cycles × the longest period)",
                    crate::params::MAX_TRACK_S
                ))
            })?;
        }
        Ok(())
    }
}

impl WaveParams {
    /// Checks every table's point rate against the control loop's, `loop_rate_hz` (the
    /// daemon's `rate_hz`, in its hello): the stage takes its reference once a tick, so a
    /// table faster than a point per tick would have points passed over between two ticks.
    /// The refusal names the axis, both rates and the highest rate that passes.
    pub fn check_loop_rate(&self, loop_rate_hz: f64) -> Result<(), ParamError> {
        for (name, a) in ["x", "y"].iter().zip(self.axes()) {
            let Some(a) = a.filter(|a| a.shape == WaveShape::Table) else {
                continue;
            };
            let rate_hz = a.rate_hz.unwrap_or_default();
            if rate_hz > loop_rate_hz {
                return Err(ParamError::Wave(format!(
                    "{name}: a table at {rate_hz} points/s is faster than the control loop \
                     ({loop_rate_hz} ticks/s), which takes one point per tick at most (the \
                     others would be skipped): at most {loop_rate_hz} points/s"
                )));
            }
        }
        Ok(())
    }
}

/// Result of a `wave` that waited for its end.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WaveResult {
    /// Largest |reference − position| per axis over the measured cycles, µm.
    pub max_error_um: Axes<f64>,
    /// RMS error per axis over the measured cycles, µm.
    pub rms_error_um: Axes<f64>,
    /// Periods measured (after the ramp in).
    pub cycles: f64,
    /// Ended early by `stop` (or `servo off`), as a continuous wave ends.
    pub stopped: bool,
}

/// Result of a `wave` with `"wait": false`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WaveStarted {
    /// Always true.
    pub started: bool,
    /// The wave's period (the longest of its axes'), s.
    pub period_s: f64,
    /// Run time of the cycles (ramps and approach not included), s; `null` when continuous.
    pub duration_s: Option<f64>,
}

/// `wave_done`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WaveDone {
    /// Loop time, s.
    pub t_s: f64,
    /// Largest |reference − position| per axis over the measured cycles, µm.
    pub max_error_um: Axes<f64>,
    /// RMS error per axis over the measured cycles, µm.
    pub rms_error_um: Axes<f64>,
    /// Periods measured.
    pub cycles: f64,
    /// Ended early.
    pub stopped: bool,
}

/// The default `timeout_s` of a waiting wave, s — the daemon's, and what `pas-cli wave`
/// and the Python package (`pas_client.default_wave_timeout_s`, the same formula) wait for
/// when none is given: `cycles` periods of `period_s` with the time ramped in and out over
/// `ramp_cycles` periods each (the daemon's `track.ramp_cycles`), twice that plus a minute
/// for the approach, at most [`crate::MAX_WAIT_S`]; a continuous wave (`cycles` `None`)
/// [`crate::MAX_WAIT_S`].
pub fn default_wave_timeout_s(cycles: Option<f64>, period_s: f64, ramp_cycles: f64) -> f64 {
    let max = crate::MAX_WAIT_S;
    match cycles {
        None => max,
        Some(c) => {
            let t = 2.0 * (c + 2.0 * ramp_cycles) * period_s + 60.0;
            if t.is_finite() {
                t.min(max)
            } else {
                max
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::default_wave_timeout_s;
    use crate::command::{Command, Request};

    #[test]
    fn a_table_faster_than_the_loop_is_refused_naming_the_limit() {
        let mut p: super::WaveParams = serde_json::from_str(
            r#"{"x": {"shape": "sine", "amplitude_um": 1, "frequency_hz": 20000}}"#,
        )
        .unwrap();
        assert!(
            p.check_loop_rate(10_000.0).is_ok(),
            "only tables have points"
        );
        let table = |rate_hz: f64| {
            serde_json::from_value(serde_json::json!(
                {"shape": "table", "points_um": [1.0, 2.0, 3.0], "rate_hz": rate_hz}
            ))
            .unwrap()
        };
        p.y = Some(table(10_000.0));
        assert!(
            p.check_loop_rate(10_000.0).is_ok(),
            "a point per tick passes"
        );
        p.y = Some(table(10_000.5));
        let e = p.check_loop_rate(10_000.0).unwrap_err().to_string();
        assert_eq!(
            e,
            "y: a table at 10000.5 points/s is faster than the control loop (10000 ticks/s), \
             which takes one point per tick at most (the others would be skipped): at most \
             10000 points/s"
        );
    }

    #[test]
    fn the_default_timeout_is_the_python_packages() {
        // The cases python/pas-client/tests/test_wave.py checks its own function against.
        let doc: serde_json::Value =
            serde_json::from_str(include_str!("wave_timeouts.json")).unwrap();
        let cases = doc["cases"].as_array().unwrap();
        assert!(cases.len() >= 5);
        for c in cases {
            let got = default_wave_timeout_s(
                c["cycles"].as_f64(),
                c["period_s"].as_f64().unwrap(),
                c["ramp_cycles"].as_f64().unwrap(),
            );
            let want = c["timeout_s"].as_f64().unwrap();
            assert!((got - want).abs() <= 1e-12 * want, "{c}: {got}");
        }
        assert_eq!(default_wave_timeout_s(Some(f64::NAN), 1.0, 1.0), 3600.0);
    }

    fn parse(line: &str) -> Result<Command, String> {
        Request::parse(line.as_bytes())
            .map(|r| r.command)
            .map_err(|f| f.error.message)
    }

    #[test]
    fn waves_are_checked_per_shape() {
        let ok = parse(
            r#"{"id":1,"cmd":"wave","x":{"shape":"sine","amplitude_um":3,"frequency_hz":5},"y":{"shape":"table","points_um":[1,2,3],"rate_hz":100,"phase_deg":90},"cycles":2}"#,
        )
        .unwrap();
        let Command::Wave(p) = ok else {
            panic!("{ok:?}")
        };
        assert_eq!(p.cycles(), Some(2.0));
        assert!((p.period_s() - 0.2).abs() < 1e-12);
        for (line, says) in [
            (r#"{"id":1,"cmd":"wave"}"#, "give a waveform"),
            (
                r#"{"id":1,"cmd":"wave","x":{"shape":"sine","amplitude_um":3}}"#,
                "x: a sine needs `frequency_hz`",
            ),
            (
                r#"{"id":1,"cmd":"wave","y":{"shape":"table","points_um":[1,2],"rate_hz":10,"frequency_hz":2}}"#,
                "y: a table does not take `frequency_hz`",
            ),
            (
                r#"{"id":1,"cmd":"wave","x":{"shape":"sine","amplitude_um":3,"frequency_hz":5,"rise_s":0.1}}"#,
                "x: a sine does not take `rise_s`",
            ),
            (
                r#"{"id":1,"cmd":"wave","x":{"shape":"sine","amplitude_um":3,"frequency_hz":5},"cycles":2,"continuous":true}"#,
                "exclude each other",
            ),
            (
                r#"{"id":1,"cmd":"wave","x":{"shape":"square","amplitude_um":-3,"frequency_hz":5}}"#,
                "must be >= 0",
            ),
            (
                r#"{"id":1,"cmd":"wave","x":{"shape":"saw","amplitude_um":3,"frequency_hz":5}}"#,
                "unknown variant `saw`",
            ),
            (
                r#"{"id":1,"cmd":"wave","x":{"shape":"sine","amplitude_um":3,"frequency_hz":0.0001},"cycles":10}"#,
                "the wave lasts",
            ),
        ] {
            let e = parse(line).unwrap_err();
            assert!(e.contains(says), "{line}: {e}");
        }
    }
}
