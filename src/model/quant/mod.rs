//! Quantized weight matrices used in place from the GGUF mapping, and the CPU kernels that
//! multiply them with activations.
//!
//! Every supported weight type (Q4_0, Q4_1, Q8_0, the GGML block formats) is multiplied
//! with activations quantized to 8 bits per block of 32 ([`ActBlock`]), as llama.cpp does:
//! the inner products are exact integer sums, only the per-block scales are floats.
//! [`Kernels`] picks the fastest implementation the CPU supports once (AVX-512 VNNI, else
//! AVX2, on x86-64; NEON on aarch64; portable scalar code elsewhere); `scalar` is the
//! reference the SIMD kernels are tested against. Every kernel multiplies one weight row
//! with up to [`MAX_ROWS`] activation rows at once, so that batched rows (a prefill, the
//! two contrastive branches) read and widen each weight block once. Where the kernels
//! have a tiled path (AVX-512 VNNI, AVX2), a matmul of more rows (a prefill chunk) runs register
//! tiles of several weight rows × several activation rows instead, bit-identical to the
//! row kernels, so that logits still do not depend on how rows are batched.

pub mod mapped;
pub mod scalar;

/// Calls the instance of a kernel generic over its row count `R` (its last const
/// parameter) that fits `out.len()`.
#[cfg(target_arch = "x86_64")]
macro_rules! by_rows {
    ($f:ident $(::<$($g:tt),+>)?, $w:expr, $x:expr, $out:expr) => {
        // SAFETY: the SIMD modules use it only in the kernels their `kernels()` returns
        // after checking the CPU features the `target_feature` bodies need; the kernels
        // check the slices' lengths.
        unsafe {
            match $out.len() {
                1 => $f::<$($($g,)+)? 1>($w, $x, $out),
                2 => $f::<$($($g,)+)? 2>($w, $x, $out),
                3 => $f::<$($($g,)+)? 3>($w, $x, $out),
                _ => $f::<$($($g,)+)? 4>($w, $x, $out),
            }
        }
    };
}

/// The [`TileFn`]s of a tiled module, one per weight type (indexed by `WeightType as usize`),
/// from its `task::<TY>`. SAFETY: a module hands them out only after its kernels' feature
/// checks found every feature that `task` enables.
#[cfg(target_arch = "x86_64")]
macro_rules! tile_fns {
    ($task:ident) => {
        [
            |w, x, kb, at, out| unsafe { $task::<{ WeightType::Q4_0 as u8 }>(w, x, kb, at, out) },
            |w, x, kb, at, out| unsafe { $task::<{ WeightType::Q4_1 as u8 }>(w, x, kb, at, out) },
            |w, x, kb, at, out| unsafe { $task::<{ WeightType::Q8_0 as u8 }>(w, x, kb, at, out) },
        ]
    };
}

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
#[cfg(target_arch = "aarch64")]
mod neon;
#[cfg(target_arch = "x86_64")]
mod tile256;
#[cfg(target_arch = "x86_64")]
mod tile512;

use candle_core::quantized::GgmlDType;
use rayon::prelude::*;

/// Elements per quantization block, for every supported type.
pub const BLOCK: usize = 32;

/// A GGML weight type our kernels multiply without dequantizing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum WeightType {
    /// `{d: f16, qs: [u8; 16]}`: w = d · (q − 8), q a nibble.
    Q4_0,
    /// `{d: f16, m: f16, qs: [u8; 16]}`: w = d · q + m, q a nibble.
    Q4_1,
    /// `{d: f16, qs: [i8; 32]}`: w = d · q.
    Q8_0,
}

impl WeightType {
    pub fn from_ggml(dtype: GgmlDType) -> Option<Self> {
        match dtype {
            GgmlDType::Q4_0 => Some(Self::Q4_0),
            GgmlDType::Q4_1 => Some(Self::Q4_1),
            GgmlDType::Q8_0 => Some(Self::Q8_0),
            _ => None,
        }
    }

