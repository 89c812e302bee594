//! The decoder of the llama (SmolLM2, Llama-3.2) and qwen2 (Qwen2.5) GGUF architectures,
//! run on weights borrowed from the file mapping.
//!
//! Read it as llama2.c's `run.c`: a [`Config`] read from the metadata, a [`Model`] whose
//! matrices are byte ranges of the mapping (only the small norm and bias vectors are
//! copied), a [`Scratch`] that owns every activation buffer, sized once, and one
//! straight-line [`Model::forward`]. A forward pass takes a batch of rows, each a token of
//! some sequence with its own [`KvCache`]: many rows of one sequence is a prefill, one row
//! of each of several sequences is batched decoding (the two contrastive branches). A
//! [`BlockHook`] sees, and may change, the hidden states after every block: that is where
//! the memory module reads the prompt and adds its gated read.

use std::ops::Range;
use std::sync::Arc;

use candle_core::quantized::GgmlDType;
use candle_core::quantized::gguf_file::TensorInfo;
use memmap2::Mmap;
use rayon::prelude::*;

use super::gguf::{GgufError, GgufFile};
use super::kv_cache::KvCache;
use super::quant::{self, ActBlock, BLOCK, Isa, Kernels, Part, WeightType};

/// What can go wrong when loading or running the model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error(transparent)]
    Gguf(#[from] GgufError),
    #[error("{path}: architecture '{arch}' is not supported (llama and qwen2 are)")]
    Architecture { path: String, arch: String },
    #[error("{path}: tensor '{name}' is missing")]
    MissingTensor { path: String, name: String },
    #[error("{path}: tensor '{name}' has shape {got:?}, expected {want:?}")]
    Shape {
        path: String,
        name: String,
        got: Vec<usize>,
        want: Vec<usize>,
    },
    #[error(
        "{path}: tensor '{name}' has type {dtype:?}; supported are Q4_0, Q4_1, Q8_0 for matrices and F32 for vectors (re-quantize the model with llama.cpp's llama-quantize)"
    )]
    TensorType {
        path: String,
        name: String,
        dtype: GgmlDType,
    },
    #[error("{path}: unsupported configuration: {reason}")]
    Config { path: String, reason: String },
    #[error("token id {token} is outside the vocabulary of {vocab}")]
    Token { token: u32, vocab: usize },
    #[error("sequence {seq}: {need} more positions do not fit its KV cache ({left} left)")]
    CacheFull {
        seq: usize,
        need: usize,
        left: usize,
    },
    #[error(
        "batch of {rows} rows over {seqs} sequences exceeds the scratch ({max_rows} rows, {max_seqs} sequences)"
    )]
    BatchTooLarge {
        rows: usize,
        seqs: usize,
        max_rows: usize,
        max_seqs: usize,
    },
    #[error("bad batch: {0}")]
    Batch(String),
    #[error("cannot start the thread pool: {0}")]
    Threads(String),
}

/// How rotary embeddings pair the dimensions of a head.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RopeStyle {
    /// Pairs (2i, 2i+1): llama GGUFs, whose q/k rows the converter permuted for it.
    Interleaved,
    /// Pairs (i, i + d/2): qwen2.
    Halves,
}

/// The shape of the model, read from the GGUF metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    pub arch: String,
    pub layers: usize,
    pub hidden: usize,
    pub ffn: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub vocab: usize,
    pub rope_base: f32,
    pub rope_style: RopeStyle,
    pub rms_eps: f32,
    pub context_length: usize,
}

impl Config {
    pub fn read(g: &GgufFile) -> Result<Self, ModelError> {
        let path = g.path().display().to_string();
        let arch = g.string("general.architecture")?.to_owned();
        let rope_style = match arch.as_str() {
            "llama" => RopeStyle::Interleaved,
            "qwen2" => RopeStyle::Halves,
            _ => return Err(ModelError::Architecture { path, arch }),
        };
        let key = |k: &str| format!("{arch}.{k}");
        let hidden = g.usize(&key("embedding_length"))?;
        let heads = g.usize(&key("attention.head_count"))?;
        let kv_heads = g.usize(&key("attention.head_count_kv")).unwrap_or(heads);
        let bad = |reason: String| ModelError::Config {
            path: path.clone(),
            reason,
        };
        if heads == 0 || kv_heads == 0 || heads % kv_heads != 0 || hidden % heads != 0 {
            return Err(bad(format!(
                "{heads} heads, {kv_heads} KV heads, hidden {hidden}"
            )));
        }
        let head_dim = g
            .usize(&key("attention.key_length"))
            .unwrap_or(hidden / heads);
        if !head_dim.is_multiple_of(2) || head_dim > MAX_HEAD_DIM {
            return Err(bad(format!(
                "head dimension {head_dim} (even, at most {MAX_HEAD_DIM})"
            )));
        }
        if let Ok(d) = g.usize(&key("rope.dimension_count"))
            && d != head_dim
        {
            return Err(bad(format!(
                "partial rotary embedding ({d} of {head_dim} dimensions)"
            )));
        }
        Ok(Self {
            layers: g.usize(&key("block_count"))?,
            hidden,
            ffn: g.usize(&key("feed_forward_length"))?,
            heads,
            kv_heads,
            head_dim,
            vocab: g.array("tokenizer.ggml.tokens")?.len(),
            rope_base: g.f32(&key("rope.freq_base")).unwrap_or(10_000.0),
            rope_style,
            rms_eps: g
                .f32(&key("attention.layer_norm_rms_epsilon"))
                .unwrap_or(1e-5),
            context_length: g.usize(&key("context_length"))?,
            arch,
        })
    }

    pub fn q_dim(&self) -> usize {
        self.heads * self.head_dim
    }

    pub fn kv_dim(&self) -> usize {
        self.kv_heads * self.head_dim
    }
}

/// The largest head dimension the attention kernel's stack accumulator holds.
const MAX_HEAD_DIM: usize = 256;

/// A weight matrix: `rows × cols` blocks at `range` of the mapping.
#[derive(Debug, Clone)]
pub(crate) struct Matrix {
    pub ty: WeightType,
    pub range: Range<usize>,
    pub rows: usize,
    pub cols: usize,
}

struct Layer {
    attn_norm: Vec<f32>,
    wq: Matrix,
    wk: Matrix,
    wv: Matrix,
    wo: Matrix,
    /// qwen2 only.
    bias: Option<[Vec<f32>; 3]>,
    ffn_norm: Vec<f32>,
    w_gate: Matrix,
    w_up: Matrix,
    w_down: Matrix,
}

