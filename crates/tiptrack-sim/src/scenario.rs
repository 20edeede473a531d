//! Scenarios: the operating room, the instrument, its motion and the sensors, read from TOML.
//!
//! Every field has a default; defaults are the recommended simulator parameters of
//! `shared/notes/sensor-parameters.md`, Table A (cited as "Table A" below). A scenario file
//! only states what differs. The schema is documented in `SCHEMA.md`.

use serde::{Deserialize, Serialize};

use crate::error::{Problem, Problems, SimError};

/// A complete description of one simulated session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Scenario {
    pub name: String,
    pub description: String,
    pub duration_s: f64,
    /// Rate at which ground truth is written to the recording.
    pub truth_rate_hz: f64,
    pub frames: Frames,
    pub instrument: Instrument,
    pub motion: Motion,
    pub point: PointMotion,
    pub distortion: DistortionConfig,
    pub sensors: Sensors,
    /// Calibration and registration errors drawn per session (the header holds the measured values).
    pub calibration: CalibrationConfig,
}

impl Default for Scenario {
    fn default() -> Self {
        Scenario {
            name: "custom".into(),
            description: String::new(),
            duration_s: 60.0,
            truth_rate_hz: 100.0,
            frames: Frames::default(),
            instrument: Instrument::default(),
            motion: Motion::default(),
            point: PointMotion::default(),
            distortion: DistortionConfig::default(),
            sensors: Sensors::default(),
            calibration: CalibrationConfig::default(),
        }
    }
}

/// A rigid transform as written in a scenario: translation (mm) and fixed-axis rotation
/// (degrees, about x then y then z of the target frame: `R = Rz·Ry·Rx`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RigidConfig {
    pub translation_mm: [f64; 3],
    pub rotation_deg: [f64; 3],
}

impl Default for RigidConfig {
    fn default() -> Self {
        RigidConfig { translation_mm: [0.0; 3], rotation_deg: [0.0; 3] }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Frames {
    /// Registration of the EM field generator to the optical tracker (= Reference). The default
    /// puts the field generator about 250 mm from the workspace, under the patient, rotated so
    /// that the two frames are visibly different.
    pub em_tracker_to_reference: RigidConfig,
}

impl Default for Frames {
    fn default() -> Self {
        Frames {
            em_tracker_to_reference: RigidConfig {
                translation_mm: [30.0, 330.0, -1450.0],
                rotation_deg: [-90.0, 0.0, 15.0],
            },
        }
    }
}

/// The instrument of the patent (FIG. 2): a rigid shaft with a flexible distal segment.
/// Shaft coordinate `s` runs from the handle end (s = 0) to the end of the rigid shaft
/// (s = rigid_length_mm); the flexible segment continues for flexible_length_mm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Instrument {
    /// Table A: 330–450 mm working length.
    pub rigid_length_mm: f64,
    /// Table A: 20–40 mm flexible segment.
    pub flexible_length_mm: f64,
    /// EM0 on the rigid shaft, outside the body (always in the optical view, patent [0029]).
    pub em0_mm: f64,
    /// EM1 at the end of the rigid shaft.
    pub em1_mm: f64,
    /// EM2 at the flexible tip: arc length back from the tip.
    pub em2_from_tip_mm: f64,
    /// Origin of the optical marker body (`Stylus`) in the shaft frame at the handle end.
    pub marker_offset_mm: [f64; 3],
    /// Radius of the marker body: sets its orientation noise (position jitter / radius).
    pub marker_radius_mm: f64,
    /// Lateral tip force per radian of deflection (tissue pushing the tip over).
    pub bending_stiffness_n_per_rad: f64,
    /// Axial contact force that builds up just before a deflection starts (the force sensor sees
    /// the onset first, patent [0028]).
    pub preload_n: f64,
    pub preload_lead_s: f64,
    /// Tissue stiffness at the tip: a contact of force F indents the tissue by F/k, and the tip
    /// advances that far (Table C: liver ≈ 1.8 N/mm for a 5 mm probe, Carter 2001 [D]).
    pub tissue_stiffness_n_per_mm: f64,
    /// Flexural rigidity EI of the rigid shaft: a lateral tip load F bends the part past the
    /// fulcrum as a cantilever, w = F·d³/(3EI) (5 mm steel tube, 4 mm bore: 3.6e6 N·mm² [D]).
    pub shaft_rigidity_n_mm2: f64,
}

impl Default for Instrument {
    fn default() -> Self {
        Instrument {
            rigid_length_mm: 330.0,
            flexible_length_mm: 30.0,
            em0_mm: 120.0,
            em1_mm: 330.0,
            em2_from_tip_mm: 0.0,
            marker_offset_mm: [0.0, 45.0, 20.0],
            marker_radius_mm: 40.0,
            bending_stiffness_n_per_rad: 1.0,
            // A preload announcing each deflection is an oracle (issue 11): off unless asked for.
            preload_n: 0.0,
            preload_lead_s: 0.2,
            tissue_stiffness_n_per_mm: 1.8,
            shaft_rigidity_n_mm2: 3.6e6,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MotionModel {
    /// The instrument through a trocar: pivoting, insertion, roll, deflection, contact.
    Instrument,
    /// A point with constant velocity + continuous white-noise acceleration (linear-Gaussian).
    Point,
}

/// Motion of the instrument through the trocar.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Motion {
    pub model: MotionModel,
    /// Trocar point (fulcrum) in Reference.
    pub fulcrum_mm: [f64; 3],
    /// Direction of the trocar (into the body) in Reference; normalised on use.
    pub trocar_axis: [f64; 3],
    /// Range of insertion depth of the end of the rigid shaft past the fulcrum.
    pub depth_mm: [f64; 2],
    /// Largest pivot angle from the trocar axis, about each of its two perpendicular axes.
    pub pivot_deg: f64,
    /// Largest roll of the shaft about its axis.
    pub roll_deg: f64,
    /// Duration range of one minimum-jerk move, and of the pause before it. With the defaults
    /// the tip moves at 1–5 cm/s on average with peaks near 30 cm/s (Table A, tip speed).
    pub move_s: [f64; 2],
    pub pause_s: [f64; 2],
    pub deflections: Vec<DeflectionEpisode>,
    pub random_deflections: RandomDeflections,
    pub contacts: Vec<ContactEpisode>,
    pub random_contacts: RandomContacts,
    /// Largest angle between a contact force and the tip axis (the tissue surface is not square
    /// to the tip, so contacts push sideways too).
    pub contact_cone_deg: f64,
    /// The fulcrum moves with the patient's breathing (Table C: abdominal wall 3–5 mm tidal).
    pub breathing: Breathing,
    /// The patient (and so the fulcrum) shifts now and then.
    pub patient_shifts: PatientShifts,
}

/// Sinusoidal fulcrum motion: `fulcrum + amplitude · sin(2π f t + phase) · direction`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Breathing {
    /// Issue 11: ±1–3 mm; Table C: rib-cage wall 3–5 mm peak to peak (De Groote 1997).
    pub amplitude_mm: f64,
    /// Issue 11: 0.2–0.3 Hz (12–18 breaths per minute).
    pub frequency_hz: f64,
    /// Direction in Reference; normalised on use.
    pub direction: [f64; 3],
}

impl Default for Breathing {
    fn default() -> Self {
        Breathing { amplitude_mm: 2.0, frequency_hz: 0.25, direction: [0.0, 1.0, 0.2] }
    }
}

/// Patient shifts: a Poisson process of minimum-jerk steps of the fulcrum in a random direction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PatientShifts {
    pub per_minute: f64,
    pub size_mm: [f64; 2],
    pub duration_s: [f64; 2],
}

impl Default for PatientShifts {
    fn default() -> Self {
        PatientShifts { per_minute: 0.0, size_mm: [1.0, 5.0], duration_s: [0.5, 2.0] }
    }
}

impl Default for Motion {
    fn default() -> Self {
        Motion {
            model: MotionModel::Instrument,
            fulcrum_mm: [0.0, 0.0, -1500.0],
            trocar_axis: [0.0, 1.0, 0.0],
            depth_mm: [40.0, 150.0],
            pivot_deg: 25.0,
            roll_deg: 30.0,
            move_s: [0.6, 3.0],
            pause_s: [0.0, 1.5],
            deflections: Vec::new(),
            random_deflections: RandomDeflections::default(),
            contacts: Vec::new(),
            random_contacts: RandomContacts::default(),
            contact_cone_deg: 30.0,
            breathing: Breathing::default(),
            patient_shifts: PatientShifts::default(),
        }
    }
}

/// One scripted deflection: rises (minimum jerk) over ramp_s, holds, falls over ramp_s.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeflectionEpisode {
    pub start_s: f64,
    pub ramp_s: f64,
    pub hold_s: f64,
    /// Total bend of the flexible segment (tangent turn), Table A: up to ±90°.
    pub angle_deg: f64,
    /// Bending plane: angle about the shaft axis from the shaft frame's x axis.
    pub plane_deg: f64,
    /// `"contact"`: tissue pushes the tip over (the force sensor feels bending_stiffness·θ);
    /// `"steer"`: the surgeon steers it (no force at the tip).
    pub cause: DeflectionCause,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeflectionCause {
    Contact,
    Steer,
}

impl Default for DeflectionEpisode {
    fn default() -> Self {
        DeflectionEpisode { start_s: 0.0, ramp_s: 1.0, hold_s: 3.0, angle_deg: 45.0, plane_deg: 0.0, cause: DeflectionCause::Contact }
    }
}

/// Deflections drawn from the seed (a Poisson process of episodes, never overlapping).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RandomDeflections {
    pub per_minute: f64,
    pub angle_deg: [f64; 2],
    pub ramp_s: [f64; 2],
    pub hold_s: [f64; 2],
    /// Share of the random deflections that are steered (no tip force); the rest are contacts.
    pub steer_fraction: f64,
}

