//! The seam between transport and estimation, and the interim pipeline that fills it for now.
//!
//! The service calls a [`Pipeline`] from one thread, in one order: samples as they arrive and
//! output requests at the scheduled output times. A pipeline must be a deterministic function of
//! that call sequence (no clocks, no randomness), because replay reproduces live outputs bit for
//! bit by repeating the calls.
//!
//! [`InterimPipeline`] is deliberately simple and is **not the fusion of the patent**: one local
//! tracker per sensor, and the output is the most recently updated non-stale local track,
//! predicted to the output time. The fusion center (tiptrack_core::fusion) will replace it.

use nalgebra::{Matrix3, Vector3};
use serde::Serialize;
use tiptrack_core::local_tracker::{LocalTracker, LocalTrackerConfig};
use tiptrack_core::models::ConstantVelocity;
use tiptrack_core::{Clock, Matrix, TrackerError, Vector};

use crate::config::{SensorConfig, ServiceConfig};

/// 4×4 homogeneous matrix, row-major (`m[row][col]`), mm.
pub type Mat4 = [[f64; 4]; 4];

/// One input as the transport understood it.
#[derive(Debug, Clone, PartialEq)]
pub enum Sample {
    /// The tool pose `ToolToTracker` as received (not yet mapped to Reference).
    Pose { matrix: Mat4 },
    /// The sender marked the tool not valid (PLUS `TransformStatus` other than OK: out of view,
    /// missing, …); `status` is the sender's word for it.
    Invalid { status: String },
}

/// The fused tip at one output time.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FusedTip {
    pub t_ns: i64,
    /// TipToReference, row-major.
    pub tip_to_reference: Mat4,
    /// Covariance of the tip position in Reference, mm².
    pub position_cov: [[f64; 3]; 3],
    /// Sensors the estimate rests on (indices into the configuration).
    pub sources: Vec<usize>,
}

/// What the estimator knows about one sensor.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SensorStatus {
    pub sensor: String,
    /// Measurements the estimator used.
    pub updates: u64,
    /// Measurements it refused (time going backwards, non-finite, …).
    pub rejected: u64,
    /// Same timestamp as the previous sample (PLUS resending an unchanged frame).
    pub duplicates: u64,
    /// Reference time of the last update.
    pub last_update_ns: Option<i64>,
}

pub trait Pipeline: Send {
    /// Short name, written into recordings and status messages.
    fn name(&self) -> &str;
    /// `t_sensor_ns` is on the sensor's clock (the OpenIGTLink timestamp), `t_arrival_ns` on the
    /// reference clock.
    fn on_sample(&mut self, sensor: usize, t_sensor_ns: i64, t_arrival_ns: i64, sample: &Sample);
    /// The tip at reference time `t_ns`, or `None` when nothing current is known.
    fn output(&mut self, t_ns: i64) -> Option<FusedTip>;
    fn status(&self) -> Vec<SensorStatus>;
}

struct InterimSensor {
    tracker: LocalTracker<6>,
    tip_offset: Vector3<f64>,
    to_reference_r: Matrix3<f64>,
    to_reference_t: Vector3<f64>,
    stale_ns: i64,
    /// Tool orientation in Reference from the last valid pose (the interim output borrows it).
    rotation: Matrix3<f64>,
    last_valid_arrival_ns: Option<i64>,
    updates: u64,
    rejected: u64,
    duplicates: u64,
}

/// INTERIM: the latest local track, predicted; replaced by the fusion center. See module docs.
pub struct InterimPipeline {
    sensors: Vec<InterimSensor>,
}

pub const INTERIM_NAME: &str = "interim-latest-local-track";

impl InterimPipeline {
    pub fn new(config: &ServiceConfig) -> Result<Self, TrackerError> {
        let sensors = config.sensors.iter().map(|s| Self::sensor(s, config.process_noise)).collect::<Result<_, _>>()?;
        Ok(InterimPipeline { sensors })
    }

    fn sensor(s: &SensorConfig, q: f64) -> Result<InterimSensor, TrackerError> {
        let cfg = LocalTrackerConfig {
            sensor: s.name.clone(),
            clock: Clock::with_offset(s.clock_offset_ns()),
            r: Matrix::<3, 3>::identity() * (s.noise_mm * s.noise_mm),
            // Velocity unknown at start: σ = 300 mm/s covers a hand-held instrument.
            init_derivative_var: [9e4, 1e6],
        };
        let m = &s.to_reference;
        Ok(InterimSensor {
            tracker: LocalTracker::new(cfg, Box::new(ConstantVelocity::new(q)))?,
            tip_offset: Vector3::from(s.tip_offset_mm),
            to_reference_r: Matrix3::from_fn(|i, j| m[i][j]),
            to_reference_t: Vector3::new(m[0][3], m[1][3], m[2][3]),
            stale_ns: s.stale_timeout_ns(),
            rotation: Matrix3::identity(),
            last_valid_arrival_ns: None,
            updates: 0,
            rejected: 0,
            duplicates: 0,
        })
    }
}

