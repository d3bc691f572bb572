//! `Newest<T>`: the newest value handed from one thread to another, a ring of one. A callback
//! puts (replacing whatever waits), the node's loop takes between two steps. Lock-free
//! (arc-swap): neither side ever waits on the other.

use arc_swap::ArcSwapOption;
use std::sync::Arc;

pub struct Newest<T> {
    slot: ArcSwapOption<T>,
}

impl<T> Default for Newest<T> {
    fn default() -> Self {
        Newest { slot: ArcSwapOption::empty() }
    }
}

impl<T> Newest<T> {
    /// Replaces whatever waits.
    pub fn put(&self, v: T) {
        self.slot.store(Some(Arc::new(v)));
    }

    /// Replaces what waits only when `v` is newer than it (`newer(v, waiting)`), atomically.
    pub fn put_if(&self, v: T, newer: impl Fn(&T, &T) -> bool) {
        let v = Arc::new(v);
        self.slot.rcu(|cur| match cur {
            Some(c) if !newer(&v, c) => Some(c.clone()),
            _ => Some(v.clone()),
        });
    }

    /// Takes what waits, leaving the slot empty.
    pub fn take(&self) -> Option<T> {
        let a = self.slot.swap(None)?;
        // Usually nothing else holds the value: `get` hands out clones of the Arc, and a slot
        // read with `get` is never taken from (the learner's queryable reads, the loops take).
        match Arc::try_unwrap(a) {
            Ok(v) => Some(v),
            Err(a) => {
                // A `put_if` was comparing against it at that moment: give it back unless a
                // value came meanwhile (that one is newer), and let the caller try next time.
                self.slot.rcu(|cur| cur.clone().or_else(|| Some(a.clone())));
                None
            }
        }
    }

    /// The value waiting, shared (it stays in the slot).
    pub fn get(&self) -> Option<Arc<T>> {
        self.slot.load_full()
    }

    /// Whether nothing waits.
    pub fn is_empty(&self) -> bool {
        self.slot.load().is_none()
    }

    /// Puts a value already shared.
    pub fn put_shared(&self, v: Arc<T>) {
        self.slot.store(Some(v));
    }
}

#[cfg(test)]
mod tests {
    use super::Newest;

    #[test]
    fn the_newest_wins_and_a_take_empties_the_slot() {
        let n = Newest::default();
        assert_eq!(n.take(), None);
        n.put(1);
        n.put(2);
        assert_eq!(n.take(), Some(2));
        assert_eq!(n.take(), None);
        // Versions only move forward with put_if.
        n.put_if(5, |a, b| a > b);
        n.put_if(3, |a, b| a > b);
        assert_eq!(*n.get().unwrap(), 5);
        n.put_if(7, |a, b| a > b);
        assert_eq!(n.take(), Some(7));
    }

    #[test]
    fn threads_hand_over_without_losing_the_last_value() {
        let n = std::sync::Arc::new(Newest::default());
        let w = n.clone();
        let h = std::thread::spawn(move || (0..10_000u32).for_each(|i| w.put_if(i, |a, b| a > b)));
        let mut last = 0;
        while !h.is_finished() {
            if let Some(v) = n.take() {
                assert!(v >= last, "{v} after {last}");
                last = v;
            }
        }
        h.join().unwrap();
        if let Some(v) = n.take() {
            last = v;
        }
        assert_eq!(last, 9_999);
    }
}
