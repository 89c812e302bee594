//! The memory module's equations as a candle autograd graph, for training (D1): the prompt
//! and the blocks below the first memory layer run once in the fast backbone (their
//! outputs are [`Features`]); the graph covers the memory layers, the frozen base blocks
//! between and above them (weights dequantized to f32, the prompt's keys and values as
//! constants), the final norm and the output head. The equations are those of
//! [`MemoryHook`](super::MemoryHook), written once more with tensors.

use std::collections::HashMap;

use candle_core::{D, DType, Device, Tensor, Var};

use super::{MemoryConfig, MemoryError, NORM_EPS, NamedTensors, vq};
use crate::model::llama::{Config, RopeStyle};

/// What the backbone computes once per example (without memory), and the targets.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Features {
    /// Position of the plan marker: W prompt positions come before it.
    pub plan_start: usize,
    /// Per memory layer: the hidden states after that block of the prompt rows that write
    /// memory (those after the shared prefix, if any; rows × D).
    pub prompt: Vec<Vec<f32>>,
    /// The plan rows (the marker and the plan tokens but the last; P rows) after the first
    /// memory layer's block, before its memory read (P × D).
    pub plan: Vec<f32>,
    /// Per block above the first memory layer: the prompt's keys and values (W × kv_dim).
    pub kv: Vec<(Vec<f32>, Vec<f32>)>,
    /// The token each plan row must predict (P).
    pub targets: Vec<u32>,
}

/// One frozen decoder block, f32 (matrices stored transposed, `in × out`).
struct Block {
    attn_norm: Tensor,
    wq: Tensor,
    wk: Tensor,
    wv: Tensor,
    wo: Tensor,
    bias: Option<[Tensor; 3]>,
    ffn_norm: Tensor,
    w_gate: Tensor,
    w_up: Tensor,
    w_down: Tensor,
}

/// The frozen base model from block `first` up, on one device. Loaded from block 0 it
/// also holds the token embedding and computes an example's [`Batch`] itself
/// ([`FrozenTop::extract`]), so that a GPU needs no features from the host.
pub struct FrozenTop {
    cfg: Config,
    /// Index of the first block in `blocks`.
    first: usize,
    blocks: Vec<Block>,
    /// The token embedding (vocab × D), when `first` is 0.
    embed: Option<Tensor>,
    out_norm: Tensor,
    /// Output head, transposed: D × vocab.
    output: Tensor,
    inv_freq: Vec<f32>,
    dtype: DType,
    dev: Device,
}

/// Rotary tables and the additive attention mask of one batch, shared by every block.
struct Positions {
    /// (B × rows × 1 × hd/2) each.
    cos: Tensor,
    sin: Tensor,
    /// (B × 1 × rows × (Wmax + rows)).
    mask: Tensor,
}

impl FrozenTop {
    /// Takes GGUF-named f32 tensors (`blk.N.*` for N ≥ `first`, `output_norm.weight`,
    /// `output.weight` or the tied `token_embd.weight`, optional `rope_freqs.weight`;
    /// `token_embd.weight` is kept as the embedding when `first` is 0) and moves them to
    /// `dev`.
    pub fn from_tensors(
        cfg: &Config,
        first: usize,
        t: &HashMap<String, Tensor>,
        dtype: DType,
        dev: &Device,
    ) -> Result<Self, MemoryError> {
        let get = |n: &str| -> Result<Tensor, MemoryError> {
            t.get(n)
                .ok_or_else(|| MemoryError::Config(format!("base tensor {n} is missing")))
                .and_then(|x| Ok(x.to_dtype(dtype)?.to_device(dev)?))
        };
        let tr = |n: &str| -> Result<Tensor, MemoryError> { Ok(get(n)?.t()?.contiguous()?) };
        let mut blocks = Vec::new();
        for i in first..cfg.layers {
            let n = |s: &str| format!("blk.{i}.{s}");
            let bias = if cfg.arch == "qwen2" {
                Some([
                    get(&n("attn_q.bias"))?,
                    get(&n("attn_k.bias"))?,
                    get(&n("attn_v.bias"))?,
                ])
            } else {
                None
            };
            blocks.push(Block {
                attn_norm: get(&n("attn_norm.weight"))?,
                wq: tr(&n("attn_q.weight"))?,
                wk: tr(&n("attn_k.weight"))?,
                wv: tr(&n("attn_v.weight"))?,
                wo: tr(&n("attn_output.weight"))?,
                bias,
                ffn_norm: get(&n("ffn_norm.weight"))?,
                w_gate: tr(&n("ffn_gate.weight"))?,
                w_up: tr(&n("ffn_up.weight"))?,
                w_down: tr(&n("ffn_down.weight"))?,
            });
        }
        let output = if t.contains_key("output.weight") {
            tr("output.weight")?
        } else {
            tr("token_embd.weight")?
        };
        let embed = if first == 0 {
            Some(get("token_embd.weight")?)
        } else {
            None
        };
        let hd = cfg.head_dim;
        let factors = match t.get("rope_freqs.weight") {
            Some(f) => Some(f.to_dtype(DType::F32)?.to_vec1::<f32>()?),
            None => None,
        };
        let inv_freq = (0..hd / 2)
            .map(|i| {
                let f = cfg.rope_base.powf(-((2 * i) as f32) / hd as f32);
                factors.as_ref().map_or(f, |fs| f / fs[i])
            })
            .collect();
        Ok(Self {
            cfg: cfg.clone(),
            first,
            blocks,
            embed,
            out_norm: get("output_norm.weight")?,
            output,
            inv_freq,
            dtype,
            dev: dev.clone(),
        })
    }

