//! The memory-less baseline at inference (docs/memory.md, "The adapter baseline"): after
//! each memory layer's block, every reading row (the plan marker and the plan tokens)
//! gets a residual bottleneck adapter, `x ← x + W_o·gelu(W_d·n(x) + b_d)`; prompt rows
//! pass untouched, so the prompt's keys and values stay the base model's (D1). No working
//! memory, slots, procedure-book or VQ: the same insertion points and trainable budget as
//! the memory module, without its mechanism. The training graph's twin is
//! `graph::read_adapter`. Buffers are sized at construction: no allocation per token.

use std::ops::Deref;

use super::weights::MemoryWeights;
use super::{MemoryError, matmul_f16, norm_rows};
use crate::model::llama::{BlockHook, RowInfo};

/// GELU, tanh approximation (the one candle's `Tensor::gelu` computes, so that the hook
/// and the training graph agree).
pub(crate) fn gelu(v: f32) -> f32 {
    const SQRT_2_OVER_PI: f32 = 0.797_884_6;
    0.5 * v * (1.0 + (SQRT_2_OVER_PI * v * (1.0 + 0.044_715 * v * v)).tanh())
}

/// The adapter as a [`BlockHook`]. `W` is how the weights are held: a borrow, or an
/// `Arc` for an owner that keeps the hook beside them.
pub struct AdapterHook<W: Deref<Target = MemoryWeights>> {
    w: W,
    /// Rows at positions from `plan_start` on are adapted.
    plan_start: usize,
    xn: Vec<f32>,
    /// The bottleneck (r).
    h: Vec<f32>,
    out: Vec<f32>,
    /// One widened weight row (max(D, r)).
    row: Vec<f32>,
}

impl<W: Deref<Target = MemoryWeights>> AdapterHook<W> {
    /// A hook over the weights of an adapter (an error for a memory module's).
    pub fn new(w: W) -> Result<Self, MemoryError> {
        let c = w.config();
        if !c.is_adapter() {
            return Err(MemoryError::Hook(
                "an adapter hook over a memory module's weights".into(),
            ));
        }
        let (d, r) = (c.hidden, c.adapter_rank);
        Ok(Self {
            plan_start: 0,
            xn: vec![0.0; d],
            h: vec![0.0; r],
            out: vec![0.0; d],
            row: vec![0.0; d.max(r)],
            w,
        })
    }

    /// Starts a new prompt: the plan marker sits at `plan_start`; it and every row after
    /// it are adapted.
    pub fn begin(&mut self, plan_start: usize) {
        self.plan_start = plan_start;
    }

    /// `x ← x + W_o·gelu(W_d·n(x) + b_d)` with adapter layer `i`.
    fn adapt(&mut self, i: usize, x: &mut [f32]) {
        let c = self.w.config();
        let (d, r) = (c.hidden, c.adapter_rank);
        let l = self.w.adapter(i);
        norm_rows(x, d, &mut self.xn);
        matmul_f16(&self.xn, l.w_d, d, r, &mut self.h, &mut self.row);
        for (h, b) in self.h.iter_mut().zip(l.b_d) {
            *h = gelu(*h + b.to_f32());
        }
        matmul_f16(&self.h, l.w_o, r, d, &mut self.out, &mut self.row);
        for (v, o) in x.iter_mut().zip(&self.out) {
            *v += o;
        }
    }
}

impl<W: Deref<Target = MemoryWeights> + Send> BlockHook for AdapterHook<W> {
    fn after_block(&mut self, layer: usize, rows: &[RowInfo], hidden: &mut [f32]) {
        let Some(i) = self.w.config().slot_of(layer) else {
            return;
        };
        let d = self.w.config().hidden;
        for (info, x) in rows.iter().zip(hidden.chunks_exact_mut(d)) {
            if info.pos >= self.plan_start {
                self.adapt(i, x);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gelu_values() {
        // gelu(0) = 0, gelu(x) → x for large x, → 0 for very negative x, and the
        // tanh form's known value at 1 (0.841192).
        assert_eq!(gelu(0.0), 0.0);
        assert!((gelu(10.0) - 10.0).abs() < 1e-5);
        assert!(gelu(-10.0).abs() < 1e-5);
        assert!((gelu(1.0) - 0.841_192).abs() < 1e-5);
    }
}
