//! The real-time service (tiptrack-service) for Python: serve, serve a simulated PlusServer,
//! replay a recording. Everything blocking runs with the GIL released; Ctrl-C is noticed by
//! checking Python's signals every 50 ms and ends the run cleanly (the summary says
//! `"interrupted": true`), so a recording always gets its end record.

use std::path::Path;
use std::time::Duration;

use numpy::{PyArray1, PyArrayMethods};
use pyo3::exceptions::PyOSError;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use tiptrack_service::{
    by_name, config_for_recording, replay_file, replay_recording, replay_with, simulate_scenario, spawn, spawn_standin,
    FusedTip, ServeOptions, ServiceConfig, ServiceError, StandInOptions,
};
use tiptrack_estimator::Method;
use tiptrack_sim::Recording;

use crate::errors::{ConfigError, InvalidInputError, TiptrackError};

fn service_err(e: ServiceError) -> PyErr {
    match e {
        ServiceError::Config { .. } | ServiceError::ConfigJson(_) | ServiceError::ConfigToml(_) | ServiceError::Scenario(_) | ServiceError::Resolve { .. } => {
            ConfigError::new_err(e.to_string())
        }
        ServiceError::Bind { .. } | ServiceError::RecordIo { .. } | ServiceError::Runtime(_) => {
            PyOSError::new_err(e.to_string())
        }
        _ => TiptrackError::new_err(e.to_string()),
    }
}

/// Wait for `finished` with the GIL released, checking for Ctrl-C in between.
fn wait(py: Python<'_>, finished: impl Fn() -> bool + Sync, stop: impl Fn()) -> bool {
    loop {
        if py.detach(|| {
            for _ in 0..5 {
                if finished() {
                    return true;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            false
        }) {
            return false;
        }
        if py.check_signals().is_err() {
            stop();
            return true;
        }
    }
}

/// Fused outputs as numpy: t_ns (n,), TipToReference (n, 4, 4), position covariance (n, 3, 3),
/// the covariance of the tip's axis and of its rotation vector (n, 3, 3 each, rad²; NaN where the
/// method does not estimate them).
fn outputs_dict<'py>(py: Python<'py>, outputs: &[FusedTip]) -> PyResult<Bound<'py, PyDict>> {
    let n = outputs.len();
    let t: Vec<i64> = outputs.iter().map(|o| o.t_ns).collect();
    let m: Vec<f64> = outputs.iter().flat_map(|o| o.tip_to_reference.iter().flatten().copied()).collect();
    let c: Vec<f64> = outputs.iter().flat_map(|o| o.position_cov.iter().flatten().copied()).collect();
    let a: Vec<f64> = outputs.iter().flat_map(|o| o.heading_cov.unwrap_or([[f64::NAN; 3]; 3]).into_iter().flatten()).collect();
    let r: Vec<f64> = outputs.iter().flat_map(|o| o.rotation_cov.unwrap_or([[f64::NAN; 3]; 3]).into_iter().flatten()).collect();
    let d = PyDict::new(py);
    d.set_item("t_ns", PyArray1::from_vec(py, t))?;
    d.set_item("tip_to_reference", PyArray1::from_vec(py, m).reshape([n, 4, 4])?)?;
    d.set_item("position_cov", PyArray1::from_vec(py, c).reshape([n, 3, 3])?)?;
    d.set_item("axis_cov", PyArray1::from_vec(py, a).reshape([n, 3, 3])?)?;
    d.set_item("rotation_cov", PyArray1::from_vec(py, r).reshape([n, 3, 3])?)?;
    Ok(d)
}

/// Check a `tiptrack.toml`'s text as the service will read it; `origin` (the file) is named in
/// the error with the line, column and key (ConfigError).
#[pyfunction]
fn service_check_toml(text: &str, origin: &str) -> PyResult<()> {
    ServiceConfig::from_toml(text, origin).map(|_| ()).map_err(service_err)
}

