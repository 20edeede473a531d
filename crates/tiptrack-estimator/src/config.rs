//! The estimator's configuration: exactly what `tiptrack.toml` says about the method and the
//! sensors (`method`, `process_noise`, `future_tolerance_ms`, `clock_reference`, `[[sensors]]`).
//! The service's configuration carries these keys beside its transport keys; `tiptrack simulate
//! --config-out` writes them for a simulated session. Unknown keys are errors.

use serde::{Deserialize, Serialize};
use tiptrack_core::local_tracker::LocalTrackerConfig;
use tiptrack_core::{Clock, Matrix};

use crate::datasheet;
pub use crate::datasheet::SensorKind;
use crate::error::EstimatorError;
pub use crate::geometry::{Mat4, IDENTITY};
use crate::geometry::Geometry;
use crate::method::Method;


/// What the output does while the tracked reference is lost (`on_reference_lost`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ReferenceLost {
    /// The tip is still given (the other sensors, the trackers coasting), its covariance growing.
    #[default]
    Hold,
    /// No output until the reference is seen again.
    Stop,
}

/// Prior variances of the velocity at a local track's start, (mm/s)²: σ = 300 mm/s covers a
/// hand-held instrument.
pub const INIT_VELOCITY_VAR: f64 = 9e4;
pub(crate) const INIT_ACCELERATION_VAR: f64 = 1e6;

/// Longest sensor name: its status STRING is named `<name>Status`, within the 20-byte DEVICE_NAME.
pub const MAX_SENSOR_NAME: usize = 20 - "Status".len();



/// How a sensor's clock is known (the `clock` key of a sensor).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ClockMode {
    /// Found live against the reference sensor (tiptrack_core::clock_estimation::live).
    Online,
    /// `clock_offset_ms` (and `clock_drift_ppm`), fixed.
    Configured,
}

/// A sensor's clock as the estimator uses it (resolved from `clock`, `clock_offset_ms` and
/// `clock_reference`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SensorClock {
    /// Fixed offset (sensor − reference clock, ns) and drift; `reference`: the sensor the online
    /// clocks are found against.
    Configured { offset_ns: i64, drift: f64, reference: bool },
    /// Found live against sensor `reference`.
    Online { reference: usize },
}

/// One tracked tool (or image stream) as it arrives.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// Our name for the sensor (status messages, logs): at most 14 bytes.
    pub name: String,
    /// OpenIGTLink device name of its TRANSFORM (or TDATA tool name, or POSITION), e.g.
    /// `StylusToTracker`. Longer than 20 bytes is allowed: PlusServer truncates the header field
    /// to 20 and sends the full name as `IGTL_DEVICE_NAME` metadata (v2); either form is matched.
    pub device: String,
    pub kind: SensorKind,
    /// The tip in the tool's own frame, mm (pivot calibration result).
    #[serde(default)]
    pub tip_offset_mm: [f64; 3],
    /// TrackerToReference: maps the tracker's frame (the `To` side of `device`) to Reference.
    #[serde(default = "identity")]
    pub to_reference: Mat4,
    /// Position noise σ of the tool per axis, mm. Default: the datasheet figure of the kind
    /// (datasheet.rs). With `orientation_noise_deg` the tip's covariance also has the lever-arm term.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_mm: Option<f64>,
    /// Orientation noise of the tool, 1σ per axis (degrees): on the lever arm u to the tip it
    /// adds σ²(|u|² I − u u') to the tip's covariance. Default: the datasheet figure.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub orientation_noise_deg: Option<f64>,
    /// Optical (and a reference or ultrasound probe's marker): the RMS distance of the tool's
    /// markers from their centroid, mm (its tool definition file). Without `orientation_noise_deg`
    /// the orientation noise is the datasheet figure scaled to it (datasheet.rs; default 40 mm).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub marker_radius_mm: Option<f64>,
    /// σ per axis of the tool calibration that put the tip at `tip_offset_mm` (a pivot
    /// calibration's stated uncertainty), mm. A bias no data of the session removes: the outputs
    /// anchored to this sensor carry it (methods `optical_rigid` / `em_raw` for their own sensor,
    /// `patent` and `tiptrack` the optical's). Default 0 (the calibration taken as exact).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tip_offset_sd_mm: Option<f64>,
    /// EM: the field distortion not yet corrected, 1σ per axis, mm, added to the noise. Default
    /// datasheet::EM_DISTORTION_SD_MM (an OR's 1–3 mm RMS); 0 in a clean, verified field.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distortion_sd_mm: Option<f64>,
    /// EM: the field generator's measurement volume in the sensor's own frame (its poses'
    /// coordinates), `[[x, y, z] min, [x, y, z] max]`, mm; method `tiptrack` refuses samples outside
    /// it. Default an NDI Aurora planar generator's ([−250, −250, −550] to [250, 250, −50]); a
    /// tabletop or another vendor's generator has its own (its datasheet).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub field_volume_mm: Option<[[f64; 3]; 2]>,
    /// EM coil degrees of freedom (5 or 6): picks the datasheet figures. Default 6.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dof: Option<u8>,
    /// No valid sample for this long marks the sensor stale.
    #[serde(default = "default_stale")]
    pub stale_timeout_ms: f64,
    /// `online`: the clock offset and drift against the reference sensor are found live
    /// (`clock_reference`); `configured`: `clock_offset_ms` (0 if absent). Default: online for
    /// an `em`, `us` or `acoustic` sensor when there is a reference sensor and `clock_offset_ms` is absent,
    /// otherwise configured (see [`EstimatorConfig::clocks`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clock: Option<ClockMode>,
    /// Sensor clock minus reference clock, ms (known offset; 0 when PLUS runs on this machine).
    /// With `clock = "online"`: where the online search starts (e.g. `calibrate temporal`'s
    /// offset), within `clock_offset_sd_ms`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clock_offset_ms: Option<f64>,
    /// Online clock only: the 1σ of what is known of the offset before any motion (ms; default
    /// 100, at most 1000, around `clock_offset_ms` or 0): the search covers ±3σ. Two trackers
    /// recorded on separate machines or exported separately can be seconds apart: widen it, or
    /// start it at the offset `calibrate temporal` finds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clock_offset_sd_ms: Option<f64>,
    /// Configured clock only: the sensor clock's rate error, ppm (from a temporal calibration),
    /// running from the sensor's first sample (where the offset is `clock_offset_ms`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clock_drift_ppm: Option<f64>,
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
    /// Online clock: the z axis of the coil the clock is read from (`clock_via`'s, else this
    /// sensor's own) in the clock reference's tool frame (a unit vector, from the hand-eye or the
    /// tool's design). With it the clock also reads how the coil turns against the reference
    /// tool: a second timing signal, independent of the first and hardly touched by the field's
    /// position distortion (a 5-DoF coil measures its axis too).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clock_axis: Option<[f64; 3]>,
    /// Ultrasound: the probe's pose device (`ProbeToTracker`, on the clock reference's tracker,
    /// mapped by this sensor's `to_reference`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub probe_device: Option<String>,
    /// Ultrasound: ImageToProbe, the probe calibration as measured (mm; the image's x, y in mm).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_to_probe: Option<Mat4>,
    /// Ultrasound: σ across the beam (elevation), mm. Default datasheet.rs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub elevation_sd_mm: Option<f64>,
    /// Acoustic: the beacons (receivers) in the sensor's frame (mapped by `to_reference`), mm, in
    /// the order of the values of its SENSOR message. At least 4 (a start needs 4 ranges).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub beacons_mm: Vec<[f64; 3]>,
    /// Acoustic: σ per axis of each beacon's registered position, mm (a bias of the session: the
    /// output of `acoustic_only` carries it). Default datasheet.rs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub beacon_sd_mm: Option<f64>,
    /// Acoustic: σ of the speed of sound relative to the nominal one the ranges were computed with
    /// (0.02: ±2 %), the prior of the scale the tracker estimates. Default datasheet.rs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speed_of_sound_sd: Option<f64>,
    /// Acoustic: a longer range is refused as absurd, mm. Default datasheet.rs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_range_mm: Option<f64>,
    /// Acoustic: `ukf` (default) or `ekf`, the range update of its local tracker.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range_update: Option<RangeUpdateKind>,
    /// Largest expected delay from a sample's time to its arrival here, ms. The reorder window
    /// is the largest of these; a sample older than that on arrival is refused (`too_late`).
    #[serde(default = "default_latency_max")]
    pub latency_max_ms: f64,
    /// EM: coils on the rigid shaft of the same tracker (same clock, same `to_reference`), each
    /// where it sits in the clock reference's (optical) tool frame: the optical pose predicts
    /// them, so their EM error is the field's distortion there (methods `patent`, `tiptrack`).
    /// May name this sensor's own `clock_via` (its samples then inform the clock too).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub shaft_coils: Vec<ShaftCoil>,
    /// EM: the flexible segment between the rigid shaft and this sensor's (tip) coil, as the tool's
    /// calibration gives it (method `tiptrack` then carries its bend as state, deflection.rs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flexible: Option<FlexibleSegment>,
    /// With a tracked reference (a `reference` sensor): whether this sensor's poses are mapped
    /// through it. Default: yes for a tool of the reference's own tracker (the `To` side of the
    /// devices alike), no for another tracker's (its `to_reference` then is a fixed registration
    /// to the patient). `true` on another tracker's sensor makes its `to_reference` the map from
    /// its tracker to the reference's tracker (e.g. EmTrackerToOpticalTracker, hand-eye).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub follows_reference: Option<bool>,
}

