//! The deterministic core of the service: raw messages, connection events and output ticks in,
//! fused tips and status out. No sockets, no clock: the live loop and replay both drive an
//! `Engine` with the same calls in the same order, which is what makes replay bit-exact.

use std::collections::{BTreeMap, HashMap};

use serde::Serialize;
use nalgebra::{Quaternion, UnitQuaternion};
use tiptrack_igtl::{Content, CrcCheck, DecodeError, Message, PositionForm};

use crate::config::{wire_device_name, ServiceConfig};
use crate::framing::frame_of;
use crate::pipeline::{ClockStatus, EmCorrectionStatus, FusedTip, Mat4, Pipeline, Sample, SensorStatus};

/// Transport-side counts of one sensor.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SensorCounters {
    pub received: u64,
    pub valid: u64,
    /// Marked not OK by the sender (`TransformStatus`/`TransformValid`/`<Tool>Status`).
    pub invalid_status: u64,
    pub bad_crc: u64,
    /// Frames (or TDATA/QTDATA elements) for this device that did not decode or give no pose:
    /// wrong size, bad metadata, a matrix that is not finite or not rigid (scaled, sheared,
    /// reflected: `matrix_is_rigid`), a quaternion that is not unit, a 12-byte
    /// POSITION (no orientation) for a sensor with a tip offset.
    pub malformed: u64,
    /// SENSOR messages of an acoustic sensor in a unit that is not a length (or an unexpected
    /// prefix): refused, not guessed.
    #[serde(skip_serializing_if = "is_zero")]
    pub wrong_unit: u64,
    pub last_arrival_ns: Option<i64>,
    /// Valid stamped poses of its `clock_via` tool, given to its online clock.
    pub clock_via_samples: u64,
    pub last_valid_arrival_ns: Option<i64>,
    /// The sender's status word on the last sample ("OK" when it carried none).
    pub last_status: Option<String>,
    /// Arrival minus timestamp of the last sample, and the smallest seen: clock offset plus
    /// latency (the interim service does not separate the two).
    pub arrival_minus_stamp_last_ns: Option<i64>,
    pub arrival_minus_stamp_min_ns: Option<i64>,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

/// Counts of one upstream connection.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ConnectionCounters {
    pub peer: String,
    pub connected_ns: i64,
    pub closed_ns: Option<i64>,
    pub close_reason: Option<String>,
    pub frames: u64,
    pub bad_crc: u64,
    pub malformed: u64,
    /// TRANSFORM/POSITION (or TDATA/QTDATA element) for a device no sensor is configured for.
    pub unknown_device: u64,
    /// The same by device name (the first MAX_UNKNOWN_NAMES names; the rest only in the count):
    /// a device named other than the configuration says is the usual first-hour mistake.
    pub unknown_devices: BTreeMap<String, u64>,
    /// STATUS keep-alives and other types the engine does not use.
    pub ignored: u64,
}

/// The per-sensor status message (JSON in the `<name>Status` STRING).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SensorReport {
    pub t_ns: i64,
    pub sensor: String,
    pub device: String,
    /// A valid sample arrived within the stale timeout and the last one was valid.
    pub line_of_sight: bool,
    pub stale: bool,
    pub ms_since_valid: Option<f64>,
    pub clock_offset_plus_latency_ms: Option<f64>,
    pub clock_offset_plus_latency_min_ms: Option<f64>,
    #[serde(flatten)]
    pub counters: SensorCounters,
    /// The sensor's clock: configured, or as found online (offset, drift, their σ, …).
    pub clock: Option<ClockStatus>,
    /// Online clock only: the sensor's bias against the clock reference at the current tip
    /// position (mm), i.e. the local EM field distortion plus registration error, and its norm.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bias_mm: Option<[f64; 3]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bias_norm_mm: Option<f64>,
    pub estimator: Option<SensorStatus>,
    /// Methods patent / tiptrack, on the em sensor they correct: the shaft coil's latest bias and
    /// the correction applied at the tip coil, each with its covariance, the change alarms (a new
    /// distorter) and the gates' counts.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub em_correction: Option<EmCorrectionStatus>,
}

