//! The Gram table of the procedure-book: every dot product between two procedure-units,
//! computed once, so that the cosine of two composite procedures (tuples of unit indices)
//! costs q table look-ups instead of a D-dimensional dot product (DESIGN.md D4).

use super::BankError;

/// G = C Cᵀ for a procedure-book C of K units of dimension d, row-major K×K.
///
/// dot(a, b) = Σ_r G[a_r][b_r] and |a|² = Σ_r G[a_r][a_r] for tuples a, b of unit indices.
#[derive(Debug, Clone)]
pub struct Gram {
    units: usize,
    table: Box<[f32]>,
}

impl Gram {
    /// Builds the table from the book, row-major K×d f32 (one row per procedure-unit).
    /// Products are accumulated in f64 and rounded once, so that G is symmetric to the bit.
    pub fn from_book(book: &[f32], units: usize, unit_dim: usize) -> Result<Self, BankError> {
        if units == 0 || units > super::MAX_UNITS || unit_dim == 0 {
            return Err(BankError::BadShape {
                what: format!("procedure-book of {units} units of dimension {unit_dim}"),
            });
        }
        if book.len() != units * unit_dim {
            return Err(BankError::BadBook {
                what: format!(
                    "{} values for {units} units of dimension {unit_dim} (expected {})",
                    book.len(),
                    units * unit_dim
                ),
            });
        }
        if let Some(i) = book.iter().position(|v| !v.is_finite()) {
            return Err(BankError::BadBook {
                what: format!("value {} of unit {} is not finite", book[i], i / unit_dim),
            });
        }
        let mut table = vec![0f32; units * units].into_boxed_slice();
        for a in 0..units {
            let ra = &book[a * unit_dim..][..unit_dim];
            for b in a..units {
                let rb = &book[b * unit_dim..][..unit_dim];
                let dot: f64 = ra.iter().zip(rb).map(|(x, y)| *x as f64 * *y as f64).sum();
                table[a * units + b] = dot as f32;
                table[b * units + a] = dot as f32;
            }
        }
        Ok(Self { units, table })
    }

    /// K, the number of procedure-units.
    pub fn units(&self) -> usize {
        self.units
    }

    /// Row `a` of G: the dot products of unit `a` with every unit.
    pub(crate) fn row(&self, a: u8) -> &[f32] {
        &self.table[a as usize * self.units..][..self.units]
    }

    /// |u_a|², the squared norm of unit `a`.
    fn square_norm(&self, a: u8) -> f32 {
        self.table[a as usize * (self.units + 1)]
    }

    /// 1/|t| for a tuple of unit indices, or 0 for a zero vector (whose cosine with anything
    /// is then 0, below every threshold, instead of NaN).
    pub fn inverse_norm(&self, tuple: &[u8]) -> f32 {
        let sq: f32 = tuple.iter().map(|&a| self.square_norm(a)).sum();
        if sq > 0.0 { 1.0 / sq.sqrt() } else { 0.0 }
    }

    /// Dot product of two tuples of the same length.
    pub fn dot(&self, a: &[u8], b: &[u8]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(&x, &y)| self.row(x)[y as usize])
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_gives_dot_products_and_norms() {
        // Units: e0 = (1,0), e1 = (0,2), e2 = (3,4).
        let g = Gram::from_book(&[1.0, 0.0, 0.0, 2.0, 3.0, 4.0], 3, 2).unwrap();
        assert_eq!(g.row(2), &[3.0, 8.0, 25.0]);
        assert_eq!(g.square_norm(1), 4.0);
        // (e0;e1) · (e2;e2) = 3 + 8 = 11, norms sqrt(5) and sqrt(50).
        assert_eq!(g.dot(&[0, 1], &[2, 2]), 11.0);
        assert!((g.inverse_norm(&[0, 1]) - 1.0 / 5f32.sqrt()).abs() < 1e-7);
        assert!((g.inverse_norm(&[2, 2]) - 1.0 / 50f32.sqrt()).abs() < 1e-7);
    }

    #[test]
    fn zero_vector_has_cosine_zero() {
        let g = Gram::from_book(&[0.0, 0.0, 1.0, 1.0], 2, 2).unwrap();
        assert_eq!(g.inverse_norm(&[0, 0]), 0.0);
    }

    #[test]
    fn bad_books_are_refused() {
        assert!(matches!(
            Gram::from_book(&[1.0; 5], 3, 2),
            Err(BankError::BadBook { .. })
        ));
        assert!(matches!(
            Gram::from_book(&[1.0, f32::NAN], 1, 2),
            Err(BankError::BadBook { .. })
        ));
        assert!(matches!(
            Gram::from_book(&vec![0.0; 257], 257, 1),
            Err(BankError::BadShape { .. })
        ));
    }
}
