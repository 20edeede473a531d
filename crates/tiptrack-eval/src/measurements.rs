//! The tip position each sensor implies, with its covariance, on the reference clock.
//!
//! - optical: `OpticalTrackerToReference · StylusToOpticalTracker · TipToStylus` (the straight,
//!   rigid instrument model; wrong while the tip is deflected);
//! - EM2: `EmTrackerToReference · EM2ToEmTracker · (EM2ToStylus⁻¹ · TipToStylus)` (the tip offset
//!   from the coil, zero when EM2 sits at the tip); no distortion correction;
//! - ultrasound: `OpticalTrackerToReference · ProbeToOpticalTracker(t) · ImageToProbe · (x, y, 0)`,
//!   the probe pose interpolated to the image time from the poses that have arrived;
//! - a position sensor `<name>ToReference`: its position.
//!
//! Covariances come from the sensors' noise figures in the recording's scenario (the datasheet
//! values the simulator used): isotropic position noise plus, where a lever arm u carries an
//! orientation error of σ_θ per axis, σ_θ²(|u|² I − u u') (the covariance of δθ × u).

use std::collections::BTreeMap;

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use tiptrack_core::clock_estimation::ClockEstimate;
use tiptrack_core::{Clock, Matrix, Nanos, Vector};
use tiptrack_sim::clock::clock_of;
use tiptrack_sim::scenario::Scenario;
use tiptrack_sim::{Payload, Pose, Recording};

use crate::live_clocks::{self, EM0_GROUP};
use tiptrack_core::clock_estimation::LiveClocks;

pub const STYLUS: &str = "StylusToOpticalTracker";
pub const PROBE: &str = "ProbeToOpticalTracker";
pub const EM2: &str = "EM2ToEmTracker";
pub const EM0: &str = "EM0ToEmTracker";
pub const EM0_TO_STYLUS: &str = "EM0ToStylus";
pub const US_TIP: &str = "TipInImage";
pub const TIP_TO_STYLUS: &str = "TipToStylus";
pub const EM2_TO_STYLUS: &str = "EM2ToStylus";
pub const EM_TO_REFERENCE: &str = "EmTrackerToReference";
pub const OPTICAL_TO_REFERENCE: &str = "OpticalTrackerToReference";
pub const IMAGE_TO_PROBE: &str = "ImageToProbe";

/// A probe pose further than this from an ultrasound image time is not used for it.
const PROBE_POSE_MAX_GAP_NS: Nanos = 50_000_000;

/// How sensor timestamps are mapped to the reference clock.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum ClockSource {
    /// Each sensor's true clock, from the scenario in the recording header (what knowing the
    /// clocks exactly would give; the yardstick for `Online`).
    #[default]
    Truth,
    /// Sensor timestamps taken as reference time (what ignoring the clocks costs).
    Reference,
    /// Clocks by sensor id (`optical`, `em`, `ultrasound`, a position sensor's name); a sensor not
    /// listed is taken to be on the reference clock.
    Given(BTreeMap<String, Clock>),
    /// Found live from the data, causally (live_clocks.rs): the optical tracker (else the first
    /// position sensor) is the reference clock.
    Online,
}

