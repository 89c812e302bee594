//! The memory module at inference, on the backbone's block hook: prompt rows (positions
//! before the plan marker) are kept per memory layer; at the first plan row the working
//! memory M is written from them and quantized into R; every plan row then reads M and R.
//! All buffers are sized at construction: no allocation per token.

use super::weights::{Layer, MemoryWeights};
use super::{MemoryError, matmul, matmul_f16, norm_rows, sigmoid, softmax, vq};
use crate::model::llama::{BlockHook, RowInfo};

/// One sequence's memory: its prompt rows and, once written, M, R and the read keys.
struct Seq {
    /// Rows at positions `write_from..plan_start` write memory; rows from `plan_start` on
    /// read it; rows before `write_from` (a shared prefix) do neither.
    write_from: usize,
    plan_start: usize,
    /// Prompt rows seen, per memory layer.
    seen: Vec<usize>,
    written: Vec<bool>,
    /// Per memory layer: prompt hidden states (max_prompt × D).
    prompt: Vec<Vec<f32>>,
    /// Per memory layer: M and R (S × D), codes (S × q), read keys n(M)·W_kr (S × a).
    m: Vec<Vec<f32>>,
    r: Vec<Vec<f32>>,
    codes: Vec<Vec<u8>>,
    keys: Vec<Vec<f32>>,
}

/// Scratch of the write (sized for the longest prompt) and of the read of one row.
struct Work {
    /// The slots E widened to f32 (S × D), and one widened weight row (D).
    slots: Vec<f32>,
    row: Vec<f32>,
    hn: Vec<f32>,
    kw: Vec<f32>,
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

/// The memory module as a [`BlockHook`] over up to `max_seqs` sequences.
pub struct MemoryHook<'w> {
    w: &'w MemoryWeights,
    /// The procedure-book widened to f32 (K × d), for the nearest-unit search.
    book: Vec<f32>,
    max_prompt: usize,
    seqs: Vec<Seq>,
    work: Work,
    /// Set when a plan row arrived before all of its prompt rows were seen.
    incomplete: Option<usize>,
}