    /// Reads and dequantizes the tensors `from_tensors` needs from a GGUF file.
    pub fn load(
        path: &std::path::Path,
        cfg: &Config,
        first: usize,
        dtype: DType,
        dev: &Device,
    ) -> Result<Self, MemoryError> {
        use candle_core::quantized::gguf_file;
        let file = path.display().to_string();
        let err = |msg: String| MemoryError::Weights {
            file: file.clone(),
            msg,
        };
        let mut f = std::fs::File::open(path).map_err(|e| err(e.to_string()))?;
        let content = gguf_file::Content::read(&mut f).map_err(|e| err(e.to_string()))?;
        let mut t = HashMap::new();
        let names: Vec<String> = content.tensor_infos.keys().cloned().collect();
        for name in names {
            let wanted = match name.strip_prefix("blk.") {
                Some(rest) => rest
                    .split('.')
                    .next()
                    .and_then(|b| b.parse::<usize>().ok())
                    .is_some_and(|b| b >= first),
                None => true,
            };
            if !wanted
                || (first > 0
                    && name == "token_embd.weight"
                    && content.tensor_infos.contains_key("output.weight"))
            {
                continue;
            }
            let q = content
                .tensor(&mut f, &name, &Device::Cpu)
                .map_err(|e| err(e.to_string()))?;
            t.insert(name, q.dequantize(&Device::Cpu)?);
        }
        Self::from_tensors(cfg, first, &t, dtype, dev)
    }

    pub fn first(&self) -> usize {
        self.first
    }

    pub fn device(&self) -> &Device {
        &self.dev
    }

    /// Rotary tables for rows at positions `w[b] + i` (i < `rows`) of each example `b`,
    /// and the mask over `wmax` prompt keys (those of example `b` below `w[b]` valid) and
    /// the rows' own keys (causal).
    /// When every example starts at the same position, the tables have one row for all.
    fn positions(&self, w: &[usize], wmax: usize, rows: usize) -> Result<Positions, MemoryError> {
        let h = self.inv_freq.len();
        let w = if w.windows(2).all(|p| p[0] == p[1]) {
            &w[..w.len().min(1)]
        } else {
            w
        };
        let bs = w.len();
        let (mut c, mut s) = (
            Vec::with_capacity(bs * rows * h),
            Vec::with_capacity(bs * rows * h),
        );
        for &start in w {
            for p in start..start + rows {
                for f in &self.inv_freq {
                    let (sn, cs) = (p as f32 * f).sin_cos();
                    c.push(cs);
                    s.push(sn);
                }
            }
        }
        let n = wmax + rows;
        let mut mask = Vec::with_capacity(bs * rows * n);
        for &wb in w {
            for i in 0..rows {
                mask.extend(
                    (0..n)
                        .map(|j| Batch::mask_value(if j < wmax { j < wb } else { j - wmax <= i })),
                );
            }
        }
        let up = |v: Vec<f32>, shape: &[usize]| -> Result<Tensor, MemoryError> {
            Ok(Tensor::from_vec(v, shape, &self.dev)?.to_dtype(self.dtype)?)
        };
        Ok(Positions {
            cos: up(c, &[bs, rows, 1, h])?,
            sin: up(s, &[bs, rows, 1, h])?,
            mask: up(mask, &[bs, 1, rows, n])?,
        })
    }

    /// x (B × rows × heads × hd) rotated.
    fn rope(&self, x: &Tensor, pos: &Positions) -> Result<Tensor, MemoryError> {
        let (bs, n, heads, hd) = x.dims4()?;
        let half = hd / 2;
        let (x0, x1) = match self.cfg.rope_style {
            RopeStyle::Interleaved => {
                let x = x.reshape((bs, n, heads, half, 2))?;
                (
                    x.narrow(4, 0, 1)?.squeeze(4)?,
                    x.narrow(4, 1, 1)?.squeeze(4)?,
                )
            }
            RopeStyle::Halves => (x.narrow(3, 0, half)?, x.narrow(3, half, half)?),
        };
        let (cos, sin) = (&pos.cos, &pos.sin);
        let o0 = (x0.broadcast_mul(cos)? - x1.broadcast_mul(sin)?)?;
        let o1 = (x0.broadcast_mul(sin)? + x1.broadcast_mul(cos)?)?;
        Ok(match self.cfg.rope_style {
            RopeStyle::Interleaved => Tensor::stack(&[o0, o1], 4)?.reshape((bs, n, heads, hd))?,
            RopeStyle::Halves => Tensor::cat(&[o0, o1], 3)?,
        })
    }

