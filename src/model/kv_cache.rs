//! Key/value caches of fixed capacity, and frozen prefixes shared between them.
//!
//! A [`KvCache`] owns buffers for `capacity` positions, allocated once; decoding never
//! allocates. It may start from a [`Prefix`]: the keys and values of a token sequence
//! computed once (a domain's knowledge, or a task prompt) and shared read-only, through an
//! `Arc`, by every cache that continues it; this is how a domain prefix is reused across
//! requests and how the two contrastive branches share one prompt. Layout of every buffer:
//! `[layer][position][kv_dim]`.

use std::sync::Arc;

use super::llama::Config;

/// Keys and values of a token sequence, frozen and shared. It may continue a parent (a
/// task prompt shared by the branches continues its domain's prefix).
#[derive(Debug)]
pub struct Prefix {
    /// Every token, the parent's first.
    tokens: Vec<u32>,
    parent: Option<Arc<Prefix>>,
    kv_dim: usize,
    /// Positions per layer in `k` and `v`: the length when copied ([`KvCache::freeze`]),
    /// the capacity of the cache whose buffers it took ([`KvCache::share`]).
    stride: usize,
    /// The positions after the parent's.
    k: Vec<f32>,
    v: Vec<f32>,
    /// The same keys transposed, `[layer][kv_dim][positions]`, or empty: a long prefill
    /// after a domain's prefix reads 16 positions of one key element as one vector
    /// ([`KvCache::freeze_with_key_columns`]).
    kt: Vec<f32>,
}

impl Prefix {
    pub fn tokens(&self) -> &[u32] {
        &self.tokens
    }

    pub fn len(&self) -> usize {
        self.tokens.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tokens.is_empty()
    }

    fn parent_len(&self) -> usize {
        self.parent.as_ref().map_or(0, |p| p.len())
    }

    /// The keys and values at `layer` of the parent's positions (none without a parent;
    /// a parent has none of its own) and of this prefix's.
    fn layer(&self, layer: usize) -> [(&[f32], &[f32]); 2] {
        let at = layer * self.stride * self.kv_dim;
        let n = (self.len() - self.parent_len()) * self.kv_dim;
        let parent = self
            .parent
            .as_ref()
            .map_or((&[][..], &[][..]), |p| p.layer(layer)[1]);
        [parent, (&self.k[at..at + n], &self.v[at..at + n])]
    }

    /// [`Prefix::layer`]'s keys transposed, each with its stride (positions a column
    /// holds); `(&[], 0)` where none were kept.
    fn key_columns(&self, layer: usize) -> [(&[f32], usize); 2] {
        let parent = self
            .parent
            .as_ref()
            .map_or((&[][..], 0), |p| p.key_columns(layer)[1]);
        let n = self.len() - self.parent_len();
        let own = if self.kt.is_empty() {
            (&[][..], 0)
        } else {
            let at = layer * self.kv_dim * n;
            (&self.kt[at..at + self.kv_dim * n], n)
        };
        [parent, own]
    }
}

/// The cache of one sequence: an optional shared prefix, then `capacity` own positions.
#[derive(Debug)]
pub struct KvCache {
    layers: usize,
    kv_dim: usize,
    capacity: usize,
    prefix: Option<Arc<Prefix>>,
    /// Tokens of the own positions (the prefix keeps its own).
    tokens: Vec<u32>,
    k: Vec<f32>,
    v: Vec<f32>,
}

impl KvCache {
    /// An empty cache for `capacity` positions of a model with `cfg`.
    pub fn new(cfg: &Config, capacity: usize) -> Self {
        let kv_dim = cfg.kv_dim();
        let n = cfg.layers * capacity * kv_dim;
        Self {
            layers: cfg.layers,
            kv_dim,
            capacity,
            prefix: None,
            tokens: Vec::with_capacity(capacity),
            k: vec![0.0; n],
            v: vec![0.0; n],
        }
    }

    /// A cache that continues `prefix`, with room for `capacity` more positions.
    pub fn with_prefix(cfg: &Config, prefix: Arc<Prefix>, capacity: usize) -> Self {
        let mut c = Self::new(cfg, capacity);
        c.prefix = Some(prefix);
        c
    }

