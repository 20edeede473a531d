//! Paired-point rigid registration and Fitzpatrick's error predictions.
//!
//! `register_points(fixed, moving)` returns R, t (and s) with fixed ≈ s R moving + t, as
//! `sksurgerycore.algorithms.procrustes.orthogonal_procrustes(fixed, moving)`.

use super::{check_len, check_points, rigid, CalibError};
use nalgebra::{Matrix3, Matrix4, Vector3};

/// A similarity (rigid if `scale == 1`) mapping moving points onto fixed ones.
#[derive(Debug, Clone, PartialEq)]
pub struct Registration {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
    /// 1 unless scale was estimated.
    pub scale: f64,
    /// Fiducial registration error √(mean |f_i − (s R m_i + t)|²), mm (as sksurgerycore `compute_fre`).
    pub fre_mm: f64,
}

impl Registration {
    /// `MovingToFixed` as a 4×4 matrix [sR t; 0 1].
    pub fn matrix(&self) -> Matrix4<f64> {
        rigid(&(self.rotation * self.scale), &self.translation)
    }

    /// Maps a point from the moving to the fixed frame.
    pub fn apply(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p * self.scale + self.translation
    }
}

/// Rotation R minimising Σ|q̃_i − R q_i|² given H = Σ q_i q̃_i' (q moving, q̃ fixed, both centred):
/// from H = UΣV', R = V diag(1, 1, det(VU')) U' (Arun, Huang & Blostein, IEEE PAMI 9(5) 1987,
/// with the reflection fix of Umeyama, IEEE PAMI 13(4) 1991). Also returns Σ and the sign d.
pub(crate) fn procrustes_rotation(h: &Matrix3<f64>) -> (Matrix3<f64>, Vector3<f64>, f64) {
    let svd = h.svd(true, true);
    let (u, vt, sv) = (svd.u.unwrap(), svd.v_t.unwrap(), svd.singular_values);
    let v = vt.transpose();
    // Coplanar points give one zero singular value; then det(VU') = −1 means the unconstrained
    // optimum is a reflection and flipping the least-significant axis gives the best rotation.
    let d = (v * u.transpose()).determinant().signum();
    (v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose(), sv, d)
}

fn centroid(ps: &[Vector3<f64>]) -> Vector3<f64> {
    ps.iter().sum::<Vector3<f64>>() / ps.len() as f64
}

/// RMS distance of points from their best-fit line: √(λ₂ + λ₃) of their covariance.
fn off_line_rms(ps: &[Vector3<f64>]) -> (f64, f64) {
    let c = centroid(ps);
    let cov = ps.iter().fold(Matrix3::zeros(), |a, p| a + (p - c) * (p - c).transpose()) / ps.len() as f64;
    let mut ev: Vec<f64> = cov.symmetric_eigen().eigenvalues.iter().copied().collect();
    ev.sort_by(|a, b| b.total_cmp(a));
    ((ev[1].max(0.0) + ev[2].max(0.0)).sqrt(), ev[0].max(0.0).sqrt())
}

/// Paired-point registration: fixed ≈ s R moving + t, least squares over the pairs
/// (Arun, Huang & Blostein, IEEE PAMI 9(5) 1987; scale as Umeyama, IEEE PAMI 13(4) 1991).
///
/// Needs ≥ 3 pairs, not collinear in either set (rotation about their line would be free).
pub fn register_points(fixed: &[Vector3<f64>], moving: &[Vector3<f64>], with_scale: bool) -> Result<Registration, CalibError> {
    const WHAT: &str = "register";
    check_len(WHAT, "fixed", fixed.len(), "moving", moving.len())?;
    if fixed.len() < 3 {
        return Err(CalibError::TooFew { what: WHAT, items: "point pairs", need: 3, got: fixed.len() });
    }
    check_points(WHAT, "fixed", fixed)?;
    check_points(WHAT, "moving", moving)?;
    for ps in [moving, fixed] {
        let (off, extent) = off_line_rms(ps);
        // Relative test: exactly collinear input gives round-off (~1e-16 of the extent).
        let need = 1e-6 * extent.max(1e-300);
        if off < need {
            return Err(CalibError::CollinearPoints { off_line_mm: off, need_mm: need });
        }
    }

    let (pm, pf) = (centroid(moving), centroid(fixed));
    let h = moving.iter().zip(fixed).fold(Matrix3::zeros(), |a, (m, f)| a + (m - pm) * (f - pf).transpose());
    let (r, sv, d) = procrustes_rotation(&h);
    let scale = if with_scale {
        // s = tr(ΣS) / Σ|q_i|², S = diag(1, 1, d) (Umeyama eq. 42, with sums for means).
        let var_m: f64 = moving.iter().map(|m| (m - pm).norm_squared()).sum();
        (sv[0] + sv[1] + d * sv[2]) / var_m
    } else {
        1.0
    };
    let t = pf - r * pm * scale;
    let sse: f64 = moving.iter().zip(fixed).map(|(m, f)| (f - (r * m * scale + t)).norm_squared()).sum();
    Ok(Registration { rotation: r, translation: t, scale, fre_mm: (sse / fixed.len() as f64).sqrt() })
}

/// Expected squared FRE, ⟨FRE²⟩ ≈ (1 − 2/N) ⟨FLE²⟩ (Fitzpatrick, West & Maurer, IEEE TMI 17(5) 1998).
pub fn expected_fre_squared(n_fiducials: usize, mean_fle_squared: f64) -> f64 {
    (1.0 - 2.0 / n_fiducials as f64) * mean_fle_squared
}

/// Expected squared TRE at `target`, ⟨TRE²⟩ ≈ (⟨FLE²⟩/N)(1 + ⅓ Σ_k d_k²/f_k²)
/// (Fitzpatrick, West & Maurer, IEEE TMI 17(5) 1998), as sksurgerycore `compute_tre_from_fle`.
///
/// d_k is the target's distance from principal axis k of the fiducials, f_k the RMS distance of
/// the fiducials from that axis; `fiducials` and `target` are in the same (either) frame.
pub fn expected_tre_squared(fiducials: &[Vector3<f64>], mean_fle_squared: f64, target: &Vector3<f64>) -> Result<f64, CalibError> {
    const WHAT: &str = "TRE";
    if fiducials.len() < 3 {
        return Err(CalibError::TooFew { what: WHAT, items: "fiducials", need: 3, got: fiducials.len() });
    }
    check_points(WHAT, "fiducials", fiducials)?;
    let (off, extent) = off_line_rms(fiducials);
    if off < 1e-6 * extent.max(1e-300) {
        return Err(CalibError::CollinearPoints { off_line_mm: off, need_mm: 1e-6 * extent });
    }
    let c = centroid(fiducials);
    let n = fiducials.len() as f64;
    let cov = fiducials.iter().fold(Matrix3::zeros(), |a, p| a + (p - c) * (p - c).transpose()) / n;
    let eig = cov.symmetric_eigen();
    let lambda_sum = eig.eigenvalues.sum();
    let x = target - c;
    let ratio: f64 = (0..3)
        .map(|k| {
            let e = eig.eigenvectors.column(k);
            // Squared distances from axis k: everything but the component along it.
            let d2 = x.norm_squared() - x.dot(&e).powi(2);
            let f2 = lambda_sum - eig.eigenvalues[k];
            d2 / f2
        })
        .sum();
    Ok(mean_fle_squared / n * (1.0 + ratio / 3.0))
}
