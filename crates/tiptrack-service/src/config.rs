//! Service configuration: where to connect, where to listen, the sensors and their geometry.
//!
//! The on-disk form is TOML (read by the Python face with `tomllib`, see docs/serve.md); the
//! engine receives the same tree as JSON, so one serde definition checks both. Unknown keys are
//! errors, so a misspelt option never silently falls back to its default.

use std::net::IpAddr;

use serde::{Deserialize, Serialize};
use tiptrack_igtl::DeviceName;

use crate::error::ServiceError;
use crate::pipeline::Mat4;

pub const DEFAULT_CONNECT: &str = "127.0.0.1:18944";
pub const DEFAULT_LISTEN: &str = "127.0.0.1:18945";
/// Name of the fused output TRANSFORM.
pub const DEFAULT_OUTPUT_DEVICE: &str = "TipToReference";
/// Longest sensor name: its status STRING is named `<name>Status`, within the 20-byte DEVICE_NAME.
pub const MAX_SENSOR_NAME: usize = 20 - "Status".len();

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SensorKind {
    Optical,
    Em,
    Us,
    Force,
}

/// When fused outputs go out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OutputMode {
    /// On a fixed grid of the reference clock at `rate_hz` (what Slicer wants).
    #[default]
    Tick,
    /// Once per received sample, at its arrival time (lowest latency; also what the latency
    /// benchmark measures). Status messages still go out at `status_rate_hz`.
    OnArrival,
}

/// What a full per-client queue does (see docs/serve.md, "Slow clients").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OverflowPolicy {
    /// Drop the oldest queued message and count it; the client sees the newest data.
    #[default]
    DropOldest,
    /// Close the client: for consumers that must not miss a message.
    Disconnect,
}

/// One tracked tool as it arrives from PlusServer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// Our name for the sensor (status messages, logs): at most 14 bytes.
    pub name: String,
    /// OpenIGTLink device name of its TRANSFORM (or TDATA tool name), e.g. `StylusToTracker`.
    /// Longer than 20 bytes is allowed: PlusServer truncates the header field to 20 and sends the
    /// full name as `IGTL_DEVICE_NAME` metadata (v2); either form is matched.
    pub device: String,
    pub kind: SensorKind,
    /// The tip in the tool's own frame, mm (pivot calibration result).
    #[serde(default)]
    pub tip_offset_mm: [f64; 3],
    /// TrackerToReference: maps the tracker's frame (the `To` side of `device`) to Reference.
    #[serde(default = "identity")]
    pub to_reference: Mat4,
    /// Position noise σ of the tool, mm (isotropic); with `orientation_noise_deg` the tip's
    /// covariance also has the lever-arm term.
    #[serde(default = "default_noise")]
    pub noise_mm: f64,
    /// Orientation noise of the tool, 1σ per axis (degrees): on the lever arm to the tip it adds
    /// σ²(|u|² I − u u') to the tip's covariance (u = tip offset in Reference), the dominant
    /// term for an optical marker far from the tip. 0: `noise_mm` alone (isotropic).
    #[serde(default)]
    pub orientation_noise_deg: f64,
    /// No valid sample for this long marks the sensor stale.
    #[serde(default = "default_stale")]
    pub stale_timeout_ms: f64,
    /// `online`: the clock offset and drift against the reference sensor are found live
    /// (`clock_reference`); `configured`: `clock_offset_ms` (0 if absent). Default: online for
    /// an `em` or `us` sensor when there is a reference sensor and `clock_offset_ms` is absent,
    /// otherwise configured (see [`ServiceConfig::clocks`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clock: Option<ClockMode>,
    /// Sensor clock minus reference clock, ms (known offset; 0 when PLUS runs on this machine).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clock_offset_ms: Option<f64>,
    /// Online clock: read it from this other tool of the same tracker (same clock, same
    /// `to_reference`), rigidly fixed to the clock reference's tool, instead of from this
    /// sensor's tip (e.g. `EM0ToEmTracker`, a coil on the shaft, for the tip coil `EM2ToEmTracker`:
    /// a flexing tip cannot then pass for a time shift, and the point is nearer the marker).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clock_via: Option<String>,
    /// Where `clock_via`'s origin sits in the clock reference's tool frame, mm (e.g. EM0's
    /// position in Stylus coordinates).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clock_via_offset_mm: Option<[f64; 3]>,
    /// Largest expected delay from a sample's time to its arrival here, ms. The fused pipeline's
    /// reorder window is the largest of these; a sample older than that on arrival is refused
    /// (counted as `too_late`).
    #[serde(default = "default_latency_max")]
    pub latency_max_ms: f64,
}

