//! OT↔EM hand-eye calibration.
//!
//! A marker on the instrument is seen by the optical tracker (A_i = `MarkerToOptical`), an EM
//! sensor on the same rigid body by the EM tracker (B_i = `SensorToEM`). With
//! X = `EMToOptical` (the T_OPEM the fusion needs) and Y = `SensorToMarker`, every pose pair obeys
//! A_i Y = X B_i. Three solvers:
//! - [`hand_eye_axxb`]: eliminate Y, (A_j A_i⁻¹) X = X (B_j B_i⁻¹), Park & Martin;
//! - [`hand_eye_axyb`]: both unknowns at once, Shah's Kronecker closed form;
//! - [`hand_eye_position_only`]: 5-DoF / 3-DoF coils, X p_i = R_i y + t_i, alternating Horn and
//!   linear least squares;
//! - [`hand_eye_position_only_with_prior`]: the same with a Gaussian prior on y, for motion that
//!   does not determine it (rotation about one axis only, or none): Gauss–Newton, and the
//!   covariance says which directions of y the prior set.
//!
//! Each result states the covariance of what it estimated (handeye_cov.rs).

use super::handeye_cov::{axxb_covariance, axyb_covariance, position_only_covariance, pose_sd};
use super::handeye_sums::{motion, MeanYSums, MotionSums, PoseSums};
use super::register::register_points;
use super::{
    check_len, check_points, check_poses, mean_rotation, nearest_rotation, principal_rotation_spread, rigid,
    rotation_angle_deg, rotation_exp, rotation_log, rotation_of, translation_of, CalibError,
};
use nalgebra::{DMatrix, DVector, Matrix3, Matrix4, Matrix6, SMatrix, SVector, Vector3};

/// Default least rotation of the instrument about each of two axes (peak to peak, degrees).
pub const MIN_HAND_EYE_ROTATION_DEG: f64 = 10.0;

/// Most poses paired with each other in [`hand_eye_axxb`] (pairs grow as n²).
const MAX_PAIRED_POSES: usize = 60;

/// Result of a 6-DoF hand-eye calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct HandEyeResult {
    /// X = `EMToOptical`: maps EM-tracker points into the optical tracker frame.
    pub em_to_optical: Matrix4<f64>,
    /// Y = `SensorToMarker`: the EM sensor's pose in the optical marker frame.
    pub sensor_to_marker: Matrix4<f64>,
    /// RMS over poses of |t(A_i Y) − t(X B_i)|, mm.
    pub rms_translation_mm: f64,
    /// RMS over poses of the angle of (A_i Y)⁻¹ X B_i, degrees.
    pub rms_rotation_deg: f64,
    /// Peak-to-peak rotation of the marker about its first two principal axes, degrees.
    pub rotation_spread_deg: (f64, f64),
    /// Covariance of X̂ over (δθ rad, δt mm) with R̂_X = R_X Exp(δθ) (δθ about the EM frame's axes)
    /// and t̂_X = t_X + δt (optical frame): the residuals propagated through the solver (handeye_cov.rs).
    pub em_to_optical_cov: Matrix6<f64>,
    /// Covariance of Ŷ likewise (δθ about the sensor frame's axes, δt in the marker frame).
    pub sensor_to_marker_cov: Matrix6<f64>,
}

impl HandEyeResult {
    /// 1σ of X's rotation about each axis (δθ), degrees.
    pub fn rotation_sd_deg(&self) -> Vector3<f64> {
        pose_sd(&self.em_to_optical_cov).0
    }
    /// 1σ of X's translation along each optical-frame axis, mm.
    pub fn translation_sd_mm(&self) -> Vector3<f64> {
        pose_sd(&self.em_to_optical_cov).1
    }
}