/// The flexible distal segment of an instrument (the `flexible` of an em sensor): a constant-
/// curvature arc from the end of the rigid shaft, with the tip coil on it. Tool geometry, measured
/// (pivot calibration of the shaft's end; the segment's length from the tool's calibration).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlexibleSegment {
    /// The end of the rigid shaft (the segment's base) in the optical tool's frame, mm. The
    /// segment leaves it towards the optical sensor's tip (the tip with the segment straight).
    pub base_mm: [f64; 3],
    /// Arc length of the flexible segment, base to its distal end, mm.
    pub length_mm: f64,
    /// The tip beyond the segment's end along the tip axis, mm (0: the tip is the segment's end).
    #[serde(default)]
    pub tip_beyond_mm: f64,
    /// Arc length from the base to the tip coil, mm (default `length_mm`: the coil at the segment's end).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub coil_arc_mm: Option<f64>,
    /// A second point of the rigid shaft's axis in the optical tool's frame, far from the base
    /// (e.g. the shaft's handle end, pivot-calibrated), mm: the straight segment continues the
    /// line from it through the base. Without it the segment leaves the base towards the optical
    /// sensor's tip: two calibrated points a segment's length (~30 mm) apart, whose 0.2–0.3 mm
    /// errors turn that axis by ~1°.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axis_from_mm: Option<[f64; 3]>,
}

impl FlexibleSegment {
    pub fn coil_arc(&self) -> f64 {
        self.coil_arc_mm.unwrap_or(self.length_mm)
    }
}

/// How far the straight tool's tip (the optical sensor's `tip_offset_mm`) may be from the base +
/// length + tip_beyond of a `flexible` segment: calibration errors are tenths of a mm; more is a
/// wrong figure (or the wrong tool).
pub const FLEXIBLE_TIP_TOLERANCE_MM: f64 = 3.0;

/// The widest online clock prior (1σ, ms): ±3σ is searched in 20 ms steps (301 hypotheses, each
/// sample waiting up to 6 s for the reference, until they collapse to one).
pub const MAX_CLOCK_OFFSET_SD_MS: f64 = 1000.0;
/// The online clock prior's 1σ when none is given (ms).
pub const DEFAULT_CLOCK_OFFSET_SD_MS: f64 = 100.0;

/// Whether beacons span space (not all in one plane, at least 1 mm off it): what an acoustic
/// sensor needs to fix the tip and the speed of sound.
pub fn beacons_span_space(beacons: &[[f64; 3]]) -> bool {
    let Some(first) = beacons.first() else { return false };
    let b0 = nalgebra::Vector3::from(*first);
    let mut spread = nalgebra::Matrix3::<f64>::zeros();
    for x in &beacons[1..] {
        let d = nalgebra::Vector3::from(*x) - b0;
        spread += d * d.transpose();
    }
    let e = spread.symmetric_eigenvalues();
    e.min() >= 1e-6 * e.max().max(1e-12) && e.min().sqrt() >= 1.0
}

/// The range update of an acoustic sensor's tracker (`range_update`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RangeUpdateKind {
    Ukf,
    Ekf,
}

/// A coil on the rigid shaft (the `shaft_coils` of an em sensor).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShaftCoil {
    /// Its pose device, e.g. `EM1ToEmTracker`.
    pub device: String,
    /// The coil's origin in the optical tool's frame, mm (e.g. EM1's position in Stylus coordinates).
    pub offset_mm: [f64; 3],
    /// Its degrees of freedom (5: its z only, the roll of its pose arbitrary). Default 6.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dof: Option<u8>,
}

fn identity() -> Mat4 {
    IDENTITY
}
fn default_stale() -> f64 {
    200.0
}
fn default_latency_max() -> f64 {
    // PLUS on the same machine: tens of ms for optical and EM; tracked ultrasound needs ~150.
    100.0
}
pub fn default_future_tolerance() -> f64 {
    20.0
}
pub fn default_gate() -> f64 {
    // χ²(3) 21.1: a consistent sensor loses 1 sample in 10⁴.
    0.9999
}
pub fn default_reinit() -> u32 {
    3
}
pub fn default_true() -> bool {
    true
}
pub fn default_q() -> f64 {
    // A hand-held instrument (tiptrack_eval::view::INSTRUMENT_Q_MM2_S3 says where the figure comes from).
    3e3
}

impl SensorConfig {
    /// The local tracker settings of this sensor. Its clock is the reference: samples reach it
    /// already placed on the reference clock (clocks.rs).
    pub(crate) fn tracker_config(&self) -> LocalTrackerConfig {
        LocalTrackerConfig {
            sensor: self.name.clone(),
            clock: Clock::REFERENCE,
            r: Matrix::<3, 3>::identity() * self.noise().powi(2),
            init_derivative_var: [INIT_VELOCITY_VAR, INIT_ACCELERATION_VAR],
        }
    }

    /// The covariance (Reference, mm²) the estimator gives a pose sample `matrix` of this sensor:
    /// its noise figures (configured, else the datasheet's, with the uncorrected-distortion
    /// allowance of an EM sensor) and the orientation noise over the lever to the tip. What a
    /// score against this sensor's hidden samples must add to the estimate's own covariance.
    pub fn measurement_covariance(&self, matrix: &Mat4) -> [[f64; 3]; 3] {
        let g = self.geometry();
        let (_, rotation) = g.tip(matrix);
        let c = g.covariance(&rotation);
        std::array::from_fn(|i| std::array::from_fn(|j| c[(i, j)]))
    }