/// Distinct unknown device names kept per connection (a sender of many tools is still listed).
pub const MAX_UNKNOWN_NAMES: usize = 32;

pub struct Engine {
    /// Unknown device names not yet reported, and all reported (the service logs each once).
    new_unknown: Vec<String>,
    unknown_reported: std::collections::BTreeSet<String>,
    config: ServiceConfig,
    pipeline: Box<dyn Pipeline>,
    by_device: HashMap<Vec<u8>, usize>,
    /// `clock_via` devices → the sensor whose clock they inform; `probe_device`s → the
    /// ultrasound sensor whose probe they track; `shaft_coils` → the em sensor they belong to.
    via_device: HashMap<Vec<u8>, (usize, Extra)>,
    sensors: Vec<SensorCounters>,
    connections: BTreeMap<u32, ConnectionCounters>,
    crc: CrcCheck,
}

/// What a device other than a sensor's own is to that sensor.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Extra {
    ClockVia,
    Probe,
    ShaftCoil(usize),
}

fn is_ok_status(s: &str) -> bool {
    // PLUS writes "OK" / "INVALID" / "MISSING" / "OUT_OF_VIEW" …; TransformValid is "true"/"false".
    matches!(s.trim().to_ascii_lowercase().as_str(), "ok" | "true" | "1" | "valid")
}

fn matrix_is_finite(m: &Mat4) -> bool {
    m.iter().flatten().all(|v| v.is_finite())
}

/// How far a received rotation may be from orthonormal (entries of RᵀR − I) and the bottom row
/// from (0, 0, 0, 1): float32 on the wire rounds at ~1e-7, so this only refuses what is not a
/// rigid motion at all (a scale, a shear, a reflection, a projective row).
const RIGID_TOLERANCE: f64 = 1e-3;

/// Finite, rotation orthonormal with determinant +1, bottom row (0, 0, 0, 1): a pose. A scaled
/// or sheared "pose" would move the tip offset by the scale and is refused (counted malformed).
fn matrix_is_rigid(m: &Mat4) -> bool {
    if !matrix_is_finite(m) {
        return false;
    }
    let bottom = [0.0, 0.0, 0.0, 1.0];
    if m[3].iter().zip(bottom).any(|(a, b)| (a - b).abs() > RIGID_TOLERANCE) {
        return false;
    }
    let r = nalgebra::Matrix3::from_fn(|i, j| m[i][j]);
    let off = (r.transpose() * r - nalgebra::Matrix3::identity()).abs().max();
    off <= RIGID_TOLERANCE && r.determinant() > 0.0
}

/// A quaternion (x, y, z, w) is taken as a rotation if its norm is within this of 1 (float32
/// rounding is ~1e-7; a sender that normalised in float32 arithmetic stays far inside).
const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

/// ToolToTracker from a position and a unit quaternion (x, y, z, w), as POSITION and QTDATA carry
/// them; `None` if not finite or not unit.
fn pose_from_quaternion(position: &[f64; 3], q: &[f64; 4]) -> Option<Mat4> {
    let q = Quaternion::new(q[3], q[0], q[1], q[2]);
    let finite = position.iter().chain(q.coords.iter()).all(|v| v.is_finite());
    if !finite || (q.norm() - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return None;
    }
    let r = UnitQuaternion::new_normalize(q).to_rotation_matrix();
    let mut m = [[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]];
    for (i, row) in m.iter_mut().take(3).enumerate() {
        for (j, v) in row.iter_mut().take(3).enumerate() {
            *v = r[(i, j)];
        }
        row[3] = position[i];
    }
    Some(m)
}

