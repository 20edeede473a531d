//! Errors of the evaluation: each names what was asked for and what there is instead.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum EvalError {
    #[error("unknown method {name:?}; known: {known}")]
    UnknownMethod { name: String, known: String },
    #[error("method {method} needs device {device}, which the recording does not have (devices: {have})")]
    MissingDevice { method: String, device: String, have: String },
    #[error("method {method} needs frame {frame} in the recording header (frames: {have})")]
    MissingFrame { method: String, frame: String, have: String },
    #[error("method {method}: the recording has no tip sensor (optical, EM2, ultrasound or a position sensor); devices: {have}")]
    NoTipSensor { method: String, have: String },
    #[error("the recording has no ground truth, so it cannot be evaluated")]
    NoTruth,
    #[error("bad option {name} = {value}: {why}")]
    BadOption { name: &'static str, value: String, why: &'static str },
    #[error("fused track line {line}: {message}")]
    TrackFile { line: usize, message: String },
    #[error(transparent)]
    Estimator(#[from] tiptrack_estimator::EstimatorError),
    #[error(transparent)]
    Sim(#[from] tiptrack_sim::SimError),
    #[error(transparent)]
    Fusion(#[from] tiptrack_core::fusion::FusionError),
    #[error(transparent)]
    Tracker(#[from] tiptrack_core::TrackerError),
    #[error("{0}")]
    Io(#[from] std::io::Error),
}