impl Default for RandomDeflections {
    fn default() -> Self {
        RandomDeflections { per_minute: 0.0, angle_deg: [15.0, 90.0], ramp_s: [0.5, 2.0], hold_s: [1.0, 6.0], steer_fraction: 0.5 }
    }
}

/// One scripted tissue contact: the axial force rises, holds, falls.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ContactEpisode {
    pub start_s: f64,
    pub ramp_s: f64,
    pub hold_s: f64,
    pub force_n: f64,
}

impl Default for ContactEpisode {
    fn default() -> Self {
        ContactEpisode { start_s: 0.0, ramp_s: 0.3, hold_s: 1.0, force_n: 1.0 }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RandomContacts {
    pub per_minute: f64,
    pub force_n: [f64; 2],
    pub ramp_s: [f64; 2],
    pub hold_s: [f64; 2],
}

impl Default for RandomContacts {
    fn default() -> Self {
        RandomContacts { per_minute: 2.0, force_n: [0.2, 2.0], ramp_s: [0.1, 0.5], hold_s: [0.3, 3.0] }
    }
}

/// The linear-Gaussian point target (motion.model = "point"): constant velocity driven by
/// continuous white-noise acceleration of spectral density q per axis, sampled exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PointMotion {
    /// Power spectral density of the acceleration, mm²/s³ per axis.
    pub q_mm2_s3: f64,
    pub initial_position_mm: [f64; 3],
    pub initial_velocity_mm_s: [f64; 3],
}

impl Default for PointMotion {
    fn default() -> Self {
        PointMotion { q_mm2_s3: 100.0, initial_position_mm: [0.0, 100.0, -1500.0], initial_velocity_mm_s: [10.0, 0.0, 0.0] }
    }
}

/// EM field distortion: a smooth static field of the room plus moving metal objects.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DistortionConfig {
    /// RMS of the static field (physics kind: over the instrument's coils; polynomial kind: over
    /// the workspace cube). Table A: 1–3 mm RMS, up to 5–7 mm
    /// at the edge (Nakamoto 2008, Feuerstein 2009).
    pub static_rms_mm: f64,
    /// Physics kind: no coil's 95th percentile of the static distortion over the session may pass
    /// this (Table A: up to 5–7 mm at the edge of the volume); if one would, the whole field is
    /// scaled down. 0: no bound.
    pub static_edge_mm: f64,
    /// Degree of the static polynomial (Table A: 2nd–4th order).
    pub static_degree: u32,
    /// Half-size of the workspace cube the RMS refers to (Table A: tip workspace ~15×10×15 cm).
    pub static_extent_mm: f64,
    /// Orientation error of a 6-DoF coil per mm of position distortion (phenomenological).
    pub orientation_deg_per_mm: f64,
    pub metal: Vec<MetalObject>,
    /// `"physics"` (default): the field generator's emitters, their images and induced dipoles,
    /// as the tracker would solve them (`field.rs`); `"polynomial"`: the random polynomial of
    /// degree `static_degree` over the cube of half-size `static_extent_mm` (before issue 11).
    pub kind: DistortionKind,
    /// Physics kind: the distorters of the room, each scaled to unit RMS over the instrument's
    /// coils (EM0, EM1, EM2 at 120 instants), weighted, summed, and the sum scaled to
    /// `static_rms_mm` over them (bounded by `static_edge_mm`).
    pub sources: Vec<DistortionSource>,
    /// Each session moves every source by N(0, σ²) per axis: no two rooms are alike.
    pub source_jitter_mm: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DistortionKind {
    Physics,
    Polynomial,
}

/// A distorter of the physics kind.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DistortionSource {
    pub name: String,
    /// `"plane"`: a conducting plane (table top), the image of the field generator in it; its
    /// point nearest the FG is `offset_mm` in EmTracker. `"dipole"`: a compact body (C-arm,
    /// instrument tray) at `offset_mm` from the workspace centre in Reference axes, a dipole
    /// induced by the FG's field (Nixon 1998; US8228028B2).
    pub kind: SourceKind,
    pub offset_mm: [f64; 3],
    /// Relative share of the static RMS (sources are normalised before weighting).
    pub weight: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SourceKind {
    Plane,
    Dipole,
}

impl Default for DistortionSource {
    fn default() -> Self {
        DistortionSource { name: "source".into(), kind: SourceKind::Dipole, offset_mm: [400.0, 0.0, 0.0], weight: 1.0 }
    }
}

/// The default room: the table top 40 mm behind the field generator, a C-arm's base behind and
/// below it, an instrument tray to the side (offsets in Reference axes from the workspace
/// centre; the FG is about 210 mm from the workspace along the trocar axis, Reference +y).
pub fn default_sources() -> Vec<DistortionSource> {
    vec![
        DistortionSource { name: "table".into(), kind: SourceKind::Plane, offset_mm: [0.0, 0.0, 40.0], weight: 1.0 },
        DistortionSource { name: "c-arm".into(), kind: SourceKind::Dipole, offset_mm: [0.0, 480.0, -200.0], weight: 0.3 },
        DistortionSource { name: "tray".into(), kind: SourceKind::Dipole, offset_mm: [-380.0, 320.0, -100.0], weight: 0.2 },
    ]
}

impl Default for DistortionConfig {
    fn default() -> Self {
        DistortionConfig {
            static_rms_mm: 1.0,
            static_edge_mm: 6.0,
            static_degree: 3,
            static_extent_mm: 75.0,
            orientation_deg_per_mm: 0.1,
            metal: Vec::new(),
            kind: DistortionKind::Physics,
            sources: default_sources(),
            source_jitter_mm: 30.0,
        }
    }
}

/// A metal object (instrument, C-arm part) that appears, moves along a path and leaves.
/// Its distortion is dipole-shaped and falls off as r⁻³ outside a core radius
/// (Table A: peak 4 mm steel to 11 mm Al disk within about 2 cm; Hummel 2005, Bien 2014).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MetalObject {
    pub appear_s: f64,
    pub disappear_s: f64,
    /// Fade in/out time (Table A: dynamic distorter, slew of seconds).
    pub fade_s: f64,
    /// Largest displacement, reached at the object.
    pub peak_mm: f64,
    /// Distance at which the displacement has fallen to half the peak.
    pub core_radius_mm: f64,
    /// Waypoints `[t_s, dx, dy, dz]`: offset from the workspace centre (fulcrum + trocar axis ·
    /// mid depth) in Reference axes, mm; minimum-jerk between waypoints, held before/after.
    pub path: Vec<[f64; 4]>,
}

impl Default for MetalObject {
    fn default() -> Self {
        MetalObject {
            appear_s: 0.0,
            disappear_s: 1.0e9,
            fade_s: 1.0,
            peak_mm: 8.0,
            core_radius_mm: 20.0,
            path: vec![[0.0, 40.0, 0.0, 0.0]],
        }
    }
}

/// A sensor clock relative to the reference clock: `t_sensor = t_ref + offset + drift·t_ref`,
/// and each timestamp carries jitter (Table A: OT↔EMT offset 0–150 ms, ±1 ms jitter).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClockConfig {
    pub offset_ms: f64,
    pub drift_ppm: f64,
    /// Standard deviation of the timestamp noise.
    pub jitter_ms: f64,
}

