//! Device backend: PWM through the Linux PWM sysfs interface, encoder counts through the
//! Linux counter subsystem.
//!
//! This module owns [`DevicePlant`] and its configuration [`DeviceConfig`]. Per axis:
//!
//! - **PWM** — `<root>/<pwm_class_dir>/pwmchipN/pwmM/` (default `/sys/class/pwm/`). At open
//!   the channel is exported if `pwmM` is absent (writing `M` to `pwmchipN/export`, then
//!   waiting a bounded time for the kernel and udev to create the files), `duty_cycle` is set
//!   to 0 (so the new period is always accepted), `period` to `pwm_period_ns`, `duty_cycle` to
//!   the safe duty and `enable` to 1. `duty_cycle` stays open; each tick writes the duty in ns
//!   with one `pwrite` at offset 0.
//! - **Encoder** — `<root>/<counter_dir>/counterN/countM/count` (default
//!   `/sys/bus/counter/devices/`), opened once; each tick reads it with one `pread` at offset 0
//!   (which makes sysfs regenerate the value). Position = `sign · count · scale_um_per_count +
//!   offset_um`. A count printed as an unsigned 64-bit value above `i64::MAX` (a counter that
//!   wrapped below zero) is read as the negative number it stands for.
//!
//! The tick path neither opens files nor allocates: numbers are formatted into and parsed from
//! stack buffers. Its errors name the file with messages built once at open (a latched fault
//! goes on failing every tick, so building them per error would allocate at the loop rate);
//! errors at open also carry the operating system's reason or the bytes read. Every value written is `"<decimal>\n"`: sysfs accepts the
//! newline, and a reader of a plain file (the tests' fake tree) finds the value on the first
//! line even when a shorter number is written over a longer one.
//!
//! Dropping the plant writes the safe duty (0.5: 0 V on the bridge driver) and leaves the
//! channel enabled — disabling a PWM output drives it low, i.e. duty 0 = −100 V.

use crate::plant::{Plant, PlantError, PlantErrorKind};
use pas_core::stage::PlantFacts;
use pas_core::Axes;
use serde::{Deserialize, Serialize};
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// One axis's channels and encoder scaling.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeviceAxisConfig {
    /// PWM chip number `N` of `pwmchipN`.
    pub pwm_chip: u32,
    /// PWM channel number `M` of `pwmM` on that chip.
    pub pwm_channel: u32,
    /// Counter device number `N` of `counterN`.
    pub counter_device: u32,
    /// Count number `M` of `countM` on that device.
    pub counter_count: u32,
    /// Length of one count, µm (the paper's magnetic scales: 0.061 µm).
    pub scale_um_per_count: f64,
    /// +1 or −1: whether the count grows with the stage's positive direction.
    pub sign: i32,
    /// Position at count 0, µm (so the reading is in the paper's coordinates).
    pub offset_um: f64,
    /// The sensor reads absolute positions (its count 0 is always at `offset_um`). Default
    /// false: an incremental encoder counts from wherever it was at power-up, so the axis
    /// must be referenced (`pas-cli reference`) before absolute moves, trajectories,
    /// training or calibration are accepted.
    pub absolute: bool,
}

impl DeviceAxisConfig {
    fn default_for(axis: u32) -> DeviceAxisConfig {
        DeviceAxisConfig {
            pwm_chip: 0,
            pwm_channel: axis,
            counter_device: 0,
            counter_count: axis,
            scale_um_per_count: 0.061,
            sign: 1,
            offset_um: 0.0,
            absolute: false,
        }
    }
}

impl Default for DeviceAxisConfig {
    fn default() -> Self {
        DeviceAxisConfig::default_for(0)
    }
}

