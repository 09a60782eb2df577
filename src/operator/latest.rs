//! The newest value of something, handed from one thread to another without locks: the I/O side
//! publishes state samples and autopilot status, the control thread takes the newest each tick.
//!
//! A triple buffer: the writer owns one slot, the reader owns one, and the third sits in the
//! middle, exchanged by one atomic swap on each side. Neither side ever waits for the other, no
//! value is ever torn, and nothing allocates after [`channel`]. Older values that the reader never
//! took are simply overwritten: the control loop only ever wants the newest.
//!
//! The writer can also wake a parked reader thread (the state-triggered control loop sleeps in
//! `park_timeout` until a sample arrives or its deadline passes).

use std::cell::UnsafeCell;
use std::sync::atomic::{AtomicU8, AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};
use std::thread::Thread;

/// Bit set in the middle index when its slot holds a value the reader has not taken yet.
const FRESH: u8 = 0b100;
const INDEX: u8 = 0b011;

struct Shared<T> {
    slots: [UnsafeCell<T>; 3],
    /// Index of the middle slot, plus [`FRESH`].
    middle: AtomicU8,
    /// Values published so far (a counter, for "is there anything at all yet").
    published: AtomicUsize,
    /// The reader thread to unpark on publish, if it asked for that.
    wake: OnceLock<Thread>,
}

// SAFETY: each slot is accessed by exactly one side at a time: the writer only touches the slot
// whose index it holds in `back`, the reader only the one in `front`; the middle slot is touched by
// nobody until an atomic swap (AcqRel) hands it to one side, which orders the other side's writes
// before this side's reads.
unsafe impl<T: Copy + Send> Sync for Shared<T> {}
unsafe impl<T: Copy + Send> Send for Shared<T> {}

/// The publishing side (exactly one).
pub struct Writer<T> {
    shared: Arc<Shared<T>>,
    back: u8,
}

/// The consuming side (exactly one).
pub struct Reader<T> {
    shared: Arc<Shared<T>>,
    front: u8,
}

/// A triple buffer holding `initial` until the first publish.
pub fn channel<T: Copy + Send>(initial: T) -> (Writer<T>, Reader<T>) {
    let shared = Arc::new(Shared {
        slots: [
            UnsafeCell::new(initial),
            UnsafeCell::new(initial),
            UnsafeCell::new(initial),
        ],
        middle: AtomicU8::new(1),
        published: AtomicUsize::new(0),
        wake: OnceLock::new(),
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
    /// Make `value` the newest. Wait-free.
    pub fn publish(&mut self, value: T) {
        // SAFETY: `back` is owned by the writer alone (see `Shared`).
        unsafe { *self.shared.slots[self.back as usize].get() = value };
        let old = self.shared.middle.swap(self.back | FRESH, Ordering::AcqRel);
        self.back = old & INDEX;
        self.shared.published.fetch_add(1, Ordering::Release);
        if let Some(t) = self.shared.wake.get() {
            t.unpark();
        }
    }
}

impl<T: Copy + Send> Reader<T> {
    /// The newest value and whether it is new since the last call. Wait-free.
    pub fn latest(&mut self) -> (T, bool) {
        let fresh = self.shared.middle.load(Ordering::Acquire) & FRESH != 0;
        if fresh {
            let old = self.shared.middle.swap(self.front, Ordering::AcqRel);
            self.front = old & INDEX;
        }
        // SAFETY: `front` is owned by the reader alone.
        (
            unsafe { *self.shared.slots[self.front as usize].get() },
            fresh,
        )
    }

    /// A value is waiting that [`Self::latest`] has not returned yet.
    pub fn has_new(&self) -> bool {
        self.shared.middle.load(Ordering::Acquire) & FRESH != 0
    }

    /// Number of values published so far.
    pub fn published(&self) -> usize {
        self.shared.published.load(Ordering::Acquire)
    }

    /// Unpark the calling thread on every publish from now on (call from the reader's thread).
    pub fn wake_me(&self) {
        let _ = self.shared.wake.set(std::thread::current());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn newest_wins_and_freshness_is_reported_once() {
        let (mut w, mut r) = channel(0u64);
        assert_eq!(r.latest(), (0, false));
        w.publish(1);
        w.publish(2);
        assert!(r.has_new());
        assert_eq!(r.latest(), (2, true));
        assert_eq!(r.latest(), (2, false));
        w.publish(3);
        assert_eq!(r.latest(), (3, true));
        assert_eq!(r.published(), 3);
    }

    /// A value whose halves must always agree: a torn read would show different halves.
    #[derive(Clone, Copy)]
    struct Pair([u64; 16]);

    #[test]
    fn concurrent_reads_are_never_torn_and_never_go_back() {
        let (mut w, mut r) = channel(Pair([0; 16]));
        let n = 200_000u64;
        let writer = std::thread::spawn(move || {
            for i in 1..=n {
                w.publish(Pair([i; 16]));
            }
        });
        let mut last = 0;
        loop {
            let (v, _) = r.latest();
            assert!(v.0.iter().all(|&x| x == v.0[0]), "torn read");
            assert!(v.0[0] >= last, "went back from {last} to {}", v.0[0]);
            last = v.0[0];
            if last == n {
                break;
            }
        }
        writer.join().unwrap();
    }
}
