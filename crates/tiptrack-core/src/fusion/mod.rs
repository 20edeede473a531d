//! Track fusion center (the patent's Eq. 5), exact cross-covariances, late data, fallbacks
//! (covariance intersection, naive independent fusion) and the centralized reference.
//!
//! - `weights`: BLUE / generalized Millman gains and the patent's M_ij, N_i, M_n form.
//! - `blue`: the BLUE solver the center runs (reference-difference form, block Cholesky).
//! - `joint`: joint error covariance of the local tracks over the arrived update times.
//! - `blocks`: N×N Cholesky, triangular solves and products for `blue` and `joint`.
//! - `reorder`: reorder buffer, buffer-and-replay of late data, late-data counters.
//! - `center`: the fusion center (arrivals in, fused tracks at requested times out).
//! - `ci`: covariance intersection and naive independent fusion.
//! - `centralized`: one filter over all raw measurements (the optimum to compare with).
//! - `replay`: events through trackers + center + centralized, for benchmarks and Monte Carlo.

mod blocks;
mod blue;
pub mod center;
pub mod centralized;
pub mod ci;
pub mod error;
pub mod joint;
pub mod reorder;
pub mod replay;
pub mod weights;

pub use center::{Accepted, FusedTrack, FusionCenter, FusionCenterConfig, Method, SensorStatus, RESYNC_TOLERANCE};
pub use centralized::{CentralizedConfig, CentralizedFilter, RangeEpoch};
pub use ci::{covariance_intersection, independent, CiCriterion, CiFused};
pub use error::{FusionError, Rejection, Rejections};
pub use joint::JointCovariance;
pub use reorder::{ReorderBuffer, ReorderStats};
pub use replay::{run_events, FusionSchedule, Pipeline, SensorEvent};
pub use weights::{blue, BlockCov, BlueSolver, PatentTerms, REGULARISATION};
