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
        q4_0: dot_q4_0,
        q4_1: dot_q4_1,
        q8_0: dot_q8_0,
        q4_0_x4: dot4_q4_0,
        q4_1_x4: dot4_q4_1,
        q8_0_x4: dot4_q8_0,
    })
}

// The safe wrappers below are only reachable through `kernels()`, which checked the CPU
// features their `target_feature` bodies need; the slices' lengths are checked by zip.

fn dot_q4_0(w: &[u8], x: &[ActBlock]) -> f32 {
    // SAFETY: see above.
    unsafe { nibbles::<18, true>(w, x) }
}

fn dot_q4_1(w: &[u8], x: &[ActBlock]) -> f32 {
    // SAFETY: see above.
    unsafe { nibbles::<20, false>(w, x) }
}

fn dot_q8_0(w: &[u8], x: &[ActBlock]) -> f32 {
    // SAFETY: see above.
    unsafe { bytes(w, x) }
}

fn dot4_q4_0(w: &[u8], x: &[ActBlock]) -> [f32; 4] {
    // SAFETY: see above.
    unsafe { nibbles4::<18, true>(w, x) }
}

fn dot4_q4_1(w: &[u8], x: &[ActBlock]) -> [f32; 4] {
    // SAFETY: see above.
    unsafe { nibbles4::<20, false>(w, x) }
}

fn dot4_q8_0(w: &[u8], x: &[ActBlock]) -> [f32; 4] {
    // SAFETY: see above.
    unsafe { bytes4(w, x) }
}

#[inline(always)]
unsafe fn f16_at(p: *const u8) -> f32 {
    // SAFETY: the caller passes a pointer to two readable bytes; F16C is enabled.
    unsafe {
        let bits = (p as *const u16).read_unaligned();
        _mm_cvtss_f32(_mm_cvtph_ps(_mm_cvtsi32_si128(bits as i32)))
    }
}

#[inline(always)]
unsafe fn hsum(v: __m256) -> f32 {
    // SAFETY: register-only intrinsics, AVX enabled by the caller.
    unsafe {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_movehdup_ps(s));
        _mm_cvtss_f32(s)
    }
}

/// Q4_0 (`BYTES` = 18, `m = −8·d`) and Q4_1 (`BYTES` = 20, `m` stored after `d`).
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn nibbles<const BYTES: usize, const Q4_0: bool>(w: &[u8], x: &[ActBlock]) -> f32 {
    let mask = _mm256_set1_epi8(0x0F);
    let ones = _mm256_set1_epi16(1);
    let mut acc = _mm256_setzero_ps();
    let mut offset = 0f32;
    for (b, a) in w.chunks_exact(BYTES).zip(x) {
        // SAFETY: `b` has BYTES bytes: d (and m) then 16 bytes of nibbles; `a.qs` has 32.
        unsafe {
            let p = b.as_ptr();
            let d = f16_at(p);
            let m = if Q4_0 { -8.0 * d } else { f16_at(p.add(2)) };
            let qs = _mm_loadu_si128(p.add(BYTES - 16) as *const __m128i);
            let q = _mm256_and_si256(_mm256_set_m128i(_mm_srli_epi16(qs, 4), qs), mask);
            let av = _mm256_loadu_si256(a.qs.as_ptr() as *const __m256i);
            let sums = _mm256_madd_epi16(_mm256_maddubs_epi16(q, av), ones);
            acc = _mm256_fmadd_ps(_mm256_set1_ps(d * a.d), _mm256_cvtepi32_ps(sums), acc);
            offset += m * a.s;
        }
    }
    // SAFETY: AVX enabled.
    unsafe { hsum(acc) + offset }
}