/// The service configuration (JSON) for serving built-in scenario `scenario`: its sensors, tip
/// offsets, registrations, noise and latencies; the EM clock is left to be found online.
#[pyfunction]
#[pyo3(signature = (scenario, seed=1))]
fn service_scenario_config(scenario: &str, seed: u64) -> PyResult<String> {
    let rec = simulate_scenario(scenario, seed).map_err(service_err)?;
    Ok(config_for_recording(&rec, "127.0.0.1:18944").to_json())
}

/// Run the service until `duration_s` (None = until Ctrl-C). With `scenario`, a simulated
/// PlusServer serving that scenario in real time is started first and `connect` is set to it.
/// `pipeline`: "fused" (default) or "interim". Returns (summary JSON, interrupted by Ctrl-C,
/// outputs dict or None).
#[pyfunction]
#[pyo3(signature = (config_json, duration_s=None, keep_outputs=false, scenario=None, seed=1, truth=false, pipeline=None))]
#[allow(clippy::too_many_arguments)]
fn service_serve<'py>(
    py: Python<'py>,
    config_json: &str,
    duration_s: Option<f64>,
    keep_outputs: bool,
    scenario: Option<&str>,
    seed: u64,
    truth: bool,
    pipeline: Option<&str>,
) -> PyResult<(String, bool, Option<Bound<'py, PyDict>>)> {
    let mut config = ServiceConfig::from_json(config_json).map_err(service_err)?;
    let pipeline = match pipeline {
        Some(name) => by_name(name, &config),
        None => tiptrack_service::configured(&config),
    }
    .map_err(service_err)?;
    let duration = duration_s
        .map(|s| Duration::try_from_secs_f64(s).map_err(|e| ConfigError::new_err(format!("duration_s: {e}"))))
        .transpose()?;
    let standin = match scenario {
        Some(name) => {
            let rec = simulate_scenario(name, seed).map_err(service_err)?;
            let o = StandInOptions {
                listen: "127.0.0.1:0".into(),
                realtime: true,
                truth,
                log: config.log,
                ..Default::default()
            };
            let h = py.detach(|| spawn_standin(&rec, o)).map_err(service_err)?;
            config.connect = vec![h.local_addr().to_string()];
            Some(h)
        }
        None => None,
    };
    let handle = py
        .detach(|| {
            // The truth goes on to the clients: the stand-in's (docs/serve.md: `serve --scenario S
            // --truth`), or that of the server connected to (`tiptrack simulate S --igtl-serve --truth`).
            let forward = if truth { vec![tiptrack_service::standin::TRUTH_DEVICE.to_string()] } else { Vec::new() };
            spawn(config, ServeOptions { keep_outputs, duration, pipeline: Some(pipeline), forward })
        })
        .map_err(service_err)?;
    let interrupted = wait(py, || handle.is_finished(), || handle.stop());
    let summary = py.detach(|| {
        let s = handle.join();
        if let Some(h) = standin {
            h.stop();
            let _ = h.join();
        }
        s
    });
    let summary = summary.map_err(service_err)?;
    let outputs = if keep_outputs { Some(outputs_dict(py, &summary.outputs)?) } else { None };
    Ok((summary.to_json(), interrupted, outputs))
}

/// Serve built-in scenario `scenario` like PlusServer on `listen` until `duration_s` or Ctrl-C
/// (`realtime=False`: as fast as each client reads). Returns (bound address, summary JSON,
/// interrupted by Ctrl-C).
#[pyfunction]
#[pyo3(signature = (scenario, listen="127.0.0.1:18944", seed=1, realtime=true, truth=false, duration_s=None, log=true))]
fn service_simulate_serve(
    py: Python<'_>,
    scenario: &str,
    listen: &str,
    seed: u64,
    realtime: bool,
    truth: bool,
    duration_s: Option<f64>,
    log: bool,
) -> PyResult<(String, String, bool)> {
    let rec = simulate_scenario(scenario, seed).map_err(service_err)?;
    let o = StandInOptions { listen: listen.into(), realtime, truth, log, ..Default::default() };
    let h = py.detach(|| spawn_standin(&rec, o)).map_err(service_err)?;
    let end = duration_s.map(|s| std::time::Instant::now() + Duration::from_secs_f64(s.max(0.0)));
    let interrupted = wait(py, || end.is_some_and(|e| std::time::Instant::now() >= e), || h.stop());
    let addr = h.local_addr().to_string();
    h.stop();
    let s = py.detach(|| h.join()).map_err(service_err)?;
    Ok((addr, s.to_json(), interrupted))
}

