//! Linear Kalman filter with the Joseph-form covariance update (Bucy & Joseph 1968).

use super::{innovation_stats, symmetrize, Update};
use crate::error::FilterError;
use crate::models::{MotionModel, Position};
use crate::{Matrix, Nanos, Vector};

#[derive(Debug, Clone, PartialEq)]
pub struct KalmanFilter<const N: usize> {
    pub x: Vector<N>,
    pub p: Matrix<N, N>,
}

impl<const N: usize> KalmanFilter<N> {
    pub fn new(x: Vector<N>, p: Matrix<N, N>) -> Self {
        Self { x, p }
    }

    /// x ← F x,  P ← F P F' + Q.
    pub fn predict(&mut self, f: &Matrix<N, N>, q: &Matrix<N, N>) {
        self.x = f * self.x;
        self.p = f * self.p * f.transpose() + q;
        symmetrize(&mut self.p);
    }

    /// Predict over `dt_ns` with a motion model.
    #[inline]
    pub fn predict_model(&mut self, model: &dyn MotionModel<N>, dt_ns: Nanos) {
        self.x = model.predict_state(&self.x, dt_ns);
        self.p = model.predict_covariance(&self.p, dt_ns);
        symmetrize(&mut self.p);
    }

    /// Predict over [t0, t1] of absolute time (a model with a q schedule reads it there).
    #[inline]
    pub fn predict_model_over(&mut self, model: &dyn MotionModel<N>, t0_ns: Nanos, t1_ns: Nanos) {
        self.x = model.predict_state(&self.x, t1_ns - t0_ns);
        self.p = model.predict_covariance_over(&self.p, t0_ns, t1_ns);
        symmetrize(&mut self.p);
    }

    /// z = [I₃ 0] x + v: the first three states (the tip position) measured directly.
    /// On error the filter is unchanged.
    #[inline]
    pub fn update_position(&mut self, z: &Vector<3>, r: &Matrix<3, 3>) -> Result<Update<N, 3>, FilterError> {
        let (pht, hpht, nu) = position_products(&self.x, &self.p, z);
        joseph_in_place(&mut self.x, &mut self.p, &nu, &Position::matrix::<N>(), &pht, &hpht, r)
    }

    /// z = H x + v, v ~ N(0, R). On error the filter is unchanged.
    pub fn update<const M: usize>(
        &mut self,
        z: &Vector<M>,
        h: &Matrix<M, N>,
        r: &Matrix<M, M>,
    ) -> Result<Update<N, M>, FilterError> {
        let nu = z - h * self.x;
        let pht = self.p * h.transpose();
        let hpht = h * pht;
        joseph_in_place(&mut self.x, &mut self.p, &nu, h, &pht, &hpht, r)
    }
}

/// One Joseph-form update given the innovation ν = z − h(x̂) and the (linearised) H:
/// S = H P H' + R,  K = P H' S⁻¹,  x ← x + K ν,  P ← (I − K H) P (I − K H)' + K R K'.
///
/// The Joseph product is expanded exactly, for any gain K, as P − K (P H')' − W K' with
/// W = P H' − K S (zero for the optimal K up to rounding: the term that keeps the form stable):
/// only N×M-wide factors appear, H P = (P H')' is reused, and the result is symmetric, so only
/// its upper triangle is computed (≈ 60 % fewer flops than the textbook product for N = 6, M = 3).
pub fn joseph_update<const N: usize, const M: usize>(
    x: &Vector<N>,
    p: &Matrix<N, N>,
    nu: &Vector<M>,
    h: &Matrix<M, N>,
    r: &Matrix<M, M>,
) -> Result<(Vector<N>, Matrix<N, N>, Update<N, M>), FilterError> {
    let pht = p * h.transpose();
    let hpht = h * pht;
    let (mut x, mut p) = (*x, *p);
    let up = joseph_in_place(&mut x, &mut p, nu, h, &pht, &hpht, r)?;
    Ok((x, p, up))
}

