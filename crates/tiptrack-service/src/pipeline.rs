//! The seam between transport and estimation, and the interim pipeline that fills it for now.
//!
//! The service calls a [`Pipeline`] from one thread, in one order: samples as they arrive and
//! output requests at the scheduled output times. A pipeline must be a deterministic function of
//! that call sequence (no clocks, no randomness), because replay reproduces live outputs bit for
//! bit by repeating the calls.
//!
//! [`InterimPipeline`] is deliberately simple and is **not the fusion of the patent**: one local
//! tracker per sensor, and the output is the most recently updated non-stale local track,
//! predicted to the output time. The default pipeline is the fusion center's
//! ([`crate::fused_pipeline::FusedPipeline`]); the interim one stays selectable for comparison.

use nalgebra::{Matrix3, Vector3};
use serde::Serialize;
use tiptrack_core::local_tracker::{LocalTrack, LocalTracker, LocalTrackerConfig};
use tiptrack_core::models::ConstantVelocity;
use tiptrack_core::{Clock, Matrix, TrackerError, Vector};

use crate::config::{SensorConfig, ServiceConfig};
use crate::error::ServiceError;
use crate::fused_pipeline::{FusedPipeline, FUSED_NAME};
use crate::sensor_clocks::{ClockStatus, Placement, SensorClocks};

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
    /// A pose of the sensor's `clock_via` tool (ToolToTracker): informs its online clock only.
    ClockVia { matrix: Mat4 },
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
    /// Measurements it refused (time going backwards, non-finite, held back by an online clock,
    /// refused by the fusion center).
    pub rejected: u64,
    /// Same timestamp as the previous sample (PLUS resending an unchanged frame).
    pub duplicates: u64,
    /// Reference time of the last update.
    pub last_update_ns: Option<i64>,
    /// Tracks the fusion center refused, by reason (fused pipeline only); included in `rejected`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub center_rejected: Option<CenterRejections>,
}

/// The fusion center's refusals of one sensor's tracks (tiptrack_core::fusion::Rejection).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct CenterRejections {
    /// Older than the reorder window on arrival (`latency_max_ms` too small, or a stall).
    pub too_late: u64,
    /// Stamped after its arrival by more than `future_tolerance_ms` (wrong `clock_offset_ms`).
    pub from_the_future: u64,
    pub out_of_order: u64,
    pub duplicate: u64,
    pub bad_input: u64,
    pub not_initialised: u64,
}

/// The pipeline called `name`: `fused` (default of the service) or `interim`; the long names
/// written into recordings are accepted too, so a recording replays through its own pipeline.
pub fn by_name(name: &str, config: &ServiceConfig) -> Result<Box<dyn Pipeline>, ServiceError> {
    match name {
        "fused" | FUSED_NAME => Ok(Box::new(FusedPipeline::new(config)?)),
        "interim" | INTERIM_NAME => Ok(Box::new(InterimPipeline::new(config)?)),
        other => Err(ServiceError::config(
            "pipeline",
            format!("{other:?} is not a pipeline (known: fused = {FUSED_NAME}, interim = {INTERIM_NAME})"),
        )),
    }
}

/// Where one sensor's tool is: tip offset in the tool frame and TrackerToReference, and what its
/// noise does at the tip.
#[derive(Debug, Clone)]
pub(crate) struct Geometry {
    tip_offset: Vector3<f64>,
    to_reference_r: Matrix3<f64>,
    to_reference_t: Vector3<f64>,
    noise_var: f64,
    orientation_var: f64,
}

impl Geometry {
    pub(crate) fn of(s: &SensorConfig) -> Self {
        let m = &s.to_reference;
        Geometry {
            tip_offset: Vector3::from(s.tip_offset_mm),
            to_reference_r: Matrix3::from_fn(|i, j| m[i][j]),
            to_reference_t: Vector3::new(m[0][3], m[1][3], m[2][3]),
            noise_var: s.noise_mm * s.noise_mm,
            orientation_var: s.orientation_noise_deg.to_radians().powi(2),
        }
    }

    /// The same tool with the point of interest at `offset` (tool frame) instead of the tip.
    pub(crate) fn at(&self, offset: [f64; 3]) -> Self {
        Geometry { tip_offset: Vector3::from(offset), ..self.clone() }
    }

