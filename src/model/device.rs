//! The GPU path (docs/device.md): the whole decoder as one device-generic candle forward
//! (token embedding gather, blocks, final norm, head), with the weights dequantized once
//! from the mapped GGUF to f16 or bf16 on the device, a preallocated KV cache there, and
//! the memory module's write and read as the candle functions of `memory::graph` (or the
//! memory-less baseline's adapter, `graph::read_adapter`, on the plan rows).
//!
//! A [`DeviceState`] holds B sequences (1 for greedy, 2 for the contrastive branches)
//! that always take the same tokens: the prompt runs once on CUDA (once per sequence
//! elsewhere) and its keys and values go to every sequence's cache, and only the runtime
//! procedure R differs between them. Only the last rows' logits of each sequence come back
//! to the host (on CUDA into page-locked memory that each pass shape allocates once). The
//! CPU path (`llama::Model`, our own quantized kernels) is not touched; on candle's CPU
//! device this forward serves as a check of the GPU code without a GPU (tests/device.rs).

use std::collections::HashMap;
use std::sync::Arc;
#[cfg(feature = "cuda")]
use std::sync::{PoisonError, RwLock};

#[cfg(feature = "cuda")]
use candle_core::cuda::cudarc::driver::PinnedHostSlice;
use candle_core::{DType, Device, Tensor};
use candle_nn::ops::{rms_norm, softmax_last_dim};
use candle_nn::rotary_emb::{rope, rope_i};

use super::gguf::GgufFile;
use super::llama::{Config, Loader, ModelError, RopeStyle};
use super::quant;
use crate::memory::graph::{
    AdapterParams, MemLayer, read_adapter, read_keys, read_memory, softmax_last, write_memory,
};
use crate::memory::{MemoryConfig, MemoryError, MemoryWeights};

/// What can go wrong on the device path.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Memory(#[from] MemoryError),
    #[error("device: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("device '{0}' is unknown (cpu, cuda or cuda:N)")]
    Unknown(String),
    #[error(
        "this nesypr was built without CUDA: rebuild with `cargo build --release --features cuda` (docs/device.md)"
    )]
    NoCuda,
    #[error("{need} more positions do not fit the device cache ({left} left)")]
    CacheFull { need: usize, left: usize },
    #[error("device state: {0}")]
    Use(String),
    #[error("CUDA graph: {0}")]
    Graph(String),
}

/// Graph captures (shared) against the CUDA calls that break another thread's capture
/// (exclusive). A capture is invalidated when, meanwhile, any thread synchronizes the
/// context or the device: cudarc does when it makes a context's first stream, cuBLAS when
/// it creates or destroys a handle (every candle device has one), and so may allocating
/// and freeing page-locked memory. Runtimes on several threads of one process (`nesypr
/// eval --parallel N --device cuda`) opening and closing while others captured lost their
/// graphs and crashed (docs/device.md, "Several runtimes: captures and their neighbours").
#[cfg(feature = "cuda")]
static CAPTURES: RwLock<()> = RwLock::new(());

