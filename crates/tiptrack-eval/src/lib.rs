//! tiptrack-eval: runs every method over a recording and measures it against the ground truth.
//!
//! - `view`: a recording split into what the estimator may see (a configuration with datasheet
//!   noise figures and the calibrations as measured; the samples as the wire delivers them) and
//!   the truth, which stays here.
//! - `methods`: recording → tiptrack_estimator::Estimator (the code `tiptrack serve` runs) → a
//!   tip track per method (`em_raw`, `optical_rigid`, `fused`, `fused_independent`, `fused_ci`,
//!   `centralized`), causal, at a fixed output rate.
//! - `track`: the fused-track file (JSON Lines).
//! - `metrics`: tip error, NEES/ANEES with χ² bands, NIS, and the PCRLB of the linear case.
//! - `clock_scores`: the clocks found online against the true ones (error, NEES).
//! - `montecarlo`: N seeds on K threads, results independent of K.
//!
//! ```
//! use tiptrack_eval::{methods, metrics, MethodName, Options};
//! let mut sc = tiptrack_sim::Scenario::builtin("async-linear").unwrap();
//! sc.duration_s = 3.0;
//! let rec = tiptrack_sim::simulate(&sc, 1);
//! let tracks = methods::run(&rec, &[MethodName::Fused], &Options::default()).unwrap();
//! let s = metrics::Scored::new(&tracks[0], &rec.truth, metrics::WARMUP_NS).summary();
//! assert!(s.rmse_mm < 1.0);
//! ```

pub mod alarms;
pub mod clock_scores;
pub mod error;
pub mod methods;
pub mod metrics;
pub mod montecarlo;
pub mod track;
pub mod view;

pub use error::EvalError;
pub use methods::{ClockSource, MethodName, Options, TipMeasurement, TipSensors};
pub use track::{FoundClock, TipTrack};
