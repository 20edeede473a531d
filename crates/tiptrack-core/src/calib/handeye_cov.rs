//! How sure a hand-eye calibration is: covariances of X = `EMToOptical` and Y = `SensorToMarker`
//! over (δθ, δt) with R̂ = R Exp(δθ) (rad, about the source frame's axes) and t̂ = t + δt (mm).
//!
//! AX = XB and AX = YB take the rotations from the rotations alone, so they are not the least
//! squares of all the residuals, and the Gauss–Newton covariance of that cost would be optimistic.
//! Instead the residuals are propagated through the solver itself: the delta method Σ = G Σ_r G'
//! (Hartley & Zisserman, Multiple View Geometry, 2nd ed. 2003, ch. 5), G by central differences.
//! Both solvers are exact on consistent data, so to first order their answer moves only with each
//! pose's closure residual E_i = (X B_i)⁻¹ A_i Y; G_i is found by perturbing B_i alone, on the right.
//! The residuals are taken as independent and isotropic, σ_r² per rotation and σ_t² per translation
//! component, estimated as SSR/(m − p) from the residuals of the joint least squares
//! (see [`residual_variances`]; the answer itself stays the solver's).
//!
//! The position-only alternation converges to the least squares of X p_i = R_i y + t_i, so there
//! the Gauss–Newton covariance σ̂²(J'J)⁻¹ is the right one (same reference).

use super::handeye_sums::{motion, MeanYSums, MotionSums, PoseSums};
use super::{rigid, rigid_inverse, rotation_exp, rotation_log, rotation_of, translation_of};
use nalgebra::{Matrix3, Matrix4, Matrix6, SMatrix, SVector, Vector3, Vector6};

/// Finite-difference steps: tiny against tracker noise, far above the round-off of 1.5 m.
const STEP_RAD: f64 = 1e-5;
const STEP_MM: f64 = 1e-3;

/// 1σ per axis of a (δθ rad, δt mm) covariance, as (degrees, mm).
pub(super) fn pose_sd(cov: &Matrix6<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let sd = cov.diagonal().map(|v| v.max(0.0).sqrt());
    (sd.fixed_rows::<3>(0).map(f64::to_degrees), sd.fixed_rows::<3>(3).into_owned())
}

/// Closure residual (log R_E, t_E) of E = (X B)⁻¹ A Y, in the sensor frame.
fn closure(a: &Matrix4<f64>, b: &Matrix4<f64>, x: &Matrix4<f64>, y: &Matrix4<f64>) -> Vector6<f64> {
    let e = rigid_inverse(&(x * b)) * a * y;
    let (w, t) = (rotation_log(&rotation_of(&e)), translation_of(&e));
    Vector6::new(w.x, w.y, w.z, t.x, t.y, t.z)
}

/// ∂(closure)/∂(δθ_X, δt_X, δθ_Y, δt_Y) at E ≈ I: X ⊞ (a, b) = X [Exp(a) R_X'b] moves E by
/// B⁻¹[Exp(−a) −R_X'b]B on the left, Y ⊞ (c, d) = Y [Exp(c) R_Y'd] moves it by [Exp(c) R_Y'd] on the right:
/// J = [−R_B'  0  I  0; R_B'[t_B]×  −R_B'R_X'  0  R_Y'].
fn closure_jacobian(b: &Matrix4<f64>, x: &Matrix4<f64>, y: &Matrix4<f64>) -> SMatrix<f64, 6, 12> {
    let rb_t = rotation_of(b).transpose();
    let mut j = SMatrix::<f64, 6, 12>::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&-rb_t);
    j.fixed_view_mut::<3, 3>(3, 0).copy_from(&(rb_t * translation_of(b).cross_matrix()));
    j.fixed_view_mut::<3, 3>(3, 3).copy_from(&(-rb_t * rotation_of(x).transpose()));
    j.fixed_view_mut::<3, 3>(0, 6).copy_from(&Matrix3::identity());
    j.fixed_view_mut::<3, 3>(3, 9).copy_from(&rotation_of(y).transpose());
    j
}

