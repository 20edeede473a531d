//! Every non-reference sensor's clock against the reference, fed message by message in arrival
//! order: reference samples go into the history, each other sensor's samples wait until the
//! reference covers t_sensor − offset + half window, then go through that sensor's offset filter.

use super::bank::OffsetBank;
use super::offset_filter::{Counts, OffsetFilterConfig, Outcome};
use super::reference::{ReferenceConfig, ReferenceHistory};
use super::{is_covariance, ClockError};
use super::reference::ReferenceState;
use crate::time::{seconds, NS_PER_MS};
use crate::{Clock, Matrix, Nanos, Vector};
use std::collections::VecDeque;

/// Settings of a clock estimator.
#[derive(Debug, Clone, PartialEq)]
pub struct ClockEstimatorConfig {
    /// The non-reference sensors, numbered in this order, each with its filter settings.
    pub sensors: Vec<(String, OffsetFilterConfig)>,
    /// Default measurement covariance per sensor (mm²), used when a sample brings none.
    pub r: Vec<Matrix<3, 3>>,
    pub reference: ReferenceConfig,
    /// A sample still waiting for reference data this long after the newest sample of its
    /// sensor is processed anyway (as "no reference": the reference is occluded).
    pub max_wait_ns: Nanos,
}

impl ClockEstimatorConfig {
    /// Sensors with the default filter and covariance `r`; reference samples with covariance
    /// `reference_r`, fitted over ±50 ms, 2 s of history, 50 ms gap; 500 ms wait.
    pub fn new(sensors: &[&str], r: Matrix<3, 3>, reference_r: Matrix<3, 3>) -> Self {
        Self {
            sensors: sensors.iter().map(|s| (s.to_string(), OffsetFilterConfig::default())).collect(),
            r: vec![r; sensors.len()],
            reference: ReferenceConfig { r: reference_r, half_window_ns: 50 * NS_PER_MS, history_ns: 2_000 * NS_PER_MS, max_gap_ns: 50 * NS_PER_MS },
            max_wait_ns: 500 * NS_PER_MS,
        }
    }
}

/// One sensor's clock estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct ClockEstimate {
    /// Offset (at `clock.epoch_ns`, the last used sample's reference time) and drift.
    pub clock: Clock,
    /// 1σ of the offset (ns) and of the drift (dimensionless).
    pub offset_sd_ns: f64,
    pub drift_sd: f64,
    pub converged: bool,
    /// Seconds of motion that informed the estimate.
    pub motion_s: f64,
    /// Seconds of motion after which the offset σ first reached the convergence bound.
    pub converged_after_motion_s: Option<f64>,
    pub counts: Counts,
    /// Samples waiting for reference data.
    pub pending: usize,
    /// The sensor's spatial bias against the reference at the current tip position (mm): what
    /// the field distortion (and any calibration error) does there.
    pub bias_mm: Vector<3>,
}

/// A sensor time on the reference clock by the current estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MappedTime {
    pub t_ns: Nanos,
    /// 1σ of `t_ns` from the offset and drift uncertainty (ns).
    pub sd_ns: f64,
    /// The offset's σ is within `converged_sd_ms`.
    pub converged: bool,
}

/// What a timing error of 1σ `sd_ns` adds to the covariance of a position moving at `v` (mm/s):
/// v v' σ², to first order.
pub fn timing_covariance(v: &Vector<3>, sd_ns: f64) -> Matrix<3, 3> {
    let s = sd_ns * 1e-9;
    v * v.transpose() * (s * s)
}

struct Pending {
    t_sensor_ns: Nanos,
    z: Vector<3>,
    r: Matrix<3, 3>,
}

/// Online clock estimator: one reference sensor, any number of others.
pub struct ClockEstimator {
    reference: ReferenceHistory,
    filters: Vec<OffsetBank>,
    r: Vec<Matrix<3, 3>>,
    pending: Vec<VecDeque<Pending>>,
    last: Vec<Option<Nanos>>,
    max_wait_ns: Nanos,
    last_outcome: Vec<Option<Outcome>>,
}

impl ClockEstimator {
    /// The covariance of one reference sample from now on (ReferenceHistory::set_r).
    pub fn set_reference_r(&mut self, r: Matrix<3, 3>) -> Result<(), ClockError> {
        self.reference.set_r(r)
    }

    pub fn new(config: ClockEstimatorConfig) -> Result<Self, ClockError> {
        if config.r.len() != config.sensors.len() {
            return Err(ClockError::BadParameter { name: "r (one per sensor)", value: config.r.len() as f64, why: "must match the number of sensors" });
        }
        if config.max_wait_ns < 0 {
            return Err(ClockError::BadParameter { name: "max_wait_ns", value: config.max_wait_ns as f64, why: "must be non-negative" });
        }
        let filters = config.sensors.iter().map(|(name, c)| OffsetBank::new(name.clone(), *c)).collect::<Result<Vec<_>, _>>()?;
        for (f, r) in filters.iter().zip(&config.r) {
            if !is_covariance(r) {
                return Err(ClockError::BadCovariance { sensor: f.sensor().to_owned() });
            }
        }
        let n = filters.len();
        Ok(Self {
            reference: ReferenceHistory::new(config.reference)?,
            filters,
            r: config.r,
            pending: (0..n).map(|_| VecDeque::new()).collect(),
            last: vec![None; n],
            max_wait_ns: config.max_wait_ns,
            last_outcome: vec![None; n],
        })
    }