    /// Block `b` (absolute index) on the rows `x` (B × P × D) placed by `pos`, over the
    /// prompt's keys and values `kv` (B × Wmax × kv_dim, keys already rotated), if any.
    /// Returns the rows' output and their own rotated keys and values (B × P × kv_dim).
    fn block(
        &self,
        b: usize,
        x: &Tensor,
        pos: &Positions,
        kv: Option<(&Tensor, &Tensor)>,
    ) -> Result<(Tensor, Tensor, Tensor), MemoryError> {
        let c = &self.cfg;
        let blk = &self.blocks[b - self.first];
        let (bs, p, _) = x.dims3()?;
        let (h, kvh, hd) = (c.heads, c.kv_heads, c.head_dim);
        let xn = rms_norm(x, &blk.attn_norm, c.rms_eps)?;
        let (mut q, mut k, mut v) = (
            frozen(&xn, &blk.wq)?,
            frozen(&xn, &blk.wk)?,
            frozen(&xn, &blk.wv)?,
        );
        if let Some([bq, bk, bv]) = &blk.bias {
            q = q.broadcast_add(bq)?;
            k = k.broadcast_add(bk)?;
            v = v.broadcast_add(bv)?;
        }
        let q = self.rope(&q.reshape((bs, p, h, hd))?, pos)?;
        let k = self.rope(&k.reshape((bs, p, kvh, hd))?, pos)?;
        let v = v.reshape((bs, p, kvh, hd))?;
        let (k_all, v_all) = match kv {
            Some((pk, pv)) => {
                let w = pk.dim(1)?;
                (
                    Tensor::cat(&[pk.reshape((bs, w, kvh, hd))?, k.clone()], 1)?,
                    Tensor::cat(&[pv.reshape((bs, w, kvh, hd))?, v.clone()], 1)?,
                )
            }
            None => (k.clone(), v.clone()),
        };
        let n = k_all.dim(1)?;
        // (B, n, kvh, hd) → (B, h, n, hd), head j reading kv head j / group.
        let expand = |t: Tensor| -> Result<Tensor, MemoryError> {
            Ok(t.transpose(1, 2)?
                .unsqueeze(2)?
                .broadcast_as((bs, kvh, h / kvh, n, hd))?
                .contiguous()?
                .reshape((bs, h, n, hd))?)
        };
        let (ke, ve) = (expand(k_all)?, expand(v_all)?);
        let q = q.transpose(1, 2)?.contiguous()?; // (B, h, P, hd)
        let scores = (q.matmul(&ke.t()?)? * (1.0 / (hd as f64).sqrt()))?;
        let att = softmax_last(&scores.broadcast_add(&pos.mask)?)?;
        let o = att
            .matmul(&ve)?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((bs, p, h * hd))?;
        let x = (x + frozen(&o, &blk.wo)?)?;
        let xn = rms_norm(&x, &blk.ffn_norm, c.rms_eps)?;
        let g = frozen(&xn, &blk.w_gate)?;
        let u = frozen(&xn, &blk.w_up)?;
        let a = (g.clone() * sigmoid(&g)?)?.mul(&u)?;
        let kvd = kvh * hd;
        Ok((
            (x + frozen(&a, &blk.w_down)?)?,
            k.reshape((bs, p, kvd))?,
            v.reshape((bs, p, kvd))?,
        ))
    }

    /// Logits of the plan rows (B × P × vocab).
    fn head(&self, x: &Tensor) -> Result<Tensor, MemoryError> {
        frozen(
            &rms_norm(x, &self.out_norm, self.cfg.rms_eps)?,
            &self.output,
        )
    }

