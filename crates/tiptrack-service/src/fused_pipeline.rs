//! The fused pipeline: one local tracker per sensor and the track fusion center with exact
//! cross-covariances (the patent's Eq. 5; tiptrack_core::fusion::center, fusion-math.md §1).
//!
//! Each valid pose becomes a tip measurement in Reference, placed on the reference clock by its
//! sensor's clock (configured, or found online against the reference sensor, with the timing
//! uncertainty added to its covariance: sensor_clocks.rs); its sensor's local tracker updates and
//! the local track reaches the center at the sample's arrival time. At an output time t the
//! output is the center's BLUE (`Method::Optimal`) over the latest track of every sensor that has
//! **arrived** by then, predicted to t: x̂ = Σ L_i x_i, P = (E'Σ⁻¹E)⁻¹, and the covariance sent is
//! the position block of P. A sample that has not arrived is not used; a late one (within the
//! reorder window = the largest configured `latency_max_ms`) is put in its place by the center.
//!
//! Orientation is not fused (the model is the tip position): the output borrows the rotation of
//! the freshest valid pose among the live sensors, as the interim pipeline does.
//!
//! A track the center refuses is counted per sensor and reason. If it was a sensor's first track,
//! that sensor's tracker is restarted so its next sample initialises it again (otherwise every
//! later track would be refused as "not initialised"). A refused later update leaves the center
//! one update short for that sensor; its covariance for the sensor is then larger than the
//! tracker's and the difference decays with the following updates (conservative, not wrong).

use nalgebra::Matrix3;
use tiptrack_core::fusion::{FusionCenter, FusionCenterConfig, Rejection, Rejections};
use tiptrack_core::local_tracker::{LocalTracker, LocalTrackerConfig};
use tiptrack_core::models::ConstantVelocity;

use crate::config::ServiceConfig;
use crate::error::ServiceError;
use crate::pipeline::{
    measure, position_block, tip_matrix, tracker_config, CenterRejections, FusedTip, Geometry, Measured, Pipeline,
    Sample, SensorStatus,
};
use crate::sensor_clocks::{ClockStatus, SensorClocks};

pub const FUSED_NAME: &str = "fused-optimal";

struct FusedSensor {
    tracker: LocalTracker<6>,
    tracker_config: LocalTrackerConfig,
    geometry: Geometry,
    stale_ns: i64,
    rotation: Matrix3<f64>,
    last_valid_arrival_ns: Option<i64>,
    /// The center holds an initialising track of this sensor.
    in_center: bool,
    updates: u64,
    /// Refused by the local tracker (time going backwards, non-finite).
    tracker_rejected: u64,
    duplicates: u64,
    center_rejected: Rejections,
}

pub struct FusedPipeline {
    sensors: Vec<FusedSensor>,
    /// `None` without sensors (a service that only listens).
    center: Option<FusionCenter<6>>,
    clocks: SensorClocks,
    q: f64,
}

impl FusedPipeline {
    pub fn new(config: &ServiceConfig) -> Result<Self, ServiceError> {
        let q = config.process_noise;
        let sensors = config
            .sensors
            .iter()
            .map(|s| {
                let tracker_config = tracker_config(s);
                Ok(FusedSensor {
                    tracker: LocalTracker::new(tracker_config.clone(), Box::new(ConstantVelocity::new(q)))?,
                    tracker_config,
                    geometry: Geometry::of(s),
                    stale_ns: s.stale_timeout_ns(),
                    rotation: Matrix3::identity(),
                    last_valid_arrival_ns: None,
                    in_center: false,
                    updates: 0,
                    tracker_rejected: 0,
                    duplicates: 0,
                    center_rejected: Rejections::default(),
                })
            })
            .collect::<Result<Vec<_>, tiptrack_core::TrackerError>>()
            .map_err(|e| ServiceError::config("sensors", e.to_string()))?;
        let center = if sensors.is_empty() {
            None
        } else {
            let c = FusionCenterConfig {
                sensors: sensors.len(),
                window_ns: config.reorder_window_ns(),
                future_tolerance_ns: config.future_tolerance_ns(),
            };
            // The center's model must be the trackers' (their errors share its process noise).
            Some(
                FusionCenter::new(c, Box::new(ConstantVelocity::new(q)))
                    .map_err(|e| ServiceError::config("sensors", e.to_string()))?,
            )
        };
        Ok(FusedPipeline { sensors, center, clocks: SensorClocks::new(config)?, q })
    }

