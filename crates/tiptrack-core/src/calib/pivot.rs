//! Pivot calibration: the tip offset of a tracked tool, rotated about a fixed point.
//!
//! Each pose `ToolToTracker_i = [R_i t_i]` maps the tip offset p_t (tool frame) to the pivot
//! point p_p (tracker frame): R_i p_t + t_i = p_p. Three estimators (Yaniv, SPIE 9415 2015):
//! the algebraic one-step least squares, a sphere fit to the tool origins, and RANSAC around
//! the first. Conventions match `sksurgerycalibration.algorithms.pivot.pivot_calibration`.

use super::{check_poses, mean_rotation, principal_rotation_spread, rigid, rotation_log, rotation_of, translation_of};
use super::{CalibError, SplitMix64};
use nalgebra::{Matrix3, Matrix4, Matrix6, Vector3, Vector4, Vector6};


/// Which pivot estimator to run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PivotMethod {
    /// Algebraic one step: linear least squares on [R_i −I][p_t; p_p] = −t_i.
    LeastSquares,
    /// Geometric sphere fit to the tool origins t_i (centre = pivot, radius = |p_t|), started
    /// from the algebraic sphere fit; p_t is then the mean of R_i'(p_p − t_i).
    SphereFit,
    /// RANSAC over minimal 3-pose samples of the least-squares model, then least squares on
    /// the largest consensus set.
    Ransac {
        iterations: usize,
        /// Inlier if |R_i p_t + t_i − p_p| < threshold, mm.
        threshold_mm: f64,
        /// Fewest inliers accepted, as a fraction of the poses.
        min_inlier_fraction: f64,
        seed: u64,
    },
}

impl PivotMethod {
    /// RANSAC with 200 samples, a 2 mm inlier threshold and at least half the poses as inliers.
    pub const RANSAC_DEFAULT: PivotMethod =
        PivotMethod::Ransac { iterations: 200, threshold_mm: 2.0, min_inlier_fraction: 0.5, seed: 0x7177 };
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PivotOptions {
    pub method: PivotMethod,
    /// Least rotation spread about each of two axes (peak to peak, degrees).
    pub min_rotation_deg: f64,
}

impl Default for PivotOptions {
    fn default() -> Self {
        Self { method: PivotMethod::LeastSquares, min_rotation_deg: 15.0 }
    }
}

/// Result of a pivot calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct PivotResult {
    /// Tip in the tool frame, mm (the translation of `StylusTipToStylus`).
    pub tip_offset: Vector3<f64>,
    /// Pivot point in the tracker frame, mm.
    pub pivot_point: Vector3<f64>,
    /// RMS 3-D tip scatter √(mean |R_i p_t + t_i − p_p|²) over the poses used, mm (as PLUS / Slicer).
    pub rms_mm: f64,
    /// Per-coordinate RMS √(Σ|r_i|² / 3n), mm: scikit-surgery's AOS `residual_error` (= rms_mm / √3).
    pub rms_component_mm: f64,
    /// Covariance of `tip_offset`, mm²: σ̂² (A'A)⁻¹ with σ̂² = Σ|r_i|² / (3n − 6) for least squares
    /// and RANSAC; propagated through the fit for the sphere fit. Both assume independent
    /// residuals; consecutive poses of a real pivot are not (the tip settles in its divot, the
    /// hand moves smoothly), so with a significant lag-1 correlation ρ of the residuals (above
    /// 2/√n) it is inflated by (1 + ρ)/(1 − ρ), the variance factor of an AR(1) mean.
    pub tip_offset_cov: Matrix3<f64>,
    /// Covariance of `pivot_point`, mm², from the same.
    pub pivot_point_cov: Matrix3<f64>,
    /// Indices of the poses used (all of them except with RANSAC).
    pub inliers: Vec<usize>,
    /// Peak-to-peak rotation spread about the first two principal axes, degrees.
    pub rotation_spread_deg: (f64, f64),
    /// Lag-1 correlation of consecutive residual vectors, and the factor the covariances carry for it.
    pub residual_lag1: f64,
    pub correlation_inflation: f64,
}

impl PivotResult {
    /// `StylusTipToStylus`: identity rotation, tip offset translation.
    pub fn tip_to_tool(&self) -> Matrix4<f64> {
        rigid(&Matrix3::identity(), &self.tip_offset)
    }
}