/// Configuration of the device backend. Defaults: PWM chip 0 channels 0 (X) and 1 (Y) at
/// 100 kHz (the paper's PWM frequency), counter 0 counts 0 and 1 at 0.061 µm per count.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeviceConfig {
    /// Root the sysfs directories are resolved under (`/`; tests point it at a temp dir).
    pub root: PathBuf,
    /// PWM class directory relative to `root`.
    pub pwm_class_dir: PathBuf,
    /// Counter devices directory relative to `root`.
    pub counter_dir: PathBuf,
    /// PWM period, ns (10 000 ns = 100 kHz, paper section 1).
    pub pwm_period_ns: u64,
    /// Duty written at open and on drop (0.5 = 0 V on the −100..+100 V bridge).
    pub safe_duty: f64,
    /// How long to wait for an exported channel's files to appear, ms.
    pub export_timeout_ms: u64,
    /// The X axis. A `[plant.device.x]` table names only what differs from X's defaults.
    #[serde(deserialize_with = "x_axis")]
    pub x: DeviceAxisConfig,
    /// The Y axis. A `[plant.device.y]` table names only what differs from Y's defaults
    /// (channel 1, count 1): `absolute = true` alone keeps Y on its own channels.
    #[serde(deserialize_with = "y_axis")]
    pub y: DeviceAxisConfig,
}

/// An axis table as written: each key present overrides the axis's own default.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DeviceAxisTable {
    pwm_chip: Option<u32>,
    pwm_channel: Option<u32>,
    counter_device: Option<u32>,
    counter_count: Option<u32>,
    scale_um_per_count: Option<f64>,
    sign: Option<i32>,
    offset_um: Option<f64>,
    absolute: Option<bool>,
}

impl DeviceAxisTable {
    fn over(self, d: DeviceAxisConfig) -> DeviceAxisConfig {
        DeviceAxisConfig {
            pwm_chip: self.pwm_chip.unwrap_or(d.pwm_chip),
            pwm_channel: self.pwm_channel.unwrap_or(d.pwm_channel),
            counter_device: self.counter_device.unwrap_or(d.counter_device),
            counter_count: self.counter_count.unwrap_or(d.counter_count),
            scale_um_per_count: self.scale_um_per_count.unwrap_or(d.scale_um_per_count),
            sign: self.sign.unwrap_or(d.sign),
            offset_um: self.offset_um.unwrap_or(d.offset_um),
            absolute: self.absolute.unwrap_or(d.absolute),
        }
    }
}

fn x_axis<'de, D: serde::Deserializer<'de>>(d: D) -> Result<DeviceAxisConfig, D::Error> {
    Ok(DeviceAxisTable::deserialize(d)?.over(DeviceAxisConfig::default_for(0)))
}

fn y_axis<'de, D: serde::Deserializer<'de>>(d: D) -> Result<DeviceAxisConfig, D::Error> {
    Ok(DeviceAxisTable::deserialize(d)?.over(DeviceAxisConfig::default_for(1)))
}

impl Default for DeviceConfig {
    fn default() -> Self {
        DeviceConfig {
            root: PathBuf::from("/"),
            pwm_class_dir: PathBuf::from("sys/class/pwm"),
            counter_dir: PathBuf::from("sys/bus/counter/devices"),
            pwm_period_ns: 10_000,
            safe_duty: 0.5,
            export_timeout_ms: 1000,
            x: DeviceAxisConfig::default_for(0),
            y: DeviceAxisConfig::default_for(1),
        }
    }
}

impl DeviceConfig {
    /// The axes' configurations, X then Y.
    pub fn axes(&self) -> [&DeviceAxisConfig; 2] {
        [&self.x, &self.y]
    }

    /// The directory of `pwmchipN`.
    pub fn pwm_chip_dir(&self, chip: u32) -> PathBuf {
        self.root
            .join(&self.pwm_class_dir)
            .join(format!("pwmchip{chip}"))
    }

    /// The `count` file of an axis.
    pub fn count_path(&self, axis: &DeviceAxisConfig) -> PathBuf {
        self.root
            .join(&self.counter_dir)
            .join(format!("counter{}", axis.counter_device))
            .join(format!("count{}", axis.counter_count))
            .join("count")
    }