/// B ⊞ ξ = B [Exp(δθ) δt].
fn perturb(b: &Matrix4<f64>, xi: &Vector6<f64>) -> Matrix4<f64> {
    b * rigid(&rotation_exp(&xi.fixed_rows::<3>(0).into_owned()), &xi.fixed_rows::<3>(3).into_owned())
}

/// (X, Y) ⊟ (X₀, Y₀) = (δθ_X, δt_X, δθ_Y, δt_Y).
fn minus((x, y): &(Matrix4<f64>, Matrix4<f64>), x0: &Matrix4<f64>, y0: &Matrix4<f64>) -> SVector<f64, 12> {
    let mut d = SVector::<f64, 12>::zeros();
    for (k, (m, m0)) in [(x, x0), (y, y0)].into_iter().enumerate() {
        d.fixed_rows_mut::<3>(6 * k).copy_from(&rotation_log(&(rotation_of(m0).transpose() * rotation_of(m))));
        d.fixed_rows_mut::<3>(6 * k + 3).copy_from(&(translation_of(m) - translation_of(m0)));
    }
    d
}

/// Per-component variances (rad², mm²) of the closure residuals, from the residuals of the joint
/// least squares. The solver's own error lies in the span of the Jacobian (ρ_k = −ξ_k + J_k δθ̂), and
/// it is levered over |t_B| into the translations, so the residuals are first projected off that span:
/// ρ̃ = ρ − J(J'WJ)⁻¹J'Wρ, W = diag(I, (σ_r²/σ_t²) I). Then σ_g² = ‖P_g ρ̃‖²/(3n − tr P_g H) with
/// H = J(J'WJ)⁻¹J'W, i.e. SSR/(m − p) with the 12 unknowns shared out by leverage; W depends on the
/// answer, so a few rounds, from SSR_g/(3n − 6) at the solver's answer.
fn residual_variances(a: &[Matrix4<f64>], b: &[Matrix4<f64>], x: &Matrix4<f64>, y: &Matrix4<f64>) -> (f64, f64) {
    let rho: Vec<Vector6<f64>> = a.iter().zip(b).map(|(ak, bk)| closure(ak, bk, x, y)).collect();
    let jac: Vec<SMatrix<f64, 6, 12>> = b.iter().map(|bk| closure_jacobian(bk, x, y)).collect();
    let n3 = 3.0 * a.len() as f64;
    let ssr = |r: &Vector6<f64>| (r.fixed_rows::<3>(0).norm_squared(), r.fixed_rows::<3>(3).norm_squared());
    let (mut var_r, mut var_t) = rho.iter().map(ssr).fold((0.0, 0.0), |(u, v), (p, q)| (u + p, v + q));
    (var_r, var_t) = (var_r / (n3 - 6.0).max(1.0), var_t / (n3 - 6.0).max(1.0));
    for _ in 0..4 {
        if !(var_r > 0.0 && var_t > 0.0) {
            break; // noise-free: nothing to share out
        }
        let w = Matrix6::from_diagonal(&Vector6::new(1.0, 1.0, 1.0, var_r / var_t, var_r / var_t, var_r / var_t));
        let (mut jwj, mut jwr) = (SMatrix::<f64, 12, 12>::zeros(), SVector::<f64, 12>::zeros());
        for (j, r) in jac.iter().zip(&rho) {
            jwj += j.transpose() * w * j;
            jwr += j.transpose() * w * r;
        }
        let Some(inv) = jwj.cholesky().map(|c| c.inverse()) else { break };
        let step = inv * jwr;
        let (mut ssr_r, mut ssr_t, mut lev_r, mut lev_t) = (0.0, 0.0, 0.0, 0.0);
        for (j, r) in jac.iter().zip(&rho) {
            let (sr, st) = ssr(&(r - j * step));
            let h = j * inv * j.transpose() * w;
            (ssr_r, ssr_t) = (ssr_r + sr, ssr_t + st);
            (lev_r, lev_t) = (lev_r + h.fixed_view::<3, 3>(0, 0).trace(), lev_t + h.fixed_view::<3, 3>(3, 3).trace());
        }
        (var_r, var_t) = (ssr_r / (n3 - lev_r).max(1.0), ssr_t / (n3 - lev_t).max(1.0));
    }
    (var_r, var_t)
}

