//! Errors of the clock estimator. Each names the sensor and the value; the estimator is unchanged.

use crate::Nanos;
use thiserror::Error;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum ClockError {
    #[error("clock estimator: no sensor number {index} (there are {count})")]
    UnknownSensor { index: usize, count: usize },
    #[error("clock estimator, sensor '{sensor}': {what} contains a non-finite value")]
    NonFinite { sensor: String, what: &'static str },
    #[error("clock estimator, sensor '{sensor}': measurement covariance R is not symmetric positive definite")]
    BadCovariance { sensor: String },
    #[error("clock estimator, sensor '{sensor}': time {t_ns} ns is not after the previous {last_ns} ns")]
    TimeNotIncreasing { sensor: String, t_ns: Nanos, last_ns: Nanos },
    #[error("clock estimator: bad parameter {name} = {value}: {why}")]
    BadParameter { name: &'static str, value: f64, why: &'static str },
}