impl Default for ClockConfig {
    fn default() -> Self {
        ClockConfig { offset_ms: 0.0, drift_ppm: 0.0, jitter_ms: 0.5 }
    }
}

/// Transport latency from the measurement instant to arrival on the reference clock:
/// normal(mean, sd) truncated to [min, max].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LatencyConfig {
    pub mean_ms: f64,
    pub sd_ms: f64,
    pub min_ms: f64,
    pub max_ms: f64,
}

impl LatencyConfig {
    pub const fn new(mean_ms: f64, sd_ms: f64, min_ms: f64, max_ms: f64) -> Self {
        LatencyConfig { mean_ms, sd_ms, min_ms, max_ms }
    }
}

impl Default for LatencyConfig {
    fn default() -> Self {
        LatencyConfig::new(20.0, 2.0, 10.0, 40.0)
    }
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Sensors {
    pub optical: OpticalConfig,
    pub em: EmConfig,
    pub ultrasound: UltrasoundConfig,
    pub force: ForceConfig,
    /// Generic position sensors measuring the tip in Reference (the async-linear case).
    pub position: Vec<PositionConfig>,
    /// Acoustic range sensors: a transducer at the tip, receivers fixed in Reference. Not written
    /// when there are none, so that the recordings of scenarios without them are unchanged.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub acoustic: Vec<AcousticConfig>,
}

/// An interval of the run, e.g. an occlusion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Interval {
    pub start_s: f64,
    pub duration_s: f64,
}

impl Default for Interval {
    fn default() -> Self {
        Interval { start_s: 0.0, duration_s: 1.0 }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RandomOcclusions {
    pub per_minute: f64,
    /// Durations are log-uniform in [min_s, max_s] (Table A: bursts of 0.1–2 s).
    pub min_s: f64,
    pub max_s: f64,
}

impl Default for RandomOcclusions {
    fn default() -> Self {
        RandomOcclusions { per_minute: 2.0, min_s: 0.1, max_s: 2.0 }
    }
}

/// Optical tracker (NDI Polaris/Vega class) seeing the marker body on the handle and, when
/// ultrasound is enabled, the probe.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OpticalConfig {
    pub enabled: bool,
    /// Table A: 60 Hz (Spectra/Vega ST).
    pub rate_hz: f64,
    pub clock: ClockConfig,
    /// Table A: 14 ± 2 ms (Vega 2021).
    pub latency: LatencyConfig,
    /// Marker-body position jitter, 1σ per axis. Table A: 0.05–0.1 mm.
    pub noise_mm: f64,
    /// Spatially smooth systematic error, RMS. Table A: 0.12–0.25 mm.
    pub systematic_rms_mm: f64,
    pub occlusions: Vec<Interval>,
    pub random_occlusions: RandomOcclusions,
    /// Depth : lateral ratio of the marker noise, depth along the camera's line of sight
    /// (Table C: 3 : 1, range 3–6; Wiles 2008, Krumpek 2025). `noise_mm` is the lateral σ.
    pub depth_ratio: f64,
    /// Partial occlusion of the marker body: a frame is reported `MISSING` with this probability
    /// (fewer than 3 markers seen; Vicra manual pp. 46, 61). Rate nf: a documented choice.
    pub dropout_probability: f64,
    /// A frame is a wrong pose (marker mismatch, phantom markers; Vicra p. 50) with this
    /// probability; the pose turns by `outlier_deg` about one of the markers. Rate nf.
    pub outlier_probability: f64,
    pub outlier_deg: [f64; 2],
    /// Which frames without a valid pose are sent (`MISSING`): see [`InvalidFrames`].
    pub invalid_frames: InvalidFrames,
}

/// Which optical frames without a valid pose reach the stream as `MISSING` (PLUS TransformStatus).
/// PlusServer sends none with its default `SendValidTransformsOnly="true"` (an occluded tool is
/// silence); with `"false"`, and in a PLUS sequence file, every frame is there, invalid or not.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum InvalidFrames {
    /// Partial occlusion (`dropout_probability`) is `MISSING`, a fully occluded body is silence
    /// (the default, kept from before this key: the recordings of the built-in scenarios are unchanged).
    #[default]
    Partial,
    /// Every frame: a fully occluded body (and the probe's) is `MISSING` too (SendValidTransformsOnly="false").
    All,
    /// None: every invalid frame is silence (PlusServer's default).
    None,
}

impl Default for OpticalConfig {
    fn default() -> Self {
        OpticalConfig {
            enabled: true,
            rate_hz: 60.0,
            clock: ClockConfig::default(),
            latency: LatencyConfig::new(14.0, 2.0, 8.0, 30.0),
            noise_mm: 0.07,
            systematic_rms_mm: 0.15,
            occlusions: Vec::new(),
            random_occlusions: RandomOcclusions::default(),
            depth_ratio: 3.0,
            dropout_probability: 0.0,
            outlier_probability: 0.0,
            outlier_deg: [5.0, 30.0],
            invalid_frames: InvalidFrames::Partial,
        }
    }
}

/// EM tracker (NDI Aurora class) with the three coils EM0, EM1, EM2.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EmConfig {
    pub enabled: bool,
    /// Table A: 40 Hz (up to 4 sensors).
    pub rate_hz: f64,
    pub clock: ClockConfig,
    /// Table A: 20–40 ms.
    pub latency: LatencyConfig,
    /// Position noise 1σ per axis close to the field generator. Table A: 0.14–0.3 mm,
    /// growing with distance from the FG (Hummel 2005).
    pub noise_mm: f64,
    /// Distance from the FG at which the noise has doubled: σ(r) = noise_mm·(1 + (r/r_n)²).
    pub noise_doubling_mm: f64,
    /// Orientation noise, 1σ. Table A / NDI: 6-DoF 0.30°, 5-DoF 0.20°.
    pub orientation_noise_6dof_deg: f64,
    pub orientation_noise_5dof_deg: f64,
    /// Degrees of freedom of each coil (5 or 6). A 5-DoF coil's roll is reported as the
    /// smallest rotation from z onto its axis.
    pub em0_dof: u8,
    pub em1_dof: u8,
    pub em2_dof: u8,
    /// A sample is a wrong pose (a transient disturbance flag NDI does not raise) with this
    /// probability, off by `outlier_mm` in a random direction. Rate nf: a documented choice.
    pub outlier_probability: f64,
    pub outlier_mm: [f64; 2],
    /// A sample is reported `MISSING` with this probability (signal too small; ndicapi.h). Rate nf.
    pub dropout_probability: f64,
    /// Noise bursts (e.g. electrocautery): scripted and random episodes during which the noise σ
    /// is `burst_noise_factor` times larger. Size nf (Table C); 10× is a documented choice.
    pub bursts: Vec<Interval>,
    pub random_bursts: RandomOcclusions,
    pub burst_noise_factor: f64,
    /// The measurement volume; outside it a coil is reported `OUT_OF_VOLUME`.
    pub volume: EmVolume,
    /// Cable jerks: a coil slips along the shaft (its calibration silently changes).
    pub slips: Vec<CoilSlip>,
}

/// Aurora planar field generator "cube" volume: 500 × 500 mm across, from 50 to 550 mm in front
/// of the generator (NDI Aurora spec [M]); EmTracker z points away from the patient, so the
/// volume lies at z ∈ [−550, −50]. Within `edge_mm` of its boundary the noise grows linearly to
/// (1 + edge_noise_gain)× (IJCARS 2017: jitter grows towards the edge [V]; size nf).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EmVolume {
    pub half_width_mm: [f64; 2],
    pub depth_mm: [f64; 2],
    pub edge_mm: f64,
    pub edge_noise_gain: f64,
}

impl Default for EmVolume {
    fn default() -> Self {
        EmVolume { half_width_mm: [250.0, 250.0], depth_mm: [50.0, 550.0], edge_mm: 50.0, edge_noise_gain: 2.0 }
    }
}

/// A coil (0, 1 or 2) slips along the shaft by `shift_mm` over `duration_s`, starting at `at_s`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CoilSlip {
    pub coil: u8,
    pub at_s: f64,
    pub shift_mm: f64,
    pub duration_s: f64,
}

impl Default for CoilSlip {
    fn default() -> Self {
        CoilSlip { coil: 2, at_s: 30.0, shift_mm: 3.0, duration_s: 0.05 }
    }
}

