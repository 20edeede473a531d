//! tiptrack estimation core.
//!
//! Everything here is pure computation: no sockets, no files, no clocks read. Time is integer
//! nanoseconds (`Nanos`); lengths are millimetres; matrices are fixed-size nalgebra types so
//! that the compiler checks every state and measurement dimension.

pub mod calib;
pub mod clock_estimation;
pub mod em_distortion;
pub mod error;
pub mod filters;
pub mod fusion;
pub mod local_tracker;
pub mod models;
pub mod orientation_tracker;
pub mod range_tracker;
pub mod stats;
pub mod time;
#[cfg(test)]
mod test_gauss;

pub use error::{FilterError, TrackerError};
pub use time::{Clock, Nanos};

/// Fixed-size column vector.
pub type Vector<const N: usize> = nalgebra::SVector<f64, N>;
/// Fixed-size matrix with `R` rows and `C` columns.
pub type Matrix<const R: usize, const C: usize> = nalgebra::SMatrix<f64, R, C>;