    /// Checks the values (not the files).
    pub fn validate(&self) -> Result<(), PlantError> {
        let setup = |axis, what: String| Err(PlantError::new(PlantErrorKind::Setup, axis, what));
        if self.pwm_period_ns == 0 {
            return setup(None, "pwm_period_ns must be > 0".into());
        }
        if !(self.safe_duty.is_finite() && (0.0..=1.0).contains(&self.safe_duty)) {
            return setup(None, "safe_duty must be in [0, 1]".into());
        }
        for (i, a) in self.axes().iter().enumerate() {
            if !(a.scale_um_per_count.is_finite() && a.scale_um_per_count > 0.0) {
                return setup(Some(i), "scale_um_per_count must be finite and > 0".into());
            }
            if a.sign != 1 && a.sign != -1 {
                return setup(Some(i), format!("sign must be 1 or -1, got {}", a.sign));
            }
            if !a.offset_um.is_finite() {
                return setup(Some(i), "offset_um must be finite".into());
            }
        }
        if (self.x.pwm_chip, self.x.pwm_channel) == (self.y.pwm_chip, self.y.pwm_channel) {
            return setup(None, "x and y use the same PWM channel".into());
        }
        if (self.x.counter_device, self.x.counter_count)
            == (self.y.counter_device, self.y.counter_count)
        {
            return setup(None, "x and y use the same counter count".into());
        }
        Ok(())
    }
}

/// Longest decimal we write or read: a u64 or i64 with sign and newline fits in 24 bytes.
const NUMBER_BUF: usize = 24;

/// Formats `value` as `"<decimal>\n"` into `buf`; returns the used length.
fn format_u64(value: u64, buf: &mut [u8; NUMBER_BUF]) -> usize {
    let mut digits = [0u8; 20];
    let mut n = value;
    let mut len = 0;
    loop {
        digits[len] = b'0' + (n % 10) as u8;
        n /= 10;
        len += 1;
        if n == 0 {
            break;
        }
    }
    for i in 0..len {
        buf[i] = digits[len - 1 - i];
    }
    buf[len] = b'\n';
    len + 1
}

/// Parses a sysfs integer: optional whitespace, optional `-`, decimal digits, optional
/// whitespace. Values above `i64::MAX` (an unsigned counter that wrapped) wrap to negative.
fn parse_count(bytes: &[u8]) -> Option<i64> {
    let mut s = bytes;
    while let [first, rest @ ..] = s {
        if first.is_ascii_whitespace() {
            s = rest;
        } else {
            break;
        }
    }
    while let [rest @ .., last] = s {
        if last.is_ascii_whitespace() || *last == 0 {
            s = rest;
        } else {
            break;
        }
    }
    let (negative, digits) = match s {
        [b'-', rest @ ..] => (true, rest),
        _ => (false, s),
    };
    if digits.is_empty() || digits.len() > 20 {
        return None;
    }
    let mut v: u64 = 0;
    for &c in digits {
        if !c.is_ascii_digit() {
            return None;
        }
        v = v.checked_mul(10)?.checked_add(u64::from(c - b'0'))?;
    }
    if negative {
        if v > i64::MAX as u64 + 1 {
            return None;
        }
        Some((v as i64).wrapping_neg())
    } else {
        Some(v as i64)
    }
}

fn setup_error(axis: Option<usize>, what: &str, path: &Path, e: std::io::Error) -> PlantError {
    PlantError::new(
        PlantErrorKind::Setup,
        axis,
        format!("{what} {}: {e}", path.display()),
    )
}

/// Writes `"<value>\n"` to a sysfs attribute by opening it (setup only, not per tick).
fn write_attribute(path: &Path, value: u64, axis: usize) -> Result<(), PlantError> {
    let mut f = OpenOptions::new()
        .write(true)
        .open(path)
        .map_err(|e| setup_error(Some(axis), "cannot open for writing", path, e))?;
    let mut buf = [0u8; NUMBER_BUF];
    let n = format_u64(value, &mut buf);
    f.write_all(&buf[..n])
        .map_err(|e| setup_error(Some(axis), "cannot write", path, e))
}

