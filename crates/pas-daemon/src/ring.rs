//! A fixed-capacity, wait-free single-producer single-consumer ring: how commands reach the
//! control thread and how samples, events and replies leave it.
//!
//! A thin wrapper over the `rtrb` crate (a well-tested wait-free SPSC ring buffer): the
//! buffer is allocated once in [`channel`]; [`Producer::push`] and [`Consumer::pop`] never
//! allocate, lock or make a system call, so the control thread may use either end. A full
//! ring refuses the push and hands the value back: the caller decides (the control thread
//! counts a dropped sample; it never waits). The wrapper keeps the daemon's small API
//! (`push` gives the value back, `pop` is an `Option`) so the call sites read the same.

/// The writing end.
pub struct Producer<T>(rtrb::Producer<T>);

/// The reading end.
pub struct Consumer<T>(rtrb::Consumer<T>);

/// A new ring holding at most `capacity` values (at least 1).
pub fn channel<T: Send>(capacity: usize) -> (Producer<T>, Consumer<T>) {
    let (p, c) = rtrb::RingBuffer::new(capacity.max(1));
    (Producer(p), Consumer(c))
}

impl<T: Send> Producer<T> {
    /// Appends `value`, or gives it back if the ring is full.
    pub fn push(&mut self, value: T) -> Result<(), T> {
        self.0
            .push(value)
            .map_err(|rtrb::PushError::Full(value)| value)
    }

    /// Values currently in the ring (a snapshot).
    pub fn len(&self) -> usize {
        self.capacity() - self.0.slots()
    }

    /// Whether the ring is empty (a snapshot).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Capacity.
    pub fn capacity(&self) -> usize {
        self.0.buffer().capacity()
    }
}

impl<T: Send> Consumer<T> {
    /// Takes the oldest value, if any.
    pub fn pop(&mut self) -> Option<T> {
        self.0.pop().ok()
    }

    /// Values currently in the ring (a snapshot).
    pub fn len(&self) -> usize {
        self.0.slots()
    }

    /// Whether the ring is empty (a snapshot).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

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
    fn lengths_and_capacity() {
        let (mut p, mut c) = channel::<u8>(4);
        assert_eq!((p.len(), c.len(), p.capacity()), (0, 0, 4));
        assert!(p.is_empty() && c.is_empty());
        p.push(1).unwrap();
        p.push(2).unwrap();
        assert_eq!((p.len(), c.len()), (2, 2));
        c.pop();
        assert_eq!((p.len(), c.len()), (1, 1));
        let (p, _c) = channel::<u8>(0);
        assert_eq!(p.capacity(), 1, "a ring holds at least one value");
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
        const N: u64 = 50_000;
        let (mut p, mut c) = channel::<u64>(64);
        let t = std::thread::spawn(move || {
            let mut i = 0;
            while i < N {
                if p.push(i).is_ok() {
                    i += 1;
                } else {
                    // Yield, not spin: on a loaded 2-core host a spinning producer can keep
                    // the consumer off the CPU for whole scheduler slices.
                    std::thread::yield_now();
                }
            }
        });
        let mut expect = 0;
        // A hang guard only (this checks order, not speed): generous enough for a host
        // under a parallel build.
        let start = std::time::Instant::now();
        while expect < N {
            assert!(
                start.elapsed().as_secs() < 300,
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
