//! Procedure reconstruction (paper Eq. 10): each composite procedure c_i of the runtime
//! procedure R is replaced by its most similar entry of M+ (for R+) and of M- (for R-) when
//! that cosine similarity is at least υ, and kept otherwise.
//!
//! The scan is the runtime's per-plan cost of the banks, so it is shaped for it: the S
//! queries of a layer are scored together against each bank entry. For a block of 8 query
//! slots i and chunk r, `table[block][r][k]` holds G[a_ir][k] for the 8 slots as one f32x8,
//! so an entry e's 8 dot products are Σ_r table[block][r][e_r]: q vector loads and adds
//! per entry, no gathers, and no bounds checks (a row has 256 places, indexed by a u8).
//! Building the table costs q·K·S writes per layer, shared by both polarities; it is
//! skipped for small banks (scored straight from G) and when both banks are empty.

use super::gram::Gram;
use super::ring::Ring;
use super::{MAX_UNITS, Polarity, Shape};
use wide::f32x8;

/// Query slots scored together: one f32x8 (an AVX register, two SSE or NEON registers).
const LANES: usize = 8;

/// The bank entry a composite procedure was replaced by.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    /// The slot of the entry in its bank.
    pub entry: u32,
    /// Its cosine similarity with the original composite procedure (≥ υ).
    pub cosine: f32,
}

/// R+ and R- of one plan, with what each composite procedure matched. Allocated once per
/// shape (`Reconstruction::new`) and refilled by `Banks::reconstruct` for every plan.
#[derive(Debug, Clone)]
pub struct Reconstruction {
    layers: usize,
    slots: usize,
    chunks: usize,
    plus: Box<[u8]>,
    minus: Box<[u8]>,
    /// [layer][polarity][slot]
    matches: Box<[Option<Match>]>,
}

impl Reconstruction {
    /// Empty storage for one plan's R+ and R- of this shape.
    pub fn new(shape: &Shape) -> Self {
        let n = shape.procedure_len();
        Self {
            layers: shape.layers,
            slots: shape.slots,
            chunks: shape.chunks,
            plus: vec![0; n].into_boxed_slice(),
            minus: vec![0; n].into_boxed_slice(),
            matches: vec![None; shape.layers * 2 * shape.slots].into_boxed_slice(),
        }
    }

    /// R+ (or R-): L_mem × S × q unit indices, layer-major, the layout of R itself.
    pub fn procedure(&self, polarity: Polarity) -> &[u8] {
        match polarity {
            Polarity::Plus => &self.plus,
            Polarity::Minus => &self.minus,
        }
    }

    /// The bank entry that replaced slot `slot` of memory layer `layer`, if any.
    pub fn matched(&self, layer: usize, polarity: Polarity, slot: usize) -> Option<Match> {
        self.matches[(layer * 2 + polarity as usize) * self.slots + slot]
    }

    /// How many composite procedures of this polarity were replaced by a bank entry.
    pub fn matched_count(&self, polarity: Polarity) -> usize {
        (0..self.layers)
            .flat_map(|l| (0..self.slots).map(move |s| (l, s)))
            .filter(|&(l, s)| self.matched(l, polarity, s).is_some())
            .count()
    }

    /// Copies `other` (of the same shape) in place, without allocating.
    pub(crate) fn copy_from(&mut self, other: &Reconstruction) {
        self.plus.copy_from_slice(&other.plus);
        self.minus.copy_from_slice(&other.minus);
        self.matches.copy_from_slice(&other.matches);
    }

    pub(crate) fn layers(&self) -> usize {
        self.layers
    }

    pub(crate) fn fits(&self, shape: &Shape) -> bool {
        self.layers == shape.layers && self.slots == shape.slots && self.chunks == shape.chunks
    }
}

