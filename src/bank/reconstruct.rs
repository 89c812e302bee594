//! Procedure reconstruction (paper Eq. 10): each composite procedure c_i of the runtime
//! procedure R is replaced by its most similar entry of M+ (for R+) and of M- (for R-) when
//! that cosine similarity is at least υ, and kept otherwise.
//!
//! The scan is the runtime's per-plan cost of the banks, so it is shaped for it: the S
//! queries of a layer are scored together against each bank entry. For query slot i and
//! chunk r the Gram row G[a_ir] is laid out as `table[r][k][i]` (S padded to lanes of 8),
//! so an entry e's S dot products are Σ_r table[r][e_r][..]: q contiguous 8-wide loads and
//! adds per entry, no gathers. Building the table costs q·K·S writes per layer, shared by
//! both polarities, and is skipped when both banks of a layer are empty.

use super::gram::Gram;
use super::ring::Ring;
use super::{Polarity, Shape};

/// Lanes scored together; a multiple of the f32 SIMD width of AVX2 and of two NEON registers.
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
    lanes: usize,
    /// q × K × lanes: table[r][k][i] = G[a_ir][k].
    table: Box<[f32]>,
    /// 1/|c_i| per lane (0 for padding lanes, which therefore never match).
    query_inverse_norms: Box<[f32]>,
}

impl Scratch {
    pub(crate) fn new(shape: &Shape) -> Self {
        let lanes = shape.slots.div_ceil(LANES) * LANES;
        Self {
            lanes,
            table: vec![0.0; shape.chunks * shape.units * lanes].into_boxed_slice(),
            query_inverse_norms: vec![0.0; lanes].into_boxed_slice(),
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
    if banks.iter().all(|b| b.len() == 0) {
        return;
    }
    fill_table(gram, queries, chunks, scratch);
    for (polarity, bank) in banks.iter().enumerate() {
        let matches = &mut out.matches[(layer * 2 + polarity) * slots..][..slots];
        let procedure = if polarity == 0 {
            &mut out.plus[span.clone()]
        } else {
            &mut out.minus[span.clone()]
        };
        for lane0 in (0..slots).step_by(LANES) {
            let best = scan(bank, threshold, gram.units(), chunks, lane0, scratch);
            for (j, m) in best.into_iter().enumerate() {
                let slot = lane0 + j;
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
    // Lanes past S are never written: they stay 0 from `Scratch::new`, so they never match.
    let (units, lanes) = (gram.units(), scratch.lanes);
    for (i, query) in queries.chunks_exact(chunks).enumerate() {
        scratch.query_inverse_norms[i] = gram.inverse_norm(query);
        for (r, &a) in query.iter().enumerate() {
            let block = &mut scratch.table[r * units * lanes..][..units * lanes];
            for (k, &g) in gram.row(a).iter().enumerate() {
                block[k * lanes + i] = g;
            }
        }
    }
}

/// The best entry at or above the threshold for query lanes lane0..lane0+8; ties go to the
/// lowest slot.
fn scan(
    bank: &Ring,
    threshold: f32,
    units: usize,
    chunks: usize,
    lane0: usize,
    scratch: &Scratch,
) -> [Option<Match>; LANES] {
    let lanes = scratch.lanes;
    let table = &scratch.table[..];
    let query_inv: [f32; LANES] = lane_block(&scratch.query_inverse_norms, lane0);
    let mut best = [f32::NEG_INFINITY; LANES];
    let mut arg = [u32::MAX; LANES];
    let entries = bank.codes().chunks_exact(chunks);
    for (slot, (entry, &entry_inv)) in entries.zip(bank.inverse_norms()).enumerate() {
        // Two accumulators (even and odd chunks) halve the add latency chain.
        let mut even = [0f32; LANES];
        let mut odd = [0f32; LANES];
        let mut pairs = entry.chunks_exact(2);
        let mut r = 0;
        for pair in &mut pairs {
            add(
                &mut even,
                table,
                (r * units + pair[0] as usize) * lanes + lane0,
            );
            add(
                &mut odd,
                table,
                ((r + 1) * units + pair[1] as usize) * lanes + lane0,
            );
            r += 2;
        }
        if let [last] = pairs.remainder() {
            add(
                &mut even,
                table,
                (r * units + *last as usize) * lanes + lane0,
            );
        }
        for j in 0..LANES {
            let cosine = (even[j] + odd[j]) * query_inv[j] * entry_inv;
            if cosine >= threshold && cosine > best[j] {
                best[j] = cosine;
                arg[j] = slot as u32;
            }
        }
    }
    let mut out = [None; LANES];
    for j in 0..LANES {
        if arg[j] != u32::MAX {
            out[j] = Some(Match {
                entry: arg[j],
                cosine: best[j],
            });
        }
    }
    out
}

#[inline(always)]
fn add(acc: &mut [f32; LANES], table: &[f32], at: usize) {
    let row: [f32; LANES] = lane_block(table, at);
    for j in 0..LANES {
        acc[j] += row[j];
    }
}

#[inline(always)]
fn lane_block(values: &[f32], at: usize) -> [f32; LANES] {
    let mut out = [0f32; LANES];
    out.copy_from_slice(&values[at..at + LANES]);
    out
}
