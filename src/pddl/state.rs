//! A state as a fixed-width bitset over the task's fact ids: cheap to copy, hash and
//! compare, which is what a search (planner/) and the simulator do most.

/// The facts that hold, one bit per fact id, in 64-bit words.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct State {
    words: Box<[u64]>,
}

/// How many words hold `facts` bits.
pub fn words_for(facts: usize) -> usize {
    facts.div_ceil(64)
}

impl State {
    /// The state where no fact holds, sized for `facts` facts.
    pub fn empty(facts: usize) -> Self {
        State {
            words: vec![0; words_for(facts)].into_boxed_slice(),
        }
    }

    /// Whether fact `f` holds. `f` must be a fact id of the task the state belongs to.
    #[inline]
    pub fn get(&self, f: u32) -> bool {
        self.words[(f / 64) as usize] >> (f % 64) & 1 == 1
    }

    #[inline]
    pub fn set(&mut self, f: u32) {
        self.words[(f / 64) as usize] |= 1 << (f % 64);
    }

    #[inline]
    pub fn clear(&mut self, f: u32) {
        self.words[(f / 64) as usize] &= !(1 << (f % 64));
    }

    /// The raw words (for hashing into a search's own tables).
    pub fn words(&self) -> &[u64] {
        &self.words
    }

    /// Overwrites `self` with `other` (same task) without allocating.
    #[inline]
    pub fn copy_from(&mut self, other: &State) {
        self.words.copy_from_slice(&other.words);
    }

    /// Overwrites `self` with raw `words` (from `words()` of a state of the same task),
    /// so that a search can keep states packed in its own arena.
    #[inline]
    pub fn copy_from_words(&mut self, words: &[u64]) {
        self.words.copy_from_slice(words);
    }

    /// The ids of the facts that hold, in increasing order.
    pub fn facts(&self) -> impl Iterator<Item = u32> + '_ {
        self.words.iter().enumerate().flat_map(|(i, &w)| {
            let mut w = w;
            std::iter::from_fn(move || {
                if w == 0 {
                    return None;
                }
                let b = w.trailing_zeros();
                w &= w - 1;
                Some(i as u32 * 64 + b)
            })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn set_get_clear_iterate() {
        let mut s = State::empty(130);
        assert_eq!(s.words().len(), 3);
        for f in [0, 63, 64, 129] {
            s.set(f);
        }
        assert!(s.get(63) && s.get(64) && !s.get(65));
        s.clear(63);
        assert_eq!(s.facts().collect::<Vec<_>>(), vec![0, 64, 129]);
    }
}