    pub fn ggml(self) -> GgmlDType {
        match self {
            Self::Q4_0 => GgmlDType::Q4_0,
            Self::Q4_1 => GgmlDType::Q4_1,
            Self::Q8_0 => GgmlDType::Q8_0,
        }
    }

    /// Bytes of one block of 32 weights.
    pub const fn block_bytes(self) -> usize {
        match self {
            Self::Q4_0 => 18,
            Self::Q4_1 => 20,
            Self::Q8_0 => 34,
        }
    }

    /// Bytes of one row of `cols` weights (`cols` a multiple of [`BLOCK`]).
    pub const fn row_bytes(self, cols: usize) -> usize {
        cols / BLOCK * self.block_bytes()
    }
}

/// 32 activations quantized to 8 bits: x ≈ d · qs, and `s` = d · Σ qs, which folds the
/// offset of Q4_0 / Q4_1 weights into one multiply per block.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
#[repr(C, align(8))]
pub struct ActBlock {
    pub d: f32,
    pub s: f32,
    pub qs: [i8; BLOCK],
}

/// Quantizes `x` (a multiple of 32 long) into `out` (`x.len() / 32` blocks). Compiled a
/// second time with AVX2 where the CPU has it (the same results: nothing is reordered).
pub fn quantize_act(x: &[f32], out: &mut [ActBlock]) {
    debug_assert_eq!(x.len(), out.len() * BLOCK);
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 was detected.
        return unsafe { quantize_avx2(x, out) };
    }
    quantize_blocks(x, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn quantize_avx2(x: &[f32], out: &mut [ActBlock]) {
    quantize_blocks(x, out);
}

/// Per block: d = max |x| / 127, q = x / d rounded half away from zero (as `f32::round`,
/// written so that it vectorizes: add ±(0.5 − 2⁻²⁵), truncate), s = d · Σ q.
#[inline(always)]
fn quantize_blocks(x: &[f32], out: &mut [ActBlock]) {
    for (xs, b) in x.chunks_exact(BLOCK).zip(out.iter_mut()) {
        // Eight lanes of maxima; max of non-negative floats is exact in any order.
        let mut lanes = [0f32; 8];
        for c in xs.chunks_exact(8) {
            for (m, v) in lanes.iter_mut().zip(c) {
                *m = m.max(v.abs());
            }
        }
        let amax = lanes.iter().fold(0f32, |m, &v| m.max(v));
        let d = amax / 127.0;
        let id = if d > 0.0 { 1.0 / d } else { 0.0 };
        let mut sum = 0i32;
        for (q, &v) in b.qs.iter_mut().zip(xs) {
            let r = round(v * id) as i8;
            *q = r;
            sum += r as i32;
        }
        b.d = d;
        b.s = d * sum as f32;
    }
}

/// `v.round()` (half away from zero) for |v| < 2²³, in operations that vectorize: the
/// largest float below 0.5 with v's sign, added, then truncated by the integer cast.
#[inline(always)]
fn round(v: f32) -> i32 {
    (v + 0.499_999_97f32.copysign(v)) as i32
}

/// The most activation rows a kernel multiplies with one weight row at a time.
pub const MAX_ROWS: usize = 4;

/// One weight row (raw block bytes) against `out.len()` (1 to [`MAX_ROWS`]) quantized
/// activation rows stored one after another in `x`: each weight block is loaded and
/// widened once for all the rows. Row `r`'s result is bit-identical to a call with that
/// row alone, so that logits do not depend on how rows are batched.
pub type RowsFn = fn(w: &[u8], x: &[ActBlock], out: &mut [f32]);

/// Where a tiled kernel's results go: the matmul's output width `n` and the first weight
/// row (`j0`) and activation row (`r0`) of the tile.
#[derive(Debug, Clone, Copy)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
struct Tile {
    n: usize,
    j0: usize,
    r0: usize,
}

/// Weight rows of a tiled kernel's register tile.
const TILE_ROWS: usize = 4;

/// Bytes of a block of the weight type `ty` (`WeightType as u8`, the tiled kernels' const
/// parameter).
#[cfg(target_arch = "x86_64")]
const fn block_bytes_of(ty: u8) -> usize {
    match ty {
        t if t == WeightType::Q4_0 as u8 => WeightType::Q4_0.block_bytes(),
        t if t == WeightType::Q4_1 as u8 => WeightType::Q4_1.block_bytes(),
        _ => WeightType::Q8_0.block_bytes(),
    }
}

/// Weight rows `at.j0..` (`w`: a multiple of [`TILE_ROWS`], `ty` blocks) times
/// every activation row of `x` (`kb` blocks each, `kb` even), result `(r, j)` written to
/// `out[(at.r0 + r) · at.n + j]`; each result bit-identical to the row kernel's.
type TileFn = fn(w: &[u8], x: &[ActBlock], kb: usize, at: Tile, out: &SharedOut);

/// The instruction set a [`Kernels`] uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    Scalar,
    Avx2,
    /// AVX-512 F/BW/DQ/VL with VNNI (`vpdpbusd`).
    Avx512Vnni,
    Neon,
}

