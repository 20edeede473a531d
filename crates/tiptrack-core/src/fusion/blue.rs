//! The BLUE of m tracks on N×N blocks, in the reference-difference form (the patent's M, N;
//! fusion-math.md §1.1). With a reference track r, the others o_a and d_a = x_{o_a} − x_r,
//! M = Cov(d) (M_ab = Σ_ab − Σ_ar − Σ_rb + Σ_rr) and N = Cov(d, e_r) (N_a = Σ_ar − Σ_rr):
//!
//!   x_f = x_r − N'M⁻¹d,  P_f = Σ_rr − N'M⁻¹N,  L_{o_a} = −(M⁻¹N)_a',  L_r = I − Σ L_{o_a}.
//!
//! The same optimum as P_f = (e'Σ⁻¹e)⁻¹ on m − 1 block rows instead of m and with no inverse of
//! the information (about a third of the flops). [M N; N' Σ_rr] = T Σ T' with T invertible and P_f
//! its Schur complement, so Σ is positive definite exactly when M and P_f are: both are factored.
//! With M = LL' and Y = L⁻¹N: P_f = Σ_rr − Y'Y and x_f = x_r − Y'(L⁻¹d). Y' is what is kept: it comes
//! from right solves (Y'L' = N'), which run along columns, and Y'Y is the sum of its columns' outer products.

use super::blocks::{chol_lower, solve_lower_right, solve_lower_vec, sub_mul_tr, sub_outer_self, sub_tr_mul, tr_solve_lower};
use super::error::FusionError;
use crate::filters::Gaussian;
use crate::{Matrix, Vector};
use std::sync::OnceLock;

/// Relative diagonal loading used when the joint covariance is singular (see `BlueSolver::fuse`).
pub const REGULARISATION: f64 = 1e-8;

/// One fusion's factors.
#[derive(Debug, Clone, Default)]
struct Factors<const N: usize> {
    /// Σ_ii, diagonally loaded when regularising.
    diag: Vec<Matrix<N, N>>,
    reference: usize,
    /// The other tracks o_a, in order.
    others: Vec<usize>,
    /// Σ_{o_a r}.
    cross: Vec<Matrix<N, N>>,
    /// M's lower blocks (row-major (m−1)², only a ≥ b used), overwritten by its block Cholesky factor L.
    l: Vec<Matrix<N, N>>,
    /// Y' (Y = L⁻¹N), block a.
    yt: Vec<Matrix<N, N>>,
    /// v = L⁻¹d, block a.
    v: Vec<Vector<N>>,
    regularised: bool,
}

impl<const N: usize> Factors<N> {
    /// M = LL' by blocks: L_bb = chol(M_bb − Σ_c<b L_bc L_bc'), L_ab = (M_ab − Σ_c<b L_ac L_bc') L_bb'⁻¹.
    /// `false` if a pivot block is not positive definite (M not PD).
    fn factor(&mut self) -> bool {
        let k = self.others.len();
        let l = &mut self.l;
        for b in 0..k {
            let mut s = l[b * k + b];
            for c in 0..b {
                sub_mul_tr(&mut s, &l[b * k + c], &l[b * k + c]);
            }
            let Some(lbb) = chol_lower(&s) else { return false };
            l[b * k + b] = lbb;
            for a in (b + 1)..k {
                let mut r = l[a * k + b];
                for c in 0..b {
                    sub_mul_tr(&mut r, &l[a * k + c], &l[b * k + c]);
                }
                l[a * k + b] = solve_lower_right(&lbb, &r);
            }
        }
        true
    }

    /// M and N from the (loaded) Σ, M factored, Y' (Y = L⁻¹N) and P_f = Σ_rr − Y'Y; `None` if M or
    /// P_f is not positive definite.
    fn solve(&mut self, block: &impl Fn(usize, usize) -> Matrix<N, N>) -> Option<Matrix<N, N>> {
        let (k, r) = (self.others.len(), self.reference);
        let srr = self.diag[r];
        for a in 0..k {
            let o = self.others[a];
            self.cross[a] = if o < r { block(o, r) } else { block(r, o).transpose() };
        }
        for a in 0..k {
            for b in 0..=a {
                let (oa, ob) = (self.others[a], self.others[b]);
                let s = if a == b { self.diag[oa] } else { block(ob, oa).transpose() };
                self.l[a * k + b] = s - self.cross[a] - self.cross[b].transpose() + srr;
            }
        }
        if !self.factor() {
            return None;
        }
        let mut p = srr;
        for a in 0..k {
            // Y_a' L_aa' = N_a' − Σ_b<a Y_b' L_ab'.
            let mut nt = (self.cross[a] - srr).transpose();
            for b in 0..a {
                sub_mul_tr(&mut nt, &self.yt[b], &self.l[a * k + b]);
            }
            self.yt[a] = solve_lower_right(&self.l[a * k + a], &nt);
            sub_outer_self(&mut p, &self.yt[a]);
        }
        let p = 0.5 * (p + p.transpose());
        chol_lower(&p).map(|_| p)
    }