/// Result of a position-only (3-DoF / 5-DoF coil) hand-eye calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct PositionHandEyeResult {
    /// X = `EMToOptical`.
    pub em_to_optical: Matrix4<f64>,
    /// y: the coil position in the marker frame, mm.
    pub coil_in_marker: Vector3<f64>,
    /// √(mean |X p_i − (R_i y + t_i)|²), mm.
    pub rms_mm: f64,
    pub iterations: usize,
    pub rotation_spread_deg: (f64, f64),
    /// Covariance of X̂ over (δθ rad, δt mm), as [`HandEyeResult::em_to_optical_cov`] (Gauss–Newton).
    pub em_to_optical_cov: Matrix6<f64>,
    /// Covariance of ŷ, mm². The coil's orientation in the marker is not observable at all.
    pub coil_in_marker_cov: Matrix3<f64>,
}

impl PositionHandEyeResult {
    pub fn rotation_sd_deg(&self) -> Vector3<f64> {
        pose_sd(&self.em_to_optical_cov).0
    }
    pub fn translation_sd_mm(&self) -> Vector3<f64> {
        pose_sd(&self.em_to_optical_cov).1
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionHandEyeOptions {
    pub min_rotation_deg: f64,
    pub max_iterations: usize,
    /// Stop when y and t_X move less than this in one alternation, mm.
    pub tolerance_mm: f64,
}

impl Default for PositionHandEyeOptions {
    fn default() -> Self {
        Self { min_rotation_deg: MIN_HAND_EYE_ROTATION_DEG, max_iterations: 500, tolerance_mm: 1e-9 }
    }
}

/// Rotation spread of the marker poses; errors name the missing motion.
fn check_rotation(marker_to_optical: &[Matrix4<f64>], need_deg: f64) -> Result<(f64, f64), CalibError> {
    let rs: Vec<Matrix3<f64>> = marker_to_optical.iter().map(rotation_of).collect();
    let mean = mean_rotation(&rs);
    let ws: Vec<Vector3<f64>> = rs.iter().map(|r| rotation_log(&(mean.transpose() * r))).collect();
    let (first, second) = principal_rotation_spread(&ws);
    if first < need_deg {
        return Err(CalibError::HandEyePureTranslation { max_deg: first, need_deg });
    }
    if second < need_deg {
        return Err(CalibError::HandEyeSingleAxis { second_deg: second, need_deg });
    }
    Ok((first, second))
}

fn check_pose_pairs(
    what: &'static str,
    a: &[Matrix4<f64>],
    b: &[Matrix4<f64>],
    need_deg: f64,
) -> Result<(f64, f64), CalibError> {
    check_len(what, "marker_to_optical", a.len(), "sensor_to_em", b.len())?;
    if a.len() < 3 {
        return Err(CalibError::TooFew { what, items: "pose pairs", need: 3, got: a.len() });
    }
    check_poses(what, "marker_to_optical", a)?;
    check_poses(what, "sensor_to_em", b)?;
    check_rotation(a, need_deg)
}

/// Residuals of A_i Y = X B_i.
fn finish(a: &[Matrix4<f64>], b: &[Matrix4<f64>], x: Matrix4<f64>, y: Matrix4<f64>, spread: (f64, f64)) -> HandEyeResult {
    let (mut st, mut sr) = (0.0, 0.0);
    for (ai, bi) in a.iter().zip(b) {
        let (lhs, rhs) = (ai * y, x * bi);
        st += (translation_of(&lhs) - translation_of(&rhs)).norm_squared();
        sr += rotation_angle_deg(&(rotation_of(&lhs).transpose() * rotation_of(&rhs))).powi(2);
    }
    let n = a.len() as f64;
    HandEyeResult {
        em_to_optical: x,
        sensor_to_marker: y,
        rms_translation_mm: (st / n).sqrt(),
        rms_rotation_deg: (sr / n).sqrt(),
        rotation_spread_deg: spread,
        em_to_optical_cov: Matrix6::zeros(),
        sensor_to_marker_cov: Matrix6::zeros(),
    }
}

/// Hand-eye AX = XB on relative motions A_ij = A_j A_i⁻¹, B_ij = B_j B_i⁻¹, solving for
/// X = `EMToOptical` (Park & Martin, IEEE Trans. Robot. Autom. 10(5) 1994); Y is then the
/// chordal mean of A_i⁻¹ X B_i.
///
/// Rotation: log R_Aij = R_X log R_Bij, solved as a Procrustes problem (reflection-safe form of
/// Park–Martin's (M'M)^(−½)M'). Translation: (R_Aij − I) t_X = R_X t_Bij − t_Aij, least squares.
/// Both are sums over motions (handeye_sums.rs); the covariances come from handeye_cov.rs.
pub fn hand_eye_axxb(
    marker_to_optical: &[Matrix4<f64>],
    sensor_to_em: &[Matrix4<f64>],
    min_rotation_deg: f64,
) -> Result<HandEyeResult, CalibError> {
    let (a, b) = (marker_to_optical, sensor_to_em);
    let spread = check_pose_pairs("hand-eye AX=XB", a, b, min_rotation_deg)?;

    // Evenly spaced subsample; all its pairs, so that big, well-conditioned motions are included.
    let step = a.len().div_ceil(MAX_PAIRED_POSES);
    let idx: Vec<usize> = (0..a.len()).step_by(step).collect();
    let mut sums = MotionSums::default();
    for (k, &i) in idx.iter().enumerate() {
        for &j in &idx[k + 1..] {
            sums.add(&motion((&a[i], &b[i]), (&a[j], &b[j])), 1.0);
        }
    }
    let x = sums.solve().ok_or(CalibError::HandEyeSingleAxis { second_deg: spread.1, need_deg: min_rotation_deg })?;
    let mut ysums = MeanYSums::default();
    for (ai, bi) in a.iter().zip(b) {
        ysums.add(ai, bi, 1.0);
    }
    let y = ysums.solve(&x);
    let mut r = finish(a, b, x, y, spread);
    (r.em_to_optical_cov, r.sensor_to_marker_cov) = axxb_covariance(a, b, &idx, &sums, &ysums, &x, &y);
    Ok(r)
}

/// Hand-eye AX = YB directly on the poses, A_i Y = X B_i (Shah, J. Mechanisms Robotics 5(3) 2013).
///
/// Rotation: vec(R_X) = (R_Bi ⊗ R_Ai) vec(R_Y) for every i, so vec(R_X), vec(R_Y) are the top
/// singular pair of K = Σ R_Bi ⊗ R_Ai; each is then projected onto SO(3).
/// Translation: R_Ai t_Y − t_X = R_X t_Bi − t_Ai, linear least squares (handeye_sums.rs).
pub fn hand_eye_axyb(
    marker_to_optical: &[Matrix4<f64>],
    sensor_to_em: &[Matrix4<f64>],
    min_rotation_deg: f64,
) -> Result<HandEyeResult, CalibError> {
    let (a, b) = (marker_to_optical, sensor_to_em);
    let spread = check_pose_pairs("hand-eye AX=YB", a, b, min_rotation_deg)?;
    let mut sums = PoseSums::default();
    for (ai, bi) in a.iter().zip(b) {
        sums.add(ai, bi, 1.0);
    }
    let (x, y) = sums.solve().ok_or(CalibError::HandEyeSingleAxis { second_deg: spread.1, need_deg: min_rotation_deg })?;
    let mut r = finish(a, b, x, y, spread);
    (r.em_to_optical_cov, r.sensor_to_marker_cov) = axyb_covariance(a, b, &sums, &x, &y);
    Ok(r)
}

/// J'J, J'r and Σ|r|² of the residuals r_i = X p_i − R_i y − t_i at (X, y), J on [δθ_X, δt_X, δy]
/// (the rotation error on the right, R̂_X = R_X Exp(δθ)).
fn prior_normal_equations(a: &[Matrix4<f64>], coil_in_em: &[Vector3<f64>], x: &Matrix4<f64>, y: &Vector3<f64>) -> (SMatrix<f64, 9, 9>, SVector<f64, 9>, f64) {
    let (mut jtj, mut jtr, mut ssr) = (SMatrix::<f64, 9, 9>::zeros(), SVector::<f64, 9>::zeros(), 0.0);
    for (ai, p) in a.iter().zip(coil_in_em) {
        let r = (x * p.push(1.0)).xyz() - rotation_of(ai) * y - translation_of(ai);
        let mut j = SMatrix::<f64, 3, 9>::zeros();
        j.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-rotation_of(x) * p.cross_matrix()));
        j.fixed_view_mut::<3, 3>(0, 3).copy_from(&Matrix3::identity());
        j.fixed_view_mut::<3, 3>(0, 6).copy_from(&-rotation_of(ai));
        jtj += j.transpose() * j;
        jtr += j.transpose() * r;
        ssr += r.norm_squared();
    }
    (jtj, jtr, ssr)
}