/// Cov(X̂, Ŷ) = Σ_i G_i D G_i' with G_i = ∂(X̂, Ŷ)/∂ξ_i, where `solve(i, B_i')` re-runs the solver with
/// B_i replaced, and D = diag(σ_r² I, σ_t² I) from [`residual_variances`]. Returns the X and Y blocks.
fn delta_method(
    a: &[Matrix4<f64>],
    b: &[Matrix4<f64>],
    x: &Matrix4<f64>,
    y: &Matrix4<f64>,
    mut solve: impl FnMut(usize, &Matrix4<f64>) -> Option<(Matrix4<f64>, Matrix4<f64>)>,
) -> (Matrix6<f64>, Matrix6<f64>) {
    let unknown = (Matrix6::from_element(f64::INFINITY), Matrix6::from_element(f64::INFINITY));
    let mut gs = Vec::with_capacity(b.len());
    for (i, bi) in b.iter().enumerate() {
        let mut g = SMatrix::<f64, 12, 6>::zeros();
        for k in 0..6 {
            let h = if k < 3 { STEP_RAD } else { STEP_MM };
            let xi = Vector6::ith(k, h);
            // The unperturbed solve succeeded; a step this small fails only on the edge of
            // singularity, and there the honest answer is "unknown".
            let (Some(up), Some(down)) = (solve(i, &perturb(bi, &xi)), solve(i, &perturb(bi, &-xi))) else {
                return unknown;
            };
            g.set_column(k, &((minus(&up, x, y) - minus(&down, x, y)) / (2.0 * h)));
        }
        gs.push(g);
    }
    let (var_r, var_t) = residual_variances(a, b, x, y);
    let d = Matrix6::from_diagonal(&Vector6::new(var_r, var_r, var_r, var_t, var_t, var_t));
    let cov = gs.iter().fold(SMatrix::<f64, 12, 12>::zeros(), |acc, g| acc + g * d * g.transpose());
    (cov.fixed_view::<6, 6>(0, 0).into_owned(), cov.fixed_view::<6, 6>(6, 6).into_owned())
}

/// AX = XB: pose i's motions (and its term of the Y mean) out of the sums, the perturbed ones in.
/// Poses outside the paired subsample `idx` move Y only.
pub(super) fn axxb_covariance(
    a: &[Matrix4<f64>],
    b: &[Matrix4<f64>],
    idx: &[usize],
    sums: &MotionSums,
    ysums: &MeanYSums,
    x: &Matrix4<f64>,
    y: &Matrix4<f64>,
) -> (Matrix6<f64>, Matrix6<f64>) {
    // i's motions in the order the solver summed them (i before j in idx), with B_i = `bi`.
    let motions_of = |i: usize, bi: &Matrix4<f64>| -> Vec<(Matrix4<f64>, Matrix4<f64>)> {
        let Some(k) = idx.iter().position(|&j| j == i) else { return Vec::new() };
        let own = (&a[i], bi);
        let before = idx[..k].iter().map(|&j| motion((&a[j], &b[j]), own));
        before.chain(idx[k + 1..].iter().map(|&j| motion(own, (&a[j], &b[j])))).collect()
    };
    let mut without: Option<(usize, MotionSums, MeanYSums)> = None;
    delta_method(a, b, x, y, |i, bi| {
        if without.as_ref().map(|w| w.0) != Some(i) {
            let (mut s, mut ys) = (sums.clone(), ysums.clone());
            motions_of(i, &b[i]).iter().for_each(|m| s.add(m, -1.0));
            ys.add(&a[i], &b[i], -1.0);
            without = Some((i, s, ys));
        }
        let (_, s, ys) = without.as_ref()?;
        let moved = motions_of(i, bi);
        let x_new = if moved.is_empty() {
            *x
        } else {
            let mut s = s.clone();
            moved.iter().for_each(|m| s.add(m, 1.0));
            s.solve()?
        };
        let mut ys = ys.clone();
        ys.add(&a[i], bi, 1.0);
        Some((x_new, ys.solve(&x_new)))
    })
}

