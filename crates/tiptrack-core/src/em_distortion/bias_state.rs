//! Bias as state (fusion-math.md §6 "augment the state with the bias", §1.2 cross-covariances): a
//! random-walk bias per coil, updated by a Schmidt-consider KF from (EM − optically predicted).
//!
//! Model, per coil, EM frame:
//!
//! ```text
//! b(t') = b(t) + w_b,          w_b ~ N(0, q_b (t' − t) I)                         (random walk)
//! d     = z_EM − p̂_opt = b + v_EM − e_o,     e_o = p̂_opt − p  (optical prediction error)
//! ν     = d − b̂ = −e_b − e_o + v_EM,     e_b = b̂ − b
//! S     = P_b + P_o + C_bo + C_bo' + R_EM,   C_bo = E[e_b e_o']
//! K     = (P_b + C_bo) S⁻¹,      b̂⁺ = b̂ + K ν
//! e_b⁺  = (I − K) e_b − K e_o + K v_EM
//! P_b⁺  = (I−K) P_b (I−K)' + K (P_o + R_EM) K' − (I−K) C_bo K' − K C_bo' (I−K)'   (Joseph form)
//! ```
//!
//! **Choice: consider (Schmidt) update + gain returned, rather than putting the bias in the optical
//! track's state.** The optical track stays a separate local track (the patent's architecture,
//! Eq. 5 fusion); the residual does not update it (it is not a measurement of the optical track, and
//! letting it pull the optical state would double-count the optical frame in fusion). What makes
//! the fusion exact is the cross-covariance between the bias error and every other local track's
//! error, and that needs exactly the gain: for any track j with error e_j,
//!
//! ```text
//! E[e_b⁺ e_j'] = (I − K) E[e_b e_j'] − K E[e_o e_j'],     E[e_o e_j'] = H_o P_xj
//! ```
//!
//! ([`cross_after_update`]), the same (I − K_iH_i) P_ij step as fusion-math.md §1.2 with "H" on the
//! joint state [x_opt; b] equal to [H_o, I] and the x rows of the gain zero. The test
//! `consider_update_equals_augmented_joseph_with_zero_state_gain` checks that identity. Between
//! events b's error gains w_b (independent of everything) and the optical error propagates as
//! e_x ← Φ e_x − w_x, so E[e_b e_x'] ← E[e_b e_x'] Φ'. An equivalent alternative is a full augmented
//! state [x; b] in the fusion center; that costs a 9–12-D KF per coil instead of a 3-D one.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use super::mahalanobis3;
use crate::time::seconds;
use crate::Nanos;

/// Random-walk bias of one coil, with its covariance.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BiasState {
    /// Time of the estimate (ns).
    pub t: Nanos,
    /// b̂ (mm, EM frame).
    pub b: Vector3<f64>,
    /// P_b (mm²).
    pub p: Matrix3<f64>,
    /// Random-walk intensity q_b (mm²/s): Var[b(t+Δ) − b(t)] = q_b Δ per axis.
    pub q_b: f64,
}

/// What one update did: the estimator needs the gain to carry the cross-covariances.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BiasUpdate {
    /// K: b̂⁺ = b̂ + K ν. The gain on the optical prediction error e_o is −K.
    pub gain: Matrix3<f64>,
    /// ν = z_EM − p̂_opt − b̂.
    pub innovation: Vector3<f64>,
    /// S = Cov(ν).
    pub s: Matrix3<f64>,
    /// ν' S⁻¹ ν ~ χ²(3).
    pub nis: f64,
}

/// Why an update was refused (the state is unchanged).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum BiasError {
    /// S not positive definite, or non-finite input.
    #[error("innovation covariance not positive definite or non-finite input")]
    Degenerate,
}

impl BiasState {
    /// A bias with prior b0 ~ N(b0, σ0² I) at time t.
    pub fn new(t: Nanos, b0: Vector3<f64>, sigma0: f64, q_b: f64) -> Self {
        BiasState { t, b: b0, p: Matrix3::identity() * sigma0 * sigma0, q_b }
    }