/// One axis's open files.
#[derive(Debug)]
struct DeviceAxis {
    duty_file: File,
    duty_path: PathBuf,
    count_file: File,
    count_path: PathBuf,
    scale_um_per_count: f64,
    sign: f64,
    offset_um: f64,
    /// The sensor is absolute (no referencing needed).
    absolute: bool,
    messages: TickMessages,
}

/// The tick path's error messages, naming the axis's files. Built once at open and kept for
/// the life of the process (a plant is opened once per daemon run), so that a failing tick
/// allocates nothing.
#[derive(Debug, Clone, Copy)]
struct TickMessages {
    write: &'static str,
    read: &'static str,
    unreadable: &'static str,
}

impl TickMessages {
    fn new(duty_path: &Path, count_path: &Path) -> TickMessages {
        let keep = |s: String| -> &'static str { Box::leak(s.into_boxed_str()) };
        TickMessages {
            write: keep(format!("cannot write {}", duty_path.display())),
            read: keep(format!("cannot read {}", count_path.display())),
            unreadable: keep(format!(
                "unreadable count in {} (not an integer)",
                count_path.display()
            )),
        }
    }
}

/// A failed tick-path access, without allocation.
#[derive(Debug)]
enum AxisFault {
    /// Writing the duty failed.
    Write(std::io::Error),
    /// Fewer bytes than the number were written.
    ShortWrite { written: usize, len: usize },
    /// Reading the count failed.
    Read(std::io::Error),
    /// The count file did not hold an integer (its first line, up to the buffer's length).
    Unreadable {
        bytes: [u8; NUMBER_BUF + 8],
        len: usize,
    },
}

/// The real stage: PWM sysfs out, counter sysfs in. See the [module docs](self).
#[derive(Debug)]
pub struct DevicePlant {
    axes: [DeviceAxis; 2],
    period_ns: u64,
    safe_duty: f64,
}

