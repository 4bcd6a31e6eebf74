//! The device backend against a fake sysfs tree in a temporary directory: the test writes
//! counts, the backend reads positions; the backend writes duties, the test reads them back
//! in ns. Also: export, missing paths, permissions, garbage counts.

use pas_plant::device::{DeviceAxisConfig, DeviceConfig, DevicePlant};
use pas_plant::{Plant, PlantErrorKind};
use std::fs;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

struct Tree {
    _dir: tempfile::TempDir,
    root: PathBuf,
}

impl Tree {
    fn chip(&self) -> PathBuf {
        self.root.join("sys/class/pwm/pwmchip0")
    }
    fn channel(&self, m: u32) -> PathBuf {
        self.chip().join(format!("pwm{m}"))
    }
    fn count(&self, m: u32) -> PathBuf {
        self.root
            .join(format!("sys/bus/counter/devices/counter0/count{m}/count"))
    }
    fn config(&self) -> DeviceConfig {
        DeviceConfig {
            root: self.root.clone(),
            export_timeout_ms: 2000,
            y: DeviceAxisConfig {
                pwm_channel: 1,
                counter_count: 1,
                sign: -1,
                offset_um: 30.0,
                ..DeviceAxisConfig::default()
            },
            ..DeviceConfig::default()
        }
    }
    fn set_count(&self, m: u32, text: &str) {
        fs::write(self.count(m), text).unwrap();
    }
}

/// First line of a file as a number (what a sysfs read would return).
fn read_value(path: &Path) -> u64 {
    let text = fs::read_to_string(path).unwrap();
    text.lines().next().unwrap().trim().parse().unwrap()
}

fn make_channel(chip: &Path, m: u32) {
    // Made aside and renamed into place, so the channel appears with its files at once (a
    // backend polling for `pwmM` could otherwise find it before `enable` exists).
    let tmp = chip.join(format!(".pwm{m}.new"));
    fs::create_dir_all(&tmp).unwrap();
    // A channel fresh from export: period 0, duty 0, disabled.
    for (name, value) in [("period", "0\n"), ("duty_cycle", "0\n"), ("enable", "0\n")] {
        fs::write(tmp.join(name), value).unwrap();
    }
    fs::rename(&tmp, chip.join(format!("pwm{m}"))).unwrap();
}

fn tree(exported: bool) -> Tree {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let t = Tree { _dir: dir, root };
    fs::create_dir_all(t.chip()).unwrap();
    fs::write(t.chip().join("export"), "").unwrap();
    fs::write(t.chip().join("npwm"), "2\n").unwrap();
    if exported {
        make_channel(&t.chip(), 0);
        make_channel(&t.chip(), 1);
    }
    for m in 0..2 {
        fs::create_dir_all(t.count(m).parent().unwrap()).unwrap();
        t.set_count(m, "0\n");
    }
    t
}

#[test]
fn reads_positions_from_counts_with_scale_sign_and_offset() {
    let t = tree(true);
    let mut p = DevicePlant::open(&t.config()).unwrap();
    assert_eq!(p.name(), "device");
    t.set_count(0, "1000\n");
    t.set_count(1, "200\n");
    let [x, y] = p.read_positions().unwrap();
    assert!((x - 61.0).abs() < 1e-9, "x {x}");
    assert!((y - (30.0 - 200.0 * 0.061)).abs() < 1e-9, "y {y}");
    // The files stay open and are re-read in place: a new count is seen on the next read.
    t.set_count(0, "-5\n");
    assert!((p.read_positions().unwrap()[0] + 0.305).abs() < 1e-9);
    // An unsigned counter that wrapped below zero.
    t.set_count(0, "18446744073709551614\n");
    assert!((p.read_positions().unwrap()[0] + 0.122).abs() < 1e-9);
}

#[test]
fn writes_duties_in_ns_and_sets_up_the_channel() {
    let t = tree(true);
    let mut p = DevicePlant::open(&t.config()).unwrap();
    for m in 0..2 {
        assert_eq!(read_value(&t.channel(m).join("period")), 10_000);
        assert_eq!(read_value(&t.channel(m).join("enable")), 1);
        assert_eq!(
            read_value(&t.channel(m).join("duty_cycle")),
            5000,
            "safe duty"
        );
    }
    p.write_duties([0.25, 0.7512]).unwrap();
    assert_eq!(read_value(&t.channel(0).join("duty_cycle")), 2500);
    assert_eq!(read_value(&t.channel(1).join("duty_cycle")), 7512);
    // A shorter number over a longer one.
    p.write_duties([0.001, 1.0]).unwrap();
    assert_eq!(read_value(&t.channel(0).join("duty_cycle")), 10);
    assert_eq!(read_value(&t.channel(1).join("duty_cycle")), 10_000);
    // Out of range: refused, nothing written on either axis.
    for bad in [[1.5, 0.5], [0.5, f64::NAN], [-0.1, 0.2]] {
        let e = p.write_duties(bad).unwrap_err();
        assert_eq!(e.kind(), PlantErrorKind::OutOfRange);
        assert_eq!(read_value(&t.channel(0).join("duty_cycle")), 10);
        assert_eq!(read_value(&t.channel(1).join("duty_cycle")), 10_000);
    }
    p.safe_state().unwrap();
    assert_eq!(read_value(&t.channel(0).join("duty_cycle")), 5000);
    p.write_duties([0.9, 0.9]).unwrap();
    drop(p);
    assert_eq!(
        read_value(&t.channel(1).join("duty_cycle")),
        5000,
        "drop leaves the safe duty"
    );
    assert_eq!(read_value(&t.channel(1).join("enable")), 1);
}

