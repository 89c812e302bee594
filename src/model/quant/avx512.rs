//! AVX-512 (F, BW, DQ, VL) + VNNI kernels for x86-64 (Sapphire Rapids, Zen 4), chosen at run
//! time before the AVX2 ones.
//!
//! Two blocks fill a 512-bit register: 64 weight bytes (nibbles widened to bytes, or Q8_0's
//! magnitudes) against the 64 activation bytes of the same two blocks. `vpdpbusd`
//! multiplies unsigned by signed bytes and adds each group of four into 16 32-bit lanes in
//! one instruction (no 16-bit intermediate, no `madd`): lanes 0-7 hold the first block's
//! partial sums, 8-15 the second's, and one FMA applies both blocks' scales. Q8_0's signed
//! weights become unsigned magnitudes, their signs moved onto the activations (which are
//! never −128, so negating them is exact). An odd last block runs on 256-bit registers.

use std::arch::x86_64::*;

use super::avx2::f16_at;
use super::{ActBlock, Isa, Kernels};

/// The AVX-512 VNNI kernels, if this CPU supports them.
pub fn kernels() -> Option<Kernels> {
    let ok = is_x86_feature_detected!("avx2")
        && is_x86_feature_detected!("avx512f")
        && is_x86_feature_detected!("avx512bw")
        && is_x86_feature_detected!("avx512dq")
        && is_x86_feature_detected!("avx512vl")
        && is_x86_feature_detected!("avx512vnni")
        && is_x86_feature_detected!("fma")
        && is_x86_feature_detected!("f16c");
    ok.then_some(Kernels {
        isa: Isa::Avx512Vnni,
        rows: [
            |w, x, out| by_rows!(nibbles::<18, true>, w, x, out),
            |w, x, out| by_rows!(nibbles::<20, false>, w, x, out),
            |w, x, out| by_rows!(bytes, w, x, out),
        ],
        tiles: Some(super::tile512::tiles()),
    })
}

/// `[a; 8] ++ [b; 8]`: the scales of two blocks, one per half of a register.
#[inline(always)]
pub(super) unsafe fn pair(a: f32, b: f32) -> __m512 {
    // SAFETY: register-only intrinsics, AVX-512 F/DQ enabled by the caller.
    unsafe { _mm512_insertf32x8(_mm512_set1_ps(a), _mm256_set1_ps(b), 1) }
}

/// The 32 activation bytes of `a` then those of `b`.
#[inline(always)]
pub(super) unsafe fn act_pair(a: &ActBlock, b: &ActBlock) -> __m512i {
    // SAFETY: each `qs` has 32 readable bytes; AVX-512 F enabled by the caller.
    unsafe {
        let lo = _mm256_loadu_si256(a.qs.as_ptr() as *const __m256i);
        let hi = _mm256_loadu_si256(b.qs.as_ptr() as *const __m256i);
        _mm512_inserti64x4(_mm512_castsi256_si512(lo), hi, 1)
    }
}

/// The nibbles of two blocks' 16 bytes each (at `p0`, `p1`) as 64 bytes in element order:
/// low nibbles of the first block, its high nibbles, then the second block's.
#[inline(always)]
pub(super) unsafe fn nibble_pair(p0: *const u8, p1: *const u8) -> __m512i {
    // SAFETY: `p0` and `p1` point to 16 readable bytes each; AVX-512 F/BW enabled.
    unsafe {
        let qs = _mm256_set_m128i(
            _mm_loadu_si128(p1 as *const __m128i),
            _mm_loadu_si128(p0 as *const __m128i),
        );
        let both = _mm512_inserti64x4(_mm512_castsi256_si512(qs), _mm256_srli_epi16(qs, 4), 1);
        let both = _mm512_and_si512(both, _mm512_set1_epi8(0x0F));
        // [lo0, lo1, hi0, hi1] → [lo0, hi0, lo1, hi1] (128-bit lanes).
        _mm512_shuffle_i64x2(both, both, 0b11_01_10_00)
    }
}

/// A nibble block's `d` and offset `m` (Q4_0: −8·d; Q4_1: stored after `d`).
#[inline(always)]
pub(super) unsafe fn scales<const Q4_0: bool>(b: *const u8) -> (f32, f32) {
    // SAFETY: `b` points to a whole block, d (and m) first; F16C enabled by the caller.
    unsafe {
        let d = f16_at(b);
        (d, if Q4_0 { -8.0 * d } else { f16_at(b.add(2)) })
    }
}

