//! Fusion when the cross-covariances are unknown or ignored (fusion-math.md §3): covariance
//! intersection (Julier & Uhlmann, ACC 1997), P⁻¹ = Σ ω_i P_i⁻¹, x = P Σ ω_i P_i⁻¹ x_i, Σ ω_i = 1,
//! with ω minimising tr P or det P; and the naive "independent" fusion (ω_i = 1), which is
//! overconfident for tracks that share process noise and is kept only for comparison.

use super::error::FusionError;
use crate::filters::Gaussian;
use crate::{Matrix, Vector};
use nalgebra::Cholesky;

/// What covariance intersection minimises.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CiCriterion {
    Trace,
    Determinant,
}

/// Result of covariance intersection: the fused estimate and the weights ω.
#[derive(Debug, Clone, PartialEq)]
pub struct CiFused<const N: usize> {
    pub fused: Gaussian<N>,
    pub omega: Vec<f64>,
}

fn information<const N: usize>(tracks: &[Gaussian<N>]) -> Result<Vec<(Matrix<N, N>, Vector<N>)>, FusionError> {
    if tracks.is_empty() {
        return Err(FusionError::DimensionMismatch { what: "number of tracks to fuse", expected: 1, got: 0 });
    }
    tracks
        .iter()
        .map(|t| {
            let c = Cholesky::new(t.p).ok_or(FusionError::NotPositiveDefinite { what: "track covariance" })?;
            let i = c.inverse();
            Ok((i, i * t.x))
        })
        .collect()
}

/// Information-weighted combination Σ ω_i (I_i, y_i) → (x, P).
fn combine<const N: usize>(info: &[(Matrix<N, N>, Vector<N>)], omega: &[f64]) -> Result<Gaussian<N>, FusionError> {
    let mut i_sum = Matrix::<N, N>::zeros();
    let mut y_sum = Vector::<N>::zeros();
    for ((i, y), &w) in info.iter().zip(omega) {
        i_sum += i * w;
        y_sum += y * w;
    }
    let c = Cholesky::new(0.5 * (i_sum + i_sum.transpose())).ok_or(FusionError::NotPositiveDefinite { what: "fused information" })?;
    let p = c.inverse();
    Ok(Gaussian { x: c.solve(&y_sum), p: 0.5 * (p + p.transpose()) })
}

/// Naive fusion that treats the tracks as independent: P⁻¹ = Σ P_i⁻¹, x = P Σ P_i⁻¹ x_i.
pub fn independent<const N: usize>(tracks: &[Gaussian<N>]) -> Result<Gaussian<N>, FusionError> {
    let info = information(tracks)?;
    combine(&info, &vec![1.0; info.len()])
}

/// The cost of ω: tr P or ln det P = −ln det Σ ω_i I_i (both convex in ω). +∞ where Σ ω_i I_i is not PD.
fn cost<const N: usize>(info: &[(Matrix<N, N>, Vector<N>)], omega: &[f64], criterion: CiCriterion) -> f64 {
    let mut i_sum = Matrix::<N, N>::zeros();
    for ((i, _), &w) in info.iter().zip(omega) {
        i_sum += i * w;
    }
    let Some(c) = Cholesky::new(i_sum) else { return f64::INFINITY };
    match criterion {
        CiCriterion::Trace => c.inverse().trace(),
        CiCriterion::Determinant => -2.0 * c.l().diagonal().iter().map(|d| d.ln()).sum::<f64>(),
    }
}

/// Covariance intersection with ω on the simplex minimising `criterion`, found by pairwise
/// coordinate descent (move weight between two tracks, golden-section search on that line).
/// The cost is convex, so this converges to the optimum.
pub fn covariance_intersection<const N: usize>(tracks: &[Gaussian<N>], criterion: CiCriterion) -> Result<CiFused<N>, FusionError> {
    let info = information(tracks)?;
    let k = info.len();
    let mut omega = vec![1.0 / k as f64; k];
    let mut best = cost(&info, &omega, criterion);
    const INV_PHI: f64 = 0.618_033_988_749_894_8;
    for _sweep in 0..50 {
        let before = best;
        for a in 0..k {
            for b in (a + 1)..k {
                let s = omega[a] + omega[b];
                let at = |t: f64, w: &mut Vec<f64>| {
                    w[a] = t;
                    w[b] = s - t;
                    cost(&info, w, criterion)
                };
                let mut w = omega.clone();
                let (mut lo, mut hi) = (0.0, s);
                let mut c1 = hi - INV_PHI * (hi - lo);
                let mut c2 = lo + INV_PHI * (hi - lo);
                let (mut f1, mut f2) = (at(c1, &mut w), at(c2, &mut w));
                for _ in 0..60 {
                    if f1 < f2 {
                        hi = c2;
                        c2 = c1;
                        f2 = f1;
                        c1 = hi - INV_PHI * (hi - lo);
                        f1 = at(c1, &mut w);
                    } else {
                        lo = c1;
                        c1 = c2;
                        f1 = f2;
                        c2 = lo + INV_PHI * (hi - lo);
                        f2 = at(c2, &mut w);
                    }
                    if hi - lo < 1e-10 * s.max(1e-300) {
                        break;
                    }
                }
                // The ends are candidates too (the optimum is often ω_i = 0 for a poor track).
                for t in [0.5 * (lo + hi), 0.0, s] {
                    let f = at(t, &mut w);
                    if f < best {
                        best = f;
                        omega[a] = t;
                        omega[b] = s - t;
                    }
                }
            }
        }
        if before - best <= 1e-12 * best.abs() {
            break;
        }
    }
    Ok(CiFused { fused: combine(&info, &omega)?, omega })
}
