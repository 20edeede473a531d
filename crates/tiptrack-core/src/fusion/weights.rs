//! Optimal track-to-track fusion weights (fusion-math.md §1.1): the BLUE / generalized Millman form
//! P_f = (e'Σ⁻¹e)⁻¹, [L_1 … L_m] = P_f e'Σ⁻¹, and the patent's M_ij, N_i, M_n form, which agrees.

use super::error::FusionError;
use crate::filters::Gaussian;
use crate::{Matrix, Vector};
use nalgebra::{Cholesky, DMatrix};

pub use super::blue::{BlueSolver, REGULARISATION};

/// Joint error covariance of m tracks, as m×m blocks P_ij = E[e_i e_j'] (row-major).
#[derive(Debug, Clone, PartialEq)]
pub struct BlockCov<const N: usize> {
    m: usize,
    blocks: Vec<Matrix<N, N>>,
}

impl<const N: usize> BlockCov<N> {
    /// `blocks` row-major, `m²` of them.
    pub fn new(m: usize, blocks: Vec<Matrix<N, N>>) -> Result<Self, FusionError> {
        if blocks.len() != m * m {
            return Err(FusionError::DimensionMismatch { what: "joint covariance blocks (m²)", expected: m * m, got: blocks.len() });
        }
        Ok(Self { m, blocks })
    }

    pub fn from_fn(m: usize, f: impl Fn(usize, usize) -> Matrix<N, N>) -> Self {
        Self { m, blocks: (0..m * m).map(|k| f(k / m, k % m)).collect() }
    }

    /// From a dense mN × mN matrix.
    pub fn from_dense(d: &DMatrix<f64>) -> Result<Self, FusionError> {
        if d.nrows() % N != 0 || d.nrows() != d.ncols() {
            return Err(FusionError::DimensionMismatch { what: "dense joint covariance rows (multiple of N, square)", expected: N, got: d.nrows() });
        }
        let m = d.nrows() / N;
        Ok(Self::from_fn(m, |i, j| d.fixed_view::<N, N>(i * N, j * N).into_owned()))
    }

    pub fn tracks(&self) -> usize {
        self.m
    }

    pub fn block(&self, i: usize, j: usize) -> Matrix<N, N> {
        self.blocks[i * self.m + j]
    }

    pub fn to_dense(&self) -> DMatrix<f64> {
        let mut d = DMatrix::zeros(self.m * N, self.m * N);
        for i in 0..self.m {
            for j in 0..self.m {
                d.fixed_view_mut::<N, N>(i * N, j * N).copy_from(&self.block(i, j));
            }
        }
        d
    }
}

/// BLUE of tracks `xs` with joint covariance `cov`: the fused estimate and the gains L_i.
pub fn blue<const N: usize>(xs: &[Vector<N>], cov: &BlockCov<N>) -> Result<(Gaussian<N>, Vec<Matrix<N, N>>), FusionError> {
    if xs.len() != cov.tracks() {
        return Err(FusionError::DimensionMismatch { what: "tracks vs joint covariance", expected: cov.tracks(), got: xs.len() });
    }
    let mut s = BlueSolver::new();
    let g = s.fuse(xs.len(), |i, j| cov.block(i, j), |i| xs[i])?;
    Ok((g, s.gains().to_vec()))
}

/// The patent's form (Eq. 5), with the last track N as reference:
/// M_ij = P_ij − P_iN − P_Nj + P_NN,  N_i = P_iN − P_NN,  M_n = P_NN  (i, j < N).
#[derive(Debug, Clone, PartialEq)]
pub struct PatentTerms<const N: usize> {
    /// [M_ij], (m−1)N square.
    pub m: DMatrix<f64>,
    /// [N_1; …; N_{m−1}], (m−1)N × N.
    pub n: DMatrix<f64>,
    pub m_n: Matrix<N, N>,
}

impl<const N: usize> PatentTerms<N> {
    pub fn from_cov(cov: &BlockCov<N>) -> Result<Self, FusionError> {
        let k = cov.tracks();
        if k == 0 {
            return Err(FusionError::DimensionMismatch { what: "number of tracks", expected: 1, got: 0 });
        }
        let last = k - 1;
        let p_nn = cov.block(last, last);
        let mut m = DMatrix::zeros(last * N, last * N);
        let mut n = DMatrix::zeros(last * N, N);
        for i in 0..last {
            for j in 0..last {
                let mij = cov.block(i, j) - cov.block(i, last) - cov.block(last, j) + p_nn;
                m.fixed_view_mut::<N, N>(i * N, j * N).copy_from(&mij);
            }
            n.fixed_view_mut::<N, N>(i * N, 0).copy_from(&(cov.block(i, last) - p_nn));
        }
        Ok(Self { m, n, m_n: p_nn })
    }

    pub fn m_ij(&self, i: usize, j: usize) -> Matrix<N, N> {
        self.m.fixed_view::<N, N>(i * N, j * N).into_owned()
    }

    pub fn n_i(&self, i: usize) -> Matrix<N, N> {
        self.n.fixed_view::<N, N>(i * N, 0).into_owned()
    }

    /// Optimal gains [L_1 … L_{m−1}] = −N'M⁻¹, L_m = I − Σ L_i, and P_f = M_n − N'M⁻¹N.
    pub fn optimal(&self) -> Result<(Vec<Matrix<N, N>>, Matrix<N, N>), FusionError> {
        let k = self.m.nrows() / N;
        if k == 0 {
            return Ok((vec![Matrix::<N, N>::identity()], self.m_n));
        }
        let chol = Cholesky::new(self.m.clone()).ok_or(FusionError::NotPositiveDefinite { what: "patent matrix M = [M_ij]" })?;
        let minv_n = chol.solve(&self.n); // M⁻¹N, so L' = −M⁻¹N (M symmetric)
        let mut gains: Vec<Matrix<N, N>> = (0..k).map(|i| -minv_n.fixed_view::<N, N>(i * N, 0).transpose()).collect();
        let sum: Matrix<N, N> = gains.iter().sum();
        gains.push(Matrix::<N, N>::identity() - sum);
        let ntmn = self.n.transpose() * minv_n;
        let p = self.m_n - Matrix::<N, N>::from_fn(|r, c| ntmn[(r, c)]);
        Ok((gains, 0.5 * (p + p.transpose())))
    }

    /// The patent's P_f = Σ_ij L_i M_ij L_j' + Σ_i L_i N_i + Σ_i N_i' L_i' + M_n, for any gains
    /// whose sum is I (only the first m−1 are used; the last is implied).
    pub fn fused_covariance(&self, gains: &[Matrix<N, N>]) -> Result<Matrix<N, N>, FusionError> {
        let k = self.m.nrows() / N;
        if gains.len() != k + 1 {
            return Err(FusionError::DimensionMismatch { what: "gains", expected: k + 1, got: gains.len() });
        }
        let mut p = self.m_n;
        for i in 0..k {
            let ln = gains[i] * self.n_i(i);
            p += ln + ln.transpose();
            for j in 0..k {
                p += gains[i] * self.m_ij(i, j) * gains[j].transpose();
            }
        }
        Ok(p)
    }
}
