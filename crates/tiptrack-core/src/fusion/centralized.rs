//! Centralized reference: one Kalman filter over every raw measurement of every sensor, in time
//! order, late ones placed exactly at their time by buffer-and-replay (reorder.rs). With the same
//! arrival delays it is the latency-aware optimum the distributed fusion is measured against
//! (for a linear-Gaussian model its covariance is the PCRLB, fusion-math.md §5).
//!
//! Ranges (an acoustic sensor's epoch) update it by the EKF at its own prediction, r_i = k‖p − b_i‖:
//! the scale k is the range tracker's as known before the epoch (range_tracker.rs), its variance
//! taken into R as σ_k² d d' (one k for every range of the epoch; a consider term, as the filter's
//! state has no k).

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

#[derive(Debug, Clone)]
enum Meas {
    Position { z: Vector<3>, r: Matrix<3, 3> },
    Ranges(std::sync::Arc<RangeEpoch>),
}

/// One epoch of ranges for the centralized filter.
#[derive(Debug, Clone, PartialEq)]
pub struct RangeEpoch {
    /// The beacons of the ranges used (Reference, mm) and the ranges, mm.
    pub beacons: Vec<nalgebra::Vector3<f64>>,
    pub ranges: Vec<f64>,
    pub range_sd_mm: f64,
    /// The scale k and its variance.
    pub scale: f64,
    pub scale_var: f64,
    /// Where the filter starts if this is its first measurement: the range tracker's position and
    /// its covariance.
    pub start: (Vector<3>, Matrix<3, 3>),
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
        let checked = || -> Result<Meas, crate::FilterError> {
            check_finite("measurement z", z.as_slice())?;
            check_covariance("measurement covariance R", r)?;
            Ok(Meas::Position { z: *z, r: *r })
        };
        self.counted(sensor, t_ns, arrival_ns, checked)
    }

    /// An epoch of ranges of `sensor` at reference time `t_ns`, arriving at `arrival_ns`.
    pub fn on_ranges(&mut self, sensor: usize, t_ns: Nanos, epoch: RangeEpoch, arrival_ns: Nanos) -> Result<usize, Rejection> {
        let checked = move || -> Result<Meas, crate::FilterError> {
            let numbers = epoch.ranges.iter().chain([&epoch.scale, &epoch.scale_var, &epoch.range_sd_mm]).copied().chain(epoch.beacons.iter().flat_map(|b| b.iter().copied()));
            check_finite("ranges", &numbers.collect::<Vec<_>>())?;
            check_finite("range start", epoch.start.0.as_slice())?;
            check_covariance("range start covariance", &epoch.start.1)?;
            if epoch.ranges.is_empty() || epoch.ranges.len() != epoch.beacons.len() {
                return Err(crate::FilterError::BadParameter { name: "ranges", value: epoch.ranges.len() as f64, why: "one range per beacon, at least one" });
            }
            Ok(Meas::Ranges(std::sync::Arc::new(epoch)))
        };
        self.counted(sensor, t_ns, arrival_ns, checked)
    }

    fn counted(&mut self, sensor: usize, t_ns: Nanos, arrival_ns: Nanos, checked: impl FnOnce() -> Result<Meas, crate::FilterError>) -> Result<usize, Rejection> {
        let res = self.admit(sensor, t_ns, arrival_ns, checked);
        if let Err(e) = &res {
            self.rejections.count(e);
        }
        res
    }

    fn admit(&mut self, sensor: usize, t_ns: Nanos, arrival_ns: Nanos, checked: impl FnOnce() -> Result<Meas, crate::FilterError>) -> Result<usize, Rejection> {
        let sensors = self.config.sensors;
        if sensor >= sensors {
            return Err(Rejection::UnknownSensor { sensor, sensors });
        }
        self.buffer.advance(arrival_ns);
        let meas = checked().map_err(|source| Rejection::BadInput { sensor, source })?;
        if t_ns - arrival_ns > self.config.future_tolerance_ns {
            return Err(Rejection::FromTheFuture { sensor, t_ns, arrival_ns, tolerance_ns: self.config.future_tolerance_ns });
        }
        self.buffer.check_age(sensor, t_ns)?;
        if self.buffer.contains(t_ns, sensor) {
            return Err(Rejection::Duplicate { sensor, t_ns });
        }
        let (model, v, failures) = (self.model.as_ref(), self.config.init_derivative_var, &mut self.filter_failures);
        let replayed = self.buffer.insert(t_ns, sensor, meas, |s, t, m| step(s, t, m, model, v, failures));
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

/// The filter after measurement `m` at `t`.
fn step<const N: usize>(s: &mut State<N>, t: Nanos, m: &Meas, model: &dyn MotionModel<N>, v: [f64; 2], failures: &mut u64) {
    let Some((t0, f)) = s else {
        let (z, r) = match m {
            Meas::Position { z, r } => (*z, *r),
            Meas::Ranges(e) => e.start,
        };
        *s = Some((t, initial(&z, &r, v)));
        return;
    };
    f.predict_model_over(model, *t0, t);
    *t0 = t;
    let ok = match m {
        Meas::Position { z, r } => f.update(z, &Position::matrix::<N>(), r).is_ok(),
        Meas::Ranges(e) => range_update(f, e),
    };
    if !ok {
        *failures += 1;
    }
}

/// EKF update by an epoch of ranges at the filter's prediction (Joseph form); false and the filter
/// unchanged if S is not positive definite.
fn range_update<const N: usize>(f: &mut KalmanFilter<N>, e: &RangeEpoch) -> bool {
    use nalgebra::{DMatrix, DVector};
    let m = e.ranges.len();
    let p3 = nalgebra::Vector3::new(f.x[0], f.x[1], f.x[2]);
    let mut h = DMatrix::<f64>::zeros(m, N);
    let mut nu = DVector::<f64>::zeros(m);
    let mut d = DVector::<f64>::zeros(m);
    for (i, b) in e.beacons.iter().enumerate() {
        let diff = p3 - b;
        let n = diff.norm().max(1e-9);
        for j in 0..3 {
            h[(i, j)] = e.scale * diff[j] / n;
        }
        nu[i] = e.ranges[i] - e.scale * n;
        d[i] = n;
    }
    let r = DMatrix::<f64>::identity(m, m) * e.range_sd_mm.powi(2) + &d * d.transpose() * e.scale_var;
    let p = DMatrix::from_column_slice(N, N, f.p.as_slice());
    let s = &h * &p * h.transpose() + &r;
    let Some(chol) = nalgebra::Cholesky::new(s) else { return false };
    let k = chol.solve(&(&h * &p)).transpose();
    let a = DMatrix::<f64>::identity(N, N) - &k * &h;
    let pn = &a * &p * a.transpose() + &k * &r * k.transpose();
    let dx = &k * nu;
    f.x += Vector::<N>::from_column_slice(dx.as_slice());
    f.p = Matrix::<N, N>::from_column_slice(((&pn + pn.transpose()) * 0.5).as_slice());
    true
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
