//! Optimal track-to-track fusion weights (fusion-math.md §1.1): the BLUE / generalized Millman form
//! P_f = (e'Σ⁻¹e)⁻¹, [L_1 … L_m] = P_f e'Σ⁻¹, and the patent's M_ij, N_i, M_n form, which agrees.

use super::error::FusionError;
use crate::filters::Gaussian;
use crate::{Matrix, Vector};
use nalgebra::{Cholesky, DMatrix};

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

/// BLUE fusion with reusable work space, on N×N blocks (block Cholesky of Σ; no dense matrix,
/// no allocation after the first call of a given size).
#[derive(Debug, Clone)]
pub struct BlueSolver<const N: usize> {
    /// Σ's lower blocks (row-major m×m, only i ≥ j used), overwritten by its block Cholesky factor.
    l: Vec<Matrix<N, N>>,
    /// X = Σ⁻¹e, block i.
    x: Vec<Matrix<N, N>>,
    gains: Vec<Matrix<N, N>>,
    regularised: bool,
}

/// Relative diagonal loading used when the joint covariance is singular (see `BlueSolver::fuse`).
pub const REGULARISATION: f64 = 1e-8;

impl<const N: usize> Default for BlueSolver<N> {
    fn default() -> Self {
        Self { l: Vec::new(), x: Vec::new(), gains: Vec::new(), regularised: false }
    }
}

impl<const N: usize> BlueSolver<N> {
    pub fn new() -> Self {
        Self::default()
    }

    /// Σ = LL' by blocks: L_jj = chol(Σ_jj − Σ_k<j L_jk L_jk'), L_ij = (Σ_ij − Σ_k<j L_ik L_jk') L_jj'⁻¹.
    /// `false` if a pivot block is not positive definite (Σ not PD).
    fn factor(&mut self, m: usize) -> bool {
        let l = &mut self.l;
        for j in 0..m {
            let mut s = l[j * m + j];
            for k in 0..j {
                s -= l[j * m + k] * l[j * m + k].transpose();
            }
            let Some(ljj) = chol_lower(&s) else { return false };
            l[j * m + j] = ljj;
            for i in (j + 1)..m {
                let mut r = l[i * m + j];
                for k in 0..j {
                    r -= l[i * m + k] * l[j * m + k].transpose();
                }
                // L_ij L_jj' = R  ⇔  L_ij' = L_jj⁻¹ R'.
                l[i * m + j] = solve_lower(&ljj, &r.transpose()).transpose();
            }
        }
        true
    }

    /// Fuses m tracks `x(i)` whose joint covariance has blocks `block(i, j)` (asked for i ≤ j only).
    /// Solves Σ X = e (e = [I; …; I]); then P_f = (e'X)⁻¹, L_i = P_f X_i', x_f = Σ L_i x_i.
    pub fn fuse(
        &mut self,
        m: usize,
        block: impl Fn(usize, usize) -> Matrix<N, N>,
        x: impl Fn(usize) -> Vector<N>,
    ) -> Result<Gaussian<N>, FusionError> {
        if m == 0 {
            return Err(FusionError::DimensionMismatch { what: "number of tracks to fuse", expected: 1, got: 0 });
        }
        self.l.resize(m * m, Matrix::<N, N>::zeros());
        self.x.resize(m, Matrix::<N, N>::zeros());
        // Σ is exactly singular while two tracks still share a pure-prior part (e.g. both velocities
        // are the common start-up prior): then a relative 1e-8 is added to its diagonal, which changes
        // the fusion only along those shared directions and by O(1e-8). Not PSD beyond that: error.
        let mut regularise = false;
        loop {
            for j in 0..m {
                for i in j..m {
                    self.l[i * m + j] = block(j, i).transpose();
                }
                if regularise {
                    for r in 0..N {
                        self.l[j * m + j][(r, r)] *= 1.0 + REGULARISATION;
                    }
                }
            }
            if self.factor(m) {
                break;
            }
            if regularise {
                return Err(FusionError::NotPositiveDefinite { what: "joint covariance of the local tracks" });
            }
            regularise = true;
        }
        self.regularised = regularise;
        // L Y = e, then L' X = Y.
        let l = &self.l;
        for i in 0..m {
            let mut r = Matrix::<N, N>::identity();
            for k in 0..i {
                r -= l[i * m + k] * self.x[k];
            }
            self.x[i] = solve_lower(&l[i * m + i], &r);
        }
        for i in (0..m).rev() {
            let mut r = self.x[i];
            for k in (i + 1)..m {
                r -= l[k * m + i].transpose() * self.x[k];
            }
            self.x[i] = tr_solve_lower(&l[i * m + i], &r);
        }

        let info: Matrix<N, N> = self.x.iter().sum();
        let info = 0.5 * (info + info.transpose());
        let c = chol_lower(&info).ok_or(FusionError::NotPositiveDefinite { what: "fused information e'Σ⁻¹e" })?;
        let p = tr_solve_lower(&c, &solve_lower(&c, &Matrix::<N, N>::identity()));
        let p = 0.5 * (p + p.transpose());

        self.gains.clear();
        let mut xf = Vector::<N>::zeros();
        for i in 0..m {
            let l = p * self.x[i].transpose();
            xf += l * x(i);
            self.gains.push(l);
        }
        Ok(Gaussian { x: xf, p })
    }

