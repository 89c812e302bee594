//! The memory module at inference, on the backbone's block hook: prompt rows (positions
//! before the plan marker) are kept per memory layer; the working memory M is written from
//! them once (at the first plan row, or earlier by [`MemoryHook::write`]) and quantized into
//! R; every plan row then reads M and R.
//!
//! The prompt, M and its read keys are shared by every sequence of the batch; each sequence
//! has its own R, so that the contrastive branches read R+ and R- while attending over one
//! working memory (the caller sets them with [`MemoryHook::set_procedure`] after `write`).
//! All buffers are sized at construction: no allocation per token.

use std::ops::Deref;

use super::weights::{Layer, MemoryWeights};
use super::{MemoryError, matmul, matmul_f16, norm_rows, sigmoid, softmax, vq};
use crate::model::llama::{BlockHook, RowInfo};

/// Scratch of the write (sized for the longest prompt) and of the read of one row.
struct Work {
    hn: Vec<f32>,
    kw: Vec<f32>,
    /// The slots E widened to f32 (S × D), and one widened weight row (D).
    slots: Vec<f32>,
    row: Vec<f32>,
    /// att · n(H), S × D.
    ah: Vec<f32>,
    qw: Vec<f32>,
    att: Vec<f32>,
    u: Vec<f32>,
    gate: Vec<f32>,
    xn: Vec<f32>,
    q: Vec<f32>,
    p: Vec<f32>,
    h: Vec<f32>,
    out: Vec<f32>,
}

/// The memory module as a [`BlockHook`] over up to `max_seqs` sequences that share one
/// prompt. `W` is how the weights are held: a borrow, or an `Arc` for an owner that keeps
/// the hook beside them.
pub struct MemoryHook<W: Deref<Target = MemoryWeights>> {
    w: W,
    /// The procedure-book widened to f32 (K × d), for the nearest-unit search.
    book: Vec<f32>,
    max_prompt: usize,
    /// Rows at positions `write_from..plan_start` write memory; rows from `plan_start` on
    /// read it; rows before `write_from` (a shared prefix) do neither.
    write_from: usize,
    plan_start: usize,
    /// Prompt rows seen, per memory layer.
    seen: Vec<usize>,
    written: Vec<bool>,
    /// Per memory layer: prompt hidden states (max_prompt × D).
    prompt: Vec<Vec<f32>>,
    /// Per memory layer: M (S × D) and its read keys n(M)·W_kr (S × a).
    m: Vec<Vec<f32>>,
    keys: Vec<Vec<f32>>,
    /// The codes of R as the memory composed it: L_mem × S × q, layer-major.
    codes: Vec<u8>,
    /// Per sequence, per memory layer: the R it reads (S × D).
    r: Vec<Vec<Vec<f32>>>,
    /// "w/o the procedure-book": reads use M in place of R.
    without_book: bool,
    work: Work,
    /// Set when a plan row arrived before all of the prompt rows were seen.
    incomplete: bool,
}

impl<W: Deref<Target = MemoryWeights>> MemoryHook<W> {
    /// A hook for prompts of up to `max_prompt` tokens.
    pub fn new(w: W, max_seqs: usize, max_prompt: usize) -> Self {
        let c = w.config();
        let (d, s, a, l) = (c.hidden, c.slots, c.key_dim, c.layers.len());
        let per_layer = |n: usize| vec![vec![0.0; n]; l];
        Self {
            book: w.book_f32(),
            max_prompt,
            write_from: 0,
            plan_start: 0,
            seen: vec![0; l],
            written: vec![false; l],
            prompt: per_layer(max_prompt * d),
            m: per_layer(s * d),
            keys: per_layer(s * a),
            codes: vec![0; l * s * c.chunks()],
            r: (0..max_seqs.max(1)).map(|_| per_layer(s * d)).collect(),
            without_book: false,
            work: Work {
                hn: vec![0.0; max_prompt * d],
                kw: vec![0.0; max_prompt * a],
                slots: vec![0.0; s * d],
                row: vec![0.0; d.max(a)],
                ah: vec![0.0; s * d],
                qw: vec![0.0; s * a],
                att: vec![0.0; s * max_prompt],
                u: vec![0.0; s * d],
                gate: vec![0.0; s * d],
                xn: vec![0.0; d],
                q: vec![0.0; a],
                p: vec![0.0; s],
                h: vec![0.0; d],
                out: vec![0.0; d],
            },
            incomplete: false,
            w,
        }
    }