impl Engine {
    pub fn new(config: ServiceConfig, pipeline: Box<dyn Pipeline>) -> Self {
        let mut by_device = HashMap::new();
        let mut via_device = HashMap::new();
        for (i, s) in config.sensors.iter().enumerate() {
            by_device.insert(s.device.as_bytes().to_vec(), i);
            by_device.insert(wire_device_name(&s.device).as_bytes().to_vec(), i);
            let coils = s.shaft_coils.iter().enumerate().map(|(j, c)| (Some(&c.device), Extra::ShaftCoil(j)));
            // Shaft coils last: one that is also the clock_via informs the clock through the estimator.
            for (extra, kind) in [(s.clock_via.as_ref(), Extra::ClockVia), (s.probe_device.as_ref(), Extra::Probe)].into_iter().chain(coils) {
                if let Some(d) = extra {
                    via_device.insert(d.as_bytes().to_vec(), (i, kind));
                    via_device.insert(wire_device_name(d).as_bytes().to_vec(), (i, kind));
                }
            }
        }
        let sensors = vec![SensorCounters::default(); config.sensors.len()];
        let crc = if config.verify_crc { CrcCheck::Verify } else { CrcCheck::Skip };
        Engine { config, pipeline, by_device, via_device, sensors, connections: BTreeMap::new(), crc, new_unknown: Vec::new(), unknown_reported: Default::default() }
    }

    pub fn config(&self) -> &ServiceConfig {
        &self.config
    }

    pub fn pipeline_name(&self) -> &str {
        self.pipeline.name()
    }

    /// The motion's q in force now (mm²/s³; see Pipeline::motion_q_mm2_s3).
    pub fn motion_q_mm2_s3(&self) -> Option<f64> {
        self.pipeline.motion_q_mm2_s3()
    }

    pub fn connections(&self) -> &BTreeMap<u32, ConnectionCounters> {
        &self.connections
    }

    /// Device names no sensor is configured for, each once, as they first arrive.
    pub fn take_new_unknown(&mut self) -> Vec<String> {
        std::mem::take(&mut self.new_unknown)
    }

    /// The configured devices, for a message about one that is not.
    pub fn configured_devices(&self) -> Vec<&str> {
        self.config.sensors.iter().map(|s| s.device.as_str()).collect()
    }

    pub fn sensor_counters(&self) -> &[SensorCounters] {
        &self.sensors
    }

    pub fn on_connect(&mut self, conn: u32, t_ns: i64, peer: &str) {
        self.connections
            .insert(conn, ConnectionCounters { peer: peer.into(), connected_ns: t_ns, ..Default::default() });
    }

    pub fn on_disconnect(&mut self, conn: u32, t_ns: i64, reason: &str) {
        let c = self.connections.entry(conn).or_default();
        c.closed_ns = Some(t_ns);
        c.close_reason = Some(reason.into());
    }

