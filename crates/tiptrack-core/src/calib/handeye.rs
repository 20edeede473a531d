//! OT↔EM hand-eye calibration.
//!
//! A marker on the instrument is seen by the optical tracker (A_i = `MarkerToOptical`), an EM
//! sensor on the same rigid body by the EM tracker (B_i = `SensorToEM`). With
//! X = `EMToOptical` (the T_OPEM the fusion needs) and Y = `SensorToMarker`, every pose pair obeys
//! A_i Y = X B_i. Three solvers:
//! - [`hand_eye_axxb`]: eliminate Y, (A_j A_i⁻¹) X = X (B_j B_i⁻¹), Park & Martin;
//! - [`hand_eye_axyb`]: both unknowns at once, Shah's Kronecker closed form;
//! - [`hand_eye_position_only`]: 5-DoF / 3-DoF coils, X p_i = R_i y + t_i, alternating Horn and
//!   linear least squares.
//!
//! Each result states the covariance of what it estimated (handeye_cov.rs).

use super::handeye_cov::{axxb_covariance, axyb_covariance, position_only_covariance, pose_sd};
use super::handeye_sums::{motion, MeanYSums, MotionSums, PoseSums};
use super::register::register_points;
use super::{
    check_len, check_points, check_poses, mean_rotation, nearest_rotation, principal_rotation_spread, rigid,
    rotation_angle_deg, rotation_log, rotation_of, translation_of, CalibError,
};
use nalgebra::{DMatrix, DVector, Matrix3, Matrix4, Matrix6, SVector, Vector3};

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
    check_len(WHAT, "marker_to_optical", a.len(), "coil_in_em", coil_in_em.len())?;
    // 15 unknowns in the linear start, 3 equations per pose.
    if a.len() < 5 {
        return Err(CalibError::TooFew { what: WHAT, items: "poses", need: 5, got: a.len() });
    }
    check_poses(WHAT, "marker_to_optical", a)?;
    check_points(WHAT, "coil_in_em", coil_in_em)?;
    let spread = check_rotation(a, opts.min_rotation_deg)?;

    let n = a.len();
    let mut lhs = DMatrix::<f64>::zeros(3 * n, 15);
    let mut rhs = DVector::<f64>::zeros(3 * n);
    for (i, (ai, p)) in a.iter().zip(coil_in_em).enumerate() {
        for c in 0..3 {
            // (p' ⊗ I₃) vec(R_X): column block c of vec R_X is multiplied by p_c.
            lhs.view_mut((3 * i, 3 * c), (3, 3)).copy_from(&(Matrix3::identity() * p[c]));
        }
        lhs.view_mut((3 * i, 9), (3, 3)).copy_from(&Matrix3::identity());
        lhs.view_mut((3 * i, 12), (3, 3)).copy_from(&-rotation_of(ai));
        rhs.rows_mut(3 * i, 3).copy_from(&translation_of(ai));
    }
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