/// Pivot calibration of `tool_to_tracker` poses (Yaniv, SPIE 9415 2015).
///
/// Fails with [`CalibError::PivotTooLittleRotation`] / [`CalibError::PivotSingleAxis`] if the tool
/// was not rocked by at least `min_rotation_deg` about two axes: with rotation about one axis only
/// the tip offset along that axis is unobservable.
pub fn pivot_calibration(tool_to_tracker: &[Matrix4<f64>], opts: &PivotOptions) -> Result<PivotResult, CalibError> {
    const WHAT: &str = "pivot";
    if opts.min_rotation_deg.is_nan() || opts.min_rotation_deg < 0.0 {
        return Err(CalibError::BadParameter {
            name: "min_rotation_deg",
            value: opts.min_rotation_deg,
            why: "must be ≥ 0",
        });
    }
    if tool_to_tracker.len() < 3 {
        return Err(CalibError::TooFew { what: WHAT, items: "poses", need: 3, got: tool_to_tracker.len() });
    }
    check_poses(WHAT, "tool_to_tracker", tool_to_tracker)?;
    let all: Vec<usize> = (0..tool_to_tracker.len()).collect();
    let spread = check_rotation_spread(tool_to_tracker, &all, opts.min_rotation_deg)?;

    let (tip, pivot, inliers) = match opts.method {
        PivotMethod::LeastSquares => {
            let (tip, pivot) = solve_least_squares(tool_to_tracker, &all).ok_or(CalibError::PivotSingleAxis {
                second_deg: spread.1,
                need_deg: opts.min_rotation_deg,
            })?;
            (tip, pivot, all)
        }
        PivotMethod::SphereFit => {
            let (tip, pivot, cov_tip, cov_pivot) = solve_sphere_fit(tool_to_tracker);
            let mut r = summarise(tool_to_tracker, tip, pivot, all, spread);
            r.tip_offset_cov = cov_tip * r.correlation_inflation;
            r.pivot_point_cov = cov_pivot * r.correlation_inflation;
            return Ok(r);
        }
        PivotMethod::Ransac { iterations, threshold_mm, min_inlier_fraction, seed } => {
            if iterations == 0 {
                return Err(CalibError::BadParameter { name: "iterations", value: 0.0, why: "must be ≥ 1" });
            }
            if threshold_mm.is_nan() || threshold_mm <= 0.0 {
                return Err(CalibError::BadParameter { name: "threshold_mm", value: threshold_mm, why: "must be > 0" });
            }
            if !(0.0..=1.0).contains(&min_inlier_fraction) {
                return Err(CalibError::BadParameter {
                    name: "min_inlier_fraction",
                    value: min_inlier_fraction,
                    why: "must be in [0, 1]",
                });
            }
            let inliers = ransac_inliers(tool_to_tracker, iterations, threshold_mm, min_inlier_fraction, seed)?;
            // The consensus set must itself be rocked enough, or its refit is as degenerate as a bad input.
            check_rotation_spread(tool_to_tracker, &inliers, opts.min_rotation_deg)?;
            let (tip, pivot) = solve_least_squares(tool_to_tracker, &inliers)
                .ok_or(CalibError::PivotSingleAxis { second_deg: spread.1, need_deg: opts.min_rotation_deg })?;
            (tip, pivot, inliers)
        }
    };
    Ok(summarise(tool_to_tracker, tip, pivot, inliers, spread))
}

/// Peak-to-peak spread of the rotations about the chordal mean, checked against `need_deg`.
fn check_rotation_spread(poses: &[Matrix4<f64>], idx: &[usize], need_deg: f64) -> Result<(f64, f64), CalibError> {
    let rs: Vec<Matrix3<f64>> = idx.iter().map(|&i| rotation_of(&poses[i])).collect();
    let mean = mean_rotation(&rs);
    let ws: Vec<Vector3<f64>> = rs.iter().map(|r| rotation_log(&(mean.transpose() * r))).collect();
    let (first, second) = principal_rotation_spread(&ws);
    if first < need_deg {
        return Err(CalibError::PivotTooLittleRotation { spread_deg: first, need_deg });
    }
    if second < need_deg {
        return Err(CalibError::PivotSingleAxis { second_deg: second, need_deg });
    }
    Ok((first, second))
}

