//! A triple buffer: the control thread publishes its latest state snapshot every tick without
//! waiting; readers take the newest complete snapshot.
//!
//! Three slots: the writer owns one (`back`), the reader owns one (`front`), and the third
//! (`middle`) is exchanged through one atomic byte holding its index and a "fresh" bit. The
//! writer fills `back` and swaps it with `middle`; the reader, when `middle` is fresh, swaps it
//! with `front`. Neither side ever waits or sees a half-written value. Writing is a copy of
//! `T` and one atomic swap: no allocation, no lock.

use std::cell::UnsafeCell;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;

const INDEX_MASK: u8 = 0b11;
const FRESH: u8 = 0b100;

struct Shared<T> {
    slots: [UnsafeCell<T>; 3],
    middle: AtomicU8,
}

// SAFETY: each slot is owned by exactly one side at a time; ownership moves only through the
// `middle` swap with AcqRel ordering, which orders the slot accesses.
unsafe impl<T: Send> Sync for Shared<T> {}
unsafe impl<T: Send> Send for Shared<T> {}

/// The writing end (the control thread).
pub struct Writer<T> {
    shared: Arc<Shared<T>>,
    back: u8,
}

/// The reading end. One reader; share it behind a lock on the non-real-time side.
pub struct Reader<T> {
    shared: Arc<Shared<T>>,
    front: u8,
}

/// A new triple buffer whose three slots start as `initial`.
pub fn triple_buffer<T: Copy + Send>(initial: T) -> (Writer<T>, Reader<T>) {
    let shared = Arc::new(Shared {
        slots: [
            UnsafeCell::new(initial),
            UnsafeCell::new(initial),
            UnsafeCell::new(initial),
        ],
        middle: AtomicU8::new(1),
    });
    (
        Writer {
            shared: shared.clone(),
            back: 0,
        },
        Reader { shared, front: 2 },
    )
}

impl<T: Copy + Send> Writer<T> {
    /// Publishes `value` as the newest snapshot.
    pub fn publish(&mut self, value: T) {
        // SAFETY: `back` is owned by the writer.
        unsafe { *self.shared.slots[self.back as usize].get() = value };
        let old = self.shared.middle.swap(self.back | FRESH, Ordering::AcqRel);
        self.back = old & INDEX_MASK;
    }
}

impl<T: Copy + Send> Reader<T> {
    /// The newest published snapshot (the previous one again if nothing new was published).
    pub fn read(&mut self) -> T {
        if self.shared.middle.load(Ordering::Relaxed) & FRESH != 0 {
            let old = self.shared.middle.swap(self.front, Ordering::AcqRel);
            self.front = old & INDEX_MASK;
        }
        // SAFETY: `front` is owned by the reader.
        unsafe { *self.shared.slots[self.front as usize].get() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reader_sees_latest() {
        let (mut w, mut r) = triple_buffer(0u64);
        assert_eq!(r.read(), 0);
        w.publish(1);
        w.publish(2);
        assert_eq!(r.read(), 2);
        assert_eq!(r.read(), 2);
        w.publish(3);
        assert_eq!(r.read(), 3);
    }

    /// The writer publishes pairs (i, i); a torn read would show unequal halves.
    #[test]
    fn no_torn_reads_across_threads() {
        let (mut w, mut r) = triple_buffer([0u64; 8]);
        let t = std::thread::spawn(move || {
            for i in 1..=200_000u64 {
                w.publish([i; 8]);
            }
        });
        let mut last = 0;
        for _ in 0..200_000 {
            let v = r.read();
            assert!(v.iter().all(|&x| x == v[0]), "torn read {v:?}");
            assert!(v[0] >= last, "went back in time");
            last = v[0];
        }
        t.join().unwrap();
        assert_eq!(r.read()[0], 200_000);
    }
}