impl Default for EmConfig {
    fn default() -> Self {
        EmConfig {
            enabled: true,
            rate_hz: 40.0,
            clock: ClockConfig { offset_ms: 30.0, drift_ppm: 20.0, jitter_ms: 0.5 },
            latency: LatencyConfig::new(30.0, 5.0, 15.0, 60.0),
            noise_mm: 0.15,
            noise_doubling_mm: 400.0,
            orientation_noise_6dof_deg: 0.3,
            orientation_noise_5dof_deg: 0.2,
            em0_dof: 6,
            em1_dof: 6,
            em2_dof: 5,
            outlier_probability: 0.0,
            outlier_mm: [5.0, 30.0],
            dropout_probability: 0.0,
            bursts: Vec::new(),
            random_bursts: RandomOcclusions { per_minute: 0.0, min_s: 1.0, max_s: 5.0 },
            burst_noise_factor: 10.0,
            volume: EmVolume::default(),
            slips: Vec::new(),
        }
    }
}

/// Tracked ultrasound: the probe is tracked optically; the tip is detected in the image only
/// while it lies inside the beam slab.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UltrasoundConfig {
    pub enabled: bool,
    /// Table A: 20–30 fps.
    pub rate_hz: f64,
    pub clock: ClockConfig,
    /// Table A: video lag 80–150 ms (Mercier 82 ms, Polaris–Clarius 104 ms).
    pub latency: LatencyConfig,
    pub image_width_mm: f64,
    pub image_depth_mm: f64,
    /// Full thickness of the beam slab (elevation): detections happen only within ±half of it.
    pub slab_thickness_mm: f64,
    /// Tip detection error in the image plane, 1σ per axis. Table A: 0.5–2 mm.
    pub in_plane_noise_mm: f64,
    pub detection_probability: f64,
    /// With `probe_motion = "follow"`: the image stays centred on where the tip was this long ago.
    pub follow_lag_s: f64,
    /// How the probe moves: `"sweep"` (default: its own minimum-jerk sweeps across the beam and
    /// tilts, with dwells), `"follow"` (centred on the true tip: an oracle, kept for old
    /// scenarios) or `"fixed"` (still, imaging the workspace centre).
    pub probe_motion: ProbeMotion,
    /// Old spelling of `probe_motion` (true = "follow", false = "fixed"); read with a warning.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub follow: Option<bool>,
    /// Sweep: largest elevation offset of the image from the trocar axis, and largest fan tilt.
    pub sweep_mm: f64,
    pub tilt_deg: f64,
    /// Sweep: duration range of one probe move, and of the dwell before it.
    pub sweep_move_s: [f64; 2],
    pub dwell_s: [f64; 2],
    /// Occlusions of the probe's markers (no `ProbeToOpticalTracker` while occluded).
    pub probe_occlusions: RandomOcclusions,
    /// Per frame, a clutter detection (reverberation, a bright reflector) is reported instead of
    /// the tip, uniformly over the image (Table C: F1 0.77 clinically; Ultrason Imaging 2021).
    pub false_positive_probability: f64,
    /// The image-to-probe calibration (known to the estimator, written to the header).
    pub image_to_probe: RigidConfig,
    /// Error of that calibration: the true ImageToProbe is the stated one moved by a random
    /// translation with this RMS per axis (Table A: 1.0 mm, 0.6–2.5 mm; Cogent 2019, Welch 2013).
    pub calibration_error_mm: f64,
}

impl Default for UltrasoundConfig {
    fn default() -> Self {
        UltrasoundConfig {
            enabled: false,
            rate_hz: 25.0,
            clock: ClockConfig { offset_ms: -20.0, drift_ppm: 0.0, jitter_ms: 1.0 },
            latency: LatencyConfig::new(105.0, 15.0, 80.0, 150.0),
            image_width_mm: 50.0,
            image_depth_mm: 80.0,
            slab_thickness_mm: 4.0,
            in_plane_noise_mm: 0.8,
            detection_probability: 0.9,
            follow_lag_s: 0.4,
            probe_motion: ProbeMotion::Sweep,
            follow: None,
            sweep_mm: 6.0,
            tilt_deg: 8.0,
            sweep_move_s: [0.5, 2.5],
            dwell_s: [0.5, 4.0],
            probe_occlusions: RandomOcclusions { per_minute: 1.0, min_s: 0.1, max_s: 2.0 },
            false_positive_probability: 0.03,
            image_to_probe: RigidConfig { translation_mm: [-25.0, 0.0, 0.0], rotation_deg: [0.0; 3] },
            calibration_error_mm: 1.0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ProbeMotion {
    Sweep,
    Follow,
    Fixed,
}

/// Registration and tool-calibration errors of one session. The true transforms are the ones the
/// scenario states (`events.true_frames`); the header's `frames` hold them moved by a random
/// error whose 3-D RMS is the given figure (translation N(0, σ²/3) per axis, rotation vector
/// N(0, σ²/3) per axis).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CalibrationConfig {
    /// EmTrackerToReference (EM↔optical registration). Issue 11: 0.5–1 mm; Table C: paired-point
    /// TRE 1.69 ± 0.74 mm on a phantom (Perwög 2018); nf for OT↔EM specifically.
    pub registration_mm: f64,
    pub registration_deg: f64,
    /// EM0/EM1/EM2ToStylus (hand-eye). Issue 11: 0.5 mm / 0.3°; Table C: 0.85 mm (Thompson 2016).
    pub hand_eye_mm: f64,
    pub hand_eye_deg: f64,
    /// TipToStylus, ShaftToStylus, RigidEndToStylus (pivot / tool model). Table C: pivot precision
    /// 0.25 mm, 0.35 mm sphere fit (Yaniv 2015); issue 11: 0.2–0.5 mm.
    pub pivot_mm: f64,
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        CalibrationConfig { registration_mm: 0.7, registration_deg: 0.2, hand_eye_mm: 0.5, hand_eye_deg: 0.3, pivot_mm: 0.3 }
    }
}

/// Force sensor at the tip (patent claim 14), reporting the force in the tip frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ForceConfig {
    pub enabled: bool,
    /// Issue 4: ≥ 100 Hz.
    pub rate_hz: f64,
    pub clock: ClockConfig,
    pub latency: LatencyConfig,
    pub noise_n: f64,
    /// Force magnitude above which the truth says "in contact".
    pub contact_threshold_n: f64,
}

impl Default for ForceConfig {
    fn default() -> Self {
        ForceConfig {
            enabled: true,
            rate_hz: 100.0,
            clock: ClockConfig { offset_ms: -10.0, drift_ppm: 0.0, jitter_ms: 0.2 },
            latency: LatencyConfig::new(5.0, 1.0, 2.0, 12.0),
            noise_n: 0.02,
            contact_threshold_n: 0.05,
        }
    }
}

/// A generic sensor measuring the tip position in Reference with isotropic Gaussian noise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PositionConfig {
    /// Device name in the recording.
    pub name: String,
    pub rate_hz: f64,
    pub clock: ClockConfig,
    pub latency: LatencyConfig,
    pub noise_mm: f64,
}

impl Default for PositionConfig {
    fn default() -> Self {
        PositionConfig {
            name: "Position".into(),
            rate_hz: 60.0,
            clock: ClockConfig::default(),
            latency: LatencyConfig::default(),
            noise_mm: 0.5,
        }
    }
}

