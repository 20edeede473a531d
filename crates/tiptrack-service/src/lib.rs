//! tiptrack real-time service: between PlusServer and 3D Slicer.
//!
//! - [`client`]: connects to OpenIGTLink servers (PlusServer), sends the v2 hello, reconnects.
//! - [`engine`]: the deterministic core: device → sensor mapping, status metadata, counts,
//!   the [`Pipeline`] seam.
//! - [`pipeline`]: the seam and the interim pipeline (latest local track, kept for comparison).
//! - [`fused_pipeline`]: the default pipeline: local trackers + the fusion center (exact
//!   cross-covariances).
//! - [`sensor_clocks`]: every sample on the reference clock, by a configured offset or the
//!   clock found online against the reference sensor.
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
pub mod fused_pipeline;
pub mod log;
pub mod output;
pub mod pipeline;
pub mod record;
pub mod replay;
pub mod replay_recording;
pub mod server;
pub mod sensor_clocks;
pub mod service;
pub mod standin;

pub use config::{ClockMode, OutputMode, OverflowPolicy, SensorClock, SensorConfig, SensorKind, ServiceConfig};
pub use engine::{Engine, SensorReport};
pub use error::ServiceError;
pub use fused_pipeline::{FusedPipeline, FUSED_NAME};
pub use pipeline::{by_name, CenterRejections, FusedTip, InterimPipeline, Mat4, Pipeline, Sample, SensorStatus, INTERIM_NAME};
pub use sensor_clocks::ClockStatus;
pub use replay::{replay_file, replay_with, ReplayResult};
pub use replay_recording::{replay_recording, REPLAY_EPOCH_NS};
pub use service::{spawn, ServeOptions, ServeSummary, ServiceHandle};
pub use standin::{
    config_for_recording, simulate_scenario, spawn_standin, with_true_clocks, StandInHandle, StandInOptions, StandInSummary,
};
