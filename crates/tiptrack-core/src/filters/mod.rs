//! Filters: KF (Joseph form), EKF, UKF (scaled sigma points), IMM.
//!
//! Every update returns an [`Update`] with what the fusion center and the diagnostics need.

mod ekf;
mod imm;
mod kf;
mod small_cholesky;
mod ukf;

pub use ekf::ExtendedKalmanFilter;
pub use imm::{Imm, ModeTransition};
pub use kf::{joseph_update, joseph_update_position, KalmanFilter};
pub use ukf::{SigmaPoints, UnscentedKalmanFilter};

use crate::error::FilterError;
use crate::{Matrix, Vector};
use small_cholesky::SmallCholesky;

/// What one measurement update did: innovation ν, its covariance S, NIS = ν'S⁻¹ν, the Gaussian
/// log-likelihood of ν, the gain K and the (effective) measurement matrix H.
#[derive(Debug, Clone, PartialEq)]
pub struct Update<const N: usize, const M: usize> {
    pub innovation: Vector<M>,
    pub innovation_cov: Matrix<M, M>,
    pub nis: f64,
    pub log_likelihood: f64,
    pub gain: Matrix<N, M>,
    pub h: Matrix<M, N>,
}

/// A Gaussian state estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gaussian<const N: usize> {
    pub x: Vector<N>,
    pub p: Matrix<N, N>,
}

const LN_2PI: f64 = 1.837_877_066_409_345_5;

/// Cholesky of S, ν'S⁻¹ν and ln N(ν; 0, S). Errors (and leaves nothing changed) if S is not PD.
// Inlined into the filter update (left to itself, the compiler's choice varies with unrelated edits).
#[inline]
pub(crate) fn innovation_stats<const M: usize>(nu: &Vector<M>, s: &Matrix<M, M>) -> Result<(SmallCholesky<M>, f64, f64), FilterError> {
    let chol = SmallCholesky::new(s).ok_or(FilterError::InnovationNotPositiveDefinite { min_diag: s.diagonal().min() })?;
    let nis = chol.solve_lower(nu).norm_squared();
    let ll = -0.5 * (nis + chol.ln_det() + M as f64 * LN_2PI);
    Ok((chol, nis, ll))
}

/// Checks a covariance the user hands in: finite, symmetric (to 1e-9 of the largest entry),
/// positive definite (every Cholesky pivot > 0). One pass over the fixed-size array with no
/// temporaries: it runs on every arrival at the fusion center.
pub fn check_covariance<const M: usize>(what: &'static str, r: &Matrix<M, M>) -> Result<(), FilterError> {
    check_finite_matrix(what, r)?;
    let (mut scale, mut asym) = (f64::MIN_POSITIVE, 0.0f64);
    for i in 0..M {
        scale = scale.max(r[(i, i)].abs());
        for j in (i + 1)..M {
            scale = scale.max(r[(i, j)].abs()).max(r[(j, i)].abs());
            asym = asym.max((r[(i, j)] - r[(j, i)]).abs());
        }
    }
    if asym > 1e-9 * scale {
        return Err(FilterError::NotSymmetric { what, asym });
    }
    let mut l = [[0.0f64; M]; M];
    for j in 0..M {
        let mut d = r[(j, j)];
        for k in 0..j {
            d -= l[j][k] * l[j][k];
        }
        if !(d > 0.0) {
            return Err(FilterError::NotPositiveDefinite { what });
        }
        let d = d.sqrt();
        l[j][j] = d;
        for i in (j + 1)..M {
            let mut v = r[(i, j)];
            for k in 0..j {
                v -= l[i][k] * l[j][k];
            }
            l[i][j] = v / d;
        }
    }
    Ok(())
}

/// First non-finite entry, as an error naming it.
pub fn check_finite(what: &'static str, v: &[f64]) -> Result<(), FilterError> {
    if all_finite(v) {
        return Ok(());
    }
    match v.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(FilterError::NonFinite { what, index, value: v[index] }),
        None => Ok(()),
    }
}

/// First non-finite entry of a matrix, named by row and column.
pub fn check_finite_matrix<const R: usize, const C: usize>(what: &'static str, m: &Matrix<R, C>) -> Result<(), FilterError> {
    if all_finite(m.as_slice()) {
        return Ok(());
    }
    for row in 0..R {
        for col in 0..C {
            let value = m[(row, col)];
            if !value.is_finite() {
                return Err(FilterError::NonFiniteEntry { what, row, col, value });
            }
        }
    }
    Ok(())
}

/// Whether every entry is finite, in one pass with no early exit (it vectorizes; the checks run on
/// every arrival at the fusion center, and only a failure needs the entry named).
fn all_finite(v: &[f64]) -> bool {
    v.iter().fold(true, |ok, x| ok & x.is_finite())
}

/// (A + A')/2, to remove rounding asymmetry.
#[inline]
pub(crate) fn symmetrize<const N: usize>(p: &mut Matrix<N, N>) {
    for i in 0..N {
        for j in (i + 1)..N {
            let m = 0.5 * (p[(i, j)] + p[(j, i)]);
            p[(i, j)] = m;
            p[(j, i)] = m;
        }
    }
}