/// An acoustic range sensor (the patent's "sonar/acoustic" tracker): a small ultrasound
/// transducer at the tip and receivers ("beacons") fixed in Reference. Each tick gives one time of
/// flight per beacon, reported as a range at the nominal speed of sound (`sensors/acoustic.rs`).
/// Sources: `shared/notes/sensor-parameters.md`, Table C (tracked US, acoustic time of flight);
/// "nf" marks a figure not found there (a documented choice).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AcousticConfig {
    /// Sensor id (its clock); the device is `<Name>Ranges` (`acoustic` → `AcousticRanges`).
    pub name: String,
    /// nf for tissue: a choice below the ≲ 57 Hz of 3 emitters at 2 m in air (Ibarz 2008 [D]);
    /// a 300 mm flight in tissue takes 0.2 ms, so the flight does not limit it.
    pub rate_hz: f64,
    pub clock: ClockConfig,
    /// nf: a documented choice (a small acquisition box on its own serial / USB link).
    pub latency: LatencyConfig,
    /// True receiver positions in Reference, mm. Default: two on the skin beside the trocar, two
    /// under the patient on the table, 220–270 mm from the centre of the tip's workspace.
    pub beacons_mm: Vec<[f64; 3]>,
    /// Each beacon as registered = true + N(0, σ²) per axis, drawn once per session. nf for
    /// acoustic receivers: pointer-registered points, like a pivot (Table C: 0.25 mm, 0.35 mm
    /// sphere fit; Yaniv 2015).
    pub beacon_registration_sd_mm: f64,
    /// Range noise, 1σ per range. Table C: hydrophone tip tracking 0.11–0.20 mm (Liang 2025),
    /// acoustic pointer SD < 1 mm in air (Zebris 2007): 0.5 mm is a conservative choice.
    pub range_noise_mm: f64,
    /// The speed of sound the system assumes (Table C: liver 1540 m/s, the scanners' standard).
    pub speed_of_sound_m_s: f64,
    /// Relative σ of the session's true mean speed along the paths: true = nominal·(1 + e), e
    /// drawn once per session from N(0, σ²) truncated to ±3σ. Table C: fat 1462, muscle 1562–1599,
    /// skin 1655 m/s, i.e. −5 % to +7.5 % for a path in one tissue [D]; a mixed path averages:
    /// 1.5 % is a choice.
    pub speed_of_sound_error: f64,
    /// Per range, a late arrival (a reflection is heard instead of the direct path). Rate nf
    /// (Table C: OR reflections, size nf; Ibarz 2008): a documented choice.
    pub multipath_probability: f64,
    /// How much longer a multipath range is: log-uniform in [lo, hi] mm. Size nf (Table C): a choice.
    pub multipath_extra_mm: [f64; 2],
    /// A beacon's path is blocked (a hand, an instrument, air between probe and skin): a Poisson
    /// process per beacon with durations log-uniform in [blocked_min_s, blocked_max_s]; no range
    /// from that beacon meanwhile. Rate and durations nf: the optical occlusion bursts of Table A
    /// (0.1–2 s) as a guide.
    pub blocked_per_minute: f64,
    pub blocked_min_s: f64,
    pub blocked_max_s: f64,
}

impl AcousticConfig {
    /// Device name of the sensor: `<Name>Ranges`, its name with a capital first letter
    /// (`acoustic` → `AcousticRanges`), the way PLUS names a tool's stream.
    pub fn device_name(&self) -> String {
        let mut chars = self.name.chars();
        let first: String = chars.next().map(|c| c.to_uppercase().collect()).unwrap_or_default();
        format!("{first}{}Ranges", chars.as_str())
    }
}

/// The default receivers: the tip moves in x ∈ [−70, 70], y ∈ [60, 180] (into the patient),
/// z ∈ [−1565, −1425] mm around the centre [0, 112, −1504] (the built-in scenarios, seeds 1–3).
/// Two beacons lie on the skin (y = 10) beside the trocar, two under the patient (y = 300) on the
/// table, crossed so that the four span a tetrahedron around the workspace (not coplanar, 6.9e6
/// mm³); 220–270 mm from the centre, 175–325 mm from the tip over a run (`tests/acoustic.rs`).
pub fn default_beacons() -> Vec<[f64; 3]> {
    vec![[-170.0, 300.0, -1600.0], [170.0, 300.0, -1420.0], [150.0, 10.0, -1640.0], [-150.0, 10.0, -1380.0]]
}

impl Default for AcousticConfig {
    fn default() -> Self {
        AcousticConfig {
            name: "acoustic".into(),
            rate_hz: 20.0,
            // Stamped by the machine that fuses (its acquisition box has no clock of its own); a
            // clock of its own is found online by the estimator.
            clock: ClockConfig { offset_ms: 0.0, drift_ppm: 0.0, jitter_ms: 0.5 },
            latency: LatencyConfig::new(25.0, 3.0, 15.0, 50.0),
            beacons_mm: default_beacons(),
            beacon_registration_sd_mm: 0.3,
            range_noise_mm: 0.5,
            speed_of_sound_m_s: 1540.0,
            speed_of_sound_error: 0.015,
            multipath_probability: 0.02,
            multipath_extra_mm: [2.0, 30.0],
            blocked_per_minute: 2.0,
            blocked_min_s: 0.2,
            blocked_max_s: 2.0,
        }
    }
}

const BUILTIN: &[(&str, &str)] = &[
    ("nominal", include_str!("../scenarios/nominal.toml")),
    ("async-linear", include_str!("../scenarios/async-linear.toml")),
    ("distortion", include_str!("../scenarios/distortion.toml")),
    ("occlusion", include_str!("../scenarios/occlusion.toml")),
    ("deflection", include_str!("../scenarios/deflection.toml")),
    ("ultrasound", include_str!("../scenarios/ultrasound.toml")),
    ("or-hard", include_str!("../scenarios/or-hard.toml")),
    ("or-realistic", include_str!("../scenarios/or-realistic.toml")),
    ("or-ndi-rates", include_str!("../scenarios/or-ndi-rates.toml")),
    ("acoustic", include_str!("../scenarios/acoustic.toml")),
];

const NAMES: &[&str] = &["nominal", "async-linear", "distortion", "occlusion", "deflection", "ultrasound", "or-hard", "or-realistic", "or-ndi-rates", "acoustic"];

