//! The estimator's errors: a configuration that is impossible or contradicts itself, naming the
//! key. Bad samples are not errors: they are counted per sensor and reason (status.rs).

use thiserror::Error;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum EstimatorError {
    /// A configuration value is missing, impossible or inconsistent; `field` names it
    /// (`sensors[1].clock_offset_ms`, `method`, …).
    #[error("configuration: {field}: {message}")]
    Config { field: String, message: String },
}

impl EstimatorError {
    pub(crate) fn config(field: impl Into<String>, message: impl Into<String>) -> Self {
        EstimatorError::Config { field: field.into(), message: message.into() }
    }
}
