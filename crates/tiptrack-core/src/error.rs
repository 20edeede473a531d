//! Errors of the estimation core. Every variant says what was wrong and with which value.

use crate::Nanos;
use thiserror::Error;

/// A numerical failure inside a filter step. The filter's state is unchanged when one is returned.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum FilterError {
    #[error("innovation covariance S is not positive definite (smallest diagonal entry {min_diag:e})")]
    InnovationNotPositiveDefinite { min_diag: f64 },
    #[error("state covariance P is not positive definite")]
    CovarianceNotPositiveDefinite,
    #[error("{what} contains a non-finite value {value} at index {index}")]
    NonFinite { what: &'static str, index: usize, value: f64 },
    #[error("{what} contains a non-finite value {value} at row {row}, column {col}")]
    NonFiniteEntry { what: &'static str, row: usize, col: usize, value: f64 },
    #[error("{what} is not symmetric: |A - A'| max = {asym:e}")]
    NotSymmetric { what: &'static str, asym: f64 },
    #[error("{what} is not positive definite")]
    NotPositiveDefinite { what: &'static str },
    #[error("mode probabilities must be finite, non-negative and sum to 1 (sum = {sum})")]
    BadModeProbabilities { sum: f64 },
    #[error("transition-rate matrix: {0}")]
    BadTransitionRates(String),
    #[error("mode probabilities became non-finite ({what}: {values:?})")]
    NonFiniteModeProbabilities { what: &'static str, values: Vec<f64> },
    #[error("all mode likelihoods vanished (measurement is incompatible with every model)")]
    ModeLikelihoodsVanished,
    #[error("bad parameter {name} = {value}: {why}")]
    BadParameter { name: &'static str, value: f64, why: &'static str },
}

/// Why a local tracker refused a measurement. Always names the sensor; the tracker is untouched.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum TrackerError {
    #[error("sensor '{sensor}': measurement at t = {t_ns} ns is older than the last one at {last_ns} ns (tolerance {tolerance_ns} ns)")]
    TimeWentBackwards { sensor: String, t_ns: Nanos, last_ns: Nanos, tolerance_ns: Nanos },
    #[error("sensor '{sensor}': duplicate measurement at t = {t_ns} ns")]
    DuplicateTimestamp { sensor: String, t_ns: Nanos },
    #[error("sensor '{sensor}': measurement at t = {t_ns} ns gated: NIS {nis:.3} above the gate {threshold:.3}")]
    Gated { sensor: String, t_ns: Nanos, nis: f64, threshold: f64 },
    #[error("sensor '{sensor}': {source}")]
    Filter { sensor: String, source: FilterError },
    #[error("sensor '{sensor}': {what}")]
    Invalid { sensor: String, what: String },
}
