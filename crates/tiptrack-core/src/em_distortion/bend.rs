//! Deflection as state: constant-curvature flexible segment (Webster & Jones, IJRR 29(13) 2010, §3
//! "constant curvature kinematics"), bend vector u = θ (cos φ, sin φ), from the rigid shaft's end.
//!
//! In the base frame of the flexible segment (origin at the end of the rigid shaft, z along it,
//! φ measured from x), a segment of length L bent by θ in the plane φ ends at
//!
//! ```text
//! p_arc  = L [ f(θ) u_x, f(θ) u_y, g(θ) ],   f = (1 − cos θ)/θ²,  g = sin θ / θ,   θ = |u|
//! a_tip  = [ g(θ) u_x, g(θ) u_y, cos θ ]                              (unit tip axis)
//! p_tip  = p_arc + d a_tip = [ A u_x, A u_y, B ],   A = L f + d g,   B = L g + d cos θ
//! ```
//!
//! (d = offset of the coil / tip along the tip axis). f, g and cos θ are even analytic functions
//! of θ, so p_tip and a_tip are smooth in u through θ = 0: the straight tool is an ordinary point of
//! the state, not a singularity (φ is undefined there; u is not). World: p = R p_tip + t with the
//! base pose (R, t). Jacobians (analytic, FD-checked in the tests), with the base-rotation error
//! on the right, R_true = R Exp(δ):
//!
//! ```text
//! ∂p/∂u = R [ A I₂ + (A'/θ) u_xy u', ; (B'/θ) u' ],   A'/θ = L f'/θ + d g'/θ,  B'/θ = L g'/θ − d g
//! ∂a/∂u = R [ g I₂ + (g'/θ) u_xy u' ; −g u' ]
//! ∂p/∂δ = −R [p_tip]×,   ∂p/∂t = I,   ∂a/∂δ = −R [a_tip]×,   ∂p/∂L = R [f u_x, f u_y, g]
//! ```

use nalgebra::{Matrix2, Matrix3, Matrix6, SMatrix, Vector2, Vector3, Vector6};

use super::{skew, Pose};

/// Geometry of the flexible segment.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BendSegment {
    /// Arc length L of the flexible segment (mm).
    pub length: f64,
    /// Offset d of the coil (EM2) along the tip axis beyond the arc's end (mm).
    pub tip_offset: f64,
}

/// Tip position and axis with their Jacobians.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BendKinematics {
    /// Tip (coil) position, world (mm).
    pub p: Vector3<f64>,
    /// Unit tip axis, world.
    pub a: Vector3<f64>,
    /// ∂p/∂u (3×2).
    pub dp_du: SMatrix<f64, 3, 2>,
    /// ∂a/∂u (3×2).
    pub da_du: SMatrix<f64, 3, 2>,
    /// ∂p/∂[δ; t] (3×6): base rotation error (right, body) then base translation.
    pub dp_dpose: SMatrix<f64, 3, 6>,
    /// ∂a/∂[δ; t] (3×6).
    pub da_dpose: SMatrix<f64, 3, 6>,
    /// ∂p/∂L.
    pub dp_dlength: Vector3<f64>,
}

/// (f, g, f'/θ, g'/θ) at θ, by series below 0.02 rad (error < 1e-13), closed form above.
fn shape_fns(theta: f64) -> (f64, f64, f64, f64) {
    let t2 = theta * theta;
    if theta < 0.02 {
        (
            0.5 - t2 / 24.0 + t2 * t2 / 720.0,
            1.0 - t2 / 6.0 + t2 * t2 / 120.0,
            -1.0 / 12.0 + t2 / 180.0 - t2 * t2 / 6720.0,
            -1.0 / 3.0 + t2 / 30.0 - t2 * t2 / 840.0,
        )
    } else {
        let (s, c) = theta.sin_cos();
        (
            (1.0 - c) / t2,
            s / theta,
            (theta * s - 2.0 * (1.0 - c)) / (t2 * t2),
            (theta * c - s) / (t2 * theta),
        )
    }
}

/// Bend vector u = θ (cos φ, sin φ).
pub fn bend_vector(theta: f64, phi: f64) -> Vector2<f64> {
    Vector2::new(theta * phi.cos(), theta * phi.sin())
}

/// Tip position and axis in the base frame (module docs).
pub fn tip_local(seg: &BendSegment, u: &Vector2<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let theta = u.norm();
    let (f, g, _, _) = shape_fns(theta);
    let c = theta.cos();
    let a_coef = seg.length * f + seg.tip_offset * g;
    let b_coef = seg.length * g + seg.tip_offset * c;
    (Vector3::new(a_coef * u.x, a_coef * u.y, b_coef), Vector3::new(g * u.x, g * u.y, c))
}