/// One row of a batch: a token of sequence `seq` (an index into the caches passed to
/// [`Model::forward`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Row {
    pub seq: usize,
    pub token: u32,
}

/// Where a row of the running batch sits: its sequence and position.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RowInfo {
    pub seq: usize,
    pub pos: usize,
}

/// Sees the hidden states (`rows × hidden`, row-major) after decoder block `layer`, and
/// may change them: the memory module's write (reading the prompt's states) and gated read
/// (adding to the plan tokens' states) go here. `()` is the hook that does nothing.
pub trait BlockHook: Send {
    fn after_block(&mut self, layer: usize, rows: &[RowInfo], hidden: &mut [f32]);
}

impl BlockHook for () {
    fn after_block(&mut self, _: usize, _: &[RowInfo], _: &mut [f32]) {}
}

/// Every activation buffer of a forward pass, allocated once for up to `max_rows` rows of
/// up to `max_seqs` sequences.
pub struct Scratch {
    max_rows: usize,
    max_seqs: usize,
    rows: Vec<RowInfo>,
    /// The rows whose logits are computed: the last `tail` of each sequence.
    logit_rows: Vec<usize>,
    /// Next position of each sequence while the batch is placed.
    next: Vec<usize>,
    x: Vec<f32>,
    xb: Vec<f32>,
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    att: Vec<f32>,
    gate: Vec<f32>,
    up: Vec<f32>,
    act: Vec<ActBlock>,
    rope: Vec<f32>,
    logits: Vec<f32>,
}

impl Scratch {
    pub fn max_rows(&self) -> usize {
        self.max_rows
    }

    /// The logits of the last forward pass, `vocab` per sequence.
    pub fn logits(&self) -> &[f32] {
        &self.logits
    }
}

/// A llama/qwen2 decoder over a mapped GGUF.
pub struct Model {
    cfg: Config,
    mmap: Arc<Mmap>,
    embed: Matrix,
    output: Matrix,
    output_norm: Vec<f32>,
    layers: Vec<Layer>,
    /// Inverse rotary frequencies, `head_dim / 2`.
    inv_freq: Vec<f32>,
    kernels: Kernels,
    pool: rayon::ThreadPool,
}

impl Model {
    /// Loads the decoder of `gguf`, running on `threads` threads with the fastest kernels
    /// the CPU supports.
    pub fn load(gguf: &GgufFile, threads: usize) -> Result<Self, ModelError> {
        Self::load_with(gguf, threads, Kernels::detect())
    }

    /// As [`Model::load`], with chosen kernels (the scalar ones, to compare).
    pub fn load_with(
        gguf: &GgufFile,
        threads: usize,
        kernels: Kernels,
    ) -> Result<Self, ModelError> {
        let cfg = Config::read(gguf)?;
        let l = Loader { g: gguf };
        let d = cfg.hidden;
        let embed = l.matrix("token_embd.weight", cfg.vocab, d)?;
        let output = match l.info("output.weight") {
            Some(_) => l.matrix("output.weight", cfg.vocab, d)?,
            None => embed.clone(),
        };
        let mut layers = Vec::with_capacity(cfg.layers);
        for i in 0..cfg.layers {
            let n = |s: &str| format!("blk.{i}.{s}");
            let bias = if cfg.arch == "qwen2" {
                Some([
                    l.vector(&n("attn_q.bias"), cfg.q_dim())?,
                    l.vector(&n("attn_k.bias"), cfg.kv_dim())?,
                    l.vector(&n("attn_v.bias"), cfg.kv_dim())?,
                ])
            } else {
                None
            };
            layers.push(Layer {
                attn_norm: l.vector(&n("attn_norm.weight"), d)?,
                wq: l.matrix(&n("attn_q.weight"), cfg.q_dim(), d)?,
                wk: l.matrix(&n("attn_k.weight"), cfg.kv_dim(), d)?,
                wv: l.matrix(&n("attn_v.weight"), cfg.kv_dim(), d)?,
                wo: l.matrix(&n("attn_output.weight"), d, cfg.q_dim())?,
                bias,
                ffn_norm: l.vector(&n("ffn_norm.weight"), d)?,
                w_gate: l.matrix(&n("ffn_gate.weight"), cfg.ffn, d)?,
                w_up: l.matrix(&n("ffn_up.weight"), cfg.ffn, d)?,
                w_down: l.matrix(&n("ffn_down.weight"), d, cfg.ffn)?,
            });
        }
        let inv_freq = l.inv_freq(&cfg)?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.max(1))
            .build()
            .map_err(|e| ModelError::Threads(e.to_string()))?;
        Ok(Self {
            output_norm: l.vector("output_norm.weight", d)?,
            cfg,
            mmap: gguf.mmap().clone(),
            embed,
            output,
            layers,
            inv_freq,
            kernels,
            pool,
        })
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    pub fn kernels(&self) -> &Kernels {
        &self.kernels
    }

    /// Scratch buffers for batches of up to `max_rows` rows over up to `max_seqs` sequences.
    pub fn scratch(&self, max_rows: usize, max_seqs: usize) -> Scratch {
        self.scratch_tail(max_rows, max_seqs, 1)
    }

    /// [`Model::scratch`] with room for the logits after each of the last `tail` rows of
    /// every sequence ([`Model::forward_tail`]: checking draft tokens).
    pub fn scratch_tail(&self, max_rows: usize, max_seqs: usize, tail: usize) -> Scratch {
        let c = &self.cfg;
        let (r, widest) = (max_rows.max(1), c.hidden.max(c.q_dim()).max(c.ffn));
        Scratch {
            max_rows: r,
            max_seqs: max_seqs.max(1),
            rows: Vec::with_capacity(r),
            logit_rows: Vec::with_capacity(max_seqs.max(1) * tail.max(1)),
            next: Vec::with_capacity(max_seqs.max(1)),
            x: vec![0.0; r * c.hidden],
            xb: vec![0.0; r * c.hidden.max(c.q_dim())],
            q: vec![0.0; r * c.q_dim()],
            k: vec![0.0; r * c.kv_dim()],
            v: vec![0.0; r * c.kv_dim()],
            att: vec![0.0; r * c.q_dim()],
            gate: vec![0.0; r * c.ffn],
            up: vec![0.0; r * c.ffn],
            act: vec![ActBlock::default(); r * widest / BLOCK],
            rope: vec![0.0; r * c.head_dim],
            logits: Vec::with_capacity(max_seqs.max(1) * tail.max(1) * c.vocab),
        }
    }

    fn bytes(&self, m: &Matrix) -> &[u8] {
        &self.mmap[m.range.clone()]
    }

