//! The AVX2 path for many activation rows (a prefill chunk): register tiles of 4 weight
//! rows × 2 activation rows, bit-identical to the row kernels of `avx2.rs`.
//!
//! Machines without AVX-512 (AMD Zen 3, older Intel, most CI runners) prefill on AVX2. Its
//! row kernel widens a weight block and converts its f16 scales for every 4 activation
//! rows, and builds every scale and offset from scalars: over a prefill chunk that is about
//! half its instructions. Here a task widens 4 weight rows once into a per-thread buffer
//! (nibbles as bytes, Q8_0's magnitudes beside its signs, the scales as floats, Q4's
//! offsets laid out per (weight row, activation row) lane) and multiplies them with every
//! activation row of its chunk, 2 at a time. Per block and (weight row, activation row):
//! `maddubs`, `madd`, a convert, the scale as a product of two broadcasts and one FMA, the
//! row kernel's operations in its order, so each result is the row kernel's to the bit; the
//! 8 offsets `m · s` of a block are one multiply and one add.

use std::arch::x86_64::*;
use std::cell::RefCell;

use super::avx2::{f16_at, hsum};
use super::{ActBlock, SharedOut, TILE_ROWS, Tile, WeightType, block_bytes_of};

/// Activation rows of a register tile: 4 × 2 accumulators and the 8 lanes of one offset
/// vector.
const ACT_ROWS: usize = 2;

/// The tiled kernels, one per weight type; only handed out by `avx2::kernels` after its
/// feature checks (SAFETY of [`tile_fns`]).
pub(super) fn tiles() -> [super::TileFn; 3] {
    tile_fns!(task)
}

/// Four weight rows widened once for all the activation rows of a task. Per block `i` and
/// row `j` (index `4i + j`): the 32 weight bytes (Q8_0: their magnitudes in `q`, the signed
/// bytes in `sign`) and the scale `d`; Q4: per block, the offset `m` of row `j` in lanes
/// `2j` and `2j + 1` (one lane per activation row).
#[derive(Default)]
struct Wide {
    q: Vec<__m256i>,
    sign: Vec<__m256i>,
    d: Vec<f32>,
    m: Vec<[f32; 8]>,
}

thread_local! {
    /// Each thread's widened rows, grown to the largest matrix once, reused afterwards.
    static WIDE: RefCell<Wide> = RefCell::new(Wide::default());
}

/// Weight rows `at.j0..` (`w` holds a multiple of [`TILE_ROWS`] of them) times the
/// activation rows `at.r0..` (`x`, `kb` blocks each), into `out[r · n + j]`.
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn task<const TY: u8>(w: &[u8], x: &[ActBlock], kb: usize, at: Tile, out: &SharedOut) {
    let rb = kb * block_bytes_of(TY);
    assert!(w.len().is_multiple_of(TILE_ROWS * rb) && x.len().is_multiple_of(kb));
    let m = x.len() / kb;
    WIDE.with(|cell| {
        let mut wide = cell.borrow_mut();
        for (g, w4) in w.chunks_exact(TILE_ROWS * rb).enumerate() {
            // SAFETY: `w4` holds 4 whole rows of `kb` blocks; the features are enabled.
            unsafe { widen::<TY>(w4, kb, &mut wide) };
            for r in (0..m).step_by(ACT_ROWS) {
                let rows = (m - r).min(ACT_ROWS);
                let xs = &x[r * kb..(r + rows) * kb];
                let mut res = [[0f32; ACT_ROWS]; TILE_ROWS];
                // SAFETY: `xs` holds `rows` rows of `kb` blocks and `wide` this `kb`.
                unsafe {
                    match rows {
                        1 => micro::<TY, 1>(&wide, xs, kb, &mut res),
                        _ => micro::<TY, 2>(&wide, xs, kb, &mut res),
                    }
                }
                for (j, rj) in res.iter().enumerate() {
                    for (i, &v) in rj[..rows].iter().enumerate() {
                        let (row, col) = (at.r0 + r + i, at.j0 + g * TILE_ROWS + j);
                        // SAFETY: this task alone writes its rows × columns.
                        unsafe { out.set(row * at.n + col, v) };
                    }
                }
            }
        }
    });
}