    /// Tip position and tool orientation in Reference from a ToolToTracker pose:
    /// p = R_ref (R_tool o + t_tool) + t_ref, R = R_ref R_tool.
    pub(crate) fn tip(&self, matrix: &Mat4) -> (Vector3<f64>, Matrix3<f64>) {
        let r_tool = Matrix3::from_fn(|i, j| matrix[i][j]);
        let t_tool = Vector3::new(matrix[0][3], matrix[1][3], matrix[2][3]);
        let tip = self.to_reference_r * (r_tool * self.tip_offset + t_tool) + self.to_reference_t;
        (tip, self.to_reference_r * r_tool)
    }

    /// The tip's covariance for a tool at orientation `rotation` (in Reference): σ_n² I plus the
    /// covariance of δθ × u, σ_θ²(|u|² I − u u'), u = rotation · tip offset; `None` without
    /// orientation noise (the constant σ_n² I).
    pub(crate) fn covariance(&self, rotation: &Matrix3<f64>) -> Option<Matrix<3, 3>> {
        if self.orientation_var == 0.0 {
            return None;
        }
        let u = rotation * self.tip_offset;
        let c = Matrix3::identity() * (self.noise_var + self.orientation_var * u.norm_squared())
            - u * u.transpose() * self.orientation_var;
        Some(Matrix::<3, 3>::from_fn(|i, j| c[(i, j)]))
    }

    /// An isotropic σ² that covers the tip's covariance in every orientation:
    /// σ_n² + σ_θ² |o|² (what the online clocks take for a reference stream).
    pub(crate) fn isotropic_var(&self) -> f64 {
        self.noise_var + self.orientation_var * self.tip_offset.norm_squared()
    }
}

/// The local tracker settings of one sensor (shared by both pipelines). Its clock is the
/// reference: samples reach it already placed on the reference clock (`SensorClocks`).
pub(crate) fn tracker_config(s: &SensorConfig) -> LocalTrackerConfig {
    LocalTrackerConfig {
        sensor: s.name.clone(),
        clock: Clock::REFERENCE,
        r: Matrix::<3, 3>::identity() * (s.noise_mm * s.noise_mm),
        // Velocity unknown at start: σ = 300 mm/s covers a hand-held instrument.
        init_derivative_var: [9e4, 1e6],
    }
}

/// What became of one tip sample on its way into a local tracker.
// Returned once per sample and consumed at once: boxing the track would allocate every time.
#[allow(clippy::large_enum_variant)]
pub(crate) enum Measured {
    Track(LocalTrack<6>),
    /// Same timestamp as the previous sample.
    Duplicate,
    /// Held back by the online clock (counted there).
    Held,
    /// Refused by the tracker (time going backwards, non-finite).
    Rejected,
}

/// A tip sample placed on the reference clock by the sensor clocks (timing covariance added to
/// its covariance `r`, or to the tracker's constant one `constant_r` if `None`), then measured
/// by the sensor's local tracker.
pub(crate) fn measure(
    clocks: &mut SensorClocks,
    tracker: &mut LocalTracker<6>,
    constant_r: &Matrix<3, 3>,
    r: Option<Matrix<3, 3>>,
    sensor: usize,
    t_sensor_ns: i64,
    pose: &Mat4,
    tip: &Vector3<f64>,
) -> Measured {
    let z = Vector::<3>::from(*tip);
    let r_sample = r.unwrap_or(*constant_r);
    match clocks.place(sensor, t_sensor_ns, pose, &z, &r_sample) {
        Placement::Duplicate => Measured::Duplicate,
        Placement::Held => Measured::Held,
        Placement::At { t_ns, timing } => {
            let r = match timing {
                Some(c) => Some(r_sample + c),
                None => r,
            };
            match tracker.update(t_ns, &z, r.as_ref()) {
                Ok(track) => Measured::Track(track),
                Err(TrackerError::DuplicateTimestamp { .. }) => Measured::Duplicate,
                Err(_) => Measured::Rejected,
            }
        }
    }
}

/// TipToReference from an orientation and a state whose first three entries are the position.
pub(crate) fn tip_matrix(rotation: &Matrix3<f64>, x: &Vector<6>) -> Mat4 {
    let mut m = [[0.0; 4]; 4];
    for (i, row) in m.iter_mut().enumerate().take(3) {
        for (j, v) in row.iter_mut().enumerate().take(3) {
            *v = rotation[(i, j)];
        }
        row[3] = x[i];
    }
    m[3][3] = 1.0;
    m
}