    /// Random-walk prediction to `t` (never backwards: an earlier `t` is a no-op).
    pub fn predict(&mut self, t: Nanos) {
        if t > self.t {
            self.p += Matrix3::identity() * (self.q_b * seconds(t - self.t));
            self.t = t;
        }
    }

    /// Prediction to `t` for a coil that also moved by `moved_mm` since the last update through a
    /// field (caution: a random walk is overconfident on a moving coil, see [`SmoothBiasState`]) with
    /// prior σ_p (mm) and length scale ℓ (mm) (the map's prior): besides q_b Δt the bias
    /// gains the variance of a GP increment, Var[b(x') − b(x)] = 2σ_p² (1 − exp(−d²/2ℓ²)) per axis.
    pub fn predict_moved(&mut self, t: Nanos, moved_mm: f64, prior_sigma: f64, length: f64) {
        self.predict(t);
        let inc = 2.0 * prior_sigma * prior_sigma * (1.0 - (-moved_mm * moved_mm / (2.0 * length * length)).exp());
        if inc.is_finite() {
            self.p += Matrix3::identity() * inc;
        }
    }

    /// The innovation ν = d − b̂ and S for residual d = z_EM − p̂_opt (see module docs), without
    /// updating: for gating before [`BiasState::update`].
    pub fn innovation(
        &self,
        z_em: &Vector3<f64>,
        r_em: &Matrix3<f64>,
        p_opt: &Vector3<f64>,
        cov_opt: &Matrix3<f64>,
        cross_bo: &Matrix3<f64>,
    ) -> (Vector3<f64>, Matrix3<f64>) {
        let nu = z_em - p_opt - self.b;
        let s = self.p + cov_opt + cross_bo + cross_bo.transpose() + r_em;
        (nu, 0.5 * (s + s.transpose()))
    }

    /// Consider-KF update (module docs) from one EM sample `z_em` (covariance `r_em`) against the
    /// optically predicted coil position `p_opt` (covariance `cov_opt`, both EM frame, same time as
    /// the state; call [`BiasState::predict`] first), with `cross_bo` = E[e_b e_o'] (zero if the bias
    /// never saw this optical track; in general P_bx H_o').
    pub fn update(
        &mut self,
        z_em: &Vector3<f64>,
        r_em: &Matrix3<f64>,
        p_opt: &Vector3<f64>,
        cov_opt: &Matrix3<f64>,
        cross_bo: &Matrix3<f64>,
    ) -> Result<BiasUpdate, BiasError> {
        let (nu, s) = self.innovation(z_em, r_em, p_opt, cov_opt, cross_bo);
        let chol = nalgebra::Cholesky::new(s).ok_or(BiasError::Degenerate)?;
        let nis = mahalanobis3(&nu, &s).ok_or(BiasError::Degenerate)?;
        // K = (P_b + C_bo) S⁻¹ = ((S⁻¹ (P_b + C_bo)'))'.
        let k = chol.solve(&(self.p + cross_bo).transpose()).transpose();
        let i_k = Matrix3::identity() - k;
        let p = i_k * self.p * i_k.transpose() + k * (cov_opt + r_em) * k.transpose()
            - i_k * cross_bo * k.transpose()
            - k * cross_bo.transpose() * i_k.transpose();
        let b = self.b + k * nu;
        if !b.iter().chain(p.iter()).all(|x| x.is_finite()) {
            return Err(BiasError::Degenerate);
        }
        self.b = b;
        self.p = 0.5 * (p + p.transpose());
        Ok(BiasUpdate { gain: k, innovation: nu, s, nis })
    }

    /// Covariance inflation by `factor` ≥ 1 (what a change detector's "inflate" asks for). The
    /// caller must scale the bias rows of its cross-covariances by √factor to stay positive
    /// semi-definite (or, conservatively, leave them).
    pub fn inflate(&mut self, factor: f64) {
        self.p *= factor.max(1.0);
    }