/// The dot-product kernels chosen for this CPU, one per weight type (indexed by
/// `WeightType as usize`).
#[derive(Clone, Copy)]
pub struct Kernels {
    isa: Isa,
    rows: [RowsFn; 3],
    /// The tiled path for many rows, where this ISA has one.
    tiles: Option<[TileFn; 3]>,
}

impl Kernels {
    /// The fastest kernels this CPU runs.
    pub fn detect() -> Self {
        Self::available()[0]
    }

    /// Every kernel set this CPU runs, fastest first, the scalar reference last (tests
    /// check each against it; benchmarks compare them).
    pub fn available() -> Vec<Self> {
        let mut all = Vec::with_capacity(3);
        #[cfg(target_arch = "x86_64")]
        all.extend(avx512::kernels().into_iter().chain(avx2::kernels()));
        #[cfg(target_arch = "aarch64")]
        all.extend(neon::kernels());
        all.push(Self::scalar());
        all
    }

    /// The portable reference kernels.
    pub fn scalar() -> Self {
        Self {
            isa: Isa::Scalar,
            rows: [
                scalar::rows::<{ WeightType::Q4_0 as u8 }>,
                scalar::rows::<{ WeightType::Q4_1 as u8 }>,
                scalar::rows::<{ WeightType::Q8_0 as u8 }>,
            ],
            tiles: None,
        }
    }

    /// The same kernels without their tiled path: every matmul then runs the row kernels
    /// (to compare the two).
    pub fn without_tiles(self) -> Self {
        Self {
            tiles: None,
            ..self
        }
    }

    /// Whether matmuls of many rows run register tiles (see [`matmul_fused`]).
    pub fn tiled(&self) -> bool {
        self.tiles.is_some()
    }

    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// The kernel of weight type `ty`.
    pub fn rows(&self, ty: WeightType) -> RowsFn {
        self.rows[ty as usize]
    }

    /// One weight row times one activation row.
    pub fn dot(&self, ty: WeightType, w: &[u8], x: &[ActBlock]) -> f32 {
        let mut out = [0f32];
        self.rows(ty)(w, x, &mut out);
        out[0]
    }
}

/// Weight rows per task when a matmul has at most [`MAX_ROWS`] rows (decode): small, so
/// that two threads get even shares of a 576-row matrix.
const DECODE_TILE: usize = 16;
/// Weight rows per task for more rows (prefill) on the row kernels: a slice that stays in
/// L1 while the task's activation rows are multiplied with it.
const COL_TILE: usize = 64;
/// Activation rows per task for more rows than [`MAX_ROWS`] on the row kernels.
const ROW_TILE: usize = 32;
/// Weight rows and activation rows per task on a tiled path: every group of weight rows is
/// widened once for up to 128 activation rows (a whole prefill chunk of the runtime), and a
/// 576-row matrix still gives 18 tasks to share between the threads.
const TILED_TASK: (usize, usize) = (32, 128);