/// How a sensor's clock is known (the `clock` key of a sensor).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ClockMode {
    /// Found live against the reference sensor (tiptrack_core::clock_estimation::live).
    Online,
    /// `clock_offset_ms`, fixed.
    Configured,
}

/// A sensor's clock as the pipelines use it (resolved from `clock`, `clock_offset_ms` and
/// `clock_reference`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SensorClock {
    /// Fixed offset (sensor − reference clock, ns); `reference`: the sensor the online clocks
    /// are found against.
    Configured { offset_ns: i64, reference: bool },
    /// Found live against sensor `reference`.
    Online { reference: usize },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServiceConfig {
    /// OpenIGTLink servers to connect to (PlusServer), `HOST:PORT`.
    #[serde(default = "default_connect")]
    pub connect: Vec<String>,
    /// Where Slicer connects. Loopback unless configured otherwise.
    #[serde(default = "default_listen")]
    pub listen: String,
    /// Fused output rate on the reference clock.
    #[serde(default = "default_rate")]
    pub rate_hz: f64,
    /// `tick` (default) or `on-arrival`.
    #[serde(default)]
    pub output_mode: OutputMode,
    /// Rate of the per-sensor status STRINGs.
    #[serde(default = "default_status_rate")]
    pub status_rate_hz: f64,
    /// Peer IPs allowed to connect to `listen`; empty = any (safe while bound to loopback).
    #[serde(default)]
    pub allow: Vec<IpAddr>,
    /// Largest BODY_SIZE accepted from any peer; a larger header closes that connection.
    #[serde(default = "default_max_body")]
    pub max_message_bytes: u64,
    #[serde(default = "default_max_clients")]
    pub max_clients: usize,
    /// Messages queued per client before the overflow policy applies.
    #[serde(default = "default_queue")]
    pub client_queue: usize,
    #[serde(default)]
    pub on_overflow: OverflowPolicy,
    /// A client whose socket accepts nothing for this long is closed.
    #[serde(default = "default_write_timeout")]
    pub client_write_timeout_ms: u64,
    #[serde(default = "default_backoff_initial")]
    pub reconnect_initial_ms: u64,
    #[serde(default = "default_backoff_max")]
    pub reconnect_max_ms: u64,
    #[serde(default = "default_connect_timeout")]
    pub connect_timeout_ms: u64,
    /// Verify the CRC-64 of every incoming message (PLUS computes it even with its own check off).
    #[serde(default = "yes")]
    pub verify_crc: bool,
    /// Record every received message to this file.
    #[serde(default)]
    pub record: Option<String>,
    /// The recording is flushed to the OS at least this often; a SIGKILL loses at most this much.
    #[serde(default = "default_flush")]
    pub record_flush_ms: u64,
    #[serde(default = "default_output_device")]
    pub output_device: String,
    /// Process noise of the local trackers' (and the fusion center's) constant-velocity model (white-acceleration PSD,
    /// mm²/s³).
    #[serde(default = "default_q")]
    pub process_noise: f64,
    /// How far a sample's time (mapped to the reference clock) may be after its arrival before the
    /// fused pipeline refuses it as coming from the future (`from_the_future`): clock mapping
    /// error allowed, ms.
    #[serde(default = "default_future_tolerance")]
    pub future_tolerance_ms: f64,
    /// The sensor (by `name`) whose clock the online clocks are found against; default: the
    /// first `optical` sensor. Its own clock is configured (`clock_offset_ms` against this
    /// machine's clock, 0 when PLUS runs here).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clock_reference: Option<String>,
    /// Log connections and rejections to stderr.
    #[serde(default = "yes")]
    pub log: bool,
    pub sensors: Vec<SensorConfig>,
}