/// The scan's buffers, sized once for a shape.
#[derive(Debug, Clone)]
pub(crate) struct Scratch {
    /// Blocks of 8 query slots: ceil(S / 8).
    blocks: usize,
    /// blocks × q rows of MAX_UNITS (K used): table[block·q + r][k][i] = G[a_(8·block+i),r][k].
    table: Box<[[f32x8; MAX_UNITS]]>,
    /// 1/|c_i| per query slot, in blocks (0 for padding lanes, which therefore never match).
    query_inverse_norms: Box<[f32x8]>,
}

impl Scratch {
    pub(crate) fn new(shape: &Shape) -> Self {
        let blocks = shape.slots.div_ceil(LANES);
        Self {
            blocks,
            table: vec![[f32x8::ZERO; MAX_UNITS]; blocks * shape.chunks].into_boxed_slice(),
            query_inverse_norms: vec![f32x8::ZERO; blocks].into_boxed_slice(),
        }
    }
}

/// Reconstructs layer `layer` of R (`queries`: S × q indices, checked to be < K) against
/// its two banks into `out`.
pub(crate) fn reconstruct_layer(
    gram: &Gram,
    threshold: f32,
    layer: usize,
    queries: &[u8],
    banks: [&Ring; 2],
    scratch: &mut Scratch,
    out: &mut Reconstruction,
) {
    let (slots, chunks) = (out.slots, out.chunks);
    let span = layer * slots * chunks..(layer + 1) * slots * chunks;
    out.plus[span.clone()].copy_from_slice(queries);
    out.minus[span.clone()].copy_from_slice(queries);
    out.matches[layer * 2 * slots..(layer + 1) * 2 * slots].fill(None);
    let entries: usize = banks.iter().map(|b| b.len()).sum();
    if entries == 0 {
        return;
    }
    // The table costs q·K·S writes; scoring straight from G costs q·S scalar look-ups per
    // entry, about 9 times a tabled entry's cost: the table pays off from about K/2
    // entries (bench/results/bank.md).
    let tabled = 2 * entries >= gram.units();
    if tabled {
        fill_table(gram, queries, chunks, scratch);
    }
    for (polarity, bank) in banks.iter().enumerate() {
        let matches = &mut out.matches[(layer * 2 + polarity) * slots..][..slots];
        let procedure = if polarity == 0 {
            &mut out.plus[span.clone()]
        } else {
            &mut out.minus[span.clone()]
        };
        for block in 0..scratch.blocks {
            let best = if tabled {
                scan_table(bank, threshold, chunks, block, scratch)
            } else {
                scan_direct(gram, bank, threshold, queries, chunks, block)
            };
            for (j, m) in best.into_iter().enumerate() {
                let slot = block * LANES + j;
                if slot >= slots {
                    break;
                }
                if let Some(m) = m {
                    procedure[slot * chunks..][..chunks]
                        .copy_from_slice(bank.entry(m.entry as usize));
                    matches[slot] = Some(m);
                }
            }
        }
    }
}

fn fill_table(gram: &Gram, queries: &[u8], chunks: usize, scratch: &mut Scratch) {
    let (units, blocks) = (gram.units(), scratch.blocks);
    for (i, query) in queries.chunks_exact(chunks).enumerate() {
        scratch.query_inverse_norms[i / LANES].as_mut_array()[i % LANES] = gram.inverse_norm(query);
    }
    for block in 0..blocks {
        let lanes = &queries[block * LANES * chunks..];
        let lanes = &lanes[..lanes.len().min(LANES * chunks)];
        for r in 0..chunks {
            // The units of this chunk in the block's queries; padding lanes read unit 0 of
            // G but are multiplied by their 1/|c_i| = 0, so they never match.
            let mut units_r = [0u8; LANES];
            for (j, query) in lanes.chunks_exact(chunks).enumerate() {
                units_r[j] = query[r];
            }
            // G is symmetric: G[a_jr][k] = G[k][a_jr], eight reads from row k.
            let out = &mut scratch.table[block * chunks + r][..units];
            for (k, lanes) in out.iter_mut().enumerate() {
                let row = gram.row(k as u8);
                *lanes = f32x8::new(units_r.map(|a| row[a as usize]));
            }
        }
    }
}

