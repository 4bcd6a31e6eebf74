//! The counts of `pas_testkit::count` are per thread: allocations another thread makes while
//! this one measures are not counted here (a shared counter read before and after would count
//! them — the flake the no-allocation tests once had), and each thread's own are.

use pas_testkit::{count, CountingAlloc, Counts};
use std::sync::atomic::{AtomicU8, Ordering};
use std::time::{Duration, Instant};

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

/// Spins (bounded in time) until `flag` holds `want`; no allocation.
fn wait_for(flag: &AtomicU8, want: u8) {
    let deadline = Instant::now() + Duration::from_secs(20);
    while flag.load(Ordering::Acquire) != want {
        assert!(Instant::now() < deadline, "the other thread did not answer");
        std::hint::spin_loop();
    }
}

#[test]
fn the_positive_control_counts() {
    pas_testkit::assert_counts();
    let (v, c) = count(|| vec![0u8; 64]);
    assert_eq!(v.len(), 64);
    assert_eq!(
        c,
        Counts {
            allocs: 1,
            frees: 0
        }
    );
    let ((), c) = count(|| drop(v));
    assert_eq!(
        c,
        Counts {
            allocs: 0,
            frees: 1
        }
    );
}

#[test]
fn another_threads_allocations_are_not_counted() {
    static STEP: AtomicU8 = AtomicU8::new(0);
    let other = std::thread::spawn(|| {
        wait_for(&STEP, 1);
        // Measured on this thread too: its own allocations are all counted.
        let ((), mine) = count(|| {
            for i in 0..1000u32 {
                std::hint::black_box(Box::new(i));
            }
        });
        STEP.store(2, Ordering::Release);
        mine
    });
    let ((), here) = count(|| {
        STEP.store(1, Ordering::Release);
        wait_for(&STEP, 2);
    });
    let theirs = other.join().unwrap();
    assert_eq!(
        here,
        Counts::ZERO,
        "another thread's allocations were counted"
    );
    assert_eq!(
        theirs,
        Counts {
            allocs: 1000,
            frees: 1000
        }
    );
}
