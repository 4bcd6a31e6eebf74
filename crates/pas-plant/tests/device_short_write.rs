//! The device backend's tick on a short duty write: the kernel accepted only part of the
//! number. Caused for real with the file size limit (`RLIMIT_FSIZE`), which truncates a
//! regular file's write at the limit; it is process-wide, so this file holds this one test
//! (its own test process) and restores the limit before it asserts.
//!
//! Axis 0's number fits under the limit and is written; axis 1's does not: `write_duties`
//! is a `Write` error naming axis 1 and its file, and axis 0 keeps its new duty.

use pas_plant::device::{DeviceAxisConfig, DeviceConfig, DevicePlant};
use pas_plant::{Plant, PlantErrorKind};
use std::fs;
use std::path::Path;

/// First line of a file as a number (what a sysfs read would return).
fn read_value(path: &Path) -> u64 {
    let text = fs::read_to_string(path).unwrap();
    text.lines().next().unwrap().trim().parse().unwrap()
}

#[test]
fn a_short_duty_write_is_a_write_error_for_its_axis() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let chip = root.join("sys/class/pwm/pwmchip0");
    for m in 0..2 {
        let ch = chip.join(format!("pwm{m}"));
        fs::create_dir_all(&ch).unwrap();
        for name in ["period", "duty_cycle", "enable"] {
            fs::write(ch.join(name), "0\n").unwrap();
        }
        let count = root.join(format!("sys/bus/counter/devices/counter0/count{m}"));
        fs::create_dir_all(&count).unwrap();
        fs::write(count.join("count"), "0\n").unwrap();
    }
    let mut plant = DevicePlant::open(&DeviceConfig {
        root: root.to_path_buf(),
        y: DeviceAxisConfig {
            pwm_channel: 1,
            counter_count: 1,
            ..DeviceAxisConfig::default()
        },
        ..DeviceConfig::default()
    })
    .unwrap();
    assert_eq!(plant.period_ns(), 10_000, "the numbers below assume it");
    let duty = |m: u32| read_value(&chip.join(format!("pwm{m}/duty_cycle")));
    plant.write_duties([0.5, 0.5]).unwrap();
    assert_eq!((duty(0), duty(1)), (5000, 5000));

    // 4 bytes per file: "10\n" (axis 0, duty 0.001) fits, "6000\n" (axis 1) is cut to 4.
    // SAFETY: plain libc calls on this process; SIGXFSZ ignored so that the cut write
    // returns its count instead of killing the process.
    let result = unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
        let mut old = std::mem::zeroed::<libc::rlimit>();
        assert_eq!(libc::getrlimit(libc::RLIMIT_FSIZE, &mut old), 0);
        let limited = libc::rlimit {
            rlim_cur: 4,
            rlim_max: old.rlim_max,
        };
        assert_eq!(libc::setrlimit(libc::RLIMIT_FSIZE, &limited), 0);
        let result = plant.write_duties([0.001, 0.6]);
        assert_eq!(libc::setrlimit(libc::RLIMIT_FSIZE, &old), 0);
        result
    };
    let e = result.expect_err("a short write is an error");
    assert_eq!((e.kind(), e.axis), (PlantErrorKind::Write, Some(1)), "{e}");
    assert!(e.detail.contains("pwm1/duty_cycle"), "{e}");
    assert_eq!(duty(0), 10, "axis 0 was written");
    // With room again the next tick writes both.
    plant.write_duties([0.25, 0.75]).unwrap();
    assert_eq!((duty(0), duty(1)), (2500, 7500));
}
