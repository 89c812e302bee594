//! NEON kernels for aarch64 (Jetson), which every aarch64 CPU has.
//!
//! Per block the 32 weights are widened to signed bytes, multiplied with the activation
//! bytes by widening multiplies (`vmull_s8`, 16-bit products, no overflow), pairwise added
//! into 32-bit lanes and reduced to the block's exact integer sum, which is then scaled as
//! in the scalar reference.

use std::arch::aarch64::*;

use super::scalar::f16_at;
use super::{ActBlock, Isa, Kernels};

/// The NEON kernels (NEON is mandatory on aarch64).
pub fn kernels() -> Option<Kernels> {
    std::arch::is_aarch64_feature_detected!("neon").then_some(Kernels {
        isa: Isa::Neon,
        rows: [
            |w, x, out| each_row(dot_q4_0, w, x, out),
            |w, x, out| each_row(dot_q4_1, w, x, out),
            |w, x, out| each_row(dot_q8_0, w, x, out),
        ],
        tiles: None,
    })
}

/// One single-row dot per activation row (the weights are widened again for each).
fn each_row(dot: fn(&[u8], &[ActBlock]) -> f32, w: &[u8], x: &[ActBlock], out: &mut [f32]) {
    let kb = x.len() / out.len();
    for (o, xr) in out.iter_mut().zip(x.chunks_exact(kb)) {
        *o = dot(w, xr);
    }
}

/// Σ w·a over 32 signed bytes, exact.
#[inline(always)]
unsafe fn block_sum(w0: int8x16_t, w1: int8x16_t, a: &[i8; 32]) -> i32 {
    // SAFETY: `a` has 32 readable bytes; NEON is enabled (checked by `kernels`).
    unsafe {
        let a0 = vld1q_s8(a.as_ptr());
        let a1 = vld1q_s8(a.as_ptr().add(16));
        let p0 = vmull_s8(vget_low_s8(w0), vget_low_s8(a0));
        let p1 = vmull_high_s8(w0, a0);
        let p2 = vmull_s8(vget_low_s8(w1), vget_low_s8(a1));
        let p3 = vmull_high_s8(w1, a1);
        let s = vaddq_s32(
            vaddq_s32(vpaddlq_s16(p0), vpaddlq_s16(p1)),
            vaddq_s32(vpaddlq_s16(p2), vpaddlq_s16(p3)),
        );
        vaddvq_s32(s)
    }
}

/// The low and high nibbles of 16 bytes, as elements 0..16 and 16..32.
#[inline(always)]
unsafe fn nibbles(p: *const u8) -> (int8x16_t, int8x16_t) {
    // SAFETY: `p` points to 16 readable bytes.
    unsafe {
        let qs = vld1q_u8(p);
        let lo = vandq_u8(qs, vdupq_n_u8(0x0F));
        let hi = vshrq_n_u8(qs, 4);
        (vreinterpretq_s8_u8(lo), vreinterpretq_s8_u8(hi))
    }
}

fn dot_q4_0(w: &[u8], x: &[ActBlock]) -> f32 {
    let mut acc = 0f32;
    for (b, a) in w.chunks_exact(18).zip(x) {
        let d = f16_at(b);
        // SAFETY: `b` has 18 bytes: d, then 16 bytes of nibbles.
        let sum = unsafe {
            let (lo, hi) = nibbles(b.as_ptr().add(2));
            block_sum(lo, hi, &a.qs)
        };
        acc += d * a.d * sum as f32 + (-8.0 * d) * a.s;
    }
    acc
}

fn dot_q4_1(w: &[u8], x: &[ActBlock]) -> f32 {
    let mut acc = 0f32;
    for (b, a) in w.chunks_exact(20).zip(x) {
        let (d, m) = (f16_at(b), f16_at(&b[2..]));
        // SAFETY: `b` has 20 bytes: d, m, then 16 bytes of nibbles.
        let sum = unsafe {
            let (lo, hi) = nibbles(b.as_ptr().add(4));
            block_sum(lo, hi, &a.qs)
        };
        acc += d * a.d * sum as f32 + m * a.s;
    }
    acc
}

fn dot_q8_0(w: &[u8], x: &[ActBlock]) -> f32 {
    let mut acc = 0f32;
    for (b, a) in w.chunks_exact(34).zip(x) {
        // SAFETY: `b` has 34 bytes: d, then 32 signed bytes.
        let sum = unsafe {
            let p = b.as_ptr().add(2) as *const i8;
            block_sum(vld1q_s8(p), vld1q_s8(p.add(16)), &a.qs)
        };
        acc += f16_at(b) * a.d * sum as f32;
    }
    acc
}
