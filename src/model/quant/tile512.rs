//! The AVX-512 VNNI path for many activation rows (a prefill chunk): register tiles of
//! 4 weight rows × up to 4 activation rows, bit-identical to the row kernels of
//! `avx512.rs`.
//!
//! The row kernels widen a weight block for every call and build each block's scales from
//! scalars; over a 64-row prefill chunk that overhead is most of the work. Here a task
//! widens 4 weight rows once into a per-thread buffer (nibbles as bytes, the two blocks'
//! scales as one register, Q4's offsets laid out per (weight row, activation row) lane)
//! and multiplies them with every activation row of its chunk, 4 at a time: per pair of
//! blocks and (weight row, activation row) one `vpdpbusd`, one convert, one multiply of the
//! scales and one FMA, the same operations in the same order as the row kernel's, so each
//! result is the row kernel's to the bit. Q8_0's signed weights take the activations as
//! unsigned bytes (x + 128) and start the sums at −128 · Σ w, which leaves the same exact
//! integers as the row kernel's sign trick. The last reduction of 16 lanes is done for four
//! accumulators at once, pairing the lanes exactly as `avx512::finish` does.

use std::arch::x86_64::*;
use std::cell::RefCell;

use super::avx2::f16_at;
use super::avx512::{act_pair, nibble_pair, pair, scales};
use super::{ActBlock, SharedOut, TILE_ROWS, Tile, WeightType, block_bytes_of};

/// The tiled kernels, one per weight type; only handed out by `avx512::kernels` after its
/// feature checks (SAFETY of [`tile_fns`]).
pub(super) fn tiles() -> [super::TileFn; 3] {
    tile_fns!(task)
}

/// Four weight rows widened once for all the activation rows of a task. Per pair of
/// blocks `i` and row `j` (index `4i + j`): the 64 weight bytes and the scales
/// `[d0; 8] ++ [d1; 8]`; Q4: per block, its offset `m` of row `j` in lanes `4j..4j + 4`
/// (one lane per activation row); Q8_0: per pair and row, −128 · Σ of each lane's 4
/// weights.
#[derive(Default)]
struct Wide {
    q: Vec<__m512i>,
    d: Vec<__m512>,
    m: Vec<[f32; 16]>,
    corr: Vec<__m512i>,
}

thread_local! {
    /// Each thread's widened rows, grown to the largest matrix once, reused afterwards.
    static WIDE: RefCell<Wide> = RefCell::new(Wide::default());
}