    /// Reset to the prior N(b0, σ0² I): the bias forgets everything, its cross-covariances become 0.
    pub fn reset(&mut self, b0: Vector3<f64>, sigma0: f64) {
        self.b = b0;
        self.p = Matrix3::identity() * sigma0 * sigma0;
    }
}

/// Cross-covariance of the bias with any track j after a [`BiasState::update`] with gain `k`:
/// E[e_b⁺ e_j'] = (I − K) E[e_b e_j'] − K E[e_o e_j'] (module docs). `p_bj` = E[e_b e_j'] before,
/// `p_oj` = E[e_o e_j'] = H_o P_xj (for j = the optical track itself, H_o P_xx).
pub fn cross_after_update<const N: usize>(
    k: &Matrix3<f64>,
    p_bj: &SMatrix<f64, 3, N>,
    p_oj: &SMatrix<f64, 3, N>,
) -> SMatrix<f64, 3, N> {
    (Matrix3::identity() - k) * p_bj - k * p_oj
}

/// Smooth bias for a coil that moves through a spatially smooth field: per axis a Matérn-3/2 GP
/// in path length s (state-space form, Hartikainen & Särkkä, MLSP 2010; Särkkä, Solin & Hartikainen,
/// IEEE SPM 30(4) 2013), state a = [b (3); ∂b/∂s (3)], plus the time random walk of [`BiasState`].
///
/// ```text
/// λ = √3/ℓ,  Φ(Δs) = e^{−λΔs} [1 + λΔs, Δs; −λ²Δs, 1 − λΔs],   P∞ = diag(σ², λ²σ²)
/// Q(Δs) = P∞ − Φ P∞ Φ'   (+ q_b Δt on b)                     H = [I 0]
/// ```
///
/// Why: a 3-D random walk has independent increments, a smooth field does not (the gradient persists
/// along the path, so the bias drifts linearly), and a random walk with the field's small-scale
/// increment variance is overconfident on a moving coil (the pipeline test measures ANEES ≈ 21
/// against [2.54, 3.50]; this state: ≈ 3.0 on fields from its prior, ≈ 2.3–2.6, conservative, on
/// smoother SE fields). Feed Δs from a filtered optical track (speed × Δt): differences of raw
/// fixes add |Δnoise| to every step and make the filter conservative. The update, gain and cross-covariance rules are those of [`BiasState`]
/// with H = [I 0] (module docs): K = (P H' + C_ao) S⁻¹, E[e_a⁺ e_j'] = (I − KH) E[e_a e_j'] − K E[e_o e_j'].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SmoothBiasState {
    /// Time of the estimate (ns).
    pub t: Nanos,
    /// [b̂ (mm); ∂b/∂s (mm/mm)].
    pub a: SVector<f64, 6>,
    /// Cov(a).
    pub p: SMatrix<f64, 6, 6>,
    /// Field prior σ per axis (mm).
    pub sigma: f64,
    /// Field length scale ℓ (mm).
    pub length: f64,
    /// Time random walk intensity q_b (mm²/s) on b.
    pub q_b: f64,
}

/// What one [`SmoothBiasState::update`] did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SmoothBiasUpdate {
    /// K (6×3).
    pub gain: SMatrix<f64, 6, 3>,
    /// ν = z_EM − p̂_opt − b̂.
    pub innovation: Vector3<f64>,
    /// S = Cov(ν).
    pub s: Matrix3<f64>,
    /// ν' S⁻¹ ν ~ χ²(3).
    pub nis: f64,
}

impl SmoothBiasState {
    /// Prior: b ~ N(0, σ² I), ∂b/∂s ~ N(0, λ²σ² I) (the stationary Matérn-3/2 state).
    pub fn new(t: Nanos, sigma: f64, length: f64, q_b: f64) -> Self {
        let lam = 3f64.sqrt() / length;
        let mut p = SMatrix::<f64, 6, 6>::zeros();
        for i in 0..3 {
            p[(i, i)] = sigma * sigma;
            p[(i + 3, i + 3)] = lam * lam * sigma * sigma;
        }
        SmoothBiasState { t, a: SVector::zeros(), p, sigma, length, q_b }
    }