impl Scenario {
    /// Names of the built-in scenarios.
    pub fn names() -> &'static [&'static str] {
        NAMES
    }

    /// A built-in scenario by name.
    pub fn builtin(name: &str) -> Result<Scenario, SimError> {
        let text = BUILTIN.iter().find(|(n, _)| *n == name).map(|(_, t)| *t).ok_or_else(|| SimError::UnknownScenario {
            name: name.into(),
            known: NAMES.join(", "),
        })?;
        Scenario::from_toml_str(text)
    }

    /// Parse and validate a scenario. Unknown keys and impossible values are errors that name the
    /// key; old spellings are read and each prints a warning naming the new one (on stderr).
    pub fn from_toml_str(text: &str) -> Result<Scenario, SimError> {
        let (scenario, warnings) = Scenario::from_toml_str_with_warnings(text)?;
        for w in warnings {
            eprintln!("warning: {w}");
        }
        Ok(scenario)
    }

    /// `from_toml_str`, returning the warnings about old spellings instead of printing them.
    pub fn from_toml_str_with_warnings(text: &str) -> Result<(Scenario, Vec<String>), SimError> {
        let mut scenario: Scenario = toml::from_str(text).map_err(|e| SimError::Toml(e.to_string()))?;
        let warnings = scenario.upgrade();
        scenario.validate()?;
        Ok((scenario, warnings))
    }

    /// Move old spellings to their new keys (same meaning), one warning each.
    fn upgrade(&mut self) -> Vec<String> {
        let mut warnings = Vec::new();
        let u = &mut self.sensors.ultrasound;
        if let Some(follow) = u.follow.take() {
            let new = if follow { ProbeMotion::Follow } else { ProbeMotion::Fixed };
            u.probe_motion = new;
            let word = if follow { "follow" } else { "fixed" };
            warnings.push(format!("sensors.ultrasound.follow = {follow} is the old spelling of sensors.ultrasound.probe_motion = \"{word}\""));
        }
        warnings
    }

    /// The scenario as TOML (every field, defaults resolved).
    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).expect("a scenario always serialises")
    }

    /// Check that the scenario is physically possible; every problem is named by its key.
    pub fn validate(&self) -> Result<(), SimError> {
        let mut c = Checker::default();
        let run = self.duration_s;
        c.positive("duration_s", run);
        c.positive("truth_rate_hz", self.truth_rate_hz);
        c.finite3("frames.em_tracker_to_reference.translation_mm", &self.frames.em_tracker_to_reference.translation_mm);
        c.finite3("frames.em_tracker_to_reference.rotation_deg", &self.frames.em_tracker_to_reference.rotation_deg);

        let point_mode = self.motion.model == MotionModel::Point;
        if point_mode {
            c.non_negative("point.q_mm2_s3", self.point.q_mm2_s3);
            for (key, on) in [
                ("sensors.optical.enabled", self.sensors.optical.enabled),
                ("sensors.em.enabled", self.sensors.em.enabled),
                ("sensors.ultrasound.enabled", self.sensors.ultrasound.enabled),
                ("sensors.force.enabled", self.sensors.force.enabled),
            ] {
                c.require(!on, key, "true", "motion.model = \"point\" has no instrument to observe; set it to false");
            }
        } else {
            self.check_instrument(&mut c);
            self.check_motion(&mut c);
        }
        self.check_distortion(&mut c);
        self.check_sensors(&mut c);
        self.check_calibration(&mut c);
        c.finish()
    }

    fn check_instrument(&self, c: &mut Checker) {
        let i = &self.instrument;
        c.positive("instrument.rigid_length_mm", i.rigid_length_mm);
        c.positive("instrument.flexible_length_mm", i.flexible_length_mm);
        if i.flexible_length_mm >= i.rigid_length_mm {
            c.push(
                "instrument.flexible_length_mm",
                i.flexible_length_mm,
                format!("flexible segment longer than the rigid shaft (instrument.rigid_length_mm = {})", i.rigid_length_mm),
            );
        }
        c.non_negative("instrument.em0_mm", i.em0_mm);
        if i.em1_mm > i.rigid_length_mm {
            c.push("instrument.em1_mm", i.em1_mm, format!("EM1 beyond the rigid shaft (instrument.rigid_length_mm = {})", i.rigid_length_mm));
        }
        if i.em0_mm >= i.em1_mm {
            c.push("instrument.em0_mm", i.em0_mm, format!("EM0 must lie before EM1 on the shaft (instrument.em1_mm = {})", i.em1_mm));
        }
        c.non_negative("instrument.em2_from_tip_mm", i.em2_from_tip_mm);
        if i.em2_from_tip_mm > i.flexible_length_mm {
            c.push(
                "instrument.em2_from_tip_mm",
                i.em2_from_tip_mm,
                format!("EM2 must lie on the flexible segment (instrument.flexible_length_mm = {})", i.flexible_length_mm),
            );
        }
        c.finite3("instrument.marker_offset_mm", &i.marker_offset_mm);
        c.positive("instrument.marker_radius_mm", i.marker_radius_mm);
        c.non_negative("instrument.bending_stiffness_n_per_rad", i.bending_stiffness_n_per_rad);
        c.non_negative("instrument.preload_n", i.preload_n);
        c.non_negative("instrument.preload_lead_s", i.preload_lead_s);
        c.positive("instrument.tissue_stiffness_n_per_mm", i.tissue_stiffness_n_per_mm);
        c.positive("instrument.shaft_rigidity_n_mm2", i.shaft_rigidity_n_mm2);
    }

    fn check_calibration(&self, c: &mut Checker) {
        let k = &self.calibration;
        for (key, v) in [
            ("calibration.registration_mm", k.registration_mm),
            ("calibration.registration_deg", k.registration_deg),
            ("calibration.hand_eye_mm", k.hand_eye_mm),
            ("calibration.hand_eye_deg", k.hand_eye_deg),
            ("calibration.pivot_mm", k.pivot_mm),
        ] {
            c.non_negative(key, v);
        }
        // Beyond a few degrees a registration is wrong, not inaccurate.
        for (key, v) in [("calibration.registration_deg", k.registration_deg), ("calibration.hand_eye_deg", k.hand_eye_deg)] {
            c.in_range(key, v, 0.0, 10.0);
        }
    }

    fn check_motion(&self, c: &mut Checker) {
        let m = &self.motion;
        let i = &self.instrument;
        c.finite3("motion.fulcrum_mm", &m.fulcrum_mm);
        let axis_norm = m.trocar_axis.iter().map(|v| v * v).sum::<f64>().sqrt();
        c.require(axis_norm > 1e-9 && axis_norm.is_finite(), "motion.trocar_axis", fmt3(&m.trocar_axis), "must be a non-zero direction");
        c.range2("motion.depth_mm", m.depth_mm, 0.0);
        if m.depth_mm[1] >= i.rigid_length_mm {
            c.push("motion.depth_mm", fmt2(&m.depth_mm), format!("deeper than the rigid shaft (instrument.rigid_length_mm = {})", i.rigid_length_mm));
        }
        // EM0 must stay outside the trocar: it is the coil the optical tracker always sees.
        let em0_outside = i.rigid_length_mm - m.depth_mm[1];
        if i.em0_mm >= em0_outside && i.em0_mm < i.em1_mm {
            c.push(
                "instrument.em0_mm",
                i.em0_mm,
                format!("EM0 enters the body at the deepest insertion (must be < rigid_length_mm - motion.depth_mm[1] = {em0_outside})"),
            );
        }
        c.in_range("motion.pivot_deg", m.pivot_deg, 0.0, 80.0);
        c.in_range("motion.roll_deg", m.roll_deg, 0.0, 180.0);
        c.range2("motion.move_s", m.move_s, 1e-3);
        c.range2("motion.pause_s", m.pause_s, 0.0);
        for (k, d) in m.deflections.iter().enumerate() {
            let key = format!("motion.deflections[{k}]");
            c.non_negative(&format!("{key}.start_s"), d.start_s);
            c.positive(&format!("{key}.ramp_s"), d.ramp_s);
            c.non_negative(&format!("{key}.hold_s"), d.hold_s);
            c.in_range(&format!("{key}.angle_deg"), d.angle_deg, -180.0, 180.0);
            c.finite(&format!("{key}.plane_deg"), d.plane_deg);
        }
        let rd = &m.random_deflections;
        c.non_negative("motion.random_deflections.per_minute", rd.per_minute);
        c.range2("motion.random_deflections.angle_deg", rd.angle_deg, 0.0);
        if rd.angle_deg[1] > 180.0 {
            c.push("motion.random_deflections.angle_deg", fmt2(&rd.angle_deg), "deflection > 180° is impossible for a bending segment".into());
        }
        c.range2("motion.random_deflections.ramp_s", rd.ramp_s, 1e-3);
        c.range2("motion.random_deflections.hold_s", rd.hold_s, 0.0);
        for (k, e) in m.contacts.iter().enumerate() {
            let key = format!("motion.contacts[{k}]");
            c.non_negative(&format!("{key}.start_s"), e.start_s);
            c.positive(&format!("{key}.ramp_s"), e.ramp_s);
            c.non_negative(&format!("{key}.hold_s"), e.hold_s);
            c.non_negative(&format!("{key}.force_n"), e.force_n);
        }
        let rc = &m.random_contacts;
        c.non_negative("motion.random_contacts.per_minute", rc.per_minute);
        c.range2("motion.random_contacts.force_n", rc.force_n, 0.0);
        c.range2("motion.random_contacts.ramp_s", rc.ramp_s, 1e-3);
        c.range2("motion.random_contacts.hold_s", rc.hold_s, 0.0);
        c.in_range("motion.random_deflections.steer_fraction", rd.steer_fraction, 0.0, 1.0);
        c.in_range("motion.contact_cone_deg", m.contact_cone_deg, 0.0, 90.0);
        let b = &m.breathing;
        c.non_negative("motion.breathing.amplitude_mm", b.amplitude_mm);
        c.non_negative("motion.breathing.frequency_hz", b.frequency_hz);
        let n = b.direction.iter().map(|v| v * v).sum::<f64>().sqrt();
        c.require(n > 1e-9 && n.is_finite(), "motion.breathing.direction", fmt3(&b.direction), "must be a non-zero direction");
        let ps = &m.patient_shifts;
        c.non_negative("motion.patient_shifts.per_minute", ps.per_minute);
        c.range2("motion.patient_shifts.size_mm", ps.size_mm, 0.0);
        c.range2("motion.patient_shifts.duration_s", ps.duration_s, 1e-3);
    }

    fn check_distortion(&self, c: &mut Checker) {
        let d = &self.distortion;
        c.non_negative("distortion.static_rms_mm", d.static_rms_mm);
        c.non_negative("distortion.static_edge_mm", d.static_edge_mm);
        if !(1..=4).contains(&d.static_degree) {
            c.push("distortion.static_degree", d.static_degree, "must be 1, 2, 3 or 4".into());
        }
        c.positive("distortion.static_extent_mm", d.static_extent_mm);
        c.non_negative("distortion.orientation_deg_per_mm", d.orientation_deg_per_mm);
        for (k, m) in d.metal.iter().enumerate() {
            let key = format!("distortion.metal[{k}]");
            c.non_negative(&format!("{key}.appear_s"), m.appear_s);
            if m.disappear_s <= m.appear_s {
                c.push(&format!("{key}.disappear_s"), m.disappear_s, format!("must be after appear_s = {}", m.appear_s));
            }
            c.non_negative(&format!("{key}.fade_s"), m.fade_s);
            c.non_negative(&format!("{key}.peak_mm"), m.peak_mm);
            c.positive(&format!("{key}.core_radius_mm"), m.core_radius_mm);
            if m.path.is_empty() {
                c.push(&format!("{key}.path"), "[]", "needs at least one waypoint [t_s, dx, dy, dz]".into());
            }
            for (w, p) in m.path.iter().enumerate() {
                if p.iter().any(|v| !v.is_finite()) {
                    c.push(&format!("{key}.path[{w}]"), format!("{p:?}"), "must be finite".into());
                }
                if w > 0 && p[0] < m.path[w - 1][0] {
                    c.push(&format!("{key}.path[{w}]"), format!("{p:?}"), "waypoint times must not decrease".into());
                }
            }
        }
        c.non_negative("distortion.source_jitter_mm", d.source_jitter_mm);
        let mut total = 0.0;
        for (k, src) in d.sources.iter().enumerate() {
            let key = format!("distortion.sources[{k}]");
            c.finite3(&format!("{key}.offset_mm"), &src.offset_mm);
            c.non_negative(&format!("{key}.weight"), src.weight);
            total += src.weight.max(0.0);
            let r = src.offset_mm.iter().map(|v| v * v).sum::<f64>().sqrt();
            if src.kind == SourceKind::Plane && r < 1.0 {
                c.push(&format!("{key}.offset_mm"), fmt3(&src.offset_mm), "a plane through the field generator has no image: give its offset".into());
            }
        }
        if d.kind == DistortionKind::Physics && d.static_rms_mm > 0.0 && total <= 0.0 {
            c.push("distortion.sources", d.sources.len(), format!("static_rms_mm = {} needs at least one source of weight > 0", d.static_rms_mm));
        }
    }

    fn check_sensors(&self, c: &mut Checker) {
        let s = &self.sensors;
        let run = self.duration_s;
        if s.optical.enabled {
            let o = &s.optical;
            c.positive("sensors.optical.rate_hz", o.rate_hz);
            c.clock("sensors.optical.clock", &o.clock);
            c.latency("sensors.optical.latency", &o.latency, run);
            c.non_negative("sensors.optical.noise_mm", o.noise_mm);
            c.non_negative("sensors.optical.systematic_rms_mm", o.systematic_rms_mm);
            for (k, iv) in o.occlusions.iter().enumerate() {
                c.non_negative(&format!("sensors.optical.occlusions[{k}].start_s"), iv.start_s);
                c.positive(&format!("sensors.optical.occlusions[{k}].duration_s"), iv.duration_s);
            }
            let r = &o.random_occlusions;
            c.non_negative("sensors.optical.random_occlusions.per_minute", r.per_minute);
            c.positive("sensors.optical.random_occlusions.min_s", r.min_s);
            if r.max_s < r.min_s {
                c.push("sensors.optical.random_occlusions.max_s", r.max_s, format!("must be ≥ min_s = {}", r.min_s));
            }
            c.in_range("sensors.optical.depth_ratio", o.depth_ratio, 1.0, 20.0);
            c.in_range("sensors.optical.dropout_probability", o.dropout_probability, 0.0, 1.0);
            c.in_range("sensors.optical.outlier_probability", o.outlier_probability, 0.0, 1.0);
            if o.dropout_probability + o.outlier_probability > 1.0 {
                c.push("sensors.optical.outlier_probability", o.outlier_probability, format!("dropout_probability + outlier_probability must be ≤ 1 (dropout_probability = {})", o.dropout_probability));
            }
            c.range2("sensors.optical.outlier_deg", o.outlier_deg, 0.0);
        }
        if s.em.enabled {
            let e = &s.em;
            c.positive("sensors.em.rate_hz", e.rate_hz);
            c.clock("sensors.em.clock", &e.clock);
            c.latency("sensors.em.latency", &e.latency, run);
            c.non_negative("sensors.em.noise_mm", e.noise_mm);
            c.positive("sensors.em.noise_doubling_mm", e.noise_doubling_mm);
            c.non_negative("sensors.em.orientation_noise_6dof_deg", e.orientation_noise_6dof_deg);
            c.non_negative("sensors.em.orientation_noise_5dof_deg", e.orientation_noise_5dof_deg);
            for (key, dof) in [("sensors.em.em0_dof", e.em0_dof), ("sensors.em.em1_dof", e.em1_dof), ("sensors.em.em2_dof", e.em2_dof)] {
                c.require(dof == 5 || dof == 6, key, dof, "must be 5 or 6");
            }
            c.in_range("sensors.em.outlier_probability", e.outlier_probability, 0.0, 1.0);
            c.in_range("sensors.em.dropout_probability", e.dropout_probability, 0.0, 1.0);
            if e.dropout_probability + e.outlier_probability > 1.0 {
                c.push("sensors.em.outlier_probability", e.outlier_probability, format!("dropout_probability + outlier_probability must be ≤ 1 (dropout_probability = {})", e.dropout_probability));
            }
            c.range2("sensors.em.outlier_mm", e.outlier_mm, 0.0);
            for (k, iv) in e.bursts.iter().enumerate() {
                c.non_negative(&format!("sensors.em.bursts[{k}].start_s"), iv.start_s);
                c.positive(&format!("sensors.em.bursts[{k}].duration_s"), iv.duration_s);
            }
            let r = &e.random_bursts;
            c.non_negative("sensors.em.random_bursts.per_minute", r.per_minute);
            c.positive("sensors.em.random_bursts.min_s", r.min_s);
            if r.max_s < r.min_s {
                c.push("sensors.em.random_bursts.max_s", r.max_s, format!("must be ≥ min_s = {}", r.min_s));
            }
            c.in_range("sensors.em.burst_noise_factor", e.burst_noise_factor, 1.0, 1000.0);
            let v = &e.volume;
            for (i, w) in v.half_width_mm.iter().enumerate() {
                c.positive(&format!("sensors.em.volume.half_width_mm[{i}]"), *w);
            }
            c.range2("sensors.em.volume.depth_mm", v.depth_mm, 0.0);
            if v.depth_mm[1] <= v.depth_mm[0] {
                c.push("sensors.em.volume.depth_mm", fmt2(&v.depth_mm), "an empty volume: depth_mm[1] must exceed depth_mm[0]".into());
            }
            let thinnest = v.half_width_mm[0].min(v.half_width_mm[1]).min(0.5 * (v.depth_mm[1] - v.depth_mm[0]));
            c.non_negative("sensors.em.volume.edge_mm", v.edge_mm);
            if v.edge_mm >= thinnest {
                c.push("sensors.em.volume.edge_mm", v.edge_mm, format!("the edge band fills the volume (must be < {thinnest})"));
            }
            c.non_negative("sensors.em.volume.edge_noise_gain", v.edge_noise_gain);
            for (k, sl) in e.slips.iter().enumerate() {
                let key = format!("sensors.em.slips[{k}]");
                c.require(sl.coil <= 2, &format!("{key}.coil"), sl.coil, "must be 0, 1 or 2 (EM0, EM1, EM2)");
                c.non_negative(&format!("{key}.at_s"), sl.at_s);
                c.finite(&format!("{key}.shift_mm"), sl.shift_mm);
                c.positive(&format!("{key}.duration_s"), sl.duration_s);
            }
        }
        if s.ultrasound.enabled {
            let u = &s.ultrasound;
            c.positive("sensors.ultrasound.rate_hz", u.rate_hz);
            c.clock("sensors.ultrasound.clock", &u.clock);
            c.latency("sensors.ultrasound.latency", &u.latency, run);
            c.positive("sensors.ultrasound.image_width_mm", u.image_width_mm);
            c.positive("sensors.ultrasound.image_depth_mm", u.image_depth_mm);
            c.positive("sensors.ultrasound.slab_thickness_mm", u.slab_thickness_mm);
            c.non_negative("sensors.ultrasound.in_plane_noise_mm", u.in_plane_noise_mm);
            c.in_range("sensors.ultrasound.detection_probability", u.detection_probability, 0.0, 1.0);
            c.non_negative("sensors.ultrasound.follow_lag_s", u.follow_lag_s);
            c.non_negative("sensors.ultrasound.calibration_error_mm", u.calibration_error_mm);
            c.finite3("sensors.ultrasound.image_to_probe.translation_mm", &u.image_to_probe.translation_mm);
            c.finite3("sensors.ultrasound.image_to_probe.rotation_deg", &u.image_to_probe.rotation_deg);
            c.require(s.optical.enabled, "sensors.optical.enabled", "false", "tracked ultrasound needs the optical tracker for the probe pose");
            c.non_negative("sensors.ultrasound.sweep_mm", u.sweep_mm);
            c.in_range("sensors.ultrasound.tilt_deg", u.tilt_deg, 0.0, 60.0);
            c.range2("sensors.ultrasound.sweep_move_s", u.sweep_move_s, 1e-3);
            c.range2("sensors.ultrasound.dwell_s", u.dwell_s, 0.0);
            let r = &u.probe_occlusions;
            c.non_negative("sensors.ultrasound.probe_occlusions.per_minute", r.per_minute);
            c.positive("sensors.ultrasound.probe_occlusions.min_s", r.min_s);
            if r.max_s < r.min_s {
                c.push("sensors.ultrasound.probe_occlusions.max_s", r.max_s, format!("must be ≥ min_s = {}", r.min_s));
            }
            c.in_range("sensors.ultrasound.false_positive_probability", u.false_positive_probability, 0.0, 1.0);
        }
        if s.force.enabled {
            let f = &s.force;
            c.positive("sensors.force.rate_hz", f.rate_hz);
            c.clock("sensors.force.clock", &f.clock);
            c.latency("sensors.force.latency", &f.latency, run);
            c.non_negative("sensors.force.noise_n", f.noise_n);
            c.non_negative("sensors.force.contact_threshold_n", f.contact_threshold_n);
        }
        for (k, p) in s.position.iter().enumerate() {
            let key = format!("sensors.position[{k}]");
            c.require(!p.name.is_empty(), &format!("{key}.name"), "\"\"", "must not be empty");
            if s.position[..k].iter().any(|q| q.name == p.name) {
                c.push(&format!("{key}.name"), format!("{:?}", p.name), "duplicate device name".into());
            }
            c.positive(&format!("{key}.rate_hz"), p.rate_hz);
            c.clock(&format!("{key}.clock"), &p.clock);
            c.latency(&format!("{key}.latency"), &p.latency, run);
            c.non_negative(&format!("{key}.noise_mm"), p.noise_mm);
        }
        for (k, a) in s.acoustic.iter().enumerate() {
            self.check_acoustic(c, k, a);
        }
    }

    fn check_acoustic(&self, c: &mut Checker, k: usize, a: &AcousticConfig) {
        let s = &self.sensors;
        let key = format!("sensors.acoustic[{k}]");
        c.require(!a.name.is_empty(), &format!("{key}.name"), "\"\"", "must not be empty");
        let device = a.device_name();
        if s.acoustic[..k].iter().any(|b| b.name == a.name || b.device_name() == device) {
            c.push(&format!("{key}.name"), format!("{:?}", a.name), format!("duplicate sensor or device name ({device})"));
        }
        // The name is the sensor id, i.e. its clock: it must not be another sensor's.
        let taken = ["optical", "em", "ultrasound", "force"].contains(&a.name.as_str()) || s.position.iter().any(|p| p.name == a.name);
        if taken {
            c.push(&format!("{key}.name"), format!("{:?}", a.name), "is another sensor's id (its clock): choose another name".into());
        }
        c.positive(&format!("{key}.rate_hz"), a.rate_hz);
        c.clock(&format!("{key}.clock"), &a.clock);
        c.latency(&format!("{key}.latency"), &a.latency, self.duration_s);
        if a.beacons_mm.is_empty() {
            c.push(&format!("{key}.beacons_mm"), "[]", "needs at least one beacon [x, y, z] (mm, Reference)".into());
        }
        for (b, p) in a.beacons_mm.iter().enumerate() {
            c.finite3(&format!("{key}.beacons_mm[{b}]"), p);
        }
        c.non_negative(&format!("{key}.beacon_registration_sd_mm"), a.beacon_registration_sd_mm);
        c.positive(&format!("{key}.range_noise_mm"), a.range_noise_mm);
        c.positive(&format!("{key}.speed_of_sound_m_s"), a.speed_of_sound_m_s);
        // Drawn within ±3σ: 1 + e stays ≥ 0.4.
        c.in_range(&format!("{key}.speed_of_sound_error"), a.speed_of_sound_error, 0.0, 0.2);
        c.in_range(&format!("{key}.multipath_probability"), a.multipath_probability, 0.0, 1.0);
        let m = a.multipath_extra_mm;
        let ok = m[0].is_finite() && m[1].is_finite() && m[0] > 0.0 && m[1] >= m[0];
        c.require(ok, &format!("{key}.multipath_extra_mm"), fmt2(&m), "must be [lo, hi] with 0 < lo ≤ hi (a late arrival is longer)");
        c.non_negative(&format!("{key}.blocked_per_minute"), a.blocked_per_minute);
        c.positive(&format!("{key}.blocked_min_s"), a.blocked_min_s);
        if !(a.blocked_max_s.is_finite() && a.blocked_max_s >= a.blocked_min_s) {
            c.push(&format!("{key}.blocked_max_s"), a.blocked_max_s, format!("must be ≥ blocked_min_s = {}", a.blocked_min_s));
        }
    }
}

