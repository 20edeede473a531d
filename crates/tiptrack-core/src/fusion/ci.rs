//! Fusion when the cross-covariances are unknown or ignored (fusion-math.md §3): covariance
//! intersection (Julier & Uhlmann, ACC 1997), P⁻¹ = Σ ω_i P_i⁻¹, x = P Σ ω_i P_i⁻¹ x_i, Σ ω_i = 1,
//! with ω minimising tr or det of P's position block (default: a state [position; velocity; …]
//! mixes mm² with (mm/s)², so a whole-state trace lets the velocity variances choose ω for the
//! position) or of the whole P (`FullTrace`, `FullDeterminant`); and the naive "independent" fusion (ω_i = 1), which is
//! overconfident for tracks that share process noise and is kept only for comparison.

use super::error::FusionError;
use crate::filters::Gaussian;
use crate::{Matrix, Vector};
use nalgebra::Cholesky;

/// What covariance intersection minimises. The position block is the first `min(3, N)`
/// coordinates of the state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CiCriterion {
    /// tr of the fused covariance's position block (mm²).
    Trace,
    /// det of the fused covariance's position block.
    Determinant,
    /// tr of the whole fused covariance (mixes units across the state's derivatives).
    FullTrace,
    /// det of the whole fused covariance.
    FullDeterminant,
}

impl CiCriterion {
    /// (how many leading coordinates the cost reads, determinant?).
    fn block<const N: usize>(self) -> (usize, bool) {
        match self {
            CiCriterion::Trace => (N.min(3), false),
            CiCriterion::Determinant => (N.min(3), true),
            CiCriterion::FullTrace => (N, false),
            CiCriterion::FullDeterminant => (N, true),
        }
    }
}

