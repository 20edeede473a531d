//! Online EM distortion correction and deflection handling (issue 12; US 2013/0030286 \[0028\]–\[0039\]).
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
//! - [`map_kf`]: the same prior as a spatio-temporal KF on the field at ≤ `capacity` inducing points
//!   (state [b_s(C); b_d(C)]): consistent also when distorters move (the anchor map is not); the
//!   one to use for method `tiptrack` (O(M²) per observation and query).
//! - [`change`]: windowed χ² test on bias NIS with a configurable false-alarm rate → inflate / reset.
//! - [`bend`]: constant-curvature flexible segment: tip position and axis as functions of the base
//!   pose and the bend vector u = θ(cos φ, sin φ), analytic Jacobians, a small (θ, φ) estimator.
//! - [`outliers`]: gates (non-finite, outside the field generator volume, 20 mm jump, NIS) with
//!   counted rejection reasons.
//!
//! # Wiring (for the estimator)
//!
//! Per EM sample of EM0/EM1 (coil `c`, EM frame, reference-clock time):
//! 1. `Gate::check_sample` (non-finite / outside the volume / 20 mm jump): on `Err` count it and stop;
//!    the sample reaches nothing else.
//! 2. Optically predicted coil position p̂_o and its covariance P_o = H_o P_x H_o' from the optical
//!    track at the same time (H_o includes the lever arm: ∂(R y + t)/∂[δθ; t] = [−R skew(y), I]).
//! 3. `SmoothBiasState::predict(t, Δs)` (Δs from the optical track's speed × Δt), or
//!    `BiasState::predict` if the coil is still; `innovation(...)` with C_ao = E[e_a e_o'] =
//!    P_ax H_o' from the fusion center's joint covariance; NIS → `ChangeDetector::push` *before* the
//!    NIS gate (persistent rejections are a change) → on `Inflate`/`Reset` apply it to the bias (and
//!    `DistortionMap::inflate` / `forget_near`); then `Gate::check_nis` and `update`.
//! 4. With the returned gain K, update the bias rows of the joint covariance for every track j:
//!    P_aj ← (I − K H) P_aj − K H_o P_xj (`smooth_cross_after_update` / `cross_after_update`), and
//!    the bias block is the state's own `p`. Between events: P_aj ← Φ_a P_aj Φ_j' (Φ from `predict`).
//!
//! Per optical frame k (method `patent`): for each coil, `patent_bias(prev, now, T_OPEM, em, R_EM)`
//! over the EM samples in (t_{k−1}, t_k]; correct the coil's next samples by b̂; report `cov_eq26`
//! and `cov_corrected`. EM2 is corrected by EM1's b̂ once `bend::straight_nis` says deflected (\[0039\]).
//!
//! Map (method `tiptrack`): on each optical frame, for EM0/EM1, `SpatioTemporalMap::observe` (or
//! `DistortionMap::observe`, cheaper, consistent only for a static field) with the
//! *per-frame* residual (z_EM − p̂_o, covariance R_EM + P_o, or the patent's b̂ with
//! `cov_corrected`), not the filtered bias. At each EM2 sample, `predict(t, EM2 position, axis)`
//! gives b̂ and Cov at EM2: correct EM2 and add Cov to its R. The map's error is correlated with the
//! optical track only through the frames it learned from, each with weight ~1/(frames in memory);
//! the fusion center may neglect that term or carry it by feeding the map only frames older than the
//! optical track's memory.
//!
//! Deflection: `estimate_bend(base pose, its 6×6 covariance, segment, EM2 corrected position,
//! R_EM2 + Cov(map), EM2 axis, IMM prior)` → û, Cov(û); `tip_kinematics` gives the tip and its
//! Jacobians for an EKF with u in the state (u = 0 is an ordinary point).
//!
//! Conventions: mm, integer nanoseconds ([`crate::Nanos`]), poses as rotation + translation
//! ([`Pose`], `p_B = r · p_A + t` for a pose `AToB`), covariances in the frame of the vector they
//! describe.

pub mod bend;
pub mod bias_state;
pub mod change;
pub mod map;
pub mod map_kf;
pub mod outliers;
pub mod patent;

pub use bend::{estimate_bend, tip_kinematics, AxisMeasurement, BendEstimate, BendKinematics, BendSegment};
pub use bias_state::{BiasState, BiasUpdate, SmoothBiasState, SmoothBiasUpdate};
pub use change::{ChangeConfig, ChangeDecision, ChangeDetector};
pub use map::{DistortionMap, MapConfig, MapPrediction};
pub use map_kf::{Prepared, SpatioTemporalMap};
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

/// Rotation vector of a rotation matrix (the inverse of [`exp_so3`]; angle in [0, π]). Finite for
/// a matrix a little off orthonormal (a tracker's rounding): the angle is atan2(|v|, (tr R − 1)/2)
/// with v the vee of (R − R')/2, not an acos that leaves [−1, 1].
pub fn log_so3(r: &Matrix3<f64>) -> Vector3<f64> {
    let v = Vector3::new(r[(2, 1)] - r[(1, 2)], r[(0, 2)] - r[(2, 0)], r[(1, 0)] - r[(0, 1)]) * 0.5;
    let (s, c) = (v.norm(), 0.5 * (r.trace() - 1.0));
    if s < 1e-12 && c > 0.0 {
        return v;
    }
    if c < -0.99 {
        // Near half a turn the antisymmetric part says little: the nearest rotation's own.
        return nalgebra::Rotation3::from_matrix(r).scaled_axis();
    }
    v * (s.atan2(c) / s)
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