    /// The [`Batch`] of token examples, computed here by the base model without memory
    /// (what [`extract`] gets from the CPU backbone, for a whole batch in one pass): each
    /// example is prefix ++ task ++ plan with the plan marker at `plan_start` and the
    /// shared prefix's length `from` (rows before it do not write memory). Needs a top
    /// loaded from block 0.
    pub fn extract(
        &self,
        cfg: &MemoryConfig,
        examples: &[TokenExample],
    ) -> Result<Batch, MemoryError> {
        let Some(embed) = &self.embed else {
            return Err(MemoryError::Config(
                "extracting features needs the base model from block 0".into(),
            ));
        };
        if examples.is_empty() {
            return Err(MemoryError::Hook("an empty batch".into()));
        }
        for e in examples {
            if e.from >= e.plan_start || e.plan_start + 2 > e.tokens.len() {
                return Err(MemoryError::Hook(format!(
                    "example of {} tokens, plan marker at {}, prefix of {}: need prompt \
                     tokens after the prefix, a marker and at least one plan token",
                    e.tokens.len(),
                    e.plan_start,
                    e.from
                )));
            }
        }
        let bs = examples.len();
        let n = examples
            .iter()
            .map(|e| e.tokens.len() - 1)
            .max()
            .unwrap_or(0);
        let mut ids = vec![0u32; bs * n];
        for (row, e) in ids.chunks_exact_mut(n).zip(examples) {
            row[..e.tokens.len() - 1].copy_from_slice(&e.tokens[..e.tokens.len() - 1]);
        }
        let ids = Tensor::from_vec(ids, bs * n, &self.dev)?;
        let mut x = embed
            .index_select(&ids, 0)?
            .reshape((bs, n, self.cfg.hidden))?;
        // Every example starts at 0 (one table for all); right padding: causal rows never
        // see it.
        let pos = self.positions(&[0], 0, n)?;
        let w: Vec<usize> = examples.iter().map(|e| e.plan_start).collect();
        let wmax = w.iter().copied().max().unwrap_or(0);
        let pl: Vec<usize> = examples
            .iter()
            .map(|e| e.tokens.len() - 1 - e.plan_start)
            .collect();
        let pmax = pl.iter().copied().max().unwrap_or(0);
        let (mut prompt, mut kv, mut plan) = (Vec::new(), Vec::new(), None);
        let first = cfg.layers[0];
        for b in 0..self.cfg.layers {
            let (y, k, v) = self.block(b, &x, &pos, None)?;
            x = y;
            if b > first {
                kv.push((k.narrow(1, 0, wmax)?, v.narrow(1, 0, wmax)?));
            }
            if cfg.slot_of(b).is_some() {
                prompt.push(x.clone());
            }
            if b == first {
                let rows = (0..bs)
                    .map(|i| {
                        x.narrow(0, i, 1)?.narrow(1, w[i], pl[i])?.pad_with_zeros(
                            1,
                            0,
                            pmax - pl[i],
                        )
                    })
                    .collect::<Result<Vec<_>, _>>()?;
                plan = Some(Tensor::cat(&rows, 0)?);
            }
        }
        let plan = plan.ok_or_else(|| MemoryError::Config("no memory layer".into()))?;
        let mask: Vec<f32> = examples
            .iter()
            .flat_map(|e| (0..n).map(move |j| Batch::mask_value(e.from <= j && j < e.plan_start)))
            .collect();
        let targets: Vec<Vec<u32>> = examples
            .iter()
            .map(|e| e.tokens[e.plan_start + 1..].to_vec())
            .collect();
        Batch::assemble(self, w, plan, kv, prompt, mask, n, &targets)
    }
}

/// One training example as tokens: prefix ++ task ++ plan, the plan marker's position and
/// the shared prefix's length.
#[derive(Debug, Clone)]
pub struct TokenExample {
    pub tokens: Vec<u32>,
    pub plan_start: usize,
    pub from: usize,
}

/// A batch of examples as the graph takes them, on the top's device, padded to the
/// longest example and masked.
pub struct Batch {
    /// Per example: the prompt length W (the plan marker's position).
    w: Vec<usize>,
    /// Per example: its plan rows P.
    p: Vec<usize>,
    /// The plan rows after the first memory layer's block (B × Pmax × D, zero-padded).
    plan: Tensor,
    /// Per block above the first memory layer: the prompt's rotated keys and values
    /// (B × Wmax × kv_dim).
    kv: Vec<(Tensor, Tensor)>,
    /// Per memory layer: the rows that may write memory (B × T × D).
    prompt: Vec<Tensor>,
    /// Additive mask of those rows (B × 1 × T): 0 where a row writes, −1e9 elsewhere.
    write_mask: Tensor,
    /// Targets (B × Pmax × 1) and per-row CE weights (B × Pmax: 1/P on an example's
    /// rows, 0 on padding).
    targets: Tensor,
    weights: Tensor,
}

impl Batch {
    /// The additive mask entry of a key a row may (0) or may not (−1e9) attend to.
    fn mask_value(ok: bool) -> f32 {
        if ok { 0.0 } else { -1e9 }
    }

    /// The batch of examples whose features the CPU backbone computed ([`extract`]).
    pub fn from_features(top: &FrozenTop, fs: &[&Features]) -> Result<Self, MemoryError> {
        let (d, kvd) = (top.cfg.hidden, top.cfg.kv_dim());
        let bs = fs.len();
        let w: Vec<usize> = fs.iter().map(|f| f.plan_start).collect();
        let wmax = w.iter().copied().max().unwrap_or(0);
        let pmax = fs.iter().map(|f| f.targets.len()).max().unwrap_or(0);
        let layers = fs.first().map_or(0, |f| f.prompt.len());
        let tmax = fs
            .iter()
            .map(|f| f.prompt.first().map_or(0, |p| p.len() / d))
            .max()
            .unwrap_or(0);
        // Each example's rows into a zero-padded B × rows × width block on the device.
        let pad = |rows: usize, width: usize, get: &dyn Fn(&Features) -> &[f32]| {
            let mut v = vec![0f32; bs * rows * width];
            for (dst, f) in v.chunks_exact_mut(rows * width).zip(fs) {
                let src = get(f);
                dst[..src.len()].copy_from_slice(src);
            }
            Tensor::from_vec(v, (bs, rows, width), &top.dev)?.to_dtype(top.dtype)
        };
        let plan = pad(pmax, d, &|f| &f.plan)?;
        let blocks = fs.first().map_or(0, |f| f.kv.len());
        let kv = (0..blocks)
            .map(|b| {
                Ok((
                    pad(wmax, kvd, &|f| &f.kv[b].0)?,
                    pad(wmax, kvd, &|f| &f.kv[b].1)?,
                ))
            })
            .collect::<Result<Vec<_>, MemoryError>>()?;
        let prompt = (0..layers)
            .map(|i| pad(tmax, d, &|f| &f.prompt[i]))
            .collect::<Result<Vec<_>, _>>()?;
        let mask: Vec<f32> = fs
            .iter()
            .flat_map(|f| {
                let t = f.prompt.first().map_or(0, |p| p.len() / d);
                (0..tmax).map(move |j| Self::mask_value(j < t))
            })
            .collect();
        let targets: Vec<Vec<u32>> = fs.iter().map(|f| f.targets.clone()).collect();
        Self::assemble(top, w, plan, kv, prompt, mask, tmax, &targets)
    }