    fn is_live(&self, i: usize, t_ns: i64) -> bool {
        let s = &self.sensors[i];
        s.last_valid_arrival_ns.is_some_and(|a| t_ns - a <= s.stale_ns)
    }
}

impl Pipeline for FusedPipeline {
    fn name(&self) -> &str {
        FUSED_NAME
    }

    fn on_sample(&mut self, sensor: usize, t_sensor_ns: i64, t_arrival_ns: i64, sample: &Sample) {
        let (Some(s), Some(center)) = (self.sensors.get_mut(sensor), self.center.as_mut()) else { return };
        let matrix = match sample {
            Sample::Pose { matrix } => matrix,
            Sample::ClockVia { matrix } => return self.clocks.via(sensor, t_sensor_ns, matrix),
            // Line of sight lost: nothing to measure; the center predicts the last track on.
            Sample::Invalid { .. } => return,
        };
        let (tip, rotation) = s.geometry.tip(matrix);
        let r = s.geometry.covariance(&rotation);
        let track = match measure(&mut self.clocks, &mut s.tracker, &s.tracker_config.r, r, sensor, t_sensor_ns, matrix, &tip) {
            Measured::Track(track) => track,
            Measured::Duplicate => {
                s.duplicates += 1;
                return;
            }
            Measured::Held => return, // counted by the clocks
            Measured::Rejected => {
                s.tracker_rejected += 1;
                return;
            }
        };
        match center.on_track(sensor, &track, t_arrival_ns) {
            Ok(_) => {
                s.updates += 1;
                s.in_center = true;
                s.rotation = rotation;
                s.last_valid_arrival_ns = Some(t_arrival_ns);
            }
            Err(r) => {
                s.center_rejected.count(&r);
                let first = track.update.is_none() || matches!(r, Rejection::NotInitialised { .. });
                if first && !s.in_center {
                    let model = Box::new(ConstantVelocity::new(self.q));
                    if let Ok(t) = LocalTracker::new(s.tracker_config.clone(), model) {
                        s.tracker = t;
                    }
                }
            }
        }
    }

    fn output(&mut self, t_ns: i64) -> Option<FusedTip> {
        let live: Vec<bool> = (0..self.sensors.len()).map(|i| self.is_live(i, t_ns)).collect();
        if !live.contains(&true) {
            return None;
        }
        let center = self.center.as_mut()?;
        let fused = center.fuse(t_ns).ok()?;
        let sources: Vec<usize> = center.used_sensors().iter().copied().filter(|&i| live[i]).collect();
        // The freshest valid pose among the live sensors gives the orientation; ties: lower index.
        let (_, orient) = self
            .sensors
            .iter()
            .enumerate()
            .filter(|(i, _)| live[*i])
            .filter_map(|(_, s)| s.tracker.last_time().map(|t| (t, s)))
            .fold(None::<(i64, &FusedSensor)>, |best, c| match best {
                Some(b) if b.0 >= c.0 => Some(b),
                _ => Some(c),
            })?;
        Some(FusedTip {
            t_ns,
            tip_to_reference: tip_matrix(&orient.rotation, &fused.x),
            position_cov: position_block(&fused.p),
            sources,
        })
    }

    fn idle(&mut self) {
        self.clocks.flush();
    }

