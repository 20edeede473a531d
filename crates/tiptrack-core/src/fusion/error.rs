//! Errors and rejections of the fusion layer. Every variant carries the values that made it.

use crate::{FilterError, Nanos};
use thiserror::Error;

/// Why an arriving local track (or raw measurement) was not used. The fusion center counts each
/// reason (see [`Rejections`]) and goes on with the rest; nothing it holds is changed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum Rejection {
    #[error("unknown sensor {sensor} (the center has {sensors} sensors)")]
    UnknownSensor { sensor: usize, sensors: usize },
    #[error("sensor {sensor}: {source}")]
    BadInput { sensor: usize, source: FilterError },
    #[error("sensor {sensor}: track at t = {t_ns} ns arrived at {arrival_ns} ns, more than {tolerance_ns} ns before it was made")]
    FromTheFuture { sensor: usize, t_ns: Nanos, arrival_ns: Nanos, tolerance_ns: Nanos },
    #[error("sensor {sensor}: duplicate at t = {t_ns} ns")]
    Duplicate { sensor: usize, t_ns: Nanos },
    #[error("sensor {sensor}: t = {t_ns} ns is older than this sensor's last accepted {last_ns} ns (one sensor's stream must arrive in order)")]
    OutOfOrderWithinSensor { sensor: usize, t_ns: Nanos, last_ns: Nanos },
    #[error("sensor {sensor}: t = {t_ns} ns is {age_ns} ns old on arrival, beyond the reorder window of {window_ns} ns")]
    TooLate { sensor: usize, t_ns: Nanos, age_ns: Nanos, window_ns: Nanos },
    #[error("sensor {sensor}: update at t = {t_ns} ns, but the sensor's initialising track has not been seen (cross-covariance unknown)")]
    NotInitialised { sensor: usize, t_ns: Nanos },
}

/// How many inputs were refused, per reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Rejections {
    pub unknown_sensor: u64,
    pub bad_input: u64,
    pub from_the_future: u64,
    pub duplicate: u64,
    pub out_of_order_within_sensor: u64,
    pub too_late: u64,
    pub not_initialised: u64,
}

impl Rejections {
    pub fn count(&mut self, r: &Rejection) {
        let c = match r {
            Rejection::UnknownSensor { .. } => &mut self.unknown_sensor,
            Rejection::BadInput { .. } => &mut self.bad_input,
            Rejection::FromTheFuture { .. } => &mut self.from_the_future,
            Rejection::Duplicate { .. } => &mut self.duplicate,
            Rejection::OutOfOrderWithinSensor { .. } => &mut self.out_of_order_within_sensor,
            Rejection::TooLate { .. } => &mut self.too_late,
            Rejection::NotInitialised { .. } => &mut self.not_initialised,
        };
        *c += 1;
    }

    pub fn total(&self) -> u64 {
        self.unknown_sensor
            + self.bad_input
            + self.from_the_future
            + self.duplicate
            + self.out_of_order_within_sensor
            + self.too_late
            + self.not_initialised
    }
}

/// A fusion that could not be computed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum FusionError {
    #[error("no track has arrived by t = {t_ns} ns")]
    NoTracks { t_ns: Nanos },
    #[error("fusion time {t_ns} ns is before {oldest_ns} ns, the oldest time still held (reorder window)")]
    TooOld { t_ns: Nanos, oldest_ns: Nanos },
    #[error("{what}: dimension mismatch, expected {expected}, got {got}")]
    DimensionMismatch { what: &'static str, expected: usize, got: usize },
    #[error("{what} is not positive definite")]
    NotPositiveDefinite { what: &'static str },
    #[error("bad parameter {name} = {value}: {why}")]
    BadParameter { name: &'static str, value: f64, why: &'static str },
}
