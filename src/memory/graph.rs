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

/// The frozen base model above the first memory layer.
pub struct FrozenTop {
    cfg: Config,
    /// Index of the first block in `blocks`.
    first: usize,
    blocks: Vec<Block>,
    out_norm: Tensor,
    /// Output head, transposed: D × vocab.
    output: Tensor,
    inv_freq: Vec<f32>,
    dtype: DType,
}

impl FrozenTop {
    /// Takes GGUF-named f32 tensors (`blk.N.*` for N ≥ `first`, `output_norm.weight`,
    /// `output.weight` or the tied `token_embd.weight`, optional `rope_freqs.weight`).
    pub fn from_tensors(
        cfg: &Config,
        first: usize,
        t: &HashMap<String, Tensor>,
        dtype: DType,
    ) -> Result<Self, MemoryError> {
        let get = |n: &str| -> Result<Tensor, MemoryError> {
            t.get(n)
                .ok_or_else(|| MemoryError::Config(format!("base tensor {n} is missing")))
                .and_then(|x| Ok(x.to_dtype(dtype)?))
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
            out_norm: get("output_norm.weight")?,
            output,
            inv_freq,
            dtype,
        })
    }

    /// Reads and dequantizes the tensors `from_tensors` needs from a GGUF file.
    pub fn load(
        path: &std::path::Path,
        cfg: &Config,
        first: usize,
        dtype: DType,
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
                || (name == "token_embd.weight"
                    && content.tensor_infos.contains_key("output.weight"))
            {
                continue;
            }
            let q = content
                .tensor(&mut f, &name, &Device::Cpu)
                .map_err(|e| err(e.to_string()))?;
            t.insert(name, q.dequantize(&Device::Cpu)?);
        }
        Self::from_tensors(cfg, first, &t, dtype)
    }

    pub fn first(&self) -> usize {
        self.first
    }

    /// Rotary cos and sin of positions `start..start + n`: two (n × hd/2) tensors.
    fn rope_tables(&self, start: usize, n: usize) -> Result<(Tensor, Tensor), MemoryError> {
        let h = self.inv_freq.len();
        let (mut c, mut s) = (Vec::with_capacity(n * h), Vec::with_capacity(n * h));
        for p in start..start + n {
            for f in &self.inv_freq {
                let (sn, cs) = (p as f32 * f).sin_cos();
                c.push(cs);
                s.push(sn);
            }
        }
        let dev = &Device::Cpu;
        Ok((
            Tensor::from_vec(c, (n, 1, h), dev)?.to_dtype(self.dtype)?,
            Tensor::from_vec(s, (n, 1, h), dev)?.to_dtype(self.dtype)?,
        ))
    }

    /// x (n × heads × hd) rotated.
    fn rope(&self, x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor, MemoryError> {
        let (n, heads, hd) = x.dims3()?;
        let half = hd / 2;
        let (x0, x1) = match self.cfg.rope_style {
            RopeStyle::Interleaved => {
                let x = x.reshape((n, heads, half, 2))?;
                (
                    x.narrow(3, 0, 1)?.squeeze(3)?,
                    x.narrow(3, 1, 1)?.squeeze(3)?,
                )
            }
            RopeStyle::Halves => (x.narrow(2, 0, half)?, x.narrow(2, half, half)?),
        };
        let o0 = (x0.broadcast_mul(cos)? - x1.broadcast_mul(sin)?)?;
        let o1 = (x0.broadcast_mul(sin)? + x1.broadcast_mul(cos)?)?;
        Ok(match self.cfg.rope_style {
            RopeStyle::Interleaved => Tensor::stack(&[o0, o1], 3)?.reshape((n, heads, hd))?,
            RopeStyle::Halves => Tensor::cat(&[o0, o1], 2)?,
        })
    }

    /// Block `b` (absolute index) on the plan rows `x` (P × D) at positions W.., over the
    /// prompt's keys and values `kv` (W × kv_dim, keys already rotated).
    fn block(
        &self,
        b: usize,
        x: &Tensor,
        w: usize,
        kv: (&Tensor, &Tensor),
    ) -> Result<Tensor, MemoryError> {
        let c = &self.cfg;
        let blk = &self.blocks[b - self.first];
        let p = x.dim(0)?;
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
        let (cos, sin) = self.rope_tables(w, p)?;
        let q = self.rope(&q.reshape((p, h, hd))?, &cos, &sin)?;
        let k = self.rope(&k.reshape((p, kvh, hd))?, &cos, &sin)?;
        let k = Tensor::cat(&[kv.0.reshape((w, kvh, hd))?, k], 0)?;
        let v = Tensor::cat(&[kv.1.reshape((w, kvh, hd))?, v.reshape((p, kvh, hd))?], 0)?;
        let n = w + p;
        // (n, kvh, hd) → (h, n, hd), head j reading kv head j / group.
        let expand = |t: Tensor| -> Result<Tensor, MemoryError> {
            Ok(t.transpose(0, 1)?
                .unsqueeze(1)?
                .broadcast_as((kvh, h / kvh, n, hd))?
                .contiguous()?
                .reshape((h, n, hd))?)
        };
        let (k, v) = (expand(k)?, expand(v)?);
        let q = q.transpose(0, 1)?.contiguous()?; // (h, p, hd)
        let scores = (q.matmul(&k.t()?)? * (1.0 / (hd as f64).sqrt()))?;
        let mask: Vec<f32> = (0..p)
            .flat_map(|i| (0..n).map(move |j| if j > w + i { -1e9 } else { 0.0 }))
            .collect();
        let mask = Tensor::from_vec(mask, (p, n), &Device::Cpu)?.to_dtype(self.dtype)?;
        let att = softmax_last(&scores.broadcast_add(&mask)?)?;
        let o = att
            .matmul(&v)?
            .transpose(0, 1)?
            .contiguous()?
            .reshape((p, h * hd))?;
        let x = (x + frozen(&o, &blk.wo)?)?;
        let xn = rms_norm(&x, &blk.ffn_norm, c.rms_eps)?;
        let g = frozen(&xn, &blk.w_gate)?;
        let u = frozen(&xn, &blk.w_up)?;
        let a = (g.clone() * sigmoid(&g)?)?.mul(&u)?;
        Ok((x + frozen(&a, &blk.w_down)?)?)
    }

    /// Logits of the plan rows (P × vocab).
    fn head(&self, x: &Tensor) -> Result<Tensor, MemoryError> {
        frozen(
            &rms_norm(x, &self.out_norm, self.cfg.rms_eps)?,
            &self.output,
        )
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
    ) -> Result<Self, MemoryError> {
        let mut vars = Vec::new();
        let mut book = None;
        for (name, shape, values) in tensors {
            if name == "book" {
                book = Some(values.clone());
                continue;
            }
            let t = Tensor::from_vec(values.clone(), shape.as_slice(), &Device::Cpu)?
                .to_dtype(dtype)?;
            vars.push((name.clone(), Var::from_tensor(&t)?));
        }
        let book = book.ok_or_else(|| MemoryError::Config("no procedure-book tensor".into()))?;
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

    /// Every tensor, the book included, as f32 values.
    pub fn tensors(&self) -> Result<NamedTensors, MemoryError> {
        let mut out = Vec::new();
        for (n, v) in &self.vars {
            let t = v.as_tensor().to_dtype(DType::F32)?;
            out.push((n.clone(), t.dims().to_vec(), t.flatten_all()?.to_vec1()?));
        }
        out.push((
            "book".into(),
            vec![self.cfg.units, self.cfg.unit_dim],
            self.book.clone(),
        ));
        Ok(out)
    }
}

/// One layer's working memory as the graph computed it.
pub struct Written {
    /// M as values (S × D), for the EMA update.
    pub m: Vec<f32>,
    pub codes: Vec<u8>,
}

/// The losses of one example.
pub struct Losses {
    /// Mean cross-entropy over the plan tokens (a scalar tensor).
    pub ce: Tensor,
    /// Σ over layers of mean ‖M − sg(R)‖² (the commitment term; its codebook twin
    /// ‖sg(M) − R‖² has the same value and no gradient here, C being updated by EMA).
    pub vq: Tensor,
    pub written: Vec<Written>,
}

/// Whether R passes gradients to M (the straight-through estimator) or is a constant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Vq {
    StraightThrough,
    Constant,
}

