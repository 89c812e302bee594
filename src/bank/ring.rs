//! One procedure bank (one polarity of one memory layer): a fixed-capacity FIFO ring of
//! composite procedures stored as tuples of unit indices, with exact-duplicate suppression.
//! All storage is allocated when the ring is made; inserting never allocates.

/// Entry number n (counting every entry ever stored) lives in slot n mod capacity, so the
/// slot a new entry overwrites is always the oldest one: FIFO eviction in O(1), and the
/// whole ring state is `next` plus the slots' contents (which is what the bank file keeps).
#[derive(Debug, Clone)]
pub(crate) struct Ring {
    chunks: usize,
    capacity: usize,
    /// capacity × chunks unit indices, slot-major; slots 0..len are occupied.
    codes: Box<[u8]>,
    /// 1/|entry| per slot, from the Gram table, so that a scan divides by nothing.
    inverse_norms: Box<[f32]>,
    /// How many entries were ever stored (the number of the next one).
    next: u64,
}

/// What `Ring::insert` did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Insert {
    /// The tuple was already in the ring; nothing changed.
    Duplicate,
    /// Stored in `slot` as entry number `order`; `evicted` if that slot held the oldest entry.
    Stored {
        slot: usize,
        order: u64,
        evicted: bool,
    },
}

impl Ring {
    pub(crate) fn new(chunks: usize, capacity: usize) -> Self {
        Self {
            chunks,
            capacity,
            codes: vec![0; chunks * capacity].into_boxed_slice(),
            inverse_norms: vec![0.0; capacity].into_boxed_slice(),
            next: 0,
        }
    }

    pub(crate) fn capacity(&self) -> usize {
        self.capacity
    }

    pub(crate) fn len(&self) -> usize {
        self.next.min(self.capacity as u64) as usize
    }

    /// The occupied slots' tuples, slot-major (len × chunks).
    pub(crate) fn codes(&self) -> &[u8] {
        &self.codes[..self.len() * self.chunks]
    }

    pub(crate) fn inverse_norms(&self) -> &[f32] {
        &self.inverse_norms[..self.len()]
    }

    pub(crate) fn entry(&self, slot: usize) -> &[u8] {
        &self.codes[slot * self.chunks..][..self.chunks]
    }

    /// The occupied slot of `tuple`, if it is stored (exact comparison of the indices).
    pub(crate) fn find(&self, tuple: &[u8]) -> Option<usize> {
        self.codes()
            .chunks_exact(self.chunks)
            .position(|e| e == tuple)
    }

    /// Stores `tuple` unless it is already there, evicting the oldest entry when full.
    pub(crate) fn insert(&mut self, tuple: &[u8], inverse_norm: f32) -> Insert {
        debug_assert_eq!(tuple.len(), self.chunks);
        if self.find(tuple).is_some() {
            return Insert::Duplicate;
        }
        let order = self.next;
        let slot = (order % self.capacity as u64) as usize;
        self.codes[slot * self.chunks..][..self.chunks].copy_from_slice(tuple);
        self.inverse_norms[slot] = inverse_norm;
        self.next += 1;
        Insert::Stored {
            slot,
            order,
            evicted: order >= self.capacity as u64,
        }
    }

    /// Puts back one slot read from a bank file (see `restore_next`).
    pub(crate) fn restore_slot(&mut self, slot: usize, tuple: &[u8], inverse_norm: f32) {
        self.codes[slot * self.chunks..][..self.chunks].copy_from_slice(tuple);
        self.inverse_norms[slot] = inverse_norm;
    }

    /// Sets the number of entries ever stored, after `restore_slot` of every occupied slot;
    /// the bank file has checked that those are exactly the slots of the last entries.
    pub(crate) fn restore_next(&mut self, next: u64) {
        self.next = next;
    }

    /// The occupied slots, oldest entry first.
    pub(crate) fn slots_oldest_first(&self) -> impl Iterator<Item = usize> + '_ {
        let len = self.len();
        let start = if len < self.capacity {
            0
        } else {
            (self.next % self.capacity as u64) as usize
        };
        (0..len).map(move |i| (start + i) % self.capacity)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fifo_eviction_and_duplicates() {
        let mut r = Ring::new(2, 3);
        assert_eq!(
            r.insert(&[1, 1], 1.0),
            Insert::Stored {
                slot: 0,
                order: 0,
                evicted: false
            }
        );
        assert_eq!(r.insert(&[1, 1], 1.0), Insert::Duplicate);
        r.insert(&[2, 2], 1.0);
        r.insert(&[3, 3], 1.0);
        assert_eq!(
            r.insert(&[4, 4], 1.0),
            Insert::Stored {
                slot: 0,
                order: 3,
                evicted: true
            }
        );
        assert_eq!(r.find(&[1, 1]), None);
        let oldest_first: Vec<&[u8]> = r.slots_oldest_first().map(|s| r.entry(s)).collect();
        assert_eq!(oldest_first, vec![&[2, 2][..], &[3, 3], &[4, 4]]);
    }
}