    /// The sensor's sample → tip map with its noise (geometry.rs).
    pub(crate) fn geometry(&self) -> Geometry {
        Geometry::new(self.tip_offset_mm, &self.to_reference, self.noise(), self.distortion_sd(), self.orientation_noise())
    }

    pub fn new(name: &str, device: &str, kind: SensorKind) -> Self {
        SensorConfig {
            name: name.into(),
            device: device.into(),
            kind,
            tip_offset_mm: [0.0; 3],
            to_reference: identity(),
            noise_mm: None,
            orientation_noise_deg: None,
            marker_radius_mm: None,
            tip_offset_sd_mm: None,
            distortion_sd_mm: None,
            field_volume_mm: None,
            dof: None,
            stale_timeout_ms: default_stale(),
            clock: None,
            clock_offset_ms: None,
            clock_offset_sd_ms: None,
            clock_drift_ppm: None,
            clock_via: None,
            clock_via_offset_mm: None,
            clock_axis: None,
            probe_device: None,
            image_to_probe: None,
            elevation_sd_mm: None,
            beacons_mm: Vec::new(),
            beacon_sd_mm: None,
            speed_of_sound_sd: None,
            max_range_mm: None,
            range_update: None,
            latency_max_ms: default_latency_max(),
            shaft_coils: Vec::new(),
            flexible: None,
            follows_reference: None,
        }
    }

    /// Position noise σ per axis, mm: configured, else the datasheet figure.
    pub fn noise(&self) -> f64 {
        self.noise_mm.unwrap_or_else(|| datasheet::noise_mm(self.kind, self.dof.unwrap_or(6)))
    }

    /// The uncorrected distortion's σ per axis, mm (EM only; configured, else the datasheet's).
    pub fn distortion_sd(&self) -> f64 {
        match self.kind {
            SensorKind::Em => self.distortion_sd_mm.unwrap_or(datasheet::EM_DISTORTION_SD_MM),
            _ => 0.0,
        }
    }

    /// Orientation noise σ per axis, degrees: configured, else the datasheet figure (an optical
    /// marker's scaled to the configured marker radius).
    pub fn orientation_noise(&self) -> f64 {
        self.orientation_noise_deg.unwrap_or_else(|| match self.marker_radius_mm {
            Some(r) => datasheet::optical_orientation_noise_deg(r),
            None => datasheet::orientation_noise_deg(self.kind, self.dof.unwrap_or(6)),
        })
    }

    /// The tip calibration's σ per axis, mm (0 unless configured).
    pub fn tip_offset_sd(&self) -> f64 {
        self.tip_offset_sd_mm.unwrap_or(0.0)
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

/// The method and the sensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, from = "ConfigWithoutMethod")]
pub struct EstimatorConfig {
    /// The method (method.rs): `tiptrack`, `patent`, `fused`, `fused_independent`, `fused_ci`,
    /// `centralized`, `em_raw`, `optical_rigid`, `interim`. Absent: `tiptrack` with an em and an
    /// optical sensor, else `fused` (Method::default_for), as `tiptrack serve` does.
    pub method: Method,
    /// Process noise of the constant-velocity model (white-acceleration PSD, mm²/s³), shared by
    /// the local trackers and the fusion center: with `adaptive_process_noise` the value before
    /// any evidence and the centre of the grid the online q is found on (motion_noise.rs).
    #[serde(default = "default_q")]
    pub process_noise: f64,
    /// Find q online from the samples (default), or keep `process_noise` throughout.
    #[serde(default = "default_true")]
    pub adaptive_process_noise: bool,
    /// Each pose sensor's white noise found online from its own samples (default) for the
    /// figures not configured (noise_jitter.rs), or the datasheet's throughout.
    #[serde(default = "default_true")]
    pub online_noise: bool,
    /// How far a sample's time (on the reference clock) may be after its arrival before it is
    /// refused as coming from the future: clock mapping error allowed, ms.
    #[serde(default = "default_future_tolerance")]
    pub future_tolerance_ms: f64,
    /// The sensor (by `name`) whose clock the online clocks are found against; default: the
    /// first `optical` sensor.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clock_reference: Option<String>,
    /// Local trackers refuse a measurement whose NIS is above the χ²(3) quantile of this
    /// probability (counted per sensor) and re-initialise after `gate_reinit_after` in a row (a
    /// sensor that jumped); 0: no gate.
    #[serde(default = "default_gate")]
    pub gate_probability: f64,
    #[serde(default = "default_reinit")]
    pub gate_reinit_after: u32,
    /// With a tracked reference: `hold` (default: the tip still given from what is left, its
    /// covariance growing) or `stop` (no output) while the reference is lost.
    #[serde(default)]
    pub on_reference_lost: ReferenceLost,
    pub sensors: Vec<SensorConfig>,
}

/// An EstimatorConfig as written, its method perhaps absent (resolved by its sensors).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ConfigWithoutMethod {
    #[serde(default)]
    method: Option<Method>,
    #[serde(default = "default_q")]
    process_noise: f64,
    #[serde(default = "default_true")]
    adaptive_process_noise: bool,
    #[serde(default = "default_true")]
    online_noise: bool,
    #[serde(default = "default_future_tolerance")]
    future_tolerance_ms: f64,
    #[serde(default)]
    clock_reference: Option<String>,
    #[serde(default = "default_gate")]
    gate_probability: f64,
    #[serde(default = "default_reinit")]
    gate_reinit_after: u32,
    #[serde(default)]
    on_reference_lost: ReferenceLost,
    sensors: Vec<SensorConfig>,
}

impl From<ConfigWithoutMethod> for EstimatorConfig {
    fn from(c: ConfigWithoutMethod) -> Self {
        EstimatorConfig {
            method: c.method.unwrap_or_else(|| Method::default_for(c.sensors.iter().map(|s| s.kind))),
            process_noise: c.process_noise,
            adaptive_process_noise: c.adaptive_process_noise,
            online_noise: c.online_noise,
            future_tolerance_ms: c.future_tolerance_ms,
            clock_reference: c.clock_reference,
            gate_probability: c.gate_probability,
            gate_reinit_after: c.gate_reinit_after,
            on_reference_lost: c.on_reference_lost,
            sensors: c.sensors,
        }
    }
}

impl EstimatorConfig {
    /// Whether the configuration has what `method` needs; the error names the missing sensor.
    pub(crate) fn check_method(&self, method: Method) -> Result<(), EstimatorError> {
        let config = self;
        let tip_sensors = || config.sensors.iter().any(|s| !matches!(s.kind, SensorKind::Force | SensorKind::Reference));
        match method.raw_kind() {
            Some(kind) if !config.sensors.iter().any(|s| s.kind == kind) => Err(EstimatorError::config(
                "method",
                format!("{} needs an {} sensor; configured: {}", method.name(), format!("{kind:?}").to_lowercase(), names(config)),
            )),
            None if !config.sensors.is_empty() && !tip_sensors() => {
                Err(EstimatorError::config("method", format!("{} needs a sensor that sees the tip; configured: {}", method.name(), names(config))))
            }
            // A rigid tool's EM sensor without shaft_coils is its own coil (em_correction.rs).
            _ if method.corrects_em() && !config.sensors.iter().any(|s| s.kind == SensorKind::Em) => {
                Err(EstimatorError::config("method", format!("{} needs an em sensor; configured: {}", method.name(), names(config))))
            }
            _ if method.corrects_em() && !config.sensors.iter().any(|s| s.kind == SensorKind::Optical) => {
                Err(EstimatorError::config("method", format!("{} needs an optical sensor (it learns the EM bias against it); configured: {}", method.name(), names(config))))
            }
            _ if method == Method::AcousticOnly && !config.sensors.iter().any(|s| s.kind == SensorKind::Acoustic) => {
                Err(EstimatorError::config("method", format!("acoustic_only needs an acoustic sensor; configured: {}", names(config))))
            }
            _ => Ok(()),
        }
    }