/// The leading k×k block of a fixed-size matrix.
fn lead<const N: usize>(m: &Matrix<N, N>, k: usize) -> nalgebra::DMatrix<f64> {
    nalgebra::DMatrix::from_fn(k, k, |i, j| m[(i, j)])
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

/// The cost of ω: tr or ln det of the leading k×k block of P = (Σ ω_i I_i)⁻¹; both convex in ω
/// (the block of the inverse is the inverse of a Schur complement, which is concave in ω).
/// +∞ where Σ ω_i I_i is not PD.
fn cost<const N: usize>(info: &[(Matrix<N, N>, Vector<N>)], omega: &[f64], criterion: CiCriterion) -> f64 {
    let mut i_sum = Matrix::<N, N>::zeros();
    for ((i, _), &w) in info.iter().zip(omega) {
        i_sum += i * w;
    }
    let Some(c) = Cholesky::new(i_sum) else { return f64::INFINITY };
    let (k, det) = criterion.block::<N>();
    if k == N && det {
        return -2.0 * c.l().diagonal().iter().map(|d| d.ln()).sum::<f64>();
    }
    let p = c.inverse();
    if !det {
        return (0..k).map(|i| p[(i, i)]).sum();
    }
    nalgebra::Cholesky::new(lead(&p, k)).map_or(f64::INFINITY, |b| 2.0 * b.l().diagonal().iter().map(|d| d.ln()).sum::<f64>())
}

/// Improved fast CI weights (Franken & Hüpper, FUSION 2005), with I = Σ I_i:
/// ω_i = (|I| − |I − I_i| + |I_i|) / (n|I| + Σ_j (|I_j| − |I − I_j|)). Close to the optimum, so
/// the search below starts there. `None` if a weight comes out non-finite or negative.
fn fast_ci_weights<const N: usize>(info: &[(Matrix<N, N>, Vector<N>)]) -> Option<Vec<f64>> {
    let n = info.len() as f64;
    let total: Matrix<N, N> = info.iter().map(|(i, _)| i).sum();
    let det_total = det_pd(&total);
    let parts: Vec<(f64, f64)> = info.iter().map(|(i, _)| (det_pd(i), det_pd(&(total - i)))).collect();
    let denom = n * det_total + parts.iter().map(|(d, r)| d - r).sum::<f64>();
    let w: Vec<f64> = parts.iter().map(|(d, r)| (det_total - r + d) / denom).collect();
    let ok = w.iter().all(|v| v.is_finite() && *v >= 0.0) && (w.iter().sum::<f64>() - 1.0).abs() < 1e-6;
    ok.then_some(w)
}

/// det A for a symmetric positive semi-definite A (0 where Cholesky fails: A singular).
fn det_pd<const N: usize>(a: &Matrix<N, N>) -> f64 {
    Cholesky::new(*a).map_or(0.0, |c| c.l().diagonal().iter().map(|d| d * d).product())
}

/// Covariance intersection with ω on the simplex minimising `criterion`, found by pairwise
/// coordinate descent started from the fast-CI weights: move weight t between two tracks a, b
/// and minimise the convex cost f(t) on [0, s] by safeguarded Newton steps, with A(t) = Σ ω_i I_i,
/// D = I_a − I_b, P = A⁻¹ (so P' = −P D P, P'' = 2 P D P D P) and [·]_k its leading k×k block
/// (k = 3 for the position, N for the whole state), B = [P]_k, G₁ = [P D P]_k, G₂ = [P D P D P]_k:
///   trace: f = tr B,        f' = −tr G₁,       f'' = 2 tr G₂;
///   det:   f = ln det B,    f' = −tr(B⁻¹G₁),   f'' = 2 tr(B⁻¹G₂) − tr(B⁻¹G₁B⁻¹G₁)
///   (for k = N: f' = −tr(P D), f'' = tr(P D P D)).
pub fn covariance_intersection<const N: usize>(tracks: &[Gaussian<N>], criterion: CiCriterion) -> Result<CiFused<N>, FusionError> {
    let info = information(tracks)?;
    let k = info.len();
    let mut omega = vec![1.0 / k as f64; k];
    let mut best = cost(&info, &omega, criterion);
    if let Some(w) = fast_ci_weights(&info) {
        let f = cost(&info, &w, criterion);
        if f < best {
            best = f;
            omega = w;
        }
    }
    for _sweep in 0..30 {
        let before = best;
        for a in 0..k {
            for b in (a + 1)..k {
                let s = omega[a] + omega[b];
                if s <= 0.0 {
                    continue;
                }
                // A(t) = rest + t I_a + (s − t) I_b = base + t D.
                let mut base = info[b].0 * s;
                for (i, (m, _)) in info.iter().enumerate() {
                    if i != a && i != b {
                        base += m * omega[i];
                    }
                }
                let d = info[a].0 - info[b].0;
                let t = line_minimum(&base, &d, s, omega[a], criterion);
                let mut w = omega.clone();
                w[a] = t;
                w[b] = s - t;
                let f = cost(&info, &w, criterion);
                if f < best {
                    best = f;
                    omega = w;
                }
            }
        }
        if before - best <= 1e-12 * best.abs() {
            break;
        }
    }
    Ok(CiFused { fused: combine(&info, &omega)?, omega })
}

/// argmin over t ∈ [0, s] of the convex f(base + t D), by Newton steps kept inside a bracket
/// that the sign of f' shrinks (bisection when a step leaves it).
fn line_minimum<const N: usize>(base: &Matrix<N, N>, d: &Matrix<N, N>, s: f64, t0: f64, criterion: CiCriterion) -> f64 {
    let (k, det) = criterion.block::<N>();
    let derivs = |t: f64| -> Option<(f64, f64)> {
        let p = Cholesky::new(base + d * t)?.inverse();
        let pd = p * d;
        if det && k == N {
            return Some((-pd.trace(), (pd * pd).trace()));
        }
        let pdp = pd * p;
        let pdpdp = pdp * d * p;
        if !det {
            return Some(((0..k).map(|i| -pdp[(i, i)]).sum(), (0..k).map(|i| 2.0 * pdpdp[(i, i)]).sum()));
        }
        let b_inv = nalgebra::Cholesky::new(lead(&p, k))?.inverse();
        let (g1, g2) = (lead(&pdp, k), lead(&pdpdp, k));
        let bg1 = &b_inv * g1;
        Some((-bg1.trace(), 2.0 * (&b_inv * g2).trace() - (&bg1 * &bg1).trace()))
    };
    let (mut lo, mut hi) = (0.0, s);
    match (derivs(lo), derivs(hi)) {
        (Some((g0, _)), _) if g0 >= 0.0 => return 0.0,
        (_, Some((g1, _))) if g1 <= 0.0 => return s,
        _ => {}
    }
    let mut t = t0.clamp(0.0, s);
    for _ in 0..60 {
        let Some((g, h)) = derivs(t) else {
            // Outside the PD region: only possible at an end with a zero weight; step inwards.
            t = 0.5 * (lo + hi);
            continue;
        };
        if g > 0.0 {
            hi = t;
        } else {
            lo = t;
        }
        let newton = if h > 0.0 { t - g / h } else { f64::NAN };
        let next = if newton > lo && newton < hi { newton } else { 0.5 * (lo + hi) };
        if (next - t).abs() <= 1e-12 * s || hi - lo <= 1e-12 * s {
            return next;
        }
        t = next;
    }
    t
}
