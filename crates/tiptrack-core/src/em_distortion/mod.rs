//! Online EM distortion correction and deflection handling (issue 12; US 2013/0030286 [0028]–[0039]).
//!
//! Pure building blocks, no I/O and no knowledge of sensors' transport or of any truth:
//! - [`patent`]: the patent's per-optical-frame WLS bias (Eq. 6–26) with the velocity compensation of
//!   Eq. 9–10; the covariance as Eq. 26 writes it and the corrected one (shared optical error).
//! - [`bias_state`]: the bias as a random-walk state, a 3-D Schmidt-consider KF that returns the gain
//!   the fusion center needs to keep the cross-covariance with the optical track exact; and
//!   [`bias_state::SmoothBiasState`], the same with a Matérn-3/2 state [b; ∂b/∂s] in path length,
//!   which stays consistent on a coil moving through a smooth field (the random walk does not).
//! - [`map`]: a bounded sparse GP map of the distortion over position (and coil axis), with
//!   exponential forgetting; predicts the bias and its covariance at a query point.
//! - [`change`]: windowed χ² test on bias NIS with a configurable false-alarm rate → inflate / reset.
//! - [`bend`]: constant-curvature flexible segment: tip position and axis as functions of the base
//!   pose and the bend vector u = θ(cos φ, sin φ), analytic Jacobians, a small (θ, φ) estimator.
//! - [`outliers`]: gates (non-finite, outside the field generator volume, 20 mm jump, NIS) with
//!   counted rejection reasons.
//!
//! Conventions: mm, integer nanoseconds ([`crate::Nanos`]), poses as rotation + translation
//! ([`Pose`], `p_B = r · p_A + t` for a pose `AToB`), covariances in the frame of the vector they
//! describe.

pub mod bend;
pub mod bias_state;
pub mod change;
pub mod map;
pub mod outliers;
pub mod patent;

pub use bend::{estimate_bend, tip_kinematics, AxisMeasurement, BendEstimate, BendKinematics, BendSegment};
pub use bias_state::{BiasState, BiasUpdate, SmoothBiasState, SmoothBiasUpdate};
pub use change::{ChangeConfig, ChangeDecision, ChangeDetector};
pub use map::{DistortionMap, MapConfig, MapPrediction};
pub use outliers::{Gate, GateConfig, Rejection, RejectionCounts};
pub use patent::{patent_bias, EmSample, OpticalFix, PatentBias, PatentError};

use nalgebra::{Matrix3, Vector3};

/// Rigid pose `AToB`: maps a point of frame A into frame B, `p_B = r p_A + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// Rotation (orthonormal, det +1).
    pub r: Matrix3<f64>,
    /// Translation (mm).
    pub t: Vector3<f64>,
}

impl Pose {
    /// The identity pose.
    pub fn identity() -> Self {
        Pose { r: Matrix3::identity(), t: Vector3::zeros() }
    }

    /// Pose from rotation and translation.
    pub fn new(r: Matrix3<f64>, t: Vector3<f64>) -> Self {
        Pose { r, t }
    }

    /// `r p + t`.
    pub fn apply(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.r * p + self.t
    }

    /// Covariance of a point mapped by this pose: `r C r'` (Eq. 19's `T_OPEM R_OP T_OPEM'`).
    pub fn rotate_cov(&self, c: &Matrix3<f64>) -> Matrix3<f64> {
        self.r * c * self.r.transpose()
    }
}

/// Skew-symmetric matrix `[v]×` with `[v]× w = v × w`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Rotation matrix of a rotation vector (Rodrigues), exact at zero.
pub fn exp_so3(w: &Vector3<f64>) -> Matrix3<f64> {
    nalgebra::Rotation3::new(*w).into_inner()
}

/// Inverse of a symmetric positive-definite 3×3 by Cholesky; `None` if not SPD.
pub(crate) fn spd_inverse3(m: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    nalgebra::Cholesky::new(*m).map(|c| c.inverse())
}

/// `v' M⁻¹ v` for SPD `M`; `None` if not SPD.
pub(crate) fn mahalanobis3(v: &Vector3<f64>, m: &Matrix3<f64>) -> Option<f64> {
    let c = nalgebra::Cholesky::new(*m)?;
    let y = c.l().solve_lower_triangular(v)?;
    Some(y.norm_squared())
}
