//! Unscented Kalman filter with scaled sigma points (Wan & van der Merwe 2000; Julier 2002).

use super::{innovation_stats, symmetrize, Update};
use crate::error::FilterError;
use crate::models::{MeasurementModel, MotionModel};
use crate::{Matrix, Nanos, Vector};

/// Scaled sigma points: λ = α²(n + κ) − n, 2n + 1 points x ± columns of chol((n + λ) P).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SigmaPoints {
    pub alpha: f64,
    pub beta: f64,
    pub kappa: f64,
}

impl Default for SigmaPoints {
    /// α = 0.5, β = 2 (optimal for Gaussian priors), κ = 0. A tiny α (1e-3) puts the centre
    /// weight near −10⁶ and loses digits; κ = 3 − n goes negative for n > 3.
    fn default() -> Self {
        Self { alpha: 0.5, beta: 2.0, kappa: 0.0 }
    }
}

impl SigmaPoints {
    pub(crate) fn lambda(&self, n: usize) -> f64 {
        self.alpha * self.alpha * (n as f64 + self.kappa) - n as f64
    }

    /// (Wm, Wc) for the centre point and the common weight of the other 2n points.
    pub(crate) fn weights(&self, n: usize) -> (f64, f64, f64) {
        let l = self.lambda(n);
        let c = n as f64 + l;
        (l / c, l / c + 1.0 - self.alpha * self.alpha + self.beta, 0.5 / c)
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct UnscentedKalmanFilter<const N: usize> {
    pub x: Vector<N>,
    pub p: Matrix<N, N>,
    pub points: SigmaPoints,
    sigmas: Vec<Vector<N>>,
}

impl<const N: usize> UnscentedKalmanFilter<N> {
    pub fn new(x: Vector<N>, p: Matrix<N, N>, points: SigmaPoints) -> Result<Self, FilterError> {
        if !(points.alpha > 0.0) || N as f64 + points.lambda(N) <= 0.0 {
            return Err(FilterError::BadParameter { name: "alpha", value: points.alpha, why: "need alpha > 0 and n + lambda > 0" });
        }
        Ok(Self { x, p, points, sigmas: vec![Vector::<N>::zeros(); 2 * N + 1] })
    }

    fn draw(&mut self) -> Result<(), FilterError> {
        let c = N as f64 + self.points.lambda(N);
        let chol = nalgebra::Cholesky::new(self.p * c).ok_or(FilterError::CovarianceNotPositiveDefinite)?;
        let l = chol.l();
        self.sigmas[0] = self.x;
        for i in 0..N {
            let col = l.column(i);
            self.sigmas[1 + i] = self.x + col;
            self.sigmas[1 + N + i] = self.x - col;
        }
        Ok(())
    }

    /// Sigma points through `f`, then x = Σ Wm χ, P = Σ Wc (χ − x)(χ − x)' + Q.
    pub fn predict(&mut self, f: impl Fn(&Vector<N>) -> Vector<N>, q: &Matrix<N, N>) -> Result<(), FilterError> {
        self.draw()?;
        let (wm0, wc0, w) = self.points.weights(N);
        for s in self.sigmas.iter_mut() {
            *s = f(s);
        }
        let mut x = self.sigmas[0] * wm0;
        for s in &self.sigmas[1..] {
            x += s * w;
        }
        let d0 = self.sigmas[0] - x;
        let mut p = d0 * d0.transpose() * wc0 + q;
        for s in &self.sigmas[1..] {
            let d = s - x;
            p += d * d.transpose() * w;
        }
        symmetrize(&mut p);
        self.x = x;
        self.p = p;
        Ok(())
    }

    pub fn predict_model(&mut self, model: &dyn MotionModel<N>, dt_ns: Nanos) -> Result<(), FilterError> {
        let q = model.process_noise(dt_ns);
        self.predict(|x| model.predict_state(x, dt_ns), &q)
    }

    /// Sigma points drawn from the current (predicted) x, P through h; K = Pxz S⁻¹,
    /// P ← P − K S K'. The effective H reported is Pxz' P⁻¹ (statistical linearisation).
    /// On error the filter is unchanged.
    pub fn update<const M: usize>(
        &mut self,
        z: &Vector<M>,
        model: &dyn MeasurementModel<N, M>,
        r: &Matrix<M, M>,
    ) -> Result<Update<N, M>, FilterError> {
        self.draw()?;
        let (_, wc0, w) = self.points.weights(N);
        let zs: Vec<Vector<M>> = self.sigmas.iter().map(|s| model.h(s)).collect();
        // ẑ = Σ Wm ζ_i; the weights sum to 1, so ẑ = ζ_0 + Σ_{i>0} w (ζ_i ⊖ ζ_0), which keeps
        // wrapped angles right.
        let mut zhat = zs[0];
        for zi in &zs[1..] {
            zhat += model.residual(zi, &zs[0]) * w;
        }
        let mut s = *r;
        let mut pxz = Matrix::<N, M>::zeros();
        for (i, (zi, xi)) in zs.iter().zip(&self.sigmas).enumerate() {
            let wc = if i == 0 { wc0 } else { w };
            let dz = model.residual(zi, &zhat);
            let dx = xi - self.x;
            s += dz * dz.transpose() * wc;
            pxz += dx * dz.transpose() * wc;
        }
        let nu = model.residual(z, &zhat);
        let (chol, nis, ll) = innovation_stats(&nu, &s)?;
        let k = chol.solve(&pxz.transpose()).transpose();
        let h_eff = nalgebra::Cholesky::new(self.p)
            .map(|c| c.solve(&pxz).transpose())
            .ok_or(FilterError::CovarianceNotPositiveDefinite)?;
        let mut p = self.p - k * s * k.transpose();
        symmetrize(&mut p);
        if nalgebra::Cholesky::new(p).is_none() {
            return Err(FilterError::CovarianceNotPositiveDefinite);
        }
        self.x += k * nu;
        self.p = p;
        Ok(Update { innovation: nu, innovation_cov: s, nis, log_likelihood: ll, gain: k, h: h_eff })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::filters::KalmanFilter;
    use crate::models::{ConstantVelocity, Position};

    #[test]
    fn linear_case_equals_the_kalman_filter() {
        let m = ConstantVelocity::new(50.0);
        let p0 = Matrix::<6, 6>::from_diagonal(&Vector::<6>::new(4.0, 4.0, 4.0, 100.0, 100.0, 100.0));
        let x0 = Vector::<6>::new(1.0, 2.0, 3.0, 4.0, 5.0, 6.0);
        let mut kf = KalmanFilter::new(x0, p0);
        let mut ukf = UnscentedKalmanFilter::new(x0, p0, SigmaPoints::default()).unwrap();
        let r = Matrix::<3, 3>::identity() * 0.25;
        let h = Position::matrix::<6>();
        for k in 0..50 {
            let dt = 16_666_667 + (k % 3) * 1_000_000;
            kf.predict_model(&m, dt);
            ukf.predict_model(&m, dt).unwrap();
            let z = Vector::<3>::new(k as f64, (k * k) as f64 * 0.01, -(k as f64));
            let a = kf.update(&z, &h, &r).unwrap();
            let b = ukf.update(&z, &Position, &r).unwrap();
            assert!((a.nis - b.nis).abs() < 1e-8 * a.nis.max(1.0));
            assert!((b.h - h).abs().max() < 1e-8);
        }
        assert!((kf.x - ukf.x).abs().max() < 1e-8);
        assert!((kf.p - ukf.p).abs().max() < 1e-8);
    }
}
