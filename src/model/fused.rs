//! The fused kernels of a fixed-shape decoding pass on CUDA (`kernels.cu`, built to PTX by
//! build.rs; docs/device.md, "Fused kernels and the warm-up"). A replayed pass costs what
//! it launches, so each of these does the work of two to seven of candle's kernels, on the
//! layouts the products around it want. Every tensor is the model's dtype (f32, f16 or
//! bf16) unless said otherwise, and contiguous.

use candle_core::cuda::cudarc::driver::{
    CudaSlice, CudaView, DeviceRepr, LaunchArgs, LaunchConfig, PushKernelArg,
};
use candle_core::cuda::{CudaDType, WrapErr};
use candle_core::op::BackpropOp;
use candle_core::{CudaDevice, CudaStorage, DType, Device, Layout, Result, Shape, Storage, Tensor};
use half::{bf16, f16};

const PTX: &str = include_str!(concat!(env!("OUT_DIR"), "/kernels.ptx"));
const MODULE: &str = "nesypr_fused";

/// A kernel's instances by dtype: f32, f16, bf16.
type Names = [&'static str; 3];
const ROPE_STORE: Names = ["rope_store_f32", "rope_store_f16", "rope_store_bf16"];
const MASKED_SOFTMAX: Names = [
    "masked_softmax_f32",
    "masked_softmax_f16",
    "masked_softmax_bf16",
];
const CHUNK_SUM: Names = ["chunk_sum_f32", "chunk_sum_f16", "chunk_sum_bf16"];
const SILU_MUL: Names = ["silu_mul_f32", "silu_mul_f16", "silu_mul_bf16"];
const ADD_RMS_NORM: Names = ["add_rms_norm_f32", "add_rms_norm_f16", "add_rms_norm_bf16"];

/// Calls `$f::<T>(instance, args…)` for the dtype's element type T.
macro_rules! by_dtype {
    ($dt:expr, $f:ident($($a:expr),*)) => {
        match $dt {
            DType::F32 => $f::<f32>(0, $($a),*),
            DType::F16 => $f::<f16>(1, $($a),*),
            DType::BF16 => $f::<bf16>(2, $($a),*),
            d => candle_core::bail!("no fused kernel for {d:?}"),
        }
    };
}

fn cuda(t: &Tensor) -> Result<&CudaDevice> {
    match t.device() {
        Device::Cuda(d) => Ok(d),
        _ => candle_core::bail!("a fused kernel's tensor is not on a CUDA device"),
    }
}

/// The elements of a contiguous tensor as the kernel reads them. The views of the caches
/// are written too: the pass runs on one stream, so candle's per-buffer events (which
/// order work across streams) have nothing to order.
fn view<'a, T: CudaDType>(s: &'a Storage, l: &Layout) -> Result<CudaView<'a, T>> {
    let Storage::Cuda(cs) = s else {
        candle_core::bail!("a fused kernel's tensor is not on a CUDA device")
    };
    let Some((from, to)) = l.contiguous_offsets() else {
        candle_core::bail!("a fused kernel's tensor is not contiguous")
    };
    Ok(cs.as_cuda_slice::<T>()?.slice(from..to))
}

fn tensor<T: CudaDType>(slice: CudaSlice<T>, dev: &CudaDevice, shape: impl Into<Shape>) -> Tensor {
    let storage = Storage::Cuda(CudaStorage::wrap_cuda_slice(slice, dev.clone()));
    Tensor::from_storage(storage, shape, BackpropOp::none(), false)
}

fn launch(args: &mut LaunchArgs<'_>, grid: (u32, u32), block: u32) -> Result<()> {
    let cfg = LaunchConfig {
        grid_dim: (grid.0, grid.1, 1),
        block_dim: (block, 1, 1),
        shared_mem_bytes: 0,
    };
    // SAFETY: each kernel's arguments are pushed in the order and types of its signature
    // in kernels.cu, and its grid covers exactly the shapes checked before the launch.
    unsafe { args.launch(cfg) }.w()?;
    Ok(())
}