    #[allow(clippy::too_many_arguments)]
    fn assemble(
        top: &FrozenTop,
        w: Vec<usize>,
        plan: Tensor,
        kv: Vec<(Tensor, Tensor)>,
        prompt: Vec<Tensor>,
        mask: Vec<f32>,
        t: usize,
        targets: &[Vec<u32>],
    ) -> Result<Self, MemoryError> {
        let bs = w.len();
        let pmax = plan.dim(1)?;
        let (mut tg, mut wt) = (vec![0u32; bs * pmax], vec![0f32; bs * pmax]);
        for (i, t) in targets.iter().enumerate() {
            tg[i * pmax..i * pmax + t.len()].copy_from_slice(t);
            wt[i * pmax..i * pmax + t.len()].fill(1.0 / t.len().max(1) as f32);
        }
        let dev = &top.dev;
        Ok(Self {
            p: targets.iter().map(Vec::len).collect(),
            w,
            plan,
            kv,
            prompt,
            write_mask: Tensor::from_vec(mask, (bs, 1, t), dev)?.to_dtype(top.dtype)?,
            targets: Tensor::from_vec(tg, (bs, pmax, 1), dev)?,
            weights: Tensor::from_vec(wt, (bs, pmax), dev)?.to_dtype(top.dtype)?,
        })
    }

    /// Examples in the batch.
    pub fn len(&self) -> usize {
        self.w.len()
    }

    pub fn is_empty(&self) -> bool {
        self.w.is_empty()
    }

    /// Plan rows of each example.
    pub fn plan_rows(&self) -> &[usize] {
        &self.p
    }
}

/// The trainable memory parameters (all but the book) and the book, a constant that the
/// EMA updates.
pub struct MemoryVars {
    pub cfg: MemoryConfig,
    /// In [`MemoryConfig::tensors`] order, without the book.
    pub vars: Vec<(String, Var)>,
    pub book: Vec<f32>,
    index: HashMap<String, usize>,
    dtype: DType,
}

impl MemoryVars {
    pub fn new(
        cfg: MemoryConfig,
        tensors: &[(String, Vec<usize>, Vec<f32>)],
        dtype: DType,
        dev: &Device,
    ) -> Result<Self, MemoryError> {
        let mut vars = Vec::new();
        let mut book = None;
        for (name, shape, values) in tensors {
            if name == "book" {
                book = Some(values.clone());
                continue;
            }
            let t = Tensor::from_vec(values.clone(), shape.as_slice(), dev)?.to_dtype(dtype)?;
            vars.push((name.clone(), Var::from_tensor(&t)?));
        }
        // An adapter has no book.
        let book = match book {
            Some(b) => b,
            None if cfg.is_adapter() => Vec::new(),
            None => return Err(MemoryError::Config("no procedure-book tensor".into())),
        };
        let index = vars
            .iter()
            .enumerate()
            .map(|(i, (n, _))| (n.clone(), i))
            .collect();
        Ok(Self {
            cfg,
            vars,
            book,
            index,
            dtype,
        })
    }

    fn v(&self, layer: usize, name: &str) -> &Tensor {
        self.vars[self.index[&format!("mem.{layer}.{name}")]]
            .1
            .as_tensor()
    }

    /// Memory layer `i`'s parameters.
    fn layer(&self, i: usize) -> MemLayer<'_> {
        MemLayer {
            slots: self.v(i, "slots"),
            w_qw: self.v(i, "w_qw"),
            w_kw: self.v(i, "w_kw"),
            w_vw: self.v(i, "w_vw"),
            w_up: self.v(i, "w_up"),
            b_up: self.v(i, "b_up"),
            w_qr: self.v(i, "w_qr"),
            w_kr: self.v(i, "w_kr"),
            g_o: self.v(i, "g_o"),
            b_o: self.v(i, "b_o"),
            w_o: self.v(i, "w_o"),
        }
    }

    /// Adapter layer `i`'s parameters.
    fn adapter(&self, i: usize) -> AdapterParams<'_> {
        AdapterParams {
            w_d: self.v(i, "w_d"),
            b_d: self.v(i, "b_d"),
            w_o: self.v(i, "w_o"),
        }
    }

    /// Every tensor, the book included (a memory's), as f32 values.
    pub fn tensors(&self) -> Result<NamedTensors, MemoryError> {
        let mut out = Vec::new();
        for (n, v) in &self.vars {
            let t = v.as_tensor().to_dtype(DType::F32)?;
            out.push((n.clone(), t.dims().to_vec(), t.flatten_all()?.to_vec1()?));
        }
        if self.cfg.is_adapter() {
            return Ok(out);
        }
        out.push((
            "book".into(),
            vec![self.cfg.units, self.cfg.unit_dim],
            self.book.clone(),
        ));
        Ok(out)
    }
}

