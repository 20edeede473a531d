//! Service configuration: where to connect, where to listen, the sensors and their geometry.
//!
//! The on-disk form is TOML (read by the Python face with `tomllib`, see docs/serve.md); the
//! engine receives the same tree as JSON, so one serde definition checks both. Unknown keys are
//! errors, so a misspelt option never silently falls back to its default.

use std::net::IpAddr;

use serde::{Deserialize, Serialize};
use tiptrack_igtl::DeviceName;

use tiptrack_estimator::{EstimatorConfig, EstimatorError, Method};
pub use tiptrack_estimator::{wire_device_name, ClockMode, Mat4, SensorClock, SensorConfig, SensorKind, MAX_SENSOR_NAME};

use crate::error::ServiceError;

pub const DEFAULT_CONNECT: &str = "127.0.0.1:18944";
pub const DEFAULT_LISTEN: &str = "127.0.0.1:18945";
/// Name of the fused output TRANSFORM.
pub const DEFAULT_OUTPUT_DEVICE: &str = "TipToReference";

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
    /// An upstream connection that delivers no complete message for this long is closed and
    /// reconnected (a peer gone without closing, a stalled or byte-dribbling sender).
    #[serde(default = "default_upstream_timeout")]
    pub upstream_timeout_ms: u64,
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
    /// Local trackers' NIS gate (tiptrack_estimator::EstimatorConfig::gate_probability); 0: none.
    #[serde(default = "tiptrack_estimator::config::default_gate")]
    pub gate_probability: f64,
    #[serde(default = "tiptrack_estimator::config::default_reinit")]
    pub gate_reinit_after: u32,
    /// The estimator's method (tiptrack_estimator::Method): `tiptrack`, `patent`, `fused`,
    /// `fused_independent`, `fused_ci`, `centralized`, `em_raw`, `optical_rigid`, `interim`.
    /// Absent: `tiptrack` with an em and an optical sensor, else `fused` (Method::default_for).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub method: Option<Method>,
    /// Process noise of the local trackers' (and the fusion center's) constant-velocity model (white-acceleration PSD,
    /// mm²/s³): the value before any evidence and the centre of the online q's grid.
    #[serde(default = "tiptrack_estimator::config::default_q")]
    pub process_noise: f64,
    /// Find q online from the samples (default), or keep `process_noise` throughout
    /// (tiptrack_estimator::motion_noise).
    #[serde(default = "tiptrack_estimator::config::default_true")]
    pub adaptive_process_noise: bool,
    /// Each pose sensor's white noise (jitter) found online for the noise figures not configured
    /// (default), or the datasheet's throughout (tiptrack_estimator::noise_jitter).
    #[serde(default = "tiptrack_estimator::config::default_true")]
    pub online_noise: bool,
    /// How far a sample's time (mapped to the reference clock) may be after its arrival before the
    /// fused pipeline refuses it as coming from the future (`from_the_future`): clock mapping
    /// error allowed, ms.
    #[serde(default = "tiptrack_estimator::config::default_future_tolerance")]
    pub future_tolerance_ms: f64,
    /// The sensor (by `name`) whose clock the online clocks are found against; default: the
    /// first `optical` sensor. Its own clock is configured (`clock_offset_ms` against this
    /// machine's clock, 0 when PLUS runs here).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clock_reference: Option<String>,
    /// With a tracked reference (a sensor of kind `reference`): `hold` (default) or `stop` the
    /// output while it is lost (tiptrack_estimator::ReferenceLost).
    #[serde(default)]
    pub on_reference_lost: tiptrack_estimator::ReferenceLost,
    /// Log connections and rejections to stderr.
    #[serde(default = "yes")]
    pub log: bool,
    pub sensors: Vec<SensorConfig>,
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
fn default_upstream_timeout() -> u64 {
    5000
}
fn default_flush() -> u64 {
    50
}
fn default_output_device() -> String {
    DEFAULT_OUTPUT_DEVICE.into()
}
fn yes() -> bool {
    true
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

    /// The configuration from a `tiptrack.toml`'s text: a syntax error, an unknown key or a value
    /// of the wrong shape names `origin` (the file), the line and column and the key; a value out
    /// of range names the key and the sensor.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ServiceError> {
        let c: ServiceConfig = toml::from_str(text).map_err(|e| ServiceError::ConfigToml(format!("{origin}: {}", e.to_string().trim_end())))?;
        c.validate().map_err(|e| match e {
            ServiceError::Config { field, message } => ServiceError::Config { field: format!("{origin}: {field}"), message },
            other => other,
        })?;
        Ok(c)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("configuration serialises")
    }

    /// The reorder window: the largest `latency_max_ms` of any sensor.
    pub fn reorder_window_ns(&self) -> i64 {
        self.estimator().reorder_window_ns()
    }

    pub fn future_tolerance_ns(&self) -> i64 {
        self.estimator().future_tolerance_ns()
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
        if self.upstream_timeout_ms == 0 {
            return Err(ServiceError::config("upstream_timeout_ms", "must be at least 1"));
        }
        if self.reconnect_initial_ms == 0 || self.reconnect_max_ms < self.reconnect_initial_ms {
            return Err(ServiceError::config("reconnect_initial_ms", "must be > 0 and ≤ reconnect_max_ms"));
        }
        DeviceName::new(&self.output_device).map_err(|e| ServiceError::config("output_device", e.to_string()))?;
        self.estimator().validate().map_err(ServiceError::from)
    }

    /// The estimator's part of the configuration.
    pub fn estimator(&self) -> EstimatorConfig {
        EstimatorConfig {
            method: self.method(),
            process_noise: self.process_noise,
            adaptive_process_noise: self.adaptive_process_noise,
            online_noise: self.online_noise,
            future_tolerance_ms: self.future_tolerance_ms,
            clock_reference: self.clock_reference.clone(),
            gate_probability: self.gate_probability,
            gate_reinit_after: self.gate_reinit_after,
            on_reference_lost: self.on_reference_lost,
            sensors: self.sensors.clone(),
        }
    }

    /// The method it runs: the configured one, or the default for its sensors.
    pub fn method(&self) -> Method {
        self.method.unwrap_or_else(|| Method::default_for(self.sensors.iter().map(|s| s.kind)))
    }

    /// The sensor the online clocks are found against (EstimatorConfig::clock_reference_index).
    pub fn clock_reference_index(&self) -> Result<Option<usize>, ServiceError> {
        self.estimator().clock_reference_index().map_err(ServiceError::from)
    }

    /// Every sensor's clock (EstimatorConfig::clocks).
    pub fn clocks(&self) -> Result<Vec<SensorClock>, ServiceError> {
        self.estimator().clocks().map_err(ServiceError::from)
    }
}