    /// b̂ and its covariance.
    pub fn bias(&self) -> (Vector3<f64>, Matrix3<f64>) {
        (self.a.fixed_rows::<3>(0).into_owned(), self.p.fixed_view::<3, 3>(0, 0).into_owned())
    }

    /// Transition Φ(Δs) (6×6), ordered [b; ∂b/∂s].
    pub fn transition(&self, ds: f64) -> SMatrix<f64, 6, 6> {
        let lam = 3f64.sqrt() / self.length;
        let e = (-lam * ds).exp();
        let (f11, f12, f21, f22) = (e * (1.0 + lam * ds), e * ds, -e * lam * lam * ds, e * (1.0 - lam * ds));
        let mut f = SMatrix::<f64, 6, 6>::zeros();
        for i in 0..3 {
            f[(i, i)] = f11;
            f[(i, i + 3)] = f12;
            f[(i + 3, i)] = f21;
            f[(i + 3, i + 3)] = f22;
        }
        f
    }

    /// Predict to `t` after the coil moved a path length `ds` (mm) (≥ 0; e.g. |Δ optical position|).
    /// Returns Φ so that the caller can propagate cross-covariances, E[e_a e_j'] ← Φ E[e_a e_j'] Φ_j'.
    pub fn predict(&mut self, t: Nanos, ds: f64) -> SMatrix<f64, 6, 6> {
        let ds = if ds.is_finite() { ds.max(0.0) } else { 0.0 };
        let f = self.transition(ds);
        let lam = 3f64.sqrt() / self.length;
        let mut p_inf = SMatrix::<f64, 6, 6>::zeros();
        for i in 0..3 {
            p_inf[(i, i)] = self.sigma * self.sigma;
            p_inf[(i + 3, i + 3)] = lam * lam * self.sigma * self.sigma;
        }
        let q = p_inf - f * p_inf * f.transpose();
        self.a = f * self.a;
        self.p = f * self.p * f.transpose() + q;
        if t > self.t {
            let dq = self.q_b * seconds(t - self.t);
            for i in 0..3 {
                self.p[(i, i)] += dq;
            }
            self.t = t;
        }
        self.p = 0.5 * (self.p + self.p.transpose());
        f
    }

    /// ν and S for residual z_EM − p̂_opt; `cross_ao` = E[e_a e_o'] (6×3).
    pub fn innovation(
        &self,
        z_em: &Vector3<f64>,
        r_em: &Matrix3<f64>,
        p_opt: &Vector3<f64>,
        cov_opt: &Matrix3<f64>,
        cross_ao: &SMatrix<f64, 6, 3>,
    ) -> (Vector3<f64>, Matrix3<f64>) {
        let (b, p_bb) = self.bias();
        let c_bo = cross_ao.fixed_view::<3, 3>(0, 0).into_owned();
        let s = p_bb + cov_opt + c_bo + c_bo.transpose() + r_em;
        (z_em - p_opt - b, 0.5 * (s + s.transpose()))
    }