impl DevicePlant {
    /// Opens (and exports, if needed) both axes' PWM channels and counters, sets the period,
    /// writes the safe duty and enables the outputs.
    pub fn open(cfg: &DeviceConfig) -> Result<DevicePlant, PlantError> {
        cfg.validate()?;
        let timeout = Duration::from_millis(cfg.export_timeout_ms);
        let safe_ns = duty_to_ns(cfg.safe_duty, cfg.pwm_period_ns);
        let mut axes = Vec::with_capacity(2);
        for (i, a) in cfg.axes().into_iter().enumerate() {
            let chip = cfg.pwm_chip_dir(a.pwm_chip);
            if !chip.is_dir() {
                return Err(PlantError::new(
                    PlantErrorKind::Setup,
                    Some(i),
                    format!("PWM chip directory {} does not exist", chip.display()),
                ));
            }
            let channel = chip.join(format!("pwm{}", a.pwm_channel));
            let duty_path = channel.join("duty_cycle");
            if !channel.is_dir() {
                let export = chip.join("export");
                write_attribute(&export, u64::from(a.pwm_channel), i)?;
                let start = Instant::now();
                // Bounded wait for the kernel (and udev's permissions) after the export.
                while !duty_path.exists() {
                    if start.elapsed() >= timeout {
                        return Err(PlantError::new(
                            PlantErrorKind::Setup,
                            Some(i),
                            format!(
                                "exported channel {} via {} but {} did not appear within {} ms",
                                a.pwm_channel,
                                export.display(),
                                duty_path.display(),
                                cfg.export_timeout_ms
                            ),
                        ));
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
            }
            // duty_cycle may not exceed the period: zero it before changing the period.
            write_attribute(&duty_path, 0, i)?;
            write_attribute(&channel.join("period"), cfg.pwm_period_ns, i)?;
            let duty_file = OpenOptions::new()
                .write(true)
                .open(&duty_path)
                .map_err(|e| setup_error(Some(i), "cannot open for writing", &duty_path, e))?;
            let count_path = cfg.count_path(a);
            let count_file = File::open(&count_path)
                .map_err(|e| setup_error(Some(i), "cannot open encoder count", &count_path, e))?;
            let axis = DeviceAxis {
                messages: TickMessages::new(&duty_path, &count_path),
                duty_file,
                duty_path,
                count_file,
                count_path,
                scale_um_per_count: a.scale_um_per_count,
                sign: f64::from(a.sign),
                offset_um: a.offset_um,
                absolute: a.absolute,
            };
            axis.try_write_ns(safe_ns)
                .map_err(|f| axis.setup_error(&f, i))?;
            write_attribute(&channel.join("enable"), 1, i)?;
            // A first read proves the count is readable before the loop relies on it.
            axis.try_read_um().map_err(|f| axis.setup_error(&f, i))?;
            axes.push(axis);
        }
        let [x, y]: [DeviceAxis; 2] = axes
            .try_into()
            .map_err(|_| PlantError::new(PlantErrorKind::Setup, None, "two axes expected"))?;
        Ok(DevicePlant {
            axes: [x, y],
            period_ns: cfg.pwm_period_ns,
            safe_duty: cfg.safe_duty,
        })
    }

    /// The PWM period, ns.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }
}

/// Duty (0..1) → `duty_cycle` ns, rounded.
fn duty_to_ns(duty: f64, period_ns: u64) -> u64 {
    ((duty * period_ns as f64).round() as u64).min(period_ns)
}

impl DeviceAxis {
    #[inline]
    fn try_write_ns(&self, ns: u64) -> Result<(), AxisFault> {
        let mut buf = [0u8; NUMBER_BUF];
        let n = format_u64(ns, &mut buf);
        match self.duty_file.write_at(&buf[..n], 0) {
            Ok(written) if written == n => Ok(()),
            Ok(written) => Err(AxisFault::ShortWrite { written, len: n }),
            Err(e) => Err(AxisFault::Write(e)),
        }
    }

    #[inline]
    fn try_read_um(&self) -> Result<f64, AxisFault> {
        let mut buf = [0u8; NUMBER_BUF + 8];
        let n = self
            .count_file
            .read_at(&mut buf, 0)
            .map_err(AxisFault::Read)?;
        // The value is the first line (a plain file may hold stale bytes after it).
        let line_len = buf[..n].iter().position(|&c| c == b'\n').unwrap_or(n);
        match parse_count(&buf[..line_len]) {
            Some(count) => Ok(self.sign * count as f64 * self.scale_um_per_count + self.offset_um),
            None => Err(AxisFault::Unreadable {
                bytes: buf,
                len: line_len,
            }),
        }
    }

    /// The tick path's error for `fault` (no allocation).
    fn tick_error(&self, fault: &AxisFault, axis: usize) -> PlantError {
        let (kind, detail) = match fault {
            AxisFault::Write(_) | AxisFault::ShortWrite { .. } => {
                (PlantErrorKind::Write, self.messages.write)
            }
            AxisFault::Read(_) => (PlantErrorKind::Read, self.messages.read),
            AxisFault::Unreadable { .. } => (PlantErrorKind::Read, self.messages.unreadable),
        };
        PlantError::new(kind, Some(axis), detail)
    }

    /// The setup error for `fault` at open, with the reason in full.
    fn setup_error(&self, fault: &AxisFault, axis: usize) -> PlantError {
        let detail = match fault {
            AxisFault::Write(e) => format!("cannot write {}: {e}", self.duty_path.display()),
            AxisFault::ShortWrite { written, len } => format!(
                "short write to {}: {written} of {len} bytes",
                self.duty_path.display()
            ),
            AxisFault::Read(e) => format!("cannot read {}: {e}", self.count_path.display()),
            AxisFault::Unreadable { bytes, len } => format!(
                "unreadable count in {}: {:?}",
                self.count_path.display(),
                String::from_utf8_lossy(&bytes[..*len])
            ),
        };
        PlantError::new(PlantErrorKind::Setup, Some(axis), detail)
    }

    #[inline]
    fn write_ns(&self, ns: u64, axis: usize) -> Result<(), PlantError> {
        self.try_write_ns(ns).map_err(|f| self.tick_error(&f, axis))
    }

    #[inline]
    fn read_um(&self, axis: usize) -> Result<f64, PlantError> {
        self.try_read_um().map_err(|f| self.tick_error(&f, axis))
    }
}

impl Plant for DevicePlant {
    fn read_positions(&mut self) -> Result<Axes<f64>, PlantError> {
        Ok([self.axes[0].read_um(0)?, self.axes[1].read_um(1)?])
    }

    fn write_duties(&mut self, duty: Axes<f64>) -> Result<(), PlantError> {
        for (axis, d) in duty.iter().enumerate() {
            if !(d.is_finite() && (0.0..=1.0).contains(d)) {
                return Err(PlantError::new(
                    PlantErrorKind::OutOfRange,
                    Some(axis),
                    "duty is not a finite value in [0, 1]",
                ));
            }
        }
        for (axis, d) in duty.iter().enumerate() {
            self.axes[axis].write_ns(duty_to_ns(*d, self.period_ns), axis)?;
        }
        Ok(())
    }

    fn safe_state(&mut self) -> Result<(), PlantError> {
        // Every axis, even after one failed: a failing X must not leave Y at its last duty.
        let ns = duty_to_ns(self.safe_duty, self.period_ns);
        let mut first_error = None;
        for (axis, a) in self.axes.iter().enumerate() {
            if let Err(e) = a.write_ns(ns, axis) {
                first_error.get_or_insert(e);
            }
        }
        first_error.map_or(Ok(()), Err)
    }

    fn facts(&self) -> PlantFacts {
        PlantFacts {
            safe_duty: [self.safe_duty; 2],
            resolution_um: self.axes[0]
                .scale_um_per_count
                .abs()
                .max(self.axes[1].scale_um_per_count.abs()),
        }
    }

    fn name(&self) -> &'static str {
        "device"
    }

    fn needs_reference(&self) -> Axes<bool> {
        [!self.axes[0].absolute, !self.axes[1].absolute]
    }
}

impl Drop for DevicePlant {
    fn drop(&mut self) {
        // Best effort: nobody is left to report an error to.
        let _ = self.safe_state();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_and_parses_numbers() {
        let mut buf = [0u8; NUMBER_BUF];
        for v in [0u64, 7, 10, 5000, 10_000, u64::MAX] {
            let n = format_u64(v, &mut buf);
            assert_eq!(std::str::from_utf8(&buf[..n]).unwrap(), format!("{v}\n"));
        }
        assert_eq!(parse_count(b"123\n"), Some(123));
        assert_eq!(parse_count(b"  -45 "), Some(-45));
        assert_eq!(parse_count(b"18446744073709551615"), Some(-1));
        assert_eq!(parse_count(b"-9223372036854775808"), Some(i64::MIN));
        assert_eq!(parse_count(b""), None);
        assert_eq!(parse_count(b"12a"), None);
        assert_eq!(parse_count(b"-"), None);
        assert_eq!(parse_count(b"99999999999999999999999"), None);
    }

    #[test]
    fn an_axis_table_overrides_only_what_it_names() {
        let c: DeviceConfig = toml::from_str("[y]\nabsolute = true\n[x]\nsign = -1\n").unwrap();
        let d = DeviceConfig::default();
        assert_eq!(
            c.y,
            DeviceAxisConfig {
                absolute: true,
                ..d.y.clone()
            }
        );
        assert_eq!(
            c.x,
            DeviceAxisConfig {
                sign: -1,
                ..d.x.clone()
            }
        );
        assert_eq!((c.y.pwm_channel, c.y.counter_count), (1, 1));
        let e = toml::from_str::<DeviceConfig>("[y]\nabsolut = true\n").unwrap_err();
        assert!(e.to_string().contains("absolut"), "{e}");
    }

    #[test]
    fn duty_to_ns_rounds_and_clamps() {
        assert_eq!(duty_to_ns(0.5, 10_000), 5000);
        assert_eq!(duty_to_ns(1.0, 10_000), 10_000);
        assert_eq!(duty_to_ns(0.00004, 10_000), 0);
        assert_eq!(duty_to_ns(0.12345, 10_000), 1235);
    }

    /// A device backend on a fake sysfs tree in `dir` (two exported channels, counts 0).
    fn fake_device(dir: &Path) -> DevicePlant {
        let chip = dir.join("sys/class/pwm/pwmchip0");
        for m in 0..2 {
            let ch = chip.join(format!("pwm{m}"));
            std::fs::create_dir_all(&ch).unwrap();
            for name in ["period", "duty_cycle", "enable"] {
                std::fs::write(ch.join(name), "0\n").unwrap();
            }
            let count = dir.join(format!("sys/bus/counter/devices/counter0/count{m}"));
            std::fs::create_dir_all(&count).unwrap();
            std::fs::write(count.join("count"), "0\n").unwrap();
        }
        DevicePlant::open(&DeviceConfig {
            root: dir.to_path_buf(),
            y: DeviceAxisConfig {
                pwm_channel: 1,
                counter_count: 1,
                ..DeviceAxisConfig::default()
            },
            ..DeviceConfig::default()
        })
        .unwrap()
    }

    fn duty_ns(dir: &Path, m: u32) -> u64 {
        let p = dir.join(format!("sys/class/pwm/pwmchip0/pwm{m}/duty_cycle"));
        let text = std::fs::read_to_string(p).unwrap();
        text.lines().next().unwrap().trim().parse().unwrap()
    }

    /// A duty write failing in the tick (here: axis 1's file behaves like a full device, as
    /// a sysfs write refused by the driver would) is an error naming the axis and the file,
    /// after axis 0 was written; `safe_state` reports the failure too; dropping the plant
    /// does not panic.
    #[test]
    fn a_failing_duty_write_is_an_error_for_its_axis() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = fake_device(dir.path());
        let period = p.period_ns();
        p.write_duties([0.25, 0.75]).unwrap();
        assert_eq!(duty_ns(dir.path(), 1), duty_to_ns(0.75, period));
        p.axes[1].duty_file = OpenOptions::new().write(true).open("/dev/full").unwrap();
        let e = p.write_duties([0.3, 0.6]).unwrap_err();
        assert_eq!((e.kind(), e.axis), (PlantErrorKind::Write, Some(1)), "{e}");
        assert!(e.detail.contains("pwm1/duty_cycle"), "{e}");
        assert_eq!(
            duty_ns(dir.path(), 0),
            duty_to_ns(0.3, period),
            "axis 0 written"
        );
        assert_eq!(
            duty_ns(dir.path(), 1),
            duty_to_ns(0.75, period),
            "axis 1 unchanged"
        );
        let e = p.safe_state().unwrap_err();
        assert_eq!((e.kind(), e.axis), (PlantErrorKind::Write, Some(1)), "{e}");
        assert_eq!(duty_ns(dir.path(), 0), duty_to_ns(p.safe_duty, period));
        drop(p);
    }

    /// Regression: `safe_state` stopped at the first axis that failed, so a failing X left
    /// Y at its last (possibly full) duty.
    #[test]
    fn safe_state_still_writes_the_other_axis_when_one_fails() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = fake_device(dir.path());
        let period = p.period_ns();
        p.write_duties([0.2, 0.9]).unwrap();
        p.axes[0].duty_file = OpenOptions::new().write(true).open("/dev/full").unwrap();
        let e = p.safe_state().unwrap_err();
        assert_eq!((e.kind(), e.axis), (PlantErrorKind::Write, Some(0)), "{e}");
        assert_eq!(duty_ns(dir.path(), 1), duty_to_ns(p.safe_duty, period));
    }
}
