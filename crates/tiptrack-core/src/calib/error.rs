//! Why a calibration failed. Degenerate-motion variants say which motion is missing and how much
//! is needed, so the message can be shown to the person holding the tool.

use thiserror::Error;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum CalibError {
    #[error("{what}: need at least {need} {items}, got {got}")]
    TooFew { what: &'static str, items: &'static str, need: usize, got: usize },

    #[error("{what}: {a} has {n_a} entries but {b} has {n_b}")]
    LengthMismatch { what: &'static str, a: &'static str, n_a: usize, b: &'static str, n_b: usize },

    #[error("{what}: {input}[{index}] is not finite")]
    NonFinite { what: &'static str, input: &'static str, index: usize },

    #[error("{what}: {input}[{index}] is not a rigid transform (rotation part off SO(3) by {err:.1e})")]
    NotRigid { what: &'static str, input: &'static str, index: usize, err: f64 },

    #[error("bad parameter {name} = {value}: {why}")]
    BadParameter { name: &'static str, value: f64, why: &'static str },

    #[error("pivot: rotation spread {spread_deg:.1}° is too small, need ≥ {need_deg:.0}°")]
    PivotTooLittleRotation { spread_deg: f64, need_deg: f64 },

    #[error(
        "pivot: rotation about one axis only (spread about a second axis {second_deg:.1}°), \
         need ≥ {need_deg:.0}° about a second, non-parallel axis"
    )]
    PivotSingleAxis { second_deg: f64, need_deg: f64 },

    #[error(
        "pivot RANSAC: best consensus {inliers} of {n} poses within {threshold_mm} mm, \
         need ≥ {need} (raise the threshold or record a cleaner pivot)"
    )]
    RansacNoConsensus { inliers: usize, n: usize, need: usize, threshold_mm: f64 },

    #[error(
        "register: fiducials are collinear (RMS distance from their best-fit line {off_line_mm:.2e} mm), \
         need ≥ {need_mm:.2e} mm off the line"
    )]
    CollinearPoints { off_line_mm: f64, need_mm: f64 },

    #[error(
        "hand-eye: pure translation, rotation between pose pairs ≤ {max_deg:.1}°, \
         need ≥ {need_deg:.0}° about two non-parallel axes"
    )]
    HandEyePureTranslation { max_deg: f64, need_deg: f64 },

    #[error(
        "hand-eye: rotation about one axis only (≤ {second_deg:.1}° about any second axis), \
         need ≥ {need_deg:.0}° about two non-parallel axes"
    )]
    HandEyeSingleAxis { second_deg: f64, need_deg: f64 },

    #[error("{what}: did not converge in {iterations} iterations (last step {last_step:.2e})")]
    NoConvergence { what: &'static str, iterations: usize, last_step: f64 },

    #[error("{what}: time stamps must increase, {input}[{index}] does not")]
    TimeNotIncreasing { what: &'static str, input: &'static str, index: usize },

    #[error("temporal: no motion in the {stream} stream, speed std {std:.2} {unit}, need ≥ {need:.1} {unit}")]
    TemporalNoMotion { stream: &'static str, std: f64, need: f64, unit: &'static str },

    #[error(
        "temporal: the streams overlap for {overlap_s:.2} s at some lag, need ≥ {need_s:.2} s \
         (record longer or narrow the lag range)"
    )]
    TemporalShortOverlap { overlap_s: f64, need_s: f64 },

    #[error(
        "temporal: best correlation at the edge of the lag range ({lag_s:+.3} s of ±{max_lag_s:.3} s), \
         widen the lag range"
    )]
    TemporalPeakAtEdge { lag_s: f64, max_lag_s: f64 },

    #[error(
        "temporal: speeds do not correlate (peak correlation {peak:.2}, need ≥ {need:.2}); \
         move the tool in both streams' view, with speed changes"
    )]
    TemporalNoCorrelation { peak: f64, need: f64 },
}