/// Fills `wide` from 4 consecutive weight rows of `kb` blocks.
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn widen<const TY: u8>(w4: &[u8], kb: usize, wide: &mut Wide) {
    let bytes = block_bytes_of(TY);
    let q8 = TY == WeightType::Q8_0 as u8;
    let q4_0 = TY == WeightType::Q4_0 as u8;
    assert!(w4.len() == TILE_ROWS * kb * bytes);
    let n = kb * TILE_ROWS;
    wide.q.resize(n, _mm256_setzero_si256());
    wide.d.resize(n, 0.0);
    if q8 {
        wide.sign.resize(n, _mm256_setzero_si256());
    } else {
        wide.m.resize(kb, [0.0; 8]);
    }
    let mask = _mm256_set1_epi8(0x0F);
    let p = w4.as_ptr();
    for j in 0..TILE_ROWS {
        for i in 0..kb {
            let at = i * TILE_ROWS + j;
            // SAFETY: block i of row j lies within `w4` (checked above).
            unsafe {
                let b = p.add((j * kb + i) * bytes);
                let d = f16_at(b);
                wide.d[at] = d;
                if q8 {
                    let wq = _mm256_loadu_si256(b.add(2) as *const __m256i);
                    wide.q[at] = _mm256_sign_epi8(wq, wq);
                    wide.sign[at] = wq;
                } else {
                    let qs = _mm_loadu_si128(b.add(bytes - 16) as *const __m128i);
                    wide.q[at] =
                        _mm256_and_si256(_mm256_set_m128i(_mm_srli_epi16(qs, 4), qs), mask);
                    let m = if q4_0 { -8.0 * d } else { f16_at(b.add(2)) };
                    wide.m[i][2 * j..2 * j + 2].fill(m);
                }
            }
        }
    }
}

/// The 4 widened weight rows times `R` activation rows: `res[j][r]`.
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn micro<const TY: u8, const R: usize>(
    wide: &Wide,
    x: &[ActBlock],
    kb: usize,
    res: &mut [[f32; ACT_ROWS]; TILE_ROWS],
) {
    let q8 = TY == WeightType::Q8_0 as u8;
    assert!(x.len() == R * kb && wide.q.len() >= kb * TILE_ROWS && wide.d.len() >= kb * TILE_ROWS);
    assert!(q8 || wide.m.len() >= kb);
    let xp = x.as_ptr();
    let ones = _mm256_set1_epi16(1);
    let mut acc = [[_mm256_setzero_ps(); R]; TILE_ROWS];
    let mut off = _mm256_setzero_ps();
    for i in 0..kb {
        let mut a = [_mm256_setzero_si256(); R];
        let mut dx = [_mm256_setzero_ps(); R];
        let mut s = [0f32; 8];
        for r in 0..R {
            // SAFETY: block i of row r lies within `x` (checked above).
            unsafe {
                let b = &*xp.add(r * kb + i);
                a[r] = _mm256_loadu_si256(b.qs.as_ptr() as *const __m256i);
                dx[r] = _mm256_set1_ps(b.d);
                for j in 0..TILE_ROWS {
                    s[2 * j + r] = b.s;
                }
            }
        }
        for (j, accj) in acc.iter_mut().enumerate() {
            let at = i * TILE_ROWS + j;
            let (q, dw) = (wide.q[at], _mm256_set1_ps(wide.d[at]));
            for r in 0..R {
                let prod = if q8 {
                    _mm256_maddubs_epi16(q, _mm256_sign_epi8(a[r], wide.sign[at]))
                } else {
                    _mm256_maddubs_epi16(q, a[r])
                };
                let sums = _mm256_madd_epi16(prod, ones);
                // `d · a.d` rounded once, as the row kernel's scalar product.
                let scale = _mm256_mul_ps(dw, dx[r]);
                accj[r] = _mm256_fmadd_ps(scale, _mm256_cvtepi32_ps(sums), accj[r]);
            }
        }
        if !q8 {
            // SAFETY: `s` and `wide.m[i]` are 8 readable floats.
            let (sv, mv) = unsafe {
                (
                    _mm256_loadu_ps(s.as_ptr()),
                    _mm256_loadu_ps(wide.m[i].as_ptr()),
                )
            };
            off = _mm256_add_ps(off, _mm256_mul_ps(mv, sv));
        }
    }
    let mut offs = [0f32; 8];
    // SAFETY: `offs` has room for 8 floats.
    unsafe { _mm256_storeu_ps(offs.as_mut_ptr(), off) };
    for (j, accj) in acc.iter().enumerate() {
        for (r, &v) in accj.iter().enumerate() {
            // SAFETY: AVX enabled.
            let sum = unsafe { hsum(v) };
            // Q4: the row kernel's `hsum(acc) + offset`; Q8_0: no offset.
            res[j][r] = if q8 { sum } else { sum + offs[2 * j + r] };
        }
    }
}
