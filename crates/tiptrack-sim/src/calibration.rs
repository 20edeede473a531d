//! Calibrations as measured: every session draws its registration and tool-calibration errors.
//!
//! The world moves with the true transforms; the recording's header gives the estimator the
//! measured ones (true value moved by the error), the truth side keeps the true ones
//! (`events.true_frames`). Each frame draws from its own stream, so adding a frame does not
//! reshuffle the others. Orders (issue 11; sensor notes Table C): EM↔optical registration
//! 0.5–1 mm, hand-eye 0.5 mm / 0.3° (Thompson 2016), pivot 0.2–0.5 mm (Yaniv 2015).

use crate::frame::{rotation_vector, Pose};
use crate::recording::FrameSd;
use crate::rng::Rng;
use crate::scenario::CalibrationConfig;

/// 3-D RMS of the translation error (mm) and of the rotation angle (deg) of a frame by name.
pub fn error_size(cfg: &CalibrationConfig, name: &str) -> (f64, f64) {
    match name {
        "EmTrackerToReference" => (cfg.registration_mm, cfg.registration_deg),
        "EM0ToStylus" | "EM1ToStylus" | "EM2ToStylus" => (cfg.hand_eye_mm, cfg.hand_eye_deg),
        // A pivot calibration finds a point: no rotation to get wrong.
        "TipToStylus" | "ShaftToStylus" | "RigidEndToStylus" => (cfg.pivot_mm, 0.0),
        _ => (0.0, 0.0),
    }
}

/// What the calibration of the frame `name` states of itself: σ per axis (the 3-D RMS over √3),
/// as a calibration procedure reports its uncertainty. `None` for a frame taken as exact.
pub fn stated_sd(cfg: &CalibrationConfig, name: &str) -> Option<FrameSd> {
    let (mm, deg) = error_size(cfg, name);
    let per_axis = 1.0 / 3f64.sqrt();
    (mm > 0.0 || deg > 0.0).then(|| FrameSd { translation_mm: mm * per_axis, rotation_deg: deg * per_axis })
}

/// The measured value of the frame `name` whose true value is `truth`: translation + N(0, σ²/3)
/// per axis, rotation turned by a rotation vector N(0, σ_θ²/3) per axis (3-D RMS σ, σ_θ).
pub fn measured(cfg: &CalibrationConfig, name: &str, truth: &Pose, seed: u64) -> Pose {
    let (mm, deg) = error_size(cfg, name);
    if mm == 0.0 && deg == 0.0 {
        return *truth;
    }
    let mut rng = Rng::stream(seed, &format!("calibration.{name}"));
    let per_axis = 1.0 / 3f64.sqrt();
    let dt = rng.normal3(mm * per_axis);
    let dr = rotation_vector(&rng.normal3(deg.to_radians() * per_axis));
    Pose::new(dr * truth.r, truth.t + dt)
}
