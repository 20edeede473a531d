//! Measurement models z = h(x) + v for the EKF and UKF (the KF takes H directly).

use crate::{Matrix, Vector};

/// A (possibly nonlinear) measurement function with its Jacobian.
pub trait MeasurementModel<const N: usize, const M: usize>: Send + Sync {
    fn h(&self, x: &Vector<N>) -> Vector<M>;
    /// ∂h/∂x at `x`, for the EKF.
    fn jacobian(&self, x: &Vector<N>) -> Matrix<M, N>;
    /// a − b, with angles wrapped where the model has them.
    fn residual(&self, a: &Vector<M>, b: &Vector<M>) -> Vector<M> {
        a - b
    }
}

/// The first three state components (the tip position), measured directly.
#[derive(Debug, Clone, Copy, Default)]
pub struct Position;

impl Position {
    pub fn matrix<const N: usize>() -> Matrix<3, N> {
        Matrix::<3, N>::from_fn(|i, j| if i == j { 1.0 } else { 0.0 })
    }
}

impl<const N: usize> MeasurementModel<N, 3> for Position {
    fn h(&self, x: &Vector<N>) -> Vector<3> {
        Vector::<3>::new(x[0], x[1], x[2])
    }
    fn jacobian(&self, _x: &Vector<N>) -> Matrix<3, N> {
        Self::matrix::<N>()
    }
}

/// Range (mm), azimuth and elevation (rad) of the tip seen from `origin`.
#[derive(Debug, Clone, Copy)]
pub struct RangeBearing {
    pub origin: Vector<3>,
}

impl<const N: usize> MeasurementModel<N, 3> for RangeBearing {
    fn h(&self, x: &Vector<N>) -> Vector<3> {
        let d = Vector::<3>::new(x[0], x[1], x[2]) - self.origin;
        let rho = d.xy().norm();
        Vector::<3>::new(d.norm(), d.y.atan2(d.x), d.z.atan2(rho))
    }
    fn jacobian(&self, x: &Vector<N>) -> Matrix<3, N> {
        let d = Vector::<3>::new(x[0], x[1], x[2]) - self.origin;
        let (r2, rho2) = (d.norm_squared(), d.x * d.x + d.y * d.y);
        let (r, rho) = (r2.sqrt(), rho2.sqrt());
        let mut j = Matrix::<3, N>::zeros();
        for k in 0..3 {
            j[(0, k)] = d[k] / r;
        }
        j[(1, 0)] = -d.y / rho2;
        j[(1, 1)] = d.x / rho2;
        j[(2, 0)] = -d.x * d.z / (r2 * rho);
        j[(2, 1)] = -d.y * d.z / (r2 * rho);
        j[(2, 2)] = rho / r2;
        j
    }
    fn residual(&self, a: &Vector<3>, b: &Vector<3>) -> Vector<3> {
        let mut d = a - b;
        d[1] = wrap_angle(d[1]);
        d[2] = wrap_angle(d[2]);
        d
    }
}

/// Image-plane position (px) of the tip in a pinhole camera: `point_cam = r · p + t`.
#[derive(Debug, Clone, Copy)]
pub struct Pinhole {
    pub r: Matrix<3, 3>,
    pub t: Vector<3>,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl<const N: usize> MeasurementModel<N, 2> for Pinhole {
    fn h(&self, x: &Vector<N>) -> Vector<2> {
        let c = self.r * Vector::<3>::new(x[0], x[1], x[2]) + self.t;
        Vector::<2>::new(self.fx * c.x / c.z + self.cx, self.fy * c.y / c.z + self.cy)
    }
    fn jacobian(&self, x: &Vector<N>) -> Matrix<2, N> {
        let c = self.r * Vector::<3>::new(x[0], x[1], x[2]) + self.t;
        let dproj = Matrix::<2, 3>::new(
            self.fx / c.z,
            0.0,
            -self.fx * c.x / (c.z * c.z),
            0.0,
            self.fy / c.z,
            -self.fy * c.y / (c.z * c.z),
        );
        let j3 = dproj * self.r;
        Matrix::<2, N>::from_fn(|i, k| if k < 3 { j3[(i, k)] } else { 0.0 })
    }
}

/// Angle to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    let w = a - tau * ((a + std::f64::consts::PI) / tau).floor();
    if w <= -std::f64::consts::PI {
        w + tau
    } else {
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn numeric_jacobian<const N: usize, const M: usize>(m: &dyn MeasurementModel<N, M>, x: &Vector<N>) -> Matrix<M, N> {
        let mut j = Matrix::<M, N>::zeros();
        for k in 0..N {
            let e = 1e-6 * x[k].abs().max(1.0);
            let (mut a, mut b) = (*x, *x);
            a[k] += e;
            b[k] -= e;
            j.set_column(k, &(m.residual(&m.h(&a), &m.h(&b)) / (2.0 * e)));
        }
        j
    }

    #[test]
    fn analytic_jacobians_match_finite_differences() {
        let x = Vector::<6>::new(120.0, -40.0, 75.0, 1.0, 2.0, 3.0);
        let rb = RangeBearing { origin: Vector::<3>::new(10.0, 5.0, -20.0) };
        let d = numeric_jacobian::<6, 3>(&rb, &x) - MeasurementModel::<6, 3>::jacobian(&rb, &x);
        assert!(d.abs().max() < 1e-7, "{d}");
        let ph = Pinhole {
            r: *nalgebra::Rotation3::from_euler_angles(0.1, -0.2, 0.3).matrix(),
            t: Vector::<3>::new(5.0, -3.0, 400.0),
            fx: 800.0,
            fy: 810.0,
            cx: 320.0,
            cy: 240.0,
        };
        let d = numeric_jacobian::<6, 2>(&ph, &x) - MeasurementModel::<6, 2>::jacobian(&ph, &x);
        assert!(d.abs().max() < 1e-6, "{d}");
    }

    #[test]
    fn wrap_angle_is_in_half_open_interval() {
        use std::f64::consts::PI;
        for a in [-7.0, -PI, -3.0, 0.0, 3.0, PI, 7.0, 100.0] {
            let w = wrap_angle(a);
            assert!(w > -PI && w <= PI, "{a} -> {w}");
            assert!(((a - w) / std::f64::consts::TAU - ((a - w) / std::f64::consts::TAU).round()).abs() < 1e-12);
        }
    }
}
