//! Local tracker: one per sensor. Turns that sensor's timestamped 3-D position measurements into
//! local tracks (the patent's Eq. 2–4): state estimate, covariance, and the gain, H and R of the
//! update, which the fusion center needs for the cross-covariances.

use crate::error::TrackerError;
use crate::filters::{check_covariance, check_finite, joseph_update_position, symmetrize, KalmanFilter, Update};
use crate::models::MotionModel;
use crate::{Clock, Matrix, Nanos, Vector};

/// One local track: the filtered estimate at reference time `t_ns`, and the update that made it.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalTrack<const N: usize> {
    pub t_ns: Nanos,
    pub x: Vector<N>,
    pub p: Matrix<N, N>,
    /// `None` for the initialising measurement (the track is then the measurement itself).
    pub update: Option<Update<N, 3>>,
    pub r: Matrix<3, 3>,
}

/// Settings of a local tracker.
#[derive(Debug, Clone)]
pub struct LocalTrackerConfig {
    /// Sensor name, used in every error.
    pub sensor: String,
    /// The sensor's clock; measurements carry sensor time and tracks carry reference time.
    pub clock: Clock,
    /// Default measurement covariance (mm²), used when a measurement brings none.
    pub r: Matrix<3, 3>,
    /// Prior variance of each derivative above position at initialisation ((mm/s)², (mm/s²)², ...).
    pub init_derivative_var: [f64; 2],
}

/// A Kalman local tracker over motion model `M` with state dimension `N`.
///
/// Time policy: reference times must increase strictly. An equal timestamp is a duplicate and a
/// smaller one is out of order; both are refused with an error (reordering late data is the fusion
/// center's job, which keeps a reorder buffer). A refused measurement leaves the tracker untouched.
pub struct LocalTracker<const N: usize> {
    pub config: LocalTrackerConfig,
    model: Box<dyn MotionModel<N>>,
    filter: Option<KalmanFilter<N>>,
    last_t: Option<Nanos>,
}

impl<const N: usize> LocalTracker<N> {
    pub fn new(config: LocalTrackerConfig, model: Box<dyn MotionModel<N>>) -> Result<Self, TrackerError> {
        check_covariance("default measurement covariance R", &config.r)
            .map_err(|source| TrackerError::Filter { sensor: config.sensor.clone(), source })?;
        Ok(Self { config, model, filter: None, last_t: None })
    }

    pub fn sensor(&self) -> &str {
        &self.config.sensor
    }

    pub fn last_time(&self) -> Option<Nanos> {
        self.last_t
    }

    pub fn filter(&self) -> Option<&KalmanFilter<N>> {
        self.filter.as_ref()
    }

    pub fn model(&self) -> &dyn MotionModel<N> {
        self.model.as_ref()
    }

    fn invalid(&self, source: crate::FilterError) -> TrackerError {
        TrackerError::Filter { sensor: self.config.sensor.clone(), source }
    }

    /// Process one measurement taken at sensor time `t_sensor_ns`, with optional covariance.
    pub fn update(&mut self, t_sensor_ns: Nanos, z: &Vector<3>, r: Option<&Matrix<3, 3>>) -> Result<LocalTrack<N>, TrackerError> {
        check_finite("measurement z", z.as_slice()).map_err(|e| self.invalid(e))?;
        let r = match r {
            Some(r) => {
                check_covariance("measurement covariance R", r).map_err(|e| self.invalid(e))?;
                *r
            }
            None => self.config.r,
        };
        let t = self.config.clock.to_reference(t_sensor_ns);
        if let Some(last) = self.last_t {
            if t == last {
                return Err(TrackerError::DuplicateTimestamp { sensor: self.config.sensor.clone(), t_ns: t });
            }
            if t < last {
                return Err(TrackerError::TimeWentBackwards { sensor: self.config.sensor.clone(), t_ns: t, last_ns: last, tolerance_ns: 0 });
            }
        }
        let track = match (&mut self.filter, self.last_t) {
            (Some(f), Some(last)) => {
                let (dt, model) = (t - last, self.model.as_ref());
                let mut p = model.predict_covariance(&f.p, dt);
                symmetrize(&mut p);
                let (x, p, up) = joseph_update_position(&model.predict_state(&f.x, dt), &p, z, &r)
                    .map_err(|source| TrackerError::Filter { sensor: self.config.sensor.clone(), source })?;
                (f.x, f.p) = (x, p);
                LocalTrack { t_ns: t, x, p, update: Some(up), r }
            }
            _ => {
                let (x, p) = self.initial_state(z, &r);
                self.filter = Some(KalmanFilter::new(x, p));
                LocalTrack { t_ns: t, x, p, update: None, r }
            }
        };
        self.last_t = Some(t);
        Ok(track)
    }