/// Q4_0 (`BYTES` = 18, `m = −8·d`) and Q4_1 (`BYTES` = 20, `m` stored after `d`), one
/// weight row against `R` activation rows stored one after another.
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx512vnni,avx2,fma,f16c")]
unsafe fn nibbles<const BYTES: usize, const Q4_0: bool, const R: usize>(
    w: &[u8],
    x: &[ActBlock],
    out: &mut [f32],
) {
    let kb = w.len() / BYTES;
    assert!(x.len() == R * kb && out.len() == R && w.len() == kb * BYTES);
    let mut acc = [_mm512_setzero_ps(); R];
    let mut tail = [_mm256_setzero_ps(); R];
    let mut offset = [[0f32; 2]; R];
    let p = w.as_ptr();
    let mut i = 0;
    while i + 2 <= kb {
        // SAFETY: blocks i and i + 1 lie within `w` (checked above); each `qs` has 32 bytes.
        unsafe {
            let (b0, b1) = (p.add(i * BYTES), p.add((i + 1) * BYTES));
            let ((d0, m0), (d1, m1)) = (scales::<Q4_0>(b0), scales::<Q4_0>(b1));
            let q = nibble_pair(b0.add(BYTES - 16), b1.add(BYTES - 16));
            for r in 0..R {
                let (a0, a1) = (&x[r * kb + i], &x[r * kb + i + 1]);
                let sums = _mm512_dpbusd_epi32(_mm512_setzero_si512(), q, act_pair(a0, a1));
                let scale = pair(d0 * a0.d, d1 * a1.d);
                acc[r] = _mm512_fmadd_ps(scale, _mm512_cvtepi32_ps(sums), acc[r]);
                offset[r][0] += m0 * a0.s;
                offset[r][1] += m1 * a1.s;
            }
        }
        i += 2;
    }
    if i < kb {
        // SAFETY: block i lies within `w`; AVX-512 VL/VNNI enabled.
        unsafe {
            let b = p.add(i * BYTES);
            let (d, m) = scales::<Q4_0>(b);
            let qs = _mm_loadu_si128(b.add(BYTES - 16) as *const __m128i);
            let q = _mm256_and_si256(
                _mm256_set_m128i(_mm_srli_epi16(qs, 4), qs),
                _mm256_set1_epi8(0x0F),
            );
            for r in 0..R {
                let a = &x[r * kb + i];
                let av = _mm256_loadu_si256(a.qs.as_ptr() as *const __m256i);
                let sums = _mm256_dpbusd_epi32(_mm256_setzero_si256(), q, av);
                tail[r] = _mm256_mul_ps(_mm256_set1_ps(d * a.d), _mm256_cvtepi32_ps(sums));
                offset[r][0] += m * a.s;
            }
        }
    }
    for r in 0..R {
        // SAFETY: AVX-512 F enabled.
        out[r] = unsafe { finish(acc[r], tail[r]) } + (offset[r][0] + offset[r][1]);
    }
}

/// Q8_0 against `R` activation rows, as [`nibbles`].
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx512vnni,avx2,fma,f16c")]
unsafe fn bytes<const R: usize>(w: &[u8], x: &[ActBlock], out: &mut [f32]) {
    let kb = w.len() / 34;
    assert!(x.len() == R * kb && out.len() == R && w.len() == kb * 34);
    let mut acc = [_mm512_setzero_ps(); R];
    let mut tail = [_mm256_setzero_ps(); R];
    let p = w.as_ptr();
    let mut i = 0;
    while i + 2 <= kb {
        // SAFETY: blocks i and i + 1 lie within `w`: d then 32 signed bytes each.
        unsafe {
            let (b0, b1) = (p.add(i * 34), p.add((i + 1) * 34));
            let (d0, d1) = (f16_at(b0), f16_at(b1));
            let wq = _mm512_inserti64x4(
                _mm512_castsi256_si512(_mm256_loadu_si256(b0.add(2) as *const __m256i)),
                _mm256_loadu_si256(b1.add(2) as *const __m256i),
                1,
            );
            let (mag, neg) = (_mm512_abs_epi8(wq), _mm512_movepi8_mask(wq));
            for r in 0..R {
                let (a0, a1) = (&x[r * kb + i], &x[r * kb + i + 1]);
                let av = act_pair(a0, a1);
                let signed = _mm512_mask_sub_epi8(av, neg, _mm512_setzero_si512(), av);
                let sums = _mm512_dpbusd_epi32(_mm512_setzero_si512(), mag, signed);
                let scale = pair(d0 * a0.d, d1 * a1.d);
                acc[r] = _mm512_fmadd_ps(scale, _mm512_cvtepi32_ps(sums), acc[r]);
            }
        }
        i += 2;
    }
    if i < kb {
        // SAFETY: block i lies within `w`; AVX-512 VL/VNNI enabled.
        unsafe {
            let b = p.add(i * 34);
            let d = f16_at(b);
            let wq = _mm256_loadu_si256(b.add(2) as *const __m256i);
            let mag = _mm256_sign_epi8(wq, wq);
            for r in 0..R {
                let a = &x[r * kb + i];
                let av = _mm256_loadu_si256(a.qs.as_ptr() as *const __m256i);
                let sums =
                    _mm256_dpbusd_epi32(_mm256_setzero_si256(), mag, _mm256_sign_epi8(av, wq));
                tail[r] = _mm256_mul_ps(_mm256_set1_ps(d * a.d), _mm256_cvtepi32_ps(sums));
            }
        }
    }
    for r in 0..R {
        // SAFETY: AVX-512 F enabled.
        out[r] = unsafe { finish(acc[r], tail[r]) };
    }
}

/// Σ of the 16 lanes of `acc` and the 8 of `tail`.
#[inline(always)]
unsafe fn finish(acc: __m512, tail: __m256) -> f32 {
    // SAFETY: register-only intrinsics, AVX-512 F enabled by the caller.
    unsafe {
        let s = _mm256_add_ps(_mm512_castps512_ps256(acc), _mm512_extractf32x8_ps(acc, 1));
        let s = _mm256_add_ps(s, tail);
        let s = _mm_add_ps(_mm256_castps256_ps128(s), _mm256_extractf128_ps(s, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)))
    }
}