    /// Starts a new prompt: its tokens at positions `write_from..plan_start` write memory
    /// (`write_from` is the length of a shared, cached prefix, or 0); the plan marker at
    /// `plan_start` and every row after it, of any sequence, read memory.
    pub fn begin(&mut self, write_from: usize, plan_start: usize) -> Result<(), MemoryError> {
        if write_from >= plan_start || plan_start - write_from > self.max_prompt {
            return Err(MemoryError::Hook(format!(
                "prompt rows {write_from}..{plan_start}; this hook holds 1..={} rows",
                self.max_prompt
            )));
        }
        self.write_from = write_from;
        self.plan_start = plan_start;
        self.seen.fill(0);
        self.written.fill(false);
        self.incomplete = false;
        Ok(())
    }

    /// "w/o the procedure-book" (the paper's ablation): plan rows read M in place of R.
    pub fn without_book(&mut self, on: bool) {
        self.without_book = on;
    }

    /// Writes M and R of every memory layer now, from the prompt rows seen, so that the
    /// caller can reconstruct R before the first plan row. Every prompt row must have
    /// passed the hook.
    pub fn write(&mut self) -> Result<(), MemoryError> {
        let want = self.plan_start - self.write_from;
        if let Some(i) = self.seen.iter().position(|&n| n != want) {
            return Err(MemoryError::Hook(format!(
                "memory layer {i} saw {} of the prompt's {want} rows; prefill the prompt \
                 (without its last token) before writing memory",
                self.seen[i]
            )));
        }
        for i in 0..self.written.len() {
            if !self.written[i] {
                self.write_layer(i);
            }
        }
        Ok(())
    }

    /// Whether every plan row so far read a memory written from its whole prompt.
    pub fn check(&self) -> Result<(), MemoryError> {
        if self.incomplete {
            return Err(MemoryError::Hook(
                "a plan row read memory before all the prompt rows passed the hook \
                 (begin with write_from = the length of the cached prefix)"
                    .into(),
            ));
        }
        Ok(())
    }

    /// The codes of R as the memory composed it, once written: L_mem × S × q unit
    /// indices, layer-major, then slot, then chunk (the layout of `bank::Banks`).
    pub fn codes(&self) -> &[u8] {
        &self.codes
    }

    /// Sequence `seq` reads the runtime procedure of `codes` (L_mem × S × q unit indices,
    /// the layout of [`MemoryHook::codes`]) instead of the composed R, from now until the
    /// next write. Call after [`MemoryHook::write`].
    pub fn set_procedure(&mut self, seq: usize, codes: &[u8]) -> Result<(), MemoryError> {
        let c = self.w.config();
        let (d, q) = (c.unit_dim, c.chunks());
        if codes.len() != self.codes.len() {
            return Err(MemoryError::Hook(format!(
                "a procedure of {} unit indices, this memory has L_mem × S × q = {}",
                codes.len(),
                self.codes.len()
            )));
        }
        if let Some(&k) = codes.iter().find(|&&k| k as usize >= c.units) {
            return Err(MemoryError::Hook(format!(
                "unit index {k} is not below K = {}",
                c.units
            )));
        }
        if !self.written.iter().all(|&w| w) {
            return Err(MemoryError::Hook(
                "set_procedure before the memory was written".into(),
            ));
        }
        let r = self
            .r
            .get_mut(seq)
            .ok_or_else(|| MemoryError::Hook(format!("no sequence {seq}")))?;
        let book = &self.book;
        let per_layer = c.slots * q;
        for (layer, layer_codes) in r.iter_mut().zip(codes.chunks_exact(per_layer)) {
            for (unit, &k) in layer.chunks_exact_mut(d).zip(layer_codes) {
                unit.copy_from_slice(&book[k as usize * d..][..d]);
            }
        }
        Ok(())
    }

