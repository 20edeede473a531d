//! tiptrack real-time service: between PlusServer and 3D Slicer.
//!
//! - [`client`]: connects to OpenIGTLink servers (PlusServer), sends the v2 hello, reconnects.
//! - [`engine`]: the deterministic core: device → sensor mapping, status metadata, counts,
//!   the [`Pipeline`] seam.
//! - [`pipeline`]: the seam; the pipeline is tiptrack_estimator::Estimator, the one estimator
//!   (`tiptrack replay` and `montecarlo` run it too), with the configured `method`.
//! - [`server`]: serves the fused tip to any number of clients with per-client bounded queues.
//! - [`record`] / [`replay`]: crash-safe recording and bit-exact replay.
//! - [`standin`]: serves a simulated recording like PlusServer would.
//! - [`service`]: the live loop tying them together ([`spawn`]).
//! - [`bench`]: latency and throughput over loopback (`tiptrack bench --case igtl_latency`).

pub mod bench;
pub mod client;
pub mod clock;
pub mod config;
pub mod engine;
pub mod error;
pub mod framing;
pub mod log;
pub mod output;
pub mod pipeline;
pub mod record;
pub mod replay;
pub mod replay_recording;
pub mod server;
pub mod service;
pub mod soak;
pub mod standin;

pub use config::{ClockMode, OutputMode, OverflowPolicy, SensorClock, SensorConfig, SensorKind, ServiceConfig};
pub use engine::{Engine, SensorReport};
pub use error::ServiceError;
pub use pipeline::{by_name, configured, CenterRejections, ClockStatus, FusedTip, Mat4, Pipeline, Sample, SensorStatus, FUSED_NAME, INTERIM_NAME, TIPTRACK_NAME};
pub use tiptrack_estimator::{Estimator, EstimatorConfig, Method};
pub use replay::{replay_file, replay_with, ReplayResult};
pub use replay_recording::{replay_recording, REPLAY_EPOCH_NS};
pub use service::{spawn, ServeOptions, ServeSummary, ServiceHandle};
pub use standin::{
    config_for_recording, simulate_scenario, spawn_standin, with_true_clocks, StandInHandle, StandInOptions, StandInSummary,
};