/// Threads of a block-wide reduction over `n` elements: whole warps, at most 1024.
fn reduce_block(n: usize) -> u32 {
    n.next_multiple_of(32).min(1024) as u32
}

/// The attention heads of a pass's row shapes.
#[derive(Clone, Copy)]
pub(super) struct Heads {
    pub heads: usize,
    pub kv: usize,
    pub dim: usize,
}

/// The q, k and v rows of a pass out of the q/k/v product (b·t × (heads + 2 kv)·dim, its
/// bias added first): returns q rotated (b × heads × t × dim); k rotated and v go straight
/// into the caches (b·replicas × kv × cap × dim) at the rows' positions `pos` (t, u32), the
/// rows of sequence s into cache sequences s·replicas.. (s + 1)·replicas: with one
/// sequence of rows, a prompt that all the caches' sequences share. Rotary tables:
/// positions × dim/2; `halves` pairs j with j + dim/2, else 2j with 2j + 1. Replaces three
/// copies, two rotary kernels and two scatters.
#[allow(clippy::too_many_arguments)]
pub(super) fn rope_store(
    qkv: &Tensor,
    bias: Option<&Tensor>,
    (cos, sin): (&Tensor, &Tensor),
    pos: &Tensor,
    (k, v): (&Tensor, &Tensor),
    h: Heads,
    halves: bool,
) -> Result<Tensor> {
    let (bt, width) = qkv.dims2()?;
    let (seqs, kv, cap, dim) = k.dims4()?;
    let t = pos.dims1()?;
    let b = bt / t.max(1);
    if width != (h.heads + 2 * h.kv) * h.dim
        || t == 0
        || bt != b * t
        || b == 0
        || seqs % b != 0
        || (kv, dim) != (h.kv, h.dim)
        || v.dims() != k.dims()
        || cos.dims2()?.1 != dim / 2
        || pos.dtype() != DType::U32
    {
        candle_core::bail!(
            "rope_store: q/k/v {:?}, cache {:?}, positions {:?}, rotary {:?}",
            qkv.dims(),
            k.dims(),
            pos.dims(),
            cos.dims()
        );
    }
    let shape = (b, seqs / b, cap);
    by_dtype!(
        qkv.dtype(),
        rope_store_t(qkv, bias, cos, sin, pos, k, v, h, shape, halves)
    )
}

#[allow(clippy::too_many_arguments)]
fn rope_store_t<T: CudaDType + DeviceRepr>(
    ix: usize,
    qkv: &Tensor,
    bias: Option<&Tensor>,
    cos: &Tensor,
    sin: &Tensor,
    pos: &Tensor,
    k: &Tensor,
    v: &Tensor,
    h: Heads,
    (b, replicas, cap): (usize, usize, usize),
    halves: bool,
) -> Result<Tensor> {
    let dev = cuda(qkv)?;
    let t = pos.dims1()?;
    let (s_qkv, l_qkv) = qkv.storage_and_layout();
    let (s_cos, l_cos) = cos.storage_and_layout();
    let (s_sin, l_sin) = sin.storage_and_layout();
    let (s_pos, l_pos) = pos.storage_and_layout();
    let (s_k, l_k) = k.storage_and_layout();
    let (s_v, l_v) = v.storage_and_layout();
    let bias = bias.map(Tensor::storage_and_layout);
    let bias_view = match &bias {
        Some((s, l)) => Some(view::<T>(s, l)?),
        None => None,
    };
    let (qkv, cos, sin) = (
        view::<T>(&s_qkv, l_qkv)?,
        view::<T>(&s_cos, l_cos)?,
        view::<T>(&s_sin, l_sin)?,
    );
    let (pos, kc, vc) = (
        view::<u32>(&s_pos, l_pos)?,
        view::<T>(&s_k, l_k)?,
        view::<T>(&s_v, l_v)?,
    );
    // SAFETY: every element is written by the kernel before it is read.
    let q = unsafe { dev.alloc::<T>(b * h.heads * t * h.dim) }?;
    let f = dev.get_or_load_custom_func(ROPE_STORE[ix], MODULE, PTX)?;
    let mut args = f.builder();
    let null = 0u64;
    args.arg(&qkv);
    match &bias_view {
        Some(bv) => args.arg(bv),
        None => args.arg(&null),
    };
    args.arg(&cos).arg(&sin).arg(&pos).arg(&q).arg(&kc).arg(&vc);
    let ints = [t, h.heads, h.kv, h.dim, cap, usize::from(halves), replicas].map(|x| x as i32);
    for x in &ints {
        args.arg(x);
    }
    launch(
        &mut args,
        ((b * t) as u32, (h.heads + 2 * h.kv) as u32),
        (h.dim / 2) as u32,
    )?;
    Ok(tensor(q, dev, (b, h.heads, t, h.dim)))
}