    /// Its method the default for these sensors (Method::default_for).
    pub fn with_sensors(sensors: Vec<SensorConfig>) -> Self {
        EstimatorConfig {
            method: Method::default_for(sensors.iter().map(|s| s.kind)),
            process_noise: default_q(),
            adaptive_process_noise: true,
            online_noise: true,
            future_tolerance_ms: default_future_tolerance(),
            clock_reference: None,
            gate_probability: default_gate(),
            gate_reinit_after: default_reinit(),
            on_reference_lost: ReferenceLost::default(),
            sensors,
        }
    }

    pub fn from_json(text: &str) -> Result<Self, EstimatorError> {
        let c: EstimatorConfig = serde_json::from_str(text).map_err(|e| EstimatorError::config("(json)", e.to_string()))?;
        c.validate()?;
        Ok(c)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("configuration serialises")
    }

    /// The local trackers' gate.
    pub fn gate(&self) -> tiptrack_core::local_tracker::GateConfig {
        match self.gate_probability {
            p if p > 0.0 => tiptrack_core::local_tracker::GateConfig { probability: Some(p), reinit_after: Some(self.gate_reinit_after), restart_after_ns: None },
            _ => tiptrack_core::local_tracker::GateConfig::off(),
        }
    }

    /// The gate of sensor `s`'s local trackers: [`Self::gate`], and a measurement after more than
    /// the sensor's stale timeout without an update restarts its track (local_tracker.rs).
    pub fn gate_for(&self, s: &SensorConfig) -> tiptrack_core::local_tracker::GateConfig {
        tiptrack_core::local_tracker::GateConfig { restart_after_ns: Some(s.stale_timeout_ns()), ..self.gate() }
    }

    /// The reorder window: the largest `latency_max_ms` of any sensor.
    pub fn reorder_window_ns(&self) -> i64 {
        self.sensors.iter().map(SensorConfig::latency_max_ns).max().unwrap_or(0)
    }

    pub fn future_tolerance_ns(&self) -> i64 {
        (self.future_tolerance_ms * 1e6).round() as i64
    }

    /// Every check of the configuration; an error names the key and, for a sensor's, the sensor.
    pub fn validate(&self) -> Result<(), EstimatorError> {
        self.validate_keys().map_err(|e| match e {
            EstimatorError::Config { field, message } => {
                let sensor = field.strip_prefix("sensors[").and_then(|r| r.split(']').next()).and_then(|i| i.parse::<usize>().ok());
                match sensor.and_then(|i| self.sensors.get(i)) {
                    Some(s) => EstimatorError::Config { message: format!("{message} (sensor {:?}, device {:?})", s.name, s.device), field },
                    None => EstimatorError::Config { field, message },
                }
            }
        })
    }

