//! Online clock offset and drift of every sensor against the reference sensor's clock, found
//! live from the motion itself (no calibration step; fusion-math.md §7, "online alternative").
//!
//! - `reference`: the reference sensor's recent samples; position and velocity at any past time.
//! - `offset_filter`: one sensor's EKF on [offset, drift] with its spatial bias as nuisance.
//! - `bank`: a Gaussian sum of those over the wide offset prior, collapsed once unimodal.
//! - `estimator`: all sensors, fed sample by sample in arrival order.
//! - `live`: a pipeline's samples placed on the reference clock by the estimate as it stands.
//!
//! In a pipeline (the optical tracker is the reference clock), every message in arrival order:
//! ```
//! use tiptrack_core::clock_estimation::{ClockEstimator, ClockEstimatorConfig};
//! use tiptrack_core::{Matrix, Vector};
//!
//! let em_r = Matrix::<3, 3>::identity() * 0.15f64.powi(2);
//! let optical_r = Matrix::<3, 3>::identity() * 0.07f64.powi(2);
//! let mut clocks = ClockEstimator::new(ClockEstimatorConfig::new(&["em"], em_r, optical_r)).unwrap();
//!
//! clocks.push_reference(1_000_000_000, &Vector::<3>::new(0.0, 0.0, 0.0)).unwrap(); // optical
//! clocks.update(0, 1_080_000_000, &Vector::<3>::new(0.1, 0.0, 0.0), None).unwrap(); // EM, its own clock
//!
//! let est = clocks.estimate(0).unwrap();
//! if est.converged {
//!     // Put EM time stamps on the reference clock before its local tracker sees them.
//!     let _t_ref = est.clock.to_reference(1_080_000_000);
//! }
//! ```

pub mod bank;
pub mod error;
pub mod estimator;
pub mod live;
pub mod offset_filter;
pub mod reference;

pub use bank::OffsetBank;
pub use error::ClockError;
pub use estimator::{timing_covariance, ClockEstimate, ClockEstimator, ClockEstimatorConfig, MappedTime};
pub use live::{LiveClocks, LiveRole, LiveSensor};
pub use offset_filter::{Counts, OffsetFilter, OffsetFilterConfig, Outcome};
pub use reference::{ReferenceConfig, ReferenceHistory, ReferenceState};

/// Finite, symmetric (relative 1e-9) and positive definite.
pub(crate) fn is_covariance(r: &crate::Matrix<3, 3>) -> bool {
    r.iter().all(|v| v.is_finite()) && (r - r.transpose()).abs().max() <= 1e-9 * r.abs().max() && r.cholesky().is_some()
}