/// One layer's working memory as the graph computed it, for the whole batch.
pub struct Written {
    /// M as values (B × S × D), for the EMA update.
    pub m: Vec<f32>,
    /// The codes of R (B × S × q).
    pub codes: Vec<u8>,
}

/// The losses of one batch.
pub struct Losses {
    /// Cross-entropy over the plan tokens, the mean over the batch of each example's mean
    /// (a scalar tensor).
    pub ce: Tensor,
    /// Σ over layers of mean ‖M − sg(R)‖² (the commitment term; its codebook twin
    /// ‖sg(M) − R‖² has the same value and no gradient here, C being updated by EMA).
    pub vq: Tensor,
    /// Per memory layer.
    pub written: Vec<Written>,
}

/// Whether R passes gradients to M (the straight-through estimator) or is a constant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Vq {
    StraightThrough,
    Constant,
}

/// Runs a batch through memory and the frozen top; returns the losses and the plan rows'
/// logits (B × Pmax × vocab; rows past an example's plan are padding).
pub fn forward(
    top: &FrozenTop,
    mem: &MemoryVars,
    batch: &Batch,
    vq_mode: Vq,
) -> Result<(Losses, Tensor), MemoryError> {
    let (cfg, dev, dt) = (&mem.cfg, &top.dev, mem.dtype);
    let (d, a) = (cfg.hidden, cfg.key_dim);
    let bs = batch.len();
    let mut x = batch.plan.to_dtype(dt)?;
    let pmax = x.dim(1)?;
    let wmax = batch.kv.first().map_or(0, |(k, _)| k.dim(1).unwrap_or(0));
    let pos = top.positions(&batch.w, wmax, pmax)?;
    let mut vq_loss = Tensor::zeros((), dt, dev)?;
    let mut written = Vec::new();
    for b in cfg.layers[0]..top.cfg.layers {
        if b > cfg.layers[0] {
            let (k, v) = &batch.kv[b - cfg.layers[0] - 1];
            x = top.block(b, &x, &pos, Some((k, v)))?.0;
        }
        let Some(i) = cfg.slot_of(b) else { continue };
        if cfg.is_adapter() {
            x = read_adapter(&mem.adapter(i), &x)?;
            continue;
        }
        let params = mem.layer(i);
        let m = write_memory(&params, &batch.prompt[i], a, Some(&batch.write_mask))?;
        // R = VQ(M), chunk by chunk.
        let mv: Vec<f32> = m.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let mut codes = vec![0u8; bs * cfg.slots * cfg.chunks()];
        let mut rv = vec![0f32; mv.len()];
        vq::quantize(&mem.book, cfg.unit_dim, &mv, &mut codes, &mut rv);
        let r = Tensor::from_vec(rv, (bs, cfg.slots, d), dev)?.to_dtype(dt)?;
        vq_loss = (vq_loss + (&m - &r)?.sqr()?.mean_all()?)?;
        let r = match vq_mode {
            Vq::StraightThrough => (&m + (&r - &m)?.detach())?,
            Vq::Constant => r,
        };
        let keys = read_keys(&params, &m)?;
        x = read_memory(&params, &x, &m, &keys, &r, a)?;
        written.push(Written { m: mv, codes });
    }
    let logits = top.head(&x)?;
    let max = logits.max_keepdim(D::Minus1)?.detach();
    let shifted = logits.broadcast_sub(&max)?;
    let lse = shifted.exp()?.sum_keepdim(D::Minus1)?.log()?;
    let picked = shifted.gather(&batch.targets, 2)?;
    let rows = (lse - picked)?.squeeze(2)?;
    let ce = ((rows * &batch.weights)?.sum_all()? / bs as f64)?;
    Ok((
        Losses {
            ce,
            vq: vq_loss,
            written,
        },
        logits,
    ))
}

/// `x · w` for a frozen base weight `w` (in × out), over the last dimension of `x`.
/// candle's own matmul backward also computes the gradient of `w` (in × out per product:
/// for the output head that is D × vocab, most of a CPU step's time); on the CPU only `x`
/// gets one. On a GPU that product is cheap and the plain matmul runs.
fn frozen(x: &Tensor, w: &Tensor) -> Result<Tensor, MemoryError> {
    let mut dims = x.dims().to_vec();
    let k = dims.pop().unwrap_or(1);
    let rows = x.elem_count() / k.max(1);
    let x2 = x.contiguous()?.reshape((rows, k))?;
    let y = if x.device().is_cpu() {
        x2.apply_op1(FrozenMatmul(w.clone()))?
    } else {
        x2.matmul(w)?
    };
    dims.push(w.dim(1)?);
    Ok(y.reshape(dims)?)
}

/// The custom op of [`frozen`]: holds the weight, differentiates only its argument.
struct FrozenMatmul(Tensor);