    /// Consider-KF update (as [`BiasState::update`], H = [I 0]).
    pub fn update(
        &mut self,
        z_em: &Vector3<f64>,
        r_em: &Matrix3<f64>,
        p_opt: &Vector3<f64>,
        cov_opt: &Matrix3<f64>,
        cross_ao: &SMatrix<f64, 6, 3>,
    ) -> Result<SmoothBiasUpdate, BiasError> {
        let (nu, s) = self.innovation(z_em, r_em, p_opt, cov_opt, cross_ao);
        let chol = nalgebra::Cholesky::new(s).ok_or(BiasError::Degenerate)?;
        let nis = mahalanobis3(&nu, &s).ok_or(BiasError::Degenerate)?;
        let pht: SMatrix<f64, 6, 3> = self.p.fixed_view::<6, 3>(0, 0).into_owned() + cross_ao;
        let k: SMatrix<f64, 6, 3> = chol.solve(&pht.transpose()).transpose();
        let mut kh = SMatrix::<f64, 6, 6>::zeros();
        kh.fixed_view_mut::<6, 3>(0, 0).copy_from(&k);
        let i_kh = SMatrix::<f64, 6, 6>::identity() - kh;
        let p = i_kh * self.p * i_kh.transpose() + k * (cov_opt + r_em) * k.transpose()
            - i_kh * cross_ao * k.transpose()
            - k * cross_ao.transpose() * i_kh.transpose();
        let a = self.a + k * nu;
        if !a.iter().chain(p.iter()).all(|x| x.is_finite()) {
            return Err(BiasError::Degenerate);
        }
        self.a = a;
        self.p = 0.5 * (p + p.transpose());
        Ok(SmoothBiasUpdate { gain: k, innovation: nu, s, nis })
    }

    /// Inflate the covariance by `factor` ≥ 1.
    pub fn inflate(&mut self, factor: f64) {
        self.p *= factor.max(1.0);
    }

    /// Reset to the stationary prior (cross-covariances become 0).
    pub fn reset(&mut self) {
        *self = SmoothBiasState::new(self.t, self.sigma, self.length, self.q_b);
    }
}