impl ClockSource {
    pub fn name(&self) -> &'static str {
        match self {
            ClockSource::Truth => "truth",
            ClockSource::Reference => "reference",
            ClockSource::Given(_) => "given",
            ClockSource::Online => "online",
        }
    }

    /// The clock of sensor `sensor` (an id as in `Sample::sensor`).
    pub fn clock(&self, scenario: &Scenario, sensor: &str) -> Clock {
        match self {
            // Online: mapped sample by sample, not by one clock.
            ClockSource::Reference | ClockSource::Online => Clock::REFERENCE,
            ClockSource::Given(m) => m.get(sensor).copied().unwrap_or(Clock::REFERENCE),
            ClockSource::Truth => {
                let s = &scenario.sensors;
                match sensor {
                    "optical" => clock_of(&s.optical.clock),
                    "em" => clock_of(&s.em.clock),
                    "ultrasound" => clock_of(&s.ultrasound.clock),
                    "force" => clock_of(&s.force.clock),
                    name => s.position.iter().find(|p| p.name == name).map_or(Clock::REFERENCE, |p| clock_of(&p.clock)),
                }
            }
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TipSensorKind {
    Optical,
    Em,
    Ultrasound,
    Position,
}

/// A sensor that sees the tip.
#[derive(Debug, Clone)]
pub struct TipSensor {
    /// Sensor id (`optical`, `em`, `ultrasound` or the position sensor's name).
    pub name: String,
    pub device: String,
    pub kind: TipSensorKind,
    /// The clock its timestamps are mapped with (`Online`: per sample, this is the reference).
    pub clock: Clock,
}

/// One tip position as a sensor implies it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TipMeasurement {
    /// Index into `TipSensors::sensors`.
    pub sensor: usize,
    pub t_sensor_ns: Nanos,
    /// `t_sensor_ns` on the reference clock (through the sensor's clock).
    pub t_ns: Nanos,
    pub arrival_ns: Nanos,
    pub z: Vector<3>,
    pub r: Matrix<3, 3>,
}

/// Every tip measurement of a recording, in arrival order.
#[derive(Debug, Clone)]
pub struct TipSensors {
    pub sensors: Vec<TipSensor>,
    pub measurements: Vec<TipMeasurement>,
    /// Ultrasound detections dropped because no probe pose within 50 ms of the image had arrived.
    pub us_without_probe_pose: u64,
    /// `Online`: samples held back (the estimate placed them before their predecessor), samples
    /// the clock estimation refused, and every non-reference sensor's clock at the end.
    pub clock_held: u64,
    pub clock_refused: u64,
    pub clocks_found: Vec<(String, ClockEstimate)>,
    /// `Online`: the sensor whose clock is the reference.
    pub clock_reference: Option<String>,
}

/// The covariance of δθ × u for δθ ~ N(0, σ² I).
fn lever_cov(u: &Vector3<f64>, sigma_rad: f64) -> Matrix3<f64> {
    (Matrix3::identity() * u.norm_squared() - u * u.transpose()) * (sigma_rad * sigma_rad)
}

fn pose_of(m: &tiptrack_sim::Mat4) -> Pose {
    Pose::from_mat4(m)
}

/// Probe poses (reference time, pose) as they arrive.
struct ProbeHistory(Vec<(Nanos, Pose)>);

impl ProbeHistory {
    /// The pose at `t`: interpolated (translation linearly, rotation by slerp) between the arrived
    /// poses around it, or the nearest one if it is within the gap limit.
    fn at(&self, t: Nanos) -> Option<Pose> {
        let h = &self.0;
        let k = h.partition_point(|(ti, _)| *ti <= t);
        match (k.checked_sub(1).map(|i| h[i]), h.get(k).copied()) {
            (Some((t0, p0)), Some((t1, p1))) if t1 - t0 <= 2 * PROBE_POSE_MAX_GAP_NS => {
                let a = (t - t0) as f64 / (t1 - t0) as f64;
                let q0 = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(p0.r));
                let q1 = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(p1.r));
                let r = q0.slerp(&q1, a).to_rotation_matrix().into_inner();
                Some(Pose::new(r, p0.t + (p1.t - p0.t) * a))
            }
            (Some((t0, p0)), _) if t - t0 <= PROBE_POSE_MAX_GAP_NS => Some(p0),
            (_, Some((t1, p1))) if t1 - t <= PROBE_POSE_MAX_GAP_NS => Some(p1),
            _ => None,
        }
    }
}