    /// `out (rows × m.rows) = x (rows × m.cols, quantized in act) · mᵀ`.
    fn matmul(&self, m: &Matrix, rows: usize, act: &[ActBlock], out: &mut [f32]) {
        let kb = m.cols / BLOCK;
        quant::matmul(
            &self.kernels,
            m.ty,
            self.bytes(m),
            (rows, m.rows, m.cols),
            &act[..rows * kb],
            &mut out[..rows * m.rows],
        );
    }

    /// Several matrices of the same input (all with `cols` equal) in one fused pass.
    fn matmul_shared<const N: usize>(
        &self,
        rows: usize,
        act: &[ActBlock],
        ms: [&Matrix; N],
        outs: [&mut Vec<f32>; N],
    ) {
        let k = ms[0].cols;
        let mut parts = ms.iter().zip(outs).map(|(m, out)| Part {
            ty: m.ty,
            w: self.bytes(m),
            out: &mut out[..rows * m.rows],
        });
        let mut parts: [Part; N] = std::array::from_fn(|_| parts.next().expect("N parts"));
        quant::matmul_fused(
            &self.kernels,
            (rows, k),
            &act[..rows * k / BLOCK],
            &mut parts,
        );
    }

    /// Runs `batch` through the decoder, appending each row's keys and values to the
    /// cache of its sequence (`caches[row.seq]`; rows of one sequence in order). Every
    /// cache must receive at least one row. If `logits`, `scratch.logits()` then holds the
    /// next-token logits after the last row of each sequence, in cache order.
    pub fn forward(
        &self,
        scratch: &mut Scratch,
        batch: &[Row],
        caches: &mut [&mut KvCache],
        hook: &mut dyn BlockHook,
        logits: bool,
    ) -> Result<(), ModelError> {
        self.forward_tail(scratch, batch, caches, hook, usize::from(logits))
    }

    /// [`Model::forward`] with the logits after each of the last `tail` rows of every
    /// sequence (each must have that many rows): `scratch.logits()` then holds `tail` rows
    /// of `vocab` per sequence, in cache order, then row order. A decoding step that checks
    /// draft tokens reads the model's choice after each of them from one pass.
    pub fn forward_tail(
        &self,
        scratch: &mut Scratch,
        batch: &[Row],
        caches: &mut [&mut KvCache],
        hook: &mut dyn BlockHook,
        tail: usize,
    ) -> Result<(), ModelError> {
        let (n, seqs) = (batch.len(), caches.len());
        if n > scratch.max_rows || seqs > scratch.max_seqs {
            return Err(ModelError::BatchTooLarge {
                rows: n,
                seqs,
                max_rows: scratch.max_rows,
                max_seqs: scratch.max_seqs,
            });
        }
        scratch.logit_rows.clear();
        if tail > 0 {
            for seq in 0..seqs {
                let first = scratch.logit_rows.len();
                let rows = batch.iter().enumerate().filter(|(_, r)| r.seq == seq);
                scratch
                    .logit_rows
                    .extend(rows.rev().take(tail).map(|(i, _)| i));
                if scratch.logit_rows.len() - first != tail {
                    return Err(ModelError::Batch(format!(
                        "logits after the last {tail} rows of sequence {seq}, which has fewer"
                    )));
                }
                scratch.logit_rows[first..].reverse();
            }
        }
        self.place_rows(scratch, batch, caches)?;
        self.pool.install(|| self.run(scratch, caches, hook));
        Ok(())
    }

    /// Checks the batch, reserves its positions in the caches and fills `scratch.rows` and
    /// the embeddings in `scratch.x`.
    fn place_rows(
        &self,
        s: &mut Scratch,
        batch: &[Row],
        caches: &mut [&mut KvCache],
    ) -> Result<(), ModelError> {
        let c = &self.cfg;
        for r in batch {
            if r.token as usize >= c.vocab {
                return Err(ModelError::Token {
                    token: r.token,
                    vocab: c.vocab,
                });
            }
            if r.seq >= caches.len() {
                return Err(ModelError::Batch(format!(
                    "row of sequence {} but only {} caches",
                    r.seq,
                    caches.len()
                )));
            }
        }
        for (seq, cache) in caches.iter().enumerate() {
            let count = batch.iter().filter(|r| r.seq == seq).count();
            if count == 0 {
                return Err(ModelError::Batch(format!("sequence {seq} has no row")));
            }
            if cache.kv_dim() != c.kv_dim() {
                return Err(ModelError::Batch(format!(
                    "cache {seq} belongs to another model"
                )));
            }
            if count > cache.remaining() {
                return Err(ModelError::CacheFull {
                    seq,
                    need: count,
                    left: cache.remaining(),
                });
            }
        }
        s.rows.clear();
        s.next.clear();
        for (seq, cache) in caches.iter_mut().enumerate() {
            let count = batch.iter().filter(|r| r.seq == seq).count();
            let toks = batch.iter().filter(|r| r.seq == seq).map(|r| r.token);
            // Capacity was checked above.
            s.next.push(cache.append(toks, count).unwrap_or(0));
        }
        for (i, r) in batch.iter().enumerate() {
            s.rows.push(RowInfo {
                seq: r.seq,
                pos: s.next[r.seq],
            });
            s.next[r.seq] += 1;
            let row = &mut s.x[i * c.hidden..(i + 1) * c.hidden];
            let rb = self.embed.ty.row_bytes(c.hidden);
            let at = r.token as usize * rb;
            quant::dequantize_row(self.embed.ty, &self.bytes(&self.embed)[at..at + rb], row);
        }
        Ok(())
    }

