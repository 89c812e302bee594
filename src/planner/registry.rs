//! The state registry: every state a search has generated, stored once, packed in one
//! arena of words and found again by a hash table of ids. Its capacity is the search's
//! memory bound: it refuses a new state past `max_states` instead of growing without limit.

use hashbrown::HashTable;

use crate::pddl::State;

/// A state's index in the registry (dense, in order of registration).
pub type StateId = u32;

/// The registry is full: the memory bound was reached.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Full;

pub struct StateRegistry {
    words: usize,
    arena: Vec<u64>,
    table: HashTable<StateId>,
    max_states: usize,
}

/// A fixed, seedless hash (FxHash's multiply-rotate), so that runs are reproducible.
#[inline]
fn hash(words: &[u64]) -> u64 {
    let mut h = 0u64;
    for &w in words {
        h = (h.rotate_left(5) ^ w).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
    h
}

impl StateRegistry {
    /// An empty registry for states of `words` words that holds at most `max_states`.
    pub fn new(words: usize, max_states: usize) -> Self {
        StateRegistry {
            words,
            arena: vec![],
            table: HashTable::new(),
            max_states,
        }
    }

    /// How many states are registered.
    pub fn len(&self) -> usize {
        self.table.len()
    }

    pub fn is_empty(&self) -> bool {
        self.table.is_empty()
    }

    fn words_of(&self, id: StateId) -> &[u64] {
        let s = id as usize * self.words;
        &self.arena[s..s + self.words]
    }

    /// The id of `s` and whether it is new; `Err(Full)` if it is new and the bound is hit.
    pub fn insert(&mut self, s: &State) -> Result<(StateId, bool), Full> {
        let w = s.words();
        let h = hash(w);
        let (words, arena) = (self.words, &self.arena);
        let eq = |&id: &StateId| {
            let o = id as usize * words;
            &arena[o..o + words] == w
        };
        if let Some(&id) = self.table.find(h, eq) {
            return Ok((id, false));
        }
        if self.table.len() >= self.max_states {
            return Err(Full);
        }
        let id = self.table.len() as StateId;
        self.arena.extend_from_slice(w);
        let (words, arena) = (self.words, &self.arena);
        self.table.insert_unique(h, id, |&i| {
            let o = i as usize * words;
            hash(&arena[o..o + words])
        });
        Ok((id, true))
    }

    /// Writes state `id` into `out` (a state of the same task), without allocating.
    pub fn load(&self, id: StateId, out: &mut State) {
        out.copy_from_words(self.words_of(id));
    }

    /// Bytes held by the arena and the table (the figure the memory bound limits).
    pub fn bytes(&self) -> usize {
        self.arena.capacity() * 8 + self.table.capacity() * (std::mem::size_of::<StateId>() + 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_states_again_and_respects_the_bound() {
        let mut r = StateRegistry::new(2, 2);
        let mut a = State::empty(100);
        a.set(3);
        let mut b = a.clone();
        b.set(99);
        assert_eq!(r.insert(&a), Ok((0, true)));
        assert_eq!(r.insert(&b), Ok((1, true)));
        assert_eq!(r.insert(&a), Ok((0, false)));
        let mut c = b.clone();
        c.clear(3);
        assert_eq!(r.insert(&c), Err(Full));
        let mut out = State::empty(100);
        r.load(1, &mut out);
        assert_eq!(out, b);
    }
}