/// Replay a `--record` file through the pipeline it was recorded with, or through `pipeline`
/// ("fused", "interim") to compare on the same input; or a tiptrack recording (simulator, or a
/// converted PLUS / NDI file) as PlusServer would have sent it, with the configuration
/// `config_json` (default: the one `serve --scenario` makes from a simulator recording).
/// Returns (summary JSON, outputs dict).
#[pyfunction]
#[pyo3(signature = (path, pipeline=None, config_json=None))]
fn service_replay<'py>(py: Python<'py>, path: &str, pipeline: Option<&str>, config_json: Option<&str>) -> PyResult<(String, Bound<'py, PyDict>)> {
    let is_service_recording = std::fs::File::open(path)
        .and_then(|mut f| {
            let mut head = [0u8; 12];
            std::io::Read::read(&mut f, &mut head).map(|n| n == 12 && &head == tiptrack_service::record::MAGIC)
        })
        .map_err(|e| PyOSError::new_err(format!("{path}: {e}")))?;
    let r = py
        .detach(|| -> PyResult<_> {
            if is_service_recording {
                if config_json.is_some() {
                    return Err(ConfigError::new_err(format!("{path} is a --record file: it replays with the configuration it recorded (no --config)")));
                }
                return match pipeline {
                    None => replay_file(Path::new(path)),
                    Some(p) => replay_with(Path::new(path), |_, c| by_name(p, c)),
                }
                .map_err(service_err);
            }
            // A tiptrack recording (simulator, or a converted PLUS / NDI file).
            let file = std::fs::File::open(path).map_err(|e| PyOSError::new_err(format!("{path}: {e}")))?;
            let rec = Recording::read_jsonl(std::io::BufReader::new(file))
                .map_err(|e| InvalidInputError::new_err(format!("{path}: neither a --record file nor a tiptrack recording: {e}")))?;
            let config = match config_json {
                Some(j) => ServiceConfig::from_json(j).map_err(service_err)?,
                None => config_for_recording(&rec, tiptrack_service::config::DEFAULT_CONNECT),
            };
            replay_recording(&rec, config, pipeline).map_err(service_err)
        })?;
    Ok((r.summary_json(), outputs_dict(py, &r.outputs)?))
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// One bench row of the service over loopback (see tiptrack_service::bench):
/// `igtl_latency` (real rates, `seconds` long; `igtl_latency_online`: the EM/US clocks found online)
/// or `igtl_throughput` (5 bursts of `messages`).
/// Returns (median_us, p99_us, note).
#[pyfunction]
#[pyo3(signature = (case, seconds=8.0, messages=200_000))]
fn service_bench(py: Python<'_>, case: &str, seconds: f64, messages: u64) -> PyResult<(f64, f64, String)> {
    match case {
        "igtl_latency" | "igtl_latency_online" | "igtl_latency_fused" => {
            let online = case == "igtl_latency_online";
            let method = (case == "igtl_latency_fused").then_some(Method::Fused);
            let name = method.map_or("tiptrack (the default)", |_| "fused");
            let r = py.detach(|| tiptrack_service::bench::igtl_latency_with(seconds, 20, online, method)).map_err(service_err)?;
            let mut l = r.latencies_us.clone();
            l.sort_by(f64::total_cmp);
            let note = format!(
                "client-side send→receive on loopback, on-arrival output, method {name}, 4 streams 60/40/40/25 Hz, clocks {}; {} samples, {} outputs, {} dropped; max {:.0} µs",
                if online { "found online" } else { "configured" },
                r.sent,
                r.outputs_received,
                r.client_dropped + r.sent.saturating_sub(r.outputs_received),
                l.last().copied().unwrap_or(f64::NAN)
            );
            Ok((percentile(&l, 0.5), percentile(&l, 0.99), note))
        }
        "igtl_relay" => {
            let r = py.detach(|| tiptrack_service::bench::relay_floor(seconds, 20)).map_err(service_err)?;
            let mut l = r.latencies_us.clone();
            l.sort_by(f64::total_cmp);
            let note = format!(
                "the floor under igtl_latency: its streams, threads and loopback hops through a bare relay instead of the service; {} samples, {} relayed; max {:.0} µs",
                r.sent,
                r.outputs_received,
                l.last().copied().unwrap_or(f64::NAN)
            );
            Ok((percentile(&l, 0.5), percentile(&l, 0.99), note))
        }
        "igtl_throughput" | "igtl_throughput_fused" => {
            let method = (case == "igtl_throughput_fused").then_some(Method::Fused);
            let name = method.map_or("tiptrack (the default)", |_| "fused");
            let r = py.detach(|| tiptrack_service::bench::igtl_throughput_with(messages, 5, method)).map_err(service_err)?;
            let mut per_msg: Vec<f64> = r.rates.iter().map(|v| 1e6 / v).collect();
            per_msg.sort_by(f64::total_cmp);
            let med = percentile(&per_msg, 0.5);
            let note = format!(
                "µs per message (median / worst of 5 bursts of {messages}), method {name}; {:.0} msgs/s; sent {}, valid at the service {}, refused {}",
                1e6 / med,
                r.sent,
                r.received_valid,
                r.rejected
            );
            Ok((med, per_msg.last().copied().unwrap_or(f64::NAN), note))
        }
        other => Err(crate::errors::InvalidInputError::new_err(format!(
            "unknown service bench case {other:?} (igtl_latency, igtl_latency_online, igtl_latency_fused, igtl_relay, igtl_throughput, igtl_throughput_fused)"
        ))),
    }
}

/// `tiptrack soak` (tiptrack_service::soak): `minutes` of the simulated PlusServer (4 tools at
/// `rate_hz` each, None: their real rates) through the service, recording to `record`, read by
/// `clients` clients. `progress(row_json) -> bool` is called after each row (`row_s`, a minute);
/// False ends the run early, and so does Ctrl-C (noticed at the next row); an exception in it
/// ends the run and is raised. Returns (report JSON, interrupted by Ctrl-C).
#[pyfunction]
#[pyo3(signature = (minutes, record, progress, rate_hz=Some(1000.0), clients=2, seed=1, segment_s=60.0, row_s=60.0, rss_every_s=10.0, warmup_s=300.0))]
#[allow(clippy::too_many_arguments)]
fn service_soak(
    py: Python<'_>,
    minutes: f64,
    record: &str,
    progress: Py<PyAny>,
    rate_hz: Option<f64>,
    clients: usize,
    seed: u64,
    segment_s: f64,
    row_s: f64,
    rss_every_s: f64,
    warmup_s: f64,
) -> PyResult<(String, bool)> {
    let positive = |name: &str, v: f64| {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(ConfigError::new_err(format!("{name} must be a positive number, got {v}")))
        }
    };
    positive("minutes", minutes)?;
    positive("segment_s", segment_s)?;
    positive("row_s", row_s)?;
    positive("rss_every_s", rss_every_s)?;
    if let Some(r) = rate_hz {
        positive("rate_hz", r)?;
    }
    if clients == 0 {
        return Err(ConfigError::new_err("clients must be at least 1"));
    }
    let o = tiptrack_service::soak::SoakOptions {
        minutes,
        rate_hz,
        clients,
        record: record.into(),
        seed,
        segment_s,
        row_s,
        rss_every_s,
        warmup_s: warmup_s.max(0.0),
    };
    let mut failure: Option<PyErr> = None;
    let mut interrupted = false;
    let report = py.detach(|| {
        tiptrack_service::soak::soak(&o, &mut |row| {
            Python::attach(|py| {
                if py.check_signals().is_err() {
                    interrupted = true;
                    return false;
                }
                match progress.call1(py, (row.to_json(),)).and_then(|r| r.is_truthy(py)) {
                    Ok(v) => v,
                    Err(e) => {
                        failure = Some(e);
                        false
                    }
                }
            })
        })
    });
    let report = report.map_err(service_err)?;
    if let Some(e) = failure {
        return Err(e);
    }
    Ok((report.to_json(), interrupted))
}