/// `out[m][n] = Σ_k w[n][k] · x[m][k]` for a weight matrix of `n` rows × `k` columns stored
/// as `ty` blocks in `w`, and `m` activation rows of `k / 32` blocks each in `x`.
/// Runs on the current rayon pool.
pub fn matmul(
    kernels: &Kernels,
    ty: WeightType,
    w: &[u8],
    (m, n, k): (usize, usize, usize),
    x: &[ActBlock],
    out: &mut [f32],
) {
    debug_assert_eq!(out.len(), m * n);
    matmul_fused(kernels, (m, k), x, &mut [Part { ty, w, out }]);
}

/// One matrix of a [`matmul_fused`]: its type, its blocks (`out.len() / m` rows) and where
/// its product goes.
pub struct Part<'a> {
    pub ty: WeightType,
    pub w: &'a [u8],
    pub out: &'a mut [f32],
}

/// Several matrices applied to the same `m` activation rows (q, k and v; gate and up), in
/// one parallel pass: one wait for the threads per group, not per matrix. Each task takes
/// a tile of weight rows and activation rows. With at most [`MAX_ROWS`] rows, or without a
/// tiled path, it multiplies every weight row with up to [`MAX_ROWS`] activation rows at
/// once (so a batch of two rows, the contrastive branches, reads and widens the weights
/// once); with more rows and a tiled path, register tiles of several weight rows × several
/// activation rows (the same results to the bit). Weight rows left over by a tile's height
/// take the row kernel.
pub fn matmul_fused(kernels: &Kernels, (m, k): (usize, usize), x: &[ActBlock], parts: &mut [Part]) {
    let kb = k / BLOCK;
    debug_assert_eq!(x.len(), m * kb);
    let tiles = kernels
        .tiles
        .filter(|_| m > MAX_ROWS && kb.is_multiple_of(2));
    let (col_tile, row_tile) = match tiles {
        Some(_) => TILED_TASK,
        None if m <= MAX_ROWS => (DECODE_TILE, MAX_ROWS),
        None => (COL_TILE, ROW_TILE),
    };
    let row_tiles = m.div_ceil(row_tile);
    parts.par_iter_mut().for_each(|p| {
        let n = p.out.len() / m;
        let row_bytes = p.ty.row_bytes(k);
        debug_assert_eq!(p.w.len(), n * row_bytes);
        let (rows_fn, w) = (kernels.rows(p.ty), p.w);
        let tile_fn = tiles.map(|t| t[p.ty as usize]);
        let out = SharedOut::new(p.out);
        let col_tiles = n.div_ceil(col_tile);
        (0..col_tiles * row_tiles).into_par_iter().for_each(|t| {
            let (j0, r0) = ((t % col_tiles) * col_tile, (t / col_tiles) * row_tile);
            let (j1, r1) = ((j0 + col_tile).min(n), (r0 + row_tile).min(m));
            let rest = match tile_fn {
                Some(tile) => {
                    let rest = j0 + (j1 - j0) / TILE_ROWS * TILE_ROWS;
                    let (w, x) = (&w[j0 * row_bytes..rest * row_bytes], &x[r0 * kb..r1 * kb]);
                    tile(w, x, kb, Tile { n, j0, r0 }, &out);
                    rest
                }
                None => j0,
            };
            for r in (r0..r1).step_by(MAX_ROWS) {
                let g = (r1 - r).min(MAX_ROWS);
                let xs = &x[r * kb..(r + g) * kb];
                for j in rest..j1 {
                    let mut o = [0f32; MAX_ROWS];
                    rows_fn(&w[j * row_bytes..(j + 1) * row_bytes], xs, &mut o[..g]);
                    for (i, &v) in o[..g].iter().enumerate() {
                        // SAFETY: task t alone writes rows r0..r1 × columns j0..j1.
                        unsafe { out.set((r + i) * n + j, v) };
                    }
                }
            }
        });
    });
}

/// A matmul's output, written by its tasks at disjoint indices.
struct SharedOut {
    ptr: *mut f32,
    len: usize,
}

