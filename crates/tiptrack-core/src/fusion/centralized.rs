//! Centralized reference: one Kalman filter over every raw measurement of every sensor, in time
//! order, late ones placed exactly at their time by buffer-and-replay (reorder.rs). With the same
//! arrival delays it is the latency-aware optimum the distributed fusion is measured against
//! (for a linear-Gaussian model its covariance is the PCRLB, fusion-math.md §5).

use super::error::{FusionError, Rejection, Rejections};
use super::reorder::{ReorderBuffer, ReorderStats};
use crate::filters::{check_covariance, check_finite, Gaussian, KalmanFilter};
use crate::models::{MotionModel, Position};
use crate::{Matrix, Nanos, Vector};

/// Settings of the centralized filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CentralizedConfig {
    pub sensors: usize,
    pub window_ns: Nanos,
    pub future_tolerance_ns: Nanos,
    /// Prior variance of the derivatives at initialisation, as for the local trackers.
    pub init_derivative_var: [f64; 2],
}

#[derive(Debug, Clone, Copy)]
struct Meas {
    z: Vector<3>,
    r: Matrix<3, 3>,
}

/// Filter state after an event: (time, x, P), `None` before the first measurement.
type State<const N: usize> = Option<(Nanos, KalmanFilter<N>)>;

/// One KF over all sensors' position measurements.
pub struct CentralizedFilter<const N: usize> {
    config: CentralizedConfig,
    model: Box<dyn MotionModel<N>>,
    buffer: ReorderBuffer<Meas, State<N>>,
    rejections: Rejections,
    filter_failures: u64,
}

impl<const N: usize> CentralizedFilter<N> {
    pub fn new(config: CentralizedConfig, model: Box<dyn MotionModel<N>>) -> Result<Self, FusionError> {
        if config.sensors == 0 {
            return Err(FusionError::BadParameter { name: "sensors", value: 0.0, why: "needs at least one sensor" });
        }
        Ok(Self { config, model, buffer: ReorderBuffer::new(config.window_ns, None), rejections: Rejections::default(), filter_failures: 0 })
    }

    pub fn rejections(&self) -> Rejections {
        self.rejections
    }

    pub fn reorder_stats(&self) -> ReorderStats {
        self.buffer.stats()
    }

    /// Updates the filter refused (S not positive definite); the state is then only predicted.
    pub fn filter_failures(&self) -> u64 {
        self.filter_failures
    }

    /// Measurement `z` (covariance `r`) of `sensor`, taken at reference time `t_ns`, arrives at `arrival_ns`.
    pub fn on_measurement(&mut self, sensor: usize, t_ns: Nanos, z: &Vector<3>, r: &Matrix<3, 3>, arrival_ns: Nanos) -> Result<usize, Rejection> {
        let res = self.admit(sensor, t_ns, z, r, arrival_ns);
        if let Err(e) = &res {
            self.rejections.count(e);
        }
        res
    }

    fn admit(&mut self, sensor: usize, t_ns: Nanos, z: &Vector<3>, r: &Matrix<3, 3>, arrival_ns: Nanos) -> Result<usize, Rejection> {
        let sensors = self.config.sensors;
        if sensor >= sensors {
            return Err(Rejection::UnknownSensor { sensor, sensors });
        }
        self.buffer.advance(arrival_ns);
        let bad = |source| Rejection::BadInput { sensor, source };
        check_finite("measurement z", z.as_slice()).map_err(bad)?;
        check_covariance("measurement covariance R", r).map_err(bad)?;
        if t_ns - arrival_ns > self.config.future_tolerance_ns {
            return Err(Rejection::FromTheFuture { sensor, t_ns, arrival_ns, tolerance_ns: self.config.future_tolerance_ns });
        }
        self.buffer.check_age(sensor, t_ns)?;
        if self.buffer.contains(t_ns, sensor) {
            return Err(Rejection::Duplicate { sensor, t_ns });
        }
        let (model, v, failures) = (self.model.as_ref(), self.config.init_derivative_var, &mut self.filter_failures);
        let h = Position::matrix::<N>();
        let replayed = self.buffer.insert(t_ns, sensor, Meas { z: *z, r: *r }, |s, t, m| match s {
            None => *s = Some((t, initial(&m.z, &m.r, v))),
            Some((t0, f)) => {
                f.predict_model_over(model, *t0, t);
                *t0 = t;
                if f.update(&m.z, &h, &m.r).is_err() {
                    *failures += 1;
                }
            }
        });
        self.buffer.commit();
        Ok(replayed)
    }

    /// The estimate at reference time `t_ns` from the measurements arrived so far.
    pub fn estimate(&self, t_ns: Nanos) -> Result<Gaussian<N>, FusionError> {
        let s = self.buffer.state_at(t_ns).map_err(|oldest_ns| FusionError::TooOld { t_ns, oldest_ns })?;
        let (t0, f) = s.as_ref().ok_or(FusionError::NoTracks { t_ns })?;
        let mut f = f.clone();
        f.predict_model_over(self.model.as_ref(), *t0, t_ns);
        Ok(Gaussian { x: f.x, p: f.p })
    }
}

/// x = [z; 0], P = diag(R, V), as the local trackers start.
fn initial<const N: usize>(z: &Vector<3>, r: &Matrix<3, 3>, v: [f64; 2]) -> KalmanFilter<N> {
    let mut x = Vector::<N>::zeros();
    let mut p = Matrix::<N, N>::zeros();
    x.fixed_rows_mut::<3>(0).copy_from(z);
    p.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
    for k in 3..N {
        p[(k, k)] = v[(k / 3 - 1).min(1)];
    }
    KalmanFilter::new(x, p)
}
