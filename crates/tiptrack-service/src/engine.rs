//! The deterministic core of the service: raw messages, connection events and output ticks in,
//! fused tips and status out. No sockets, no clock: the live loop and replay both drive an
//! `Engine` with the same calls in the same order, which is what makes replay bit-exact.

use std::collections::{BTreeMap, HashMap};

use serde::Serialize;
use tiptrack_igtl::{Content, CrcCheck, DecodeError, Message, Transform};

use crate::config::{wire_device_name, ServiceConfig};
use crate::framing::frame_of;
use crate::pipeline::{FusedTip, Mat4, Pipeline, Sample, SensorStatus};

/// Transport-side counts of one sensor.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SensorCounters {
    pub received: u64,
    pub valid: u64,
    /// Marked not OK by the sender (`TransformStatus`/`TransformValid`/`<Tool>Status`).
    pub invalid_status: u64,
    pub bad_crc: u64,
    /// Frames for this device that did not decode (wrong size, bad metadata, non-finite matrix).
    pub malformed: u64,
    pub last_arrival_ns: Option<i64>,
    pub last_valid_arrival_ns: Option<i64>,
    /// The sender's status word on the last sample ("OK" when it carried none).
    pub last_status: Option<String>,
    /// Arrival minus timestamp of the last sample, and the smallest seen: clock offset plus
    /// latency (the interim service does not separate the two).
    pub arrival_minus_stamp_last_ns: Option<i64>,
    pub arrival_minus_stamp_min_ns: Option<i64>,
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
    /// TRANSFORM/TDATA for a device no sensor is configured for.
    pub unknown_device: u64,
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
    pub estimator: Option<SensorStatus>,
}

pub struct Engine {
    config: ServiceConfig,
    pipeline: Box<dyn Pipeline>,
    by_device: HashMap<Vec<u8>, usize>,
    sensors: Vec<SensorCounters>,
    connections: BTreeMap<u32, ConnectionCounters>,
    crc: CrcCheck,
}

fn is_ok_status(s: &str) -> bool {
    // PLUS writes "OK" / "INVALID" / "MISSING" / "OUT_OF_VIEW" …; TransformValid is "true"/"false".
    matches!(s.trim().to_ascii_lowercase().as_str(), "ok" | "true" | "1" | "valid")
}

fn matrix_is_finite(t: &Transform) -> bool {
    t.matrix.iter().flatten().all(|v| v.is_finite())
}

impl Engine {
    pub fn new(config: ServiceConfig, pipeline: Box<dyn Pipeline>) -> Self {
        let mut by_device = HashMap::new();
        for (i, s) in config.sensors.iter().enumerate() {
            by_device.insert(s.device.as_bytes().to_vec(), i);
            by_device.insert(wire_device_name(&s.device).as_bytes().to_vec(), i);
        }
        let sensors = vec![SensorCounters::default(); config.sensors.len()];
        let crc = if config.verify_crc { CrcCheck::Verify } else { CrcCheck::Skip };
        Engine { config, pipeline, by_device, sensors, connections: BTreeMap::new(), crc }
    }

    pub fn config(&self) -> &ServiceConfig {
        &self.config
    }

    pub fn pipeline_name(&self) -> &str {
        self.pipeline.name()
    }

    pub fn connections(&self) -> &BTreeMap<u32, ConnectionCounters> {
        &self.connections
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
        let sensor =
            msg.metadata.get_str("IGTL_DEVICE_NAME").and_then(|n| self.by_device.get(n.as_bytes()).copied()).or(sensor);
        let stamp = (!msg.timestamp.is_unset()).then(|| msg.timestamp.to_nanos());
        let mut unknown = 0;
        let mut ignored = 0;
        let mut poses = 0;
        match &msg.content {
            Content::Transform(t) => match sensor {
                Some(i) => {
                    let status = msg
                        .metadata
                        .get_str("TransformStatus")
                        .or_else(|| msg.metadata.get_str("TransformValid"))
                        .map(str::to_string);
                    poses += usize::from(self.on_pose(i, stamp, arrival_ns, t, status));
                }
                None => unknown += 1,
            },
            Content::TData(td) => {
                for el in &td.elements {
                    let Some(&i) = self.by_device.get(el.name.as_bytes()) else {
                        unknown += 1;
                        continue;
                    };
                    let key = format!("{}Status", el.name);
                    let status = msg.metadata.get_str(&key).map(str::to_string);
                    poses += usize::from(self.on_pose(i, stamp, arrival_ns, &Transform::new(el.matrix), status));
                }
            }
            _ => ignored += 1,
        }
        let c = self.connections.entry(conn).or_default();
        c.unknown_device += unknown;
        c.ignored += ignored;
        poses
    }

    /// Whether it was a valid pose (given to the pipeline as a measurement).
    fn on_pose(&mut self, i: usize, stamp: Option<i64>, arrival_ns: i64, t: &Transform, status: Option<String>) -> bool {
        let cfg = &self.config.sensors[i];
        // Unstamped messages are taken as stamped on arrival, expressed on the sensor clock.
        let t_sensor = stamp.unwrap_or(arrival_ns + cfg.clock_offset_ns());
        let s = &mut self.sensors[i];
        s.received += 1;
        s.last_arrival_ns = Some(arrival_ns);
        if let Some(stamp) = stamp {
            let d = arrival_ns - stamp;
            s.arrival_minus_stamp_last_ns = Some(d);
            s.arrival_minus_stamp_min_ns = Some(s.arrival_minus_stamp_min_ns.map_or(d, |m| m.min(d)));
        }
        let ok = status.as_deref().is_none_or(is_ok_status);
        s.last_status = Some(status.clone().unwrap_or_else(|| "OK".into()));
        if !ok {
            s.invalid_status += 1;
            let sample = Sample::Invalid { status: status.unwrap_or_default() };
            self.pipeline.on_sample(i, t_sensor, arrival_ns, &sample);
            return false;
        }
        if !matrix_is_finite(t) {
            s.malformed += 1;
            return false;
        }
        s.valid += 1;
        s.last_valid_arrival_ns = Some(arrival_ns);
        let matrix: Mat4 = t.matrix;
        self.pipeline.on_sample(i, t_sensor, arrival_ns, &Sample::Pose { matrix });
        true
    }

    /// The output at scheduled reference time `t_ns`.
    pub fn on_tick(&mut self, t_ns: i64) -> Option<FusedTip> {
        self.pipeline.output(t_ns)
    }

    pub fn sensor_reports(&self, t_ns: i64) -> Vec<SensorReport> {
        let est = self.pipeline.status();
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
                    estimator: est.get(i).cloned(),
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{SensorConfig, SensorKind};
    use crate::pipeline::InterimPipeline;
    use tiptrack_igtl::Timestamp;

    fn engine() -> Engine {
        let c = ServiceConfig::with_sensors(vec![SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical)]);
        let p = InterimPipeline::new(&c).unwrap();
        Engine::new(c, Box::new(p))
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