    fn initial_state(&self, z: &Vector<3>, r: &Matrix<3, 3>) -> (Vector<N>, Matrix<N, N>) {
        let mut x = Vector::<N>::zeros();
        let mut p = Matrix::<N, N>::zeros();
        for i in 0..3 {
            x[i] = z[i];
            for j in 0..3 {
                p[(i, j)] = r[(i, j)];
            }
        }
        for k in 3..N {
            p[(k, k)] = self.config.init_derivative_var[(k / 3 - 1).min(1)];
        }
        (x, p)
    }

    /// The current estimate predicted to reference time `t_ns` (no measurement). `None` before
    /// the first measurement or if `t_ns` is before the last update.
    pub fn predict_to(&self, t_ns: Nanos) -> Option<(Vector<N>, Matrix<N, N>)> {
        let (f, last) = (self.filter.as_ref()?, self.last_t?);
        if t_ns < last {
            return None;
        }
        let mut f = f.clone();
        f.predict_model(self.model.as_ref(), t_ns - last);
        Some((f.x, f.p))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::ConstantVelocity;
    use crate::FilterError;

    fn tracker() -> LocalTracker<6> {
        let cfg = LocalTrackerConfig {
            sensor: "optical".into(),
            clock: Clock::with_offset(5_000_000),
            r: Matrix::<3, 3>::identity() * 0.04,
            init_derivative_var: [1e4, 1e6],
        };
        LocalTracker::new(cfg, Box::new(ConstantVelocity::new(100.0))).unwrap()
    }

    #[test]
    fn refused_inputs_name_the_sensor_and_leave_the_tracker_untouched() {
        let mut t = tracker();
        t.update(1_000_000_000, &Vector::<3>::new(1.0, 2.0, 3.0), None).unwrap();
        t.update(1_016_666_667, &Vector::<3>::new(1.1, 2.0, 3.0), None).unwrap();
        let before = (t.filter().cloned(), t.last_time());

        let e = t.update(1_033_333_333, &Vector::<3>::new(f64::NAN, 0.0, 0.0), None).unwrap_err();
        assert!(matches!(&e, TrackerError::Filter { sensor, source: FilterError::NonFinite { index: 0, .. } } if sensor == "optical"));
        assert!(e.to_string().contains("optical") && e.to_string().contains("NaN"));

        let asym = Matrix::<3, 3>::new(1.0, 0.5, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        let e = t.update(1_033_333_333, &Vector::<3>::zeros(), Some(&asym)).unwrap_err();
        assert!(matches!(e, TrackerError::Filter { source: FilterError::NotSymmetric { .. }, .. }));

        let npd = Matrix::<3, 3>::from_diagonal(&Vector::<3>::new(1.0, -1.0, 1.0));
        let e = t.update(1_033_333_333, &Vector::<3>::zeros(), Some(&npd)).unwrap_err();
        assert!(matches!(e, TrackerError::Filter { source: FilterError::NotPositiveDefinite { .. }, .. }));

        let e = t.update(1_016_666_667, &Vector::<3>::zeros(), None).unwrap_err();
        assert!(matches!(e, TrackerError::DuplicateTimestamp { .. }));
        let e = t.update(1_000_000_000, &Vector::<3>::zeros(), None).unwrap_err();
        assert!(matches!(e, TrackerError::TimeWentBackwards { last_ns: 1_011_666_667, .. }), "{e}");

        assert_eq!((t.filter().cloned(), t.last_time()), before);
    }

    #[test]
    fn tracks_carry_reference_time_and_the_update() {
        let mut t = tracker();
        let a = t.update(1_000_000_000, &Vector::<3>::new(1.0, 2.0, 3.0), None).unwrap();
        assert_eq!(a.t_ns, 995_000_000);
        assert!(a.update.is_none());
        let b = t.update(1_016_666_667, &Vector::<3>::new(1.1, 2.0, 3.0), None).unwrap();
        let up = b.update.unwrap();
        assert_eq!(up.h, crate::models::Position::matrix::<6>());
        assert!(up.nis.is_finite());
    }
}