/// Weight rows `at.j0..` (`w` holds a multiple of [`TILE_ROWS`] of them) times the
/// activation rows `at.r0..` (`x`, `kb` blocks each, `kb` even), into `out[r · n + j]`.
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx512vnni,avx2,fma,f16c")]
unsafe fn task<const TY: u8>(w: &[u8], x: &[ActBlock], kb: usize, at: Tile, out: &SharedOut) {
    let bytes = block_bytes_of(TY);
    let rb = kb * bytes;
    assert!(
        kb.is_multiple_of(2)
            && w.len().is_multiple_of(TILE_ROWS * rb)
            && x.len().is_multiple_of(kb)
    );
    let m = x.len() / kb;
    WIDE.with(|cell| {
        let mut wide = cell.borrow_mut();
        for (g, w4) in w.chunks_exact(TILE_ROWS * rb).enumerate() {
            // SAFETY: `w4` holds 4 whole rows of `kb` blocks; the features are enabled.
            unsafe { widen::<TY>(w4, kb, &mut wide) };
            for r in (0..m).step_by(4) {
                let rows = (m - r).min(4);
                let xs = &x[r * kb..(r + rows) * kb];
                let mut res = [[0f32; 4]; TILE_ROWS];
                // SAFETY: `xs` holds `rows` rows of `kb` blocks and `wide` this `kb`.
                unsafe {
                    match rows {
                        1 => micro::<TY, 1>(&wide, xs, kb, &mut res),
                        2 => micro::<TY, 2>(&wide, xs, kb, &mut res),
                        3 => micro::<TY, 3>(&wide, xs, kb, &mut res),
                        _ => micro::<TY, 4>(&wide, xs, kb, &mut res),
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

/// Fills `wide` from 4 consecutive weight rows of `kb` blocks (`kb` even).
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx512vnni,avx2,fma,f16c")]
unsafe fn widen<const TY: u8>(w4: &[u8], kb: usize, wide: &mut Wide) {
    let bytes = block_bytes_of(TY);
    let q8 = TY == WeightType::Q8_0 as u8;
    let q4_0 = TY == WeightType::Q4_0 as u8;
    let pairs = kb / 2;
    assert!(w4.len() == TILE_ROWS * kb * bytes);
    let n = pairs * TILE_ROWS;
    wide.q.resize(n, _mm512_setzero_si512());
    wide.d.resize(n, _mm512_setzero_ps());
    if q8 {
        wide.corr.resize(n, _mm512_setzero_si512());
    } else {
        wide.m.resize(kb, [0.0; 16]);
    }
    let p = w4.as_ptr();
    for j in 0..TILE_ROWS {
        for i in 0..pairs {
            // SAFETY: blocks 2i and 2i + 1 of row j lie within `w4` (checked above).
            unsafe {
                let b0 = p.add((j * kb + 2 * i) * bytes);
                let b1 = b0.add(bytes);
                let at = i * TILE_ROWS + j;
                if q8 {
                    let q = _mm512_inserti64x4(
                        _mm512_castsi256_si512(_mm256_loadu_si256(b0.add(2) as *const __m256i)),
                        _mm256_loadu_si256(b1.add(2) as *const __m256i),
                        1,
                    );
                    let sums =
                        _mm512_dpbusd_epi32(_mm512_setzero_si512(), _mm512_set1_epi8(-128), q);
                    wide.q[at] = q;
                    wide.d[at] = pair(f16_at(b0), f16_at(b1));
                    wide.corr[at] = _mm512_sub_epi32(_mm512_setzero_si512(), sums);
                } else {
                    let ((d0, m0), (d1, m1)) = if q4_0 {
                        (scales::<true>(b0), scales::<true>(b1))
                    } else {
                        (scales::<false>(b0), scales::<false>(b1))
                    };
                    wide.q[at] = nibble_pair(b0.add(bytes - 16), b1.add(bytes - 16));
                    wide.d[at] = pair(d0, d1);
                    wide.m[2 * i][4 * j..4 * j + 4].fill(m0);
                    wide.m[2 * i + 1][4 * j..4 * j + 4].fill(m1);
                }
            }
        }
    }
}

/// The 4 widened weight rows times `R` activation rows: `res[j][r]`.
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx512vnni,avx2,fma,f16c")]
unsafe fn micro<const TY: u8, const R: usize>(
    wide: &Wide,
    x: &[ActBlock],
    kb: usize,
    res: &mut [[f32; 4]; TILE_ROWS],
) {
    let q8 = TY == WeightType::Q8_0 as u8;
    let pairs = kb / 2;
    assert!(x.len() == R * kb && wide.q.len() >= pairs * TILE_ROWS);
    let xp = x.as_ptr();
    let zero = _mm512_setzero_si512();
    let mut acc = [[_mm512_setzero_ps(); R]; TILE_ROWS];
    let mut off = [_mm512_setzero_ps(); 2];
    for i in 0..pairs {
        let mut a = [zero; R];
        let mut dx = [_mm512_setzero_ps(); R];
        for r in 0..R {
            // SAFETY: blocks 2i and 2i + 1 of row r lie within `x` (checked above).
            unsafe {
                let (a0, a1) = (&*xp.add(r * kb + 2 * i), &*xp.add(r * kb + 2 * i + 1));
                let v = act_pair(a0, a1);
                a[r] = if q8 {
                    _mm512_xor_si512(v, _mm512_set1_epi8(-128))
                } else {
                    v
                };
                dx[r] = pair(a0.d, a1.d);
            }
        }
        for (j, accj) in acc.iter_mut().enumerate() {
            let at = i * TILE_ROWS + j;
            let (q, dw) = (wide.q[at], wide.d[at]);
            for r in 0..R {
                let sums = if q8 {
                    _mm512_dpbusd_epi32(wide.corr[at], a[r], q)
                } else {
                    _mm512_dpbusd_epi32(zero, q, a[r])
                };
                let scale = _mm512_mul_ps(dw, dx[r]);
                accj[r] = _mm512_fmadd_ps(scale, _mm512_cvtepi32_ps(sums), accj[r]);
            }
        }
        if !q8 {
            for (h, o) in off.iter_mut().enumerate() {
                let b = 2 * i + h;
                let mut s = [0f32; 4];
                for (r, sr) in s[..R].iter_mut().enumerate() {
                    // SAFETY: block b of row r lies within `x`.
                    *sr = unsafe { (*xp.add(r * kb + b)).s };
                }
                // SAFETY: `s` and `wide.m[b]` are 4 and 16 readable floats.
                let (sv, mv) = unsafe {
                    (
                        _mm512_broadcast_f32x4(_mm_loadu_ps(s.as_ptr())),
                        _mm512_loadu_ps(wide.m[b].as_ptr()),
                    )
                };
                *o = _mm512_add_ps(*o, _mm512_mul_ps(mv, sv));
            }
        }
    }
    let mut offs = [0f32; 16];
    // SAFETY: `offs` has room for 16 floats.
    unsafe { _mm512_storeu_ps(offs.as_mut_ptr(), _mm512_add_ps(off[0], off[1])) };
    for (j, accj) in acc.iter().enumerate() {
        let mut v = [_mm512_setzero_ps(); 4];
        v[..R].copy_from_slice(accj);
        let mut sums = [0f32; 4];
        // SAFETY: `sums` has room for 4 floats.
        unsafe { _mm_storeu_ps(sums.as_mut_ptr(), finish4(v)) };
        for r in 0..R {
            // Q4: the row kernel's `finish(acc) + (offset0 + offset1)`; Q8_0: no offset.
            res[j][r] = if q8 {
                sums[r]
            } else {
                sums[r] + offs[4 * j + r]
            };
        }
    }
}

/// `avx512::finish(v[i], 0)` of four accumulators at once, with the same pairing of lanes:
/// (l + l₊₈) + 0, then (· + ·₊₄), then (· + ·₊₂), then (· + ·₊₁).
#[target_feature(enable = "avx512f,avx512dq")]
fn finish4(v: [__m512; 4]) -> __m128 {
    let (ab, cd) = (halves(v[0], v[1]), halves(v[2], v[3]));
    // One 128-bit lane per accumulator: its 4 sums of (· + ·₊₄).
    let x = _mm512_add_ps(
        _mm512_shuffle_f32x4::<0b10_00_10_00>(ab, cd),
        _mm512_shuffle_f32x4::<0b11_01_11_01>(ab, cd),
    );
    let x = _mm512_add_ps(x, _mm512_permute_ps::<0b11_10_11_10>(x));
    let x = _mm512_add_ps(x, _mm512_movehdup_ps(x));
    // Lane 0 of each 128-bit lane.
    let idx = _mm512_set_epi32(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 12, 8, 4, 0);
    _mm512_castps512_ps128(_mm512_permutexvar_ps(idx, x))
}

/// `[a.lo, b.lo] + [a.hi, b.hi]`: the 8 sums (l + l₊₈) of each, then plus the row
/// kernel's (zero) tail.
#[target_feature(enable = "avx512f")]
fn halves(a: __m512, b: __m512) -> __m512 {
    let lo = _mm512_shuffle_f32x4::<0b01_00_01_00>(a, b);
    let hi = _mm512_shuffle_f32x4::<0b11_10_11_10>(a, b);
    _mm512_add_ps(_mm512_add_ps(lo, hi), _mm512_setzero_ps())
}
