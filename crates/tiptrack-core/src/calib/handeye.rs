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

use super::register::{procrustes_rotation, register_points};
use super::{
    check_len, check_points, check_poses, mean_rotation, nearest_rotation, principal_rotation_spread, rigid,
    rigid_inverse, rotation_angle_deg, rotation_log, rotation_of, translation_of, CalibError,
};
use nalgebra::{DMatrix, DVector, Matrix3, Matrix4, Matrix6, SMatrix, SVector, Vector3, Vector6};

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

/// Least squares of the stacked 3×6 blocks [R_i −I] x = c_i: returns x = [u; v].
fn solve_r_minus_i(blocks: impl Iterator<Item = (Matrix3<f64>, Vector3<f64>)>) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let (mut ata, mut atb) = (Matrix6::zeros(), Vector6::zeros());
    for (r, c) in blocks {
        let mut a = SMatrix::<f64, 3, 6>::zeros();
        a.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        a.fixed_view_mut::<3, 3>(0, 3).copy_from(&-Matrix3::identity());
        ata += a.transpose() * a;
        atb += a.transpose() * c;
    }
    let x = ata.cholesky()?.solve(&atb);
    Some((x.fixed_rows::<3>(0).into_owned(), x.fixed_rows::<3>(3).into_owned()))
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
    }
}

/// Hand-eye AX = XB on relative motions A_ij = A_j A_i⁻¹, B_ij = B_j B_i⁻¹, solving for
/// X = `EMToOptical` (Park & Martin, IEEE Trans. Robot. Autom. 10(5) 1994); Y is then the
/// chordal mean of A_i⁻¹ X B_i.
///
/// Rotation: log R_Aij = R_X log R_Bij, solved as a Procrustes problem (reflection-safe form of
/// Park–Martin's (M'M)^(−½)M'). Translation: (R_Aij − I) t_X = R_X t_Bij − t_Aij, least squares.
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
    let mut motions = Vec::with_capacity(idx.len() * idx.len() / 2);
    for (k, &i) in idx.iter().enumerate() {
        for &j in &idx[k + 1..] {
            let aij = a[j] * rigid_inverse(&a[i]);
            let bij = b[j] * rigid_inverse(&b[i]);
            motions.push((aij, bij));
        }
    }
    let h = motions.iter().fold(Matrix3::zeros(), |acc, (aij, bij)| {
        acc + rotation_log(&rotation_of(bij)) * rotation_log(&rotation_of(aij)).transpose()
    });
    let (r_x, _, _) = procrustes_rotation(&h);

    let (mut ata, mut atb) = (Matrix3::zeros(), Vector3::zeros());
    for (aij, bij) in &motions {
        let m = rotation_of(aij) - Matrix3::identity();
        let c = r_x * translation_of(bij) - translation_of(aij);
        ata += m.transpose() * m;
        atb += m.transpose() * c;
    }
    let t_x = ata
        .cholesky()
        .map(|ch| ch.solve(&atb))
        .ok_or(CalibError::HandEyeSingleAxis { second_deg: spread.1, need_deg: min_rotation_deg })?;
    let x = rigid(&r_x, &t_x);

    let ys: Vec<Matrix4<f64>> = a.iter().zip(b).map(|(ai, bi)| rigid_inverse(ai) * x * bi).collect();
    let r_y = mean_rotation(&ys.iter().map(rotation_of).collect::<Vec<_>>());
    let t_y = ys.iter().map(translation_of).sum::<Vector3<f64>>() / ys.len() as f64;
    Ok(finish(a, b, x, rigid(&r_y, &t_y), spread))
}

/// Hand-eye AX = YB directly on the poses, A_i Y = X B_i (Shah, J. Mechanisms Robotics 5(3) 2013).
///
/// Rotation: vec(R_X) = (R_Bi ⊗ R_Ai) vec(R_Y) for every i, so vec(R_X), vec(R_Y) are the top
/// singular pair of K = Σ R_Bi ⊗ R_Ai; each is then projected onto SO(3).
/// Translation: R_Ai t_Y − t_X = R_X t_Bi − t_Ai, linear least squares.
pub fn hand_eye_axyb(
    marker_to_optical: &[Matrix4<f64>],
    sensor_to_em: &[Matrix4<f64>],
    min_rotation_deg: f64,
) -> Result<HandEyeResult, CalibError> {
    let (a, b) = (marker_to_optical, sensor_to_em);
    let spread = check_pose_pairs("hand-eye AX=YB", a, b, min_rotation_deg)?;

    let k = a.iter().zip(b).fold(SMatrix::<f64, 9, 9>::zeros(), |acc, (ai, bi)| {
        acc + rotation_of(bi).kronecker(&rotation_of(ai))
    });
    let svd = k.svd(true, true);
    let top = svd.singular_values.imax();
    let u = svd.u.unwrap().column(top).into_owned();
    let v = svd.v_t.unwrap().row(top).transpose();
    // Column-major vec⁻¹; (u, v) is defined up to a common sign, fixed by det R_Y > 0.
    let mut m_x = Matrix3::from_column_slice(u.as_slice());
    let mut m_y = Matrix3::from_column_slice(v.as_slice());
    if m_y.determinant() < 0.0 {
        m_x = -m_x;
        m_y = -m_y;
    }
    let (r_x, r_y) = (nearest_rotation(&m_x), nearest_rotation(&m_y));

    let (t_y, t_x) = solve_r_minus_i(
        a.iter().zip(b).map(|(ai, bi)| (rotation_of(ai), r_x * translation_of(bi) - translation_of(ai))),
    )
    .ok_or(CalibError::HandEyeSingleAxis { second_deg: spread.1, need_deg: min_rotation_deg })?;
    Ok(finish(a, b, rigid(&r_x, &t_x), rigid(&r_y, &t_y), spread))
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
            let rms = reg.fre_mm;
            return Ok(PositionHandEyeResult { em_to_optical: x, coil_in_marker: y, rms_mm: rms, iterations: it, rotation_spread_deg: spread });
        }
    }
    Err(CalibError::NoConvergence { what: WHAT, iterations: opts.max_iterations, last_step })
}
