//! Vector quantization against the procedure-book C (K units of dimension d): the
//! nearest-unit search that turns a slot's chunks into codes, and the exponential-moving-
//! average update of C used in training instead of a gradient (with re-seeding of units no
//! chunk has chosen for a while).

/// Index of the unit of `book` (rows of `d`) nearest to `x` in Euclidean distance (the
/// first of equals).
pub fn nearest(book: &[f32], d: usize, x: &[f32]) -> usize {
    let mut best = (0, f32::INFINITY);
    for (j, c) in book.chunks_exact(d).enumerate() {
        let dist: f32 = c.iter().zip(x).map(|(a, b)| (a - b) * (a - b)).sum();
        if dist < best.1 {
            best = (j, dist);
        }
    }
    best.0
}

/// Quantizes `m` (rows of D = q·d) chunk by chunk: `codes` gets one unit index per chunk
/// and `r` the chosen units, laid out like `m`.
pub fn quantize(book: &[f32], d: usize, m: &[f32], codes: &mut [u8], r: &mut [f32]) {
    for ((x, code), out) in m
        .chunks_exact(d)
        .zip(codes.iter_mut())
        .zip(r.chunks_exact_mut(d))
    {
        let j = nearest(book, d, x);
        *code = j as u8;
        out.copy_from_slice(&book[j * d..(j + 1) * d]);
    }
}

/// The EMA state of a procedure-book: the running count of chunks assigned to each unit
/// and the running sum of those chunks (van den Oord et al., 2017, App. A.1).
#[derive(Debug, Clone)]
pub struct Ema {
    pub decay: f32,
    /// N_j, the smoothed assignment count of unit j.
    pub counts: Vec<f32>,
    /// m_j, the smoothed sum of the chunks assigned to unit j (K × d).
    pub sums: Vec<f32>,
    /// Units whose count falls below this are re-seeded from a chunk of the batch.
    pub dead_below: f32,
}

impl Ema {
    /// Starts the EMA at the book's current units, each counted once.
    pub fn new(book: &[f32], d: usize, decay: f32, dead_below: f32) -> Self {
        Self {
            decay,
            counts: vec![1.0; book.len().checked_div(d).unwrap_or(0)],
            sums: book.to_vec(),
            dead_below,
        }
    }

    /// One update from a batch of chunks (`chunks`, rows of d) and their codes:
    /// N_j ← γN_j + (1−γ)n_j, m_j ← γm_j + (1−γ)Σ_{code=j} z, C_j = m_j / N_j. A unit
    /// whose N_j drops under `dead_below` is reset to the chunk `pick(j)` of the batch
    /// (N_j = 1, m_j = that chunk). Returns how many units were re-seeded.
    pub fn update(
        &mut self,
        book: &mut [f32],
        d: usize,
        chunks: &[f32],
        codes: &[u8],
        pick: &mut dyn FnMut(usize) -> usize,
    ) -> usize {
        let (g, k) = (self.decay, self.counts.len());
        let mut n = vec![0.0f32; k];
        let mut s = vec![0.0f32; k * d];
        for (z, &c) in chunks.chunks_exact(d).zip(codes) {
            let c = c as usize;
            n[c] += 1.0;
            for (a, b) in s[c * d..(c + 1) * d].iter_mut().zip(z) {
                *a += b;
            }
        }
        let batch = codes.len();
        let mut reseeded = 0;
        for j in 0..k {
            self.counts[j] = g * self.counts[j] + (1.0 - g) * n[j];
            let (sums, unit) = (
                &mut self.sums[j * d..(j + 1) * d],
                &mut book[j * d..(j + 1) * d],
            );
            for (m, v) in sums.iter_mut().zip(&s[j * d..(j + 1) * d]) {
                *m = g * *m + (1.0 - g) * v;
            }
            if self.counts[j] < self.dead_below && batch > 0 {
                let i = pick(j) % batch;
                sums.copy_from_slice(&chunks[i * d..(i + 1) * d]);
                self.counts[j] = 1.0;
                reseeded += 1;
            }
            for (u, m) in unit.iter_mut().zip(sums.iter()) {
                *u = m / self.counts[j];
            }
        }
        reseeded
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_unit_is_chosen() {
        let book = [0.0, 0.0, 1.0, 1.0, -2.0, 3.0];
        assert_eq!(nearest(&book, 2, &[0.1, -0.1]), 0);
        assert_eq!(nearest(&book, 2, &[0.9, 1.2]), 1);
        assert_eq!(nearest(&book, 2, &[-1.0, 2.0]), 2);
        // Ties go to the first unit.
        assert_eq!(nearest(&book, 2, &[0.5, 0.5]), 0);
        // Brute force on a random book agrees.
        let mut x = 1u32;
        let mut rnd = || {
            x = x.wrapping_mul(1664525).wrapping_add(1013904223);
            (x >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        let book: Vec<f32> = (0..64 * 4).map(|_| rnd()).collect();
        for _ in 0..50 {
            let q: Vec<f32> = (0..4).map(|_| rnd()).collect();
            let dist = |j: usize| -> f32 { (0..4).map(|i| (book[j * 4 + i] - q[i]).powi(2)).sum() };
            let j = nearest(&book, 4, &q);
            assert!((0..64).all(|o| dist(j) <= dist(o)));
        }
    }

    #[test]
    fn quantize_copies_the_units() {
        let book = [0.0, 0.0, 1.0, 1.0];
        let m = [0.9, 0.8, 0.1, 0.0];
        let (mut codes, mut r) = ([9u8; 2], [7.0; 4]);
        quantize(&book, 2, &m, &mut codes, &mut r);
        assert_eq!(codes, [1, 0]);
        assert_eq!(r, [1.0, 1.0, 0.0, 0.0]);
    }

    #[test]
    fn ema_arithmetic() {
        // Two units of d = 1; decay 0.5.
        let mut book = vec![0.0, 10.0];
        let mut ema = Ema::new(&book, 1, 0.5, 0.1);
        // Chunks 2 and 4 go to unit 0, none to unit 1.
        let n = ema.update(&mut book, 1, &[2.0, 4.0], &[0, 0], &mut |_| 0);
        assert_eq!(n, 0);
        // N0 = 0.5·1 + 0.5·2 = 1.5; m0 = 0.5·0 + 0.5·6 = 3; C0 = 2.
        assert_eq!(ema.counts, vec![1.5, 0.5]);
        assert_eq!(book[0], 2.0);
        // N1 = 0.5; m1 = 5; C1 = 10.
        assert_eq!(book[1], 10.0);
        // Unit 1 keeps losing weight: 0.25, 0.125, then 0.0625 < 0.1 is re-seeded.
        ema.update(&mut book, 1, &[2.0], &[0], &mut |_| 0);
        ema.update(&mut book, 1, &[2.0], &[0], &mut |_| 0);
        let n = ema.update(&mut book, 1, &[3.0, 7.0], &[0, 0], &mut |_| 1);
        assert_eq!(n, 1);
        assert_eq!(book[1], 7.0);
        assert_eq!(ema.counts[1], 1.0);
    }
}
