//! A fixed-capacity, lock-free single-producer single-consumer ring: how commands reach the
//! control thread and how samples, events and replies leave it.
//!
//! The buffer is allocated once in [`channel`]; [`Producer::push`] and [`Consumer::pop`] never
//! allocate, lock or make a system call, so the control thread may use either end. A full
//! ring refuses the push and hands the value back: the caller decides (the control thread
//! counts a dropped sample; it never waits).
//!
//! Memory ordering: the producer writes the slot, then publishes `tail` with `Release`; the
//! consumer reads `tail` with `Acquire` before reading the slot, and publishes `head` with
//! `Release` after moving the value out, which the producer reads with `Acquire` before reusing
//! the slot. Each index is written by one side only.

use std::cell::UnsafeCell;
use std::mem::MaybeUninit;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

struct Shared<T> {
    slots: Box<[UnsafeCell<MaybeUninit<T>>]>,
    /// Next slot to read; written by the consumer only. Counts up without wrapping into the
    /// slot range (indices are taken modulo the capacity).
    head: AtomicUsize,
    /// Next slot to write; written by the producer only.
    tail: AtomicUsize,
}

// SAFETY: a slot is accessed by the producer only while it is outside [head, tail) and by the
// consumer only while inside; the acquire/release pairs on head and tail order those accesses.
unsafe impl<T: Send> Sync for Shared<T> {}
unsafe impl<T: Send> Send for Shared<T> {}

impl<T> Drop for Shared<T> {
    fn drop(&mut self) {
        let head = *self.head.get_mut();
        let tail = *self.tail.get_mut();
        let cap = self.slots.len();
        for i in head..tail {
            // SAFETY: slots in [head, tail) hold initialized values nobody else can reach now.
            unsafe { (*self.slots[i % cap].get()).assume_init_drop() };
        }
    }
}

/// The writing end.
pub struct Producer<T> {
    shared: Arc<Shared<T>>,
    /// Cached copy of `head` to avoid touching the consumer's cache line on every push.
    head_cache: usize,
}

/// The reading end.
pub struct Consumer<T> {
    shared: Arc<Shared<T>>,
    /// Cached copy of `tail`.
    tail_cache: usize,
}

/// A new ring holding at most `capacity` values (at least 1).
pub fn channel<T: Send>(capacity: usize) -> (Producer<T>, Consumer<T>) {
    let capacity = capacity.max(1);
    let slots: Box<[UnsafeCell<MaybeUninit<T>>]> = (0..capacity)
        .map(|_| UnsafeCell::new(MaybeUninit::uninit()))
        .collect();
    let shared = Arc::new(Shared {
        slots,
        head: AtomicUsize::new(0),
        tail: AtomicUsize::new(0),
    });
    (
        Producer {
            shared: shared.clone(),
            head_cache: 0,
        },
        Consumer {
            shared,
            tail_cache: 0,
        },
    )
}

impl<T: Send> Producer<T> {
    /// Appends `value`, or gives it back if the ring is full.
    pub fn push(&mut self, value: T) -> Result<(), T> {
        let s = &*self.shared;
        let cap = s.slots.len();
        let tail = s.tail.load(Ordering::Relaxed);
        if tail - self.head_cache >= cap {
            self.head_cache = s.head.load(Ordering::Acquire);
            if tail - self.head_cache >= cap {
                return Err(value);
            }
        }
        // SAFETY: the slot at `tail` is outside [head, tail), so the consumer does not touch it.
        unsafe { (*s.slots[tail % cap].get()).write(value) };
        s.tail.store(tail + 1, Ordering::Release);
        Ok(())
    }

    /// Values currently in the ring (a snapshot).
    pub fn len(&self) -> usize {
        let s = &*self.shared;
        s.tail.load(Ordering::Relaxed) - s.head.load(Ordering::Acquire)
    }

    /// Whether the ring is empty (a snapshot).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Capacity.
    pub fn capacity(&self) -> usize {
        self.shared.slots.len()
    }
}

impl<T: Send> Consumer<T> {
    /// Takes the oldest value, if any.
    pub fn pop(&mut self) -> Option<T> {
        let s = &*self.shared;
        let cap = s.slots.len();
        let head = s.head.load(Ordering::Relaxed);
        if head == self.tail_cache {
            self.tail_cache = s.tail.load(Ordering::Acquire);
            if head == self.tail_cache {
                return None;
            }
        }
        // SAFETY: the slot at `head` is inside [head, tail): initialized, and the producer does
        // not touch it until `head` moves past it.
        let value = unsafe { (*s.slots[head % cap].get()).assume_init_read() };
        s.head.store(head + 1, Ordering::Release);
        Some(value)
    }

    /// Values currently in the ring (a snapshot).
    pub fn len(&self) -> usize {
        let s = &*self.shared;
        s.tail.load(Ordering::Acquire) - s.head.load(Ordering::Relaxed)
    }

    /// Whether the ring is empty (a snapshot).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fifo_and_full() {
        let (mut p, mut c) = channel::<u32>(3);
        assert!(c.pop().is_none());
        p.push(1).unwrap();
        p.push(2).unwrap();
        p.push(3).unwrap();
        assert_eq!(p.push(4), Err(4));
        assert_eq!(c.pop(), Some(1));
        p.push(4).unwrap();
        assert_eq!(
            (c.pop(), c.pop(), c.pop(), c.pop()),
            (Some(2), Some(3), Some(4), None)
        );
    }

    #[test]
    fn drops_what_is_left() {
        let v = Arc::new(());
        {
            let (mut p, _c) = channel(4);
            p.push(v.clone()).unwrap();
            p.push(v.clone()).unwrap();
            assert_eq!(Arc::strong_count(&v), 3);
        }
        assert_eq!(Arc::strong_count(&v), 1);
    }

    #[test]
    fn two_threads_see_every_value_in_order() {
        const N: u64 = 200_000;
        let (mut p, mut c) = channel::<u64>(64);
        let t = std::thread::spawn(move || {
            let mut i = 0;
            while i < N {
                if p.push(i).is_ok() {
                    i += 1;
                } else {
                    std::hint::spin_loop();
                }
            }
        });
        let mut expect = 0;
        let start = std::time::Instant::now();
        while expect < N {
            assert!(
                start.elapsed().as_secs() < 20,
                "consumer stalled at {expect}"
            );
            match c.pop() {
                Some(v) => {
                    assert_eq!(v, expect);
                    expect += 1;
                }
                None => std::thread::yield_now(),
            }
        }
        t.join().unwrap();
    }
}