    /// Whether the last successful `fuse` needed the diagonal loading (singular Σ).
    pub fn regularised(&self) -> bool {
        self.regularised
    }

    /// The gains L_i of the last successful `fuse` (Σ L_i = I).
    pub fn gains(&self) -> &[Matrix<N, N>] {
        &self.gains
    }
}

/// Lower Cholesky factor of a symmetric N×N block (its lower triangle is read), column by column
/// as nalgebra's `Cholesky::new` but with no views or generic dispatch; `None` if a pivot is not
/// positive.
fn chol_lower<const N: usize>(s: &Matrix<N, N>) -> Option<Matrix<N, N>> {
    // Column-major storage: `l[c][r]` is entry (r, c).
    let mut l = s.data.0;
    for j in 0..N {
        for k in 0..j {
            let f = l[k][j];
            let (lk, lj) = (l[k], &mut l[j]);
            for i in j..N {
                lj[i] -= f * lk[i];
            }
        }
        let d = l[j][j];
        if !(d > 0.0) {
            return None;
        }
        let d = d.sqrt();
        l[j][j] = d;
        for i in (j + 1)..N {
            l[j][i] /= d;
        }
        for i in 0..j {
            l[j][i] = 0.0;
        }
    }
    Some(Matrix::<N, N>::from_data(nalgebra::ArrayStorage(l)))
}

/// X with L X = R, L lower triangular (forward substitution, one column of R at a time).
fn solve_lower<const N: usize>(l: &Matrix<N, N>, r: &Matrix<N, N>) -> Matrix<N, N> {
    let l = &l.data.0;
    let mut x = r.data.0;
    for xc in x.iter_mut() {
        for i in 0..N {
            let xi = xc[i] / l[i][i];
            xc[i] = xi;
            for k in (i + 1)..N {
                xc[k] -= xi * l[i][k];
            }
        }
    }
    Matrix::<N, N>::from_data(nalgebra::ArrayStorage(x))
}

/// X with L' X = R, L lower triangular (back substitution).
fn tr_solve_lower<const N: usize>(l: &Matrix<N, N>, r: &Matrix<N, N>) -> Matrix<N, N> {
    let l = &l.data.0;
    let mut x = r.data.0;
    for xc in x.iter_mut() {
        for i in (0..N).rev() {
            let mut v = xc[i];
            for k in (i + 1)..N {
                v -= l[i][k] * xc[k];
            }
            xc[i] = v / l[i][i];
        }
    }
    Matrix::<N, N>::from_data(nalgebra::ArrayStorage(x))
}

/// BLUE of tracks `xs` with joint covariance `cov`: the fused estimate and the gains L_i.
pub fn blue<const N: usize>(xs: &[Vector<N>], cov: &BlockCov<N>) -> Result<(Gaussian<N>, Vec<Matrix<N, N>>), FusionError> {
    if xs.len() != cov.tracks() {
        return Err(FusionError::DimensionMismatch { what: "tracks vs joint covariance", expected: cov.tracks(), got: xs.len() });
    }
    let mut s = BlueSolver::new();
    let g = s.fuse(xs.len(), |i, j| cov.block(i, j), |i| xs[i])?;
    Ok((g, s.gains.clone()))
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