/// The linear relaxation R_X p_i + t_X − R_i y = t_i, unknowns [vec R_X, t_X, y] (15), three rows
/// per pose and `extra` zero rows after them (for prior rows).
fn linear_rows(a: &[Matrix4<f64>], coil_in_em: &[Vector3<f64>], extra: usize) -> (DMatrix<f64>, DVector<f64>) {
    let n = a.len();
    let mut lhs = DMatrix::<f64>::zeros(3 * n + extra, 15);
    let mut rhs = DVector::<f64>::zeros(3 * n + extra);
    for (i, (ai, p)) in a.iter().zip(coil_in_em).enumerate() {
        for c in 0..3 {
            // (p' ⊗ I₃) vec(R_X): column block c of vec R_X is multiplied by p_c.
            lhs.view_mut((3 * i, 3 * c), (3, 3)).copy_from(&(Matrix3::identity() * p[c]));
        }
        lhs.view_mut((3 * i, 9), (3, 3)).copy_from(&Matrix3::identity());
        lhs.view_mut((3 * i, 12), (3, 3)).copy_from(&-rotation_of(ai));
        rhs.rows_mut(3 * i, 3).copy_from(&translation_of(ai));
    }
    (lhs, rhs)
}

/// The inputs of a position-only hand-eye: as many poses as coil positions, at least 5 (15
/// unknowns in the linear start, 3 equations per pose), all finite and rigid.
fn check_position_inputs(what: &'static str, a: &[Matrix4<f64>], coil_in_em: &[Vector3<f64>]) -> Result<(), CalibError> {
    check_len(what, "marker_to_optical", a.len(), "coil_in_em", coil_in_em.len())?;
    if a.len() < 5 {
        return Err(CalibError::TooFew { what, items: "poses", need: 5, got: a.len() });
    }
    check_poses(what, "marker_to_optical", a)?;
    check_points(what, "coil_in_em", coil_in_em)
}