/// AX = YB: pose i's term of the sums swapped for the perturbed one.
pub(super) fn axyb_covariance(
    a: &[Matrix4<f64>],
    b: &[Matrix4<f64>],
    sums: &PoseSums,
    x: &Matrix4<f64>,
    y: &Matrix4<f64>,
) -> (Matrix6<f64>, Matrix6<f64>) {
    delta_method(a, b, x, y, |i, bi| {
        let mut s = sums.clone();
        s.add(&a[i], &b[i], -1.0);
        s.add(&a[i], bi, 1.0);
        s.solve()
    })
}

/// Position-only: σ̂²(J'J)⁻¹ at the least squares of r_i = X p_i − R_i y − t_i, with
/// J_i = [−R_X [p_i]×, I, −R_i] over (δθ, δt, δy) and σ̂² = SSR/(3n − 9). Returns the X and y blocks.
pub(super) fn position_only_covariance(
    a: &[Matrix4<f64>],
    coil_in_em: &[Vector3<f64>],
    x: &Matrix4<f64>,
    y: &Vector3<f64>,
) -> (Matrix6<f64>, Matrix3<f64>) {
    let (mut jtj, mut ssr) = (SMatrix::<f64, 9, 9>::zeros(), 0.0);
    for (ai, p) in a.iter().zip(coil_in_em) {
        let mut j = SMatrix::<f64, 3, 9>::zeros();
        j.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-rotation_of(x) * p.cross_matrix()));
        j.fixed_view_mut::<3, 3>(0, 3).copy_from(&Matrix3::identity());
        j.fixed_view_mut::<3, 3>(0, 6).copy_from(&-rotation_of(ai));
        jtj += j.transpose() * j;
        ssr += ((x * p.push(1.0)).xyz() - rotation_of(ai) * y - translation_of(ai)).norm_squared();
    }
    // n ≥ 5 poses here, so 3n − 9 ≥ 6.
    let sigma2 = ssr / (3 * a.len()).saturating_sub(9).max(1) as f64;
    let cov = jtj.try_inverse().map(|m| m * sigma2).unwrap_or_else(|| SMatrix::from_element(f64::INFINITY));
    (cov.fixed_view::<6, 6>(0, 0).into_owned(), cov.fixed_view::<3, 3>(6, 6).into_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closure_jacobian_matches_central_differences() {
        let x = rigid(&rotation_exp(&Vector3::new(1.2, -0.4, 2.1)), &Vector3::new(150.0, -220.0, -1450.0));
        let y = rigid(&rotation_exp(&Vector3::new(-0.3, 0.5, 0.2)), &Vector3::new(12.0, -35.0, 22.0));
        let a = rigid(&rotation_exp(&Vector3::new(0.4, 2.2, -0.6)), &Vector3::new(60.0, -40.0, -1480.0));
        let b = rigid_inverse(&x) * a * y;
        let j = closure_jacobian(&b, &x, &y);
        let plus = |m: &Matrix4<f64>, d: &SVector<f64, 12>, k: usize| {
            let (w, t) = (d.fixed_rows::<3>(6 * k).into_owned(), d.fixed_rows::<3>(6 * k + 3).into_owned());
            rigid(&(rotation_of(m) * rotation_exp(&w)), &(translation_of(m) + t))
        };
        for col in 0..12 {
            let d = SVector::<f64, 12>::ith(col, 1e-6);
            let up = closure(&a, &b, &plus(&x, &d, 0), &plus(&y, &d, 1));
            let down = closure(&a, &b, &plus(&x, &-d, 0), &plus(&y, &-d, 1));
            let fd = (up - down) / 2e-6;
            assert!((fd - j.column(col)).norm() < 1e-5 * (1.0 + fd.norm()), "column {col}: {fd} vs {}", j.column(col));
        }
    }
}
