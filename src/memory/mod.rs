//! The NeSyPr memory module (DESIGN.md D1-D3): at each memory layer the prompt's hidden
//! states write a working memory M of S slots, every slot is vector-quantized in
//! q = D/d chunks against one shared procedure-book C (K units of dimension d), giving the
//! runtime procedure R, and the plan tokens read M and R through a gated, zero-initialized
//! residual. The equations are in docs/memory.md.
//!
//! `weights` holds the parameters (memory-mapped safetensors), `vq` the nearest-unit
//! search and the EMA update of C, `hook` the allocation-free inference path on the
//! backbone's [`BlockHook`](crate::model::llama::BlockHook), `graph` the same
//! equations as a candle autograd graph for training.
//!
//! A module of [`Kind::Adapter`] is the memory-less baseline in the same places: a
//! residual bottleneck adapter on the reading rows (`adapter`, docs/memory.md), with no
//! working memory, slots, procedure-book or VQ.

pub mod adapter;
pub mod graph;
pub mod hook;
pub mod vq;
pub mod weights;

#[cfg(test)]
pub(crate) mod tests;

pub use adapter::AdapterHook;
pub use hook::MemoryHook;
pub use weights::MemoryWeights;

use serde::{Deserialize, Serialize};

/// Tensors by name, with shape and f32 values (row-major).
pub type NamedTensors = Vec<(String, Vec<usize>, Vec<f32>)>;

/// Epsilon of the weightless RMS normalization the memory module applies to its inputs.
pub const NORM_EPS: f32 = 1e-6;

/// What a bundle's module is: the NeSyPr memory, or the memory-less baseline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// Working memory, procedure-book and VQ (the method).
    #[default]
    Memory,
    /// A residual adapter on the reading rows: the memory-less fine-tuned baseline.
    Adapter,
}

impl Kind {
    /// Whether this is the default kind (left out of manifests, so that bundles written
    /// before the adapter existed read and write unchanged).
    pub fn is_memory(&self) -> bool {
        *self == Kind::Memory
    }
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// The shape of a memory module: which blocks carry it and its sizes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct MemoryConfig {
    /// Decoder blocks (0-based, increasing) after which memory is written and read.
    pub layers: Vec<usize>,
    /// Hidden size D of the base model.
    pub hidden: usize,
    /// Slots S of the working memory.
    pub slots: usize,
    /// Procedure-units K in the procedure-book (at most 256: a code is one byte).
    pub units: usize,
    /// Dimension d of a procedure-unit; D must be a multiple of it.
    pub unit_dim: usize,
    /// Width a of the slot/token attention keys and queries.
    pub key_dim: usize,
    /// Memory or adapter; an adapter has no slots, units, unit_dim or key_dim (all 0).
    #[serde(default, skip_serializing_if = "Kind::is_memory")]
    pub kind: Kind,
    /// Bottleneck width r of an adapter (0 for the memory).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub adapter_rank: usize,
}

/// A memory configuration that cannot work.
#[derive(Debug, thiserror::Error)]
pub enum MemoryError {
    #[error("memory config: {0}")]
    Config(String),
    #[error("memory weights {file}: {msg}")]
    Weights { file: String, msg: String },
    #[error("memory hook: {0}")]
    Hook(String),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

impl MemoryConfig {
    /// An adapter of `rank` after blocks `layers`: none of the memory's sizes (a
    /// [`Kind::Adapter`] has no slots, book or keys; `check` refuses them).
    pub fn adapter(layers: Vec<usize>, hidden: usize, rank: usize) -> Self {
        Self {
            layers,
            hidden,
            slots: 0,
            units: 0,
            unit_dim: 0,
            key_dim: 0,
            kind: Kind::Adapter,
            adapter_rank: rank,
        }
    }

    /// Chunks per slot, q = D/d (0 for an adapter).
    pub fn chunks(&self) -> usize {
        self.hidden.checked_div(self.unit_dim).unwrap_or(0)
    }

    /// Whether this is the memory-less adapter.
    pub fn is_adapter(&self) -> bool {
        self.kind == Kind::Adapter
    }