/// Runs one example through memory and the frozen top; returns the losses and, per plan
/// row, the logits (P × vocab).
pub fn forward(
    top: &FrozenTop,
    mem: &MemoryVars,
    f: &Features,
    vq_mode: Vq,
) -> Result<(Losses, Tensor), MemoryError> {
    let (cfg, dev, dt) = (&mem.cfg, &Device::Cpu, mem.dtype);
    let (d, a, w) = (cfg.hidden, cfg.key_dim, f.plan_start);
    let p = f.targets.len();
    let mut x = Tensor::from_vec(f.plan.clone(), (p, d), dev)?.to_dtype(dt)?;
    let mut vq_loss = Tensor::zeros((), dt, dev)?;
    let mut written = Vec::new();
    for b in cfg.layers[0]..top.cfg.layers {
        if b > cfg.layers[0] {
            let (k, v) = &f.kv[b - cfg.layers[0] - 1];
            let k = Tensor::from_vec(k.clone(), (w, top.cfg.kv_dim()), dev)?.to_dtype(dt)?;
            let v = Tensor::from_vec(v.clone(), (w, top.cfg.kv_dim()), dev)?.to_dtype(dt)?;
            x = top.block(b, &x, w, (&k, &v))?;
        }
        let Some(i) = cfg.slot_of(b) else { continue };
        let rows = f.prompt[i].len() / d;
        let h = Tensor::from_vec(f.prompt[i].clone(), (rows, d), dev)?.to_dtype(dt)?;
        let params = mem.layer(i);
        let m = write_memory(&params, &h, a)?;
        // R = VQ(M), chunk by chunk.
        let mv: Vec<f32> = m.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let mut codes = vec![0u8; cfg.slots * cfg.chunks()];
        let mut rv = vec![0f32; mv.len()];
        vq::quantize(&mem.book, cfg.unit_dim, &mv, &mut codes, &mut rv);
        let r = Tensor::from_vec(rv, (cfg.slots, d), dev)?.to_dtype(dt)?;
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
    let targets = Tensor::from_vec(f.targets.clone(), (p, 1), dev)?;
    let max = logits.max_keepdim(D::Minus1)?.detach();
    let shifted = logits.broadcast_sub(&max)?;
    let lse = shifted.exp()?.sum_keepdim(D::Minus1)?.log()?;
    let picked = shifted.gather(&targets, 1)?;
    let ce = (lse - picked)?.mean_all()?;
    Ok((
        Losses {
            ce,
            vq: vq_loss,
            written,
        },
        logits,
    ))
}

/// `x · w` for a frozen base weight `w` (in × out). candle's own matmul backward also
/// computes the gradient of `w` (in × out per product: for the output head that is
/// D × vocab, most of a step's time); here only `x` gets one.
fn frozen(x: &Tensor, w: &Tensor) -> Result<Tensor, MemoryError> {
    Ok(x.contiguous()?.apply_op1(FrozenMatmul(w.clone()))?)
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

/// The write (Eq. 3-4) from the prompt's hidden states `h` (rows × D): U =
/// softmax(n(E)W_qw (n(H)W_kw)ᵀ/√a) n(H)W_vw; g = σ(UW_up + b_up); M = g⊙U + (1−g)⊙E.
pub(crate) fn write_memory(
    p: &MemLayer<'_>,
    h: &Tensor,
    key_dim: usize,
) -> Result<Tensor, MemoryError> {
    let scale = 1.0 / (key_dim as f64).sqrt();
    let hn = norm(h)?;
    let qw = norm(p.slots)?.matmul(p.w_qw)?;
    let kw = hn.matmul(p.w_kw)?;
    let att = softmax_last(&(qw.matmul(&kw.t()?)? * scale)?)?;
    // (att · n(H)) · W_vw: S × T × D + S × D × D products instead of T × D × D.
    let u = att.matmul(&hn)?.matmul(p.w_vw)?;
    let g = sigmoid(&u.matmul(p.w_up)?.broadcast_add(p.b_up)?)?;
    Ok(((&g * &u)? + (g.affine(-1.0, 1.0)? * p.slots)?)?)
}

/// The read keys n(M)·W_kr (S × a), computed once per written M.
pub(crate) fn read_keys(p: &MemLayer<'_>, m: &Tensor) -> Result<Tensor, MemoryError> {
    Ok(norm(m)?.matmul(p.w_kr)?)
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

fn softmax_last(x: &Tensor) -> Result<Tensor, MemoryError> {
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
