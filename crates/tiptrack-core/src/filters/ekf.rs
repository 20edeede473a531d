//! Extended Kalman filter: the KF's Joseph update on the model linearised at the estimate.

use super::kf::joseph_update;
use super::{symmetrize, Update};
use crate::error::FilterError;
use crate::models::MeasurementModel;
use crate::{Matrix, Vector};

#[derive(Debug, Clone, PartialEq)]
pub struct ExtendedKalmanFilter<const N: usize> {
    pub x: Vector<N>,
    pub p: Matrix<N, N>,
}

impl<const N: usize> ExtendedKalmanFilter<N> {
    pub fn new(x: Vector<N>, p: Matrix<N, N>) -> Self {
        Self { x, p }
    }

    /// x ← f(x),  P ← F P F' + Q with F = ∂f/∂x at the prior estimate.
    pub fn predict(&mut self, f: impl Fn(&Vector<N>) -> Vector<N>, jac: &Matrix<N, N>, q: &Matrix<N, N>) {
        self.x = f(&self.x);
        self.p = jac * self.p * jac.transpose() + q;
        symmetrize(&mut self.p);
    }

    /// ν = z ⊖ h(x̂),  H = ∂h/∂x at x̂, then the Joseph-form update. On error the filter is unchanged.
    pub fn update<const M: usize>(
        &mut self,
        z: &Vector<M>,
        model: &dyn MeasurementModel<N, M>,
        r: &Matrix<M, M>,
    ) -> Result<Update<N, M>, FilterError> {
        let nu = model.residual(z, &model.h(&self.x));
        let h = model.jacobian(&self.x);
        let (x, p, up) = joseph_update(&self.x, &self.p, &nu, &h, r)?;
        self.x = x;
        self.p = p;
        Ok(up)
    }
}