/// Cross-covariance of the smooth bias state with any track j after an update with gain `k`:
/// E[e_a⁺ e_j'] = (I − K H) E[e_a e_j'] − K E[e_o e_j'], H = [I 0].
pub fn smooth_cross_after_update<const N: usize>(
    k: &SMatrix<f64, 6, 3>,
    p_aj: &SMatrix<f64, 6, N>,
    p_oj: &SMatrix<f64, 3, N>,
) -> SMatrix<f64, 6, N> {
    p_aj - k * p_aj.fixed_rows::<3>(0) - k * p_oj
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stats::average_chi2_band;
    use nalgebra::{Matrix6, SMatrix, Vector6};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    fn g3(rng: &mut ChaCha8Rng, s: f64) -> Vector3<f64> {
        Vector3::from_fn(|_, _| StandardNormal.sample(rng)) * s
    }

    #[test]
    fn consider_update_equals_augmented_joseph_with_zero_state_gain() {
        // Joint state [x (3); b (3)], H = [I I], gain [0; K]: the Joseph update of the joint
        // covariance must equal (P_b⁺, cross_after_update) of the 3-D consider filter.
        let a = SMatrix::<f64, 6, 6>::from_fn(|i, j| ((i * 7 + j * 3) % 5) as f64 * 0.1 + if i == j { 1.0 } else { 0.0 });
        let p_joint: Matrix6<f64> = a * a.transpose() * 0.3;
        let p_xx = p_joint.fixed_view::<3, 3>(0, 0).into_owned();
        let p_bx = p_joint.fixed_view::<3, 3>(3, 0).into_owned();
        let p_bb = p_joint.fixed_view::<3, 3>(3, 3).into_owned();
        let r = Matrix3::identity() * 0.2;
        let mut st = BiasState { t: 0, b: Vector3::zeros(), p: p_bb, q_b: 0.0 };
        let u = st.update(&Vector3::new(1.0, 2.0, 3.0), &r, &Vector3::zeros(), &p_xx, &p_bx).unwrap();
        let h = SMatrix::<f64, 3, 6>::from_fn(|i, j| if j % 3 == i { 1.0 } else { 0.0 });
        let mut k6 = SMatrix::<f64, 6, 3>::zeros();
        k6.fixed_view_mut::<3, 3>(3, 0).copy_from(&u.gain);
        let i_kh = Matrix6::identity() - k6 * h;
        let joseph = i_kh * p_joint * i_kh.transpose() + k6 * r * k6.transpose();
        let s_joint = h * p_joint * h.transpose() + r;
        assert!((s_joint - u.s).norm() < 1e-12);
        assert!((joseph.fixed_view::<3, 3>(3, 3) - st.p).norm() < 1e-12);
        let cross = cross_after_update(&u.gain, &p_bx, &p_xx);
        assert!((joseph.fixed_view::<3, 3>(3, 0) - cross).norm() < 1e-12);
        // The consider gain is the b rows of the optimal joint gain.
        let k_opt = p_joint * h.transpose() * s_joint.try_inverse().unwrap();
        assert!((k_opt.fixed_view::<3, 3>(3, 0) - u.gain).norm() < 1e-12);
    }

    /// Optical local track (position random walk, KF) + bias consider filter + exact cross-cov:
    /// the joint [e_x; e_b] NEES over M runs is inside its χ²(6) band. The same runs with the
    /// cross-covariance ignored (C_bo = 0, P_bx = 0) are not.
    fn joint_runs(m: u64, exact: bool) -> (f64, f64) {
        let (q_x, q_b) = (400.0, 0.5); // mm²/s
        let (r_op, r_em) = (Matrix3::identity() * 0.04, Matrix3::identity() * 0.16);
        let dt_em = 4_166_667;
        let (mut sum6, mut sum3) = (0.0, 0.0);
        for seed in 0..m {
            let mut rng = ChaCha8Rng::seed_from_u64(1000 + seed);
            let mut p = Vector3::zeros();
            let mut b = g3(&mut rng, 2.0);
            let mut x = p + g3(&mut rng, 0.2);
            let mut p_x = r_op;
            let mut st = BiasState::new(0, Vector3::zeros(), 2.0, q_b);
            let mut p_bx = Matrix3::zeros();
            let mut t = 0;
            for step in 1..=240 {
                t += dt_em;
                let s = seconds(dt_em);
                p += g3(&mut rng, (q_x * s).sqrt());
                b += g3(&mut rng, (q_b * s).sqrt());
                p_x += Matrix3::identity() * q_x * s;
                st.predict(t);
                if step % 4 == 0 {
                    // Optical update of the optical local track: P_bx ← P_bx (I − K_o)'.
                    let z = p + g3(&mut rng, 0.2);
                    let k_o = p_x * (p_x + r_op).try_inverse().unwrap();
                    x += k_o * (z - x);
                    p_x = (Matrix3::identity() - k_o) * p_x * (Matrix3::identity() - k_o).transpose() + k_o * r_op * k_o.transpose();
                    p_bx *= (Matrix3::identity() - k_o).transpose();
                }
                // EM sample against the optical track's estimate x (error e_o = x − p, cov P_x).
                let z_em = p + b + g3(&mut rng, 0.4);
                let u = st.update(&z_em, &r_em, &x, &p_x, &p_bx).unwrap();
                if exact {
                    p_bx = cross_after_update(&u.gain, &p_bx, &p_x);
                }
            }
            let e = Vector6::new(x.x - p.x, x.y - p.y, x.z - p.z, st.b.x - b.x, st.b.y - b.y, st.b.z - b.z);
            let mut pj = Matrix6::zeros();
            pj.fixed_view_mut::<3, 3>(0, 0).copy_from(&p_x);
            pj.fixed_view_mut::<3, 3>(3, 0).copy_from(&p_bx);
            pj.fixed_view_mut::<3, 3>(0, 3).copy_from(&p_bx.transpose());
            pj.fixed_view_mut::<3, 3>(3, 3).copy_from(&st.p);
            sum6 += crate::stats::nees(&e, &pj).unwrap();
            sum3 += mahalanobis3(&(st.b - b), &st.p).unwrap();
        }
        (sum6 / m as f64, sum3 / m as f64)
    }

    #[test]
    fn joint_nees_with_exact_cross_covariance_is_consistent() {
        let m = 200;
        let (l6, h6) = average_chi2_band(m as usize, 6, 0.95);
        let (l3, h3) = average_chi2_band(m as usize, 3, 0.95);
        let (a6, a3) = joint_runs(m, true);
        let (i6, i3) = joint_runs(m, false);
        eprintln!(
            "bias_state: exact cross-cov: joint ANEES {a6:.3} in [{l6:.3}, {h6:.3}], bias ANEES {a3:.3} in [{l3:.3}, {h3:.3}]; \
             cross-cov ignored: joint {i6:.3}, bias {i3:.3}"
        );
        assert!(a6 > l6 && a6 < h6, "joint ANEES {a6} not in [{l6}, {h6}]");
        assert!(a3 > l3 && a3 < h3, "bias ANEES {a3} not in [{l3}, {h3}]");
        // Ignoring it makes the bias overconfident (the joint ANEES, 6.52 here, is just above its band).
        assert!(i3 > h3, "ignoring the cross-covariance no longer shows: bias ANEES {i3}");
    }

    #[test]
    fn smooth_bias_transition_composes_and_update_matches_augmented_joseph() {
        let mut a = SmoothBiasState::new(0, 2.0, 40.0, 0.0);
        let mut b = a;
        a.predict(0, 3.0);
        a.predict(0, 5.0);
        b.predict(0, 8.0);
        // Starting from the stationary prior, P stays stationary whatever the split.
        assert!((a.p - b.p).norm() < 1e-12 && (a.p - SmoothBiasState::new(0, 2.0, 40.0, 0.0).p).norm() < 1e-12);
        assert!((a.transition(3.0) * a.transition(5.0) - a.transition(8.0)).norm() < 1e-12);
        // Joint [x (3); a (6)] with H = [I, I, 0], gain [0; K]: Joseph = consider update + cross rule.
        let m = SMatrix::<f64, 9, 9>::from_fn(|i, j| ((i * 5 + j * 3) % 7) as f64 * 0.05 + if i == j { 1.0 } else { 0.0 });
        let pj = m * m.transpose() * 0.2;
        let p_xx = pj.fixed_view::<3, 3>(0, 0).into_owned();
        let p_ax = pj.fixed_view::<6, 3>(3, 0).into_owned();
        let mut st = SmoothBiasState { p: pj.fixed_view::<6, 6>(3, 3).into_owned(), ..a };
        let r = Matrix3::identity() * 0.2;
        let u = st.update(&Vector3::new(1.0, -1.0, 0.5), &r, &Vector3::zeros(), &p_xx, &p_ax).unwrap();
        let h = SMatrix::<f64, 3, 9>::from_fn(|i, j| if j == i || j == i + 3 { 1.0 } else { 0.0 });
        let mut k9 = SMatrix::<f64, 9, 3>::zeros();
        k9.fixed_view_mut::<6, 3>(3, 0).copy_from(&u.gain);
        let i_kh = SMatrix::<f64, 9, 9>::identity() - k9 * h;
        let joseph = i_kh * pj * i_kh.transpose() + k9 * r * k9.transpose();
        assert!((joseph.fixed_view::<6, 6>(3, 3) - st.p).norm() < 1e-12);
        let cross = smooth_cross_after_update(&u.gain, &p_ax, &p_xx);
        assert!((joseph.fixed_view::<6, 3>(3, 0) - cross).norm() < 1e-12);
        let k_opt = pj * h.transpose() * (h * pj * h.transpose() + r).try_inverse().unwrap();
        assert!((k_opt.fixed_view::<6, 3>(3, 0) - u.gain).norm() < 1e-12);
    }

    #[test]
    fn predict_grows_variance_by_q_dt_and_refuses_bad_input() {
        let mut st = BiasState::new(0, Vector3::zeros(), 1.0, 2.0);
        st.predict(500_000_000);
        assert!((st.p[(0, 0)] - 2.0).abs() < 1e-12);
        st.predict(0);
        assert!((st.p[(0, 0)] - 2.0).abs() < 1e-12);
        let before = st;
        let r = Matrix3::identity();
        assert!(st.update(&Vector3::new(f64::NAN, 0.0, 0.0), &r, &Vector3::zeros(), &r, &Matrix3::zeros()).is_err());
        assert_eq!(st, before);
    }
}
