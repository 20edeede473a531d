//! What a real system knows about its sensors before it has seen any data: the vendors'
//! published accuracy, used as the default noise figures of each sensor kind. A configured
//! `noise_mm` / `orientation_noise_deg` replaces them (e.g. with a site's own measurement).
//!
//! Figures are 1σ per axis: a datasheet's 3-D RMS r over three axes is r/√3 per axis.
//! Sources (../shared/notes/sensor-parameters.md):
//! - optical, NDI Polaris Spectra / Vicra: 0.25 mm RMS volumetric (Vicra User Guide Rev 2, App. A);
//!   orientation: that noise over a ~40 mm marker-body radius, 0.25/√3/40 rad ≈ 0.2°;
//! - EM, NDI Aurora 6DOF sensor: 0.48 mm RMS, 0.30° RMS; 5DOF sensor: 0.70 mm RMS, 0.20° RMS
//!   (NDI Aurora specification);
//! - tracked ultrasound tip detection: 0.5–2 mm in-plane (2024 needle-detection review), taken as
//!   1.0 mm; across the beam, a ~3.5 mm slab (σ = 3.5/√12 ≈ 1.0 mm); image-to-probe calibration
//!   ~1 mm (N-wire, Cogent Eng. 2019: 1.14 mm accuracy);
//! - a generic position sensor: 0.5 mm;
//! - acoustic time of flight, per range: 0.5 mm (hydrophone tip tracking reaches 0.11–0.20 mm,
//!   Liang 2025; 1.3 mm at an array's edge: 0.5 covers a transducer not at its best); the speed of
//!   sound in tissue within ±2 % of 1540 m/s for soft tissue (liver 1540, muscle 1562–1599; fat
//!   1462 is −5 %: MDPI Bioeng 2025), taken as σ_k = 0.02; a beacon's registration 0.3 mm per axis
//!   (paired-point FRE 0.15–0.25 mm, Yaniv 2015).

use serde::{Deserialize, Serialize};

/// The kinds of sensor the estimator takes (`kind` in a `[[sensors]]` table).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SensorKind {
    /// A tool pose from an optical tracker (the tip through `tip_offset_mm`).
    Optical,
    /// A coil pose from an EM tracker.
    Em,
    /// Tip detections in a tracked ultrasound image: (x, y) in the `Image` frame, through the
    /// probe pose (`probe_device`) and `image_to_probe`.
    Us,
    /// A position of the tip itself (any point sensor).
    Position,
    Force,
    /// A tracked patient reference (`ReferenceToOpticalTracker`): the output is relative to it;
    /// the sensors of its tracker (and any with `follows_reference`) are mapped through it
    /// (reference.rs).
    Reference,
    /// Ranges from the tip's transducer to fixed beacons (times of flight at a nominal speed of
    /// sound): one SENSOR message per epoch, a value per beacon (range_tracker.rs).
    Acoustic,
}

/// Acoustic: σ of the speed-of-sound scale k before any data, and of a beacon's position, mm.
pub const SPEED_OF_SOUND_SD: f64 = 0.02;
pub const BEACON_SD_MM: f64 = 0.3;
/// Acoustic: a range beyond this is absurd (an operating room's receivers are within a metre).
pub const MAX_RANGE_MM: f64 = 2000.0;

const SQRT3: f64 = 1.732_050_807_568_877_2;

/// Position noise, mm, 1σ per axis.
pub fn noise_mm(kind: SensorKind, dof: u8) -> f64 {
    match kind {
        // A reference marker is an optical tool (of an EM tracker's, the EM figure is configured).
        SensorKind::Optical | SensorKind::Reference => 0.25 / SQRT3,
        SensorKind::Em if dof == 5 => 0.70 / SQRT3,
        SensorKind::Em => 0.48 / SQRT3,
        SensorKind::Us => 1.0,
        SensorKind::Position => 0.5,
        SensorKind::Acoustic => 0.5,
        SensorKind::Force => 0.0,
    }
}

/// The marker-body radius the optical orientation figure is for (RMS distance of the markers from
/// their centroid, mm): a tool of radius r turns by that figure × MARKER_RADIUS_MM / r
/// ([`optical_orientation_noise_deg`]).
pub const MARKER_RADIUS_MM: f64 = 40.0;

/// Orientation noise of an optical tool whose markers sit `marker_radius_mm` (RMS) from their
/// centroid, degrees, 1σ per axis: the same marker noise turns a smaller body more.
pub fn optical_orientation_noise_deg(marker_radius_mm: f64) -> f64 {
    orientation_noise_deg(SensorKind::Optical, 6) * MARKER_RADIUS_MM / marker_radius_mm
}

/// Orientation noise of the tool, degrees, 1σ per axis.
pub fn orientation_noise_deg(kind: SensorKind, dof: u8) -> f64 {
    match kind {
        SensorKind::Optical | SensorKind::Reference => 0.2,
        SensorKind::Em if dof == 5 => 0.20,
        SensorKind::Em => 0.30,
        SensorKind::Us => 0.2, // the probe's optical marker
        SensorKind::Position | SensorKind::Force | SensorKind::Acoustic => 0.0,
    }
}

/// EM in an operating room, until the distortion is estimated: static OR distortion is 1–3 mm
/// RMS (Nakamoto 2008, Feuerstein 2009; sensor-parameters.md), taken as 1.7 mm RMS, 1.0 mm per
/// axis. It is a bias, not noise: carried as noise it keeps a fused track from trusting the
/// clean-field figure in a distorted field.
pub const EM_DISTORTION_SD_MM: f64 = 1.0;

/// Tracked ultrasound: σ across the beam (elevation), mm, and of the image-to-probe
/// calibration, mm.
pub const US_ELEVATION_SD_MM: f64 = 1.0;
pub const US_CALIBRATION_SD_MM: f64 = 1.0;
