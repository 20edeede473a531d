//! Replay: feed a recording through a fresh engine in recorded order. Live outputs are a
//! deterministic function of that order (frames with their arrival times, connection events,
//! tick times), so replay reproduces them bit for bit.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::config::ServiceConfig;
use crate::engine::{Engine, SensorReport};
use crate::error::ServiceError;
use crate::pipeline::{by_name, FusedTip, Pipeline};
use crate::output::OutputDigest;
use crate::record::{for_each_record, Record, TornTail};

#[derive(Debug, Clone)]
pub struct ReplayResult {
    pub config: ServiceConfig,
    /// Pipeline name written by the live run.
    pub recorded_pipeline: String,
    /// The pipeline this replay ran.
    pub pipeline: String,
    pub started_ns: i64,
    pub outputs: Vec<FusedTip>,
    /// Outputs computed (also when `outputs` is not kept: replay_each).
    pub outputs_count: u64,
    /// OutputDigest of every output: equal to the live run's summary if replay is bit-exact.
    pub outputs_digest: String,
    pub ticks: u64,
    pub frames: u64,
    /// The live run ended cleanly (end record present).
    pub clean_end: bool,
    pub torn_tail: Option<TornTail>,
    pub sensors: Vec<SensorReport>,
    /// The motion's q in force at the end (mm²/s³).
    pub motion_q_mm2_s3: Option<f64>,
}

#[derive(Serialize)]
struct ReplaySummary<'a> {
    recorded_pipeline: &'a str,
    pipeline: &'a str,
    started_ns: i64,
    ticks: u64,
    frames: u64,
    outputs: u64,
    outputs_digest: &'a str,
    clean_end: bool,
    torn_tail_offset: Option<u64>,
    torn_tail_bytes: Option<u64>,
    sensors: &'a [SensorReport],
    #[serde(skip_serializing_if = "Option::is_none")]
    motion_q_mm2_s3: Option<f64>,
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
            outputs: self.outputs_count,
            outputs_digest: &self.outputs_digest,
            clean_end: self.clean_end,
            torn_tail_offset: self.torn_tail.map(|t| t.offset),
            torn_tail_bytes: self.torn_tail.map(|t| t.bytes),
            sensors: &self.sensors,
            motion_q_mm2_s3: self.motion_q_mm2_s3,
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
    let mut outputs = Vec::new();
    let mut r = replay_each(path, make, |tip| outputs.push(tip.clone()))?;
    r.outputs = outputs;
    Ok(r)
}

/// Replay streaming: each output is handed to `each` and not kept (`outputs` stays empty), so a
/// recording of any length replays in bounded memory (`tiptrack soak`); `outputs_digest` is what
/// the live run's summary holds if the replay is bit-exact.
pub fn replay_each(
    path: &Path,
    make: impl FnOnce(&str, &ServiceConfig) -> Result<Box<dyn Pipeline>, ServiceError>,
    mut each: impl FnMut(&FusedTip),
) -> Result<ReplayResult, ServiceError> {
    let format_err =
        |message: String| ServiceError::RecordFormat { path: path.display().to_string(), offset: 16, message };
    // The engine is built from the first record; records are handled as they stream past.
    struct State {
        engine: Engine,
        session: SessionIn,
    }
    let mut state: Option<State> = None;
    let mut make = Some(make);
    let mut failure: Option<ServiceError> = None;
    let (mut ticks, mut frames, mut clean_end, mut last_t, mut outputs) = (0, 0, false, 0, 0u64);
    let mut digest = OutputDigest::default();
    let torn_tail = for_each_record(path, |r| {
        if failure.is_some() {
            return;
        }
        let Some(st) = state.as_mut() else {
            let Record::Session { json } = r else {
                failure = Some(format_err("the first record is not the session record".into()));
                return;
            };
            let session: SessionIn = match serde_json::from_str(&json) {
                Ok(s) => s,
                Err(e) => return failure = Some(format_err(format!("session record: {e}"))),
            };
            if session.format != "tiptrack-service-recording" {
                return failure = Some(format_err(format!("session format {:?}", session.format)));
            }
            match (make.take().expect("made once"))(&session.pipeline, &session.config) {
                Ok(p) => {
                    last_t = session.started_ns;
                    state = Some(State { engine: Engine::new(session.config.clone(), p), session });
                }
                Err(e) => failure = Some(e),
            }
            return;
        };
        let engine = &mut st.engine;
        match r {
            Record::Session { .. } => failure = Some(format_err("a second session record".into())),
            Record::Frame { conn, arrival_ns, raw } => {
                frames += 1;
                engine.on_frame(conn, arrival_ns, &raw);
            }
            Record::Tick { t_ns } => {
                ticks += 1;
                last_t = t_ns;
                if let Some(tip) = engine.on_tick(t_ns) {
                    digest.add(&tip);
                    outputs += 1;
                    each(&tip);
                }
            }
            Record::Connect { conn, t_ns, peer } => engine.on_connect(conn, t_ns, &peer),
            Record::Disconnect { conn, t_ns, reason } => engine.on_disconnect(conn, t_ns, &reason),
            Record::End { t_ns } => {
                clean_end = true;
                last_t = t_ns;
            }
        }
    })?;
    if let Some(e) = failure {
        return Err(e);
    }
    let Some(State { mut engine, session }) = state else {
        return Err(format_err("the first record is not the session record".into()));
    };
    engine.idle();
    Ok(ReplayResult {
        sensors: engine.sensor_reports(last_t),
        motion_q_mm2_s3: engine.motion_q_mm2_s3(),
        pipeline: engine.pipeline_name().to_string(),
        config: session.config,
        recorded_pipeline: session.pipeline,
        started_ns: session.started_ns,
        outputs: Vec::new(),
        outputs_count: outputs,
        outputs_digest: digest.hex(),
        ticks,
        frames,
        clean_end,
        torn_tail,
    })
}