    /// Positions filled, prefix included.
    pub fn len(&self) -> usize {
        self.prefix_len() + self.tokens.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Own positions still free.
    pub fn remaining(&self) -> usize {
        self.capacity - self.tokens.len()
    }

    pub fn prefix(&self) -> Option<&Arc<Prefix>> {
        self.prefix.as_ref()
    }

    fn prefix_len(&self) -> usize {
        self.prefix.as_ref().map_or(0, |p| p.len())
    }

    /// Every token the cache holds, prefix first.
    pub fn tokens(&self) -> Vec<u32> {
        let mut t = self
            .prefix
            .as_ref()
            .map_or_else(Vec::new, |p| p.tokens.clone());
        t.extend_from_slice(&self.tokens);
        t
    }

    /// Drops the own positions and keeps the prefix, so that the buffers serve the next
    /// request.
    pub fn clear(&mut self) {
        self.tokens.clear();
    }

    /// Forgets the positions from `len` on (never the prefix's): the draft tokens that
    /// decoding rejected. Their slots are written again by the next forward pass.
    pub fn truncate(&mut self, len: usize) {
        let own = len.saturating_sub(self.prefix_len());
        self.tokens.truncate(own);
    }

    /// Drops everything and continues `prefix` (or nothing) from now on.
    pub fn reset(&mut self, prefix: Option<Arc<Prefix>>) {
        self.tokens.clear();
        self.prefix = prefix;
    }

    /// The keys and values computed so far, frozen into a prefix (with no parent) that
    /// other caches can share. Copies them once.
    pub fn freeze(&self) -> Arc<Prefix> {
        Arc::new(self.frozen())
    }

    fn frozen(&self) -> Prefix {
        let tokens = self.tokens();
        let len = tokens.len();
        let mut k = Vec::with_capacity(self.layers * len * self.kv_dim);
        let mut v = Vec::with_capacity(self.layers * len * self.kv_dim);
        for layer in 0..self.layers {
            for (ks, vs) in self.segments(layer, len) {
                k.extend_from_slice(ks);
                v.extend_from_slice(vs);
            }
        }
        Prefix {
            tokens,
            parent: None,
            kv_dim: self.kv_dim,
            stride: len,
            k,
            v,
            kt: Vec::new(),
        }
    }

    /// [`KvCache::freeze`], keeping the keys transposed too (as much memory again as the
    /// keys): for a domain's prefix, after which every task's prompt is prefilled, so that
    /// the CPU's grouped attention reads them without gathering (`model::llama`).
    pub fn freeze_with_key_columns(&self) -> Arc<Prefix> {
        let mut prefix = self.frozen();
        let (n, kvd) = (prefix.len(), self.kv_dim);
        if n == 0 {
            return Arc::new(prefix);
        }
        let mut kt = vec![0.0; prefix.k.len()];
        for (rows, cols) in prefix
            .k
            .chunks_exact(n * kvd)
            .zip(kt.chunks_exact_mut(n * kvd))
        {
            for (j, row) in rows.chunks_exact(kvd).enumerate() {
                for (c, &x) in row.iter().enumerate() {
                    cols[c * n + j] = x;
                }
            }
        }
        prefix.kt = kt;
        Arc::new(prefix)
    }

    /// The positions filled so far as a prefix for other caches, without copying keys and
    /// values: the prefix takes this cache's buffers (and continues its prefix), and the
    /// cache has no room until [`KvCache::reclaim`] gives them back. This is how the
    /// branches of a plan continue one task prompt. A cache whose prefix has a parent
    /// copies instead ([`KvCache::freeze`]): a prefix has at most one parent.
    pub fn share(&mut self) -> Arc<Prefix> {
        if self.prefix.as_ref().is_some_and(|p| p.parent.is_some()) {
            return self.freeze();
        }
        let tokens = self.tokens();
        let prefix = Prefix {
            tokens,
            parent: self.prefix.take(),
            kv_dim: self.kv_dim,
            stride: self.capacity,
            k: std::mem::take(&mut self.k),
            v: std::mem::take(&mut self.v),
            kt: Vec::new(),
        };
        self.tokens.clear();
        self.capacity = 0;
        Arc::new(prefix)
    }

    /// Takes back, empty, the buffers that [`KvCache::share`] gave to `prefix`, once nothing
    /// else holds it; otherwise returns it.
    pub fn reclaim(&mut self, prefix: Arc<Prefix>) -> Result<(), Arc<Prefix>> {
        let fits =
            |p: &Prefix| p.kv_dim == self.kv_dim && p.k.len() == self.layers * p.stride * p.kv_dim;
        if self.capacity != 0 || !fits(&prefix) {
            return Err(prefix);
        }
        let p = Arc::try_unwrap(prefix)?;
        (self.k, self.v, self.capacity) = (p.k, p.v, p.stride);
        self.tokens.clear();
        self.prefix = None;
        Ok(())
    }

    /// Appends `tokens` as positions whose keys and values the forward pass writes next;
    /// returns the position of the first. `None` if they do not fit.
    pub(crate) fn append(&mut self, tokens: impl Iterator<Item = u32>, n: usize) -> Option<usize> {
        if n > self.remaining() {
            return None;
        }
        let first = self.len();
        self.tokens.extend(tokens.take(n));
        Some(first)
    }

    /// Where the key and value of position `pos` at `layer` go (an own position).
    pub(crate) fn slot_mut(&mut self, layer: usize, pos: usize) -> (&mut [f32], &mut [f32]) {
        let own = pos - self.prefix_len();
        let at = (layer * self.capacity + own) * self.kv_dim;
        let (k, v) = (
            &mut self.k[at..at + self.kv_dim],
            &mut self.v[at..at + self.kv_dim],
        );
        (k, v)
    }

    /// The keys and values of positions `0..n` at `layer`, in order: the prefix's parent's
    /// part, the prefix's own and this cache's own (each `positions × kv_dim`).
    pub(crate) fn segments(&self, layer: usize, n: usize) -> [(&[f32], &[f32]); 3] {
        let empty: (&[f32], &[f32]) = (&[], &[]);
        let [parent, prefix] = self.prefix.as_ref().map_or([empty; 2], |p| p.layer(layer));
        let start = layer * self.capacity * self.kv_dim;
        let own = (&self.k[start..], &self.v[start..]);
        let mut left = n * self.kv_dim;
        [parent, prefix, own].map(|(k, v)| {
            let m = left.min(k.len());
            left -= m;
            (&k[..m], &v[..m])
        })
    }

    /// The transposed keys of [`KvCache::segments`]' three parts, with their strides; `(&[],
    /// 0)` for a part that kept none (the cache's own positions never do).
    pub(crate) fn key_columns(&self, layer: usize) -> [(&[f32], usize); 3] {
        let none: (&[f32], usize) = (&[], 0);
        let [parent, prefix] = self
            .prefix
            .as_ref()
            .map_or([none; 2], |p| p.key_columns(layer));
        [parent, prefix, none]
    }

    pub(crate) fn kv_dim(&self) -> usize {
        self.kv_dim
    }
}

/// A bounded set of frozen prefixes: a request starting with one of them reuses its keys
/// and values instead of computing them again.
#[derive(Debug)]
pub struct PrefixCache {
    entries: Vec<Arc<Prefix>>,
    max_entries: usize,
}

impl PrefixCache {
    pub fn new(max_entries: usize) -> Self {
        Self {
            entries: Vec::with_capacity(max_entries),
            max_entries,
        }
    }

