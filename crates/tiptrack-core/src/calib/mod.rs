//! Calibration maths: pivot, paired-point registration, hand-eye, temporal, dwell detection, a
//! tracker's jitter.
//!
//! Conventions (as PLUS, Slicer and scikit-surgery): lengths in mm, time stamps in integer
//! nanoseconds, poses are 4×4 homogeneous matrices named `AToB`, which map points from frame A to
//! frame B (`p_B = AToB · p_A`). Every function checks its input and returns a [`CalibError`]
//! that says what is missing rather than a poor answer.

pub mod dwell;
pub mod error;
pub mod handeye;
pub mod jitter;
mod handeye_cov;
mod handeye_sums;
pub mod pivot;
pub mod register;
pub mod temporal;
pub mod temporal_refine;

pub use dwell::{detect_dwells, detect_pivot_dwells, Dwell, DwellOptions};
pub use error::CalibError;
pub use handeye::{
    hand_eye_axxb, hand_eye_axyb, hand_eye_position_only, hand_eye_position_only_with_prior, HandEyeResult, PositionHandEyeOptions,
    PositionHandEyeResult, MIN_HAND_EYE_ROTATION_DEG,
};
pub use jitter::{pose_jitter, Jitter, OnlineJitter};
pub use pivot::{pivot_calibration, PivotMethod, PivotOptions, PivotResult};
pub use register::{
    expected_fre_squared, expected_tre_squared, register_points, Registration,
};
pub use temporal::{
    angular_speed_signal, speed_signal, temporal_calibration, temporal_offset, TemporalOptions,
    TemporalResult,
};
pub use temporal_refine::{refine_offset, RefineOptions, RefinedOffset, RegisteredPair};

use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};

/// Rigid transform from rotation and translation.
pub fn rigid(r: &Matrix3<f64>, t: &Vector3<f64>) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(t);
    m
}

/// Rotation part of a homogeneous transform.
pub fn rotation_of(m: &Matrix4<f64>) -> Matrix3<f64> {
    m.fixed_view::<3, 3>(0, 0).into_owned()
}

/// Translation part of a homogeneous transform.
pub fn translation_of(m: &Matrix4<f64>) -> Vector3<f64> {
    m.fixed_view::<3, 1>(0, 3).into_owned()
}

/// Inverse of a rigid transform, [R t]⁻¹ = [R' −R't].
pub fn rigid_inverse(m: &Matrix4<f64>) -> Matrix4<f64> {
    let rt = rotation_of(m).transpose();
    rigid(&rt, &(-rt * translation_of(m)))
}

/// Rotation vector (axis · angle, rad) of a rotation matrix: the SO(3) logarithm,
/// ω = θ/(2 sin θ) · vee(R − R'), with θ from the clamped trace so that the slightly
/// non-orthogonal matrices of real recordings give finite answers.
pub fn rotation_log(r: &Matrix3<f64>) -> Vector3<f64> {
    let cos = ((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    let theta = cos.acos();
    let vee = Vector3::new(r[(2, 1)] - r[(1, 2)], r[(0, 2)] - r[(2, 0)], r[(1, 0)] - r[(0, 1)]);
    if theta < 1e-6 {
        // sin θ ≈ θ: ω ≈ vee / 2.
        vee * 0.5
    } else if theta < std::f64::consts::PI - 1e-3 {
        vee * (theta / (2.0 * theta.sin()))
    } else {
        // Near π the antisymmetric part vanishes; take the axis from the orthogonalised matrix.
        Rotation3::from_matrix_unchecked(nearest_rotation(r)).scaled_axis()
    }
}

/// Rotation matrix of a rotation vector: the SO(3) exponential.
pub fn rotation_exp(w: &Vector3<f64>) -> Matrix3<f64> {
    Rotation3::new(*w).into_inner()
}

/// Angle of a rotation matrix in degrees, from its trace (robust to tiny non-orthogonality).
pub fn rotation_angle_deg(r: &Matrix3<f64>) -> f64 {
    ((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
}

/// Nearest rotation to M in the Frobenius norm: U diag(1, 1, det(UV')) V' from M = UΣV'.
pub fn nearest_rotation(m: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let d = (u * vt).determinant().signum();
    u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * vt
}

/// Chordal L2 mean of rotations: the rotation nearest to their arithmetic mean
/// (Hartley, Trumpf, Dai & Li, IJCV 103(3) 2013).
pub fn mean_rotation<'a>(rs: impl IntoIterator<Item = &'a Matrix3<f64>>) -> Matrix3<f64> {
    let sum = rs.into_iter().fold(Matrix3::zeros(), |acc, r| acc + r);
    nearest_rotation(&sum)
}

/// Peak-to-peak spread (degrees) of rotation vectors ω_i along their first two principal axes.
///
/// The second number is what matters for most calibrations: rotations about one axis only
/// leave the offset along that axis unobservable.
pub(crate) fn principal_rotation_spread(ws: &[Vector3<f64>]) -> (f64, f64) {
    if ws.is_empty() {
        return (0.0, 0.0);
    }
    let n = ws.len() as f64;
    let mean = ws.iter().sum::<Vector3<f64>>() / n;
    let scatter = ws.iter().fold(Matrix3::zeros(), |acc, w| acc + (w - mean) * (w - mean).transpose());
    let eig = scatter.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let range = |k: usize| {
        let e = eig.eigenvectors.column(order[k]);
        let (lo, hi) = ws.iter().map(|w| w.dot(&e)).fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
            (lo.min(x), hi.max(x))
        });
        (hi - lo).to_degrees()
    };
    (range(0), range(1))
}

/// Every pose finite and rigid: R'R = I and det R = +1 to 1e-2 (real PLUS recordings are off by
/// ~1e-3; a scaled or sheared matrix is off by far more).
pub(crate) fn check_poses(what: &'static str, input: &'static str, poses: &[Matrix4<f64>]) -> Result<(), CalibError> {
    for (index, m) in poses.iter().enumerate() {
        if m.iter().any(|x| !x.is_finite()) {
            return Err(CalibError::NonFinite { what, input, index });
        }
        let r = rotation_of(m);
        let err = (r.transpose() * r - Matrix3::identity()).abs().max() + (r.determinant() - 1.0).abs();
        if err > 1e-2 {
            return Err(CalibError::NotRigid { what, input, index, err });
        }
    }
    Ok(())
}

pub(crate) fn check_points(what: &'static str, input: &'static str, ps: &[Vector3<f64>]) -> Result<(), CalibError> {
    match ps.iter().position(|p| p.iter().any(|x| !x.is_finite())) {
        Some(index) => Err(CalibError::NonFinite { what, input, index }),
        None => Ok(()),
    }
}

pub(crate) fn check_len(
    what: &'static str,
    a: &'static str,
    n_a: usize,
    b: &'static str,
    n_b: usize,
) -> Result<(), CalibError> {
    if n_a == n_b {
        Ok(())
    } else {
        Err(CalibError::LengthMismatch { what, a, n_a, b, n_b })
    }
}

/// SplitMix64 (Steele, Lea & Flood, OOPSLA 2014): a tiny seeded generator so RANSAC is
/// reproducible without a runtime dependency.
#[derive(Debug, Clone)]
pub(crate) struct SplitMix64(u64);

impl SplitMix64 {
    pub(crate) fn new(seed: u64) -> Self {
        Self(seed)
    }
    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in 0..n (n > 0); the modulo bias is below 2⁻⁴⁰ for any n we sample.
    pub(crate) fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}