impl candle_core::CustomOp1 for FrozenMatmul {
    fn name(&self) -> &'static str {
        "frozen-matmul"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use candle_core::CpuStorage;
        let Some((a, b)) = layout.contiguous_offsets() else {
            return Err(candle_core::Error::Msg(
                "frozen-matmul: input not contiguous".into(),
            ));
        };
        let shape = layout.shape();
        let dev = &Device::Cpu;
        let x = match storage {
            CpuStorage::F32(v) => Tensor::from_slice(&v[a..b], shape, dev)?,
            CpuStorage::F64(v) => Tensor::from_slice(&v[a..b], shape, dev)?,
            _ => {
                return Err(candle_core::Error::Msg(
                    "frozen-matmul: f32 or f64 only".into(),
                ));
            }
        };
        let y = x.matmul(&self.0)?;
        let out = y.shape().clone();
        let flat = y.flatten_all()?;
        Ok((
            match storage {
                CpuStorage::F64(_) => CpuStorage::F64(flat.to_vec1()?),
                _ => CpuStorage::F32(flat.to_vec1()?),
            },
            out,
        ))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(grad.matmul(&self.0.t()?)?))
    }
}

/// One memory layer's parameters as tensors (shapes as in [`MemoryConfig::tensors`]):
/// what [`write_memory`] and [`read_memory`] take, from the training graph's variables or
/// from the device path's copies of a bundle.
pub(crate) struct MemLayer<'a> {
    pub slots: &'a Tensor,
    pub w_qw: &'a Tensor,
    pub w_kw: &'a Tensor,
    pub w_vw: &'a Tensor,
    pub w_up: &'a Tensor,
    pub b_up: &'a Tensor,
    pub w_qr: &'a Tensor,
    pub w_kr: &'a Tensor,
    pub g_o: &'a Tensor,
    pub b_o: &'a Tensor,
    pub w_o: &'a Tensor,
}

/// The write (Eq. 3-4) from the prompt's hidden states `h` (rows × D, or B × rows × D
/// with an additive `mask` B × 1 × rows choosing the rows that write): U =
/// softmax(n(E)W_qw (n(H)W_kw)ᵀ/√a) n(H)W_vw; g = σ(UW_up + b_up); M = g⊙U + (1−g)⊙E.
pub(crate) fn write_memory(
    p: &MemLayer<'_>,
    h: &Tensor,
    key_dim: usize,
    mask: Option<&Tensor>,
) -> Result<Tensor, MemoryError> {
    let scale = 1.0 / (key_dim as f64).sqrt();
    let hn = norm(h)?;
    let qw = norm(p.slots)?.matmul(p.w_qw)?;
    let kw = hn.broadcast_matmul(p.w_kw)?;
    let mut scores = (qw.broadcast_matmul(&kw.t()?)? * scale)?;
    if let Some(mask) = mask {
        scores = scores.broadcast_add(mask)?;
    }
    let att = softmax_last(&scores)?;
    // (att · n(H)) · W_vw: S × T × D + S × D × D products instead of T × D × D.
    let u = att.matmul(&hn)?.broadcast_matmul(p.w_vw)?;
    let g = sigmoid(&u.broadcast_matmul(p.w_up)?.broadcast_add(p.b_up)?)?;
    Ok(((&g * &u)? + g.affine(-1.0, 1.0)?.broadcast_mul(p.slots)?)?)
}

/// The read keys n(M)·W_kr (S × a, or B × S × a), computed once per written M.
pub(crate) fn read_keys(p: &MemLayer<'_>, m: &Tensor) -> Result<Tensor, MemoryError> {
    Ok(norm(m)?.broadcast_matmul(p.w_kr)?)
}

/// The gated read (Eq. 7) of the plan rows `x` (P × D, or B × P × D with `r` B × S × D):
/// p = softmax(n(x)W_qr keysᵀ/√a); e = pM; h = e + σ(g_o⊙e + b_o)⊙pR; returns x + hW_o.
pub(crate) fn read_memory(
    p: &MemLayer<'_>,
    x: &Tensor,
    m: &Tensor,
    keys: &Tensor,
    r: &Tensor,
    key_dim: usize,
) -> Result<Tensor, MemoryError> {
    let scale = 1.0 / (key_dim as f64).sqrt();
    let q = norm(x)?.broadcast_matmul(p.w_qr)?;
    let pr = softmax_last(&(q.broadcast_matmul(&keys.t()?)? * scale)?)?;
    let e = pr.broadcast_matmul(m)?;
    let go = sigmoid(&e.broadcast_mul(p.g_o)?.broadcast_add(p.b_o)?)?;
    let h = (&e + (go * pr.matmul(r)?)?)?;
    Ok((x + h.broadcast_matmul(p.w_o)?)?)
}

/// One adapter layer's parameters as tensors: `w_d` (D × r), `b_d` (r), `w_o` (r × D).
pub(crate) struct AdapterParams<'a> {
    pub w_d: &'a Tensor,
    pub b_d: &'a Tensor,
    pub w_o: &'a Tensor,
}

