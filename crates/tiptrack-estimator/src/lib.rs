//! tiptrack-estimator: the one place where sensors become a fused tip.
//!
//! A sensor configuration (exactly what `tiptrack.toml` says: kind, device, tool calibration,
//! registration, noise figures, clock) and time-ordered samples with their arrival times in;
//! the fused tip at any output time and each sensor's status out; deterministic. The service
//! (`tiptrack serve`) is transport around it; the evaluation (`tiptrack replay`, `montecarlo`)
//! is recording → estimator → metrics. This crate cannot see a simulator's truth: it does not
//! depend on the simulator, and a recording reaches it only as samples and a configuration.
//!
//! - [`config`]: the configuration and its checks (errors name the key);
//! - [`datasheet`]: the default noise figures of each sensor kind, with their sources;
//! - [`method`]: the methods, named configurations of the one estimator;
//! - [`estimator`]: sample → measurement → clock → local tracker → fusion → output;
//! - `geometry`, `probe`, `clocks`: the steps of that path;
//! - `em_correction`: methods `patent` and `tiptrack` (the EM tip corrected by its shaft coils);
//! - [`disagreement`]: the sensors' tips compared pairwise, an alarm when they part;
//! - [`reference`]: a tracked patient reference, the output frame moving with it;
//! - `deflection`: method `tiptrack`'s bend of the flexible segment as state (IMM straight / bending).
//!
//! A new method goes into [`method::Method`] (its name and what it needs) and into
//! `Estimator::output_as` (what its output is made of); state it needs is built in
//! `Estimator::for_methods` and fed in `Estimator::on_sample`.

pub mod acoustic;
mod clocks;
mod deflection;
pub mod disagreement;
pub mod config;
pub mod datasheet;
mod em_correction;
pub mod error;
pub mod estimator;
mod geometry;
pub mod noise_jitter;
pub mod method;
pub mod motion_noise;
pub mod orientation;
mod probe;
pub mod reference;
pub mod sample;
#[cfg(test)]
mod test_normal;

pub use acoustic::AcousticStatus;
pub use clocks::{ClockSamples, ClockStatus, ClockStream};
pub use config::{tracker_frame, wire_device_name, ClockMode, RangeUpdateKind, ReferenceLost, EstimatorConfig, FlexibleSegment, Mat4, SensorClock, SensorConfig, SensorKind, ShaftCoil, IDENTITY, MAX_SENSOR_NAME};
pub use deflection::DeflectionStatus;
pub use disagreement::DisagreementStatus;
pub use em_correction::{EmCorrectionStatus, GateCounts};
pub use error::EstimatorError;
pub use estimator::Estimator;
pub use method::Method;
pub use reference::ReferenceStatus;
pub use sample::{CenterRejections, CenterSequence, FusedTip, Measurement, Sample, SensorStatus, TrackerCounts};