    /// One complete message from upstream connection `conn` (raw header + body). Returns how
    /// many valid poses it gave the pipeline (TDATA can carry several).
    pub fn on_frame(&mut self, conn: u32, arrival_ns: i64, raw: &[u8]) -> usize {
        let Some(frame) = frame_of(raw) else { return 0 };
        let sensor = self.by_device.get(frame.header.device_name.as_bytes()).copied();
        let c = self.connections.entry(conn).or_default();
        c.frames += 1;
        let msg = match Message::decode_with(&frame, self.crc) {
            Ok(m) => m,
            Err(e) => {
                let crc = matches!(e, DecodeError::CrcMismatch { .. });
                match sensor {
                    Some(i) if crc => self.sensors[i].bad_crc += 1,
                    Some(i) => self.sensors[i].malformed += 1,
                    None => {}
                }
                if crc {
                    c.bad_crc += 1;
                } else {
                    c.malformed += 1;
                }
                return 0;
            }
        };
        // PlusServer's full name for a device truncated to 20 bytes in the header.
        let full_name = msg.metadata.get_str("IGTL_DEVICE_NAME");
        let sensor = full_name.and_then(|n| self.by_device.get(n.as_bytes()).copied()).or(sensor);
        let via = match sensor {
            Some(_) => None,
            None => full_name
                .and_then(|n| self.via_device.get(n.as_bytes()))
                .or_else(|| self.via_device.get(frame.header.device_name.as_bytes()))
                .copied(),
        };
        let stamp = (!msg.timestamp.is_unset()).then(|| msg.timestamp.to_nanos());
        let mut unknown: Vec<String> = Vec::new();
        let mut ignored = 0;
        let header_name = || full_name.map(str::to_string).unwrap_or_else(|| frame.header.device_name.to_string());
        let mut poses = 0;
        let transform_status = || {
            msg.metadata.get_str("TransformStatus").or_else(|| msg.metadata.get_str("TransformValid")).map(str::to_string)
        };
        let tool_status = |name: &str| msg.metadata.get_str(&format!("{name}Status")).map(str::to_string);
        match &msg.content {
            Content::Transform(t) => match (sensor, via) {
                (Some(i), _) => poses += usize::from(self.on_pose(i, stamp, arrival_ns, Some(t.matrix), transform_status())),
                (None, Some((i, extra))) => self.on_clock_via(i, extra, stamp, arrival_ns, &t.matrix, transform_status()),
                (None, None) => unknown.push(header_name()),
            },
            Content::Position(p) => match sensor {
                Some(i) => {
                    // The 12-byte form has no orientation: enough only if the tip is the tool's origin.
                    let has_orientation = p.form != PositionForm::PositionOnly;
                    let pose = pose_from_quaternion(&p.position, &p.quaternion)
                        .filter(|_| has_orientation || self.config.sensors[i].tip_offset_mm == [0.0; 3]);
                    poses += usize::from(self.on_pose(i, stamp, arrival_ns, pose, transform_status()));
                }
                None => unknown.push(header_name()),
            },
            Content::TData(td) => {
                for el in &td.elements {
                    let Some(&i) = self.by_device.get(el.name.as_bytes()) else {
                        unknown.push(el.name.to_string());
                        continue;
                    };
                    poses += usize::from(self.on_pose(i, stamp, arrival_ns, Some(el.matrix), tool_status(&el.name.to_string())));
                }
            }
            Content::QtData(qt) => {
                for el in &qt.elements {
                    let Some(&i) = self.by_device.get(el.name.as_bytes()) else {
                        unknown.push(el.name.to_string());
                        continue;
                    };
                    let pose = pose_from_quaternion(&el.position, &el.quaternion);
                    poses += usize::from(self.on_pose(i, stamp, arrival_ns, pose, tool_status(&el.name.to_string())));
                }
            }
            Content::Sensor(sn) => match sensor {
                Some(i) if self.config.sensors[i].kind == crate::config::SensorKind::Acoustic => {
                    poses += usize::from(self.on_ranges(i, stamp, arrival_ns, Some((&sn.data[..], sn.length_to_mm())), transform_status()));
                }
                // A SENSOR for a posed sensor says nothing it can use.
                Some(i) => self.sensors[i].malformed += 1,
                None => unknown.push(header_name()),
            },
            // NDARRAY carries no unit: ranges in mm, as configured. A matrix or complex values
            // are not one range per beacon (counted malformed).
            Content::NdArray(nd) => match sensor {
                Some(i) if self.config.sensors[i].kind == crate::config::SensorKind::Acoustic => {
                    poses += usize::from(self.on_ranges(i, stamp, arrival_ns, nd.as_vector().map(|v| (v, Some(1.0))), transform_status()));
                }
                Some(i) => self.sensors[i].malformed += 1,
                None => unknown.push(header_name()),
            },
            _ => ignored += 1,
        }
        let c = self.connections.entry(conn).or_default();
        c.unknown_device += unknown.len() as u64;
        for name in unknown {
            if let Some(n) = c.unknown_devices.get_mut(&name) {
                *n += 1;
            } else if c.unknown_devices.len() < MAX_UNKNOWN_NAMES {
                c.unknown_devices.insert(name.clone(), 1);
                if self.unknown_reported.insert(name.clone()) {
                    self.new_unknown.push(name);
                }
            }
        }
        c.ignored += ignored;
        poses
    }

    /// A message of sensor `i` counted (arrival, stamp, status word): its time on the sensor's
    /// clock (unstamped: taken as stamped on arrival, expressed on that clock) and whether its
    /// status is OK.
    fn received(&mut self, i: usize, stamp: Option<i64>, arrival_ns: i64, status: Option<&str>) -> (i64, bool) {
        let t_sensor = stamp.unwrap_or(arrival_ns + self.config.sensors[i].clock_offset_ns());
        let s = &mut self.sensors[i];
        s.received += 1;
        s.last_arrival_ns = Some(arrival_ns);
        if let Some(stamp) = stamp {
            let d = arrival_ns - stamp;
            s.arrival_minus_stamp_last_ns = Some(d);
            s.arrival_minus_stamp_min_ns = Some(s.arrival_minus_stamp_min_ns.map_or(d, |m| m.min(d)));
        }
        s.last_status = Some(status.unwrap_or("OK").to_string());
        (t_sensor, status.is_none_or(is_ok_status))
    }

