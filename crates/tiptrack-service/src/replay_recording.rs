//! A tiptrack recording (the simulator's, or a PLUS / NDI file through `tiptrack convert`)
//! through a fresh engine offline, as if PlusServer had sent it live: every pose encoded as the
//! stand-in sends it (header v2 TRANSFORM with PLUS's status metadata), arriving at its recorded
//! arrival time, with output ticks on the grid of the configured rate (or one output per sample
//! with `output_mode = "on-arrival"`). Deterministic: the same recording and configuration give
//! the same outputs.
//!
//! Times: the recording's, shifted by `REPLAY_EPOCH_NS` (OpenIGTLink reads a zero timestamp as
//! "unset"); outputs and ticks are on that scale (`ReplayResult::started_ns` is the epoch).

use tiptrack_sim::Recording;

use crate::config::{OutputMode, ServiceConfig};
use crate::engine::Engine;
use crate::error::ServiceError;
use crate::pipeline::{by_name, configured};
use crate::replay::ReplayResult;
use crate::standin::{encode, timeline};

/// 2023-11-14T22:13:20Z: recording time 0 as a wall-clock stamp (the evaluation replays on the
/// same scale, so both see the same numbers).
pub use tiptrack_eval::methods::REPLAY_EPOCH_NS;

/// Replays `rec` through the pipeline `pipeline` (default the fused one) built from `config`.
pub fn replay_recording(rec: &Recording, config: ServiceConfig, pipeline: Option<&str>) -> Result<ReplayResult, ServiceError> {
    if config.sensors.is_empty() {
        let devices: Vec<&str> = rec.header.devices.iter().map(|d| d.device.as_ref()).collect();
        return Err(ServiceError::config("sensors", format!("no sensor configured; the recording has devices {}", devices.join(", "))));
    }
    let p = match pipeline {
        Some(name) => by_name(name, &config)?,
        None => configured(&config)?,
    };
    let mut engine = Engine::new(config.clone(), p);
    let (items, _) = timeline(rec, false);
    let epoch = REPLAY_EPOCH_NS;
    let period = config.period_ns();
    let on_arrival = config.output_mode == OutputMode::OnArrival;
    let (mut outputs, mut ticks, mut frames) = (Vec::new(), 0u64, 0u64);
    let first = items.first().map_or(0, |i| i.at_ns);
    let mut next_tick = (epoch + first).div_euclid(period) * period + period;
    engine.on_connect(0, epoch + first, "recording");
    for item in &items {
        let arrival = epoch + item.at_ns;
        // Ticks due before this arrival go first, as the live loop's timer would.
        while !on_arrival && next_tick < arrival {
            ticks += 1;
            outputs.extend(engine.on_tick(next_tick));
            next_tick += period;
        }
        let Some(raw) = encode(item, epoch, true) else { continue };
        frames += 1;
        if engine.on_frame(0, arrival, &raw) > 0 && on_arrival {
            outputs.extend(engine.on_tick(arrival));
        }
    }
    let last = epoch + items.last().map_or(first, |i| i.at_ns);
    engine.on_disconnect(0, last, "end of recording");
    engine.idle();
    Ok(ReplayResult {
        sensors: engine.sensor_reports(last),
        motion_q_mm2_s3: engine.motion_q_mm2_s3(),
        pipeline: engine.pipeline_name().to_string(),
        recorded_pipeline: String::new(),
        config,
        started_ns: epoch,
        outputs_count: outputs.len() as u64,
        outputs_digest: {
            let mut d = crate::output::OutputDigest::default();
            outputs.iter().for_each(|o| d.add(o));
            d.hex()
        },
        outputs,
        ticks,
        frames,
        clean_end: true,
        torn_tail: None,
    })
}