/// Normal equations of [R_i −I] x = −t_i over the poses in `idx`:
/// A'A = [n I, −ΣR_i'; −ΣR_i, n I], A'b = [−ΣR_i't_i; Σt_i].
fn normal_equations(poses: &[Matrix4<f64>], idx: &[usize]) -> (Matrix6<f64>, Vector6<f64>) {
    let (mut sum_r, mut sum_rt_t, mut sum_t) = (Matrix3::zeros(), Vector3::zeros(), Vector3::zeros());
    for &i in idx {
        let (r, t) = (rotation_of(&poses[i]), translation_of(&poses[i]));
        sum_r += r;
        sum_rt_t += r.transpose() * t;
        sum_t += t;
    }
    let n = idx.len() as f64;
    let mut ata = Matrix6::identity() * n;
    ata.fixed_view_mut::<3, 3>(0, 3).copy_from(&-sum_r.transpose());
    ata.fixed_view_mut::<3, 3>(3, 0).copy_from(&-sum_r);
    let mut atb = Vector6::zeros();
    atb.fixed_rows_mut::<3>(0).copy_from(&-sum_rt_t);
    atb.fixed_rows_mut::<3>(3).copy_from(&sum_t);
    (ata, atb)
}

/// Algebraic one-step solution; `None` if A'A is singular (rotation about one axis only).
pub(crate) fn solve_least_squares(poses: &[Matrix4<f64>], idx: &[usize]) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let (ata, atb) = normal_equations(poses, idx);
    let x = ata.cholesky()?.solve(&atb);
    Some((x.fixed_rows::<3>(0).into_owned(), x.fixed_rows::<3>(3).into_owned()))
}

/// Sphere fit: algebraic |u|² = 2c'u + k on centred origins u_i (Pratt-style linearisation,
/// centred for conditioning), then Gauss–Newton on the geometric residual r_i = |t_i − c| − ρ;
/// p_t = mean R_i'(c − t_i). Returns the covariances of p_t and c by first-order propagation of
/// isotropic noise on the t_i, σ̂² = Σ r_i² / (n − 4): a sphere fit to a small cap is much less
/// precise than the one-step solution, and its stated uncertainty must say so.
fn solve_sphere_fit(poses: &[Matrix4<f64>]) -> (Vector3<f64>, Vector3<f64>, Matrix3<f64>, Matrix3<f64>) {
    let ts: Vec<Vector3<f64>> = poses.iter().map(translation_of).collect();
    let n = ts.len();
    let m = ts.iter().sum::<Vector3<f64>>() / n as f64;
    let (mut ata, mut atb) = (Matrix4::<f64>::zeros(), Vector4::zeros());
    for t in &ts {
        let u = t - m;
        let a = Vector4::new(2.0 * u.x, 2.0 * u.y, 2.0 * u.z, 1.0);
        ata += a * a.transpose();
        atb += a * u.norm_squared();
    }
    // The rotation-spread check has passed, so the origins span a cap and A'A is invertible;
    // fall back to the centroid only to stay total.
    let sol = ata.cholesky().map(|c| c.solve(&atb)).unwrap_or_else(Vector4::zeros);
    let mut c = Vector3::new(sol.x, sol.y, sol.z);
    let mut rho = (sol.w + c.norm_squared()).max(0.0).sqrt();
    c += m;
    // ∂r_i/∂c = −u_i', ∂r_i/∂ρ = −1, with u_i the unit vector from c to t_i.
    let jacobian = |c: &Vector3<f64>, t: &Vector3<f64>| {
        let u = (t - c) / (t - c).norm().max(1e-12);
        (Vector4::new(-u.x, -u.y, -u.z, -1.0), u)
    };
    let mut jtj = Matrix4::<f64>::zeros();
    for _ in 0..50 {
        let mut jtr = Vector4::zeros();
        jtj = Matrix4::zeros();
        for t in &ts {
            let (j, _) = jacobian(&c, t);
            jtj += j * j.transpose();
            jtr += j * ((t - c).norm() - rho);
        }
        let Some(step) = jtj.cholesky().map(|ch| ch.solve(&-jtr)) else { break };
        c += Vector3::new(step.x, step.y, step.z);
        rho += step.w;
        if step.norm() < 1e-10 * (1.0 + rho) {
            break;
        }
    }
    let rot: Vec<Matrix3<f64>> = poses.iter().map(rotation_of).collect();
    let tip = rot.iter().zip(&ts).map(|(r, t)| r.transpose() * (c - t)).sum::<Vector3<f64>>() / n as f64;

    // δθ = −(J'J)⁻¹ Σ J_i' u_i' ε_i, and δp_t = M δc − (1/n) Σ R_i' ε_i with M = mean R_i'.
    let jtj_inv = jtj.try_inverse().unwrap_or_else(|| Matrix4::from_element(f64::INFINITY));
    let mean_rt = rot.iter().map(|r| r.transpose()).sum::<Matrix3<f64>>() / n as f64;
    let sigma2 = ts.iter().map(|t| ((t - c).norm() - rho).powi(2)).sum::<f64>() / (n.max(5) - 4) as f64;
    let (mut cov_tip, mut cov_c) = (Matrix3::zeros(), Matrix3::zeros());
    for (r, t) in rot.iter().zip(&ts) {
        let (j, u) = jacobian(&c, t);
        let g: Matrix3<f64> = -(jtj_inv * j * u.transpose()).fixed_rows::<3>(0).into_owned();
        let l = mean_rt * g - r.transpose() / n as f64;
        cov_c += g * g.transpose();
        cov_tip += l * l.transpose();
    }
    (tip, c, cov_tip * sigma2, cov_c * sigma2)
}

