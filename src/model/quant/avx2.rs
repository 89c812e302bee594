//! AVX2 + FMA + F16C kernels for x86-64, chosen at run time when the CPU has them.
//!
//! Per block: the weights are widened to 32 unsigned (nibbles) or sign-moved (Q8_0) bytes,
//! `maddubs` multiplies them with the activation bytes into 16-bit pair sums (no overflow:
//! at most 2 · 15 · 127 or 2 · 128 · 127), `madd` widens to eight 32-bit sums, which are
//! converted to floats and accumulated with the block's scale by an FMA.

use std::arch::x86_64::*;

use super::{ActBlock, Isa, Kernels};

/// The AVX2 kernels, if this CPU supports them.
pub fn kernels() -> Option<Kernels> {
    let ok = is_x86_feature_detected!("avx2")
        && is_x86_feature_detected!("fma")
        && is_x86_feature_detected!("f16c");
    ok.then_some(Kernels {
        isa: Isa::Avx2,
        rows: [
            |w, x, out| by_rows!(nibbles::<18, true>, w, x, out),
            |w, x, out| by_rows!(nibbles::<20, false>, w, x, out),
            |w, x, out| by_rows!(bytes, w, x, out),
        ],
        tiles: Some(super::tile256::tiles()),
    })
}

#[inline(always)]
pub(super) unsafe fn f16_at(p: *const u8) -> f32 {
    // SAFETY: the caller passes a pointer to two readable bytes; F16C is enabled.
    unsafe {
        let bits = (p as *const u16).read_unaligned();
        _mm_cvtss_f32(_mm_cvtph_ps(_mm_cvtsi32_si128(bits as i32)))
    }
}

#[inline(always)]
pub(super) unsafe fn hsum(v: __m256) -> f32 {
    // SAFETY: register-only intrinsics, AVX enabled by the caller.
    unsafe {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_movehdup_ps(s));
        _mm_cvtss_f32(s)
    }
}

/// Q4_0 (`BYTES` = 18, `m = −8·d`) and Q4_1 (`BYTES` = 20, `m` stored after `d`), one
/// weight row against `R` activation rows (`x` holds them one after another): the weights
/// are loaded and widened once per block for all of them.
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn nibbles<const BYTES: usize, const Q4_0: bool, const R: usize>(
    w: &[u8],
    x: &[ActBlock],
    out: &mut [f32],
) {
    let kb = w.len() / BYTES;
    assert!(x.len() == R * kb && out.len() == R);
    let mask = _mm256_set1_epi8(0x0F);
    let ones = _mm256_set1_epi16(1);
    let mut acc = [_mm256_setzero_ps(); R];
    let mut offset = [0f32; R];
    for (i, b) in w.chunks_exact(BYTES).enumerate() {
        // SAFETY: `b` has BYTES bytes: d (and m) then 16 bytes of nibbles; each `qs` has 32.
        unsafe {
            let p = b.as_ptr();
            let d = f16_at(p);
            let m = if Q4_0 { -8.0 * d } else { f16_at(p.add(2)) };
            let qs = _mm_loadu_si128(p.add(BYTES - 16) as *const __m128i);
            let q = _mm256_and_si256(_mm256_set_m128i(_mm_srli_epi16(qs, 4), qs), mask);
            for r in 0..R {
                let a = &x[r * kb + i];
                let av = _mm256_loadu_si256(a.qs.as_ptr() as *const __m256i);
                let sums = _mm256_madd_epi16(_mm256_maddubs_epi16(q, av), ones);
                acc[r] = _mm256_fmadd_ps(_mm256_set1_ps(d * a.d), _mm256_cvtepi32_ps(sums), acc[r]);
                offset[r] += m * a.s;
            }
        }
    }
    for r in 0..R {
        // SAFETY: AVX enabled.
        out[r] = unsafe { hsum(acc[r]) } + offset[r];
    }
}

/// Q8_0 against `R` activation rows, as [`nibbles`].
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn bytes<const R: usize>(w: &[u8], x: &[ActBlock], out: &mut [f32]) {
    let kb = w.len() / 34;
    assert!(x.len() == R * kb && out.len() == R);
    let ones = _mm256_set1_epi16(1);
    let mut acc = [_mm256_setzero_ps(); R];
    for (i, b) in w.chunks_exact(34).enumerate() {
        // SAFETY: `b` has 34 bytes: d then 32 signed bytes; each `qs` has 32.
        unsafe {
            let p = b.as_ptr();
            let d = f16_at(p);
            let wq = _mm256_loadu_si256(p.add(2) as *const __m256i);
            let wa = _mm256_sign_epi8(wq, wq);
            for r in 0..R {
                let a = &x[r * kb + i];
                let av = _mm256_loadu_si256(a.qs.as_ptr() as *const __m256i);
                let prod = _mm256_maddubs_epi16(wa, _mm256_sign_epi8(av, wq));
                let sums = _mm256_madd_epi16(prod, ones);
                acc[r] = _mm256_fmadd_ps(_mm256_set1_ps(d * a.d), _mm256_cvtepi32_ps(sums), acc[r]);
            }
        }
    }
    for r in 0..R {
        // SAFETY: AVX enabled.
        out[r] = unsafe { hsum(acc[r]) };
    }
}