fn fmt2(v: &[f64; 2]) -> String {
    format!("[{}, {}]", v[0], v[1])
}

fn fmt3(v: &[f64; 3]) -> String {
    format!("[{}, {}, {}]", v[0], v[1], v[2])
}

/// Collects the problems of a scenario.
#[derive(Default)]
struct Checker {
    problems: Vec<Problem>,
}

impl Checker {
    fn push(&mut self, key: &str, value: impl std::fmt::Display, problem: String) {
        self.problems.push(Problem { key: key.into(), value: value.to_string(), problem });
    }

    fn require(&mut self, ok: bool, key: &str, value: impl std::fmt::Display, problem: &str) {
        if !ok {
            self.push(key, value, problem.into());
        }
    }

    fn finite(&mut self, key: &str, v: f64) {
        self.require(v.is_finite(), key, v, "must be finite");
    }

    fn finite3(&mut self, key: &str, v: &[f64; 3]) {
        self.require(v.iter().all(|x| x.is_finite()), key, fmt3(v), "must be finite");
    }

    fn positive(&mut self, key: &str, v: f64) {
        self.require(v > 0.0 && v.is_finite(), key, v, "must be > 0");
    }

    fn non_negative(&mut self, key: &str, v: f64) {
        self.require(v >= 0.0 && v.is_finite(), key, v, "must be ≥ 0");
    }

