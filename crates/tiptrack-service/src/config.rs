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
    /// Position noise σ of the tip measurement, mm (isotropic).
    #[serde(default = "default_noise")]
    pub noise_mm: f64,
    /// No valid sample for this long marks the sensor stale.
    #[serde(default = "default_stale")]
    pub stale_timeout_ms: f64,
    /// Sensor clock minus reference clock, ms (known offset; 0 when PLUS runs on this machine).
    #[serde(default)]
    pub clock_offset_ms: f64,
    /// Largest expected delay from a sample's time to its arrival here, ms. The fused pipeline's
    /// reorder window is the largest of these; a sample older than that on arrival is refused
    /// (counted as `too_late`).
    #[serde(default = "default_latency_max")]
    pub latency_max_ms: f64,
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
            stale_timeout_ms: default_stale(),
            clock_offset_ms: 0.0,
            latency_max_ms: default_latency_max(),
        }
    }

    pub fn stale_timeout_ns(&self) -> i64 {
        (self.stale_timeout_ms * 1e6).round() as i64
    }

    pub fn clock_offset_ns(&self) -> i64 {
        (self.clock_offset_ms * 1e6).round() as i64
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
            positive(&field("stale_timeout_ms"), s.stale_timeout_ms)?;
            if !(s.latency_max_ms.is_finite() && s.latency_max_ms >= 0.0 && s.latency_max_ms <= 10_000.0) {
                return Err(ServiceError::config(
                    field("latency_max_ms"),
                    format!("must be between 0 and 10000 ms, got {}", s.latency_max_ms),
                ));
            }
            if !s.clock_offset_ms.is_finite() || s.tip_offset_mm.iter().any(|v| !v.is_finite()) {
                return Err(ServiceError::config(field("tip_offset_mm"), "tip offset and clock offset must be finite"));
            }
            let m = &s.to_reference;
            if m.iter().flatten().any(|v| !v.is_finite()) || m[3] != [0.0, 0.0, 0.0, 1.0] {
                return Err(ServiceError::config(
                    field("to_reference"),
                    "must be a finite 4×4 with bottom row [0, 0, 0, 1]",
                ));
            }
        }
        Ok(())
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
}
