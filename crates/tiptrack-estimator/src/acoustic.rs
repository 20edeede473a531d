//! An acoustic sensor: its beacons in Reference, its range-only local tracker
//! (tiptrack_core::range_tracker) and what it tells the status.

use nalgebra::{Matrix3, Vector3};
use serde::Serialize;
use tiptrack_core::models::MotionModel;
use tiptrack_core::range_tracker::{RangeTracker, RangeTrackerConfig, RangeUpdate};
use tiptrack_core::TrackerError;

use crate::config::{RangeUpdateKind, SensorConfig, INIT_VELOCITY_VAR};
use crate::datasheet;

/// What the status says of an acoustic sensor (the `acoustic` object of its entry).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AcousticStatus {
    /// The speed-of-sound scale found (reported range / true distance) and its σ.
    pub scale: Option<f64>,
    pub scale_sd: Option<f64>,
    /// Ranges not used, by reason: no answer (NaN), absurd (≤ 0, not finite, too long), outside
    /// the gate (multipath, an echo).
    pub missing: u64,
    pub absurd: u64,
    pub outliers: u64,
    /// Epochs used with fewer than 3 ranges: the position was not observed in every direction.
    pub underdetermined: u64,
    /// Epochs that could not start the track (fewer than 4 usable ranges that fit).
    pub not_started: u64,
    pub restarts: u64,
}

/// The sensor's beacons in Reference (its `beacons_mm` through `to_reference`).
pub(crate) fn beacons_in_reference(s: &SensorConfig) -> Vec<Vector3<f64>> {
    let m = &s.to_reference;
    s.beacons_mm
        .iter()
        .map(|b| {
            let r = Matrix3::from_fn(|i, j| m[i][j]);
            r * Vector3::from(*b) + Vector3::new(m[0][3], m[1][3], m[2][3])
        })
        .collect()
}

/// The local tracker of acoustic sensor `s` over the shared motion `model`.
pub(crate) fn tracker(s: &SensorConfig, gate_probability: Option<f64>, reinit_after: u32, model: Box<dyn MotionModel<6>>) -> Result<RangeTracker, TrackerError> {
    let config = RangeTrackerConfig {
        sensor: s.name.clone(),
        beacons: beacons_in_reference(s),
        range_sd_mm: s.noise(),
        scale_sd: s.speed_of_sound_sd.unwrap_or(datasheet::SPEED_OF_SOUND_SD),
        // The path's tissues change as the tip moves: k may wander 1e-4 over a second.
        scale_walk: 1e-4,
        max_range_mm: s.max_range_mm.unwrap_or(datasheet::MAX_RANGE_MM),
        gate_probability,
        reinit_after,
        restart_after_ns: Some(s.stale_timeout_ns()),
        init_velocity_var: INIT_VELOCITY_VAR,
        update: match s.range_update {
            Some(RangeUpdateKind::Ekf) => RangeUpdate::Extended,
            _ => RangeUpdate::Unscented,
        },
    };
    RangeTracker::new(config, model)
}

pub(crate) fn status(t: &RangeTracker) -> AcousticStatus {
    let r = t.rejections();
    let scale = t.scale();
    AcousticStatus {
        scale: scale.map(|s| s.0),
        scale_sd: scale.map(|s| s.1),
        missing: r.missing,
        absurd: r.absurd,
        outliers: r.outliers,
        underdetermined: r.underdetermined,
        not_started: r.not_started,
        restarts: r.reinitialised,
    }
}