/// Indices of the largest consensus set over `iterations` random 3-pose samples.
fn ransac_inliers(
    poses: &[Matrix4<f64>],
    iterations: usize,
    threshold_mm: f64,
    min_fraction: f64,
    seed: u64,
) -> Result<Vec<usize>, CalibError> {
    let n = poses.len();
    let mut rng = SplitMix64::new(seed);
    let mut best: Vec<usize> = Vec::new();
    let mut best_sse = f64::INFINITY;
    for _ in 0..iterations {
        let a = rng.below(n);
        let b = (a + 1 + rng.below(n - 1)) % n;
        let mut c = rng.below(n);
        while c == a || c == b {
            c = rng.below(n);
        }
        let Some((tip, pivot)) = solve_least_squares(poses, &[a, b, c]) else { continue };
        let mut inl = Vec::new();
        let mut sse = 0.0;
        for (i, p) in poses.iter().enumerate() {
            let e = (rotation_of(p) * tip + translation_of(p) - pivot).norm();
            if e < threshold_mm {
                inl.push(i);
                sse += e * e;
            }
        }
        // More inliers wins; ties go to the tighter set.
        if inl.len() > best.len() || (inl.len() == best.len() && sse < best_sse) {
            best = inl;
            best_sse = sse;
        }
    }
    let need = ((min_fraction * n as f64).ceil() as usize).max(3);
    if best.len() < need {
        return Err(CalibError::RansacNoConsensus { inliers: best.len(), n, need, threshold_mm });
    }
    Ok(best)
}

/// Residuals and the LS covariance σ̂²(A'A)⁻¹ at (p_t, p_p), whichever estimator produced them.
fn summarise(
    poses: &[Matrix4<f64>],
    tip: Vector3<f64>,
    pivot: Vector3<f64>,
    inliers: Vec<usize>,
    spread: (f64, f64),
) -> PivotResult {
    let n = inliers.len();
    let ssr: f64 = inliers
        .iter()
        .map(|&i| (rotation_of(&poses[i]) * tip + translation_of(&poses[i]) - pivot).norm_squared())
        .sum();
    let (ata, _) = normal_equations(poses, &inliers);
    // 3n equations, 6 unknowns; with n = 2 there is no residual degree of freedom left (n ≥ 3 here).
    let sigma2 = ssr / (3 * n - 6).max(1) as f64;
    let residual = |i: usize| rotation_of(&poses[i]) * tip + translation_of(&poses[i]) - pivot;
    let lag1: f64 = inliers.windows(2).map(|w| residual(w[0]).dot(&residual(w[1]))).sum::<f64>() / ssr.max(f64::MIN_POSITIVE);
    // Only a correlation the data show (white residuals give |ρ̂| ≲ 2/√n): no inflation by chance.
    let rho = lag1.clamp(0.0, 0.95);
    let inflation = if rho > 2.0 / (n as f64).sqrt() { (1.0 + rho) / (1.0 - rho) } else { 1.0 };
    let cov = ata.try_inverse().map(|inv| inv * sigma2 * inflation).unwrap_or_else(|| Matrix6::from_element(f64::INFINITY));
    PivotResult {
        tip_offset: tip,
        pivot_point: pivot,
        rms_mm: (ssr / n as f64).sqrt(),
        rms_component_mm: (ssr / (3 * n) as f64).sqrt(),
        tip_offset_cov: cov.fixed_view::<3, 3>(0, 0).into_owned(),
        pivot_point_cov: cov.fixed_view::<3, 3>(3, 3).into_owned(),
        inliers,
        rotation_spread_deg: spread,
        residual_lag1: lag1,
        correlation_inflation: inflation,
    }
}