    /// The decoder over the placed rows; the logits after the rows of `s.logit_rows`.
    fn run(&self, s: &mut Scratch, caches: &mut [&mut KvCache], hook: &mut dyn BlockHook) {
        let c = &self.cfg;
        let (n, d, hd) = (s.rows.len(), c.hidden, c.head_dim);
        let (qd, kvd) = (c.q_dim(), c.kv_dim());
        // Rotary tables of each row: cos in the first half, sin in the second.
        for (r, info) in s.rows.iter().enumerate() {
            let t = &mut s.rope[r * hd..(r + 1) * hd];
            let (cos, sin) = t.split_at_mut(hd / 2);
            for (i, f) in self.inv_freq.iter().enumerate() {
                let (sn, cs) = (info.pos as f32 * f).sin_cos();
                cos[i] = cs;
                sin[i] = sn;
            }
        }
        for (li, layer) in self.layers.iter().enumerate() {
            // Attention.
            rms_norm_rows(
                &s.x[..n * d],
                &layer.attn_norm,
                c.rms_eps,
                &mut s.xb[..n * d],
            );
            quant::quantize_act(&s.xb[..n * d], &mut s.act[..n * d / BLOCK]);
            self.matmul_shared(
                n,
                &s.act,
                [&layer.wq, &layer.wk, &layer.wv],
                [&mut s.q, &mut s.k, &mut s.v],
            );
            if let Some([bq, bk, bv]) = &layer.bias {
                add_rows(&mut s.q[..n * qd], bq);
                add_rows(&mut s.k[..n * kvd], bk);
                add_rows(&mut s.v[..n * kvd], bv);
            }
            for r in 0..n {
                let t = &s.rope[r * hd..(r + 1) * hd];
                rope(&mut s.q[r * qd..(r + 1) * qd], t, c.rope_style);
                rope(&mut s.k[r * kvd..(r + 1) * kvd], t, c.rope_style);
                let info = s.rows[r];
                let (kc, vc) = caches[info.seq].slot_mut(li, info.pos);
                kc.copy_from_slice(&s.k[r * kvd..(r + 1) * kvd]);
                vc.copy_from_slice(&s.v[r * kvd..(r + 1) * kvd]);
            }
            self.attention(li, s, caches);
            quant::quantize_act(&s.att[..n * qd], &mut s.act[..n * qd / BLOCK]);
            self.matmul(&layer.wo, n, &s.act, &mut s.xb);
            add(&mut s.x[..n * d], &s.xb[..n * d]);
            // Feed-forward (SwiGLU).
            rms_norm_rows(
                &s.x[..n * d],
                &layer.ffn_norm,
                c.rms_eps,
                &mut s.xb[..n * d],
            );
            quant::quantize_act(&s.xb[..n * d], &mut s.act[..n * d / BLOCK]);
            self.matmul_shared(
                n,
                &s.act,
                [&layer.w_gate, &layer.w_up],
                [&mut s.gate, &mut s.up],
            );
            for (g, u) in s.gate[..n * c.ffn].iter_mut().zip(&s.up) {
                *g = *g / (1.0 + exp(-*g)) * u;
            }
            quant::quantize_act(&s.gate[..n * c.ffn], &mut s.act[..n * c.ffn / BLOCK]);
            self.matmul(&layer.w_down, n, &s.act, &mut s.xb);
            add(&mut s.x[..n * d], &s.xb[..n * d]);
            hook.after_block(li, &s.rows, &mut s.x[..n * d]);
        }
        s.logits.clear();
        let m = s.logit_rows.len();
        if m == 0 {
            return;
        }
        for (j, &r) in s.logit_rows.iter().enumerate() {
            rms_norm_rows(
                &s.x[r * d..(r + 1) * d],
                &self.output_norm,
                c.rms_eps,
                &mut s.xb[j * d..(j + 1) * d],
            );
        }
        quant::quantize_act(&s.xb[..m * d], &mut s.act[..m * d / BLOCK]);
        s.logits.resize(m * c.vocab, 0.0);
        self.matmul(&self.output, m, &s.act, &mut s.logits);
    }

    /// Causal grouped-query attention of every row over its cache, with a softmax that is
    /// online across chunks of positions (no score buffer beyond a chunk). A few rows (a
    /// decode step) run one task per (row, head); more rows (a prefill chunk) one task per
    /// group of consecutive rows, whose query heads that read the same KV head take each
    /// chunk of keys and values together (read from memory once, then from L1). Each
    /// query's arithmetic is the same either way.
    fn attention(&self, layer: usize, s: &mut Scratch, caches: &[&mut KvCache]) {
        let c = &self.cfg;
        let (hd, qd, heads) = (c.head_dim, c.q_dim(), c.heads);
        let group = c.heads / c.kv_heads;
        let kv = |seq: usize, len: usize, kv_head: usize| Kv {
            seg: caches[seq].segments(layer, len),
            kt: caches[seq].key_columns(layer),
            at: kv_head * hd,
            kv_dim: c.kv_dim(),
            scale: 1.0 / (hd as f32).sqrt(),
        };
        let (rows, q) = (&s.rows, &s.q);
        let n = rows.len();
        let isa = self.kernels.isa();
        if n <= quant::MAX_ROWS {
            s.att[..n * qd]
                .par_chunks_mut(hd)
                .enumerate()
                .for_each(|(i, out)| {
                    let (r, h) = (i / heads, i % heads);
                    let info = rows[r];
                    let query = Query {
                        q: &q[r * qd + h * hd..r * qd + (h + 1) * hd],
                        n: info.pos + 1,
                    };
                    attend::<1>(isa, &kv(info.seq, info.pos + 1, h / group), &[query], out);
                });
            return;
        }
        let per_task = (MAX_QUERIES / group).max(1);
        s.att[..n * qd]
            .par_chunks_mut(per_task * qd)
            .enumerate()
            .for_each(|(t, out)| {
                let r0 = t * per_task;
                let mine = &rows[r0..r0 + out.len() / qd];
                // Runs of rows of one sequence (a prefill chunk is one run).
                let mut a = 0;
                while a < mine.len() {
                    let seq = mine[a].seq;
                    let b = a + mine[a..].iter().take_while(|r| r.seq == seq).count();
                    let len = mine[a..b].iter().map(|r| r.pos + 1).max().unwrap_or(0);
                    for g in 0..c.kv_heads {
                        let mut queries = [Query { q: &[], n: 0 }; MAX_QUERIES];
                        let mut at = [0usize; MAX_QUERIES];
                        let mut count = 0;
                        for (i, info) in mine.iter().enumerate().take(b).skip(a) {
                            for h in g * group..(g + 1) * group {
                                if count == MAX_QUERIES {
                                    attend_into(isa, &kv(seq, len, g), &queries, &at, out);
                                    count = 0;
                                }
                                let r = r0 + i;
                                queries[count] = Query {
                                    q: &q[r * qd + h * hd..r * qd + (h + 1) * hd],
                                    n: info.pos + 1,
                                };
                                at[count] = i * qd + h * hd;
                                count += 1;
                            }
                        }
                        attend_into(isa, &kv(seq, len, g), &queries[..count], &at, out);
                    }
                    a = b;
                }
            });
    }
}

/// Positions whose scores are computed before their softmax weights: the running maximum
/// (and the accumulator's rescale) changes once per chunk, not per position.
const SCORE_CHUNK: usize = 32;

/// Query heads one attention pass takes at once (several rows × the heads of a KV head).
const MAX_QUERIES: usize = 16;