/// The covariance (N×3×3, mm²) the estimator gives each pose (N×4×4, as received) of sensor
/// `sensor` of a configuration (JSON): `tiptrack dropout-test` adds it to the NEES against hidden
/// samples of that sensor (the reference has its own noise).
#[pyfunction]
fn sensor_measurement_covariance<'py>(
    py: Python<'py>,
    config_json: &str,
    sensor: &str,
    poses: numpy::PyReadonlyArray3<'py, f64>,
) -> PyResult<Bound<'py, numpy::PyArray3<f64>>> {
    let config = ServiceConfig::from_json(config_json).map_err(service_err)?.estimator();
    let Some(s) = config.sensors.iter().find(|s| s.name == sensor) else {
        let names: Vec<&str> = config.sensors.iter().map(|s| s.name.as_str()).collect();
        return Err(ConfigError::new_err(format!("no sensor named {sensor:?} in the configuration (sensors: {names:?})")));
    };
    let poses = poses.as_array();
    if poses.shape()[1..] != [4, 4] {
        return Err(InvalidInputError::new_err(format!("poses must be N×4×4, got {:?}", poses.shape())));
    }
    let out = numpy::ndarray::Array3::from_shape_fn((poses.shape()[0], 3, 3), |(k, i, j)| {
        let m: [[f64; 4]; 4] = std::array::from_fn(|r| std::array::from_fn(|c| poses[(k, r, c)]));
        s.measurement_covariance(&m)[i][j]
    });
    Ok(numpy::PyArray3::from_owned_array(py, out))
}