    fn status(&self) -> Vec<SensorStatus> {
        self.sensors
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let r = &s.center_rejected;
                SensorStatus {
                    sensor: s.tracker_config.sensor.clone(),
                    updates: s.updates,
                    rejected: s.tracker_rejected + r.total() + self.clocks.held(i),
                    duplicates: s.duplicates,
                    last_update_ns: s.tracker.last_time(),
                    center_rejected: Some(CenterRejections {
                        too_late: r.too_late,
                        from_the_future: r.from_the_future,
                        out_of_order: r.out_of_order_within_sensor,
                        duplicate: r.duplicate,
                        bad_input: r.bad_input,
                        not_initialised: r.not_initialised + r.unknown_sensor,
                    }),
                }
            })
            .collect()
    }

    fn clocks(&self) -> Vec<ClockStatus> {
        (0..self.sensors.len()).map(|i| self.clocks.status(i)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{SensorConfig, SensorKind};

    fn pose(x: f64) -> Sample {
        Sample::Pose { matrix: [[1.0, 0.0, 0.0, x], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]] }
    }

    fn two_sensors() -> ServiceConfig {
        let mut a = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
        a.noise_mm = 0.1;
        a.latency_max_ms = 50.0;
        let mut b = SensorConfig::new("em", "EM2ToEmTracker", SensorKind::Em);
        b.noise_mm = 0.3;
        b.latency_max_ms = 80.0;
        // A configured clock: these tests are about the center's refusals, not the clocks.
        b.clock_offset_ms = Some(0.0);
        ServiceConfig::with_sensors(vec![a, b])
    }

    #[test]
    fn fuses_what_has_arrived_and_counts_refusals_per_sensor() {
        let c = two_sensors();
        assert_eq!(c.reorder_window_ns(), 80_000_000);
        let mut p = FusedPipeline::new(&c).unwrap();
        assert!(p.output(1_000_000_000).is_none());
        let s = 1_000_000_000;
        p.on_sample(0, s, s + 10_000_000, &pose(1.0));
        let a = p.output(s + 10_000_000).unwrap();
        assert_eq!(a.sources, vec![0]);
        assert!((a.tip_to_reference[0][3] - 1.0).abs() < 1e-12);
        // The second sensor's sample of the same instant arrives later: used once arrived, as
        // the inverse-variance mean (σ 0.1 against σ 0.3: weights 0.9 and 0.1).
        let alone = p.output(s + 30_000_000).unwrap();
        assert_eq!(alone.sources, vec![0]);
        p.on_sample(1, s, s + 30_000_000, &pose(2.0));
        let b = p.output(s + 30_000_000).unwrap();
        assert_eq!(b.sources, vec![0, 1]);
        let x = b.tip_to_reference[0][3];
        // Exact up to the shared start-up prior approximation of joint.rs (relative ~1e-4).
        assert!((x - 1.1).abs() < 1e-4, "x = {x}");
        assert!(b.position_cov[0][0] < alone.position_cov[0][0], "two tracks know more than one");
        // A sample older than the window, one from the future: refused, counted for its sensor.
        p.on_sample(0, s + 20_000_000, s + 200_000_000, &pose(1.0));
        p.on_sample(1, s + 400_000_000, s + 210_000_000, &pose(2.0));
        let st = p.status();
        assert_eq!(st[0].center_rejected.unwrap().too_late, 1);
        assert_eq!(st[1].center_rejected.unwrap().from_the_future, 1);
        assert_eq!((st[0].updates, st[0].rejected, st[1].updates, st[1].rejected), (1, 1, 1, 1));
        // Everything stale: nothing current is known.
        assert!(p.output(s + 1_000_000_000).is_none());
    }

    #[test]
    fn a_refused_first_track_restarts_the_tracker() {
        let mut p = FusedPipeline::new(&two_sensors()).unwrap();
        let s = 1_000_000_000;
        p.on_sample(1, s + 100_000_000, s, &pose(2.0)); // from the future: refused
        p.on_sample(1, s + 20_000_000, s + 30_000_000, &pose(2.0)); // initialises afresh
        p.on_sample(1, s + 45_000_000, s + 55_000_000, &pose(2.1));
        let st = &p.status()[1];
        assert_eq!((st.updates, st.center_rejected.unwrap().from_the_future), (2, 1));
        assert_eq!(st.center_rejected.unwrap().not_initialised, 0);
        assert_eq!(p.output(s + 60_000_000).unwrap().sources, vec![1]);
    }
}
