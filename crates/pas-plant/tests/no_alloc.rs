//! The tick path of both backends allocates nothing: a counting global allocator watches
//! `read_positions` + `write_duties` on the simulator and on the device backend (fake sysfs).

use pas_plant::device::{DeviceAxisConfig, DeviceConfig, DevicePlant};
use pas_plant::sim::{SimConfig, SimPlant};
use pas_plant::Plant;
use std::fs;

#[global_allocator]
static GLOBAL: pas_testkit::CountingAlloc = pas_testkit::CountingAlloc;

/// Allocations (and frees) made by `f` on this thread.
fn allocations(f: impl FnOnce()) -> u64 {
    let ((), c) = pas_testkit::count(f);
    c.allocs + c.frees
}

fn ticks(p: &mut impl Plant, n: usize) {
    for k in 0..n {
        let pos = p.read_positions().unwrap();
        let d = 0.5 + 0.45 * ((k as f64) * 0.001).sin(); // 1.6 Hz: within the encoder's speed
        p.write_duties([d, 1.0 - d]).unwrap();
        std::hint::black_box(pos);
    }
}

#[test]
fn simulator_ticks_do_not_allocate() {
    // The counter counts (so the zero below means something).
    pas_testkit::assert_counts();
    let mut p = SimPlant::new(&SimConfig::default(), 1e-4, 3);
    ticks(&mut p, 100); // warm up
    assert_eq!(allocations(|| ticks(&mut p, 20_000)), 0);
}

#[test]
fn device_ticks_do_not_allocate() {
    let dir = tempfile::tempdir().unwrap();
    let chip = dir.path().join("sys/class/pwm/pwmchip0");
    for m in 0..2 {
        let ch = chip.join(format!("pwm{m}"));
        fs::create_dir_all(&ch).unwrap();
        for name in ["period", "duty_cycle", "enable"] {
            fs::write(ch.join(name), "0\n").unwrap();
        }
        let count = dir
            .path()
            .join(format!("sys/bus/counter/devices/counter0/count{m}"));
        fs::create_dir_all(&count).unwrap();
        fs::write(count.join("count"), "123\n").unwrap();
    }
    let cfg = DeviceConfig {
        root: dir.path().to_path_buf(),
        y: DeviceAxisConfig {
            pwm_channel: 1,
            counter_count: 1,
            ..DeviceAxisConfig::default()
        },
        ..DeviceConfig::default()
    };
    let mut p = DevicePlant::open(&cfg).unwrap();
    ticks(&mut p, 10);
    assert_eq!(allocations(|| ticks(&mut p, 2_000)), 0);

    // Regression: a failing read built its message with `format!` on every tick of the
    // fault (the control loop keeps reading while the fault is latched).
    let count0 = dir
        .path()
        .join("sys/bus/counter/devices/counter0/count0/count");
    fs::write(&count0, "garbage\n").unwrap();
    let mut errors = 0;
    let n = allocations(|| {
        for _ in 0..100 {
            if let Err(e) = p.read_positions() {
                errors += 1;
                std::hint::black_box(e);
            }
        }
    });
    assert_eq!(errors, 100, "the unreadable count is an error");
    assert_eq!(n, 0, "a failing read allocated {n} times");
}