/// Hand-eye for a position-only (3-DoF, or 5-DoF used as 3-DoF) coil: X p_i = R_i y + t_i with
/// p_i the coil in the EM frame, (R_i, t_i) = `MarkerToOptical`, X = `EMToOptical`, y the coil in
/// the marker frame (fusion-math §7).
///
/// Started from the linear relaxation [p_i' ⊗ I, I, −R_i][vec R_X; t_X; y] = t_i with R_X
/// projected onto SO(3); then alternates Horn/Arun for X given y and y = mean R_i'(X p_i − t_i)
/// (the exact least squares, as R_i is orthogonal) until both move less than `tolerance_mm`.
pub fn hand_eye_position_only(
    marker_to_optical: &[Matrix4<f64>],
    coil_in_em: &[Vector3<f64>],
    opts: &PositionHandEyeOptions,
) -> Result<PositionHandEyeResult, CalibError> {
    const WHAT: &str = "hand-eye (position-only)";
    let a = marker_to_optical;
    check_position_inputs(WHAT, a, coil_in_em)?;
    let spread = check_rotation(a, opts.min_rotation_deg)?;

    let n = a.len();
    let (lhs, rhs) = linear_rows(a, coil_in_em, 0);
    let sol = lhs.svd(true, true).solve(&rhs, 1e-12).map_err(|_| CalibError::NoConvergence {
        what: WHAT,
        iterations: 0,
        last_step: f64::NAN,
    })?;
    let sol = SVector::<f64, 15>::from_iterator(sol.iter().copied());
    let mut x = rigid(
        &nearest_rotation(&Matrix3::from_column_slice(&sol.as_slice()[0..9])),
        &Vector3::new(sol[9], sol[10], sol[11]),
    );
    let mut y = Vector3::new(sol[12], sol[13], sol[14]);

    let mut last_step = f64::INFINITY;
    for it in 1..=opts.max_iterations {
        // y-step: R_i y = X p_i − t_i for all i.
        let y_new = a
            .iter()
            .zip(coil_in_em)
            .map(|(ai, p)| rotation_of(ai).transpose() * ((x * p.push(1.0)).xyz() - translation_of(ai)))
            .sum::<Vector3<f64>>()
            / n as f64;
        // X-step: Horn/Arun with fixed = R_i y + t_i (optical), moving = p_i (EM).
        let fixed: Vec<Vector3<f64>> = a.iter().map(|ai| rotation_of(ai) * y_new + translation_of(ai)).collect();
        let reg = register_points(&fixed, coil_in_em, false)?;
        let x_new = reg.matrix();
        last_step = (y_new - y).norm().max((translation_of(&x_new) - translation_of(&x)).norm());
        x = x_new;
        y = y_new;
        if last_step < opts.tolerance_mm {
            let (em_to_optical_cov, coil_in_marker_cov) = position_only_covariance(a, coil_in_em, &x, &y);
            return Ok(PositionHandEyeResult {
                em_to_optical: x,
                coil_in_marker: y,
                rms_mm: reg.fre_mm,
                iterations: it,
                rotation_spread_deg: spread,
                em_to_optical_cov,
                coil_in_marker_cov,
            });
        }
    }
    Err(CalibError::NoConvergence { what: WHAT, iterations: opts.max_iterations, last_step })
}

