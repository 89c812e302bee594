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

/// Keys and values of a token sequence, frozen and shared.
#[derive(Debug)]
pub struct Prefix {
    tokens: Vec<u32>,
    kv_dim: usize,
    k: Vec<f32>,
    v: Vec<f32>,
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

    fn layer(&self, layer: usize) -> (&[f32], &[f32]) {
        let n = self.tokens.len() * self.kv_dim;
        (
            &self.k[layer * n..(layer + 1) * n],
            &self.v[layer * n..(layer + 1) * n],
        )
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

    /// Drops everything and continues `prefix` (or nothing) from now on.
    pub fn reset(&mut self, prefix: Option<Arc<Prefix>>) {
        self.tokens.clear();
        self.prefix = prefix;
    }

    /// The keys and values computed so far, frozen into a prefix that other caches can
    /// share. Copies them once.
    pub fn freeze(&self) -> Arc<Prefix> {
        let tokens = self.tokens();
        let len = tokens.len();
        let own = self.tokens.len();
        let mut k = Vec::with_capacity(self.layers * len * self.kv_dim);
        let mut v = Vec::with_capacity(self.layers * len * self.kv_dim);
        for layer in 0..self.layers {
            if let Some(p) = &self.prefix {
                let (pk, pv) = p.layer(layer);
                k.extend_from_slice(pk);
                v.extend_from_slice(pv);
            }
            let start = layer * self.capacity * self.kv_dim;
            k.extend_from_slice(&self.k[start..start + own * self.kv_dim]);
            v.extend_from_slice(&self.v[start..start + own * self.kv_dim]);
        }
        Arc::new(Prefix {
            tokens,
            kv_dim: self.kv_dim,
            k,
            v,
        })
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

    /// The keys and values of positions `0..n` at `layer`, as the prefix part and the own
    /// part (each `positions × kv_dim`).
    pub(crate) fn segments(&self, layer: usize, n: usize) -> [(&[f32], &[f32]); 2] {
        let (pk, pv) = self
            .prefix
            .as_ref()
            .map_or((&[][..], &[][..]), |p| p.layer(layer));
        let pn = (n.min(self.prefix_len())) * self.kv_dim;
        let own = n.saturating_sub(self.prefix_len()) * self.kv_dim;
        let start = layer * self.capacity * self.kv_dim;
        [
            (&pk[..pn], &pv[..pn]),
            (&self.k[start..start + own], &self.v[start..start + own]),
        ]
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