    /// The longest stored prefix that `tokens` starts with.
    pub fn longest(&self, tokens: &[u32]) -> Option<Arc<Prefix>> {
        self.entries
            .iter()
            .filter(|p| tokens.starts_with(p.tokens()))
            .max_by_key(|p| p.len())
            .cloned()
    }

    /// Stores `prefix`, evicting the oldest entry when full; an identical prefix is not
    /// stored twice.
    pub fn insert(&mut self, prefix: Arc<Prefix>) {
        if self.max_entries == 0 || self.entries.iter().any(|p| p.tokens == prefix.tokens) {
            return;
        }
        if self.entries.len() == self.max_entries {
            self.entries.remove(0);
        }
        self.entries.push(prefix);
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::llama::RopeStyle;

    fn cfg() -> Config {
        Config {
            arch: "llama".into(),
            layers: 3,
            hidden: 8,
            ffn: 16,
            heads: 2,
            kv_heads: 1,
            head_dim: 4,
            vocab: 10,
            rope_base: 10_000.0,
            rope_style: RopeStyle::Interleaved,
            rms_eps: 1e-5,
            context_length: 64,
        }
    }

    /// Appends `tokens` to `c`, each key and value telling layer, position and element apart.
    fn fill(c: &mut KvCache, tokens: &[u32]) {
        let first = c.append(tokens.iter().copied(), tokens.len()).unwrap();
        for layer in 0..3 {
            for pos in first..first + tokens.len() {
                let (k, v) = c.slot_mut(layer, pos);
                for (e, (k, v)) in k.iter_mut().zip(v).enumerate() {
                    *k = (layer * 1000 + pos * 10 + e) as f32;
                    *v = -*k;
                }
            }
        }
    }

    /// Every key and value of `c`, layer by layer, whatever its segments.
    fn rows(c: &KvCache) -> Vec<Vec<f32>> {
        (0..3)
            .map(|l| {
                let s = c.segments(l, c.len());
                let k: Vec<f32> = s.iter().flat_map(|x| x.0.iter().copied()).collect();
                let v: Vec<f32> = s.iter().flat_map(|x| x.1.iter().copied()).collect();
                [k, v].concat()
            })
            .collect()
    }

    /// A prompt shared without a copy (after a domain prefix) reads as the same prompt
    /// copied into one prefix; its buffers come back once the branches let go of it.
    #[test]
    fn a_shared_prompt_equals_a_frozen_one_and_its_buffers_come_back() {
        let mut d = KvCache::new(&cfg(), 5);
        fill(&mut d, &[1, 2, 3]);
        let domain = d.freeze();
        let mut prompt = KvCache::with_prefix(&cfg(), domain.clone(), 6);
        fill(&mut prompt, &[4, 5]);
        let frozen = prompt.freeze();
        let shared = prompt.share();
        assert_eq!(prompt.remaining(), 0);
        assert_eq!(shared.tokens(), &[1, 2, 3, 4, 5]);
        assert_eq!(shared.tokens(), frozen.tokens());
        let branch = |p: &Arc<Prefix>| {
            let mut c = KvCache::with_prefix(&cfg(), p.clone(), 2);
            fill(&mut c, &[6]);
            c
        };
        let (a, b) = (branch(&shared), branch(&frozen));
        assert_eq!(rows(&a), rows(&b));
        assert_eq!(a.tokens(), vec![1, 2, 3, 4, 5, 6]);
        // A cache over a chained prefix freezes into one plain prefix.
        assert_eq!(rows(&KvCache::with_prefix(&cfg(), a.freeze(), 0)), rows(&b));

        let shared = prompt.reclaim(shared).expect_err("a branch still holds it");
        drop(a);
        prompt.reclaim(shared).unwrap();
        assert_eq!((prompt.len(), prompt.remaining()), (0, 6));
        prompt.reset(Some(domain));
        fill(&mut prompt, &[4, 5]);
        assert_eq!(
            rows(&prompt),
            rows(&KvCache::with_prefix(&cfg(), frozen, 0))
        );
    }

    /// A domain's prefix frozen with its key columns holds every key again, transposed;
    /// a prompt shared after it, and the branches continuing that, read them as the parent.
    #[test]
    fn key_columns_are_the_prefix_keys_transposed() {
        let mut d = KvCache::new(&cfg(), 5);
        fill(&mut d, &[1, 2, 3]);
        let domain = d.freeze_with_key_columns();
        let mut prompt = KvCache::with_prefix(&cfg(), domain, 4);
        fill(&mut prompt, &[4, 5]);
        let check = |c: &KvCache, i: usize| {
            for layer in 0..3 {
                let keys = c.segments(layer, c.len())[i].0;
                let cols = c.key_columns(layer);
                let (kt, n) = cols[i];
                assert_eq!((keys.len(), n), (3 * 4, 3));
                for (j, row) in keys.chunks_exact(4).enumerate() {
                    for (e, &x) in row.iter().enumerate() {
                        assert_eq!(kt[e * n + j], x);
                    }
                }
                for (o, col) in cols.iter().enumerate() {
                    assert!(o == i || col.0.is_empty(), "part {o} kept no columns");
                }
            }
        };
        // The domain's part: the prompt's prefix, then the parent of the branch's prefix.
        check(&prompt, 1);
        check(&KvCache::with_prefix(&cfg(), prompt.share(), 2), 0);
        assert_eq!(KvCache::new(&cfg(), 1).freeze_with_key_columns().len(), 0);
    }

    /// Truncating forgets own positions only, and what is written after them reads as if
    /// they had never been there.
    #[test]
    fn truncating_forgets_the_rejected_positions_but_never_the_prefix() {
        let mut d = KvCache::new(&cfg(), 3);
        fill(&mut d, &[1, 2]);
        let mut c = KvCache::with_prefix(&cfg(), d.freeze(), 4);
        fill(&mut c, &[3, 4, 5]);
        c.truncate(3);
        assert_eq!((c.tokens(), c.remaining()), (vec![1, 2, 3], 3));
        fill(&mut c, &[6]);
        let mut straight = KvCache::with_prefix(&cfg(), d.freeze(), 4);
        fill(&mut straight, &[3, 6]);
        assert_eq!(rows(&c), rows(&straight));
        c.truncate(0);
        assert_eq!(c.tokens(), vec![1, 2]);
    }
}