// SAFETY: tasks write disjoint elements (see `set`), and the slice outlives them.
unsafe impl Sync for SharedOut {}

impl SharedOut {
    fn new(out: &mut [f32]) -> Self {
        Self {
            ptr: out.as_mut_ptr(),
            len: out.len(),
        }
    }

    /// SAFETY: no other task reads or writes element `i` while the pass runs.
    unsafe fn set(&self, i: usize, v: f32) {
        assert!(i < self.len);
        // SAFETY: in bounds (checked above); exclusive by the caller's contract.
        unsafe { *self.ptr.add(i) = v };
    }
}

/// Dequantizes one row of `ty` blocks into `out`.
pub fn dequantize_row(ty: WeightType, row: &[u8], out: &mut [f32]) {
    match ty {
        WeightType::Q4_0 => scalar::dequantize_q4_0(row, out),
        WeightType::Q4_1 => scalar::dequantize_q4_1(row, out),
        WeightType::Q8_0 => scalar::dequantize_q8_0(row, out),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A deterministic pseudo-random generator, so that failures reproduce.
    pub struct Lcg(pub u64);
    impl Lcg {
        pub fn next_u32(&mut self) -> u32 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 33) as u32
        }
        pub fn f32(&mut self) -> f32 {
            self.next_u32() as f32 / (1u64 << 31) as f32 - 1.0
        }
        pub fn bytes(&mut self, n: usize) -> Vec<u8> {
            (0..n).map(|_| self.next_u32() as u8).collect()
        }
    }

    /// Random weight blocks with finite, moderate f16 scales.
    pub fn random_row(rng: &mut Lcg, ty: WeightType, cols: usize) -> Vec<u8> {
        let mut row = rng.bytes(ty.row_bytes(cols));
        for b in row.chunks_exact_mut(ty.block_bytes()) {
            let d = half::f16::from_f32(rng.f32() * 0.1).to_le_bytes();
            b[..2].copy_from_slice(&d);
            if ty == WeightType::Q4_1 {
                let m = half::f16::from_f32(rng.f32() * 0.1).to_le_bytes();
                b[2..4].copy_from_slice(&m);
            }
        }
        row
    }

    pub fn random_act(rng: &mut Lcg, cols: usize) -> Vec<ActBlock> {
        let x: Vec<f32> = (0..cols).map(|_| rng.f32() * 3.0).collect();
        let mut a = vec![ActBlock::default(); cols / BLOCK];
        quantize_act(&x, &mut a);
        a
    }

    /// The vectorizable rounding is `f32::round` on every value an activation can take.
    #[test]
    fn rounding_equals_f32_round() {
        let mut rng = Lcg(17);
        let check = |v: f32| assert_eq!(round(v), v.round() as i32, "{v}");
        for i in -300..=300 {
            let half = i as f32 * 0.5;
            for v in [half, half.next_up(), half.next_down()] {
                check(v);
            }
        }
        for _ in 0..1_000_000 {
            check(rng.f32() * 128.0);
        }
        check(0.0);
        check(-0.0);
    }

    #[test]
    fn activation_quantization_is_within_half_a_step() {
        let mut rng = Lcg(7);
        let x: Vec<f32> = (0..256).map(|_| rng.f32() * 5.0).collect();
        let mut a = vec![ActBlock::default(); 8];
        quantize_act(&x, &mut a);
        for (xs, b) in x.chunks_exact(BLOCK).zip(&a) {
            let sum: i32 = b.qs.iter().map(|&q| q as i32).sum();
            assert_eq!(b.s, b.d * sum as f32);
            for (&v, &q) in xs.iter().zip(&b.qs) {
                assert!((v - b.d * q as f32).abs() <= b.d * 0.5 + 1e-6);
            }
        }
        let mut z = [ActBlock::default()];
        quantize_act(&[0.0; 32], &mut z);
        assert_eq!(z[0].d, 0.0);
        assert_eq!(z[0].qs, [0; 32]);
    }

    /// The scalar kernels equal the dequantized weights times the dequantized activations.
    #[test]
    fn scalar_kernels_match_dequantized_product() {
        let mut rng = Lcg(11);
        for ty in [WeightType::Q4_0, WeightType::Q4_1, WeightType::Q8_0] {
            let cols = 576;
            let row = random_row(&mut rng, ty, cols);
            let act = random_act(&mut rng, cols);
            let mut w = vec![0f32; cols];
            dequantize_row(ty, &row, &mut w);
            let x: Vec<f32> = act
                .iter()
                .flat_map(|b| b.qs.iter().map(move |&q| b.d * q as f32))
                .collect();
            let want: f64 = w.iter().zip(&x).map(|(a, b)| *a as f64 * *b as f64).sum();
            let scale: f64 = w.iter().zip(&x).map(|(a, b)| (*a * *b).abs() as f64).sum();
            let got = Kernels::scalar().dot(ty, &row, &act) as f64;
            assert!(
                (got - want).abs() <= 1e-5 * scale,
                "{ty:?}: {got} vs {want}"
            );
        }
    }

    /// Every SIMD kernel this CPU runs equals the scalar reference within 1e-5 of Σ|w·x|:
    /// the integer sums are exact, only the order of the float accumulation differs.
    #[test]
    fn simd_kernels_match_scalar_reference() {
        let reference = Kernels::scalar();
        let mut rng = Lcg(3);
        for simd in Kernels::available() {
            for ty in [WeightType::Q4_0, WeightType::Q4_1, WeightType::Q8_0] {
                for cols in [32, 64, 96, 576, 1536] {
                    for _ in 0..20 {
                        let row = random_row(&mut rng, ty, cols);
                        let act = random_act(&mut rng, cols);
                        let mut w = vec![0f32; cols];
                        dequantize_row(ty, &row, &mut w);
                        let scale: f32 = act
                            .iter()
                            .enumerate()
                            .flat_map(|(i, b)| {
                                let w = &w;
                                b.qs.iter()
                                    .enumerate()
                                    .map(move |(j, &q)| (w[i * BLOCK + j] * b.d * q as f32).abs())
                            })
                            .sum::<f32>()
                            + act.iter().map(|b| b.s.abs()).sum::<f32>();
                        let a = simd.dot(ty, &row, &act);
                        let b = reference.dot(ty, &row, &act);
                        assert!(
                            (a - b).abs() <= 1e-5 * scale.max(1e-3),
                            "{:?} {ty:?} cols {cols}: {a} vs {b}",
                            simd.isa()
                        );
                    }
                }
            }
        }
    }

    /// The SIMD kernels are the ones chosen where the CPU has them (NEON always on aarch64).
    #[test]
    fn detects_the_simd_kernels() {
        #[cfg(target_arch = "aarch64")]
        assert_eq!(Kernels::detect().isa(), Isa::Neon);
        #[cfg(target_arch = "x86_64")]
        {
            let isas: Vec<Isa> = Kernels::available().iter().map(|k| k.isa()).collect();
            if is_x86_feature_detected!("avx512vnni") && is_x86_feature_detected!("avx512bw") {
                assert_eq!(isas, [Isa::Avx512Vnni, Isa::Avx2, Isa::Scalar]);
            } else if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                assert_eq!(isas, [Isa::Avx2, Isa::Scalar]);
            }
        }
        assert_eq!(Kernels::scalar().isa(), Isa::Scalar);
    }

    /// The multi-row kernels give exactly the single-row results for every row count, so
    /// that a prompt gives the same logits however it is split into batches, and a batch of
    /// two branches the same as each branch alone.
    #[test]
    fn multi_row_kernels_equal_single_rows() {
        let mut rng = Lcg(9);
        for kernels in Kernels::available() {
            for ty in [WeightType::Q4_0, WeightType::Q4_1, WeightType::Q8_0] {
                for cols in [32, 64, 96, 576] {
                    let kb = cols / BLOCK;
                    let row = random_row(&mut rng, ty, cols);
                    let x: Vec<ActBlock> = (0..MAX_ROWS)
                        .flat_map(|_| random_act(&mut rng, cols))
                        .collect();
                    for g in 1..=MAX_ROWS {
                        let mut out = [0f32; MAX_ROWS];
                        kernels.rows(ty)(&row, &x[..g * kb], &mut out[..g]);
                        for (r, v) in out[..g].iter().enumerate() {
                            assert_eq!(
                                *v,
                                kernels.dot(ty, &row, &x[r * kb..(r + 1) * kb]),
                                "{:?} {ty:?} cols {cols}, {g} rows, row {r}",
                                kernels.isa()
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn fused_matmul_equals_separate_ones() {
        let kernels = Kernels::detect();
        let mut rng = Lcg(13);
        let k = 64;
        let w1: Vec<u8> = (0..70)
            .flat_map(|_| random_row(&mut rng, WeightType::Q4_1, k))
            .collect();
        let w2: Vec<u8> = (0..9)
            .flat_map(|_| random_row(&mut rng, WeightType::Q8_0, k))
            .collect();
        for m in [1, 2, 5, 40] {
            let x: Vec<ActBlock> = (0..m).flat_map(|_| random_act(&mut rng, k)).collect();
            let (mut a1, mut a2) = (vec![0f32; m * 70], vec![0f32; m * 9]);
            let (mut b1, mut b2) = (a1.clone(), a2.clone());
            matmul(&kernels, WeightType::Q4_1, &w1, (m, 70, k), &x, &mut a1);
            matmul(&kernels, WeightType::Q8_0, &w2, (m, 9, k), &x, &mut a2);
            let mut parts = [
                Part {
                    ty: WeightType::Q4_1,
                    w: &w1,
                    out: &mut b1,
                },
                Part {
                    ty: WeightType::Q8_0,
                    w: &w2,
                    out: &mut b2,
                },
            ];
            matmul_fused(&kernels, (m, k), &x, &mut parts);
            assert_eq!((a1, a2), (b1, b2));
        }
    }

    /// The tiled, threaded matmul gives exactly the dot of each (row, weight row) pair, for
    /// every kernel set this CPU runs (with its tiled path, if it has one, and without):
    /// single rows (decode), tiles with a ragged end (prefill), weight rows left over by
    /// the register tiles, and odd block counts (which take the row kernels).
    #[test]
    fn matmul_equals_rowwise_dots() {
        let mut rng = Lcg(5);
        let n = 130;
        let mut tiled = false;
        for kernels in Kernels::available()
            .into_iter()
            .flat_map(|k| [k, k.without_tiles()])
        {
            tiled |= kernels.tiled();
            for ty in [WeightType::Q4_0, WeightType::Q4_1, WeightType::Q8_0] {
                for k in [64, 96, 576] {
                    let (kb, rb) = (k / BLOCK, ty.row_bytes(k));
                    let w: Vec<u8> = (0..n).flat_map(|_| random_row(&mut rng, ty, k)).collect();
                    for m in [1, 2, 3, 4, 5, 8, 19, 33, 70] {
                        let x: Vec<ActBlock> =
                            (0..m).flat_map(|_| random_act(&mut rng, k)).collect();
                        let mut out = vec![0f32; m * n];
                        matmul(&kernels, ty, &w, (m, n, k), &x, &mut out);
                        for r in 0..m {
                            for j in 0..n {
                                let want = kernels.dot(
                                    ty,
                                    &w[j * rb..(j + 1) * rb],
                                    &x[r * kb..(r + 1) * kb],
                                );
                                assert_eq!(
                                    out[r * n + j].to_bits(),
                                    want.to_bits(),
                                    "{:?} (tiled: {}) {ty:?} k {k} m {m}: row {r}, column {j}",
                                    kernels.isa(),
                                    kernels.tiled()
                                );
                            }
                        }
                    }
                }
            }
        }
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            assert!(tiled, "the AVX2 and AVX-512 VNNI kernels have a tiled path");
        }
        let _ = tiled;
    }
}