fn identity() -> Mat4 {
    [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
}
fn default_noise() -> f64 {
    0.25
}
fn default_stale() -> f64 {
    200.0
}
fn default_latency_max() -> f64 {
    // PLUS on the same machine: tens of ms for optical and EM; tracked ultrasound needs ~150.
    100.0
}
fn default_future_tolerance() -> f64 {
    20.0
}
fn default_connect() -> Vec<String> {
    vec![DEFAULT_CONNECT.into()]
}
fn default_listen() -> String {
    DEFAULT_LISTEN.into()
}
fn default_rate() -> f64 {
    60.0
}
fn default_status_rate() -> f64 {
    2.0
}
fn default_max_body() -> u64 {
    // Tracking messages are < 1 KiB; 1 MiB leaves room for TDATA of many tools.
    1 << 20
}
fn default_max_clients() -> usize {
    16
}
fn default_queue() -> usize {
    // Two seconds of output at 60 Hz (TRANSFORM + covariance STRING per tick).
    256
}
fn default_write_timeout() -> u64 {
    2000
}
fn default_backoff_initial() -> u64 {
    100
}
fn default_backoff_max() -> u64 {
    5000
}
fn default_connect_timeout() -> u64 {
    2000
}
fn default_flush() -> u64 {
    50
}
fn default_output_device() -> String {
    DEFAULT_OUTPUT_DEVICE.into()
}
fn default_q() -> f64 {
    // σ_a ≈ 100 mm/s² over a 1 s correlation: a hand-held instrument.
    1e4
}
fn yes() -> bool {
    true
}

/// The DEVICE_NAME field as PlusServer sends it: the first 20 bytes (ASCII names only).
pub fn wire_device_name(device: &str) -> &str {
    &device[..device.len().min(20)]
}

impl SensorConfig {
    pub fn new(name: &str, device: &str, kind: SensorKind) -> Self {
        SensorConfig {
            name: name.into(),
            device: device.into(),
            kind,
            tip_offset_mm: [0.0; 3],
            to_reference: identity(),
            noise_mm: default_noise(),
            orientation_noise_deg: 0.0,
            stale_timeout_ms: default_stale(),
            clock: None,
            clock_offset_ms: None,
            clock_via: None,
            clock_via_offset_mm: None,
            latency_max_ms: default_latency_max(),
        }
    }

    pub fn stale_timeout_ns(&self) -> i64 {
        (self.stale_timeout_ms * 1e6).round() as i64
    }

    /// The configured offset (0 if none is given; an online sensor's clock is not this).
    pub fn clock_offset_ns(&self) -> i64 {
        (self.clock_offset_ms.unwrap_or(0.0) * 1e6).round() as i64
    }

    pub fn latency_max_ns(&self) -> i64 {
        (self.latency_max_ms * 1e6).round() as i64
    }
}

impl ServiceConfig {
    /// Defaults everywhere, these sensors.
    pub fn with_sensors(sensors: Vec<SensorConfig>) -> Self {
        let mut c: ServiceConfig =
            serde_json::from_str(r#"{"sensors": []}"#).expect("an empty sensor list is a valid configuration");
        c.sensors = sensors;
        c
    }

    pub fn from_json(text: &str) -> Result<Self, ServiceError> {
        let c: ServiceConfig = serde_json::from_str(text)?;
        c.validate()?;
        Ok(c)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("configuration serialises")
    }

    /// The fused pipeline's reorder window: the largest `latency_max_ms` of any sensor.
    pub fn reorder_window_ns(&self) -> i64 {
        self.sensors.iter().map(SensorConfig::latency_max_ns).max().unwrap_or(0)
    }

    pub fn future_tolerance_ns(&self) -> i64 {
        (self.future_tolerance_ms * 1e6).round() as i64
    }

    pub fn period_ns(&self) -> i64 {
        (1e9 / self.rate_hz).round().max(1.0) as i64
    }

    /// Every `status_every` output ticks a status message goes out.
    pub fn status_every(&self) -> u64 {
        (self.rate_hz / self.status_rate_hz).round().max(1.0) as u64
    }

    pub fn validate(&self) -> Result<(), ServiceError> {
        let positive = |field: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(ServiceError::config(field, format!("must be a positive number, got {v}")))
            }
        };
        positive("rate_hz", self.rate_hz)?;
        positive("status_rate_hz", self.status_rate_hz)?;
        positive("process_noise", self.process_noise)?;
        if !(self.future_tolerance_ms.is_finite() && self.future_tolerance_ms >= 0.0) {
            return Err(ServiceError::config("future_tolerance_ms", format!("must be ≥ 0, got {}", self.future_tolerance_ms)));
        }
        if self.rate_hz > 10_000.0 {
            return Err(ServiceError::config("rate_hz", format!("{} Hz is above the 10 kHz maximum", self.rate_hz)));
        }
        if self.client_queue == 0 {
            return Err(ServiceError::config("client_queue", "must be at least 1"));
        }
        if self.max_message_bytes < 64 {
            return Err(ServiceError::config("max_message_bytes", "must be at least 64"));
        }
        if self.reconnect_initial_ms == 0 || self.reconnect_max_ms < self.reconnect_initial_ms {
            return Err(ServiceError::config("reconnect_initial_ms", "must be > 0 and ≤ reconnect_max_ms"));
        }
        DeviceName::new(&self.output_device).map_err(|e| ServiceError::config("output_device", e.to_string()))?;
        let mut devices = std::collections::BTreeSet::new();
        let mut names = std::collections::BTreeSet::new();
        for (i, s) in self.sensors.iter().enumerate() {
            let field = |f: &str| format!("sensors[{i}].{f}");
            if s.name.is_empty() || s.name.len() > MAX_SENSOR_NAME || !s.name.is_ascii() {
                return Err(ServiceError::config(
                    field("name"),
                    format!("{:?} must be 1 to {MAX_SENSOR_NAME} ASCII bytes", s.name),
                ));
            }
            if s.device.is_empty() || !s.device.is_ascii() || s.device.contains('\0') {
                return Err(ServiceError::config(
                    field("device"),
                    format!("{:?} must be non-empty ASCII without NUL", s.device),
                ));
            }
            if let Some(via) = &s.clock_via {
                if via.is_empty() || !via.is_ascii() || via.contains('\0') {
                    return Err(ServiceError::config(field("clock_via"), format!("{via:?} must be non-empty ASCII without NUL")));
                }
            }
            if s.clock_via.is_some() != s.clock_via_offset_mm.is_some() {
                return Err(ServiceError::config(
                    field(if s.clock_via.is_some() { "clock_via_offset_mm" } else { "clock_via" }),
                    "clock_via and clock_via_offset_mm go together (the tool, and where it sits on the reference tool)",
                ));
            }
            if s.clock_via_offset_mm.is_some_and(|o| o.iter().any(|v| !v.is_finite())) {
                return Err(ServiceError::config(field("clock_via_offset_mm"), "must be finite"));
            }
            if !devices.insert(wire_device_name(&s.device).to_string()) {
                return Err(ServiceError::config(
                    field("device"),
                    format!(
                        "{:?} is configured twice (names are compared on their first 20 bytes, as on the wire)",
                        s.device
                    ),
                ));
            }
            if !names.insert(s.name.clone()) {
                return Err(ServiceError::config(field("name"), format!("{:?} is used twice", s.name)));
            }
            positive(&field("noise_mm"), s.noise_mm)?;
            if !(s.orientation_noise_deg.is_finite() && (0.0..=45.0).contains(&s.orientation_noise_deg)) {
                return Err(ServiceError::config(
                    field("orientation_noise_deg"),
                    format!("must be between 0 and 45 degrees, got {}", s.orientation_noise_deg),
                ));
            }
            positive(&field("stale_timeout_ms"), s.stale_timeout_ms)?;
            if !(s.latency_max_ms.is_finite() && s.latency_max_ms >= 0.0 && s.latency_max_ms <= 10_000.0) {
                return Err(ServiceError::config(
                    field("latency_max_ms"),
                    format!("must be between 0 and 10000 ms, got {}", s.latency_max_ms),
                ));
            }
            if s.tip_offset_mm.iter().any(|v| !v.is_finite()) {
                return Err(ServiceError::config(field("tip_offset_mm"), "must be finite"));
            }
            if s.clock_offset_ms.is_some_and(|v| !v.is_finite()) {
                return Err(ServiceError::config(field("clock_offset_ms"), "must be finite"));
            }
            let m = &s.to_reference;
            if m.iter().flatten().any(|v| !v.is_finite()) || m[3] != [0.0, 0.0, 0.0, 1.0] {
                return Err(ServiceError::config(
                    field("to_reference"),
                    "must be a finite 4×4 with bottom row [0, 0, 0, 1]",
                ));
            }
        }
        for (i, s) in self.sensors.iter().enumerate() {
            if let Some(via) = &s.clock_via {
                if !devices.insert(wire_device_name(via).to_string()) {
                    return Err(ServiceError::config(
                        format!("sensors[{i}].clock_via"),
                        format!("{via:?} is already a sensor's device or another clock_via (first 20 bytes compared)"),
                    ));
                }
            }
        }
        let clocks = self.clocks()?;
        for (i, (s, c)) in self.sensors.iter().zip(&clocks).enumerate() {
            if s.clock_via.is_some() && !matches!(c, SensorClock::Online { .. }) {
                return Err(ServiceError::config(
                    format!("sensors[{i}].clock_via"),
                    "only an online clock is read from another tool (this sensor's clock is configured)",
                ));
            }
        }
        Ok(())
    }

    /// The sensor the online clocks are found against: `clock_reference`, else the first
    /// optical sensor; `None` without either.
    pub fn clock_reference_index(&self) -> Result<Option<usize>, ServiceError> {
        match &self.clock_reference {
            Some(name) => {
                let i = self.sensors.iter().position(|s| &s.name == name).ok_or_else(|| {
                    ServiceError::config("clock_reference", format!("{name:?} is not the name of a configured sensor"))
                })?;
                if self.sensors[i].kind == SensorKind::Force {
                    return Err(ServiceError::config(
                        "clock_reference",
                        format!("{name:?} is a force sensor: clocks are found from tip positions"),
                    ));
                }
                Ok(Some(i))
            }
            None => Ok(self.sensors.iter().position(|s| s.kind == SensorKind::Optical)),
        }
    }

    /// Every sensor's clock. Contradictions are errors naming the key: `clock = "online"` with a
    /// `clock_offset_ms`, on the reference sensor itself, on a force sensor, or without a
    /// reference sensor.
    pub fn clocks(&self) -> Result<Vec<SensorClock>, ServiceError> {
        let reference = self.clock_reference_index()?;
        self.sensors
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let field = |f: &str| format!("sensors[{i}].{f}");
                let is_reference = reference == Some(i);
                let configured = SensorClock::Configured { offset_ns: s.clock_offset_ns(), reference: is_reference };
                let default_online = matches!(s.kind, SensorKind::Em | SensorKind::Us)
                    && s.clock_offset_ms.is_none()
                    && reference.is_some()
                    && !is_reference;
                match s.clock {
                    Some(ClockMode::Configured) => Ok(configured),
                    None if !default_online => Ok(configured),
                    None => Ok(SensorClock::Online { reference: reference.expect("checked above") }),
                    Some(ClockMode::Online) => {
                        if s.clock_offset_ms.is_some() {
                            return Err(ServiceError::config(
                                field("clock_offset_ms"),
                                "contradicts clock = \"online\": give a fixed offset or let it be found live, not both",
                            ));
                        }
                        if s.kind == SensorKind::Force {
                            return Err(ServiceError::config(
                                field("clock"),
                                "a force sensor's clock cannot be found online (no tip position)",
                            ));
                        }
                        match reference {
                            Some(r) if r == i => Err(ServiceError::config(
                                field("clock"),
                                format!(
                                    "{:?} is the clock reference (clock_reference, default the first optical \
                                     sensor): its clock is the one the others are found against",
                                    s.name
                                ),
                            )),
                            Some(r) => Ok(SensorClock::Online { reference: r }),
                            None => Err(ServiceError::config(
                                "clock_reference",
                                format!(
                                    "sensors[{i}] ({:?}) has clock = \"online\" but there is no sensor to find it \
                                     against: configure an optical sensor or name one in clock_reference",
                                    s.name
                                ),
                            )),
                        }
                    }
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_and_unknown_keys() {
        let c =
            ServiceConfig::from_json(r#"{"sensors":[{"name":"optical","device":"StylusToTracker","kind":"optical"}]}"#)
                .unwrap();
        assert_eq!(c.listen, DEFAULT_LISTEN);
        assert_eq!(c.connect, vec![DEFAULT_CONNECT.to_string()]);
        assert_eq!(c.period_ns(), 16_666_667);
        assert_eq!(c.status_every(), 30);
        assert!(matches!(ServiceConfig::from_json(r#"{"sensors":[],"rate":5}"#), Err(ServiceError::ConfigJson(_))));
    }

    #[test]
    fn bad_values_name_the_field() {
        let mut c =
            ServiceConfig::with_sensors(vec![SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical)]);
        c.sensors[0].noise_mm = -1.0;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("sensors[0].noise_mm"), "{e}");
        c.sensors[0].noise_mm = 0.1;
        c.sensors.push(SensorConfig::new("em", "StylusToTracker", SensorKind::Em));
        assert!(c.validate().unwrap_err().to_string().contains("configured twice"));
        c.sensors[1].device = "StylusToTrackerWithALongName".into();
        c.sensors[0].device = "StylusToTrackerWithAnotherName".into();
        assert!(c.validate().unwrap_err().to_string().contains("sensors[1].device"));
        c.sensors[0].device = "StylusToTracker".into();
        c.sensors[1].device = "EM2ToEmTracker".into();
        c.sensors[1].name = "a-name-longer-than-14".into();
        assert!(c.validate().unwrap_err().to_string().contains("sensors[1].name"));
    }

    fn optical_em() -> ServiceConfig {
        ServiceConfig::from_json(
            r#"{"sensors":[{"name":"optical","device":"StylusToTracker","kind":"optical"},
                           {"name":"em2","device":"EM2ToEmTracker","kind":"em"}]}"#,
        )
        .unwrap()
    }

    #[test]
    fn clocks_default_to_online_against_the_first_optical_sensor() {
        let mut c = optical_em();
        let reference = SensorClock::Configured { offset_ns: 0, reference: true };
        assert_eq!(c.clocks().unwrap(), vec![reference, SensorClock::Online { reference: 0 }]);
        // A given offset means configured; so does `clock = "configured"`.
        c.sensors[1].clock_offset_ms = Some(80.0);
        let fixed = SensorClock::Configured { offset_ns: 80_000_000, reference: false };
        assert_eq!(c.clocks().unwrap()[1], fixed);
        c.sensors[1].clock_offset_ms = None;
        c.sensors[1].clock = Some(ClockMode::Configured);
        assert_eq!(c.clocks().unwrap()[1], SensorClock::Configured { offset_ns: 0, reference: false });
        // Without an optical sensor there is nothing to find it against: configured (0).
        let em_only = ServiceConfig::with_sensors(vec![c.sensors[1].clone()]);
        assert_eq!(em_only.clocks().unwrap()[0], SensorClock::Configured { offset_ns: 0, reference: false });
        // A named reference: here the EM sensor, and another EM sensor found against it.
        let mut c = optical_em();
        c.sensors.push(SensorConfig::new("em1", "EM1ToEmTracker", SensorKind::Em));
        c.clock_reference = Some("em2".into());
        let clocks = c.clocks().unwrap();
        assert_eq!(clocks[1], SensorClock::Configured { offset_ns: 0, reference: true });
        assert_eq!(clocks[2], SensorClock::Online { reference: 1 });
        assert_eq!(clocks[0], SensorClock::Configured { offset_ns: 0, reference: false });
        let json = r#"{"sensors":[{"name":"o","device":"A","kind":"optical"},{"name":"e","device":"B","kind":"em","clock":"sometimes"}]}"#;
        assert!(matches!(ServiceConfig::from_json(json), Err(ServiceError::ConfigJson(_))));
    }

    #[test]
    fn contradictory_clocks_name_the_key() {
        let err = |c: &ServiceConfig| c.validate().unwrap_err().to_string();
        let mut c = optical_em();
        c.sensors[1].clock = Some(ClockMode::Online);
        c.sensors[1].clock_offset_ms = Some(80.0);
        assert!(err(&c).contains("sensors[1].clock_offset_ms"), "{}", err(&c));
        let mut c = optical_em();
        c.sensors[0].clock = Some(ClockMode::Online);
        assert!(err(&c).contains("sensors[0].clock") && err(&c).contains("clock reference"), "{}", err(&c));
        let mut c = ServiceConfig::with_sensors(vec![SensorConfig::new("em2", "EM2ToEmTracker", SensorKind::Em)]);
        c.sensors[0].clock = Some(ClockMode::Online);
        assert!(err(&c).contains("clock_reference"), "{}", err(&c));
        let mut c = optical_em();
        c.clock_reference = Some("polaris".into());
        assert!(err(&c).contains("clock_reference") && err(&c).contains("polaris"), "{}", err(&c));
        let mut c = optical_em();
        c.sensors.push(SensorConfig::new("force", "ForceSensor", SensorKind::Force));
        c.sensors[2].clock = Some(ClockMode::Online);
        assert!(err(&c).contains("sensors[2].clock"), "{}", err(&c));
        // clock_via: with its offset, on an online clock, not another sensor's device.
        let mut c = optical_em();
        c.sensors[1].clock_via = Some("EM0ToEmTracker".into());
        assert!(err(&c).contains("sensors[1].clock_via_offset_mm"), "{}", err(&c));
        c.sensors[1].clock_via_offset_mm = Some([0.0, 0.0, 100.0]);
        c.validate().unwrap();
        c.sensors[1].clock_via = Some("StylusToTracker".into());
        assert!(err(&c).contains("sensors[1].clock_via"), "{}", err(&c));
        c.sensors[1].clock_via = Some("EM0ToEmTracker".into());
        c.sensors[1].clock_offset_ms = Some(0.0);
        assert!(err(&c).contains("sensors[1].clock_via") && err(&c).contains("configured"), "{}", err(&c));
        c.sensors[1].clock_offset_ms = None;
        c.sensors[1].orientation_noise_deg = -1.0;
        assert!(err(&c).contains("sensors[1].orientation_noise_deg"), "{}", err(&c));
    }
}
