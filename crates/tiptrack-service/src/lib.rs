//! tiptrack real-time service: between PlusServer and 3D Slicer.
//!
//! - [`client`]: connects to OpenIGTLink servers (PlusServer), sends the v2 hello, reconnects.
//! - [`engine`]: the deterministic core: device → sensor mapping, status metadata, counts,
//!   the [`Pipeline`] seam.
//! - [`pipeline`]: the seam and the interim pipeline (latest local track; to be replaced by the
//!   fusion center).
//! - [`server`]: serves the fused tip to any number of clients with per-client bounded queues.
//! - [`record`] / [`replay`]: crash-safe recording and bit-exact replay.
//! - [`standin`]: serves a simulated recording like PlusServer would.
//! - [`service`]: the live loop tying them together ([`spawn`]).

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
pub mod server;
pub mod service;
pub mod standin;

pub use config::{OverflowPolicy, SensorConfig, SensorKind, ServiceConfig};
pub use engine::{Engine, SensorReport};
pub use error::ServiceError;
pub use pipeline::{FusedTip, InterimPipeline, Mat4, Pipeline, Sample, SensorStatus};
pub use replay::{replay_file, ReplayResult};
pub use service::{spawn, ServeOptions, ServeSummary, ServiceHandle};
pub use standin::{
    config_for_recording, simulate_scenario, spawn_standin, StandInHandle, StandInOptions, StandInSummary,
};