#[test]
fn exports_absent_channels() {
    let t = tree(false);
    let chip = t.chip();
    // Plays the kernel: creates pwmM when M is written to `export`.
    let kernel = std::thread::spawn(move || {
        let start = Instant::now();
        let mut made = [false; 2];
        while start.elapsed() < Duration::from_secs(5) && !(made[0] && made[1]) {
            let text = fs::read_to_string(chip.join("export")).unwrap_or_default();
            if let Some(Ok(m)) = text.lines().next().map(|l| l.trim().parse::<u32>()) {
                if m < 2 && !made[m as usize] {
                    make_channel(&chip, m);
                    made[m as usize] = true;
                }
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        made
    });
    let mut p = DevicePlant::open(&t.config()).unwrap();
    assert_eq!(kernel.join().unwrap(), [true, true]);
    p.write_duties([0.1, 0.2]).unwrap();
    assert_eq!(read_value(&t.channel(0).join("duty_cycle")), 1000);
    assert_eq!(read_value(&t.channel(1).join("duty_cycle")), 2000);
}

#[test]
fn an_export_that_never_appears_is_a_clear_error() {
    let t = tree(false);
    let cfg = DeviceConfig {
        export_timeout_ms: 30,
        ..t.config()
    };
    // Opened on a thread so that a backend ignoring its timeout fails the test (bounded
    // wait) instead of hanging it; the lower bound says it did wait (wall-clock lower bounds
    // hold on a loaded machine, upper ones do not).
    let (tx, rx) = std::sync::mpsc::channel();
    let start = Instant::now();
    std::thread::spawn(move || {
        let _ = tx.send(DevicePlant::open(&cfg).map(drop));
    });
    let e = rx
        .recv_timeout(Duration::from_secs(20))
        .expect("open gave up within 20 s")
        .unwrap_err();
    assert!(start.elapsed() >= Duration::from_millis(30));
    assert_eq!(e.kind(), PlantErrorKind::Setup);
    assert!(e.detail.contains("pwm0/duty_cycle"), "{e}");
    assert!(e.detail.contains("within 30 ms"), "{e}");
}

#[test]
fn missing_paths_are_clear_errors() {
    let t = tree(true);
    let cfg = DeviceConfig {
        x: DeviceAxisConfig {
            pwm_chip: 3,
            ..t.config().x
        },
        ..t.config()
    };
    let e = DevicePlant::open(&cfg).unwrap_err();
    assert_eq!(e.kind(), PlantErrorKind::Setup);
    assert!(e.detail.contains("pwmchip3"), "{e}");

    fs::remove_file(t.count(1)).unwrap();
    let e = DevicePlant::open(&t.config()).unwrap_err();
    assert_eq!(e.kind(), PlantErrorKind::Setup);
    assert_eq!(e.axis, Some(1));
    assert!(e.detail.contains("count1/count"), "{e}");
}

#[test]
fn an_unwritable_duty_file_is_a_clear_error() {
    use std::os::unix::fs::PermissionsExt;
    let t = tree(true);
    let duty = t.channel(0).join("duty_cycle");
    fs::set_permissions(&duty, fs::Permissions::from_mode(0o444)).unwrap();
    if fs::OpenOptions::new().write(true).open(&duty).is_ok() {
        // Privileged (root ignores file modes): make the attribute unopenable another way.
        fs::remove_file(&duty).unwrap();
        fs::create_dir(&duty).unwrap();
    }
    let e = DevicePlant::open(&t.config()).unwrap_err();
    assert_eq!(e.kind(), PlantErrorKind::Setup);
    assert!(e.detail.contains("pwm0/duty_cycle"), "{e}");
}

#[test]
fn a_garbage_count_is_a_read_error_naming_the_file() {
    let t = tree(true);
    let mut p = DevicePlant::open(&t.config()).unwrap();
    for garbage in ["", "abc\n", "12x\n", "\n"] {
        t.set_count(1, garbage);
        let e = p.read_positions().unwrap_err();
        assert_eq!(e.kind(), PlantErrorKind::Read);
        assert_eq!(e.axis, Some(1));
        assert!(e.detail.contains("count1/count"), "{e}");
    }
    t.set_count(1, "3\n");
    assert!(p.read_positions().is_ok());
    // Garbage at open is refused before the loop starts.
    t.set_count(0, "?\n");
    assert_eq!(
        DevicePlant::open(&t.config()).unwrap_err().kind(),
        PlantErrorKind::Setup
    );
}

#[test]
fn bad_values_in_the_config_are_refused() {
    let t = tree(true);
    for cfg in [
        DeviceConfig {
            pwm_period_ns: 0,
            ..t.config()
        },
        DeviceConfig {
            safe_duty: 1.5,
            ..t.config()
        },
        DeviceConfig {
            x: DeviceAxisConfig {
                sign: 2,
                ..t.config().x
            },
            ..t.config()
        },
        DeviceConfig {
            y: DeviceAxisConfig {
                scale_um_per_count: 0.0,
                ..t.config().y
            },
            ..t.config()
        },
        DeviceConfig {
            y: t.config().x,
            ..t.config()
        },
    ] {
        assert_eq!(
            DevicePlant::open(&cfg).unwrap_err().kind(),
            PlantErrorKind::Setup
        );
    }
    // The config round-trips through TOML-like serde and rejects unknown fields.
    let json = serde_json::to_string(&t.config()).unwrap();
    let back: DeviceConfig = serde_json::from_str(&json).unwrap();
    assert_eq!(back, t.config());
    assert!(serde_json::from_str::<DeviceConfig>(r#"{"rooot": "/"}"#).is_err());
}