    /// x_f = x_r − Y'v with L v = d, block by block.
    fn fused_state(&mut self, x: &impl Fn(usize) -> Vector<N>) -> Vector<N> {
        let k = self.others.len();
        let xr = x(self.reference);
        let mut xf = xr;
        for a in 0..k {
            let mut d = x(self.others[a]) - xr;
            for b in 0..a {
                d -= self.l[a * k + b] * self.v[b];
            }
            self.v[a] = solve_lower_vec(&self.l[a * k + a], &d);
            xf -= self.yt[a] * self.v[a];
        }
        xf
    }

    /// M⁻¹N = L'⁻¹Y from the last block up; L_{o_a} = −(M⁻¹N)_a', L_r = I − Σ L_{o_a}.
    fn gains(&self) -> Vec<Matrix<N, N>> {
        let k = self.others.len();
        let l = &self.l;
        let mut z: Vec<Matrix<N, N>> = self.yt.iter().map(|yt| yt.transpose()).collect();
        for a in (0..k).rev() {
            let mut w = z[a];
            for b in (a + 1)..k {
                sub_tr_mul(&mut w, &l[b * k + a], &z[b]);
            }
            z[a] = tr_solve_lower(&l[a * k + a], &w);
        }
        let mut gains = vec![Matrix::<N, N>::identity(); k + 1];
        for (a, &o) in self.others.iter().enumerate() {
            gains[o] = -z[a].transpose();
            gains[self.reference] += z[a].transpose();
        }
        gains
    }
}

/// BLUE fusion with reusable work space: no dense matrix, no allocation after the first call of
/// a given size.
#[derive(Debug, Clone, Default)]
pub struct BlueSolver<const N: usize> {
    /// The fusion being computed; swapped with `last` when it succeeds.
    work: Factors<N>,
    last: Factors<N>,
    /// Made from `last` when first asked for: the fused track needs only vector solves, and
    /// most callers never look at the gains.
    gains: OnceLock<Vec<Matrix<N, N>>>,
}

impl<const N: usize> BlueSolver<N> {
    pub fn new() -> Self {
        Self::default()
    }

    /// Fuses m tracks `x(i)` whose joint covariance has blocks `block(i, j)` (asked for i ≤ j only).
    pub fn fuse(
        &mut self,
        m: usize,
        block: impl Fn(usize, usize) -> Matrix<N, N>,
        x: impl Fn(usize) -> Vector<N>,
    ) -> Result<Gaussian<N>, FusionError> {
        if m == 0 {
            return Err(FusionError::DimensionMismatch { what: "number of tracks to fuse", expected: 1, got: 0 });
        }
        let (k, f) = (m - 1, &mut self.work);
        f.diag.clear();
        f.diag.extend((0..m).map(|i| block(i, i)));
        // The most precise track as reference: P_f = Σ_rr − N'M⁻¹N then cancels least.
        f.reference = (0..m).min_by(|&a, &b| f.diag[a].trace().total_cmp(&f.diag[b].trace())).expect("m ≥ 1");
        f.others.clear();
        f.others.extend((0..m).filter(|&i| i != f.reference));
        f.cross.resize_with(k, Matrix::<N, N>::zeros);
        f.l.resize_with(k * k, Matrix::<N, N>::zeros);
        f.yt.resize_with(k, Matrix::<N, N>::zeros);
        f.v.resize_with(k, Vector::<N>::zeros);
        // Σ is exactly singular while two tracks still share a pure-prior part (e.g. both velocities
        // are the common start-up prior): then a relative 1e-8 is added to its diagonal, which changes
        // the fusion only along those shared directions and by O(1e-8). Not PD beyond that: error.
        f.regularised = false;
        let p = match f.solve(&block) {
            Some(p) => p,
            None => {
                f.regularised = true;
                for d in &mut f.diag {
                    for i in 0..N {
                        d[(i, i)] *= 1.0 + REGULARISATION;
                    }
                }
                f.solve(&block).ok_or(FusionError::NotPositiveDefinite { what: "joint covariance of the local tracks" })?
            }
        };
        let xf = f.fused_state(&x);
        std::mem::swap(&mut self.work, &mut self.last);
        self.gains = OnceLock::new();
        Ok(Gaussian { x: xf, p })
    }

    /// Whether the last successful `fuse` needed the diagonal loading (singular Σ).
    pub fn regularised(&self) -> bool {
        self.last.regularised
    }

    /// The gains L_i of the last successful `fuse` (Σ L_i = I); none before the first.
    pub fn gains(&self) -> &[Matrix<N, N>] {
        if self.last.diag.is_empty() {
            return &[];
        }
        self.gains.get_or_init(|| self.last.gains())
    }
}