    /// A reference sample (reference clock, times increasing, position in mm).
    pub fn push_reference(&mut self, t_ns: Nanos, z: &Vector<3>) -> Result<(), ClockError> {
        self.reference.push(t_ns, z)?;
        for s in 0..self.filters.len() {
            self.process(s, false);
        }
        Ok(())
    }

    /// A sample of sensor `sensor` at its own time `t_sensor_ns` (increasing per sensor),
    /// position `z` in the reference frame (mm), optional covariance. On error nothing changes.
    pub fn update(&mut self, sensor: usize, t_sensor_ns: Nanos, z: &Vector<3>, r: Option<&Matrix<3, 3>>) -> Result<(), ClockError> {
        let count = self.filters.len();
        let name = || self.filters[sensor].sensor().to_owned();
        if sensor >= count {
            return Err(ClockError::UnknownSensor { index: sensor, count });
        }
        if let Some(last) = self.last[sensor] {
            if t_sensor_ns <= last {
                return Err(ClockError::TimeNotIncreasing { sensor: name(), t_ns: t_sensor_ns, last_ns: last });
            }
        }
        if z.iter().any(|v| !v.is_finite()) {
            return Err(ClockError::NonFinite { sensor: name(), what: "measurement z" });
        }
        let r = *r.unwrap_or(&self.r[sensor]);
        if !is_covariance(&r) {
            return Err(ClockError::BadCovariance { sensor: name() });
        }
        self.last[sensor] = Some(t_sensor_ns);
        self.pending[sensor].push_back(Pending { t_sensor_ns, z: *z, r });
        self.process(sensor, false);
        Ok(())
    }

    /// Processes every waiting sample now (end of a recording).
    pub fn flush(&mut self) {
        for s in 0..self.filters.len() {
            self.process(s, true);
        }
    }

    /// Runs the waiting samples of `sensor` whose reference window has arrived (or that waited
    /// too long, or all if `force`).
    fn process(&mut self, sensor: usize, force: bool) {
        let newest_ref = self.reference.last_time().unwrap_or(Nanos::MIN);
        let half = self.reference.reach_ns();
        let newest = self.last[sensor].unwrap_or(Nanos::MIN);
        while let Some(p) = self.pending[sensor].front() {
            let t_ref = self.filters[sensor].latest_reference_time(p.t_sensor_ns);
            let ready = t_ref.saturating_add(half) <= newest_ref || newest - p.t_sensor_ns > self.max_wait_ns;
            if !(ready || force) {
                break;
            }
            let p = self.pending[sensor].pop_front().expect("front exists");
            let reference = &self.reference;
            let outcome = self.filters[sensor].step(p.t_sensor_ns, &p.z, &p.r, |t| reference.at(t)).expect("validated on arrival");
            self.last_outcome[sensor] = Some(outcome);
        }
    }

    pub fn sensors(&self) -> usize {
        self.filters.len()
    }

    pub fn filter(&self, sensor: usize) -> Option<&OffsetBank> {
        self.filters.get(sensor)
    }

    /// What the last processed sample of `sensor` did.
    pub fn last_outcome(&self, sensor: usize) -> Option<Outcome> {
        self.last_outcome.get(sensor).copied().flatten()
    }

    /// The sensor's estimate; `None` for an unknown index.
    pub fn estimate(&self, sensor: usize) -> Option<ClockEstimate> {
        let f = self.filters.get(sensor)?;
        Some(ClockEstimate {
            clock: f.clock(),
            offset_sd_ns: f.offset_sd_ms() * 1e6,
            drift_sd: f.drift_sd(),
            converged: f.converged(),
            motion_s: f.motion_s(),
            converged_after_motion_s: f.converged_after_motion_s(),
            counts: f.counts(),
            pending: self.pending[sensor].len(),
            bias_mm: f.bias_mm(),
        })
    }

    /// `t_sensor_ns` of `sensor` on the reference clock by the mixture's mean, with its 1σ (the
    /// mixture's, so before convergence it spans the hypotheses); `None` for an unknown sensor.
    pub fn to_reference(&self, sensor: usize, t_sensor_ns: Nanos) -> Option<MappedTime> {
        let f = self.filters.get(sensor)?;
        let clock = f.clock();
        let t_ns = clock.to_reference(t_sensor_ns);
        // Offset (ms) at the epoch plus drift (ms/s) times the time since: var = j C j', j = [1, Δt].
        let c = f.clock_covariance();
        // Before any sample the prior holds as it is: there is no epoch for the drift to run from
        // (taking 0 would make a UTC stamp 57 years of drift: σ_t of days).
        let dt = if f.has_samples() { seconds(t_ns - clock.epoch_ns) } else { 0.0 };
        let var_ms2 = c[(0, 0)] + 2.0 * dt * c[(0, 1)] + dt * dt * c[(1, 1)];
        Some(MappedTime { t_ns, sd_ns: var_ms2.max(0.0).sqrt() * 1e6, converged: f.converged() })
    }

    /// The reference tip at `t_ns` from the samples that have arrived (see `ReferenceHistory::at`).
    pub fn reference_at(&self, t_ns: Nanos) -> Option<ReferenceState> {
        self.reference.at(t_ns)
    }
}