/// Position-only hand-eye (X p_i = R_i y + t_i, as [`hand_eye_position_only`]) with a Gaussian
/// prior y ~ N(`prior_mm`, `prior_sd_mm`² I) on the coil's position in the marker frame.
///
/// For a recording whose marker rotated about one axis u only, the component of y along u (in
/// the marker frame) and X's translation along u trade off exactly: the data cannot see them, and
/// without rotation none of y is seen. The prior sets what the data do not; the stated covariance
/// of y is then ≈ `prior_sd_mm`² along the unobserved directions (the degeneracy, reported, not
/// hidden) and the data's along the others. No least rotation is required; X's rotation still
/// needs the coil positions to span 3-D.
///
/// Minimises Σ|X p_i − R_i y − t_i|²/σ² + |y − y₀|²/s² by Gauss–Newton over (δθ, δt, δy) with
/// R̂_X = R_X Exp(δθ), σ² the residual variance per axis (re-estimated each step, 3n − 9 degrees
/// of freedom), started from y₀ and Horn/Arun for X. Covariance: the inverse of that normal matrix.
pub fn hand_eye_position_only_with_prior(
    marker_to_optical: &[Matrix4<f64>],
    coil_in_em: &[Vector3<f64>],
    prior_mm: &Vector3<f64>,
    prior_sd_mm: f64,
    max_iterations: usize,
) -> Result<PositionHandEyeResult, CalibError> {
    const WHAT: &str = "hand-eye (position-only, coil prior)";
    let a = marker_to_optical;
    check_position_inputs(WHAT, a, coil_in_em)?;
    if !(prior_sd_mm.is_finite() && prior_sd_mm > 0.0) {
        return Err(CalibError::BadParameter { name: "prior_sd_mm", value: prior_sd_mm, why: "must be finite and > 0" });
    }
    if let Some(k) = (0..3).find(|&k| !prior_mm[k].is_finite()) {
        return Err(CalibError::BadParameter { name: "prior_mm", value: prior_mm[k], why: "must be finite" });
    }
    let spread = {
        let rs: Vec<Matrix3<f64>> = a.iter().map(rotation_of).collect();
        let mean = mean_rotation(&rs);
        let ws: Vec<Vector3<f64>> = rs.iter().map(|r| rotation_log(&(mean.transpose() * r))).collect();
        principal_rotation_spread(&ws)
    };
    let n = a.len();
    // Start: the linear relaxation of hand_eye_position_only with three weak prior rows (1e-3 of
    // a pose's weight per mm), so that an unobserved y is taken from the prior, not made up.
    let (mut lhs, mut rhs) = linear_rows(a, coil_in_em, 3);
    lhs.view_mut((3 * n, 12), (3, 3)).copy_from(&(Matrix3::identity() * 1e-3));
    rhs.rows_mut(3 * n, 3).copy_from(&(prior_mm * 1e-3));
    let sol = lhs.svd(true, true).solve(&rhs, 1e-12).map_err(|_| CalibError::NoConvergence { what: WHAT, iterations: 0, last_step: f64::NAN })?;
    let mut x = rigid(
        &nearest_rotation(&Matrix3::from_iterator(sol.rows(0, 9).iter().copied())),
        &Vector3::new(sol[9], sol[10], sol[11]),
    );
    let mut y = Vector3::new(sol[12], sol[13], sol[14]);
    let dof = (3 * n).saturating_sub(9).max(1) as f64;
    let mut last_step = f64::INFINITY;
    for it in 1..=max_iterations {
        let (jtj, jtr, ssr) = prior_normal_equations(a, coil_in_em, &x, &y);
        // σ² per axis, floored at (1 µm)², far below any tracker, so that exact data keep the prior's weight.
        let sigma2 = (ssr / dof).max(1e-6);
        let w = sigma2 / (prior_sd_mm * prior_sd_mm);
        let mut h = jtj;
        for k in 6..9 {
            h[(k, k)] += w;
        }
        let mut g = jtr;
        g.fixed_rows_mut::<3>(6).axpy(w, &(y - prior_mm), 1.0);
        let Some(h_inv) = h.try_inverse() else {
            return Err(CalibError::NoConvergence { what: WHAT, iterations: it, last_step: f64::NAN });
        };
        let d = -(h_inv * g);
        let (dw, dt, dy) = (d.fixed_rows::<3>(0).into_owned(), d.fixed_rows::<3>(3).into_owned(), d.fixed_rows::<3>(6).into_owned());
        x = rigid(&(rotation_of(&x) * rotation_exp(&dw)), &(translation_of(&x) + dt));
        y += dy;
        last_step = dt.norm().max(dy.norm()).max(dw.norm() * 1e3);
        if last_step < 1e-9 {
            // Covariance at the solution, with the σ² of its residuals.
            let (jtj, _, ssr) = prior_normal_equations(a, coil_in_em, &x, &y);
            let sigma2 = (ssr / dof).max(1e-6);
            let mut info = jtj / sigma2;
            for k in 6..9 {
                info[(k, k)] += 1.0 / (prior_sd_mm * prior_sd_mm);
            }
            let cov = info.try_inverse().unwrap_or_else(|| SMatrix::from_element(f64::INFINITY));
            return Ok(PositionHandEyeResult {
                em_to_optical: x,
                coil_in_marker: y,
                rms_mm: (ssr / n as f64).sqrt(),
                iterations: it,
                rotation_spread_deg: spread,
                em_to_optical_cov: cov.fixed_view::<6, 6>(0, 0).into_owned(),
                coil_in_marker_cov: cov.fixed_view::<3, 3>(6, 6).into_owned(),
            });
        }
    }
    Err(CalibError::NoConvergence { what: WHAT, iterations: max_iterations, last_step })
}