    /// Trainable parameters per layer (the book, shared by all layers, not counted).
    pub fn parameters_per_layer(&self) -> usize {
        self.tensors()
            .iter()
            .filter(|(name, _)| name.starts_with("mem.0."))
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    }

    /// Checks the config against a base model of `blocks` decoder blocks.
    pub fn check(&self, blocks: usize) -> Result<(), MemoryError> {
        let bad = |m: String| Err(MemoryError::Config(m));
        if self.layers.is_empty() {
            return bad("no memory layers".into());
        }
        if self.layers.windows(2).any(|w| w[0] >= w[1]) {
            return bad(format!("layers {:?} are not increasing", self.layers));
        }
        if let Some(&l) = self.layers.last().filter(|&&l| l >= blocks) {
            return bad(format!("layer {l} but the base model has {blocks} blocks"));
        }
        if self.is_adapter() {
            if self.adapter_rank == 0 {
                return bad("an adapter needs adapter_rank > 0".into());
            }
            if self.slots + self.units + self.unit_dim + self.key_dim > 0 {
                return bad(
                    "an adapter has no slots, units, unit_dim or key_dim (leave them out)".into(),
                );
            }
            return Ok(());
        }
        if self.adapter_rank != 0 {
            return bad("adapter_rank is a setting of kind = \"adapter\"".into());
        }
        if self.slots == 0 || self.key_dim == 0 || self.unit_dim == 0 {
            return bad("slots, key_dim and unit_dim must be positive".into());
        }
        if self.units == 0 || self.units > 256 {
            return bad(format!("units K = {} must be in 1..=256", self.units));
        }
        if !self.hidden.is_multiple_of(self.unit_dim) {
            return bad(format!(
                "hidden size {} is not a multiple of unit_dim {}",
                self.hidden, self.unit_dim
            ));
        }
        Ok(())
    }

    /// The position of decoder block `block` among the memory layers.
    pub fn slot_of(&self, block: usize) -> Option<usize> {
        self.layers.iter().position(|&l| l == block)
    }

    /// Names and shapes of every tensor of a memory module, in a fixed order (per layer,
    /// then the book; an adapter has no book).
    pub fn tensors(&self) -> Vec<(String, Vec<usize>)> {
        let (d, a, s, r) = (self.hidden, self.key_dim, self.slots, self.adapter_rank);
        let mut out = Vec::new();
        if self.is_adapter() {
            for i in 0..self.layers.len() {
                for (name, shape) in [("w_d", vec![d, r]), ("b_d", vec![r]), ("w_o", vec![r, d])] {
                    out.push((format!("mem.{i}.{name}"), shape));
                }
            }
            return out;
        }
        for i in 0..self.layers.len() {
            for (name, shape) in [
                ("slots", vec![s, d]),
                ("w_qw", vec![d, a]),
                ("w_kw", vec![d, a]),
                ("w_vw", vec![d, d]),
                ("w_up", vec![d, d]),
                ("b_up", vec![d]),
                ("w_qr", vec![d, a]),
                ("w_kr", vec![d, a]),
                ("g_o", vec![d]),
                ("b_o", vec![d]),
                ("w_o", vec![d, d]),
            ] {
                out.push((format!("mem.{i}.{name}"), shape));
            }
        }
        out.push(("book".into(), vec![self.units, self.unit_dim]));
        out
    }
}

/// `x / sqrt(mean(x²) + ε)`, row by row (`x` and `out` hold rows of `d`).
pub(crate) fn norm_rows(x: &[f32], d: usize, out: &mut [f32]) {
    for (xr, or) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
        let ms = xr.iter().map(|v| v * v).sum::<f32>() / d as f32;
        let inv = 1.0 / (ms + NORM_EPS).sqrt();
        for (o, v) in or.iter_mut().zip(xr) {
            *o = v * inv;
        }
    }
}

/// `out (n × k) = x (n × m) · w (m × k)`, all row-major.
pub(crate) fn matmul(x: &[f32], w: &[f32], m: usize, k: usize, out: &mut [f32]) {
    for (xr, or) in x.chunks_exact(m).zip(out.chunks_exact_mut(k)) {
        or.fill(0.0);
        for (&xv, wr) in xr.iter().zip(w.chunks_exact(k)) {
            for (o, &wv) in or.iter_mut().zip(wr) {
                *o += xv * wv;
            }
        }
    }
}