/// Softmax of attention scores (g × r × n; row gh·t + i of a group is pass row i) over the
/// positions up to the row's own (`pos`, t u32; later ones get weight 0), written
/// chunk-major (g × n/chunk × r × chunk) for the chunked product with the values.
/// Replaces the device mask, its add, the five kernels of the softmax and a transpose.
pub(super) fn masked_softmax(att: &Tensor, pos: &Tensor, chunk: usize) -> Result<Tensor> {
    let (g, r, n) = att.dims3()?;
    let t = pos.dims1()?;
    if r % t != 0 || n % chunk != 0 || pos.dtype() != DType::U32 {
        candle_core::bail!(
            "masked_softmax: scores {:?}, positions {:?}, chunk {chunk}",
            att.dims(),
            pos.dims()
        );
    }
    by_dtype!(att.dtype(), masked_softmax_t(att, pos, (g, r, n, t), chunk))
}

fn masked_softmax_t<T: CudaDType + DeviceRepr>(
    ix: usize,
    att: &Tensor,
    pos: &Tensor,
    (g, r, n, t): (usize, usize, usize, usize),
    chunk: usize,
) -> Result<Tensor> {
    let dev = cuda(att)?;
    let (s_att, l_att) = att.storage_and_layout();
    let (s_pos, l_pos) = pos.storage_and_layout();
    let (x, pos) = (view::<T>(&s_att, l_att)?, view::<u32>(&s_pos, l_pos)?);
    // SAFETY: every element is written by the kernel.
    let out = unsafe { dev.alloc::<T>(g * r * n) }?;
    let f = dev.get_or_load_custom_func(MASKED_SOFTMAX[ix], MODULE, PTX)?;
    let mut args = f.builder();
    args.arg(&x).arg(&pos).arg(&out);
    let ints = [r, t, n, chunk].map(|x| x as i32);
    for x in &ints {
        args.arg(x);
    }
    launch(&mut args, ((g * r) as u32, 1), reduce_block(n))?;
    Ok(tensor(out, dev, (g, n / chunk, r, chunk)))
}

/// The chunked product's partial sums (b·kv × chunks × group·t × dim) summed over the
/// chunks into the rows of the output projection (b·t × heads·dim). Replaces a sum and a
/// transpose.
pub(super) fn chunk_sum(y: &Tensor, b: usize, h: Heads) -> Result<Tensor> {
    let (g, chunks, r, dim) = y.dims4()?;
    let t = r * h.kv / h.heads.max(1);
    if g != b * h.kv || dim != h.dim || r * h.kv != t * h.heads {
        candle_core::bail!("chunk_sum: partial sums {:?}, batch {b}", y.dims());
    }
    by_dtype!(y.dtype(), chunk_sum_t(y, b, t, h, chunks))
}

fn chunk_sum_t<T: CudaDType + DeviceRepr>(
    ix: usize,
    y: &Tensor,
    b: usize,
    t: usize,
    h: Heads,
    chunks: usize,
) -> Result<Tensor> {
    let dev = cuda(y)?;
    let (s_y, l_y) = y.storage_and_layout();
    let y = view::<T>(&s_y, l_y)?;
    // SAFETY: every element is written by the kernel.
    let o = unsafe { dev.alloc::<T>(b * t * h.heads * h.dim) }?;
    let f = dev.get_or_load_custom_func(CHUNK_SUM[ix], MODULE, PTX)?;
    let mut args = f.builder();
    args.arg(&y).arg(&o);
    let ints = [t, h.heads, h.kv, h.dim, chunks].map(|x| x as i32);
    for x in &ints {
        args.arg(x);
    }
    launch(&mut args, ((b * t) as u32, h.heads as u32), h.dim as u32)?;
    Ok(tensor(o, dev, (b * t, h.heads * h.dim)))
}

