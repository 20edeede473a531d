//! Linear Kalman filter with the Joseph-form covariance update (Bucy & Joseph 1968).

use super::{innovation_stats, symmetrize, Update};
use crate::error::FilterError;
use crate::models::MotionModel;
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
    pub fn predict_model(&mut self, model: &dyn MotionModel<N>, dt_ns: Nanos) {
        self.x = model.predict_state(&self.x, dt_ns);
        self.p = model.predict_covariance(&self.p, dt_ns);
        symmetrize(&mut self.p);
    }

    /// z = H x + v, v ~ N(0, R). On error the filter is unchanged.
    pub fn update<const M: usize>(
        &mut self,
        z: &Vector<M>,
        h: &Matrix<M, N>,
        r: &Matrix<M, M>,
    ) -> Result<Update<N, M>, FilterError> {
        let nu = z - h * self.x;
        let (x, p, up) = joseph_update(&self.x, &self.p, &nu, h, r)?;
        self.x = x;
        self.p = p;
        Ok(up)
    }
}

/// One Joseph-form update given the innovation ν = z − h(x̂) and the (linearised) H:
/// S = H P H' + R,  K = P H' S⁻¹,  x ← x + K ν,  P ← (I − K H) P (I − K H)' + K R K'.
pub fn joseph_update<const N: usize, const M: usize>(
    x: &Vector<N>,
    p: &Matrix<N, N>,
    nu: &Vector<M>,
    h: &Matrix<M, N>,
    r: &Matrix<M, M>,
) -> Result<(Vector<N>, Matrix<N, N>, Update<N, M>), FilterError> {
    let pht = p * h.transpose();
    let s = h * pht + r;
    let (chol, nis, ll) = innovation_stats(nu, &s)?;
    // K = P H' S⁻¹  ⇔  S K' = H P'  (S symmetric).
    let k = chol.solve(&pht.transpose()).transpose();
    let x_new = x + k * nu;
    let a = Matrix::<N, N>::identity() - k * h;
    let mut p_new = a * p * a.transpose() + k * r * k.transpose();
    symmetrize(&mut p_new);
    Ok((x_new, p_new, Update { innovation: *nu, innovation_cov: s, nis, log_likelihood: ll, gain: k, h: *h }))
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
