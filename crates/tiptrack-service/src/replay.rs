//! Replay: feed a recording through a fresh engine in recorded order. Live outputs are a
//! deterministic function of that order (frames with their arrival times, connection events,
//! tick times), so replay reproduces them bit for bit.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::config::ServiceConfig;
use crate::engine::{Engine, SensorReport};
use crate::error::ServiceError;
use crate::pipeline::{by_name, FusedTip, Pipeline};
use crate::record::{read_recording, Record, TornTail};

#[derive(Debug, Clone)]
pub struct ReplayResult {
    pub config: ServiceConfig,
    /// Pipeline name written by the live run.
    pub recorded_pipeline: String,
    /// The pipeline this replay ran.
    pub pipeline: String,
    pub started_ns: i64,
    pub outputs: Vec<FusedTip>,
    pub ticks: u64,
    pub frames: u64,
    /// The live run ended cleanly (end record present).
    pub clean_end: bool,
    pub torn_tail: Option<TornTail>,
    pub sensors: Vec<SensorReport>,
}

#[derive(Serialize)]
struct ReplaySummary<'a> {
    recorded_pipeline: &'a str,
    pipeline: &'a str,
    started_ns: i64,
    ticks: u64,
    frames: u64,
    outputs: usize,
    clean_end: bool,
    torn_tail_offset: Option<u64>,
    torn_tail_bytes: Option<u64>,
    sensors: &'a [SensorReport],
    config: &'a ServiceConfig,
}

impl ReplayResult {
    /// Everything but the outputs, as JSON.
    pub fn summary_json(&self) -> String {
        serde_json::to_string(&ReplaySummary {
            recorded_pipeline: &self.recorded_pipeline,
            pipeline: &self.pipeline,
            started_ns: self.started_ns,
            ticks: self.ticks,
            frames: self.frames,
            outputs: self.outputs.len(),
            clean_end: self.clean_end,
            torn_tail_offset: self.torn_tail.map(|t| t.offset),
            torn_tail_bytes: self.torn_tail.map(|t| t.bytes),
            sensors: &self.sensors,
            config: &self.config,
        })
        .expect("summary serialises")
    }
}

#[derive(Deserialize)]
struct SessionIn {
    format: String,
    pipeline: String,
    started_ns: i64,
    config: ServiceConfig,
}

/// Replay through the pipeline the live run used (named in the session record), built from the
/// recorded configuration.
pub fn replay_file(path: &Path) -> Result<ReplayResult, ServiceError> {
    replay_with(path, by_name)
}

/// Replay with a pipeline made by `make` from the recorded pipeline name and configuration (e.g.
/// `|_, c| by_name("interim", c)` to compare pipelines on the same recorded input).
pub fn replay_with(
    path: &Path,
    make: impl FnOnce(&str, &ServiceConfig) -> Result<Box<dyn Pipeline>, ServiceError>,
) -> Result<ReplayResult, ServiceError> {
    let file = read_recording(path)?;
    let format_err =
        |message: String| ServiceError::RecordFormat { path: path.display().to_string(), offset: 16, message };
    let Some(Record::Session { json }) = file.records.first() else {
        return Err(format_err("the first record is not the session record".into()));
    };
    let session: SessionIn = serde_json::from_str(json).map_err(|e| format_err(format!("session record: {e}")))?;
    if session.format != "tiptrack-service-recording" {
        return Err(format_err(format!("session format {:?}", session.format)));
    }
    let mut engine = Engine::new(session.config.clone(), make(&session.pipeline, &session.config)?);
    let (mut outputs, mut ticks, mut frames, mut clean_end, mut last_t) = (Vec::new(), 0, 0, false, session.started_ns);
    for r in &file.records[1..] {
        match r {
            Record::Session { .. } => return Err(format_err("a second session record".into())),
            Record::Frame { conn, arrival_ns, raw } => {
                frames += 1;
                engine.on_frame(*conn, *arrival_ns, raw);
            }
            Record::Tick { t_ns } => {
                ticks += 1;
                last_t = *t_ns;
                if let Some(tip) = engine.on_tick(*t_ns) {
                    outputs.push(tip);
                }
            }
            Record::Connect { conn, t_ns, peer } => engine.on_connect(*conn, *t_ns, peer),
            Record::Disconnect { conn, t_ns, reason } => engine.on_disconnect(*conn, *t_ns, reason),
            Record::End { t_ns } => {
                clean_end = true;
                last_t = *t_ns;
            }
        }
    }
    engine.idle();
    Ok(ReplayResult {
        sensors: engine.sensor_reports(last_t),
        pipeline: engine.pipeline_name().to_string(),
        config: session.config,
        recorded_pipeline: session.pipeline,
        started_ns: session.started_ns,
        outputs,
        ticks,
        frames,
        clean_end,
        torn_tail: file.torn_tail,
    })
}