#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn bytes(w: &[u8], x: &[ActBlock]) -> f32 {
    let ones = _mm256_set1_epi16(1);
    let mut acc = _mm256_setzero_ps();
    for (b, a) in w.chunks_exact(34).zip(x) {
        // SAFETY: `b` has 34 bytes: d then 32 signed bytes; `a.qs` has 32.
        unsafe {
            let p = b.as_ptr();
            let wq = _mm256_loadu_si256(p.add(2) as *const __m256i);
            let av = _mm256_loadu_si256(a.qs.as_ptr() as *const __m256i);
            let prod = _mm256_maddubs_epi16(_mm256_sign_epi8(wq, wq), _mm256_sign_epi8(av, wq));
            let sums = _mm256_madd_epi16(prod, ones);
            acc = _mm256_fmadd_ps(
                _mm256_set1_ps(f16_at(p) * a.d),
                _mm256_cvtepi32_ps(sums),
                acc,
            );
        }
    }
    // SAFETY: AVX enabled.
    unsafe { hsum(acc) }
}

/// One weight row against four activation rows (`x` holds them one after another): the
/// weights are loaded and widened once per block for all four.
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn nibbles4<const BYTES: usize, const Q4_0: bool>(w: &[u8], x: &[ActBlock]) -> [f32; 4] {
    let kb = w.len() / BYTES;
    debug_assert_eq!(x.len(), 4 * kb);
    let mask = _mm256_set1_epi8(0x0F);
    let ones = _mm256_set1_epi16(1);
    let mut acc = [_mm256_setzero_ps(); 4];
    let mut offset = [0f32; 4];
    let rows = [
        &x[..kb],
        &x[kb..2 * kb],
        &x[2 * kb..3 * kb],
        &x[3 * kb..4 * kb],
    ];
    for (i, b) in w.chunks_exact(BYTES).enumerate() {
        // SAFETY: `b` has BYTES bytes: d (and m) then 16 bytes of nibbles; each `qs` has 32.
        unsafe {
            let p = b.as_ptr();
            let d = f16_at(p);
            let m = if Q4_0 { -8.0 * d } else { f16_at(p.add(2)) };
            let qs = _mm_loadu_si128(p.add(BYTES - 16) as *const __m128i);
            let q = _mm256_and_si256(_mm256_set_m128i(_mm_srli_epi16(qs, 4), qs), mask);
            for r in 0..4 {
                let a = &rows[r][i];
                let av = _mm256_loadu_si256(a.qs.as_ptr() as *const __m256i);
                let sums = _mm256_madd_epi16(_mm256_maddubs_epi16(q, av), ones);
                acc[r] = _mm256_fmadd_ps(_mm256_set1_ps(d * a.d), _mm256_cvtepi32_ps(sums), acc[r]);
                offset[r] += m * a.s;
            }
        }
    }
    // SAFETY: AVX enabled.
    unsafe { [0, 1, 2, 3].map(|r| hsum(acc[r]) + offset[r]) }
}

#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn bytes4(w: &[u8], x: &[ActBlock]) -> [f32; 4] {
    let kb = w.len() / 34;
    debug_assert_eq!(x.len(), 4 * kb);
    let ones = _mm256_set1_epi16(1);
    let mut acc = [_mm256_setzero_ps(); 4];
    let rows = [
        &x[..kb],
        &x[kb..2 * kb],
        &x[2 * kb..3 * kb],
        &x[3 * kb..4 * kb],
    ];
    for (i, b) in w.chunks_exact(34).enumerate() {
        // SAFETY: `b` has 34 bytes: d then 32 signed bytes; each `qs` has 32.
        unsafe {
            let p = b.as_ptr();
            let d = f16_at(p);
            let wq = _mm256_loadu_si256(p.add(2) as *const __m256i);
            let wa = _mm256_sign_epi8(wq, wq);
            for r in 0..4 {
                let a = &rows[r][i];
                let av = _mm256_loadu_si256(a.qs.as_ptr() as *const __m256i);
                let prod = _mm256_maddubs_epi16(wa, _mm256_sign_epi8(av, wq));
                let sums = _mm256_madd_epi16(prod, ones);
                acc[r] = _mm256_fmadd_ps(_mm256_set1_ps(d * a.d), _mm256_cvtepi32_ps(sums), acc[r]);
            }
        }
    }
    // SAFETY: AVX enabled.
    unsafe { [0, 1, 2, 3].map(|r| hsum(acc[r])) }
}