    fn validate_keys(&self) -> Result<(), EstimatorError> {
        let positive = |field: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(EstimatorError::config(field, format!("must be a positive number, got {v}")))
            }
        };
        positive("process_noise", self.process_noise)?;
        if !(self.gate_probability.is_finite() && (0.0..1.0).contains(&self.gate_probability)) {
            return Err(EstimatorError::config("gate_probability", format!("must be in [0, 1) (0: no gate), got {}", self.gate_probability)));
        }
        if self.gate_reinit_after == 0 {
            return Err(EstimatorError::config("gate_reinit_after", "must be at least 1"));
        }
        if !(self.future_tolerance_ms.is_finite() && self.future_tolerance_ms >= 0.0) {
            return Err(EstimatorError::config("future_tolerance_ms", format!("must be ≥ 0, got {}", self.future_tolerance_ms)));
        }
        let mut devices = std::collections::BTreeSet::new();
        let mut names = std::collections::BTreeSet::new();
        let ascii = |field: String, v: &str| {
            if v.is_empty() || !v.is_ascii() || v.contains('\0') {
                Err(EstimatorError::config(field, format!("{v:?} must be non-empty ASCII without NUL")))
            } else {
                Ok(())
            }
        };
        for (i, s) in self.sensors.iter().enumerate() {
            let field = |f: &str| format!("sensors[{i}].{f}");
            if s.name.is_empty() || s.name.len() > MAX_SENSOR_NAME || !s.name.is_ascii() {
                return Err(EstimatorError::config(field("name"), format!("{:?} must be 1 to {MAX_SENSOR_NAME} ASCII bytes", s.name)));
            }
            ascii(field("device"), &s.device)?;
            if let Some(via) = &s.clock_via {
                ascii(field("clock_via"), via)?;
            }
            if s.clock_via.is_some() != s.clock_via_offset_mm.is_some() {
                return Err(EstimatorError::config(
                    field(if s.clock_via.is_some() { "clock_via_offset_mm" } else { "clock_via" }),
                    "clock_via and clock_via_offset_mm go together (the tool, and where it sits on the reference tool)",
                ));
            }
            if s.clock_via_offset_mm.is_some_and(|o| o.iter().any(|v| !v.is_finite())) {
                return Err(EstimatorError::config(field("clock_via_offset_mm"), "must be finite"));
            }
            if let Some(a) = s.clock_axis {
                let norm = a.iter().map(|v| v * v).sum::<f64>().sqrt();
                if !(norm.is_finite() && (norm - 1.0).abs() <= 1e-3) {
                    return Err(EstimatorError::config(field("clock_axis"), format!("must be a unit vector (the coil's z axis in the reference tool's frame), not one of length {norm}")));
                }
                if s.kind != SensorKind::Em {
                    return Err(EstimatorError::config(field("clock_axis"), "is the axis of an EM coil: only an em sensor has one"));
                }
            }
            if !devices.insert(wire_device_name(&s.device).to_string()) {
                return Err(EstimatorError::config(
                    field("device"),
                    format!("{:?} is configured twice (names are compared on their first 20 bytes, as on the wire)", s.device),
                ));
            }
            if !names.insert(s.name.clone()) {
                return Err(EstimatorError::config(field("name"), format!("{:?} is used twice", s.name)));
            }
            if let Some(n) = s.noise_mm {
                positive(&field("noise_mm"), n)?;
            }
            if let Some(o) = s.orientation_noise_deg {
                if !(o.is_finite() && (0.0..=45.0).contains(&o)) {
                    return Err(EstimatorError::config(field("orientation_noise_deg"), format!("must be between 0 and 45 degrees, got {o}")));
                }
            }
            if let Some(r) = s.marker_radius_mm {
                if !(r.is_finite() && (5.0..=500.0).contains(&r)) {
                    return Err(EstimatorError::config(field("marker_radius_mm"), format!("must be between 5 and 500 mm (the markers' RMS distance from their centroid), got {r}")));
                }
                if !matches!(s.kind, SensorKind::Optical | SensorKind::Reference | SensorKind::Us) {
                    return Err(EstimatorError::config(field("marker_radius_mm"), "applies to an optical tool (optical, reference, or an ultrasound probe's marker) only"));
                }
            }
            if let Some(d) = s.tip_offset_sd_mm {
                if !(d.is_finite() && (0.0..=50.0).contains(&d)) {
                    return Err(EstimatorError::config(field("tip_offset_sd_mm"), format!("must be between 0 and 50 mm, got {d}")));
                }
            }
            if let Some(d) = s.distortion_sd_mm {
                if !(d.is_finite() && d >= 0.0) {
                    return Err(EstimatorError::config(field("distortion_sd_mm"), format!("must be ≥ 0 mm, got {d}")));
                }
                if s.kind != SensorKind::Em {
                    return Err(EstimatorError::config(field("distortion_sd_mm"), "applies to an em sensor only"));
                }
            }
            if let Some([lo, hi]) = s.field_volume_mm {
                if !(lo.iter().chain(&hi).all(|v| v.is_finite()) && (0..3).all(|i| lo[i] < hi[i])) {
                    return Err(EstimatorError::config(field("field_volume_mm"), format!("must be [min corner, max corner], finite, min < max on every axis; got {lo:?}, {hi:?}")));
                }
                if s.kind != SensorKind::Em {
                    return Err(EstimatorError::config(field("field_volume_mm"), "applies to an em sensor only"));
                }
            }
            if let Some(d) = s.dof {
                if !(d == 5 || d == 6) {
                    return Err(EstimatorError::config(field("dof"), format!("must be 5 or 6, got {d}")));
                }
                if s.kind != SensorKind::Em {
                    return Err(EstimatorError::config(field("dof"), "applies to an em sensor only"));
                }
            }
            positive(&field("stale_timeout_ms"), s.stale_timeout_ms)?;
            if !(s.latency_max_ms.is_finite() && s.latency_max_ms >= 0.0 && s.latency_max_ms <= 10_000.0) {
                return Err(EstimatorError::config(field("latency_max_ms"), format!("must be between 0 and 10000 ms, got {}", s.latency_max_ms)));
            }
            if s.tip_offset_mm.iter().any(|v| !v.is_finite()) {
                return Err(EstimatorError::config(field("tip_offset_mm"), "must be finite"));
            }
            if s.clock_offset_ms.is_some_and(|v| !v.is_finite()) {
                return Err(EstimatorError::config(field("clock_offset_ms"), "must be finite"));
            }
            if let Some(sd) = s.clock_offset_sd_ms {
                if !(sd.is_finite() && sd > 0.0 && sd <= MAX_CLOCK_OFFSET_SD_MS) {
                    return Err(EstimatorError::config(
                        field("clock_offset_sd_ms"),
                        format!("must be within (0, {MAX_CLOCK_OFFSET_SD_MS}] ms, got {sd} (an offset known less well: find it first with `tiptrack calibrate temporal` and give it as clock_offset_ms)"),
                    ));
                }
            }
            if let Some(d) = s.clock_drift_ppm {
                if !(d.is_finite() && d.abs() <= 1000.0) {
                    return Err(EstimatorError::config(field("clock_drift_ppm"), format!("must be within ±1000 ppm, got {d}")));
                }
            }
            rigid(&s.to_reference).map_err(|m| EstimatorError::config(field("to_reference"), m))?;
            match (s.kind, &s.probe_device, &s.image_to_probe) {
                (SensorKind::Us, Some(p), Some(m)) => {
                    ascii(field("probe_device"), p)?;
                    let m_ok = m.iter().flatten().all(|v| v.is_finite()) && m[3] == [0.0, 0.0, 0.0, 1.0];
                    if !m_ok {
                        return Err(EstimatorError::config(field("image_to_probe"), "must be a finite 4×4 with bottom row [0, 0, 0, 1]"));
                    }
                }
                (SensorKind::Us, None, _) => return Err(EstimatorError::config(field("probe_device"), "an us sensor needs the probe's pose device")),
                (SensorKind::Us, _, None) => return Err(EstimatorError::config(field("image_to_probe"), "an us sensor needs its probe calibration")),
                (_, Some(_), _) => return Err(EstimatorError::config(field("probe_device"), "applies to an us sensor only")),
                (_, _, Some(_)) => return Err(EstimatorError::config(field("image_to_probe"), "applies to an us sensor only")),
                _ => {}
            }
            if let Some(e) = s.elevation_sd_mm {
                positive(&field("elevation_sd_mm"), e)?;
            }
            self.check_acoustic(s, &field)?;
            if !s.shaft_coils.is_empty() && s.kind != SensorKind::Em {
                return Err(EstimatorError::config(field("shaft_coils"), "applies to an em sensor only"));
            }
            for (j, c) in s.shaft_coils.iter().enumerate() {
                ascii(field(&format!("shaft_coils[{j}].device")), &c.device)?;
                if c.offset_mm.iter().any(|v| !v.is_finite()) {
                    return Err(EstimatorError::config(field(&format!("shaft_coils[{j}].offset_mm")), "must be finite"));
                }
            }
            if let Some(f) = &s.flexible {
                self.check_flexible(f, s, &field)?;
            }
        }
        for (i, s) in self.sensors.iter().enumerate() {
            for (key, extra) in [("clock_via", &s.clock_via), ("probe_device", &s.probe_device)] {
                if let Some(d) = extra {
                    if !devices.insert(wire_device_name(d).to_string()) {
                        return Err(EstimatorError::config(
                            format!("sensors[{i}].{key}"),
                            format!("{d:?} is already a sensor's device, clock_via or probe_device (first 20 bytes compared)"),
                        ));
                    }
                }
            }
            let via = s.clock_via.as_deref().map(wire_device_name);
            for (j, c) in s.shaft_coils.iter().enumerate() {
                let d = wire_device_name(&c.device);
                // A shaft coil may be this sensor's own clock_via (EM0 serves both).
                if Some(d) != via && !devices.insert(d.to_string()) {
                    return Err(EstimatorError::config(
                        format!("sensors[{i}].shaft_coils[{j}].device"),
                        format!("{:?} is already a sensor's device, clock_via, probe_device or shaft coil (first 20 bytes compared)", c.device),
                    ));
                }
            }
        }
        self.check_reference()?;
        let clocks = self.clocks()?;
        for (i, (s, c)) in self.sensors.iter().zip(&clocks).enumerate() {
            if s.clock_via.is_some() && !matches!(c, SensorClock::Online { .. }) {
                return Err(EstimatorError::config(
                    format!("sensors[{i}].clock_via"),
                    "only an online clock is read from another tool (this sensor's clock is configured)",
                ));
            }
            if s.clock_drift_ppm.is_some() && matches!(c, SensorClock::Online { .. }) {
                return Err(EstimatorError::config(format!("sensors[{i}].clock_drift_ppm"), "contradicts an online clock (its drift is found live)"));
            }
        }
        self.check_method(self.method)
    }

    /// An acoustic sensor's keys (and none of them on another kind).
    fn check_acoustic(&self, s: &SensorConfig, field: &dyn Fn(&str) -> String) -> Result<(), EstimatorError> {
        let acoustic = s.kind == SensorKind::Acoustic;
        let keys = [
            ("beacons_mm", !s.beacons_mm.is_empty()),
            ("beacon_sd_mm", s.beacon_sd_mm.is_some()),
            ("speed_of_sound_sd", s.speed_of_sound_sd.is_some()),
            ("max_range_mm", s.max_range_mm.is_some()),
            ("range_update", s.range_update.is_some()),
        ];
        if !acoustic {
            return match keys.iter().find(|(_, set)| *set) {
                Some((key, _)) => Err(EstimatorError::config(field(key), "applies to an acoustic sensor only")),
                None => Ok(()),
            };
        }
        if s.beacons_mm.len() < 4 {
            return Err(EstimatorError::config(
                field("beacons_mm"),
                format!("an acoustic sensor needs at least 4 beacons, not all in one plane (with the speed of sound unknown, fewer leave the tip's distance to them free), got {}", s.beacons_mm.len()),
            ));
        }
        if s.beacons_mm.iter().flatten().any(|v| !v.is_finite()) {
            return Err(EstimatorError::config(field("beacons_mm"), "must be finite"));
        }
        if !beacons_span_space(&s.beacons_mm) {
            // Measured: four beacons on the table's plane, 120-240 mm from the tip, let the scale
            // and the distance to the plane trade off (acoustic_only 238 mm off, 5 runs; the fused
            // tip 27 mm off with it).
            return Err(EstimatorError::config(field("beacons_mm"), "the beacons lie in one plane (or on one line): the tip's distance to it and the speed of sound cannot be told apart; put one out of the plane"));
        }
        if let Some(v) = s.beacon_sd_mm {
            if !(v.is_finite() && v >= 0.0) {
                return Err(EstimatorError::config(field("beacon_sd_mm"), format!("must be ≥ 0 mm, got {v}")));
            }
        }
        if let Some(v) = s.max_range_mm {
            if !(v.is_finite() && v > 0.0) {
                return Err(EstimatorError::config(field("max_range_mm"), format!("must be a positive number, got {v}")));
            }
        }
        if let Some(k) = s.speed_of_sound_sd {
            if !(k.is_finite() && k > 0.0 && k <= 0.2) {
                return Err(EstimatorError::config(field("speed_of_sound_sd"), format!("must be in (0, 0.2] (a fraction of the nominal speed), got {k}")));
            }
        }
        for (key, set) in [("tip_offset_mm", s.tip_offset_mm != [0.0; 3]), ("orientation_noise_deg", s.orientation_noise_deg.is_some()), ("clock_via", s.clock_via.is_some())] {
            if set {
                return Err(EstimatorError::config(field(key), "does not apply to an acoustic sensor (its transducer is at the tip)"));
            }
        }
        Ok(())
    }

    /// A `flexible` segment: finite, positive, the coil on it, and the straight tip where the
    /// optical sensor's calibration puts it (within [`FLEXIBLE_TIP_TOLERANCE_MM`]).
    fn check_flexible(&self, f: &FlexibleSegment, s: &SensorConfig, field: &dyn Fn(&str) -> String) -> Result<(), EstimatorError> {
        let key = |k: &str| field(&format!("flexible.{k}"));
        if s.kind != SensorKind::Em {
            return Err(EstimatorError::config(field("flexible"), "applies to an em sensor only (the tip coil's)"));
        }
        if s.shaft_coils.is_empty() {
            return Err(EstimatorError::config(field("flexible"), "needs the shaft_coils of the same sensor (the bend is found against the shaft)"));
        }
        if f.base_mm.iter().any(|v| !v.is_finite()) {
            return Err(EstimatorError::config(key("base_mm"), "must be finite"));
        }
        if !(f.length_mm.is_finite() && f.length_mm > 0.0) {
            return Err(EstimatorError::config(key("length_mm"), format!("must be a positive number, got {}", f.length_mm)));
        }
        if !(f.tip_beyond_mm.is_finite() && f.tip_beyond_mm >= 0.0) {
            return Err(EstimatorError::config(key("tip_beyond_mm"), format!("must be ≥ 0 mm, got {}", f.tip_beyond_mm)));
        }
        let arc = f.coil_arc();
        if !(arc.is_finite() && arc > 0.0 && arc <= f.length_mm) {
            return Err(EstimatorError::config(key("coil_arc_mm"), format!("must be in (0, length_mm = {}] mm, got {arc}", f.length_mm)));
        }
        let Some(optical) = self.sensors.iter().find(|o| o.kind == SensorKind::Optical) else {
            return Err(EstimatorError::config(field("flexible"), "needs an optical sensor (its tool carries the segment's base)"));
        };
        let straight = (nalgebra::Vector3::from(optical.tip_offset_mm) - nalgebra::Vector3::from(f.base_mm)).norm();
        let expected = f.length_mm + f.tip_beyond_mm;
        if (straight - expected).abs() > FLEXIBLE_TIP_TOLERANCE_MM {
            return Err(EstimatorError::config(
                key("length_mm"),
                format!(
                    "length_mm + tip_beyond_mm = {expected:.2} mm, but the optical sensor's tip_offset_mm is {straight:.2} mm from base_mm \
                     (more than {FLEXIBLE_TIP_TOLERANCE_MM} mm apart: a wrong figure or another tool?)"
                ),
            ));
        }
        Ok(())
    }

    /// The tracked reference sensor (kind `reference`), if one is configured.
    pub fn reference_index(&self) -> Option<usize> {
        self.sensors.iter().position(|s| s.kind == SensorKind::Reference)
    }

    /// Whether sensor `i`'s poses are mapped through the tracked reference (`follows_reference`,
    /// default: a tool of the reference's own tracker).
    pub fn follows_reference(&self, i: usize) -> bool {
        let Some(r) = self.reference_index() else { return false };
        let s = &self.sensors[i];
        if i == r {
            return false;
        }
        s.follows_reference.unwrap_or_else(|| {
            let frame = tracker_frame(&self.sensors[r].device);
            // An ultrasound sensor's poses are its probe's.
            let own = s.probe_device.as_deref().unwrap_or(&s.device);
            frame.is_some() && tracker_frame(own) == frame
        })
    }

    fn check_reference(&self) -> Result<(), EstimatorError> {
        let refs: Vec<usize> = (0..self.sensors.len()).filter(|&i| self.sensors[i].kind == SensorKind::Reference).collect();
        if let Some(&second) = refs.get(1) {
            return Err(EstimatorError::config(
                format!("sensors[{second}].kind"),
                format!("{:?} is a second tracked reference ({:?} is one): the output has one frame", self.sensors[second].name, self.sensors[refs[0]].name),
            ));
        }
        for (i, s) in self.sensors.iter().enumerate() {
            let field = |f: &str| format!("sensors[{i}].{f}");
            if s.kind == SensorKind::Reference {
                let extra = [
                    ("tip_offset_mm", s.tip_offset_mm != [0.0; 3]),
                    ("to_reference", s.to_reference != IDENTITY),
                    ("follows_reference", s.follows_reference.is_some()),
                    ("clock_via", s.clock_via.is_some()),
                    ("shaft_coils", !s.shaft_coils.is_empty()),
                    ("flexible", s.flexible.is_some()),
                    ("clock", s.clock == Some(ClockMode::Online)),
                ];
                if let Some((key, _)) = extra.iter().find(|(_, set)| *set) {
                    return Err(EstimatorError::config(
                        field(key),
                        "does not apply to the tracked reference (it defines the output frame and shares its tracker's clock)",
                    ));
                }
                if tracker_frame(&s.device).is_none() {
                    return Err(EstimatorError::config(field("device"), format!("{:?} does not name its tracker (PLUS's ReferenceToTracker form)", s.device)));
                }
                continue;
            }
            if refs.is_empty() {
                if s.follows_reference.is_some() {
                    return Err(EstimatorError::config(field("follows_reference"), "there is no tracked reference (a sensor of kind \"reference\") to follow"));
                }
                continue;
            }
            let same_tracker = s.follows_reference.is_none() && self.follows_reference(i);
            if same_tracker && s.to_reference != IDENTITY {
                return Err(EstimatorError::config(
                    field("to_reference"),
                    format!(
                        "{:?} is on the tracked reference's tracker, so its poses are mapped through {:?}; a fixed to_reference as well \
                         contradicts that: remove it, or set follows_reference = false",
                        s.device, self.sensors[refs[0]].device
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The sensor the online clocks are found against: `clock_reference`, else the first
    /// optical sensor; `None` without either.
    pub fn clock_reference_index(&self) -> Result<Option<usize>, EstimatorError> {
        match &self.clock_reference {
            Some(name) => {
                let i = self
                    .sensors
                    .iter()
                    .position(|s| &s.name == name)
                    .ok_or_else(|| EstimatorError::config("clock_reference", format!("{name:?} is not the name of a configured sensor")))?;
                if matches!(self.sensors[i].kind, SensorKind::Force | SensorKind::Us | SensorKind::Reference | SensorKind::Acoustic) {
                    return Err(EstimatorError::config(
                        "clock_reference",
                        format!("{name:?} is a {:?} sensor: clocks are found against a tracked tool", self.sensors[i].kind),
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
    pub fn clocks(&self) -> Result<Vec<SensorClock>, EstimatorError> {
        let reference = self.clock_reference_index()?;
        self.sensors
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let field = |f: &str| format!("sensors[{i}].{f}");
                let is_reference = reference == Some(i);
                let configured = SensorClock::Configured {
                    offset_ns: s.clock_offset_ns(),
                    drift: s.clock_drift_ppm.unwrap_or(0.0) * 1e-6,
                    reference: is_reference,
                };
                let default_online = matches!(s.kind, SensorKind::Em | SensorKind::Us | SensorKind::Acoustic)
                    && s.clock_offset_ms.is_none()
                    && s.clock_drift_ppm.is_none()
                    && reference.is_some()
                    && !is_reference;
                if s.clock_offset_sd_ms.is_some() && (s.clock == Some(ClockMode::Configured) || (s.clock.is_none() && !default_online)) {
                    return Err(EstimatorError::config(field("clock_offset_sd_ms"), "is the online clock's prior: it needs clock = \"online\""));
                }
                match s.clock {
                    Some(ClockMode::Configured) => Ok(configured),
                    None if !default_online => Ok(configured),
                    None => Ok(SensorClock::Online { reference: reference.expect("checked above") }),
                    Some(ClockMode::Online) => {
                        if s.clock_drift_ppm.is_some() {
                            return Err(EstimatorError::config(
                                field("clock_drift_ppm"),
                                "contradicts clock = \"online\": the drift is found live (clock_offset_ms and clock_offset_sd_ms start the search)",
                            ));
                        }
                        if s.kind == SensorKind::Force {
                            return Err(EstimatorError::config(field("clock"), "a force sensor's clock cannot be found online (no tip position)"));
                        }
                        match reference {
                            Some(r) if r == i => Err(EstimatorError::config(
                                field("clock"),
                                format!(
                                    "{:?} is the clock reference (clock_reference, default the first optical \
                                     sensor): its clock is the one the others are found against",
                                    s.name
                                ),
                            )),
                            Some(r) => Ok(SensorClock::Online { reference: r }),
                            None => Err(EstimatorError::config(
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

/// The tracker frame of a PLUS device name, the `To` side: `OpticalTracker` of
/// `StylusToOpticalTracker` (the first `To` between a lower-case letter or digit and an upper-case one).
pub fn tracker_frame(device: &str) -> Option<&str> {
    let b = device.as_bytes();
    (1..b.len().saturating_sub(2))
        .find(|&k| &b[k..k + 2] == b"To" && (b[k - 1].is_ascii_lowercase() || b[k - 1].is_ascii_digit()) && b[k + 2].is_ascii_uppercase())
        .map(|k| &device[k + 2..])
}

/// The DEVICE_NAME field as PlusServer sends it: the first 20 bytes (ASCII names only).
pub fn wire_device_name(device: &str) -> &str {
    &device[..device.len().min(20)]
}

/// A rigid transform: finite, bottom row [0 0 0 1], rotation orthonormal with det +1 (to 1e-6:
/// a matrix typed from a file keeps ~7 digits). Wrong units or a scale slipped into the rotation
/// is refused here rather than silently bending every measurement.
fn rigid(m: &Mat4) -> Result<(), String> {
    if m.iter().flatten().any(|v| !v.is_finite()) || m[3] != [0.0, 0.0, 0.0, 1.0] {
        return Err("must be a finite 4×4 with bottom row [0, 0, 0, 1]".into());
    }
    let r = nalgebra::Matrix3::from_fn(|i, j| m[i][j]);
    let err = (r.transpose() * r - nalgebra::Matrix3::identity()).abs().max();
    if err > 1e-6 || r.determinant() < 0.0 {
        return Err(format!("its rotation is not a rotation (|R'R − I| = {err:.2e}, det {:.6}): a scale or a reflection?", r.determinant()));
    }
    Ok(())
}

/// The configured sensors, for an error message.
fn names(config: &EstimatorConfig) -> String {
    let v: Vec<String> = config.sensors.iter().map(|s| format!("{} ({:?})", s.name, s.kind).to_lowercase()).collect();
    if v.is_empty() {
        "none".into()
    } else {
        v.join(", ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn optical_em() -> EstimatorConfig {
        EstimatorConfig::from_json(
            r#"{"sensors":[{"name":"optical","device":"StylusToTracker","kind":"optical"},
                           {"name":"em2","device":"EM2ToEmTracker","kind":"em"}]}"#,
        )
        .unwrap()
    }

    #[test]
    fn datasheet_defaults_and_overrides() {
        let mut c = optical_em();
        assert!((c.sensors[0].noise() - 0.25 / 3f64.sqrt()).abs() < 1e-12);
        assert!((c.sensors[1].noise() - 0.48 / 3f64.sqrt()).abs() < 1e-12);
        c.sensors[1].dof = Some(5);
        assert!((c.sensors[1].orientation_noise() - 0.2).abs() < 1e-12);
        c.sensors[1].noise_mm = Some(0.9);
        assert_eq!(c.sensors[1].noise(), 0.9);
        c.sensors[0].dof = Some(5);
        assert!(c.validate().unwrap_err().to_string().contains("sensors[0].dof"));
    }

    #[test]
    fn a_smaller_marker_body_turns_more_and_a_calibration_states_its_sigma() {
        let mut c = optical_em();
        assert!((c.sensors[0].orientation_noise() - 0.2).abs() < 1e-12, "the datasheet's 40 mm body");
        c.sensors[0].marker_radius_mm = Some(30.0);
        assert!((c.sensors[0].orientation_noise() - 0.2 * 40.0 / 30.0).abs() < 1e-12);
        c.sensors[0].orientation_noise_deg = Some(0.05);
        assert_eq!(c.sensors[0].orientation_noise(), 0.05, "a configured figure wins");
        assert_eq!(c.sensors[0].tip_offset_sd(), 0.0, "a calibration is exact unless its σ is given");
        c.sensors[0].tip_offset_sd_mm = Some(0.2);
        assert_eq!(c.sensors[0].tip_offset_sd(), 0.2);
        c.validate().unwrap();
        let err = |c: &EstimatorConfig| c.validate().unwrap_err().to_string();
        for bad in [0.0, -40.0, f64::NAN, 4000.0] {
            let mut c = optical_em();
            c.sensors[0].marker_radius_mm = Some(bad);
            assert!(err(&c).contains("sensors[0].marker_radius_mm"), "{}", err(&c));
        }
        let mut c = optical_em();
        c.sensors[1].marker_radius_mm = Some(40.0);
        assert!(err(&c).contains("sensors[1].marker_radius_mm") && err(&c).contains("optical tool"), "{}", err(&c));
        let mut c = optical_em();
        c.sensors[0].tip_offset_sd_mm = Some(-0.1);
        assert!(err(&c).contains("sensors[0].tip_offset_sd_mm"), "{}", err(&c));
    }

    #[test]
    fn bad_values_name_the_key() {
        let err = |c: &EstimatorConfig| c.validate().unwrap_err().to_string();
        let mut c = optical_em();
        c.sensors[0].noise_mm = Some(-1.0);
        assert!(err(&c).contains("sensors[0].noise_mm"), "{}", err(&c));
        let mut c = optical_em();
        c.sensors[1].to_reference[0][0] = 10.0; // a scale: cm given where mm were meant?
        assert!(err(&c).contains("sensors[1].to_reference") && err(&c).contains("not a rotation"), "{}", err(&c));
        let mut c = optical_em();
        c.sensors[1].clock_drift_ppm = Some(20.0);
        c.sensors[1].clock = Some(ClockMode::Online);
        assert!(err(&c).contains("sensors[1].clock_drift_ppm"), "{}", err(&c));
        let mut c = optical_em();
        c.sensors.push(SensorConfig::new("us", "TipInImage", SensorKind::Us));
        assert!(err(&c).contains("sensors[2].probe_device"), "{}", err(&c));
        c.sensors[2].probe_device = Some("ProbeToTracker".into());
        assert!(err(&c).contains("sensors[2].image_to_probe"), "{}", err(&c));
        c.sensors[2].image_to_probe = Some(IDENTITY);
        c.validate().unwrap();
        c.sensors[2].probe_device = Some("StylusToTracker".into());
        assert!(err(&c).contains("sensors[2].probe_device"), "{}", err(&c));
        assert!(EstimatorConfig::from_json(r#"{"sensors":[],"metod":"fused"}"#).is_err());
    }

    #[test]
    fn shaft_coils_are_checked_and_name_the_key() {
        let err = |c: &EstimatorConfig| c.validate().unwrap_err().to_string();
        let coil = |d: &str| ShaftCoil { device: d.into(), offset_mm: [0.0, 0.0, 330.0], dof: None };
        let mut c = optical_em();
        c.sensors[1].clock_via = Some("EM0ToEmTracker".into());
        c.sensors[1].clock_via_offset_mm = Some([0.0, 0.0, 120.0]);
        // EM0 may be both the clock_via and a shaft coil of the same sensor.
        c.sensors[1].shaft_coils = vec![coil("EM0ToEmTracker"), coil("EM1ToEmTracker")];
        c.validate().unwrap();
        c.method = Method::Tiptrack;
        c.validate().unwrap();
        c.sensors[1].shaft_coils[1].offset_mm[2] = f64::NAN;
        assert!(err(&c).contains("sensors[1].shaft_coils[1].offset_mm"), "{}", err(&c));
        c.sensors[1].shaft_coils[1] = coil("StylusToTracker");
        assert!(err(&c).contains("sensors[1].shaft_coils[1].device"), "{}", err(&c));
        // Without shaft coils the EM sensor is its own (a rigid tool); without an EM sensor, nothing.
        c.sensors[1].shaft_coils.clear();
        c.validate().unwrap();
        let mut no_em = c.clone();
        no_em.sensors.truncate(1);
        assert!(err(&no_em).contains("method") && err(&no_em).contains("em sensor"), "{}", err(&no_em));
        let mut c = optical_em();
        c.sensors[0].shaft_coils = vec![coil("EM1ToEmTracker")];
        assert!(err(&c).contains("sensors[0].shaft_coils"), "{}", err(&c));
    }

    #[test]
    fn a_flexible_segment_is_checked_and_names_the_key() {
        let err = |c: &EstimatorConfig| c.validate().unwrap_err().to_string();
        let mut c = optical_em();
        c.sensors[0].tip_offset_mm = [0.0, 0.0, 360.0];
        let f = FlexibleSegment { base_mm: [0.0, 0.0, 330.0], length_mm: 30.0, tip_beyond_mm: 0.0, coil_arc_mm: None, axis_from_mm: None };
        c.sensors[1].flexible = Some(f.clone());
        assert!(err(&c).contains("sensors[1].flexible") && err(&c).contains("shaft_coils"), "{}", err(&c));
        c.sensors[1].shaft_coils = vec![ShaftCoil { device: "EM1ToEmTracker".into(), offset_mm: [0.0, 0.0, 330.0], dof: None }];
        c.validate().unwrap();
        assert_eq!(c.sensors[1].flexible.as_ref().unwrap().coil_arc(), 30.0);
        let with = |g: &dyn Fn(&mut FlexibleSegment)| {
            let mut c = c.clone();
            g(c.sensors[1].flexible.as_mut().unwrap());
            c
        };
        assert!(err(&with(&|f| f.length_mm = -1.0)).contains("sensors[1].flexible.length_mm"));
        assert!(err(&with(&|f| f.coil_arc_mm = Some(31.0))).contains("sensors[1].flexible.coil_arc_mm"));
        assert!(err(&with(&|f| f.tip_beyond_mm = f64::NAN)).contains("sensors[1].flexible.tip_beyond_mm"));
        assert!(err(&with(&|f| f.base_mm[0] = f64::INFINITY)).contains("sensors[1].flexible.base_mm"));
        // 10 mm short of the optical tip: a wrong figure (or another tool), named.
        let e = err(&with(&|f| f.length_mm = 20.0));
        assert!(e.contains("sensors[1].flexible.length_mm") && e.contains("tip_offset_mm"), "{e}");
        with(&|f| f.length_mm = 28.0).validate().unwrap(); // calibration error within 3 mm
        let mut o = c.clone();
        o.sensors[0].flexible = Some(f);
        assert!(err(&o).contains("sensors[0].flexible"), "{}", err(&o));
        // It round-trips through the configuration's JSON (tiptrack.toml's keys).
        assert_eq!(EstimatorConfig::from_json(&c.to_json()).unwrap(), c);
    }

    #[test]
    fn an_online_clock_may_start_at_a_given_offset() {
        let mut c = optical_em();
        c.sensors[1].clock = Some(ClockMode::Online);
        c.sensors[1].clock_offset_ms = Some(700.0);
        c.sensors[1].clock_offset_sd_ms = Some(15.0);
        c.validate().unwrap();
        assert_eq!(c.clocks().unwrap()[1], SensorClock::Online { reference: 0 });
        let err = |c: &EstimatorConfig| c.validate().and_then(|_| c.clocks().map(|_| ())).unwrap_err().to_string();
        let mut wide = c.clone();
        wide.sensors[1].clock_offset_sd_ms = Some(5000.0);
        assert!(err(&wide).contains("sensors[1].clock_offset_sd_ms") && err(&wide).contains("calibrate temporal"), "{}", err(&wide));
        let mut fixed = c.clone();
        fixed.sensors[1].clock = Some(ClockMode::Configured);
        assert!(err(&fixed).contains("online clock's prior"), "{}", err(&fixed));
        let mut drift = c.clone();
        drift.sensors[1].clock_drift_ppm = Some(20.0);
        assert!(err(&drift).contains("sensors[1].clock_drift_ppm"), "{}", err(&drift));
    }

    #[test]
    fn clocks_default_to_online_against_the_first_optical_sensor() {
        let mut c = optical_em();
        let reference = SensorClock::Configured { offset_ns: 0, drift: 0.0, reference: true };
        assert_eq!(c.clocks().unwrap(), vec![reference, SensorClock::Online { reference: 0 }]);
        c.sensors[1].clock_offset_ms = Some(80.0);
        c.sensors[1].clock_drift_ppm = Some(20.0);
        assert_eq!(c.clocks().unwrap()[1], SensorClock::Configured { offset_ns: 80_000_000, drift: 20.0 * 1e-6, reference: false });
        let mut c = optical_em();
        c.sensors[0].clock = Some(ClockMode::Online);
        assert!(c.validate().unwrap_err().to_string().contains("clock reference"));
    }
}