/// One KV head of a cache: its keys and values, in the cache's segments (a shared
/// prefix's parent, the prefix, the cache's own positions).
struct Kv<'a> {
    seg: [(&'a [f32], &'a [f32]); 3],
    /// The segments' keys transposed, with their strides, where kept (`(&[], 0)` if not):
    /// element c of position j of segment i at `kt[i].0[c · kt[i].1 + j]`.
    kt: [(&'a [f32], usize); 3],
    /// Offset of the KV head in a cache row.
    at: usize,
    kv_dim: usize,
    scale: f32,
}

impl Kv<'_> {
    /// Positions held (every segment).
    fn len(&self) -> usize {
        self.seg.iter().map(|s| s.0.len()).sum::<usize>() / self.kv_dim
    }

    /// The positions each segment spans, `start..end`, in order.
    #[inline(always)]
    fn spans(&self) -> [std::ops::Range<usize>; 3] {
        let mut start = 0;
        self.seg.map(|(k, _)| {
            let s = start;
            start += k.len() / self.kv_dim;
            s..start
        })
    }

    /// The segment holding position `p` (its index), and the positions it spans.
    #[cfg(target_arch = "x86_64")]
    fn segment_of(&self, p: usize) -> (usize, usize, usize) {
        let spans = self.spans();
        let end = spans[2].end;
        spans
            .into_iter()
            .enumerate()
            .find(|(_, s)| p < s.end)
            .map_or((2, end, end), |(i, s)| (i, s.start, s.end))
    }

    /// The key and value of this KV head (`hd` wide) at position `p`.
    #[inline(always)]
    fn row(&self, p: usize, hd: usize) -> (&[f32], &[f32]) {
        let [(ak, av), (bk, bv), (ck, cv)] = self.seg;
        let o = p * self.kv_dim;
        let (k, v, o) = if o < ak.len() {
            (ak, av, o)
        } else if o - ak.len() < bk.len() {
            (bk, bv, o - ak.len())
        } else {
            (ck, cv, o - ak.len() - bk.len())
        };
        let o = o + self.at;
        (&k[o..o + hd], &v[o..o + hd])
    }
}

/// A query head that attends to the first `n` positions of a [`Kv`].
#[derive(Clone, Copy)]
struct Query<'a> {
    q: &'a [f32],
    n: usize,
}

/// [`attend`] of `queries`, query `i`'s result written to `out[at[i]..at[i] + hd]`.
fn attend_into(isa: Isa, kv: &Kv, queries: &[Query], at: &[usize], out: &mut [f32]) {
    if queries.is_empty() {
        return;
    }
    let hd = queries[0].q.len();
    let mut res = [0f32; MAX_QUERIES * MAX_HEAD_DIM];
    attend::<MAX_QUERIES>(isa, kv, queries, &mut res[..queries.len() * hd]);
    for (i, r) in res.chunks_exact(hd).take(queries.len()).enumerate() {
        out[at[i]..at[i] + hd].copy_from_slice(r);
    }
}