/// The best entry at or above the threshold for the query slots of block `block`, from the
/// table; ties go to the lowest bank slot.
fn scan_table(
    bank: &Ring,
    threshold: f32,
    chunks: usize,
    block: usize,
    scratch: &Scratch,
) -> [Option<Match>; LANES] {
    let table = &scratch.table[block * chunks..][..chunks];
    let query_inv = scratch.query_inverse_norms[block];
    let mut best = Best::new(threshold);
    let entries = bank.codes().chunks_exact(chunks);
    for (slot, (entry, &entry_inv)) in entries.zip(bank.inverse_norms()).enumerate() {
        // Four accumulators keep four independent add chains in flight.
        let mut acc = [f32x8::ZERO; 4];
        let mut rows = table.chunks_exact(4);
        let mut units = entry.chunks_exact(4);
        for (row, unit) in (&mut rows).zip(&mut units) {
            for j in 0..4 {
                acc[j] += row[j][unit[j] as usize];
            }
        }
        for (row, &unit) in rows.remainder().iter().zip(units.remainder()) {
            acc[0] += row[unit as usize];
        }
        let dot = (acc[0] + acc[1]) + (acc[2] + acc[3]);
        best.offer(slot, dot * query_inv * f32x8::splat(entry_inv));
    }
    best.matches()
}

/// `scan_table` without the table, for banks too small to pay for building it.
fn scan_direct(
    gram: &Gram,
    bank: &Ring,
    threshold: f32,
    queries: &[u8],
    chunks: usize,
    block: usize,
) -> [Option<Match>; LANES] {
    let mut query_inv = [0f32; LANES];
    let lanes = &queries[(block * LANES * chunks).min(queries.len())..];
    for (j, query) in lanes.chunks_exact(chunks).take(LANES).enumerate() {
        query_inv[j] = gram.inverse_norm(query);
    }
    let mut best = Best::new(threshold);
    let entries = bank.codes().chunks_exact(chunks);
    for (slot, (entry, &entry_inv)) in entries.zip(bank.inverse_norms()).enumerate() {
        let mut cosine = [0f32; LANES];
        for (j, query) in lanes.chunks_exact(chunks).take(LANES).enumerate() {
            cosine[j] = gram.dot(query, entry) * query_inv[j] * entry_inv;
        }
        best.offer(slot, f32x8::new(cosine));
    }
    best.matches()
}

/// The running best entry per query lane among those at or above the threshold.
struct Best {
    cosine: [f32; LANES],
    /// Per lane, what an entry must reach to be considered: υ, then the best so far.
    bar: f32x8,
    entry: [u32; LANES],
}

impl Best {
    fn new(threshold: f32) -> Self {
        Self {
            cosine: [f32::NEG_INFINITY; LANES],
            bar: f32x8::splat(threshold),
            entry: [u32::MAX; LANES],
        }
    }

    #[inline(always)]
    fn offer(&mut self, slot: usize, cosine: f32x8) {
        // One vector compare per entry; lanes are looked at only when one improves.
        if !cosine.simd_ge(self.bar).any() {
            return;
        }
        let c = cosine.to_array();
        let bar = self.bar.as_mut_array();
        for j in 0..LANES {
            if c[j] >= bar[j] && c[j] > self.cosine[j] {
                self.cosine[j] = c[j];
                bar[j] = c[j];
                self.entry[j] = slot as u32;
            }
        }
    }

    fn matches(&self) -> [Option<Match>; LANES] {
        std::array::from_fn(|j| {
            (self.entry[j] != u32::MAX).then_some(Match {
                entry: self.entry[j],
                cosine: self.cosine[j],
            })
        })
    }
}