/// Tip position, axis and all Jacobians in the world, from the base pose (module docs).
pub fn tip_kinematics(base: &Pose, seg: &BendSegment, u: &Vector2<f64>) -> BendKinematics {
    let theta = u.norm();
    let (f, g, fp, gp) = shape_fns(theta);
    let (l, d) = (seg.length, seg.tip_offset);
    let (p_loc, a_loc) = tip_local(seg, u);
    let a_coef = l * f + d * g;
    let a1 = l * fp + d * gp;
    let b1 = l * gp - d * g;
    let uu = u.transpose();
    let mut jp = SMatrix::<f64, 3, 2>::zeros();
    let mut ja = SMatrix::<f64, 3, 2>::zeros();
    for r in 0..2 {
        for c in 0..2 {
            let delta = if r == c { 1.0 } else { 0.0 };
            jp[(r, c)] = a_coef * delta + a1 * u[r] * u[c];
            ja[(r, c)] = g * delta + gp * u[r] * u[c];
        }
    }
    jp.fixed_view_mut::<1, 2>(2, 0).copy_from(&(uu * b1));
    ja.fixed_view_mut::<1, 2>(2, 0).copy_from(&(uu * -g));
    let mut dp_dpose = SMatrix::<f64, 3, 6>::zeros();
    dp_dpose.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-base.r * skew(&p_loc)));
    dp_dpose.fixed_view_mut::<3, 3>(0, 3).copy_from(&Matrix3::identity());
    let mut da_dpose = SMatrix::<f64, 3, 6>::zeros();
    da_dpose.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-base.r * skew(&a_loc)));
    BendKinematics {
        p: base.apply(&p_loc),
        a: base.r * a_loc,
        dp_du: base.r * jp,
        da_du: base.r * ja,
        dp_dpose,
        da_dpose,
        dp_dlength: base.r * Vector3::new(f * u.x, f * u.y, g),
    }
}

/// (θ, φ) and their covariance from u and Cov(u) (first order; poor when θ ≲ σ_θ, where φ is not
/// determined: use u). `None` at θ = 0.
pub fn theta_phi(u: &Vector2<f64>, cov_u: &Matrix2<f64>) -> Option<(f64, f64, Matrix2<f64>)> {
    let theta = u.norm();
    if theta <= 0.0 {
        return None;
    }
    let j = Matrix2::new(u.x / theta, u.y / theta, -u.y / (theta * theta), u.x / (theta * theta));
    Some((theta, u.y.atan2(u.x), j * cov_u * j.transpose()))
}

/// Deflection test (\[0039\] "deflection detected"): û' Cov(û)⁻¹ û ~ χ²(2) while the tip is straight;
/// compare with `outliers::nis_threshold(2, p)`. `None` if Cov(û) is singular.
pub fn straight_nis(est: &BendEstimate) -> Option<f64> {
    est.cov_u.try_inverse().map(|i| est.u.dot(&(i * est.u)))
}

/// Result of [`estimate_bend`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BendEstimate {
    /// Bend vector û.
    pub u: Vector2<f64>,
    /// Cov(û) (rad²).
    pub cov_u: Matrix2<f64>,
    /// Weighted residual χ² at û (dof = measurement rows − 2, + 2 with a prior).
    pub chi2: f64,
    /// Gauss–Newton iterations used.
    pub iterations: usize,
}

/// EM2 axis measurement for [`estimate_bend`]: unit axis and its per-axis σ (rad).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AxisMeasurement {
    /// Measured unit axis (world).
    pub a: Vector3<f64>,
    /// σ of each component (rad).
    pub sigma: f64,
}

