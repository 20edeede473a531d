//! US 2013/0030286 \[0030\]–\[0038\], Eq. 6–26: per-optical-frame weighted least-squares EM bias.
//!
//! Between optical frames k−1 and k (period `T_OP`) a coil gives n EM samples. Each is carried to
//! t_k with the optical velocity (Eq. 9–10), compared with the optical position mapped into the EM
//! frame (Eq. 7, 14), and the n residuals δ_i = b + v_b (Eq. 18) are combined by WLS (Eq. 26).
//!
//! The patent's covariance, R = diag(R_b) (Eq. 22), treats the n residuals as independent. They are
//! not: all n share the optical error of frame k (Eq. 16's `T_OPEM v_OP(t_k)` is the same for every
//! i), and Eq. 9's velocity carries the errors of frames k and k−1 into every compensated sample.
//! Since Eq. 26 with identical blocks is the sample mean, its true covariance is (with
//! α_i = (t_k − t_i)/T_OP and ᾱ their mean)
//!
//! ```text
//! δ_i − b = v_EM,i − (1 − α_i) C v_OP(t_k) − α_i C v_OP(t_{k−1})            C = rotation of T_OPEM
//! Cov(b̂) = R_EM / n + (1 − ᾱ)² C R_OP(t_k) C' + ᾱ² C R_OP(t_{k−1}) C'          (corrected)
//! Cov(b̂) = (H' R⁻¹ H)⁻¹ = (R_EM + C R_OP C') / n                                 (Eq. 26 as written)
//! ```
//!
//! Both are returned. Consecutive frames' estimates share optical frame k (it is "now" for one and
//! "previous" for the next), so they are correlated too; a caller that averages them must account
//! for it (the bias state of [`super::bias_state`] does not average them).

use nalgebra::{Matrix3, Vector3};

use super::{spd_inverse3, Pose};
use crate::time::seconds;
use crate::Nanos;

/// One optical fix of a coil's position, in the optical frame (Eq. 6: `Z_OP = P_OP + v_OP`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OpticalFix {
    /// Time of the optical frame (ns, reference clock).
    pub t: Nanos,
    /// Optically measured (or optically predicted, e.g. EM1 through the marker pose) coil position.
    pub p: Vector3<f64>,
    /// Its covariance `R_OP` in the optical frame (mm²).
    pub cov: Matrix3<f64>,
}

/// One EM sample of the coil, in the EM frame (Eq. 12).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EmSample {
    /// Sample time (ns, reference clock), in (t_{k−1}, t_k].
    pub t: Nanos,
    /// Measured coil position (mm, EM frame).
    pub z: Vector3<f64>,
}

/// The patent's bias estimate at t_k, with both covariances.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PatentBias {
    /// Time t_k the bias refers to (the optical frame k).
    pub t: Nanos,
    /// b̂ of Eq. 26 (mm, EM frame).
    pub b: Vector3<f64>,
    /// (H' R⁻¹ H)⁻¹ with R = diag(R_b) (Eq. 19, 22, 26): what the patent implies.
    pub cov_eq26: Matrix3<f64>,
    /// The true covariance of the same b̂, with the shared optical error (module docs).
    pub cov_corrected: Matrix3<f64>,
    /// Number of EM samples used.
    pub n: usize,
    /// V of Eq. 9, in the EM frame (mm/s).
    pub velocity: Vector3<f64>,
    /// Mean residual of the n samples about b̂, J of Eq. 25 (χ²(3n − 3) under the patent's model).
    pub j: f64,
}

/// Why a WLS bias could not be formed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PatentError {
    /// No EM sample between the two optical frames.
    #[error("no EM sample between the optical frames")]
    NoSamples,
    /// t_k ≤ t_{k−1}.
    #[error("optical frames not in time order")]
    OpticalOrder,
    /// An EM sample outside (t_{k−1}, t_k].
    #[error("EM sample at {0} ns outside the optical interval")]
    SampleOutside(Nanos),
    /// A non-finite input or R_b not positive definite.
    #[error("non-finite input or R_b not positive definite")]
    Degenerate,
}