    fn in_range(&mut self, key: &str, v: f64, lo: f64, hi: f64) {
        self.require(v >= lo && v <= hi, key, v, &format!("must be in [{lo}, {hi}]"));
    }

    /// A `[lo, hi]` range with `min ≤ lo ≤ hi`.
    fn range2(&mut self, key: &str, v: [f64; 2], min: f64) {
        let ok = v[0].is_finite() && v[1].is_finite() && v[0] >= min && v[1] >= v[0];
        self.require(ok, key, fmt2(&v), &format!("must be [lo, hi] with {min} ≤ lo ≤ hi"));
    }

    fn clock(&mut self, key: &str, clock: &ClockConfig) {
        self.finite(&format!("{key}.offset_ms"), clock.offset_ms);
        // Beyond 1000 ppm a clock is broken, not drifting.
        self.in_range(&format!("{key}.drift_ppm"), clock.drift_ppm, -1000.0, 1000.0);
        self.non_negative(&format!("{key}.jitter_ms"), clock.jitter_ms);
    }

    fn latency(&mut self, key: &str, l: &LatencyConfig, run_s: f64) {
        self.non_negative(&format!("{key}.mean_ms"), l.mean_ms);
        self.non_negative(&format!("{key}.sd_ms"), l.sd_ms);
        self.non_negative(&format!("{key}.min_ms"), l.min_ms);
        if l.max_ms < l.min_ms {
            self.push(&format!("{key}.max_ms"), l.max_ms, format!("must be ≥ min_ms = {}", l.min_ms));
        }
        if !(l.mean_ms >= l.min_ms && l.mean_ms <= l.max_ms) {
            self.push(&format!("{key}.mean_ms"), l.mean_ms, format!("must lie in [min_ms, max_ms] = [{}, {}]", l.min_ms, l.max_ms));
        }
        for (field, v) in [("mean_ms", l.mean_ms), ("max_ms", l.max_ms)] {
            if v * 1e-3 >= run_s {
                self.push(&format!("{key}.{field}"), v, format!("latency longer than the run (duration_s = {run_s})"));
            }
        }
    }

    fn finish(self) -> Result<(), SimError> {
        if self.problems.is_empty() {
            Ok(())
        } else {
            Err(SimError::Invalid(Problems(self.problems)))
        }
    }
}