/// MAP / Gauss–Newton estimate of u from EM2's position `z` (covariance `r_pos`, already corrected
/// for the EM bias, whose covariance the caller adds to `r_pos`) and optionally its axis, against the
/// base pose with covariance `base_cov` (6×6 on [δ; t], module docs), with an optional Gaussian
/// prior (û⁻, P⁻) (e.g. the IMM's prediction). The base-pose error is shared by the position and
/// axis rows and enters R_eff = R + J_pose Σ J_pose'. `None` if the normal matrix is singular.
pub fn estimate_bend(
    base: &Pose,
    base_cov: &Matrix6<f64>,
    seg: &BendSegment,
    z: &Vector3<f64>,
    r_pos: &Matrix3<f64>,
    axis: Option<&AxisMeasurement>,
    prior: Option<(&Vector2<f64>, &Matrix2<f64>)>,
) -> Option<BendEstimate> {
    if !z.iter().all(|v| v.is_finite()) {
        return None;
    }
    // Start from the chord: the chord of a constant-curvature arc leaves the base at θ/2.
    let q = base.r.transpose() * (z - base.t);
    let theta0 = 2.0 * q.xy().norm().atan2(q.z);
    let mut u = if q.xy().norm() > 0.0 { q.xy() / q.xy().norm() * theta0 } else { Vector2::zeros() };
    let prior_info = prior.and_then(|(_, p)| p.try_inverse());
    let mut iterations = 0;
    let mut last = None;
    for it in 1..=20 {
        iterations = it;
        let k = tip_kinematics(base, seg, &u);
        let mut h = Vector6::zeros();
        let mut zz = Vector6::zeros();
        let mut jac = SMatrix::<f64, 6, 2>::zeros();
        let mut jpose = SMatrix::<f64, 6, 6>::zeros();
        let mut r = Matrix6::zeros();
        h.fixed_rows_mut::<3>(0).copy_from(&k.p);
        zz.fixed_rows_mut::<3>(0).copy_from(z);
        jac.fixed_view_mut::<3, 2>(0, 0).copy_from(&k.dp_du);
        jpose.fixed_view_mut::<3, 6>(0, 0).copy_from(&k.dp_dpose);
        r.fixed_view_mut::<3, 3>(0, 0).copy_from(r_pos);
        match axis {
            Some(m) => {
                h.fixed_rows_mut::<3>(3).copy_from(&k.a);
                zz.fixed_rows_mut::<3>(3).copy_from(&m.a);
                jac.fixed_view_mut::<3, 2>(3, 0).copy_from(&k.da_du);
                jpose.fixed_view_mut::<3, 6>(3, 0).copy_from(&k.da_dpose);
                r.fixed_view_mut::<3, 3>(3, 3).copy_from(&(Matrix3::identity() * m.sigma * m.sigma));
            }
            None => r.fixed_view_mut::<3, 3>(3, 3).copy_from(&Matrix3::identity()),
        }
        let r_eff = r + jpose * base_cov * jpose.transpose();
        let chol = nalgebra::Cholesky::new(0.5 * (r_eff + r_eff.transpose()))?;
        let resid = zz - h;
        let wj = chol.solve(&jac);
        let wr = chol.solve(&resid);
        let mut info = jac.transpose() * wj;
        let mut grad = jac.transpose() * wr;
        let mut chi2 = resid.dot(&wr);
        if let (Some((mu, _)), Some(pi)) = (prior, prior_info) {
            info += pi;
            grad += pi * (mu - u);
            chi2 += (u - mu).dot(&(pi * (u - mu)));
        }
        let cov = info.try_inverse()?;
        let step = cov * grad;
        last = Some((cov, chi2));
        u += step;
        if step.norm() < 1e-10 {
            break;
        }
    }
    let (cov_u, chi2) = last?;
    Some(BendEstimate { u, cov_u: 0.5 * (cov_u + cov_u.transpose()), chi2, iterations })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::em_distortion::exp_so3;
    use crate::stats::average_chi2_band;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    const SEG: BendSegment = BendSegment { length: 30.0, tip_offset: 4.0 };

    fn base() -> Pose {
        Pose::new(exp_so3(&Vector3::new(0.3, -0.5, 0.9)), Vector3::new(10.0, -30.0, -180.0))
    }

    #[test]
    fn straight_and_quarter_circle_geometry() {
        let b = base();
        let k = tip_kinematics(&b, &SEG, &Vector2::zeros());
        assert!((k.p - b.apply(&Vector3::new(0.0, 0.0, 34.0))).norm() < 1e-12);
        assert!((k.a - b.r * Vector3::z()).norm() < 1e-12);
        assert!(k.dp_du.iter().all(|v| v.is_finite()));
        let (p, a) = tip_local(&BendSegment { length: 30.0, tip_offset: 0.0 }, &bend_vector(std::f64::consts::FRAC_PI_2, 0.0));
        let r = 30.0 * 2.0 / std::f64::consts::PI;
        assert!((p - Vector3::new(r, 0.0, r)).norm() < 1e-12 && (a - Vector3::x()).norm() < 1e-12);
    }

    #[test]
    fn jacobians_match_central_differences_including_straight_and_series_branch() {
        let b = base();
        let h = 1e-6;
        for u in [Vector2::zeros(), Vector2::new(1e-3, -5e-4), Vector2::new(0.015, 0.01), Vector2::new(0.4, -0.9), Vector2::new(-1.2, 0.8)] {
            let k = tip_kinematics(&b, &SEG, &u);
            for c in 0..2 {
                let mut e = Vector2::zeros();
                e[c] = h;
                let kp = tip_kinematics(&b, &SEG, &(u + e));
                let km = tip_kinematics(&b, &SEG, &(u - e));
                let fd_p = (kp.p - km.p) / (2.0 * h);
                let fd_a = (kp.a - km.a) / (2.0 * h);
                assert!((fd_p - k.dp_du.column(c)).norm() < 1e-6, "u={u:?} col {c}: {fd_p:?} vs {:?}", k.dp_du.column(c));
                assert!((fd_a - k.da_du.column(c)).norm() < 1e-7, "u={u:?} col {c}");
            }
            for c in 0..6 {
                let mut e = Vector3::zeros();
                e[c % 3] = h;
                let perturb = |s: f64| {
                    if c < 3 {
                        Pose::new(b.r * exp_so3(&(e * s)), b.t)
                    } else {
                        Pose::new(b.r, b.t + e * s)
                    }
                };
                let kp = tip_kinematics(&perturb(1.0), &SEG, &u);
                let km = tip_kinematics(&perturb(-1.0), &SEG, &u);
                assert!(((kp.p - km.p) / (2.0 * h) - k.dp_dpose.column(c)).norm() < 1e-6);
                assert!(((kp.a - km.a) / (2.0 * h) - k.da_dpose.column(c)).norm() < 1e-7);
            }
            let segp = BendSegment { length: SEG.length + h, ..SEG };
            let segm = BendSegment { length: SEG.length - h, ..SEG };
            let fd_l = (tip_kinematics(&b, &segp, &u).p - tip_kinematics(&b, &segm, &u).p) / (2.0 * h);
            assert!((fd_l - k.dp_dlength).norm() < 1e-7);
        }
    }

    /// NEES of û over M runs in the χ²(2) band, for bent and for straight tips (no singularity).
    #[test]
    fn estimator_nees_is_in_band_bent_and_straight() {
        let m = 300;
        let (lo, hi) = average_chi2_band(m, 2, 0.95);
        let mut base_cov = Matrix6::zeros();
        base_cov.fixed_view_mut::<3, 3>(0, 0).copy_from(&(Matrix3::identity() * 0.002f64.powi(2)));
        base_cov.fixed_view_mut::<3, 3>(3, 3).copy_from(&(Matrix3::identity() * 0.3f64.powi(2)));
        let r_pos = Matrix3::identity() * 0.5f64.powi(2);
        let sig_a = 0.01;
        for straight in [false, true] {
            let mut sum = 0.0;
            for seed in 0..m {
                let mut rng = ChaCha8Rng::seed_from_u64(500 + seed as u64);
                let mut g = || -> f64 { StandardNormal.sample(&mut rng) };
                let u_true = if straight { Vector2::zeros() } else { bend_vector(0.5 + g().abs() * 0.5, g() * 2.0) };
                let est_base = base();
                let d_rot = Vector3::new(g(), g(), g()) * 0.002;
                let d_t = Vector3::new(g(), g(), g()) * 0.3;
                let true_base = Pose::new(est_base.r * exp_so3(&d_rot), est_base.t + d_t);
                let k = tip_kinematics(&true_base, &SEG, &u_true);
                let z = k.p + Vector3::new(g(), g(), g()) * 0.5;
                let a = AxisMeasurement { a: k.a + Vector3::new(g(), g(), g()) * sig_a, sigma: sig_a };
                let e = estimate_bend(&est_base, &base_cov, &SEG, &z, &r_pos, Some(&a), None).unwrap();
                let err = e.u - u_true;
                let n = err.dot(&(e.cov_u.try_inverse().unwrap() * err));
                if straight {
                    assert!((straight_nis(&e).unwrap() - n).abs() < 1e-9 * (1.0 + n));
                }
                sum += n;
            }
            let anees = sum / m as f64;
            eprintln!("bend: straight={straight} ANEES {anees:.3} in [{lo:.3}, {hi:.3}]");
            assert!(anees > lo && anees < hi, "straight={straight}: ANEES {anees} not in [{lo}, {hi}]");
        }
    }

    #[test]
    fn theta_phi_conversion() {
        let (t, p, c) = theta_phi(&bend_vector(0.7, -2.0), &(Matrix2::identity() * 1e-4)).unwrap();
        assert!((t - 0.7).abs() < 1e-12 && (p + 2.0).abs() < 1e-12);
        assert!((c[(0, 0)] - 1e-4).abs() < 1e-12 && (c[(1, 1)] - 1e-4 / 0.49).abs() < 1e-12);
        assert!(theta_phi(&Vector2::zeros(), &Matrix2::identity()).is_none());
    }
}