#[cfg(feature = "cuda")]
thread_local! {
    /// Whether this thread holds `CAPTURES` exclusively (so that `outside_captures` nests).
    static ALONE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f` while no thread of this process captures a CUDA graph (elsewhere simply runs
/// it); calls nest. Device creation, page-locked buffers and a state's drop take it
/// themselves; a caller that runs devices on several threads drops each device's last
/// values (its model and prefixes) inside it, as `Runtime`'s drop does.
pub fn outside_captures<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(feature = "cuda")]
    if !ALONE.get() {
        /// Clears `ALONE` however `f` ends.
        struct Alone {
            _held: std::sync::RwLockWriteGuard<'static, ()>,
        }
        impl Drop for Alone {
            fn drop(&mut self) {
                ALONE.set(false);
            }
        }
        let _alone = Alone {
            _held: CAPTURES.write().unwrap_or_else(PoisonError::into_inner),
        };
        ALONE.set(true);
        return f();
    }
    f()
}

/// Rows of a decoding pass up to which it runs with fixed shapes and, on CUDA, as a
/// replayed graph: the chosen token and its drafts (`runtime::GPU_MAX_DRAFT` = 6), with
/// room for a token the constraint forces.
pub const GRAPH_MAX_ROWS: usize = 8;

/// Attention rows (sequences × heads × rows of a pass) up to which the softmax runs as
/// block-wide reductions ([`softmax_last`]) rather than candle's fused kernel, which gives
/// each row one warp that walks it three times: right for a prompt's thousands of rows,
/// but a decoding pass has 9-144 rows as long as the cache, and the walk then cost about
/// 0.2 ms a block at 4k positions (docs/device.md, "Graphs").
const WIDE_SOFTMAX_ROWS: usize = 256;

/// Positions per chunk of a fixed-shape pass's attention: the weighted sum of values runs as
/// one product per chunk, summed after, because a single product over the whole cache
/// (a few rows, thousands of positions deep) leaves cuBLAS a handful of thread blocks that
/// walk the positions one after another. The cache is allocated in whole chunks.
const ATTN_CHUNK: usize = 256;

/// Where a model runs: our own CPU kernels, or the candle forward on CUDA device N.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Backend {
    #[default]
    Cpu,
    Cuda(usize),
}

impl std::str::FromStr for Backend {
    type Err = DeviceError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "cpu" => Ok(Backend::Cpu),
            "cuda" => Ok(Backend::Cuda(0)),
            _ => s
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(Backend::Cuda)
                .ok_or_else(|| DeviceError::Unknown(s.to_owned())),
        }
    }
}

impl Backend {
    /// The candle device of a CUDA backend (an error for `Cpu`, which runs no candle).
    pub fn device(self) -> Result<Device, DeviceError> {
        match self {
            Backend::Cpu => Err(DeviceError::Use(
                "the cpu backend runs our own kernels, not candle".into(),
            )),
            Backend::Cuda(_) if !candle_core::utils::cuda_is_available() => {
                Err(DeviceError::NoCuda)
            }
            Backend::Cuda(n) => outside_captures(|| {
                // A stream of its own that does not synchronize with the legacy default
                // stream, which a per-thread stream does: another thread's use of that one
                // cannot break this device's captures.
                let device = Device::new_cuda_with_stream(n)?;
                #[cfg(feature = "cuda")]
                if let Device::Cuda(cd) = &device {
                    // SAFETY: a device of ours launches on its one stream (nothing here
                    // makes another), so no buffer crosses streams. cudarc would otherwise
                    // create and destroy two CUDA events with every buffer (driver calls
                    // under the context's lock, for a sync that one stream never needs),
                    // which runtimes on several threads of one process contend for
                    // (docs/device.md, "Several runtimes").
                    unsafe { cd.disable_event_tracking() };
                }
                Ok(device)
            }),
        }
    }
}

/// Bytes of device memory in use (total − free, every process), where the device can say.
pub fn memory_in_use(device: &Device) -> Option<usize> {
    match device {
        #[cfg(feature = "cuda")]
        Device::Cuda(d) => d
            .cuda_stream()
            .context()
            .mem_get_info()
            .ok()
            .map(|(free, total)| total - free),
        _ => None,
    }
}

/// The GPU's name (e.g. "NVIDIA H100 80GB HBM3"), for benchmark records; `None` on the CPU.
pub fn name(device: &Device) -> Option<String> {
    match device {
        #[cfg(feature = "cuda")]
        Device::Cuda(d) => d.cuda_stream().context().name().ok(),
        _ => None,
    }
}

/// One decoder block on the device; matrices as in the GGUF (out × in), q/k/v and
/// gate/up fused into one matrix each.
struct Block {
    attn_norm: Tensor,
    wqkv: Tensor,
    bqkv: Option<Tensor>,
    wo: Tensor,
    ffn_norm: Tensor,
    wgu: Tensor,
    wdown: Tensor,
}

/// The memory module's parameters on the device, in f32 (its inputs are normalized with
/// sums of squares, which f16 cannot hold for the residual stream's large entries).
struct Memory {
    cfg: MemoryConfig,
    /// Per layer, in `MemLayer` order.
    layers: Vec<[Tensor; 11]>,
    /// The procedure-book C (K × d) and its squared norms (K).
    book: Tensor,
    book_sq: Tensor,
}

impl Memory {
    fn load(w: &MemoryWeights, dev: &Device) -> Result<Self, DeviceError> {
        let c = w.config().clone();
        let (d, a, s) = (c.hidden, c.key_dim, c.slots);
        // The bundle holds f16; widened once here.
        let t = |v: &[half::f16], shape: &[usize]| {
            Tensor::from_slice(v, shape, dev)?.to_dtype(DType::F32)
        };
        let mut layers = Vec::with_capacity(c.layers.len());
        for i in 0..c.layers.len() {
            let l = w.layer(i);
            layers.push([
                t(l.slots, &[s, d])?,
                t(l.w_qw, &[d, a])?,
                t(l.w_kw, &[d, a])?,
                t(l.w_vw, &[d, d])?,
                t(l.w_up, &[d, d])?,
                t(l.b_up, &[d])?,
                t(l.w_qr, &[d, a])?,
                t(l.w_kr, &[d, a])?,
                t(l.g_o, &[d])?,
                t(l.b_o, &[d])?,
                t(l.w_o, &[d, d])?,
            ]);
        }
        let book = t(w.book(), &[c.units, c.unit_dim])?;
        let book_sq = book.sqr()?.sum(1)?;
        Ok(Self {
            cfg: c,
            layers,
            book,
            book_sq,
        })
    }

    fn layer(&self, i: usize) -> MemLayer<'_> {
        let [
            slots,
            w_qw,
            w_kw,
            w_vw,
            w_up,
            b_up,
            w_qr,
            w_kr,
            g_o,
            b_o,
            w_o,
        ] = &self.layers[i];
        MemLayer {
            slots,
            w_qw,
            w_kw,
            w_vw,
            w_up,
            b_up,
            w_qr,
            w_kr,
            g_o,
            b_o,
            w_o,
        }
    }

    /// R (S × D) of the codes of one layer (S × q).
    fn units(&self, codes: &[u8], dev: &Device) -> Result<Tensor, DeviceError> {
        let ids: Vec<u32> = codes.iter().map(|&c| c as u32).collect();
        let ids = Tensor::from_vec(ids, codes.len(), dev)?;
        Ok(self
            .book
            .index_select(&ids, 0)?
            .reshape((self.cfg.slots, self.cfg.hidden))?)
    }
}

/// The memory-less baseline's adapter on the device, f32: per layer `w_d`, `b_d`, `w_o`.
struct Adapter {
    cfg: MemoryConfig,
    layers: Vec<[Tensor; 3]>,
}

impl Adapter {
    fn load(w: &MemoryWeights, dev: &Device) -> Result<Self, DeviceError> {
        let c = w.config().clone();
        let (d, r) = (c.hidden, c.adapter_rank);
        let t = |v: &[half::f16], shape: &[usize]| {
            Tensor::from_slice(v, shape, dev)?.to_dtype(DType::F32)
        };
        let layers = (0..c.layers.len())
            .map(|i| {
                let l = w.adapter(i);
                Ok([t(l.w_d, &[d, r])?, t(l.b_d, &[r])?, t(l.w_o, &[r, d])?])
            })
            .collect::<Result<_, DeviceError>>()?;
        Ok(Self { cfg: c, layers })
    }

    /// The plan rows `x` (B·t × D, in `dt`) after block `li`, adapted if it is a memory
    /// layer.
    fn apply(&self, li: usize, x: Tensor, d: usize, dt: DType) -> Result<Tensor, DeviceError> {
        let Some(i) = self.cfg.slot_of(li) else {
            return Ok(x);
        };
        let [w_d, b_d, w_o] = &self.layers[i];
        let y = read_adapter(&AdapterParams { w_d, b_d, w_o }, &x.to_dtype(DType::F32)?)?;
        Ok(y.to_dtype(dt)?.reshape(((), d))?)
    }
}

/// The decoder (and its memory module, if any) on a device.
pub struct DeviceModel {
    cfg: Config,
    device: Device,
    dtype: DType,
    /// vocab × D; also the head when the GGUF ties it.
    embed: Tensor,
    /// vocab × D, when the GGUF has its own head.
    output: Option<Tensor>,
    out_norm: Tensor,
    blocks: Vec<Block>,
    /// Rotary cos and sin of positions 0..positions (positions × hd/2).
    cos: Tensor,
    sin: Tensor,
    memory: Option<Memory>,
    /// The memory-less baseline's adapter (a bundle of kind adapter), in place of memory.
    adapter: Option<Adapter>,
}

impl DeviceModel {
    /// Dequantizes the decoder of `gguf` (and copies `memory`) to `device`, matrices and
    /// activations in `dtype` (f16, bf16 or f32), for sequences of up to `positions`.
    pub fn load(
        gguf: &GgufFile,
        memory: Option<&MemoryWeights>,
        device: &Device,
        dtype: DType,
        positions: usize,
    ) -> Result<Self, DeviceError> {
        let cfg = Config::read(gguf)?;
        if let Some(w) = memory {
            w.config().check(cfg.layers)?;
            if w.config().hidden != cfg.hidden {
                return Err(MemoryError::Config(format!(
                    "memory of hidden size {} on a model of {}",
                    w.config().hidden,
                    cfg.hidden
                ))
                .into());
            }
        }
        let l = Loader { g: gguf };
        let (d, qd, kvd) = (cfg.hidden, cfg.q_dim(), cfg.kv_dim());
        // Rows of several matrices, dequantized into one (Σ rows × cols) tensor.
        let stack = |names: &[(&str, usize)], cols: usize| -> Result<Tensor, DeviceError> {
            let rows: usize = names.iter().map(|(_, r)| r).sum();
            let mut out = vec![0f32; rows * cols];
            let mut at = 0;
            for &(name, r) in names {
                let m = l.matrix(name, r, cols)?;
                let rb = m.ty.row_bytes(cols);
                let bytes = &gguf.mmap()[m.range.clone()];
                for (src, dst) in bytes
                    .chunks_exact(rb)
                    .zip(out[at * cols..(at + r) * cols].chunks_exact_mut(cols))
                {
                    quant::dequantize_row(m.ty, src, dst);
                }
                at += r;
            }
            to_device(out, &[rows, cols], device, dtype)
        };
        let vector = |name: &str, len: usize| -> Result<Tensor, DeviceError> {
            to_device(l.vector(name, len)?, &[len], device, dtype)
        };
        // Attention's 1/√head_dim folded into the query rows of q/k/v (exact for SmolLM2's
        // 64: a power of two), one kernel a block less per pass.
        let scale = 1.0 / (cfg.head_dim as f64).sqrt();
        let scale_queries = |qkv: Tensor| -> Result<Tensor, DeviceError> {
            let q = (qkv.narrow(0, 0, qd)? * scale)?;
            Ok(Tensor::cat(&[q, qkv.narrow(0, qd, 2 * kvd)?], 0)?)
        };
        let mut blocks = Vec::with_capacity(cfg.layers);
        for i in 0..cfg.layers {
            let n = |s: &str| format!("blk.{i}.{s}");
            let bqkv = if cfg.arch == "qwen2" {
                let mut b = l.vector(&n("attn_q.bias"), qd)?;
                b.extend(l.vector(&n("attn_k.bias"), kvd)?);
                b.extend(l.vector(&n("attn_v.bias"), kvd)?);
                Some(to_device(b, &[qd + 2 * kvd], device, dtype)?)
            } else {
                None
            };
            let (q, k, v) = (n("attn_q.weight"), n("attn_k.weight"), n("attn_v.weight"));
            let (g, u) = (n("ffn_gate.weight"), n("ffn_up.weight"));
            blocks.push(Block {
                attn_norm: vector(&n("attn_norm.weight"), d)?,
                wqkv: scale_queries(stack(&[(&q, qd), (&k, kvd), (&v, kvd)], d)?)?,
                bqkv: bqkv.map(scale_queries).transpose()?,
                wo: stack(&[(&n("attn_output.weight"), d)], qd)?,
                ffn_norm: vector(&n("ffn_norm.weight"), d)?,
                wgu: stack(&[(&g, cfg.ffn), (&u, cfg.ffn)], d)?,
                wdown: stack(&[(&n("ffn_down.weight"), d)], cfg.ffn)?,
            });
        }
        let embed = stack(&[("token_embd.weight", cfg.vocab)], d)?;
        let output = match l.info("output.weight") {
            Some(_) => Some(stack(&[("output.weight", cfg.vocab)], d)?),
            None => None,
        };
        let inv_freq = l.inv_freq(&cfg)?;
        let h = inv_freq.len();
        let (mut cos, mut sin) = (Vec::with_capacity(positions * h), Vec::new());
        sin.reserve(positions * h);
        for p in 0..positions {
            for f in &inv_freq {
                let (s, c) = (p as f32 * f).sin_cos();
                cos.push(c);
                sin.push(s);
            }
        }
        Ok(Self {
            out_norm: vector("output_norm.weight", d)?,
            cos: to_device(cos, &[positions, h], device, dtype)?,
            sin: to_device(sin, &[positions, h], device, dtype)?,
            memory: memory
                .filter(|w| !w.config().is_adapter())
                .map(|w| Memory::load(w, device))
                .transpose()?,
            adapter: memory
                .filter(|w| w.config().is_adapter())
                .map(|w| Adapter::load(w, device))
                .transpose()?,
            cfg,
            device: device.clone(),
            dtype,
            embed,
            output,
            blocks,
        })
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The longest sequence the rotary tables cover.
    pub fn positions(&self) -> usize {
        self.cos.dims()[0]
    }

    /// A state of `batch` sequences with room for `capacity` positions each (the prefix
    /// included), and for prompts of up to `max_prompt` memory-writing rows.
    pub fn state(
        &self,
        batch: usize,
        capacity: usize,
        max_prompt: usize,
    ) -> Result<DeviceState, DeviceError> {
        if batch == 0 || capacity > self.positions() {
            return Err(DeviceError::Use(format!(
                "{batch} sequences of {capacity} positions (1.. sequences, at most {})",
                self.positions()
            )));
        }
        let c = &self.cfg;
        let slots = capacity.next_multiple_of(ATTN_CHUNK);
        let kv = || {
            Tensor::zeros(
                (batch, c.kv_heads, slots, c.head_dim),
                self.dtype,
                &self.device,
            )
        };
        let mut k = Vec::with_capacity(c.layers);
        let mut v = Vec::with_capacity(c.layers);
        for _ in 0..c.layers {
            k.push(kv()?);
            v.push(kv()?);
        }
        let memory = match &self.memory {
            None => None,
            Some(mem) => {
                let (l, s, d) = (mem.cfg.layers.len(), mem.cfg.slots, mem.cfg.hidden);
                let z = |shape: &[usize]| Tensor::zeros(shape, DType::F32, &self.device);
                Some(MemState {
                    write_from: 0,
                    plan_start: 0,
                    prompt: (0..l)
                        .map(|_| z(&[max_prompt.max(1), d]))
                        .collect::<Result<_, _>>()?,
                    seen: 0,
                    written: false,
                    m: (0..l).map(|_| z(&[s, d])).collect::<Result<_, _>>()?,
                    keys: (0..l)
                        .map(|_| z(&[s, mem.cfg.key_dim]))
                        .collect::<Result<_, _>>()?,
                    r: (0..l)
                        .map(|_| z(&[batch, s, d]))
                        .collect::<Result<_, _>>()?,
                    codes: vec![0; l * s * mem.cfg.chunks()],
                    without_book: false,
                })
            }
        };
        Ok(DeviceState {
            batch,
            capacity,
            len: 0,
            plan_start: usize::MAX,
            k,
            v,
            prefix: None,
            memory,
            logits: Vec::new(),
            mask: Vec::new(),
            graphs: self.device.is_cuda(),
            fused: self.device.is_cuda(),
            columns: Tensor::arange(0, slots as u32, &self.device)?.unsqueeze(0)?,
            passes: HashMap::new(),
            last: None,
        })
    }

    /// Runs `tokens` (the domain knowledge, identical for every task of a domain) once,
    /// without memory, for states of `batch` sequences to start from.
    pub fn prefix(&self, tokens: &[u32], batch: usize) -> Result<Arc<DevicePrefix>, DeviceError> {
        let mut st = self.state(batch, tokens.len().max(1), 1)?;
        // The domain knowledge neither writes nor reads memory.
        st.memory = None;
        st.forward(self, tokens, false)?;
        Ok(Arc::new(DevicePrefix {
            tokens: tokens.to_vec(),
            k: std::mem::take(&mut st.k),
            v: std::mem::take(&mut st.v),
        }))
    }

    /// The logits after each of the last `tail` rows of every sequence: (b·tail) × vocab.
    fn head(&self, x: &Tensor, b: usize, t: usize, tail: usize) -> Result<Tensor, DeviceError> {
        let d = self.cfg.hidden;
        let last = x
            .reshape((b, t, d))?
            .narrow(1, t - tail, tail)?
            .reshape((b * tail, d))?;
        let h = rms_norm(&last, &self.out_norm, self.cfg.rms_eps)?;
        let w = self.output.as_ref().unwrap_or(&self.embed);
        Ok(h.matmul(&w.t()?)?.to_dtype(DType::F32)?)
    }
}

fn to_device(v: Vec<f32>, shape: &[usize], dev: &Device, dt: DType) -> Result<Tensor, DeviceError> {
    // Converted on the host: half the bytes cross the bus.
    Ok(Tensor::from_vec(v, shape, &Device::Cpu)?
        .to_dtype(dt)?
        .to_device(dev)?)
}

/// The keys and values of a shared prefix, per block (B × KV × len × hd).
pub struct DevicePrefix {
    tokens: Vec<u32>,
    k: Vec<Tensor>,
    v: Vec<Tensor>,
}

impl DevicePrefix {
    pub fn tokens(&self) -> &[u32] {
        &self.tokens
    }
}

/// The memory module's per-plan state: the prompt rows (shared by the sequences), M and
/// its read keys (shared), and each sequence's R.
struct MemState {
    write_from: usize,
    plan_start: usize,
    /// Per memory layer: prompt hidden states (max_prompt × D, f32).
    prompt: Vec<Tensor>,
    /// Prompt rows stashed so far.
    seen: usize,
    /// Whether M and its keys are those of the prompt read last.
    written: bool,
    /// Per memory layer: M (S × D) and its read keys (S × a), written in place so that a
    /// replayed decoding pass (which holds their addresses) reads the current ones.
    m: Vec<Tensor>,
    keys: Vec<Tensor>,
    /// Per memory layer: B × S × D.
    r: Vec<Tensor>,
    /// R as composed: L_mem × S × q.
    codes: Vec<u8>,
    without_book: bool,
}

/// B sequences on the device that take the same tokens: the KV cache, the memory state,
/// and the logits of the last forward pass.
pub struct DeviceState {
    batch: usize,
    capacity: usize,
    len: usize,
    /// Position of the plan marker of the prompt read last (`usize::MAX` before one):
    /// an adapter changes the rows from there on.
    plan_start: usize,
    /// Per block: B × KV × (capacity rounded up to whole [`ATTN_CHUNK`]s) × hd.
    k: Vec<Tensor>,
    v: Vec<Tensor>,
    /// The prefix whose keys and values occupy the first positions.
    prefix: Option<Arc<DevicePrefix>>,
    memory: Option<MemState>,
    /// The last pass's logits (B · tail × vocab), as read back from the device.
    logits: Vec<f32>,
    /// The causal mask of a multi-row forward, rebuilt in place.
    mask: Vec<f32>,
    /// Whether decoding passes run with their positions on the device
    /// ([`DeviceState::set_graphs`]).
    graphs: bool,
    /// Whether a fixed-shape pass on CUDA runs through the fused kernels
    /// ([`DeviceState::set_fused`]).
    fused: bool,
    /// The cache's positions (1 × its length, u32): what the device-built mask compares.
    columns: Tensor,
    /// The fixed-shape decoding passes met so far, by what fixes the kernels they launch.
    passes: HashMap<PassKey, Replay>,
    /// The pass whose page-locked buffer holds the last logits (none: `logits` does).
    last: Option<PassKey>,
}

/// Where a forward pass's rows sit in the sequences.
enum Positions {
    /// At `pos..pos + t`, known on the host: attention reads the first `pos + t`
    /// positions, the rows' keys and values go there by offset.
    Host { pos: usize },
    /// At the positions in `pos` (t u32 on the device): attention reads the whole cache
    /// under a mask built on the device, keys and values are scattered there. The shapes
    /// do not depend on the position, so a CUDA graph can replay the pass.
    Device { pos: Tensor },
}

/// Where a pass writes its keys and values in the cache.
enum KvWrite {
    At(usize),
    /// The position of every element (B × KV × t × hd, u32).
    Slots(Tensor),
}

/// One fixed-shape decoding pass: its input and output buffers, whose addresses a captured
/// graph holds, and on CUDA how far it is from being one.
struct Replay {
    /// The rows' tokens, then their positions (2t u32), written before each run.
    inputs: Tensor,
    /// The logits after the last rows: (B · tail) × vocab, f32.
    out: Tensor,
    /// `out` on the host, page-locked: the copy goes straight over the bus (pageable memory
    /// the driver stages through a buffer of its own) into memory allocated once.
    #[cfg(feature = "cuda")]
    host: Option<PinnedHostSlice<f32>>,
    #[cfg(feature = "cuda")]
    stage: Stage,
}

/// What tells a fixed-shape pass apart: (rows, logits rows, reads memory, adapts).
type PassKey = (usize, usize, bool, bool);

/// A pass's way to a graph: the first run fills candle's cache of kernel parameters
/// (capture may not copy from the host), the second is captured, the rest replay it.
#[cfg(feature = "cuda")]
enum Stage {
    Cold,
    Warm,
    Captured(Graph),
}

/// A captured decoding pass.
#[cfg(feature = "cuda")]
struct Graph(candle_core::cuda::cudarc::driver::CudaGraph);

// SAFETY: CUDA graph objects are not internally synchronized and ask only that no two
// threads use one at once; a `Graph` is reached only through its state's `&mut self`.
// It launches on its device's own stream, as candle's launches do.
#[cfg(feature = "cuda")]
unsafe impl Send for Graph {}

impl Replay {
    fn new(dev: &Device, t: usize, rows: usize, vocab: usize) -> Result<Self, DeviceError> {
        #[cfg(feature = "cuda")]
        let host = match dev {
            Device::Cuda(cd) => {
                use candle_core::cuda::WrapErr;
                // SAFETY: the memory is unset until a pass's logits are copied into it,
                // and it is read only after such a copy (`DeviceState::last`).
                let pinned = outside_captures(|| unsafe {
                    cd.cuda_stream()
                        .context()
                        .alloc_pinned_with_flags::<f32>(rows * vocab, 0)
                });
                Some(pinned.w()?)
            }
            _ => None,
        };
        Ok(Self {
            inputs: Tensor::zeros(2 * t, DType::U32, dev)?,
            out: Tensor::zeros((rows, vocab), DType::F32, dev)?,
            #[cfg(feature = "cuda")]
            host,
            #[cfg(feature = "cuda")]
            stage: Stage::Cold,
        })
    }

    /// Copies the pass's logits into `host` and waits for them, where there is one (on
    /// CUDA): whether it did.
    fn read_host(&mut self) -> Result<bool, DeviceError> {
        #[cfg(feature = "cuda")]
        if let (Some(host), Device::Cuda(cd)) = (&mut self.host, self.out.device()) {
            use candle_core::cuda::WrapErr;
            let (storage, _) = self.out.storage_and_layout();
            let candle_core::Storage::Cuda(cs) = &*storage else {
                return Err(DeviceError::Use("logits of a CUDA pass off the GPU".into()));
            };
            let stream = cd.cuda_stream();
            stream.memcpy_dtoh(cs.as_cuda_slice::<f32>()?, host).w()?;
            // The buffer's own event, which `as_slice` waits for, is recorded only while
            // cudarc tracks events, and `Backend::device` turns that off: wait here.
            stream.synchronize().w()?;
            return Ok(true);
        }
        Ok(false)
    }
}

impl Drop for DeviceState {
    /// The passes' page-locked buffers are freed while no other thread captures.
    fn drop(&mut self) {
        outside_captures(|| self.passes.clear());
    }
}

impl DeviceState {
    pub fn batch(&self) -> usize {
        self.batch
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Positions left in each sequence.
    pub fn remaining(&self) -> usize {
        self.capacity - self.len
    }

    /// The logits of the last forward pass: `vocab` per sequence, sequence-major.
    pub fn logits(&self) -> &[f32] {
        #[cfg(feature = "cuda")]
        if let Some(host) = self
            .last
            .and_then(|k| self.passes.get(&k))
            .and_then(|r| r.host.as_ref())
        {
            // The pass waited for its copy (`Replay::read_host`).
            return host.as_slice().unwrap_or_default();
        }
        &self.logits
    }

    /// Forgets the positions from `len` on (draft tokens that decoding rejected); the next
    /// forward pass writes their slots again.
    pub fn truncate(&mut self, len: usize) {
        self.len = self.len.min(len);
    }

    /// Starts over from `prefix` (or from nothing). A prefix already in place (the same
    /// `Arc`) costs nothing: positions before its end are never written again.
    pub fn reset(&mut self, prefix: Option<&Arc<DevicePrefix>>) -> Result<(), DeviceError> {
        self.len = 0;
        self.plan_start = usize::MAX;
        self.logits.clear();
        self.last = None;
        let Some(p) = prefix else {
            self.prefix = None;
            return Ok(());
        };
        if p.k.first().is_some_and(|k| k.dims()[0] != self.batch) || p.tokens.len() > self.capacity
        {
            return Err(DeviceError::Use(format!(
                "a prefix of {} positions for another batch size or a smaller cache",
                p.tokens.len()
            )));
        }
        if !self.prefix.as_ref().is_some_and(|q| Arc::ptr_eq(p, q)) {
            for (dst, src) in self.k.iter().zip(&p.k).chain(self.v.iter().zip(&p.v)) {
                dst.slice_set(src, 2, 0)?;
            }
            self.prefix = Some(p.clone());
        }
        self.len = p.tokens.len();
        Ok(())
    }

    /// Reads the prompt: the rows at positions `len..len + prompt.len() − 1` write memory,
    /// and the last token (the plan marker) is left for [`DeviceState::start`]. With a
    /// memory module, M and the composed R are then written; [`DeviceState::procedure`]
    /// gives R's codes for the banks. The same as [`DeviceState::read_prompt`] then
    /// [`DeviceState::write_memory`].
    pub fn prompt(&mut self, model: &DeviceModel, prompt: &[u32]) -> Result<(), DeviceError> {
        self.read_prompt(model, prompt)?;
        self.write_memory(model)
    }

    /// The first half of [`DeviceState::prompt`]: the prompt's rows through the model
    /// (stashing the memory-writing rows), waited for on the device, so that a caller
    /// can time the memory write apart.
    pub fn read_prompt(&mut self, model: &DeviceModel, prompt: &[u32]) -> Result<(), DeviceError> {
        let Some((_, body)) = prompt.split_last() else {
            return Err(DeviceError::Use("empty prompt".into()));
        };
        let (from, start) = (self.len, self.len + body.len());
        self.plan_start = start;
        if let Some(ms) = &mut self.memory {
            let max = ms.prompt[0].dims()[0];
            if body.is_empty() || body.len() > max {
                return Err(DeviceError::Use(format!(
                    "a prompt of {} memory-writing rows (1..={max})",
                    body.len()
                )));
            }
            ms.write_from = from;
            ms.plan_start = start;
            ms.seen = 0;
            ms.written = false;
        }
        if !body.is_empty() {
            self.forward(model, body, false)?;
        }
        model.device.synchronize()?;
        Ok(())
    }

    /// The second half of [`DeviceState::prompt`]: writes M from the stashed prompt rows,
    /// quantizes it into R and gives every sequence the composed R (nothing without a
    /// memory module).
    pub fn write_memory(&mut self, model: &DeviceModel) -> Result<(), DeviceError> {
        let (Some(ms), Some(mem)) = (&mut self.memory, &model.memory) else {
            return Ok(());
        };
        let c = &mem.cfg;
        let (s, q, d) = (c.slots, c.chunks(), c.unit_dim);
        for i in 0..c.layers.len() {
            let p = mem.layer(i);
            let h = ms.prompt[i].narrow(0, 0, ms.seen)?;
            let m = write_memory(&p, &h, c.key_dim, None)?;
            // Nearest unit of every chunk: argmin_k ‖c_k‖² − 2 z·c_k.
            let z = m.reshape((s * q, d))?;
            let dist = mem
                .book_sq
                .unsqueeze(0)?
                .broadcast_sub(&(z.matmul(&mem.book.t()?)? * 2.0)?)?;
            let codes: Vec<u32> = dist.argmin(1)?.to_vec1()?;
            for (o, &k) in ms.codes[i * s * q..(i + 1) * s * q].iter_mut().zip(&codes) {
                *o = k as u8;
            }
            ms.keys[i].slice_set(&read_keys(&p, &m)?, 0, 0)?;
            ms.m[i].slice_set(&m, 0, 0)?;
        }
        ms.written = true;
        for b in 0..self.batch {
            let codes = ms.codes.clone();
            Self::set_r(ms, mem, &model.device, b, &codes)?;
        }
        Ok(())
    }

    /// R's codes as the memory composed it (L_mem × S × q, layer-major), after
    /// [`DeviceState::prompt`].
    pub fn procedure(&self) -> Option<&[u8]> {
        self.memory.as_ref().map(|m| m.codes.as_slice())
    }

    /// Sequence `seq` reads the R of `codes` (L_mem × S × q): R+ or R- of the banks.
    pub fn set_procedure(
        &mut self,
        model: &DeviceModel,
        seq: usize,
        codes: &[u8],
    ) -> Result<(), DeviceError> {
        let (Some(ms), Some(mem)) = (&mut self.memory, &model.memory) else {
            return Err(DeviceError::Use("the model has no memory module".into()));
        };
        if seq >= self.batch || codes.len() != ms.codes.len() {
            return Err(DeviceError::Use(format!(
                "procedure of {} codes for sequence {seq} (want {} for one of {})",
                codes.len(),
                ms.codes.len(),
                self.batch
            )));
        }
        Self::set_r(ms, mem, &model.device, seq, codes)
    }

    fn set_r(
        ms: &mut MemState,
        mem: &Memory,
        dev: &Device,
        seq: usize,
        codes: &[u8],
    ) -> Result<(), DeviceError> {
        let per = mem.cfg.slots * mem.cfg.chunks();
        for (i, r) in ms.r.iter().enumerate() {
            let units = mem.units(&codes[i * per..(i + 1) * per], dev)?;
            r.slice_set(&units.unsqueeze(0)?, 0, seq)?;
        }
        Ok(())
    }

    /// Decoding passes of up to [`GRAPH_MAX_ROWS`] plan rows with their positions on the
    /// device, so that their shapes do not change along the plan; on CUDA each is then
    /// captured once as a graph and replayed (one launch in place of some 750 kernel
    /// launches; docs/device.md, "Graphs"), elsewhere it runs eagerly (how the tests check
    /// it without a GPU). On by default on CUDA devices.
    pub fn set_graphs(&mut self, on: bool) {
        self.graphs = on;
    }

    /// Passes on CUDA (decoding and prompt) through the fused kernels (`fused.rs`: rotary
    /// and cache store, masked softmax, chunk sum, residual and norm, SwiGLU) rather than
    /// candle's composed ops: the same pass in about half the launches, a shared prompt
    /// once. On by default on CUDA; off measures what they save (the bench's
    /// `--no-fused`). Elsewhere it changes nothing.
    pub fn set_fused(&mut self, on: bool) {
        self.fused = on;
    }

    /// Runs every decoding pass shape of up to `rows` rows (the chosen token and its
    /// drafts) twice on a throw-away prompt of `prefix`, so that a daemon's first plan
    /// does not pay the eager run and the capture of its passes (docs/device.md, "Fused
    /// kernels and the warm-up"). Nothing of it survives the next [`DeviceState::reset`]:
    /// its rows sit after the prefix, which it does not touch. Where no pass replays (no
    /// graphs, "w/o the procedure-book") it does nothing.
    pub fn warm_up(
        &mut self,
        model: &DeviceModel,
        prefix: &Arc<DevicePrefix>,
        rows: usize,
    ) -> Result<(), DeviceError> {
        let Some(&token) = prefix.tokens.last() else {
            return Ok(());
        };
        if !self.replays(1, 1, true) || self.capacity < prefix.tokens.len() + 2 + rows {
            return Ok(());
        }
        self.reset(Some(prefix))?;
        self.prompt(model, &[token, token])?;
        self.start(model, token)?;
        let at = self.len;
        let tokens = [token; GRAPH_MAX_ROWS];
        for t in 1..=rows.min(GRAPH_MAX_ROWS) {
            for _ in 0..2 {
                self.forward_tail(model, &tokens[..t], t)?;
                self.truncate(at);
            }
        }
        self.reset(Some(prefix))
    }

    /// "w/o the procedure-book": the reads use M in place of R.
    pub fn set_without_book(&mut self, on: bool) {
        if let Some(ms) = &mut self.memory {
            ms.without_book = on;
        }
    }

    /// Runs the plan marker through every sequence: the first logits of the plan.
    pub fn start(&mut self, model: &DeviceModel, marker: u32) -> Result<(), DeviceError> {
        self.forward(model, &[marker], true)
    }

    /// Runs `tokens` through every sequence at the next positions; with `logits`,
    /// [`DeviceState::logits`] then holds each sequence's next-token logits.
    pub fn forward(
        &mut self,
        model: &DeviceModel,
        tokens: &[u32],
        logits: bool,
    ) -> Result<(), DeviceError> {
        self.forward_tail(model, tokens, usize::from(logits))
    }

    /// [`DeviceState::forward`] with the logits after each of the last `tail` tokens:
    /// `tail` rows of `vocab` per sequence, sequence-major (checking draft tokens).
    pub fn forward_tail(
        &mut self,
        model: &DeviceModel,
        tokens: &[u32],
        tail: usize,
    ) -> Result<(), DeviceError> {
        let c = &model.cfg;
        let (b, t, pos) = (self.batch, tokens.len(), self.len);
        if t == 0 || tail > t {
            return Err(DeviceError::Use(format!(
                "{t} tokens with the logits of the last {tail}"
            )));
        }
        if t > self.remaining() {
            return Err(DeviceError::CacheFull {
                need: t,
                left: self.remaining(),
            });
        }
        if let Some(&bad) = tokens.iter().find(|&&x| x as usize >= c.vocab) {
            return Err(ModelError::Token {
                token: bad,
                vocab: c.vocab,
            }
            .into());
        }
        // Rows before the plan marker write memory, the marker and after read it.
        let reads = match &self.memory {
            Some(ms) if pos + t <= ms.plan_start => false,
            Some(ms) if pos >= ms.plan_start => {
                if !ms.written {
                    return Err(DeviceError::Use(
                        "plan rows before the prompt was read".into(),
                    ));
                }
                true
            }
            Some(_) => {
                return Err(DeviceError::Use(
                    "a forward pass across the plan marker".into(),
                ));
            }
            None => false,
        };
        // The adapter's rows: the marker and after.
        let adapts = match &model.adapter {
            Some(_) if pos >= self.plan_start => true,
            Some(_) if pos + t > self.plan_start => {
                return Err(DeviceError::Use(
                    "a forward pass across the plan marker".into(),
                ));
            }
            _ => false,
        };
        if self.replays(tail, t, pos >= self.plan_start) {
            self.replay(model, tokens, tail, reads, adapts)?;
        } else {
            let x = self.eager(model, tokens, tail, reads, adapts)?;
            self.logits.clear();
            self.last = None;
            if tail > 0 {
                self.read_logits(&model.head(&x, b, t, tail)?)?;
            }
        }
        if let Some(ms) = &mut self.memory
            && !reads
        {
            ms.seen += t;
        }
        self.len += t;
        Ok(())
    }

    /// A pass launched one kernel at a time, at the next positions: the residual stream
    /// after the last block (b·t × D; b = 1 for a prompt that every sequence shares, run
    /// once on CUDA). On CUDA it goes through the fused kernels (unless turned off), whose
    /// attention reads the whole cache; elsewhere through candle's ops, over the positions
    /// so far.
    #[cfg_attr(not(feature = "cuda"), allow(unused_variables))]
    fn eager(
        &mut self,
        model: &DeviceModel,
        tokens: &[u32],
        tail: usize,
        reads: bool,
        adapts: bool,
    ) -> Result<Tensor, DeviceError> {
        let (dev, t, pos) = (&model.device, tokens.len(), self.len);
        let ids = Tensor::from_slice(tokens, t, dev)?;
        #[cfg(feature = "cuda")]
        if self.fused && dev.is_cuda() {
            let at = Tensor::arange(pos as u32, (pos + t) as u32, dev)?;
            // Rows that neither read memory nor adapt, with no logits wanted, are the same
            // in every sequence.
            let b = if tail == 0 && !reads && !adapts {
                1
            } else {
                self.batch
            };
            return self.fused_blocks(model, &ids, &at, b, reads, adapts);
        }
        self.blocks(model, &ids, &Positions::Host { pos }, reads, adapts)
    }

    /// Whether a pass of `t` rows with the logits of the last `tail` runs with its
    /// positions on the device ([`DeviceState::set_graphs`]): a decoding pass (`plan`: the
    /// plan rows, which neither stash prompt rows nor change shape with the position).
    fn replays(&self, tail: usize, t: usize, plan: bool) -> bool {
        let book = self.memory.as_ref().is_none_or(|ms| !ms.without_book);
        self.graphs && plan && book && tail > 0 && t <= GRAPH_MAX_ROWS
    }

    /// A decoding pass with its rows' tokens and positions in a device buffer (see
    /// [`DeviceState::set_graphs`]): the buffers of the pass's shape, written, run, read.
    fn replay(
        &mut self,
        model: &DeviceModel,
        tokens: &[u32],
        tail: usize,
        reads: bool,
        adapts: bool,
    ) -> Result<(), DeviceError> {
        let (t, dev) = (tokens.len(), &model.device);
        let mut rows = [0u32; 2 * GRAPH_MAX_ROWS];
        rows[..t].copy_from_slice(tokens);
        for (i, p) in rows[t..2 * t].iter_mut().enumerate() {
            *p = (self.len + i) as u32;
        }
        let key = (t, tail, reads, adapts);
        let mut r = match self.passes.remove(&key) {
            Some(r) => r,
            None => Replay::new(dev, t, self.batch * tail, model.cfg.vocab)?,
        };
        self.last = None;
        let ran = r
            .inputs
            .slice_set(&Tensor::from_slice(&rows[..2 * t], 2 * t, dev)?, 0, 0)
            .map_err(DeviceError::from)
            .and_then(|()| self.run(model, &mut r, reads, adapts))
            .and_then(|()| r.read_host());
        let ran = match ran {
            Ok(false) => self.read_logits(&r.out).map(|()| false),
            ran => ran,
        };
        self.passes.insert(key, r);
        if ran? {
            self.last = Some(key);
        }
        Ok(())
    }

    /// The logits of a pass, brought to the host (candle's copy is the vector kept).
    fn read_logits(&mut self, logits: &Tensor) -> Result<(), DeviceError> {
        self.logits = logits.flatten_all()?.to_vec1::<f32>()?;
        Ok(())
    }

    /// The pass of `r`, its kernels launched one by one: the logits into `r.out`.
    fn pass(
        &mut self,
        model: &DeviceModel,
        r: &Replay,
        reads: bool,
        adapts: bool,
    ) -> Result<(), DeviceError> {
        let t = r.inputs.dims1()? / 2;
        let ids = r.inputs.narrow(0, 0, t)?;
        let pos = r.inputs.narrow(0, t, t)?;
        #[cfg(feature = "cuda")]
        let x = if self.fused && model.device.is_cuda() {
            self.fused_blocks(model, &ids, &pos, self.batch, reads, adapts)?
        } else {
            self.blocks(model, &ids, &Positions::Device { pos }, reads, adapts)?
        };
        #[cfg(not(feature = "cuda"))]
        let x = self.blocks(model, &ids, &Positions::Device { pos }, reads, adapts)?;
        let tail = r.out.dims()[0] / self.batch;
        r.out
            .slice_set(&model.head(&x, self.batch, t, tail)?, 0, 0)?;
        Ok(())
    }

    /// Runs the pass of `r`: on CUDA through its graph ([`DeviceState::run_graph`]),
    /// elsewhere eagerly.
    fn run(
        &mut self,
        model: &DeviceModel,
        r: &mut Replay,
        reads: bool,
        adapts: bool,
    ) -> Result<(), DeviceError> {
        #[cfg(feature = "cuda")]
        if let Device::Cuda(cd) = &model.device {
            return self.run_graph(cd, model, r, reads, adapts);
        }
        self.pass(model, r, reads, adapts)
    }

    /// Runs the pass of `r` on CUDA: eagerly (filling candle's parameter cache), then
    /// captured, then replayed. A pass that cannot be captured runs eagerly, and this
    /// state stops trying (with a warning): the plan is the same, only slower.
    #[cfg(feature = "cuda")]
    fn run_graph(
        &mut self,
        cd: &candle_core::CudaDevice,
        model: &DeviceModel,
        r: &mut Replay,
        reads: bool,
        adapts: bool,
    ) -> Result<(), DeviceError> {
        use candle_core::cuda::cudarc::driver::sys;
        let graph_err = |e: &dyn std::fmt::Display| DeviceError::Graph(e.to_string());
        if let Stage::Captured(g) = &r.stage {
            return g.0.launch().map_err(|e| graph_err(&e));
        }
        let _cache = cd.enable_cuda_graph_htod_cache();
        if let Stage::Cold = r.stage {
            r.stage = Stage::Warm;
            return self.pass(model, r, reads, adapts);
        }
        let stream = cd.cuda_stream();
        let captured = {
            // (This thread may hold it alone already.)
            let _capturing =
                (!ALONE.get()).then(|| CAPTURES.read().unwrap_or_else(PoisonError::into_inner));
            stream
                .begin_capture(sys::CUstreamCaptureMode::CU_STREAM_CAPTURE_MODE_THREAD_LOCAL)
                .map_err(|e| graph_err(&e))
                .and_then(|()| {
                    let ran = self.pass(model, r, reads, adapts);
                    let graph = stream.end_capture(sys::CUgraphInstantiate_flags(0));
                    ran?;
                    graph
                        .map_err(|e| graph_err(&e))?
                        .ok_or_else(|| graph_err(&"an empty capture"))
                })
        };
        match captured {
            Ok(g) => {
                g.launch().map_err(|e| graph_err(&e))?;
                r.stage = Stage::Captured(Graph(g));
                Ok(())
            }
            Err(e) => {
                tracing::warn!("decoding passes run without CUDA graphs: {e}");
                self.graphs = false;
                self.pass(model, r, reads, adapts)
            }
        }
    }

    /// The blocks over the rows `ids` (t of them, every sequence), at `at`: the residual
    /// stream after the last block, B·t × D.
    fn blocks(
        &mut self,
        model: &DeviceModel,
        ids: &Tensor,
        at: &Positions,
        reads: bool,
        adapts: bool,
    ) -> Result<Tensor, DeviceError> {
        let c = &model.cfg;
        let (b, t) = (self.batch, ids.dims1()?);
        let (hd, heads, kvh) = (c.head_dim, c.heads, c.kv_heads);
        let group = heads / kvh;
        let mut x = self.embed(model, ids, b)?;
        // Rotary tables of the rows, the positions attention reads, the additive mask
        // (group·t × n) and where the rows' keys and values go.
        let (cos, sin, n, mask, write) = match at {
            Positions::Host { pos } => {
                let n = pos + t;
                let mask = if t > 1 {
                    // Row (g, i) of a KV group attends to positions ≤ pos + i.
                    self.mask.clear();
                    for _ in 0..group {
                        for i in 0..t {
                            self.mask.extend(
                                (0..n).map(|j| if j > pos + i { f32::NEG_INFINITY } else { 0.0 }),
                            );
                        }
                    }
                    let m = Tensor::from_slice(&self.mask, (group * t, n), &model.device)?;
                    Some(m.to_dtype(model.dtype)?)
                } else {
                    None
                };
                let cos = model.cos.narrow(0, *pos, t)?;
                let sin = model.sin.narrow(0, *pos, t)?;
                (cos, sin, n, mask, KvWrite::At(*pos))
            }
            Positions::Device { pos } => {
                // The whole cache, positions after a row's own masked out (weight 0, as
                // −∞ gives: exp(−10⁴ − max) is 0 in f32).
                let rows = pos
                    .unsqueeze(0)?
                    .broadcast_as((group, t))?
                    .contiguous()?
                    .reshape((group * t, 1))?;
                let mask = self
                    .columns
                    .broadcast_le(&rows)?
                    .to_dtype(model.dtype)?
                    .affine(1e4, -1e4)?;
                let slots = pos
                    .reshape((1, 1, t, 1))?
                    .broadcast_as((b, kvh, t, hd))?
                    .contiguous()?;
                let cos = model.cos.index_select(pos, 0)?;
                let sin = model.sin.index_select(pos, 0)?;
                let n = self.columns.dims()[1];
                (cos, sin, n, Some(mask), KvWrite::Slots(slots))
            }
        };
        let rope_fn = match c.rope_style {
            RopeStyle::Interleaved => rope_i,
            RopeStyle::Halves => rope,
        };
        let (qd, kvd) = (c.q_dim(), c.kv_dim());
        let wide_softmax = b * heads * t <= WIDE_SOFTMAX_ROWS;
        for (li, blk) in model.blocks.iter().enumerate() {
            let h = rms_norm(&x, &blk.attn_norm, c.rms_eps)?;
            let mut qkv = h.matmul(&blk.wqkv.t()?)?; // bt × (qd + 2 kvd)
            if let Some(bias) = &blk.bqkv {
                qkv = qkv.broadcast_add(bias)?;
            }
            let split = |at: usize, w: usize, hs: usize| -> Result<Tensor, DeviceError> {
                Ok(qkv
                    .narrow(1, at, w)?
                    .reshape((b, t, hs, hd))?
                    .transpose(1, 2)?
                    .contiguous()?)
            };
            let q = rope_fn(&split(0, qd, heads)?, &cos, &sin)?; // b × H × t × hd
            let k = rope_fn(&split(qd, kvd, kvh)?, &cos, &sin)?; // b × KV × t × hd
            let v = split(qd + kvd, kvd, kvh)?;
            match &write {
                KvWrite::At(pos) => {
                    self.k[li].slice_set(&k, 2, *pos)?;
                    self.v[li].slice_set(&v, 2, *pos)?;
                }
                KvWrite::Slots(s) => {
                    self.k[li].scatter_set(s, &k, 2)?;
                    self.v[li].scatter_set(s, &v, 2)?;
                }
            }
            let keys = self.k[li].narrow(2, 0, n)?; // b × KV × n × hd
            let values = self.v[li].narrow(2, 0, n)?;
            // The heads of a KV group as rows of one product: b × KV × (group·t) × hd.
            let q = q.reshape((b, kvh, group * t, hd))?;
            let mut att = q.matmul(&keys.t()?)?; // scaled through the query rows
            if let Some(m) = &mask {
                att = att.broadcast_add(m)?;
            }
            let att = if wide_softmax {
                softmax_last(&att)?
            } else {
                softmax_last_dim(&att)?
            };
            let o = match &write {
                KvWrite::At(_) => att.matmul(&values)?,
                // Whole cache: one product per chunk of positions, then their sum.
                KvWrite::Slots(_) => {
                    let (r, chunks) = (group * t, n / ATTN_CHUNK);
                    // (b·KV) × chunks × r × ATTN_CHUNK (candle's products take two batch
                    // dimensions at most); with one row or one chunk that is the rows' own
                    // order, and a transpose would leave a size-1 dimension with a stride
                    // the product refuses.
                    let g = b * kvh;
                    let att = if r == 1 || chunks == 1 {
                        att.reshape((g, chunks, r, ATTN_CHUNK))?
                    } else {
                        att.reshape((g, r, chunks, ATTN_CHUNK))?
                            .transpose(1, 2)?
                            .contiguous()?
                    };
                    att.matmul(&values.reshape((g, chunks, ATTN_CHUNK, hd))?)?
                        .sum(1)?
                }
            };
            let o = o
                .reshape((b, heads, t, hd))?
                .transpose(1, 2)?
                .contiguous()?
                .reshape((b * t, qd))?;
            x = (x + o.matmul(&blk.wo.t()?)?)?;
            let h = rms_norm(&x, &blk.ffn_norm, c.rms_eps)?;
            let gu = h.matmul(&blk.wgu.t()?)?;
            let a = (gu.narrow(1, 0, c.ffn)?.silu()? * gu.narrow(1, c.ffn, c.ffn)?)?;
            x = (x + a.matmul(&blk.wdown.t()?)?)?;
            x = self.after_block(model, li, x, b, t, reads, adapts)?;
        }
        Ok(x)
    }

    /// The rows `ids` (t of them) embedded for each of `b` sequences: b·t × D.
    fn embed(&self, model: &DeviceModel, ids: &Tensor, b: usize) -> Result<Tensor, DeviceError> {
        let (t, d) = (ids.dims1()?, model.cfg.hidden);
        let x = model.embed.index_select(ids, 0)?; // t × D
        if b == 1 {
            return Ok(x);
        }
        Ok(x.unsqueeze(0)?
            .broadcast_as((b, t, d))?
            .contiguous()?
            .reshape((b * t, d))?)
    }

    /// What follows block `li` (rows of `b` sequences): the memory layer, then the adapter
    /// (on the rows it adapts).
    #[allow(clippy::too_many_arguments)]
    fn after_block(
        &mut self,
        model: &DeviceModel,
        li: usize,
        x: Tensor,
        b: usize,
        t: usize,
        reads: bool,
        adapts: bool,
    ) -> Result<Tensor, DeviceError> {
        let x = self.memory_layer(model, li, x, b, t, reads)?;
        match model.adapter.as_ref().filter(|_| adapts) {
            Some(ad) => ad.apply(li, x, model.cfg.hidden, model.dtype),
            None => Ok(x),
        }
    }

    /// [`DeviceState::blocks`] on CUDA through the fused kernels (`fused.rs`; docs/device.md,
    /// "Fused kernels and the warm-up"): 13 kernels a block where the composed ops launch
    /// about 29. The rows' positions are `pos` (t u32 on the device); attention reads the
    /// whole cache under the rows' masks. With `b` = 1 of several sequences the rows are a
    /// prompt that every sequence shares: they run once, and their keys and values go to
    /// every sequence's cache.
    #[cfg(feature = "cuda")]
    #[allow(clippy::too_many_arguments)]
    fn fused_blocks(
        &mut self,
        model: &DeviceModel,
        ids: &Tensor,
        pos: &Tensor,
        b: usize,
        reads: bool,
        adapts: bool,
    ) -> Result<Tensor, DeviceError> {
        use super::fused;
        let c = &model.cfg;
        let t = ids.dims1()?;
        let h = fused::Heads {
            heads: c.heads,
            kv: c.kv_heads,
            dim: c.head_dim,
        };
        let (g, r) = (b * h.kv, c.heads / c.kv_heads * t);
        let n = self.columns.dims()[1];
        let halves = matches!(c.rope_style, RopeStyle::Halves);
        let mut x = self.embed(model, ids, b)?;
        for (li, blk) in model.blocks.iter().enumerate() {
            let hn = rms_norm(&x, &blk.attn_norm, c.rms_eps)?;
            let qkv = hn.matmul(&blk.wqkv.t()?)?;
            let q = fused::rope_store(
                &qkv,
                blk.bqkv.as_ref(),
                (&model.cos, &model.sin),
                pos,
                (&self.k[li], &self.v[li]),
                h,
                halves,
            )?;
            // The caches of the rows' sequences (all of them, or the first one, which
            // holds the shared prompt like the others).
            let (k, v) = (self.k[li].narrow(0, 0, b)?, self.v[li].narrow(0, 0, b)?);
            // b × KV × (group·t) × n scores (scaled through the query rows), then the
            // weights chunk-major: one product per chunk of positions, summed per row.
            let att = q.reshape((b, h.kv, r, h.dim))?.matmul(&k.t()?)?;
            let att = fused::masked_softmax(&att.reshape((g, r, n))?, pos, ATTN_CHUNK)?;
            let values = v.reshape((g, n / ATTN_CHUNK, ATTN_CHUNK, h.dim))?;
            let o = fused::chunk_sum(&att.matmul(&values)?, b, h)?;
            let (sum, hn) =
                fused::add_rms_norm(&x, &o.matmul(&blk.wo.t()?)?, &blk.ffn_norm, c.rms_eps)?;
            let a = fused::silu_mul(&hn.matmul(&blk.wgu.t()?)?)?;
            x = (sum + a.matmul(&blk.wdown.t()?)?)?;
            x = self.after_block(model, li, x, b, t, reads, adapts)?;
        }
        Ok(x)
    }

    /// After block `li`: stashes the prompt rows (writing rows) or reads memory (plan rows).
    fn memory_layer(
        &mut self,
        model: &DeviceModel,
        li: usize,
        x: Tensor,
        b: usize,
        t: usize,
        reads: bool,
    ) -> Result<Tensor, DeviceError> {
        let (Some(ms), Some(mem)) = (&mut self.memory, &model.memory) else {
            return Ok(x);
        };
        let Some(i) = mem.cfg.slot_of(li) else {
            return Ok(x);
        };
        let d = model.cfg.hidden;
        if !reads {
            if self.len >= ms.write_from {
                // The sequences share the prompt: sequence 0's rows stand for all.
                let rows = x.narrow(0, 0, t)?.to_dtype(DType::F32)?;
                ms.prompt[i].slice_set(&rows, 0, ms.seen)?;
            }
            return Ok(x);
        }
        let p = mem.layer(i);
        let r = if ms.without_book {
            ms.m[i]
                .unsqueeze(0)?
                .broadcast_as(ms.r[i].shape())?
                .contiguous()?
        } else {
            ms.r[i].clone()
        };
        let x32 = x.reshape((b, t, d))?.to_dtype(DType::F32)?;
        let y = read_memory(&p, &x32, &ms.m[i], &ms.keys[i], &r, mem.cfg.key_dim)?;
        Ok(y.to_dtype(model.dtype)?.reshape((b * t, d))?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::memory::graph::{self, FrozenTop, MemoryVars, Vq};
    use crate::memory::tests::{
        VOCAB, live_weights, tiny_adapter_cfg, tiny_cfg, tiny_file, tiny_gguf,
    };
    use crate::memory::{AdapterHook, MemoryHook, MemoryWeights};
    use crate::model::generate::prefill;
    use crate::model::kv_cache::KvCache;
    use crate::model::llama::{Model, Row};

    fn example() -> (Vec<u32>, usize) {
        let tokens: Vec<u32> = (0..20u32).map(|i| (i * 37 + 5) % VOCAB as u32).collect();
        (tokens, 13)
    }

    /// Logits of every plan row on the CPU backbone with `hook` (one row at a time).
    fn cpu_plan_logits(
        model: &Model,
        tokens: &[u32],
        plan_start: usize,
        hook: &mut dyn crate::model::llama::BlockHook,
    ) -> Vec<Vec<f32>> {
        let mut scratch = model.scratch(16, 1);
        let mut cache = KvCache::new(model.config(), tokens.len());
        prefill(model, &mut scratch, &mut cache, &tokens[..plan_start], hook).unwrap();
        let mut out = Vec::new();
        for &t in &tokens[plan_start..tokens.len() - 1] {
            let row = [Row { seq: 0, token: t }];
            model
                .forward(&mut scratch, &row, &mut [&mut cache], hook, true)
                .unwrap();
            out.push(scratch.logits().to_vec());
        }
        out
    }

    /// The same on the device path, `batch` sequences; plan rows fed `chunk` at a time
    /// (logits after each chunk's last row).
    fn device_plan_logits(
        model: &DeviceModel,
        tokens: &[u32],
        plan_start: usize,
        batch: usize,
    ) -> (Vec<Vec<f32>>, Vec<u8>) {
        let mut st = model.state(batch, tokens.len(), 32).unwrap();
        st.reset(None).unwrap();
        st.prompt(model, &tokens[..=plan_start]).unwrap();
        let codes = st.procedure().map(<[u8]>::to_vec).unwrap_or_default();
        st.start(model, tokens[plan_start]).unwrap();
        let mut out = vec![st.logits().to_vec()];
        for &t in &tokens[plan_start + 1..tokens.len() - 1] {
            st.forward(model, &[t], true).unwrap();
            out.push(st.logits().to_vec());
        }
        (out, codes)
    }

    fn max_diff(a: &[Vec<f32>], b: &[Vec<f32>]) -> f32 {
        a.iter()
            .zip(b)
            .flat_map(|(x, y)| x.iter().zip(y).map(|(p, q)| (p - q).abs()))
            .fold(0.0, f32::max)
    }

    #[test]
    fn device_forward_matches_the_cpu_backbone_and_the_training_graph() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tiny.gguf");
        let t = tiny_gguf(&path, 5);
        let g = GgufFile::open(&path).unwrap();
        let model = Model::load(&g, 1).unwrap();
        let cfg = tiny_cfg();
        let tensors = live_weights(&cfg, 21);
        let w = MemoryWeights::from_tensors(cfg.clone(), &tensors).unwrap();
        let (tokens, start) = example();
        let dev = DeviceModel::load(&g, Some(&w), &Device::Cpu, DType::F32, 64).unwrap();
        let plain = DeviceModel::load(&g, None, &Device::Cpu, DType::F32, 64).unwrap();

        let base = cpu_plan_logits(&model, &tokens, start, &mut ());
        let mut hook = MemoryHook::new(&w, 1, 32);
        hook.begin(0, start).unwrap();
        let cpu = cpu_plan_logits(&model, &tokens, start, &mut hook);
        let (got, codes) = device_plan_logits(&dev, &tokens, start, 1);
        let (got_plain, _) = device_plan_logits(&plain, &tokens, start, 1);
        // The backbone quantizes activations to 8 bits, the device path does not: both
        // the base logits and the memory's effect must agree far beyond that noise.
        let effect = max_diff(&cpu, &base);
        assert!(effect > 0.5, "memory effect {effect}");
        assert!(max_diff(&got_plain, &base) < 0.05 * effect);
        let err = max_diff(&got, &cpu);
        assert!(
            err < 0.05 * effect,
            "device vs cpu: {err} (effect {effect})"
        );

        // The codes of R are the training graph's.
        let mut scratch = model.scratch(16, 1);
        let f = graph::extract(&model, &mut scratch, &cfg, None, &tokens, start).unwrap();
        let top = FrozenTop::from_tensors(
            model.config(),
            cfg.layers[0] + 1,
            &t,
            DType::F32,
            &Device::Cpu,
        )
        .unwrap();
        let vars = MemoryVars::new(cfg.clone(), &tensors, DType::F32, &Device::Cpu).unwrap();
        let batch = graph::Batch::from_features(&top, &[&f]).unwrap();
        let (losses, _) = graph::forward(&top, &vars, &batch, Vq::Constant).unwrap();
        let per = cfg.slots * cfg.chunks();
        for (i, wr) in losses.written.iter().enumerate() {
            assert_eq!(wr.codes, codes[i * per..(i + 1) * per], "layer {i}");
        }
    }

    #[test]
    fn the_adapter_on_the_device_matches_the_cpu_hook() {
        let (_dir, g) = tiny_file(5);
        let model = Model::load(&g, 1).unwrap();
        let cfg = tiny_adapter_cfg();
        let w = MemoryWeights::from_tensors(cfg.clone(), &live_weights(&cfg, 21)).unwrap();
        let (tokens, start) = example();
        let dev = DeviceModel::load(&g, Some(&w), &Device::Cpu, DType::F32, 64).unwrap();
        let base = cpu_plan_logits(&model, &tokens, start, &mut ());
        let mut hook = AdapterHook::new(&w).unwrap();
        hook.begin(start);
        let cpu = cpu_plan_logits(&model, &tokens, start, &mut hook);
        // Two sequences: both read the same adapted rows; no procedure to give them.
        let (got, codes) = device_plan_logits(&dev, &tokens, start, 2);
        assert!(codes.is_empty());
        let effect = max_diff(&cpu, &base);
        assert!(effect > 0.5, "adapter effect {effect}");
        let first: Vec<Vec<f32>> = got.iter().map(|l| l[..VOCAB].to_vec()).collect();
        let second: Vec<Vec<f32>> = got.iter().map(|l| l[VOCAB..].to_vec()).collect();
        assert_eq!(first, second);
        let err = max_diff(&first, &cpu);
        assert!(
            err < 0.05 * effect,
            "device vs cpu: {err} (effect {effect})"
        );
    }

    #[test]
    fn branches_share_the_prompt_and_differ_only_in_r() {
        let (_dir, g) = tiny_file(7);
        let cfg = tiny_cfg();
        let w = MemoryWeights::from_tensors(cfg.clone(), &live_weights(&cfg, 3)).unwrap();
        let dev = DeviceModel::load(&g, Some(&w), &Device::Cpu, DType::F32, 64).unwrap();
        let (tokens, start) = example();
        let (one, codes) = device_plan_logits(&dev, &tokens, start, 1);
        let (two, codes2) = device_plan_logits(&dev, &tokens, start, 2);
        assert_eq!(codes, codes2);
        for (a, b) in one.iter().zip(&two) {
            let v = a.len();
            assert!(max_diff(std::slice::from_ref(a), &[b[..v].to_vec()]) < 1e-4);
            assert!(max_diff(std::slice::from_ref(a), &[b[v..].to_vec()]) < 1e-4);
        }

        // Another R in sequence 1 changes its logits, not sequence 0's.
        let mut st = dev.state(2, tokens.len(), 32).unwrap();
        st.reset(None).unwrap();
        st.prompt(&dev, &tokens[..=start]).unwrap();
        let other: Vec<u8> = codes.iter().map(|c| (c + 1) % cfg.units as u8).collect();
        st.set_procedure(&dev, 1, &other).unwrap();
        st.start(&dev, tokens[start]).unwrap();
        let v = VOCAB;
        let l = st.logits();
        assert!(max_diff(&[l[..v].to_vec()], &[one[0].clone()]) < 1e-4);
        assert!(max_diff(&[l[v..].to_vec()], &[one[0].clone()]) > 1e-3);
        assert!(st.set_procedure(&dev, 2, &other).is_err());
        assert!(st.set_procedure(&dev, 0, &other[1..]).is_err());
    }

    /// Two plans of decoding passes (one row, drafts of three with all logits, two
    /// rejected, forced pairs with the last logits), with graphs' fixed-shape passes (after
    /// a warm-up) or not, after a prefix that puts the prompt across the cache's first two
    /// attention chunks.
    fn passes(model: &DeviceModel, graphs: bool, fused: bool) -> Vec<Vec<f32>> {
        let (tokens, start) = example();
        let filler: Vec<u32> = tokens
            .iter()
            .copied()
            .cycle()
            .take(ATTN_CHUNK - 4)
            .collect();
        let prefix = model.prefix(&filler, 2).unwrap();
        let mut st = model.state(2, filler.len() + tokens.len() + 8, 32).unwrap();
        st.set_graphs(graphs);
        st.set_fused(fused);
        // Its passes leave nothing behind: the plans below equal the host-positioned ones.
        st.warm_up(model, &prefix, 4).unwrap();
        let mut out = Vec::new();
        for shift in [0, 3] {
            st.reset(Some(&prefix)).unwrap();
            st.prompt(model, &tokens[shift..=start]).unwrap();
            st.start(model, tokens[start]).unwrap();
            out.push(st.logits().to_vec());
            let plan = &tokens[start + 1..];
            st.forward(model, &plan[..1], true).unwrap();
            out.push(st.logits().to_vec());
            st.forward_tail(model, &plan[1..4], 3).unwrap();
            out.push(st.logits().to_vec());
            st.truncate(st.len() - 2);
            st.forward_tail(model, &plan[2..4], 1).unwrap();
            out.push(st.logits().to_vec());
            st.forward(model, &plan[4..5], true).unwrap();
            out.push(st.logits().to_vec());
        }
        // No capture failed (which would have turned the graphs off, with a warning).
        assert_eq!(st.graphs, graphs);
        out
    }

    #[test]
    fn fixed_shape_passes_equal_host_positioned_ones() {
        let (_dir, g) = tiny_file(9);
        let cfg = tiny_cfg();
        let memory = MemoryWeights::from_tensors(cfg.clone(), &live_weights(&cfg, 4)).unwrap();
        let acfg = tiny_adapter_cfg();
        let adapter = MemoryWeights::from_tensors(acfg.clone(), &live_weights(&acfg, 5)).unwrap();
        for w in [None, Some(&memory), Some(&adapter)] {
            let dev = DeviceModel::load(&g, w, &Device::Cpu, DType::F32, 2 * ATTN_CHUNK).unwrap();
            let (host, fixed) = (passes(&dev, false, false), passes(&dev, true, false));
            assert_eq!(host.len(), fixed.len());
            for (a, b) in host.iter().zip(&fixed) {
                assert_eq!(a.len(), b.len());
                assert!(max_diff(std::slice::from_ref(a), std::slice::from_ref(b)) < 1e-4);
            }
            // The second plan's prompt differs: so do its logits (M was rewritten).
            assert!(max_diff(&host[..1], &host[5..6]) > 1e-3);
        }
    }

    /// Needs a GPU (`cargo test --features cuda` where one is; docs/device.md, "Fused
    /// kernels and the warm-up"): the fused kernels' graphs give the logits of candle's
    /// composed ops and of the CPU device, with no memory, with the memory module and with
    /// the adapter.
    #[cfg(feature = "cuda")]
    #[test]
    fn fused_passes_on_cuda_equal_the_composed_ones() {
        let (_dir, g) = tiny_file(9);
        let cfg = tiny_cfg();
        let memory = MemoryWeights::from_tensors(cfg.clone(), &live_weights(&cfg, 4)).unwrap();
        let acfg = tiny_adapter_cfg();
        let adapter = MemoryWeights::from_tensors(acfg.clone(), &live_weights(&acfg, 5)).unwrap();
        let gpu = Backend::Cuda(0).device().unwrap();
        let n = 2 * ATTN_CHUNK;
        for w in [None, Some(&memory), Some(&adapter)] {
            let cpu = DeviceModel::load(&g, w, &Device::Cpu, DType::F32, n).unwrap();
            let want = passes(&cpu, false, false);
            for dt in [DType::F32, DType::BF16] {
                let dev = DeviceModel::load(&g, w, &gpu, dt, n).unwrap();
                let fused = passes(&dev, true, true);
                let composed = passes(&dev, true, false);
                assert_eq!(fused.len(), want.len());
                let (e_f, e_c) = (max_diff(&fused, &want), max_diff(&composed, &want));
                // f32: summation order only. bf16: the weights' rounding dominates (both
                // paths were 0.716 off the f32 logits on the H200); the fused kernels may
                // add no more error than candle's ops.
                let ok = match dt {
                    DType::F32 => e_f < 1e-3 && e_c < 1e-3,
                    _ => e_f < 1.1 * e_c + 1e-2,
                };
                assert!(
                    ok,
                    "{dt:?}: fused {e_f}, composed {e_c} off the CPU's f32 logits"
                );
            }
        }
    }

    /// Needs a GPU: devices on several threads of one process open, capture, run and
    /// close while the others capture (what `nesypr eval --parallel N --device cuda`
    /// does; it broke captures and crashed in session 16), every one keeping its graphs
    /// and giving the logits of a device alone.
    #[cfg(feature = "cuda")]
    #[test]
    fn devices_on_threads_keep_their_graphs_while_others_open_and_close() {
        let (_dir, g) = tiny_file(9);
        let cfg = tiny_cfg();
        let memory = MemoryWeights::from_tensors(cfg.clone(), &live_weights(&cfg, 4)).unwrap();
        let n = 2 * ATTN_CHUNK;
        let run = || {
            let gpu = Backend::Cuda(0).device().unwrap();
            let dev = DeviceModel::load(&g, Some(&memory), &gpu, DType::BF16, n).unwrap();
            let out = passes(&dev, true, true);
            outside_captures(|| drop((dev, gpu)));
            out
        };
        let alone = run();
        std::thread::scope(|s| {
            for _ in 0..8 {
                s.spawn(|| {
                    for _ in 0..3 {
                        let e = max_diff(&run(), &alone);
                        assert!(e < 1e-3, "{e} off the logits of a device alone");
                    }
                });
            }
        });
    }

    #[test]
    fn a_shared_prefix_equals_recomputing_it_and_bad_use_is_an_error() {
        let (_dir, g) = tiny_file(9);
        let dev = DeviceModel::load(&g, None, &Device::Cpu, DType::F32, 64).unwrap();
        let (tokens, _) = example();
        let mut whole = dev.state(1, 32, 1).unwrap();
        whole.reset(None).unwrap();
        whole.forward(&dev, &tokens, true).unwrap();
        let prefix = dev.prefix(&tokens[..8], 1).unwrap();
        let mut st = dev.state(1, 32, 1).unwrap();
        for _ in 0..2 {
            // The second reset finds the prefix in place.
            st.reset(Some(&prefix)).unwrap();
            assert_eq!(st.len(), 8);
            st.forward(&dev, &tokens[8..], true).unwrap();
            let e = max_diff(&[st.logits().to_vec()], &[whole.logits().to_vec()]);
            assert!(e < 1e-4, "{e}");
        }
        assert!(matches!(
            st.forward(&dev, &[0; 13], false),
            Err(DeviceError::CacheFull { need: 13, left: 12 })
        ));
        assert!(st.forward(&dev, &[VOCAB as u32], false).is_err());
        assert!(
            st.reset(Some(&dev.prefix(&tokens[..4], 2).unwrap()))
                .is_err()
        );
        assert!(dev.state(1, 65, 1).is_err());
        assert!("cuda:x".parse::<Backend>().is_err());
        assert_eq!("cuda:1".parse::<Backend>().unwrap(), Backend::Cuda(1));
        assert!(Backend::Cpu.device().is_err());
        #[cfg(not(feature = "cuda"))]
        assert!(matches!(
            Backend::Cuda(0).device(),
            Err(DeviceError::NoCuda)
        ));
    }
}