    /// Whether it was a valid pose (given to the pipeline as a measurement). `pose`: `None` if
    /// the message could not give one (a bad quaternion; counted malformed).
    fn on_pose(&mut self, i: usize, stamp: Option<i64>, arrival_ns: i64, pose: Option<Mat4>, status: Option<String>) -> bool {
        let (t_sensor, ok) = self.received(i, stamp, arrival_ns, status.as_deref());
        let (cfg, s) = (&self.config.sensors[i], &mut self.sensors[i]);
        if !ok {
            s.invalid_status += 1;
            let sample = Sample::Invalid { status: status.unwrap_or_default() };
            self.pipeline.on_sample(i, t_sensor, arrival_ns, &sample);
            return false;
        }
        // An acoustic sensor sends ranges (SENSOR), never a pose.
        let acoustic = cfg.kind == crate::config::SensorKind::Acoustic;
        let Some(matrix) = pose.filter(|m| !acoustic && matrix_is_rigid(m)) else {
            s.malformed += 1;
            return false;
        };
        s.valid += 1;
        s.last_valid_arrival_ns = Some(arrival_ns);
        self.pipeline.on_sample(i, t_sensor, arrival_ns, &Sample::Pose { matrix });
        true
    }

    /// An acoustic sensor's SENSOR message: one range per beacon (NaN: no answer), in mm or
    /// another length unit. Whether it was measured (given to the pipeline).
    /// `values`: the message's values and their factor to mm (`None`: a unit that is not a
    /// length); `None` if the message holds no vector of values (an NDARRAY matrix).
    fn on_ranges(&mut self, i: usize, stamp: Option<i64>, arrival_ns: i64, values: Option<(&[f64], Option<f64>)>, status: Option<String>) -> bool {
        let (t_sensor, ok) = self.received(i, stamp, arrival_ns, status.as_deref());
        let (beacons, s) = (self.config.sensors[i].beacons_mm.len(), &mut self.sensors[i]);
        if !ok {
            s.invalid_status += 1;
            return false;
        }
        let Some((data, to_mm)) = values else {
            s.malformed += 1;
            return false;
        };
        let Some(to_mm) = to_mm else {
            s.wrong_unit += 1;
            return false;
        };
        if data.len() != beacons {
            s.malformed += 1;
            return false;
        }
        s.valid += 1;
        s.last_valid_arrival_ns = Some(arrival_ns);
        let sample = Sample::Ranges { mm: data.iter().map(|r| r * to_mm).collect() };
        self.pipeline.on_sample(i, t_sensor, arrival_ns, &sample);
        true
    }

    /// A pose of sensor `i`'s `clock_via` tool (to its online clock), of its ultrasound probe or
    /// of one of its shaft coils, if valid and stamped.
    fn on_clock_via(&mut self, i: usize, extra: Extra, stamp: Option<i64>, arrival_ns: i64, m: &Mat4, status: Option<String>) {
        let ok = status.as_deref().is_none_or(is_ok_status);
        // An unstamped pose carries no timing information.
        if let (true, true, Some(t)) = (ok, matrix_is_rigid(m), stamp) {
            self.sensors[i].clock_via_samples += 1;
            let sample = match extra {
                Extra::ClockVia => Sample::ClockVia { matrix: *m },
                Extra::Probe => Sample::Probe { matrix: *m },
                Extra::ShaftCoil(index) => Sample::ShaftCoil { index, matrix: *m },
            };
            self.pipeline.on_sample(i, t, arrival_ns, &sample);
        }
    }

    /// The pipeline's deferred work (see `Pipeline::idle`): after the outputs have been sent, and
    /// before a status or summary is read.
    pub fn idle(&mut self) {
        self.pipeline.idle();
    }

    /// The output at scheduled reference time `t_ns`.
    pub fn on_tick(&mut self, t_ns: i64) -> Option<FusedTip> {
        self.pipeline.output(t_ns)
    }