impl<'w> MemoryHook<'w> {
    /// A hook for prompts of up to `max_prompt` tokens.
    pub fn new(w: &'w MemoryWeights, max_seqs: usize, max_prompt: usize) -> Self {
        let c = w.config();
        let (d, s, a, l) = (c.hidden, c.slots, c.key_dim, c.layers.len());
        let seq = || Seq {
            write_from: 0,
            plan_start: 0,
            seen: vec![0; l],
            written: vec![false; l],
            prompt: vec![vec![0.0; max_prompt * d]; l],
            m: vec![vec![0.0; s * d]; l],
            r: vec![vec![0.0; s * d]; l],
            codes: vec![vec![0; s * c.chunks()]; l],
            keys: vec![vec![0.0; s * a]; l],
        };
        Self {
            w,
            book: w.book().iter().map(|v| v.to_f32()).collect(),
            max_prompt,
            seqs: (0..max_seqs.max(1)).map(|_| seq()).collect(),
            work: Work {
                slots: vec![0.0; s * d],
                row: vec![0.0; d.max(a)],
                hn: vec![0.0; max_prompt * d],
                kw: vec![0.0; max_prompt * a],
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
            incomplete: None,
        }
    }

    /// Starts sequence `seq` over: the prompt tokens at positions `write_from..plan_start`
    /// write memory (`write_from` is the length of a shared, cached prefix, or 0); the plan
    /// marker at `plan_start` and every row after it read memory.
    pub fn begin(
        &mut self,
        seq: usize,
        write_from: usize,
        plan_start: usize,
    ) -> Result<(), MemoryError> {
        if write_from >= plan_start || plan_start - write_from > self.max_prompt {
            return Err(MemoryError::Hook(format!(
                "prompt rows {write_from}..{plan_start}; this hook holds 1..={} rows",
                self.max_prompt
            )));
        }
        let st = self
            .seqs
            .get_mut(seq)
            .ok_or_else(|| MemoryError::Hook(format!("no sequence {seq}")))?;
        st.write_from = write_from;
        st.plan_start = plan_start;
        st.seen.fill(0);
        st.written.fill(false);
        self.incomplete = None;
        Ok(())
    }

    /// Whether every plan row so far read a memory written from its whole prompt.
    pub fn check(&self) -> Result<(), MemoryError> {
        match self.incomplete {
            Some(seq) => Err(MemoryError::Hook(format!(
                "sequence {seq} read memory before all its prompt rows passed the hook \
                 (begin it with write_from = the length of its cached prefix)"
            ))),
            None => Ok(()),
        }
    }

    /// The codes of R of sequence `seq` at memory layer `i` (S × q), once written.
    pub fn codes(&self, seq: usize, i: usize) -> &[u8] {
        &self.seqs[seq].codes[i]
    }

    fn write(&mut self, seq: usize, i: usize) {
        let c = self.w.config();
        let st = &self.seqs[seq];
        let (d, s, a, t) = (c.hidden, c.slots, c.key_dim, st.plan_start - st.write_from);
        let lw = self.w.layer(i);
        let (st, wk) = (&mut self.seqs[seq], &mut self.work);
        // U = softmax(n(E)W_qw (n(H)W_kw)ᵀ / √a) · n(H)W_vw, as (att · n(H)) · W_vw
        norm_rows(&st.prompt[i][..t * d], d, &mut wk.hn[..t * d]);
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
        let m = &mut st.m[i];
        for (j, mj) in m.iter_mut().enumerate() {
            let g = sigmoid(wk.gate[j] + lw.b_up[j % d].to_f32());
            *mj = g * wk.u[j] + (1.0 - g) * wk.slots[j];
        }
        // R = VQ(M); read keys n(M) W_kr.
        vq::quantize(&self.book, c.unit_dim, m, &mut st.codes[i], &mut st.r[i]);
        norm_rows(m, d, &mut wk.u);
        matmul_f16(&wk.u, lw.w_kr, d, a, &mut st.keys[i], &mut wk.row);
        st.written[i] = true;
    }

    fn read(&mut self, seq: usize, i: usize, x: &mut [f32]) {
        let c = self.w.config();
        let (d, s, a) = (c.hidden, c.slots, c.key_dim);
        let lw: Layer<'_> = self.w.layer(i);
        let (st, wk) = (&self.seqs[seq], &mut self.work);
        // p = softmax(n(x)W_qr · keysᵀ / √a); e = pM; r = pR; h = e + σ(g_o ⊙ e + b_o) ⊙ r
        norm_rows(x, d, &mut wk.xn);
        matmul_f16(&wk.xn, lw.w_qr, d, a, &mut wk.q, &mut wk.row);
        let scale = 1.0 / (a as f32).sqrt();
        for (p, k) in wk.p.iter_mut().zip(st.keys[i].chunks_exact(a)) {
            *p = wk.q.iter().zip(k).map(|(u, v)| u * v).sum::<f32>() * scale;
        }
        softmax(&mut wk.p);
        wk.h.fill(0.0);
        wk.out.fill(0.0);
        for j in 0..s {
            let pj = wk.p[j];
            let (mj, rj) = (&st.m[i][j * d..(j + 1) * d], &st.r[i][j * d..(j + 1) * d]);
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

impl BlockHook for MemoryHook<'_> {
    fn after_block(&mut self, layer: usize, rows: &[RowInfo], hidden: &mut [f32]) {
        let Some(i) = self.w.config().slot_of(layer) else {
            return;
        };
        let d = self.w.config().hidden;
        for (info, x) in rows.iter().zip(hidden.chunks_exact_mut(d)) {
            let Some(st) = self.seqs.get_mut(info.seq) else {
                continue;
            };
            if info.pos < st.write_from {
                continue;
            }
            if info.pos < st.plan_start {
                let at = info.pos - st.write_from;
                st.prompt[i][at * d..(at + 1) * d].copy_from_slice(x);
                st.seen[i] += 1;
                continue;
            }
            if !st.written[i] {
                if st.seen[i] != st.plan_start - st.write_from {
                    self.incomplete = Some(info.seq);
                }
                self.write(info.seq, i);
            }
            self.read(info.seq, i, x);
        }
    }
}