impl TipSensors {
    /// Every sensor of `rec` that sees the tip, and what it says, in arrival order.
    pub fn from_recording(rec: &Recording, clocks: &ClockSource) -> TipSensors {
        let h = &rec.header;
        let sc = &h.scenario;
        let has = |d: &str| h.devices.iter().any(|x| x.device == d);
        let frame = |f: &str| h.frames.get(f).map(pose_of);
        let optical_to_ref = frame(OPTICAL_TO_REFERENCE).unwrap_or_else(Pose::identity);
        let tip_in_stylus = frame(TIP_TO_STYLUS).map(|p| p.t);
        let em_to_ref = frame(EM_TO_REFERENCE);
        // Tip in the EM2 coil frame with the tip straight (zero if the calibrations are absent).
        let tip_in_em2 = match (frame(EM2_TO_STYLUS), tip_in_stylus) {
            (Some(e), Some(t)) => e.inverse().apply(&t),
            _ => Vector3::zeros(),
        };
        let image_to_probe = frame(IMAGE_TO_PROBE);

        let mut sensors = Vec::new();
        let mut add = |name: &str, device: &str, kind| {
            sensors.push(TipSensor { name: name.into(), device: device.into(), kind, clock: clocks.clock(sc, name) });
            sensors.len() - 1
        };
        let optical = (has(STYLUS) && tip_in_stylus.is_some()).then(|| add("optical", STYLUS, TipSensorKind::Optical));
        let em = (has(EM2) && em_to_ref.is_some()).then(|| add("em", EM2, TipSensorKind::Em));
        let us = (has(US_TIP) && has(PROBE) && image_to_probe.is_some()).then(|| add("ultrasound", US_TIP, TipSensorKind::Ultrasound));
        let positions: Vec<(String, usize, f64)> = h
            .devices
            .iter()
            .filter(|d| d.kind == "position")
            .map(|d| {
                let noise = sc.sensors.position.iter().find(|p| p.name == d.sensor).map_or(0.5, |p| p.noise_mm);
                (d.device.clone(), add(&d.sensor, &d.device, TipSensorKind::Position), noise)
            })
            .collect();

        let o = &sc.sensors.optical;
        let optical_var = o.noise_mm.powi(2) + o.systematic_rms_mm.powi(2);
        let optical_rot_sigma = o.noise_mm / sc.instrument.marker_radius_mm;
        let e = &sc.sensors.em;
        let u = &sc.sensors.ultrasound;
        let us_image_var = Vector3::new(u.in_plane_noise_mm.powi(2), u.in_plane_noise_mm.powi(2), u.slab_thickness_mm.powi(2) / 12.0);

        let em_sigma = |coil: &Vector3<f64>| e.noise_mm * (1.0 + (coil.norm() / e.noise_doubling_mm).powi(2));
        // Online clocks: EM through EM0 when the recording has it (see live_clocks.rs).
        let em0_in_stylus = frame(EM0_TO_STYLUS).filter(|_| has(EM0) && em.is_some()).map(|p| p.t);
        let reference = optical.or_else(|| positions.first().map(|p| p.1));
        let clock_reference = (*clocks == ClockSource::Online).then(|| reference.map(|k| sensors[k].name.clone())).flatten();
        let mut live = (*clocks == ClockSource::Online).then(|| {
            let typical = vec![Matrix3::identity() * e.noise_mm.max(0.05).powi(2); sensors.len()];
            let isotropic = |lever: f64| Matrix3::identity() * (optical_var + (optical_rot_sigma * lever).powi(2));
            let tip_reference_r = match reference {
                Some(k) if sensors[k].kind == TipSensorKind::Position => positions[0].2.powi(2) * Matrix3::identity(),
                _ => isotropic(tip_in_stylus.map_or(0.0, |l| l.norm())),
            };
            let em0_reference_r = isotropic(em0_in_stylus.map_or(0.0, |l| l.norm()));
            live_clocks::build(&sensors, reference, em0_in_stylus.is_some(), &typical, tip_reference_r, em0_reference_r)
        });

        let mut probe = ProbeHistory(Vec::new());
        let mut measurements = Vec::with_capacity(rec.samples.len());
        let mut us_without_probe_pose = 0;
        for s in &rec.samples {
            // Places a measurement on the reference clock: the sensor's clock, or the live one
            // (which also learns from it).
            let mut push = |live: &mut Option<LiveClocks>, sensor: usize, z: Vector3<f64>, r: Matrix3<f64>| {
                let (t_ns, r) = match live.as_mut() {
                    None => (sensors[sensor].clock.to_reference(s.t_sensor_ns), r),
                    Some(l) => match l.sample(sensor, s.t_sensor_ns, &z, &r) {
                        Some((t_ns, timing)) => (t_ns, r + timing),
                        None => return, // held back, counted by the live clocks
                    },
                };
                measurements.push(TipMeasurement { sensor, t_sensor_ns: s.t_sensor_ns, t_ns, arrival_ns: s.t_arrival_ns, z, r });
            };
            match (&*s.device, &s.payload) {
                (STYLUS, Payload::Pose { matrix, .. }) => {
                    if let (Some(i), Some(l)) = (optical, tip_in_stylus) {
                        let stylus = optical_to_ref.compose(&pose_of(matrix));
                        let z = stylus.apply(&l);
                        let r = Matrix3::identity() * optical_var + lever_cov(&(z - stylus.t), optical_rot_sigma);
                        if let (Some(lc), Some(p)) = (live.as_mut(), em0_in_stylus) {
                            lc.reference(EM0_GROUP, i, s.t_sensor_ns, &stylus.apply(&p));
                        }
                        push(&mut live, i, z, r);
                    }
                }
                (EM0, Payload::Pose { matrix, .. }) => {
                    if let (Some(lc), Some(i), Some(e2r)) = (live.as_mut().filter(|l| l.wants(EM0_GROUP)), em, em_to_ref) {
                        let coil = pose_of(matrix);
                        let sigma = em_sigma(&coil.t);
                        lc.observe(i, s.t_sensor_ns, &e2r.apply(&coil.t), &(Matrix3::identity() * sigma * sigma));
                    }
                }
                (PROBE, Payload::Pose { matrix, .. }) => {
                    let t = clocks.clock(sc, &s.sensor).to_reference(s.t_sensor_ns);
                    probe.0.push((t, optical_to_ref.compose(&pose_of(matrix))));
                    // (Online: the probe is on the optical tracker, the reference clock.)
                }
                (EM2, Payload::Pose { matrix, dof }) => {
                    if let (Some(i), Some(e2r)) = (em, em_to_ref) {
                        let coil = pose_of(matrix);
                        let sigma = em_sigma(&coil.t);
                        let tip = e2r.compose(&coil);
                        let rot_deg = if *dof == 5 { e.orientation_noise_5dof_deg } else { e.orientation_noise_6dof_deg };
                        let r = Matrix3::identity() * sigma * sigma + lever_cov(&(tip.r * tip_in_em2), rot_deg.to_radians());
                        push(&mut live, i, tip.apply(&tip_in_em2), r);
                    }
                }
                (US_TIP, Payload::UsTip { position_mm }) => {
                    if let (Some(i), Some(i2p)) = (us, image_to_probe) {
                        let t = match &live {
                            Some(l) => l.guess(i, s.t_sensor_ns),
                            None => sensors[i].clock.to_reference(s.t_sensor_ns),
                        };
                        match probe.at(t) {
                            Some(p) => {
                                let image = p.compose(&i2p);
                                let a = image.r;
                                let r = a * Matrix3::from_diagonal(&us_image_var) * a.transpose() + Matrix3::identity() * optical_var;
                                push(&mut live, i, image.apply(&Vector3::new(position_mm[0], position_mm[1], 0.0)), 0.5 * (r + r.transpose()));
                            }
                            None => us_without_probe_pose += 1,
                        }
                    }
                }
                (device, Payload::Position { position_mm }) => {
                    if let Some(&(_, i, noise)) = positions.iter().find(|(d, _, _)| d == device) {
                        push(&mut live, i, Vector3::from(*position_mm), Matrix3::identity() * (noise * noise));
                    }
                }
                _ => {}
            }
        }
        let (clock_held, clock_refused, clocks_found) =
            live.map_or((0, 0, Vec::new()), |l| (l.held.iter().sum(), l.refused.iter().sum(), l.estimates()));
        TipSensors { sensors, measurements, us_without_probe_pose, clock_held, clock_refused, clocks_found, clock_reference }
    }

    pub fn index(&self, kind: TipSensorKind) -> Option<usize> {
        self.sensors.iter().position(|s| s.kind == kind)
    }
}