/// `out (n × k) = x (n × m) · w (m × k)` for f16 weights, all row-major. Each weight row
/// is widened once into `row` (≥ k floats) and applied to every row of `x`.
pub(crate) fn matmul_f16(
    x: &[f32],
    w: &[half::f16],
    m: usize,
    k: usize,
    out: &mut [f32],
    row: &mut [f32],
) {
    use half::slice::HalfFloatSliceExt;
    out.fill(0.0);
    let row = &mut row[..k];
    for (r, wr) in w.chunks_exact(k).enumerate() {
        wr.convert_to_f32_slice(row);
        for (xr, or) in x.chunks_exact(m).zip(out.chunks_exact_mut(k)) {
            let xv = xr[r];
            for (o, &wv) in or.iter_mut().zip(row.iter()) {
                *o += xv * wv;
            }
        }
    }
}

/// In-place softmax of `x`.
pub(crate) fn softmax(x: &mut [f32]) {
    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for v in x.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    for v in x.iter_mut() {
        *v /= sum;
    }
}

pub(crate) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

#[cfg(test)]
mod unit_tests {
    use super::*;

    fn cfg() -> MemoryConfig {
        MemoryConfig {
            layers: vec![28, 29],
            hidden: 576,
            slots: 8,
            units: 256,
            unit_dim: 32,
            key_dim: 64,
            kind: Kind::Memory,
            adapter_rank: 0,
        }
    }

    #[test]
    fn config_checks() {
        assert!(cfg().check(30).is_ok());
        assert_eq!(cfg().chunks(), 18);
        assert!(cfg().check(29).is_err());
        let mut c = cfg();
        c.unit_dim = 28;
        assert!(c.check(30).is_err());
        let mut c = cfg();
        c.layers = vec![29, 28];
        assert!(c.check(30).is_err());
        let mut c = cfg();
        c.units = 300;
        assert!(c.check(30).is_err());
        // An adapter: a rank, and none of the memory's sizes.
        let adapter = MemoryConfig::adapter(cfg().layers, cfg().hidden, 997);
        assert!(adapter.check(30).is_ok());
        assert_eq!(adapter.chunks(), 0);
        let (mut no_rank, mut slots, mut ranked) = (adapter.clone(), adapter.clone(), cfg());
        no_rank.adapter_rank = 0;
        slots.slots = 8;
        ranked.adapter_rank = 8;
        assert!(no_rank.check(30).is_err());
        assert!(slots.check(30).is_err());
        assert!(ranked.check(30).is_err());
    }

    #[test]
    fn the_adapter_has_about_the_memorys_parameters() {
        // SmolLM2-135M (D = 576), the configs' S = 8, a = 64: the memory has 1 149 120
        // parameters a layer; the adapter of rank 997 has 2·576·997 + 997 = 1 149 541.
        let adapter = MemoryConfig::adapter(cfg().layers, cfg().hidden, 997);
        assert_eq!(cfg().parameters_per_layer(), 1_149_120);
        assert_eq!(adapter.parameters_per_layer(), 1_149_541);
        assert!(adapter.tensors().iter().all(|(n, _)| n != "book"));
    }

    #[test]
    fn matmul_is_row_times_matrix() {
        // [1 2] · [[1 2 3] [4 5 6]] = [9 12 15]
        let w = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let mut out = [0.0; 3];
        matmul(&[1.0, 2.0], &w, 2, 3, &mut out);
        assert_eq!(out, [9.0, 12.0, 15.0]);
        // The f16 product, two rows of x: [1 2] and [0 -1].
        let w16: Vec<half::f16> = w.iter().map(|&v| half::f16::from_f32(v)).collect();
        let (mut out, mut row) = ([0.0; 6], [0.0; 3]);
        matmul_f16(&[1.0, 2.0, 0.0, -1.0], &w16, 2, 3, &mut out, &mut row);
        assert_eq!(out, [9.0, 12.0, 15.0, -4.0, -5.0, -6.0]);
    }
}