#[cfg(test)]
mod prior_tests {
    use super::*;
    use crate::calib::{rigid, rotation_exp};

    /// A marker turning about its own z only (a tool rolled in the hand) and translating.
    fn single_axis(n: usize, x: &Matrix4<f64>, y: &Vector3<f64>) -> (Vec<Matrix4<f64>>, Vec<Vector3<f64>>) {
        let r0 = rotation_exp(&Vector3::new(0.3, -0.2, 0.1));
        let (mut a, mut p) = (Vec::new(), Vec::new());
        for i in 0..n {
            let s = i as f64 / n as f64;
            let r = r0 * rotation_exp(&Vector3::new(0.0, 0.0, 1.2 * (7.0 * s).sin()));
            let t = Vector3::new(80.0 * (3.0 * s).sin(), 60.0 * (5.0 * s).cos(), -1500.0 + 40.0 * (2.0 * s).sin());
            let ai = rigid(&r, &t);
            let coil = rotation_of(&ai) * y + t;
            let xi = crate::calib::rigid_inverse(x);
            a.push(ai);
            p.push((xi * coil.push(1.0)).xyz());
        }
        (a, p)
    }

    #[test]
    fn single_axis_rotation_is_refused_without_prior_and_solved_with_it() {
        let x = rigid(&rotation_exp(&Vector3::new(0.1, 1.3, -0.2)), &Vector3::new(120.0, -250.0, -1400.0));
        let y = Vector3::new(4.0, -40.0, 150.0);
        let (a, p) = single_axis(200, &x, &y);
        assert!(matches!(hand_eye_position_only(&a, &p, &PositionHandEyeOptions::default()), Err(CalibError::HandEyeSingleAxis { .. })));
        // A prior 20 mm off along the rotation axis (marker z), σ 30 mm.
        let prior = y + Vector3::new(0.0, 0.0, 20.0);
        let r = hand_eye_position_only_with_prior(&a, &p, &prior, 30.0, 100).unwrap();
        // Off the axis y is found exactly; along it the prior's value stands, with the prior's σ.
        assert!((r.coil_in_marker.xy() - y.xy()).norm() < 1e-6, "{}", r.coil_in_marker);
        let sd = r.coil_in_marker_cov.diagonal().map(f64::sqrt);
        assert!((sd[2] - 30.0).abs() < 0.5, "σ along the axis {sd}");
        assert!(sd[0] < 1e-3 && sd[1] < 1e-3, "σ off the axis {sd}");
        // X maps the coil to where the marker says it is (the pair is consistent), its rotation exact.
        for (ai, pi) in a.iter().zip(&p) {
            let d = (r.em_to_optical * pi.push(1.0)).xyz() - (rotation_of(ai) * r.coil_in_marker + translation_of(ai));
            assert!(d.norm() < 1e-6);
        }
        assert!(rotation_angle_deg(&(rotation_of(&x).transpose() * rotation_of(&r.em_to_optical))) < 1e-6);
    }

    #[test]
    fn well_rotated_data_do_not_need_the_prior() {
        let x = rigid(&rotation_exp(&Vector3::new(0.1, 1.3, -0.2)), &Vector3::new(120.0, -250.0, -1400.0));
        let y = Vector3::new(4.0, -40.0, 150.0);
        let mut a = Vec::new();
        let mut p = Vec::new();
        for i in 0..100 {
            let s = i as f64 / 100.0;
            let ai = rigid(&rotation_exp(&Vector3::new(0.5 * (5.0 * s).sin(), 0.4 * (3.0 * s).cos(), 0.6 * (7.0 * s).sin())),
                           &Vector3::new(50.0 * s, -30.0 * (4.0 * s).sin(), -1500.0 + 20.0 * (9.0 * s).cos()));
            p.push((crate::calib::rigid_inverse(&x) * (rotation_of(&ai) * y + translation_of(&ai)).push(1.0)).xyz());
            a.push(ai);
        }
        let r = hand_eye_position_only_with_prior(&a, &p, &Vector3::zeros(), 1000.0, 100).unwrap();
        assert!((r.coil_in_marker - y).norm() < 1e-6 && (translation_of(&r.em_to_optical) - translation_of(&x)).norm() < 1e-6);
    }
}