/// The Joseph update for H = [I₃ 0] (the tip position measured directly): P H' and H P H' are
/// then blocks of P, so the two widest products are skipped. Same result as [`joseph_update`].
pub fn joseph_update_position<const N: usize>(
    x: &Vector<N>,
    p: &Matrix<N, N>,
    z: &Vector<3>,
    r: &Matrix<3, 3>,
) -> Result<(Vector<N>, Matrix<N, N>, Update<N, 3>), FilterError> {
    let (pht, hpht, nu) = position_products(x, p, z);
    let (mut x, mut p) = (*x, *p);
    let up = joseph_in_place(&mut x, &mut p, &nu, &Position::matrix::<N>(), &pht, &hpht, r)?;
    Ok((x, p, up))
}

/// P H', H P H' and ν for H = [I₃ 0]: the first three columns of P, its leading 3×3 block, z − x₀..₃.
#[inline(always)]
fn position_products<const N: usize>(x: &Vector<N>, p: &Matrix<N, N>, z: &Vector<3>) -> (Matrix<N, 3>, Matrix<3, 3>, Vector<3>) {
    let pc = &p.data.0;
    let pht = Matrix::<N, 3>::from_data(nalgebra::ArrayStorage([pc[0], pc[1], pc[2]]));
    let hpht = Matrix::<3, 3>::from_fn(|i, j| pc[j][i]);
    (pht, hpht, Vector::<3>::new(z[0] - x[0], z[1] - x[1], z[2] - x[2]))
}

