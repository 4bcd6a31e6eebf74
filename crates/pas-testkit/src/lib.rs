//! Test support shared by the pas crates (a dev-dependency only, never shipped).
//!
//! [`CountingAlloc`] is the one counting global allocator of the no-allocation tests
//! (`crates/*/tests/no_alloc.rs`): a test binary installs it with
//!
//! ```ignore
//! #[global_allocator]
//! static GLOBAL: pas_testkit::CountingAlloc = pas_testkit::CountingAlloc;
//! ```
//!
//! and measures a closure with [`count`]. The counters are per thread: only allocations and
//! frees made by the measuring thread while it measures are counted, so test threads running
//! in parallel (or the harness's own threads) cannot add to another test's count.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// Allocations and frees seen by [`count`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counts {
    /// `alloc`, `alloc_zeroed` and `realloc` calls.
    pub allocs: u64,
    /// `dealloc` calls.
    pub frees: u64,
}

impl Counts {
    /// No allocation and no free.
    pub const ZERO: Counts = Counts {
        allocs: 0,
        frees: 0,
    };
}

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
    static FREES: Cell<u64> = const { Cell::new(0) };
}

/// Adds one to `counter` if this thread is measuring. `try_with`: thread-locals may be gone
/// while a thread shuts down (and the allocator is still called then).
fn note(counter: &'static std::thread::LocalKey<Cell<u64>>) {
    let _ = COUNTING.try_with(|c| {
        if c.get() {
            let _ = counter.try_with(|n| n.set(n.get() + 1));
        }
    });
}

/// The system allocator with per-thread counting; see the crate documentation.
pub struct CountingAlloc;

// SAFETY: every call is forwarded unchanged to `System`; counting touches only const-initialised
// thread-locals of `Cell`s, which never allocate.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(&ALLOCS);
        System.alloc(layout)
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(&ALLOCS);
        System.alloc_zeroed(layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(&ALLOCS);
        System.realloc(ptr, layout, new_size)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        note(&FREES);
        System.dealloc(ptr, layout)
    }
}

/// Runs `f` and returns its result with the allocations and frees it made on this thread.
/// Only meaningful in a binary whose global allocator is [`CountingAlloc`] (else the counts
/// are zero: check with a positive control, see [`assert_counts`]).
pub fn count<R>(f: impl FnOnce() -> R) -> (R, Counts) {
    ALLOCS.with(|n| n.set(0));
    FREES.with(|n| n.set(0));
    COUNTING.with(|c| c.set(true));
    let r = f();
    COUNTING.with(|c| c.set(false));
    let counts = Counts {
        allocs: ALLOCS.with(Cell::get),
        frees: FREES.with(Cell::get),
    };
    (r, counts)
}

/// The positive control every no-allocation test starts with: one boxed byte allocated and
/// freed on this thread counts exactly one of each (so a zero elsewhere means something —
/// the allocator is installed and counting).
pub fn assert_counts() {
    let ((), c) = count(|| drop(std::hint::black_box(Box::new(1u8))));
    assert_eq!(
        c,
        Counts {
            allocs: 1,
            frees: 1
        },
        "the counting allocator is not installed or does not count"
    );
}