    /// Writes M, R (every sequence's) and the read keys of memory layer `i`.
    fn write_layer(&mut self, i: usize) {
        let c = self.w.config();
        let (d, s, a, t) = (
            c.hidden,
            c.slots,
            c.key_dim,
            self.plan_start - self.write_from,
        );
        let per_layer = s * c.chunks();
        let lw = self.w.layer(i);
        let wk = &mut self.work;
        // U = softmax(n(E)W_qw (n(H)W_kw)ᵀ / √a) · n(H)W_vw, as (att · n(H)) · W_vw
        norm_rows(&self.prompt[i][..t * d], d, &mut wk.hn[..t * d]);
        matmul_f16(
            &wk.hn[..t * d],
            lw.w_kw,
            d,
            a,
            &mut wk.kw[..t * a],
            &mut wk.row,
        );
        for (e, v) in wk.slots.iter_mut().zip(lw.slots) {
            *e = v.to_f32();
        }
        norm_rows(&wk.slots, d, &mut wk.u);
        matmul_f16(&wk.u, lw.w_qw, d, a, &mut wk.qw, &mut wk.row);
        let scale = 1.0 / (a as f32).sqrt();
        for j in 0..s {
            let row = &mut wk.att[j * t..(j + 1) * t];
            let qj = &wk.qw[j * a..(j + 1) * a];
            for (x, k) in row.iter_mut().zip(wk.kw.chunks_exact(a)) {
                *x = qj.iter().zip(k).map(|(p, q)| p * q).sum::<f32>() * scale;
            }
            softmax(row);
        }
        matmul(&wk.att[..s * t], &wk.hn[..t * d], t, d, &mut wk.ah);
        matmul_f16(&wk.ah, lw.w_vw, d, d, &mut wk.u, &mut wk.row);
        // g = σ(U W_up + b_up); M = g ⊙ U + (1 − g) ⊙ E
        matmul_f16(&wk.u, lw.w_up, d, d, &mut wk.gate, &mut wk.row);
        let m = &mut self.m[i];
        for (j, mj) in m.iter_mut().enumerate() {
            let g = sigmoid(wk.gate[j] + lw.b_up[j % d].to_f32());
            *mj = g * wk.u[j] + (1.0 - g) * wk.slots[j];
        }
        // R = VQ(M), read by every sequence until one is given another; keys n(M) W_kr.
        let (first, rest) = self.r.split_at_mut(1);
        let r0 = &mut first[0][i];
        let codes = &mut self.codes[i * per_layer..][..per_layer];
        vq::quantize(&self.book, c.unit_dim, m, codes, r0);
        for other in rest {
            other[i].copy_from_slice(r0);
        }
        norm_rows(m, d, &mut wk.u);
        matmul_f16(&wk.u, lw.w_kr, d, a, &mut self.keys[i], &mut wk.row);
        self.written[i] = true;
    }

    fn read(&mut self, seq: usize, i: usize, x: &mut [f32]) {
        let c = self.w.config();
        let (d, s, a) = (c.hidden, c.slots, c.key_dim);
        let lw: Layer<'_> = self.w.layer(i);
        let wk = &mut self.work;
        let m = &self.m[i];
        let r = if self.without_book {
            m
        } else {
            &self.r[seq][i]
        };
        // p = softmax(n(x)W_qr · keysᵀ / √a); e = pM; r = pR; h = e + σ(g_o ⊙ e + b_o) ⊙ r
        norm_rows(x, d, &mut wk.xn);
        matmul_f16(&wk.xn, lw.w_qr, d, a, &mut wk.q, &mut wk.row);
        let scale = 1.0 / (a as f32).sqrt();
        for (p, k) in wk.p.iter_mut().zip(self.keys[i].chunks_exact(a)) {
            *p = wk.q.iter().zip(k).map(|(u, v)| u * v).sum::<f32>() * scale;
        }
        softmax(&mut wk.p);
        wk.h.fill(0.0);
        wk.out.fill(0.0);
        for j in 0..s {
            let pj = wk.p[j];
            let (mj, rj) = (&m[j * d..(j + 1) * d], &r[j * d..(j + 1) * d]);
            for ((e, r), (&mv, &rv)) in
                wk.h.iter_mut()
                    .zip(wk.out.iter_mut())
                    .zip(mj.iter().zip(rj))
            {
                *e += pj * mv;
                *r += pj * rv;
            }
        }
        for k in 0..d {
            let g = sigmoid(lw.g_o[k].to_f32() * wk.h[k] + lw.b_o[k].to_f32());
            wk.h[k] += g * wk.out[k];
        }
        // x += h W_o
        matmul_f16(&wk.h, lw.w_o, d, d, &mut wk.out, &mut wk.row);
        for (v, o) in x.iter_mut().zip(&wk.out) {
            *v += o;
        }
    }
}

impl<W: Deref<Target = MemoryWeights> + Send> BlockHook for MemoryHook<W> {
    fn after_block(&mut self, layer: usize, rows: &[RowInfo], hidden: &mut [f32]) {
        let Some(i) = self.w.config().slot_of(layer) else {
            return;
        };
        let d = self.w.config().hidden;
        for (info, x) in rows.iter().zip(hidden.chunks_exact_mut(d)) {
            if info.pos < self.write_from || info.seq >= self.r.len() {
                continue;
            }
            if info.pos < self.plan_start {
                let at = info.pos - self.write_from;
                self.prompt[i][at * d..(at + 1) * d].copy_from_slice(x);
                self.seen[i] += 1;
                continue;
            }
            if !self.written[i] {
                if self.seen[i] != self.plan_start - self.write_from {
                    self.incomplete = true;
                }
                self.write_layer(i);
            }
            self.read(info.seq, i, x);
        }
    }
}