    pub fn sensor_reports(&self, t_ns: i64) -> Vec<SensorReport> {
        let est = self.pipeline.status();
        let clocks = self.pipeline.clocks();
        let corrections = self.pipeline.em_corrections();
        self.config
            .sensors
            .iter()
            .zip(&self.sensors)
            .enumerate()
            .map(|(i, (cfg, c))| {
                let since = c.last_valid_arrival_ns.map(|a| t_ns - a);
                let stale = since.is_none_or(|d| d > cfg.stale_timeout_ns());
                let last_ok = c.last_status.as_deref().is_none_or(is_ok_status);
                let ms = |ns: i64| ns as f64 / 1e6;
                let clock = clocks.get(i).cloned();
                let bias_mm = clock.as_ref().and_then(|c| c.bias_mm);
                SensorReport {
                    t_ns,
                    sensor: cfg.name.clone(),
                    device: cfg.device.clone(),
                    line_of_sight: !stale && last_ok,
                    stale,
                    ms_since_valid: since.map(ms),
                    clock_offset_plus_latency_ms: c.arrival_minus_stamp_last_ns.map(ms),
                    clock_offset_plus_latency_min_ms: c.arrival_minus_stamp_min_ns.map(ms),
                    counters: c.clone(),
                    clock,
                    bias_mm,
                    bias_norm_mm: bias_mm.map(|b| b.iter().map(|v| v * v).sum::<f64>().sqrt()),
                    estimator: est.get(i).cloned(),
                    em_correction: corrections.iter().find(|c| c.sensor == cfg.name).cloned(),
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{SensorConfig, SensorKind};
    use tiptrack_igtl::{Timestamp, Transform};

    fn engine() -> Engine {
        let c = ServiceConfig::with_sensors(vec![SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical)]);
        let p = crate::pipeline::by_name("interim", &c).unwrap();
        Engine::new(c, p)
    }

    fn transform(name: &str, t_ns: i64, status: Option<&str>) -> Vec<u8> {
        let mut m = Message::new(name, Content::Transform(Transform::IDENTITY)).unwrap();
        m.timestamp = Timestamp::from_nanos(t_ns).unwrap();
        if let Some(s) = status {
            m.version = 2;
            m.metadata.push_str("TransformStatus", s);
        }
        m.encode().unwrap()
    }

    /// Records what reaches the pipeline.
    struct Spy(std::sync::Arc<std::sync::Mutex<Vec<(usize, Sample)>>>);

    impl Pipeline for Spy {
        fn name(&self) -> &str {
            "spy"
        }
        fn on_sample(&mut self, sensor: usize, _: i64, _: i64, sample: &Sample) {
            self.0.lock().unwrap().push((sensor, sample.clone()));
        }
        fn output(&mut self, _: i64) -> Option<FusedTip> {
            None
        }
        fn status(&self) -> Vec<SensorStatus> {
            Vec::new()
        }
        fn clocks(&self) -> Vec<ClockStatus> {
            Vec::new()
        }
    }

    fn stamped(name: &str, content: Content, t_ns: i64, meta: &[(&str, &str)]) -> Vec<u8> {
        let mut m = Message::new(name, content).unwrap();
        m.timestamp = Timestamp::from_nanos(t_ns).unwrap();
        if !meta.is_empty() {
            m.version = 2;
            for (k, v) in meta {
                m.metadata.push_str(k, v);
            }
        }
        m.encode().unwrap()
    }

    #[test]
    fn position_qtdata_and_tdata_map_to_their_sensors() {
        use tiptrack_igtl::{Position, QtData, QtDataElement, TData, TDataElement, ToolName};
        let mut stylus = SensorConfig::new("stylus", "StylusToTracker", SensorKind::Optical);
        stylus.tip_offset_mm = [0.0, 0.0, 100.0];
        let probe = SensorConfig::new("probe", "ProbeToTracker", SensorKind::Optical);
        let needle = SensorConfig::new("needle", "NeedleToTracker", SensorKind::Optical);
        let c = ServiceConfig::with_sensors(vec![stylus, probe, needle]);
        let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let mut e = Engine::new(c, Box::new(Spy(seen.clone())));
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let quarter_turn_z = [0.0, 0.0, h, h]; // (x, y, z, w): 90° about z

        // POSITION, the spec's 28 bytes: position and orientation.
        let pos = Position::new([1.0, 2.0, 3.0], quarter_turn_z);
        assert_eq!(e.on_frame(1, 10, &stamped("StylusToTracker", Content::Position(pos), 5, &[])), 1);
        let (i, Sample::Pose { matrix: m }) = seen.lock().unwrap()[0].clone() else { panic!("a pose") };
        assert_eq!(i, 0);
        let expect = [[0.0, -1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0]];
        for (row, want) in m.iter().zip(expect) {
            for (v, w) in row.iter().zip(want) {
                assert!((v - w).abs() < 1e-6, "{m:?}");
            }
        }
        // The 12-byte form has no orientation: the stylus's tip cannot be placed (malformed);
        // the probe's origin can.
        let bare = Position { form: PositionForm::PositionOnly, ..pos };
        assert_eq!(e.on_frame(1, 20, &stamped("StylusToTracker", Content::Position(bare), 15, &[])), 0);
        assert_eq!(e.on_frame(1, 30, &stamped("ProbeToTracker", Content::Position(bare), 25, &[])), 1);

        // QTDATA: one element per tool; a non-unit quaternion is that element's malformed input,
        // an unknown name is counted, a tool marked not OK is an invalid sample, the rest goes on.
        let el = |name: &str, q: [f64; 4]| QtDataElement {
            name: ToolName::new(name).unwrap(),
            tool_type: 2,
            position: [4.0, 5.0, 6.0],
            quaternion: q,
        };
        let qt = QtData {
            elements: vec![
                el("ProbeToTracker", [0.0, 0.0, 0.0, 2.0]),
                el("Unknown", quarter_turn_z),
                el("StylusToTracker", quarter_turn_z),
                el("NeedleToTracker", quarter_turn_z),
            ],
        };
        let meta = [("NeedleToTrackerStatus", "OUT_OF_VIEW")];
        assert_eq!(e.on_frame(1, 40, &stamped("TrackerData", Content::QtData(qt), 35, &meta)), 1);

        // TDATA likewise: a non-finite matrix is malformed for its tool only.
        let mut nan = Transform::IDENTITY.matrix;
        nan[0][3] = f64::NAN;
        let td = TData {
            elements: vec![
                TDataElement { name: ToolName::new("NeedleToTracker").unwrap(), tool_type: 2, matrix: nan },
                TDataElement { name: ToolName::new("ProbeToTracker").unwrap(), tool_type: 2, matrix: Transform::IDENTITY.matrix },
            ],
        };
        assert_eq!(e.on_frame(1, 50, &stamped("TrackerData", Content::TData(td), 45, &[])), 1);

        let r = e.sensor_reports(60);
        let counts = |k: usize| {
            let c = &r[k].counters;
            (c.received, c.valid, c.invalid_status, c.malformed)
        };
        assert_eq!(counts(0), (3, 2, 0, 1), "stylus: POSITION, bare POSITION (malformed), QTDATA");
        assert_eq!(counts(1), (3, 2, 0, 1), "probe: bare POSITION, bad quaternion, TDATA");
        assert_eq!(counts(2), (2, 0, 1, 1), "needle: OUT_OF_VIEW in QTDATA, NaN in TDATA");
        assert_eq!(e.connections()[&1].unknown_device, 1);
        assert_eq!(e.connections()[&1].unknown_devices.get("Unknown"), Some(&1), "listed by name");
        assert_eq!(e.take_new_unknown(), vec!["Unknown".to_string()], "reported once");
        assert_eq!(e.on_frame(1, 70, &stamped("TrackerData", Content::QtData(QtData { elements: vec![el("Unknown", quarter_turn_z)] }), 65, &[])), 0);
        assert!(e.take_new_unknown().is_empty(), "not again");
        assert_eq!(e.connections()[&1].unknown_devices.get("Unknown"), Some(&2));
        let poses = seen.lock().unwrap().iter().filter(|(_, s)| matches!(s, Sample::Pose { .. })).count();
        assert_eq!(poses, 4, "the valid ones, each once");
    }

    #[test]
    fn ndarray_ranges_reach_an_acoustic_sensor_and_anything_else_is_counted() {
        use tiptrack_igtl::{NdArray, ScalarType};
        let mut acoustic = SensorConfig::new("acoustic", "AcousticRanges", SensorKind::Acoustic);
        acoustic.beacons_mm = vec![[-150.0, -150.0, -100.0], [150.0, -150.0, -120.0], [0.0, 170.0, -90.0], [20.0, 10.0, 150.0]];
        let stylus = SensorConfig::new("stylus", "StylusToTracker", SensorKind::Optical);
        let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let mut e = Engine::new(ServiceConfig::with_sensors(vec![acoustic, stylus]), Box::new(Spy(seen.clone())));
        let nd = |t: ScalarType, size: Vec<u16>, data: Vec<f64>| Content::NdArray(NdArray { scalar_type: t, size, data });
        // float64 and int16 vectors of four ranges (mm), a 4 × 1 column: taken.
        let r = vec![250.0, 260.0, 270.0, 280.0];
        assert_eq!(e.on_frame(1, 10, &stamped("AcousticRanges", nd(ScalarType::Float64, vec![4], r.clone()), 5, &[])), 1);
        assert_eq!(e.on_frame(1, 20, &stamped("AcousticRanges", nd(ScalarType::Int16, vec![4], r.clone()), 15, &[])), 1);
        assert_eq!(e.on_frame(1, 30, &stamped("AcousticRanges", nd(ScalarType::Float32, vec![4, 1], r.clone()), 25, &[])), 1);
        // A 2 × 2 matrix, three ranges, complex values: malformed.
        assert_eq!(e.on_frame(1, 40, &stamped("AcousticRanges", nd(ScalarType::Float64, vec![2, 2], r.clone()), 35, &[])), 0);
        assert_eq!(e.on_frame(1, 50, &stamped("AcousticRanges", nd(ScalarType::Float64, vec![3], r[..3].to_vec()), 45, &[])), 0);
        assert_eq!(e.on_frame(1, 60, &stamped("AcousticRanges", nd(ScalarType::Complex, vec![2], r.clone()), 55, &[])), 0);
        // For a posed sensor an NDARRAY says nothing it can use.
        assert_eq!(e.on_frame(1, 70, &stamped("StylusToTracker", nd(ScalarType::Float64, vec![4], r.clone()), 65, &[])), 0);
        let reports = e.sensor_reports(80);
        let c = |k: usize| (reports[k].counters.received, reports[k].counters.valid, reports[k].counters.malformed);
        assert_eq!(c(0), (6, 3, 3));
        assert_eq!(c(1).2, 1);
        let ranges: Vec<Vec<f64>> = seen.lock().unwrap().iter().filter_map(|(_, s)| match s {
            Sample::Ranges { mm } => Some(mm.clone()),
            _ => None,
        }).collect();
        assert_eq!(ranges, vec![r.clone(), r.clone(), r]);
    }

    #[test]
    fn counts_every_kind_of_input() {
        let mut e = engine();
        e.on_connect(1, 0, "127.0.0.1:18944");
        e.on_frame(1, 1_010_000_000, &transform("StylusToTracker", 1_000_000_000, Some("OK")));
        e.on_frame(1, 1_020_000_000, &transform("StylusToTracker", 1_016_000_000, Some("OUT_OF_VIEW")));
        let mut bad = transform("StylusToTracker", 1_030_000_000, None);
        bad[60] ^= 0xff;
        e.on_frame(1, 1_040_000_000, &bad);
        e.on_frame(1, 1_050_000_000, &transform("Other", 1_000_000_000, None));
        let r = &e.sensor_reports(1_060_000_000)[0];
        assert_eq!(
            (r.counters.received, r.counters.valid, r.counters.invalid_status, r.counters.bad_crc),
            (2, 1, 1, 1)
        );
        assert!(!r.line_of_sight, "last sample was OUT_OF_VIEW");
        assert!(!r.stale);
        assert_eq!(r.clock_offset_plus_latency_min_ms, Some(4.0));
        assert_eq!(e.connections()[&1].unknown_device, 1);
        assert!(e.on_tick(1_060_000_000).is_some());
        assert!(e.sensor_reports(2_000_000_000)[0].stale);
    }
}