/// SwiGLU of the gate/up product (rows × 2f: gate, then up): silu(gate) · up, rows × f.
/// Replaces two narrows' kernels and a product.
pub(super) fn silu_mul(gu: &Tensor) -> Result<Tensor> {
    let (rows, two_f) = gu.dims2()?;
    if two_f % 2 != 0 {
        candle_core::bail!("silu_mul: gate/up rows of odd width {two_f}");
    }
    by_dtype!(gu.dtype(), silu_mul_t(gu, rows, two_f / 2))
}

fn silu_mul_t<T: CudaDType + DeviceRepr>(
    ix: usize,
    gu: &Tensor,
    rows: usize,
    f: usize,
) -> Result<Tensor> {
    let dev = cuda(gu)?;
    let (s_gu, l_gu) = gu.storage_and_layout();
    let gu = view::<T>(&s_gu, l_gu)?;
    let total = rows * f;
    // SAFETY: every element is written by the kernel.
    let out = unsafe { dev.alloc::<T>(total) }?;
    let func = dev.get_or_load_custom_func(SILU_MUL[ix], MODULE, PTX)?;
    let mut args = func.builder();
    args.arg(&gu).arg(&out);
    let ints = [f, total].map(|x| x as i32);
    for x in &ints {
        args.arg(x);
    }
    launch(&mut args, (total.div_ceil(256) as u32, 1), 256)?;
    Ok(tensor(out, dev, (rows, f)))
}

/// The residual add and the RMS norm after it: (x + y, rms_norm(x + y) · w), rows × d.
/// Replaces an add and the norm.
pub(super) fn add_rms_norm(
    x: &Tensor,
    y: &Tensor,
    w: &Tensor,
    eps: f32,
) -> Result<(Tensor, Tensor)> {
    let (rows, d) = x.dims2()?;
    if y.dims() != x.dims() || w.dims1()? != d {
        candle_core::bail!(
            "add_rms_norm: {:?} + {:?}, weight {:?}",
            x.dims(),
            y.dims(),
            w.dims()
        );
    }
    by_dtype!(x.dtype(), add_rms_norm_t(x, y, w, rows, d, eps))
}

fn add_rms_norm_t<T: CudaDType + DeviceRepr>(
    ix: usize,
    x: &Tensor,
    y: &Tensor,
    w: &Tensor,
    rows: usize,
    d: usize,
    eps: f32,
) -> Result<(Tensor, Tensor)> {
    let dev = cuda(x)?;
    let (s_x, l_x) = x.storage_and_layout();
    let (s_y, l_y) = y.storage_and_layout();
    let (s_w, l_w) = w.storage_and_layout();
    let (xv, yv, wv) = (
        view::<T>(&s_x, l_x)?,
        view::<T>(&s_y, l_y)?,
        view::<T>(&s_w, l_w)?,
    );
    // SAFETY: every element of both is written by the kernel.
    let (sum, h) = unsafe { (dev.alloc::<T>(rows * d)?, dev.alloc::<T>(rows * d)?) };
    let f = dev.get_or_load_custom_func(ADD_RMS_NORM[ix], MODULE, PTX)?;
    let mut args = f.builder();
    let di = d as i32;
    args.arg(&xv)
        .arg(&yv)
        .arg(&wv)
        .arg(&sum)
        .arg(&h)
        .arg(&di)
        .arg(&eps);
    launch(&mut args, (rows as u32, 1), reduce_block(d))?;
    Ok((tensor(sum, dev, (rows, d)), tensor(h, dev, (rows, d))))
}