/// Eq. 9: V = (P_OP(t_{k−1} + T_OP) − P_OP(t_{k−1})) / T_OP, rotated into the EM frame (mm/s).
pub fn optical_velocity(prev: &OpticalFix, now: &OpticalFix, op_to_em: &Pose) -> Vector3<f64> {
    let t_op = seconds(now.t - prev.t);
    op_to_em.r * (now.p - prev.p) / t_op
}

/// Eq. 10 / 13: an EM sample taken at `t_i` expressed at `t_k`: `Z(t_k) = Z(t_i) + V (t_k − t_i)`.
pub fn compensate(z: &Vector3<f64>, t_i: Nanos, t_k: Nanos, v: &Vector3<f64>) -> Vector3<f64> {
    z + v * seconds(t_k - t_i)
}

/// The patent's per-frame WLS bias (Eq. 6–26) of one coil from the optical fixes at t_{k−1}
/// (`prev`) and t_k (`now`), the transform `op_to_em` (T_OPEM, Eq. 7) and the n EM samples in
/// (t_{k−1}, t_k] with per-sample covariance `r_em` (R_EM, Eq. 8).
pub fn patent_bias(
    prev: &OpticalFix,
    now: &OpticalFix,
    op_to_em: &Pose,
    em: &[EmSample],
    r_em: &Matrix3<f64>,
) -> Result<PatentBias, PatentError> {
    if em.is_empty() {
        return Err(PatentError::NoSamples);
    }
    if now.t <= prev.t {
        return Err(PatentError::OpticalOrder);
    }
    if let Some(s) = em.iter().find(|s| s.t <= prev.t || s.t > now.t) {
        return Err(PatentError::SampleOutside(s.t));
    }
    let c = op_to_em.r;
    let t_op = seconds(now.t - prev.t);
    // Eq. 7: Z_OEM(t_k) = T_OPEM(Z_OP(t_k)).
    let z_oem = op_to_em.apply(&now.p);
    // Eq. 9: V (EM frame).
    let v = optical_velocity(prev, now, op_to_em);
    // Eq. 19: R_b = R_EM + T_OPEM R_OP T_OPEM'.
    let r_b = r_em + c * now.cov * c.transpose();
    let r_b_inv = spd_inverse3(&r_b).ok_or(PatentError::Degenerate)?;
    // Eq. 13–14, 20: δ_i = Z̃_i(t_k) − T_OPEM(Z_OP(t_k)); accumulate H'R⁻¹H and H'R⁻¹δ (Eq. 21–22).
    let n = em.len();
    let mut h_ri_h = Matrix3::zeros();
    let mut h_ri_d = Vector3::zeros();
    let mut alpha_sum = 0.0;
    for s in em {
        let delta = compensate(&s.z, s.t, now.t, &v) - z_oem;
        h_ri_h += r_b_inv;
        h_ri_d += r_b_inv * delta;
        alpha_sum += seconds(now.t - s.t) / t_op;
    }
    // Eq. 26: b̂ = (H'R⁻¹H)⁻¹ H'R⁻¹δ.
    let cov_eq26 = spd_inverse3(&h_ri_h).ok_or(PatentError::Degenerate)?;
    let b = cov_eq26 * h_ri_d;
    // Eq. 25 at b̂.
    let j: f64 = em
        .iter()
        .map(|s| {
            let r = compensate(&s.z, s.t, now.t, &v) - z_oem - b;
            (r.transpose() * r_b_inv * r)[0]
        })
        .sum();
    // Corrected covariance of the same estimator (module docs).
    let nf = n as f64;
    let a = alpha_sum / nf;
    let cov_corrected = r_em / nf
        + (1.0 - a).powi(2) * (c * now.cov * c.transpose())
        + a * a * (c * prev.cov * c.transpose());
    if !b.iter().all(|x| x.is_finite()) || !cov_corrected.iter().all(|x| x.is_finite()) {
        return Err(PatentError::Degenerate);
    }
    Ok(PatentBias { t: now.t, b, cov_eq26, cov_corrected, n, velocity: v, j })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::em_distortion::exp_so3;

    fn fix(t: Nanos, p: Vector3<f64>) -> OpticalFix {
        OpticalFix { t, p, cov: Matrix3::identity() * 0.01 }
    }

    #[test]
    fn noise_free_moving_coil_gives_the_exact_bias() {
        // Constant velocity: Eq. 10 is exact, so b̂ = b whatever the sample times.
        let op_to_em = Pose::new(exp_so3(&Vector3::new(0.2, -0.4, 1.0)), Vector3::new(10.0, -20.0, 300.0));
        let vel_op = Vector3::new(30.0, -10.0, 5.0); // mm/s, optical frame
        let p0 = Vector3::new(1.0, 2.0, -100.0);
        let b = Vector3::new(1.5, -0.7, 2.2);
        let (tk1, tk) = (1_000_000_000, 1_016_666_668);
        let pos = |t: Nanos| p0 + vel_op * seconds(t);
        let em: Vec<EmSample> = (1..=4)
            .map(|i| {
                let t = tk1 + i * 4_166_667;
                EmSample { t, z: op_to_em.apply(&pos(t)) + b }
            })
            .collect();
        let est = patent_bias(&fix(tk1, pos(tk1)), &fix(tk, pos(tk)), &op_to_em, &em, &(Matrix3::identity() * 0.1)).unwrap();
        assert!((est.b - b).norm() < 1e-9, "{:?}", est.b);
        assert!((est.velocity - op_to_em.r * vel_op).norm() < 1e-6);
        assert!(est.j < 1e-12);
    }

    #[test]
    fn eq26_covariance_is_r_b_over_n_and_corrected_is_larger_with_shared_optical_error() {
        let id = Pose::identity();
        let r_em = Matrix3::identity() * 0.16;
        let now = OpticalFix { t: 20, p: Vector3::zeros(), cov: Matrix3::identity() * 0.0625 };
        let prev = OpticalFix { t: 0, ..now };
        let em: Vec<EmSample> = (1..=10).map(|i| EmSample { t: 2 * i, z: Vector3::zeros() }).collect();
        let est = patent_bias(&prev, &now, &id, &em, &r_em).unwrap();
        assert!((est.cov_eq26 - (r_em + now.cov) / 10.0).norm() < 1e-12);
        // ᾱ = mean of (20 − 2i)/20, i = 1..10 = 0.45.
        let a: f64 = 0.45;
        let want = r_em / 10.0 + now.cov * ((1.0 - a).powi(2) + a * a);
        assert!((est.cov_corrected - want).norm() < 1e-12);
        assert!(est.cov_corrected[(0, 0)] > est.cov_eq26[(0, 0)]);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let id = Pose::identity();
        let r = Matrix3::identity();
        let a = fix(0, Vector3::zeros());
        let b = fix(10, Vector3::zeros());
        assert_eq!(patent_bias(&a, &b, &id, &[], &r), Err(PatentError::NoSamples));
        assert_eq!(patent_bias(&b, &a, &id, &[EmSample { t: 5, z: Vector3::zeros() }], &r), Err(PatentError::OpticalOrder));
        assert_eq!(patent_bias(&a, &b, &id, &[EmSample { t: 0, z: Vector3::zeros() }], &r), Err(PatentError::SampleOutside(0)));
        let nan = [EmSample { t: 5, z: Vector3::new(f64::NAN, 0.0, 0.0) }];
        assert_eq!(patent_bias(&a, &b, &id, &nan, &r), Err(PatentError::Degenerate));
    }
}