/// The update of [`joseph_update`] written into `x` and `p`, on the column arrays of the fixed-size
/// matrices (every loop bound a constant: no index checks, the M = 3 loops unrolled). `x` and `p`
/// are only written once S has a Cholesky factor, so on error they are unchanged.
#[inline(always)]
fn joseph_in_place<const N: usize, const M: usize>(
    x: &mut Vector<N>,
    p: &mut Matrix<N, N>,
    nu: &Vector<M>,
    h: &Matrix<M, N>,
    pht: &Matrix<N, M>,
    hpht: &Matrix<M, M>,
    r: &Matrix<M, M>,
) -> Result<Update<N, M>, FilterError> {
    let s = hpht + r;
    let (chol, nis, ll) = innovation_stats(nu, &s)?;
    // K = P H' S⁻¹  ⇔  S K' = H P'  (S symmetric): row i of K from row i of P H'.
    let k = chol.solve_rows(pht);
    let (kc, pc, sc) = (&k.data.0, &pht.data.0, &s.data.0);
    // x ← x + K ν and W = P H' − K S, by columns (the loops over the N rows vectorize).
    let mut d = [0.0f64; N];
    for m in 0..M {
        for (di, kmi) in d.iter_mut().zip(&kc[m]) {
            *di += kmi * nu[m];
        }
    }
    for (xi, di) in x.iter_mut().zip(&d) {
        *xi += di;
    }
    let mut w = *pc;
    for (m, wm) in w.iter_mut().enumerate() {
        let mut ks = [0.0f64; N];
        for j in 0..M {
            for (v, kji) in ks.iter_mut().zip(&kc[j]) {
                *v += kji * sc[m][j];
            }
        }
        for (v, u) in wm.iter_mut().zip(&ks) {
            *v -= u;
        }
    }
    // P ← P − K (P H')' − W K', column c from row c of P H' and of K: whole columns (they
    // vectorize), of which the upper triangle is kept and mirrored (the product is symmetric).
    let pm = &mut p.data.0;
    for c in 0..N {
        let mut col = [0.0f64; N];
        for m in 0..M {
            let (a, b) = (pc[m][c], kc[m][c]);
            for (v, (kr, wr)) in col.iter_mut().zip(kc[m].iter().zip(&w[m])) {
                *v += kr * a + wr * b;
            }
        }
        for row in 0..c + 1 {
            pm[c][row] -= col[row];
        }
    }
    for c in 0..N {
        for row in 0..c {
            pm[row][c] = pm[c][row];
        }
    }
    Ok(Update { innovation: *nu, innovation_cov: s, nis, log_likelihood: ll, gain: k, h: *h })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::ConstantVelocity;

    #[test]
    fn scalar_update_matches_hand_computation() {
        let mut kf = KalmanFilter::<1>::new(Vector::<1>::new(0.0), Matrix::<1, 1>::new(4.0));
        let up = kf.update(&Vector::<1>::new(2.0), &Matrix::<1, 1>::new(1.0), &Matrix::<1, 1>::new(1.0)).unwrap();
        // K = 4/5, x = 1.6, P = (1/5)² 4 + (4/5)² 1 = 0.8
        assert!((kf.x[0] - 1.6).abs() < 1e-15);
        assert!((kf.p[(0, 0)] - 0.8).abs() < 1e-15);
        assert!((up.nis - 4.0 / 5.0).abs() < 1e-15);
        let ll = -0.5 * (0.8 + 5f64.ln() + (2.0 * std::f64::consts::PI).ln());
        assert!((up.log_likelihood - ll).abs() < 1e-14);
    }

    #[test]
    fn regrouped_joseph_equals_the_textbook_product() {
        let a = Matrix::<6, 6>::from_fn(|i, j| ((i * 5 + j * 3) % 7) as f64 - 3.0 + if i == j { 8.0 } else { 0.0 });
        let p = a * a.transpose();
        let h = Matrix::<3, 6>::from_fn(|i, j| ((i + 2 * j) % 5) as f64 * 0.3 - 0.4);
        let r = Matrix::<3, 3>::new(0.5, 0.1, 0.0, 0.1, 0.4, 0.05, 0.0, 0.05, 0.3);
        let (_, got, up) = joseph_update(&Vector::<6>::zeros(), &p, &Vector::<3>::new(1.0, -2.0, 0.5), &h, &r).unwrap();
        let ikh = Matrix::<6, 6>::identity() - up.gain * h;
        let want = ikh * p * ikh.transpose() + up.gain * r * up.gain.transpose();
        assert!((got - want).abs().max() < 1e-12 * want.abs().max(), "{}", (got - want).abs().max());

        let z = Vector::<3>::new(1.0, -2.0, 0.5);
        let x = Vector::<6>::from_fn(|i, _| i as f64);
        let hp = Position::matrix::<6>();
        let (xa, pa, ua) = joseph_update(&x, &p, &(z - hp * x), &hp, &r).unwrap();
        let (xb, pb, ub) = joseph_update_position(&x, &p, &z, &r).unwrap();
        assert!((xa - xb).abs().max() < 1e-12 && (pa - pb).abs().max() < 1e-12 * pa.abs().max());
        assert!((ua.nis - ub.nis).abs() < 1e-12 && ua.h == ub.h);
    }

    #[test]
    fn rejected_update_leaves_filter_untouched() {
        let mut kf = KalmanFilter::<6>::new(Vector::<6>::zeros(), Matrix::<6, 6>::zeros());
        let before = kf.clone();
        let h = Matrix::<3, 6>::identity();
        let r = Matrix::<3, 3>::zeros(); // S = 0: not PD
        assert!(matches!(kf.update(&Vector::<3>::zeros(), &h, &r), Err(FilterError::InnovationNotPositiveDefinite { .. })));
        assert_eq!(kf, before);
    }

    #[test]
    fn two_half_predicts_equal_one_whole() {
        let m = ConstantVelocity::new(50.0);
        let x0 = Vector::<6>::new(1.0, 2.0, 3.0, 10.0, -5.0, 0.5);
        let mut a = KalmanFilter::new(x0, Matrix::<6, 6>::identity());
        let mut b = a.clone();
        a.predict_model(&m, 20_000_000);
        b.predict_model(&m, 8_000_000);
        b.predict_model(&m, 12_000_000);
        assert!((a.x - b.x).abs().max() < 1e-12);
        assert!((a.p - b.p).abs().max() < 1e-12);
    }
}