/// A sensor kind's datasheet figures (tiptrack-estimator datasheet.rs), 1σ per axis: (position,
/// mm; orientation, degrees), what a `[[sensors]]` table without `noise_mm` /
/// `orientation_noise_deg` is given.
#[pyfunction]
#[pyo3(signature = (kind, dof = 6))]
fn datasheet_noise(kind: &str, dof: u8) -> PyResult<(f64, f64)> {
    use tiptrack_estimator::datasheet;
    let k: datasheet::SensorKind = serde_json::from_value(serde_json::Value::String(kind.into()))
        .map_err(|_| ConfigError::new_err(format!("{kind:?} is not a sensor kind (optical, em, us, position, force, reference, acoustic)")))?;
    Ok((datasheet::noise_mm(k, dof), datasheet::orientation_noise_deg(k, dof)))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(datasheet_noise, m)?)?;
    // A measured jitter below this share of the datasheet's figure is not taken (noise_jitter.rs).
    m.add("JITTER_FLOOR", tiptrack_estimator::noise_jitter::FLOOR)?;
    m.add_function(wrap_pyfunction!(sensor_measurement_covariance, m)?)?;
    m.add_function(wrap_pyfunction!(service_soak, m)?)?;
    m.add_function(wrap_pyfunction!(service_check_toml, m)?)?;
    m.add_function(wrap_pyfunction!(service_scenario_config, m)?)?;
    m.add_function(wrap_pyfunction!(service_serve, m)?)?;
    m.add_function(wrap_pyfunction!(service_simulate_serve, m)?)?;
    m.add_function(wrap_pyfunction!(service_replay, m)?)?;
    m.add_function(wrap_pyfunction!(service_bench, m)?)?;
    Ok(())
}
