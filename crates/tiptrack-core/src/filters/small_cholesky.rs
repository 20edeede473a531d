//! Cholesky factor S = LL' of a small fixed-size SPD matrix (the innovation covariance), with the
//! solves a filter update needs, on plain arrays: for M = 3 every loop unrolls, where nalgebra's
//! generic factor and triangular solves cost about twice as many instructions per update.

use crate::{Matrix, Vector};

/// Lower factor L of S = LL' (`l[i][j]`, i ≥ j; the rest is zero) and the reciprocals of its
/// diagonal (the solves multiply by them: M divisions per factor, not M per solved column).
#[derive(Debug, Clone, Copy)]
pub(crate) struct SmallCholesky<const M: usize> {
    l: [[f64; M]; M],
    inv: [f64; M],
}

impl<const M: usize> SmallCholesky<M> {
    /// L_jj = √(S_jj − Σ_k<j L_jk²), L_ij = (S_ij − Σ_k<j L_ik L_jk) / L_jj (S's lower triangle is
    /// read). `None` if a pivot is not positive (S not positive definite).
    pub fn new(s: &Matrix<M, M>) -> Option<Self> {
        let mut l = [[0.0f64; M]; M];
        let mut inv = [0.0f64; M];
        for j in 0..M {
            let mut d = s[(j, j)];
            for k in 0..j {
                d -= l[j][k] * l[j][k];
            }
            if !(d > 0.0) {
                return None;
            }
            let d = d.sqrt();
            l[j][j] = d;
            inv[j] = 1.0 / d;
            for i in (j + 1)..M {
                let mut v = s[(i, j)];
                for k in 0..j {
                    v -= l[i][k] * l[j][k];
                }
                l[i][j] = v * inv[j];
            }
        }
        Some(Self { l, inv })
    }

    /// y with L y = b.
    pub fn solve_lower(&self, b: &Vector<M>) -> Vector<M> {
        let mut y = *b;
        for i in 0..M {
            for k in 0..i {
                y[i] -= self.l[i][k] * y[k];
            }
            y[i] *= self.inv[i];
        }
        y
    }

    /// X with S X = B (L y = b, then L' x = y, per column of B).
    // Inlined into the filter update (left to itself, the compiler's choice varies with unrelated edits).
    #[inline]
    pub fn solve<const C: usize>(&self, b: &Matrix<M, C>) -> Matrix<M, C> {
        let mut x = *b;
        for col in x.data.0.iter_mut() {
            self.solve_in_place(col);
        }
        x
    }

    /// X with X S = B, i.e. S X' = B' (S symmetric): each row of B solved as in [`Self::solve`],
    /// all rows at once (column by column of B, so the loops over its rows vectorize). The gain
    /// K = P H' S⁻¹ of a filter update, without the two transposes.
    #[inline(always)]
    pub fn solve_rows<const R: usize>(&self, b: &Matrix<R, M>) -> Matrix<R, M> {
        let (l, inv) = (&self.l, &self.inv);
        let mut x = b.data.0;
        for i in 0..M {
            for k in 0..i {
                let (lik, xk) = (l[i][k], x[k]);
                for (v, u) in x[i].iter_mut().zip(xk) {
                    *v -= lik * u;
                }
            }
            x[i] = x[i].map(|v| v * inv[i]);
        }
        for i in (0..M).rev() {
            for k in (i + 1)..M {
                let (lki, xk) = (l[k][i], x[k]);
                for (v, u) in x[i].iter_mut().zip(xk) {
                    *v -= lki * u;
                }
            }
            x[i] = x[i].map(|v| v * inv[i]);
        }
        Matrix::<R, M>::from_data(nalgebra::ArrayStorage(x))
    }

    /// y ← S⁻¹ y: forward (L z = y), then back (L' y = z) substitution.
    #[inline(always)]
    fn solve_in_place(&self, y: &mut [f64; M]) {
        let (l, inv) = (&self.l, &self.inv);
        for i in 0..M {
            for k in 0..i {
                y[i] -= l[i][k] * y[k];
            }
            y[i] *= inv[i];
        }
        for i in (0..M).rev() {
            for k in (i + 1)..M {
                y[i] -= l[k][i] * y[k];
            }
            y[i] *= inv[i];
        }
    }

    /// ln det S = 2 Σ ln L_ii, with one logarithm of the product when it is a normal number.
    pub fn ln_det(&self) -> f64 {
        let prod: f64 = (0..M).map(|i| self.l[i][i]).product();
        if prod.is_normal() {
            2.0 * prod.ln()
        } else {
            // Over- or underflow of the product (pivots far from 1): one logarithm per pivot.
            2.0 * (0..M).map(|i| self.l[i][i].ln()).sum::<f64>()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equals_nalgebra() {
        let s = Matrix::<3, 3>::new(0.5, 0.1, 0.02, 0.1, 0.4, 0.05, 0.02, 0.05, 0.3);
        let c = SmallCholesky::new(&s).unwrap();
        let n = nalgebra::Cholesky::new(s).unwrap();
        let b = Matrix::<3, 6>::from_fn(|i, j| (i * 6 + j) as f64 - 7.5);
        assert!((c.solve(&b) - n.solve(&b)).abs().max() < 1e-13);
        let bt = b.transpose();
        assert!((c.solve_rows(&bt) - c.solve(&b).transpose()).abs().max() < 1e-15 * b.abs().max());
        let v = Vector::<3>::new(1.0, -2.0, 0.5);
        assert!((c.solve_lower(&v) - n.l().solve_lower_triangular(&v).unwrap()).abs().max() < 1e-14);
        assert!((c.ln_det() - s.determinant().ln()).abs() < 1e-14);
        let tiny = s * 1e-210;
        assert!((SmallCholesky::new(&tiny).unwrap().ln_det() - (s.determinant().ln() + 3.0 * (1e-210f64).ln())).abs() < 1e-10);
        assert!(SmallCholesky::new(&(-s)).is_none());
    }
}