/// [`attend_heads`], compiled again with AVX-512 or AVX2 and FMA where the CPU has them,
/// and specialized for 64-dimensional heads (SmolLM2, Qwen2.5, Llama-3.2), whose
/// accumulators then have a fixed size. Every build gives the same bits (no reordering of
/// float operations is allowed to the compiler).
fn attend<const NQ: usize>(isa: Isa, kv: &Kv, queries: &[Query], out: &mut [f32]) {
    let d64 = queries.first().is_some_and(|q| q.q.len() == 64);
    #[cfg(target_arch = "x86_64")]
    match isa {
        // SAFETY: these kernels are chosen only where AVX-512 F (and AVX2, FMA) run.
        Isa::Avx512Vnni => unsafe {
            return if d64 {
                attend_avx512::<64, NQ>(kv, queries, out)
            } else {
                attend_avx512::<0, NQ>(kv, queries, out)
            };
        },
        // SAFETY: non-scalar kernels on x86-64 are chosen only where AVX2 and FMA run.
        Isa::Avx2 => unsafe {
            return if d64 {
                attend_avx2::<64, NQ>(kv, queries, out)
            } else {
                attend_avx2::<0, NQ>(kv, queries, out)
            };
        },
        _ => {}
    }
    let _ = isa;
    if d64 {
        attend_heads::<64, NQ>(kv, queries, out, &mut ByQuery)
    } else {
        attend_heads::<0, NQ>(kv, queries, out, &mut ByQuery)
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn attend_avx2<const HD: usize, const NQ: usize>(
    kv: &Kv,
    queries: &[Query],
    out: &mut [f32],
) {
    attend_heads::<HD, NQ>(kv, queries, out, &mut ByQuery);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn attend_avx512<const HD: usize, const NQ: usize>(
    kv: &Kv,
    queries: &[Query],
    out: &mut [f32],
) {
    if HD == 64 && queries.len() >= WIDE_QUERIES {
        let mut wide = Transposed::<64> {
            kt: [[0.0; SCORE_CHUNK]; 64],
        };
        attend_heads::<HD, NQ>(kv, queries, out, &mut wide);
    } else {
        attend_heads::<HD, NQ>(kv, queries, out, &mut ByQuery);
    }
}

/// Queries from which a chunk's keys are transposed once for all of them (a prefill
/// group: several rows × the query heads of a KV head).
#[cfg(target_arch = "x86_64")]
const WIDE_QUERIES: usize = 8;

/// How [`attend_heads`] computes the scores q·k / √hd of a chunk of positions: each must be
/// `dot(q, k) · scale` to the bit, so that logits do not depend on the path.
trait ChunkScores {
    /// Fills `st[i].scores[p - c0]` for every query `i` and position `p` in
    /// `c0..c1.min(queries[i].n)`.
    fn scores(&mut self, kv: &Kv, queries: &[Query], st: &mut [Online], c0: usize, c1: usize);
}

/// Query by query, position by position, with [`dot`].
struct ByQuery;

impl ChunkScores for ByQuery {
    #[inline(always)]
    fn scores(&mut self, kv: &Kv, queries: &[Query], st: &mut [Online], c0: usize, c1: usize) {
        for (q, o) in queries.iter().zip(st.iter_mut()) {
            let hd = q.q.len();
            for p in c0..c1.min(q.n) {
                o.scores[p - c0] = dot(q.q, kv.row(p, hd).0) * kv.scale;
            }
        }
    }
}

/// The chunk's keys transposed once (`kt[d][p - c0]`: copied from a segment that kept
/// them transposed, else by AVX-512 gathers), then 16
/// positions per register for each query: lane p accumulates dimension 8c + j into the
/// accumulator of j, c in order, and the 8 accumulators are added in order, which are
/// [`dot`]'s products, lanes and order of additions (its sum of the lanes starts from
/// −0.0, and −0.0 + x = x). So every score is bit-identical to [`ByQuery`]'s, with no
/// horizontal sum per position and one read of the keys for all the queries.
#[cfg(target_arch = "x86_64")]
struct Transposed<const HD: usize> {
    kt: [[f32; SCORE_CHUNK]; HD],
}

#[cfg(target_arch = "x86_64")]
impl<const HD: usize> ChunkScores for Transposed<HD> {
    #[inline(always)]
    fn scores(&mut self, kv: &Kv, queries: &[Query], st: &mut [Online], c0: usize, c1: usize) {
        use std::arch::x86_64::*;
        const LANES: usize = 16;
        let kt = &mut self.kt;
        let mut p = c0;
        while p < c1 {
            let (i, start, end) = kv.segment_of(p);
            let (cols, stride) = kv.kt[i];
            if p + LANES <= c1.min(end) && !cols.is_empty() {
                // The segment kept its keys transposed: 16 positions of a key element
                // lie side by side.
                for (d, col) in kt.iter_mut().enumerate() {
                    let at = (kv.at + d) * stride + p - start;
                    col[p - c0..p - c0 + LANES].copy_from_slice(&cols[at..at + LANES]);
                }
                p += LANES;
            } else if p + LANES <= c1.min(end) {
                let seg = kv.seg[i].0;
                let at = (p - start) * kv.kv_dim + kv.at;
                // Row p + 15 lies in the segment, so every gathered element does.
                let rows = &seg[at..at + (LANES - 1) * kv.kv_dim + HD];
                // SAFETY: the instances that reach here run with AVX-512 F (only
                // `attend_avx512` builds them); every index below addresses `rows`.
                unsafe {
                    let step = _mm512_set1_epi32(kv.kv_dim as i32);
                    let idx = _mm512_mullo_epi32(
                        _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
                        step,
                    );
                    for (d, col) in kt.iter_mut().enumerate() {
                        let v = _mm512_i32gather_ps::<4>(idx, rows.as_ptr().add(d));
                        _mm512_storeu_ps(col.as_mut_ptr().add(p - c0), v);
                    }
                }
                p += LANES;
            } else {
                let k = kv.row(p, HD).0;
                for (col, &x) in kt.iter_mut().zip(k) {
                    col[p - c0] = x;
                }
                p += 1;
            }
        }
        for (q, o) in queries.iter().zip(st.iter_mut()) {
            let Ok(qa) = <&[f32; HD]>::try_from(q.q) else {
                ByQuery.scores(kv, std::slice::from_ref(q), std::slice::from_mut(o), c0, c1);
                continue;
            };
            let blocks = c1.min(q.n).saturating_sub(c0).div_ceil(LANES);
            for b in 0..blocks {
                // SAFETY: AVX-512 F as above; `scores` holds SCORE_CHUNK = 2 × LANES.
                unsafe {
                    let mut a = [_mm512_setzero_ps(); 8];
                    for c in 0..HD / 8 {
                        for (j, aj) in a.iter_mut().enumerate() {
                            let k = _mm512_loadu_ps(kt[8 * c + j].as_ptr().add(LANES * b));
                            *aj =
                                _mm512_add_ps(*aj, _mm512_mul_ps(_mm512_set1_ps(qa[8 * c + j]), k));
                        }
                    }
                    let mut s = a[0];
                    for aj in &a[1..] {
                        s = _mm512_add_ps(s, *aj);
                    }
                    let s = _mm512_mul_ps(s, _mm512_set1_ps(kv.scale));
                    _mm512_storeu_ps(o.scores.as_mut_ptr().add(LANES * b), s);
                }
            }
        }
    }
}

/// softmax(q·K / √hd) · V of each query (at most `NQ`) over its positions
/// `0..n`, in chunks of [`SCORE_CHUNK`] absolute positions, so that the result does not
/// depend on where the prefix ends; query `i`'s result goes to `out[i·hd..(i + 1)·hd]`.
/// A chunk's keys and values are read from memory once for all the queries (then from L1);
/// each query's arithmetic is that of the query alone, and `scores` computes a chunk's
/// scores (either way to the same bits). `HD` is the head dimension when known at compile
/// time, 0 otherwise.
#[inline(always)]
fn attend_heads<const HD: usize, const NQ: usize>(
    kv: &Kv,
    queries: &[Query],
    out: &mut [f32],
    scores: &mut impl ChunkScores,
) {
    let nq = queries.len();
    assert!(nq <= NQ);
    let Some(first) = queries.first() else {
        return;
    };
    let hd = if HD == 0 { first.q.len() } else { HD };
    let n = queries.iter().map(|q| q.n).max().unwrap_or(0);
    assert!(n <= kv.len());
    let mut st = [Online {
        acc: [0.0; MAX_HEAD_DIM],
        scores: [0.0; SCORE_CHUNK],
        max: f32::NEG_INFINITY,
        sum: 0.0,
    }; NQ];
    let st = &mut st[..nq];
    for c0 in (0..n).step_by(SCORE_CHUNK) {
        let c1 = (c0 + SCORE_CHUNK).min(n);
        scores.scores(kv, queries, st, c0, c1);
        for (q, o) in queries.iter().zip(st.iter_mut()) {
            let len = q.n.saturating_sub(c0).min(SCORE_CHUNK);
            let sc = &mut o.scores[..len];
            let cmax = chunk_max(sc);
            if cmax > o.max {
                let shrink = exp(o.max - cmax);
                o.sum *= shrink;
                o.acc[..hd].iter_mut().for_each(|a| *a *= shrink);
                o.max = cmax;
            }
            let max = o.max;
            sc.iter_mut().for_each(|v| *v = exp(*v - max));
            // Past the query's last position a weight of +0 leaves its sum as it is (the
            // sum is never −0), so the loop below needs no bound per query.
            o.scores[len..].fill(0.0);
        }
        // Each query's weights are summed in position order, as one fold would; the
        // queries take turns, so that their additions overlap instead of waiting on one
        // another.
        for p in 0..c1 - c0 {
            for o in st.iter_mut() {
                o.sum += o.scores[p];
            }
        }
        // Two queries at a time, so that their accumulators stay in registers and their
        // additions overlap (the chunk's values stay in L1 for the next pair); each query
        // adds its positions in order, as alone.
        for (qs, os) in queries.chunks(2).zip(st.chunks_mut(2)) {
            match os {
                [o0, o1] => {
                    let end = |q: &Query| c1.min(q.n).max(c0);
                    let (e0, e1) = (end(&qs[0]), end(&qs[1]));
                    let both = e0.min(e1);
                    let (mut a0, mut a1) = ([0f32; MAX_HEAD_DIM], [0f32; MAX_HEAD_DIM]);
                    let (a0, a1) = (&mut a0[..hd], &mut a1[..hd]);
                    a0.copy_from_slice(&o0.acc[..hd]);
                    a1.copy_from_slice(&o1.acc[..hd]);
                    let (w0, w1) = (&o0.scores, &o1.scores);
                    add_values(kv, c0, c0..both, [w0, w1], [&mut *a0, &mut *a1]);
                    add_values(kv, c0, both..e0, [w0], [&mut *a0]);
                    add_values(kv, c0, both..e1, [w1], [&mut *a1]);
                    o0.acc[..hd].copy_from_slice(a0);
                    o1.acc[..hd].copy_from_slice(a1);
                }
                [o] => {
                    let mut acc = [0f32; MAX_HEAD_DIM];
                    let acc = &mut acc[..hd];
                    acc.copy_from_slice(&o.acc[..hd]);
                    add_values(kv, c0, c0..c1.min(qs[0].n).max(c0), [&o.scores], [acc]);
                    o.acc[..hd].copy_from_slice(acc);
                }
                _ => {}
            }
        }
    }
    for (out, o) in out.chunks_exact_mut(hd).zip(st.iter()) {
        for (y, &a) in out.iter_mut().zip(&o.acc[..hd]) {
            *y = a / o.sum;
        }
    }
}

/// `acc[i] += w[i][p − c0] · v_p` for the positions `p` of `at`, for `K` queries at once,
/// the cache's rows one segment at a time; every `acc[i]` is the head's width.
#[inline(always)]
fn add_values<const K: usize>(
    kv: &Kv,
    c0: usize,
    at: std::ops::Range<usize>,
    w: [&[f32; SCORE_CHUNK]; K],
    mut acc: [&mut [f32]; K],
) {
    for ((_, v), span) in kv.seg.iter().zip(kv.spans()) {
        let (a, b) = (at.start.max(span.start), at.end.min(span.end));
        if a < b {
            let rows = &v[(a - span.start) * kv.kv_dim..(b - span.start) * kv.kv_dim];
            for (j, row) in rows.chunks_exact(kv.kv_dim).enumerate() {
                let x = &row[kv.at..kv.at + acc[0].len()];
                for (acc, w) in acc.iter_mut().zip(w) {
                    let wj = w[a - c0 + j];
                    for (a, &x) in acc.iter_mut().zip(x) {
                        *a += wj * x;
                    }
                }
            }
        }
    }
}

/// One query's online softmax: its weighted sum of values, the scores of the current chunk,
/// the running maximum and the sum of weights.
#[derive(Clone, Copy)]
struct Online {
    acc: [f32; MAX_HEAD_DIM],
    scores: [f32; SCORE_CHUNK],
    max: f32,
    sum: f32,
}

/// The largest of `v` (−∞ if empty), NaNs passed over as by `f32::max`, in 16 lanes that
/// vectorize. Any order gives the same maximum; where +0 and −0 tie, either one gives the
/// same weights `exp(x − max)` and the same rescale.
#[inline(always)]
fn chunk_max(v: &[f32]) -> f32 {
    let mut m = [f32::NEG_INFINITY; 16];
    for c in v.chunks(16) {
        for (m, &x) in m.iter_mut().zip(c) {
            *m = if x > *m { x } else { *m };
        }
    }
    m.iter()
        .fold(f32::NEG_INFINITY, |a, &x| if x > a { x } else { a })
}

/// e^x (softmax weights, SiLU) within 3 ulp, in plain arithmetic that vectorizes:
/// x = k·ln 2 + r with |r| ≤ ln 2 / 2, e^r by its Taylor polynomial of degree 6, times 2^k
/// put into the exponent bits. Below −87 (where e^x nears the smallest normal float) it is
/// 0, above 88 infinite.
#[inline(always)]
fn exp(x: f32) -> f32 {
    const ROUND: f32 = 12_582_912.0; // 1.5 · 2^23: adding it rounds to an integer
    let xc = x.clamp(-87.0, 88.0);
    let kr = xc * std::f32::consts::LOG2_E + ROUND;
    let k = kr - ROUND;
    let r = xc - k * 0.693_145_75 - k * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let two_k = f32::from_bits(((kr.to_bits() as i32 - ROUND.to_bits() as i32 + 127) << 23) as u32);
    if x < -87.0 {
        0.0
    } else if x > 88.0 {
        f32::INFINITY
    } else {
        p * two_k
    }
}

/// Reads tensors of a GGUF, checking names, shapes and types.
pub(crate) struct Loader<'a> {
    pub g: &'a GgufFile,
}

impl Loader<'_> {
    /// Inverse rotary frequencies θ_i = base^(−2i/hd), `head_dim / 2` of them; Llama-3
    /// style frequency scaling ships its per-dimension factors as a tensor.
    pub fn inv_freq(&self, cfg: &Config) -> Result<Vec<f32>, ModelError> {
        let hd = cfg.head_dim;
        let factors = match self.info("rope_freqs.weight") {
            Some(_) => Some(self.vector("rope_freqs.weight", hd / 2)?),
            None => None,
        };
        Ok((0..hd / 2)
            .map(|i| {
                let f = cfg.rope_base.powf(-((2 * i) as f32) / hd as f32);
                factors.as_ref().map_or(f, |fs| f / fs[i])
            })
            .collect())
    }

    fn path(&self) -> String {
        self.g.path().display().to_string()
    }

    pub fn info(&self, name: &str) -> Option<&TensorInfo> {
        self.g.content().tensor_infos.get(name)
    }

    fn get(&self, name: &str, want: &[usize]) -> Result<(&TensorInfo, Range<usize>), ModelError> {
        let info = self.info(name).ok_or_else(|| ModelError::MissingTensor {
            path: self.path(),
            name: name.to_owned(),
        })?;
        if info.shape.dims() != want {
            return Err(ModelError::Shape {
                path: self.path(),
                name: name.to_owned(),
                got: info.shape.dims().to_vec(),
                want: want.to_vec(),
            });
        }
        // `GgufFile::open` checked every range.
        let range = self
            .g
            .tensor_range(info)
            .ok_or_else(|| ModelError::MissingTensor {
                path: self.path(),
                name: name.to_owned(),
            })?;
        Ok((info, range))
    }

    pub fn matrix(&self, name: &str, rows: usize, cols: usize) -> Result<Matrix, ModelError> {
        let (info, range) = self.get(name, &[rows, cols])?;
        let ty = WeightType::from_ggml(info.ggml_dtype).ok_or_else(|| ModelError::TensorType {
            path: self.path(),
            name: name.to_owned(),
            dtype: info.ggml_dtype,
        })?;
        Ok(Matrix {
            ty,
            range,
            rows,
            cols,
        })
    }

    /// A small F32 vector, copied (norm weights, biases: a few KB each).
    pub fn vector(&self, name: &str, len: usize) -> Result<Vec<f32>, ModelError> {
        let (info, range) = self.get(name, &[len])?;
        if info.ggml_dtype != GgmlDType::F32 {
            return Err(ModelError::TensorType {
                path: self.path(),
                name: name.to_owned(),
                dtype: info.ggml_dtype,
            });
        }
        Ok(self.g.mmap()[range]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect())
    }
}

/// Σ a·b with eight independent accumulators, so that the compiler vectorizes it.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ac, bc) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ac
        .remainder()
        .iter()
        .zip(bc.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ac.zip(bc) {
        for j in 0..8 {
            acc[j] += x[j] * y[j];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// RMS norm of each row of `x` (rows of `w.len()`), times `w`, into `out`.
fn rms_norm_rows(x: &[f32], w: &[f32], eps: f32, out: &mut [f32]) {
    let d = w.len();
    for (xr, or) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
        let ms = dot(xr, xr) / d as f32;
        let inv = 1.0 / (ms + eps).sqrt();
        for ((o, &v), &g) in or.iter_mut().zip(xr).zip(w) {
            *o = v * inv * g;
        }
    }
}

fn add(x: &mut [f32], y: &[f32]) {
    for (a, b) in x.iter_mut().zip(y) {
        *a += b;
    }
}

/// Adds `bias` to every row of `x`.
fn add_rows(x: &mut [f32], bias: &[f32]) {
    for row in x.chunks_exact_mut(bias.len()) {
        add(row, bias);
    }
}

/// Rotates every head of `x` (heads × head_dim) by the row's table (cos | sin).
fn rope(x: &mut [f32], table: &[f32], style: RopeStyle) {
    let half = table.len() / 2;
    let (cos, sin) = table.split_at(half);
    for head in x.chunks_exact_mut(2 * half) {
        for i in 0..half {
            let (a, b) = match style {
                RopeStyle::Interleaved => (2 * i, 2 * i + 1),
                RopeStyle::Halves => (i, i + half),
            };
            let (x0, x1) = (head[a], head[b]);
            head[a] = x0 * cos[i] - x1 * sin[i];
            head[b] = x0 * sin[i] + x1 * cos[i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::quant::tests::Lcg;

    /// Every attention build this CPU runs (AVX-512 with the transposed keys for a group of
    /// queries, AVX2, portable) gives the bits of the portable query-by-query pass: groups
    /// of causal queries (each its own length, ragged chunk ends) over three segments whose
    /// boundaries fall inside chunks, and single decode queries.
    #[test]
    fn attention_builds_equal_the_portable_pass() {
        let mut rng = Lcg(11);
        let (kvd, hd) = (192, 64);
        for (plen, own) in [(340, 251), (0, 77), (45, 3), (16, 16)] {
            let mut seg =
                |n: usize| -> Vec<f32> { (0..n * kvd).map(|_| rng.f32() * 3.0).collect() };
            let (pk, pv, ok, ov) = (seg(plen), seg(plen), seg(own), seg(own));
            let total = plen + own;
            // The prefix as a parent and a prefix continuing it (a shared task prompt).
            let cut = plen / 3 * kvd;
            let qs: Vec<f32> = (0..MAX_QUERIES * hd).map(|_| rng.f32() * 3.0).collect();
            // The prefix's keys transposed, as a domain's prefix keeps them.
            let columns = |k: &[f32]| -> Vec<f32> {
                let n = k.len() / kvd;
                (0..kvd * n).map(|i| k[(i % n) * kvd + i / n]).collect()
            };
            let (pt, qt) = (columns(&pk[..cut]), columns(&pk[cut..]));
            let kept = [
                (&pt[..], cut / kvd),
                (&qt[..], plen - cut / kvd),
                (&[][..], 0),
            ];
            let none: [(&[f32], usize); 3] = [(&[], 0); 3];
            for (at, kt) in [0, 64, 128]
                .into_iter()
                .flat_map(|at| [(at, none), (at, kept)])
            {
                let kv = Kv {
                    seg: [
                        (&pk[..cut], &pv[..cut]),
                        (&pk[cut..], &pv[cut..]),
                        (&ok, &ov),
                    ],
                    kt,
                    at,
                    kv_dim: kvd,
                    scale: 0.125,
                };
                for count in [1, 3, MAX_QUERIES - 1, MAX_QUERIES] {
                    let queries: Vec<Query> = (0..count)
                        .map(|i| Query {
                            q: &qs[i * hd..(i + 1) * hd],
                            n: total - (count - 1 - i) / 3,
                        })
                        .collect();
                    let mut want = vec![0f32; count * hd];
                    attend_heads::<0, MAX_QUERIES>(&kv, &queries, &mut want, &mut ByQuery);
                    for k in Kernels::available() {
                        let mut got = vec![0f32; count * hd];
                        attend::<MAX_QUERIES>(k.isa(), &kv, &queries, &mut got);
                        let same = got
                            .iter()
                            .zip(&want)
                            .all(|(a, b)| a.to_bits() == b.to_bits());
                        assert!(
                            same,
                            "{:?}: {count} queries, {plen} + {own} positions",
                            k.isa()
                        );
                    }
                }
            }
        }
    }

    /// e^x is within 3 ulp of the exact value from −87 to 88 (2.97 measured), 0 below,
    /// infinite above.
    #[test]
    fn exp_is_within_three_ulp() {
        let mut worst = 0f64;
        for i in 0..=2_000_000u32 {
            let x = -87.0 + 175.0 * i as f32 / 2_000_000.0;
            let want = (x as f64).exp();
            let pow2 = f32::from_bits((want as f32).to_bits() & 0x7f80_0000);
            let ulp = (f32::EPSILON * pow2) as f64;
            worst = worst.max((exp(x) as f64 - want).abs() / ulp);
        }
        assert!(worst <= 3.0, "worst error {worst} ulp");
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(-88.0), 0.0);
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp(89.0), f32::INFINITY);
    }
}