/// The memory-less baseline's adapter on the reading rows `x` (P × D or B × P × D):
/// x + gelu(n(x)W_d + b_d)W_o (the twin of [`AdapterHook`](super::AdapterHook)).
pub(crate) fn read_adapter(p: &AdapterParams<'_>, x: &Tensor) -> Result<Tensor, MemoryError> {
    let h = norm(x)?
        .broadcast_matmul(p.w_d)?
        .broadcast_add(p.b_d)?
        .gelu()?;
    Ok((x + h.broadcast_matmul(p.w_o)?)?)
}

fn norm(x: &Tensor) -> Result<Tensor, MemoryError> {
    let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
    Ok(x.broadcast_div(&(ms + NORM_EPS as f64)?.sqrt()?)?)
}

fn rms_norm(x: &Tensor, w: &Tensor, eps: f32) -> Result<Tensor, MemoryError> {
    let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
    Ok(x.broadcast_div(&(ms + eps as f64)?.sqrt()?)?
        .broadcast_mul(w)?)
}

fn sigmoid(x: &Tensor) -> Result<Tensor, MemoryError> {
    Ok((x.neg()?.exp()? + 1.0)?.recip()?)
}

/// Softmax over the last dimension from block-wide reductions (max, exp, sum): it has a
/// gradient, and on CUDA it stays parallel along a long row (the device path's decoding
/// passes, `model::device`), where candle's fused kernel walks each row with one warp.
pub(crate) fn softmax_last(x: &Tensor) -> Result<Tensor, MemoryError> {
    let max = x.max_keepdim(D::Minus1)?.detach();
    let e = x.broadcast_sub(&max)?.exp()?;
    Ok(e.broadcast_div(&e.sum_keepdim(D::Minus1)?)?)
}

/// Records, without changing anything, what [`Features`] needs from a base forward pass.
struct Record<'a> {
    cfg: &'a MemoryConfig,
    plan_start: usize,
    d: usize,
    prompt: Vec<Vec<f32>>,
    plan: Vec<f32>,
}

impl crate::model::llama::BlockHook for Record<'_> {
    fn after_block(&mut self, layer: usize, rows: &[crate::model::llama::RowInfo], h: &mut [f32]) {
        let Some(i) = self.cfg.slot_of(layer) else {
            return;
        };
        for (info, x) in rows.iter().zip(h.chunks_exact(self.d)) {
            if info.pos < self.plan_start {
                self.prompt[i].extend_from_slice(x);
            } else if i == 0 {
                self.plan.extend_from_slice(x);
            }
        }
    }
}

/// Runs an example through the base model once and keeps its [`Features`]. `tokens` is the
/// whole example: the prompt's `plan_start` tokens before the plan marker, the marker, the
/// plan. The plan rows are `tokens[plan_start..len-1]`, their targets
/// `tokens[plan_start+1..]`. If `prefix` (the domain knowledge, computed once) is given,
/// `tokens` must start with its tokens; they are not run again and do not write memory.
pub fn extract(
    model: &crate::model::llama::Model,
    scratch: &mut crate::model::llama::Scratch,
    cfg: &MemoryConfig,
    prefix: Option<&std::sync::Arc<crate::model::kv_cache::Prefix>>,
    tokens: &[u32],
    plan_start: usize,
) -> Result<Features, MemoryError> {
    use crate::model::kv_cache::KvCache;
    let from = prefix.map_or(0, |p| p.len());
    if from >= plan_start || plan_start + 2 > tokens.len() {
        return Err(MemoryError::Hook(format!(
            "example of {} tokens, plan marker at {plan_start}, prefix of {from}: need prompt \
             tokens after the prefix, a marker and at least one plan token",
            tokens.len()
        )));
    }
    if prefix.is_some_and(|p| p.tokens() != &tokens[..from]) {
        return Err(MemoryError::Hook(
            "the example does not start with the prefix".into(),
        ));
    }
    let mc = model.config();
    let inputs = &tokens[from..tokens.len() - 1];
    let mut rec = Record {
        cfg,
        plan_start,
        d: mc.hidden,
        prompt: vec![Vec::new(); cfg.layers.len()],
        plan: Vec::new(),
    };
    let mut cache = match prefix {
        Some(p) => KvCache::with_prefix(mc, p.clone(), inputs.len()),
        None => KvCache::new(mc, inputs.len()),
    };
    crate::model::generate::prefill(model, scratch, &mut cache, inputs, &mut rec)
        .map_err(|e| MemoryError::Hook(e.to_string()))?;
    let kvd = mc.kv_dim();
    let kv = (cfg.layers[0] + 1..mc.layers)
        .map(|b| {
            let (mut k, mut v) = (Vec::new(), Vec::new());
            for (ks, vs) in cache.segments(b, plan_start) {
                k.extend_from_slice(ks);
                v.extend_from_slice(vs);
            }
            k.truncate(plan_start * kvd);
            v.truncate(plan_start * kvd);
            (k, v)
        })
        .collect();
    Ok(Features {
        plan_start,
        prompt: rec.prompt,
        plan: rec.plan,
        kv,
        targets: tokens[plan_start + 1..].to_vec(),
    })
}