/// The position block of a 6-state covariance.
pub(crate) fn position_block(p: &Matrix<6, 6>) -> [[f64; 3]; 3] {
    let mut cov = [[0.0; 3]; 3];
    for (i, row) in cov.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = p[(i, j)];
        }
    }
    cov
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
    /// Every sensor's clock (configured, or as found online).
    fn clocks(&self) -> Vec<ClockStatus>;
    /// Work that may wait until the outputs have gone out (the online clocks' learning from the
    /// samples placed so far). Outputs do not depend on when it is called: it runs anyway before
    /// the next sample is placed.
    fn idle(&mut self) {}
}

struct InterimSensor {
    tracker: LocalTracker<6>,
    /// The tracker's constant measurement covariance.
    r: Matrix<3, 3>,
    geometry: Geometry,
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
    clocks: SensorClocks,
}

pub const INTERIM_NAME: &str = "interim-latest-local-track";

impl InterimPipeline {
    pub fn new(config: &ServiceConfig) -> Result<Self, ServiceError> {
        let sensors = config
            .sensors
            .iter()
            .map(|s| Self::sensor(s, config.process_noise))
            .collect::<Result<_, _>>()
            .map_err(|e| ServiceError::config("sensors", e.to_string()))?;
        Ok(InterimPipeline { sensors, clocks: SensorClocks::new(config)? })
    }

    fn sensor(s: &SensorConfig, q: f64) -> Result<InterimSensor, TrackerError> {
        let config = tracker_config(s);
        Ok(InterimSensor {
            r: config.r,
            tracker: LocalTracker::new(config, Box::new(ConstantVelocity::new(q)))?,
            geometry: Geometry::of(s),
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
        let matrix = match sample {
            Sample::Pose { matrix } => matrix,
            Sample::ClockVia { matrix } => return self.clocks.via(sensor, t_sensor_ns, matrix),
            // Line of sight lost: nothing to measure; staleness will take the sensor out.
            Sample::Invalid { .. } => return,
        };
        let (tip, rotation) = s.geometry.tip(matrix);
        let r = s.geometry.covariance(&rotation);
        match measure(&mut self.clocks, &mut s.tracker, &s.r, r, sensor, t_sensor_ns, matrix, &tip) {
            Measured::Track(_) => {
                s.updates += 1;
                s.rotation = rotation;
                s.last_valid_arrival_ns = Some(t_arrival_ns);
            }
            Measured::Duplicate => s.duplicates += 1,
            Measured::Held => {}
            Measured::Rejected => s.rejected += 1,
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
        Some(FusedTip {
            t_ns,
            tip_to_reference: tip_matrix(&s.rotation, &x),
            position_cov: position_block(&p),
            sources: vec![index],
        })
    }

    fn idle(&mut self) {
        self.clocks.flush();
    }

    fn status(&self) -> Vec<SensorStatus> {
        self.sensors
            .iter()
            .enumerate()
            .map(|(i, s)| SensorStatus {
                sensor: s.tracker.sensor().to_string(),
                updates: s.updates,
                rejected: s.rejected + self.clocks.held(i),
                duplicates: s.duplicates,
                last_update_ns: s.tracker.last_time(),
                center_rejected: None,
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

    #[test]
    fn orientation_noise_acts_across_the_lever_arm() {
        let mut s = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
        s.tip_offset_mm = [0.0, 0.0, 100.0];
        s.noise_mm = 0.2;
        assert!(Geometry::of(&s).covariance(&Matrix3::identity()).is_none(), "none without orientation noise");
        s.orientation_noise_deg = 1.0;
        let g = Geometry::of(&s);
        let across = 0.04 + (100.0 * 1f64.to_radians()).powi(2);
        let c = g.covariance(&Matrix3::identity()).unwrap();
        assert!((c[(0, 0)] - across).abs() < 1e-12 && (c[(1, 1)] - across).abs() < 1e-12);
        assert!((c[(2, 2)] - 0.04).abs() < 1e-12 && c[(0, 2)].abs() < 1e-12, "none along the lever: {c}");
        // The tool turned 90° about x: the lever now points along −y.
        let r = Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0);
        let c = g.covariance(&r).unwrap();
        assert!((c[(1, 1)] - 0.04).abs() < 1e-12 && (c[(2, 2)] - across).abs() < 1e-12);
        assert!((g.isotropic_var() - across).abs() < 1e-12);
    }
}
