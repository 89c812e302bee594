//! Portable reference kernels: the definition the SIMD kernels are tested against, and the
//! fallback on CPUs without AVX2 or NEON.
//!
//! Per block the integer sum Σ q_w · q_x is exact; the block's contribution is
//! `d_w · d_x · Σ q_w q_x + m_w · s_x`, where Q4_0 has `m_w = −8 · d_w` and Q8_0 has none.

use super::{ActBlock, BLOCK, WeightType};

/// Reads the little-endian f16 at `b[0..2]`.
#[inline(always)]
pub fn f16_at(b: &[u8]) -> f32 {
    half::f16::from_le_bytes([b[0], b[1]]).to_f32()
}

/// Σ over the block of nibble-quantized weights times activations: element j of the block
/// is the low nibble of `qs[j]` for j < 16 and the high nibble of `qs[j − 16]` otherwise.
#[inline(always)]
fn nibble_dot(qs: &[u8], a: &[i8; BLOCK]) -> i32 {
    let mut sum = 0i32;
    for j in 0..BLOCK / 2 {
        sum += (qs[j] & 0x0F) as i32 * a[j] as i32 + (qs[j] >> 4) as i32 * a[j + 16] as i32;
    }
    sum
}

pub fn dot_q4_0(w: &[u8], x: &[ActBlock]) -> f32 {
    let mut acc = 0f32;
    for (b, a) in w.chunks_exact(18).zip(x) {
        let d = f16_at(b);
        acc += d * a.d * nibble_dot(&b[2..18], &a.qs) as f32 + (-8.0 * d) * a.s;
    }
    acc
}

pub fn dot_q4_1(w: &[u8], x: &[ActBlock]) -> f32 {
    let mut acc = 0f32;
    for (b, a) in w.chunks_exact(20).zip(x) {
        let (d, m) = (f16_at(b), f16_at(&b[2..]));
        acc += d * a.d * nibble_dot(&b[4..20], &a.qs) as f32 + m * a.s;
    }
    acc
}

pub fn dot_q8_0(w: &[u8], x: &[ActBlock]) -> f32 {
    let mut acc = 0f32;
    for (b, a) in w.chunks_exact(34).zip(x) {
        let mut sum = 0i32;
        for (&q, &v) in b[2..34].iter().zip(&a.qs) {
            sum += q as i8 as i32 * v as i32;
        }
        acc += f16_at(b) * a.d * sum as f32;
    }
    acc
}

pub fn dequantize_q4_0(row: &[u8], out: &mut [f32]) {
    for (b, o) in row.chunks_exact(18).zip(out.chunks_exact_mut(BLOCK)) {
        let d = f16_at(b);
        for j in 0..BLOCK / 2 {
            o[j] = d * ((b[2 + j] & 0x0F) as f32 - 8.0);
            o[j + 16] = d * ((b[2 + j] >> 4) as f32 - 8.0);
        }
    }
}

pub fn dequantize_q4_1(row: &[u8], out: &mut [f32]) {
    for (b, o) in row.chunks_exact(20).zip(out.chunks_exact_mut(BLOCK)) {
        let (d, m) = (f16_at(b), f16_at(&b[2..]));
        for j in 0..BLOCK / 2 {
            o[j] = d * (b[4 + j] & 0x0F) as f32 + m;
            o[j + 16] = d * (b[4 + j] >> 4) as f32 + m;
        }
    }
}

pub fn dequantize_q8_0(row: &[u8], out: &mut [f32]) {
    for (b, o) in row.chunks_exact(34).zip(out.chunks_exact_mut(BLOCK)) {
        let d = f16_at(b);
        for (v, &q) in o.iter_mut().zip(&b[2..34]) {
            *v = d * q as i8 as f32;
        }
    }
}

/// One weight row against `out.len()` activation rows stored one after another: one
/// single-row dot per row (`TY` is a [`WeightType`] as `u8`).
pub fn rows<const TY: u8>(w: &[u8], x: &[ActBlock], out: &mut [f32]) {
    let dot = match TY {
        t if t == WeightType::Q4_0 as u8 => dot_q4_0,
        t if t == WeightType::Q4_1 as u8 => dot_q4_1,
        _ => dot_q8_0,
    };
    let kb = x.len() / out.len();
    for (o, xr) in out.iter_mut().zip(x.chunks_exact(kb)) {
        *o = dot(w, xr);
    }
}