impl From<EstimatorError> for ServiceError {
    fn from(e: EstimatorError) -> Self {
        match e {
            EstimatorError::Config { field, message } => ServiceError::Config { field, message },
        }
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
        c.sensors[0].noise_mm = Some(-1.0);
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("sensors[0].noise_mm"), "{e}");
        c.sensors[0].noise_mm = Some(0.1);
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
        let reference = SensorClock::Configured { offset_ns: 0, drift: 0.0, reference: true };
        assert_eq!(c.clocks().unwrap(), vec![reference, SensorClock::Online { reference: 0 }]);
        // A given offset means configured; so does `clock = "configured"`.
        c.sensors[1].clock_offset_ms = Some(80.0);
        let fixed = SensorClock::Configured { offset_ns: 80_000_000, drift: 0.0, reference: false };
        assert_eq!(c.clocks().unwrap()[1], fixed);
        c.sensors[1].clock_offset_ms = None;
        c.sensors[1].clock = Some(ClockMode::Configured);
        assert_eq!(c.clocks().unwrap()[1], SensorClock::Configured { offset_ns: 0, drift: 0.0, reference: false });
        // Without an optical sensor there is nothing to find it against: configured (0).
        let em_only = ServiceConfig::with_sensors(vec![c.sensors[1].clone()]);
        assert_eq!(em_only.clocks().unwrap()[0], SensorClock::Configured { offset_ns: 0, drift: 0.0, reference: false });
        // A named reference: here the EM sensor, and another EM sensor found against it.
        let mut c = optical_em();
        c.sensors.push(SensorConfig::new("em1", "EM1ToEmTracker", SensorKind::Em));
        c.clock_reference = Some("em2".into());
        let clocks = c.clocks().unwrap();
        assert_eq!(clocks[1], SensorClock::Configured { offset_ns: 0, drift: 0.0, reference: true });
        assert_eq!(clocks[2], SensorClock::Online { reference: 1 });
        assert_eq!(clocks[0], SensorClock::Configured { offset_ns: 0, drift: 0.0, reference: false });
        let json = r#"{"sensors":[{"name":"o","device":"A","kind":"optical"},{"name":"e","device":"B","kind":"em","clock":"sometimes"}]}"#;
        assert!(matches!(ServiceConfig::from_json(json), Err(ServiceError::ConfigJson(_))));
    }

    #[test]
    fn contradictory_clocks_name_the_key() {
        let err = |c: &ServiceConfig| c.validate().unwrap_err().to_string();
        let mut c = optical_em();
        c.sensors[1].clock = Some(ClockMode::Online);
        c.sensors[1].clock_offset_ms = Some(80.0);
        c.validate().unwrap(); // where the online search starts
        c.sensors[1].clock_drift_ppm = Some(20.0);
        assert!(err(&c).contains("sensors[1].clock_drift_ppm"), "{}", err(&c));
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
        c.sensors[1].orientation_noise_deg = Some(-1.0);
        assert!(err(&c).contains("sensors[1].orientation_noise_deg"), "{}", err(&c));
    }
}