impl Pipeline for InterimPipeline {
    fn name(&self) -> &str {
        INTERIM_NAME
    }

    fn on_sample(&mut self, sensor: usize, t_sensor_ns: i64, t_arrival_ns: i64, sample: &Sample) {
        let Some(s) = self.sensors.get_mut(sensor) else { return };
        let Sample::Pose { matrix } = sample else {
            // Line of sight lost: nothing to measure; staleness will take the sensor out.
            return;
        };
        let r_tool = Matrix3::from_fn(|i, j| matrix[i][j]);
        let t_tool = Vector3::new(matrix[0][3], matrix[1][3], matrix[2][3]);
        let tip = s.to_reference_r * (r_tool * s.tip_offset + t_tool) + s.to_reference_t;
        match s.tracker.update(t_sensor_ns, &Vector::<3>::from(tip), None) {
            Ok(_) => {
                s.updates += 1;
                s.rotation = s.to_reference_r * r_tool;
                s.last_valid_arrival_ns = Some(t_arrival_ns);
            }
            Err(TrackerError::DuplicateTimestamp { .. }) => s.duplicates += 1,
            Err(_) => s.rejected += 1,
        }
    }

    fn output(&mut self, t_ns: i64) -> Option<FusedTip> {
        // The most recently updated sensor that is not stale; ties go to the lower index.
        let (index, s) = self
            .sensors
            .iter()
            .enumerate()
            .filter(|(_, s)| s.last_valid_arrival_ns.is_some_and(|a| t_ns - a <= s.stale_ns))
            .filter_map(|(i, s)| s.tracker.last_time().map(|t| (i, s, t)))
            .fold(None::<(usize, &InterimSensor, i64)>, |best, c| match best {
                Some(b) if b.2 >= c.2 => Some(b),
                _ => Some(c),
            })
            .map(|(i, s, _)| (i, s))?;
        // A track stamped after t (sensor clock ahead) is used as it is, never predicted backwards.
        let (x, p) = s.tracker.predict_to(t_ns).or_else(|| s.tracker.filter().map(|f| (f.x, f.p)))?;
        let mut m = [[0.0; 4]; 4];
        for (i, row) in m.iter_mut().enumerate().take(3) {
            for (j, v) in row.iter_mut().enumerate().take(3) {
                *v = s.rotation[(i, j)];
            }
            row[3] = x[i];
        }
        m[3][3] = 1.0;
        let mut cov = [[0.0; 3]; 3];
        for (i, row) in cov.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = p[(i, j)];
            }
        }
        Some(FusedTip { t_ns, tip_to_reference: m, position_cov: cov, sources: vec![index] })
    }

    fn status(&self) -> Vec<SensorStatus> {
        self.sensors
            .iter()
            .map(|s| SensorStatus {
                sensor: s.tracker.sensor().to_string(),
                updates: s.updates,
                rejected: s.rejected,
                duplicates: s.duplicates,
                last_update_ns: s.tracker.last_time(),
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SensorKind;

    fn pose(x: f64) -> Sample {
        Sample::Pose { matrix: [[1.0, 0.0, 0.0, x], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]] }
    }

    #[test]
    fn tip_offset_reference_and_staleness() {
        let mut a = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
        a.tip_offset_mm = [0.0, 0.0, 100.0];
        a.to_reference[1][3] = 5.0;
        a.stale_timeout_ms = 100.0;
        let b = SensorConfig::new("em", "EM2ToEmTracker", SensorKind::Em);
        let mut p = InterimPipeline::new(&ServiceConfig::with_sensors(vec![a, b])).unwrap();
        assert!(p.output(0).is_none());
        p.on_sample(0, 1_000_000_000, 1_000_000_000, &pose(1.0));
        let f = p.output(1_000_000_000).unwrap();
        assert_eq!((f.tip_to_reference[0][3], f.tip_to_reference[1][3], f.tip_to_reference[2][3]), (1.0, 5.0, 100.0));
        assert_eq!(f.sources, vec![0]);
        // The more recent sensor wins; the stale one drops out.
        p.on_sample(1, 1_050_000_000, 1_050_000_000, &pose(2.0));
        assert_eq!(p.output(1_060_000_000).unwrap().sources, vec![1]);
        p.on_sample(1, 1_050_000_000, 1_070_000_000, &pose(2.0));
        assert_eq!(p.status()[1].duplicates, 1);
        assert!(p.output(1_300_000_000).is_none());
        p.on_sample(0, 900_000_000, 1_400_000_000, &pose(1.0));
        assert_eq!(p.status()[0].rejected, 1);
    }
}
