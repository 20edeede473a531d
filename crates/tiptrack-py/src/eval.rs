//! Evaluation for Python: replay a recording with a method, evaluate a fused track against the
//! truth (with the centralized limit and the PCRLB), and Monte Carlo with a progress callback.
//! The GIL is released while the engine works.

use std::fs::File;
use std::io::{BufReader, BufWriter, Write};
use std::sync::Mutex;

use numpy::{PyArray1, PyArray2, PyArray3};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use tiptrack_eval::clock_scores;
use tiptrack_eval::metrics::{self, Scored, Summary};
use tiptrack_eval::montecarlo::{self as engine, Config};
use tiptrack_eval::{methods, view, ClockSource, EvalError, MethodName, Options, TipTrack};
use tiptrack_estimator::EstimatorConfig;
use tiptrack_sim::Recording;

use crate::errors::{ConfigError, InvalidInputError};
use crate::sim::{io_err, load_scenario, read_recording, sim_err};

pub(crate) fn eval_err(e: EvalError) -> PyErr {
    let msg = e.to_string();
    match e {
        EvalError::UnknownMethod { .. } | EvalError::BadOption { .. } | EvalError::Estimator(_) => ConfigError::new_err(msg),
        EvalError::Sim(s) => sim_err(s),
        EvalError::Io(io) => PyErr::from(io),
        _ => InvalidInputError::new_err(msg),
    }
}

fn clocks(name: &str) -> PyResult<ClockSource> {
    match name {
        "truth" => Ok(ClockSource::Truth),
        "reference" => Ok(ClockSource::Reference),
        "online" => Ok(ClockSource::Online),
        other => Err(ConfigError::new_err(format!(
            "unknown clocks {other:?}; known: online (found live from the data), truth (the scenario's true clocks), reference (timestamps taken as reference time)"
        ))),
    }
}

pub(crate) fn options(rate_hz: f64, q_mm2_s3: Option<f64>, clock_name: &str) -> PyResult<Options> {
    Ok(Options { rate_hz, q_mm2_s3, fixed_q: false, datasheet_noise: false, clocks: clocks(clock_name)?, config: None, matched: false, rigid: false })
}

/// An estimator configuration from its JSON form (the `tiptrack.toml` tree); errors name the key.
pub(crate) fn estimator_config(json: &str) -> PyResult<EstimatorConfig> {
    EstimatorConfig::from_json(json).map_err(|e| ConfigError::new_err(e.to_string()))
}

/// The estimator configuration a user would have for a recording (its devices, the calibrations
/// in its header as measured, datasheet noise figures, clocks found online), as JSON.
#[pyfunction]
fn config_for_recording(py: Python<'_>, recording: &str) -> PyResult<String> {
    let rec = py.detach(|| read_recording(recording))?;
    Ok(view::config_for(&rec).to_json())
}

/// Names of every method, in the order tables list them.
#[pyfunction]
fn method_names() -> Vec<&'static str> {
    methods::EVALUATED.map(MethodName::name).to_vec()
}

/// The methods a recording file has the devices for.
#[pyfunction]
fn applicable_methods(py: Python<'_>, recording: &str) -> PyResult<Vec<&'static str>> {
    let rec = py.detach(|| read_recording(recording))?;
    Ok(methods::applicable(&rec).into_iter().map(MethodName::name).collect())
}

fn track_to_dict<'py>(py: Python<'py>, t: &TipTrack) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("method", &t.method)?;
    d.set_item("t_ns", PyArray1::from_slice(py, &t.t_ns))?;
    let tip: Vec<Vec<f64>> = t.tip_mm.iter().map(|x| x.to_vec()).collect();
    let cov: Vec<Vec<Vec<f64>>> = t.cov_mm2.iter().map(|c| c.iter().map(|r| r.to_vec()).collect()).collect();
    d.set_item("tip_mm", if tip.is_empty() { PyArray2::zeros(py, [0, 3], false) } else { PyArray2::from_vec2(py, &tip)? })?;
    d.set_item("cov_mm2", if cov.is_empty() { PyArray3::zeros(py, [0, 3, 3], false) } else { PyArray3::from_vec3(py, &cov)? })?;
    // The tip's axis (z of TipToReference) and its covariance across it (rad²; NaN where none).
    let axis: Vec<Vec<f64>> = t.heading.iter().map(|a| a.unwrap_or([f64::NAN; 3]).to_vec()).collect();
    let axis_cov: Vec<Vec<Vec<f64>>> = t.heading_cov.iter().map(|c| c.unwrap_or([[f64::NAN; 3]; 3]).iter().map(|r| r.to_vec()).collect()).collect();
    d.set_item("tip_axis", if axis.is_empty() { PyArray2::zeros(py, [0, 3], false) } else { PyArray2::from_vec2(py, &axis)? })?;
    d.set_item("axis_cov", if axis_cov.is_empty() { PyArray3::zeros(py, [0, 3, 3], false) } else { PyArray3::from_vec3(py, &axis_cov)? })?;
    // The rotation vector's covariance (rad², Reference; NaN where the orientation is not tracked).
    let rot_cov: Vec<Vec<Vec<f64>>> = t.rotation_cov.iter().map(|c| c.unwrap_or([[f64::NAN; 3]; 3]).iter().map(|r| r.to_vec()).collect()).collect();
    d.set_item("rotation_cov", if rot_cov.is_empty() { PyArray3::zeros(py, [0, 3, 3], false) } else { PyArray3::from_vec3(py, &rot_cov)? })?;
    d.set_item("nis", nis_list(py, t)?)?;
    d.set_item("rejected", t.rejected)?;
    d.set_item("clocks", &t.clocks)?;
    d.set_item("clocks_found", clocks_found_list(py, t)?)?;
    d.set_item("clock_held", t.clock_held)?;
    Ok(d)
}

/// Each clock the online estimation found: {"sensor", "offset_ms", "offset_sd_ms", "drift_ppm",
/// "drift_sd_ppm", "converged", "motion_s", "bias_mm"}.
fn clocks_found_list<'py>(py: Python<'py>, t: &TipTrack) -> PyResult<Bound<'py, PyList>> {
    let l = PyList::empty(py);
    for c in &t.clocks_found {
        let d = PyDict::new(py);
        d.set_item("sensor", &c.sensor)?;
        d.set_item("reference", &c.reference)?;
        d.set_item("epoch_ns", c.epoch_ns)?;
        d.set_item("offset_ms", c.offset_ms)?;
        d.set_item("offset_sd_ms", c.offset_sd_ms)?;
        d.set_item("drift_ppm", c.drift_ppm)?;
        d.set_item("drift_sd_ppm", c.drift_sd_ppm)?;
        d.set_item("converged", c.converged)?;
        d.set_item("motion_s", c.motion_s)?;
        d.set_item("bias_mm", c.bias_mm.to_vec())?;
        l.append(d)?;
    }
    Ok(l)
}

fn nis_list<'py>(py: Python<'py>, t: &TipTrack) -> PyResult<Bound<'py, PyList>> {
    let l = PyList::empty(py);
    for n in &t.nis {
        let d = PyDict::new(py);
        d.set_item("sensor", &n.sensor)?;
        d.set_item("count", n.count)?;
        d.set_item("mean", n.mean)?;
        let (lo, hi) = metrics::nis_band(n);
        d.set_item("band", vec![lo, hi])?;
        l.append(d)?;
    }
    Ok(l)
}

/// The per-method numbers of `tiptrack montecarlo --json` (and of `evaluate`).
fn summary_to_dict<'py>(py: Python<'py>, s: &Summary) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("tip_rmse_mm", s.rmse_mm)?;
    d.set_item("tip_rmse_occluded_mm", s.rmse_occluded_mm)?;
    d.set_item("tip_p95_mm", s.p95_mm)?;
    d.set_item("tip_max_mm", s.max_mm)?;
    d.set_item("anees", s.anees)?;
    d.set_item("anees_band", vec![s.anees_band.0, s.anees_band.1])?;
    d.set_item("nees_inside", s.inside)?;
    // The batch-means test (tiptrack-core stats::batch_nees_test); None where too short.
    let b = s.nees_batch.as_ref();
    d.set_item("nees_batch", b.map(|b| b.mean))?;
    d.set_item("nees_batch_band", b.map(|b| vec![b.band.0, b.band.1]))?;
    d.set_item("nees_batch_p", b.map(|b| b.p_value))?;
    d.set_item("nees_corr_time", b.map(|b| b.corr_time))?;
    d.set_item("nees_consistent", b.map(|b| b.consistent))?;
    // The tip's axis (issue 14): angular error, and its NEES where the method states a covariance.
    d.set_item("heading_rmse_deg", s.heading_rmse_deg)?;
    d.set_item("heading_rmse_occluded_deg", s.heading_rmse_occluded_deg)?;
    d.set_item("orientation_anees", s.orientation_anees)?;
    d.set_item("orientation_anees_band", s.orientation_anees_band.map(|b| vec![b.0, b.1]))?;
    d.set_item("n", s.n)?;
    Ok(d)
}

/// Per method (row name) of a Monte Carlo: its summary and its count of refused inputs.
pub(crate) fn methods_to_dict<'py>(py: Python<'py>, mc: &engine::MonteCarlo) -> PyResult<Bound<'py, PyDict>> {
    let ms = PyDict::new(py);
    for m in &mc.methods {
        let s = summary_to_dict(py, &m.summary)?;
        s.set_item("rejected", m.rejected)?;
        ms.set_item(m.name, s)?;
    }
    Ok(ms)
}

/// Runs `method` over the recording file; with `out`, writes the fused track (JSON Lines, see
/// tiptrack-eval `track.rs`). Returns {"method", "t_ns", "tip_mm", "cov_mm2", "nis", "rejected",
/// "clocks", "clocks_found", "clock_held"}. `clocks`: "online" (found live), "truth", "reference".
#[pyfunction]
#[pyo3(signature = (recording, method, out=None, rate_hz=50.0, q_mm2_s3=None, clocks="online", config_json=None))]
fn replay<'py>(
    py: Python<'py>,
    recording: &str,
    method: &str,
    out: Option<&str>,
    rate_hz: f64,
    q_mm2_s3: Option<f64>,
    clocks: &str,
    config_json: Option<&str>,
) -> PyResult<Bound<'py, PyDict>> {
    let m = MethodName::parse(method).map_err(|e| ConfigError::new_err(e.to_string()))?;
    let mut opts = options(rate_hz, q_mm2_s3, clocks)?;
    opts.config = config_json.map(estimator_config).transpose()?;
    let track = py.detach(|| -> PyResult<TipTrack> {
        let rec = read_recording(recording)?;
        let t = methods::run(&rec, &[m], &opts).map_err(eval_err)?.remove(0);
        if let Some(path) = out {
            let f = File::create(path).map_err(|e| io_err(path, e))?;
            let mut w = BufWriter::new(f);
            t.write_jsonl(&mut w).map_err(eval_err)?;
            w.flush().map_err(|e| io_err(path, e))?;
        }
        Ok(t)
    })?;
    track_to_dict(py, &track)
}

/// Evaluates the fused-track file against the recording's truth: tip error (RMSE, p95, max, and
/// over time), position NEES against its single-run band, the local trackers' NIS, and the limit:
/// the centralized filter on the same recording (same rate, q and clocks) and, where the case is
/// linear-Gaussian, the PCRLB.
#[pyfunction]
#[pyo3(signature = (fused, truth, warmup_s=1.0))]
fn evaluate<'py>(py: Python<'py>, fused: &str, truth: &str, warmup_s: f64) -> PyResult<Bound<'py, PyDict>> {
    let warmup_ns = (warmup_s * 1e9).round() as i64;
    let (track, scored, central, pcrlb, clocks) = py.detach(|| -> PyResult<_> {
        let f = File::open(fused).map_err(|e| io_err(fused, e))?;
        let track = TipTrack::read_jsonl(BufReader::new(f)).map_err(|e| match e {
            EvalError::Io(io) => io_err(fused, io),
            e => InvalidInputError::new_err(format!("{fused}: {e}")),
        })?;
        let rec = read_recording(truth)?;
        if rec.truth.is_empty() {
            return Err(eval_err(EvalError::NoTruth));
        }
        let scored = Scored::new(&track, &rec.truth, warmup_ns);
        if scored.t_ns.is_empty() {
            return Err(InvalidInputError::new_err(format!("{fused}: no output time lies within the truth of {truth} (after {warmup_s} s)")));
        }
        let clocks = match track.clocks.as_str() {
            "reference" => ClockSource::Reference,
            "online" => ClockSource::Online,
            _ => ClockSource::Truth,
        };
        let opts = Options { rate_hz: track.rate_hz, q_mm2_s3: Some(track.q_mm2_s3), fixed_q: false, datasheet_noise: false, clocks, config: None, matched: false, rigid: false };
        let central = match methods::run(&rec, &[MethodName::Centralized], &opts) {
            Ok(mut t) => Some(Scored::new(&t.remove(0), &rec.truth, warmup_ns).summary()),
            Err(_) => None,
        };
        let pcrlb = tiptrack_eval::montecarlo::is_linear(&rec).then(|| -> Option<f64> {
            let sensors = methods::measurements(&rec, &opts).ok()?;
            let ranges = metrics::range_information(&rec, &sensors.sensors);
            let scale_var = tiptrack_eval::montecarlo::scale_var(&rec);
            let b = metrics::pcrlb(&sensors, &ranges, &scored.t_ns, track.q_mm2_s3, tiptrack_estimator::estimator::INIT_VELOCITY_VAR, scale_var);
            let tr: Vec<f64> = b.iter().flatten().map(|p| p.fixed_view::<3, 3>(0, 0).trace()).collect();
            Some((tr.iter().sum::<f64>() / tr.len() as f64).sqrt())
        }).flatten();
        let clocks = clock_scores::score(&rec, &track.clocks_found);
        Ok((track, scored, central, pcrlb, clocks))
    })?;
    let d = summary_to_dict(py, &scored.summary())?;
    d.set_item("method", &track.method)?;
    d.set_item("scenario", &track.scenario)?;
    d.set_item("seed", track.seed)?;
    let over = PyDict::new(py);
    over.set_item("t_ns", PyArray1::from_slice(py, &scored.t_ns))?;
    over.set_item("err_mm", PyArray1::from_slice(py, &scored.err_mm))?;
    over.set_item("nees", PyArray1::from_slice(py, &scored.nees))?;
    d.set_item("over_time", over)?;
    d.set_item("nis", nis_list(py, &track)?)?;
    d.set_item("rejected", track.rejected)?;
    d.set_item("clocks", &track.clocks)?;
    d.set_item("clocks_found", clocks_found_list(py, &track)?)?;
    d.set_item("clock_errors", clock_scores_list(py, &clocks)?)?;
    let limit = PyDict::new(py);
    limit.set_item("centralized", central.map(|s| summary_to_dict(py, &s)).transpose()?)?;
    limit.set_item("pcrlb_rmse_mm", pcrlb)?;
    d.set_item("limit", limit)?;
    Ok(d)
}

/// The methods asked for by name (`None`: every method the scenario has the sensors for).
fn methods_asked(methods: Option<Vec<String>>) -> PyResult<Option<Vec<MethodName>>> {
    methods.map(|m| m.iter().map(|n| MethodName::parse(n).map_err(|e| ConfigError::new_err(e.to_string()))).collect()).transpose()
}

/// Monte Carlo: `runs` seeds from `seed` on `workers` threads (results independent of it);
/// `progress(done, total)` is called after each run. Returns {"scenario", "runs", "seed", "clocks",
/// "clocks_found" (per online clock: error against the truth over runs),
/// "methods": {name: summary}, "pcrlb_rmse_mm"}; with `details`, also "details" (per method:
/// ANEES over time, every error) and "first" (run 0: truth, events and every track).
#[pyfunction]
#[pyo3(signature = (scenario, runs, seed, workers=1, progress=None, details=false, rate_hz=50.0, q_mm2_s3=None, clocks="online", methods=None, matched=false))]
fn montecarlo<'py>(
    py: Python<'py>,
    scenario: &str,
    runs: usize,
    seed: u64,
    workers: usize,
    progress: Option<Py<PyAny>>,
    details: bool,
    rate_hz: f64,
    q_mm2_s3: Option<f64>,
    clocks: &str,
    methods: Option<Vec<String>>,
    matched: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let sc = load_scenario(scenario)?;
    let mut cfg = Config::new(sc, runs, seed);
    cfg.workers = workers;
    cfg.options = options(rate_hz, q_mm2_s3, clocks)?;
    cfg.methods = methods_asked(methods)?;
    cfg.options.matched = matched;
    cfg.keep_first = details;
    let callback_error: Mutex<Option<PyErr>> = Mutex::new(None);
    let report = |done: usize, total: usize| {
        if let Some(cb) = &progress {
            Python::attach(|py| {
                if let Err(e) = cb.call1(py, (done, total)) {
                    callback_error.lock().expect("not poisoned").get_or_insert(e);
                }
            });
        }
    };
    let mc = py.detach(|| engine::run(&cfg, &report)).map_err(eval_err)?;
    if let Some(e) = callback_error.into_inner().expect("not poisoned") {
        return Err(e);
    }
    summary_dict(py, &mc, clocks, details)
}

/// One run of a Monte Carlo (index `index`: seed `seed + index`), as a dict that pickles (for a
/// Dask worker): per row (method, then the oracle) the scored series, the refusals, the clocks'
/// scores, the PCRLB sums. `montecarlo_combine` pools such runs into `montecarlo`'s summary.
#[pyfunction]
#[pyo3(signature = (scenario, runs, seed, index, rate_hz=50.0, q_mm2_s3=None, clocks="online", methods=None, matched=false))]
fn montecarlo_run<'py>(
    py: Python<'py>,
    scenario: &str,
    runs: usize,
    seed: u64,
    index: usize,
    rate_hz: f64,
    q_mm2_s3: Option<f64>,
    clocks: &str,
    methods: Option<Vec<String>>,
    matched: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let mut cfg = Config::new(scenario_from(scenario)?, runs, seed);
    cfg.options = options(rate_hz, q_mm2_s3, clocks)?;
    cfg.methods = methods_asked(methods)?;
    cfg.options.matched = matched;
    if index >= runs {
        return Err(ConfigError::new_err(format!("run index {index} is not one of the {runs} runs")));
    }
    let r = py
        .detach(|| {
            let methods = engine::methods_for(&cfg)?;
            engine::run_one(&cfg, &methods, index)
        })
        .map_err(eval_err)?;
    let d = PyDict::new(py);
    d.set_item("index", index)?;
    let scored = PyList::empty(py);
    for s in &r.scored {
        let x = PyDict::new(py);
        x.set_item("t_ns", PyArray1::from_slice(py, &s.t_ns))?;
        x.set_item("err_mm", PyArray1::from_slice(py, &s.err_mm))?;
        x.set_item("nees", PyArray1::from_slice(py, &s.nees))?;
        x.set_item("occluded", PyArray1::from_slice(py, &s.occluded))?;
        x.set_item("heading_err_deg", PyArray1::from_slice(py, &s.heading_err_deg))?;
        x.set_item("heading_nees", PyArray1::from_slice(py, &s.heading_nees))?;
        scored.append(x)?;
    }
    d.set_item("scored", scored)?;
    d.set_item("rejected", r.rejected.clone())?;
    d.set_item("pcrlb", r.pcrlb)?;
    d.set_item("clocks", clock_scores_list(py, &r.clocks)?)?;
    Ok(d)
}

/// Found clocks against the truth, as dicts (`evaluate`'s "clock_errors", a run's "clocks").
fn clock_scores_list<'py>(py: Python<'py>, clocks: &[clock_scores::ClockScore]) -> PyResult<Bound<'py, PyList>> {
    let list = PyList::empty(py);
    for c in clocks {
        let x = PyDict::new(py);
        x.set_item("sensor", &c.sensor)?;
        x.set_item("offset_err_ms", c.offset_err_ms)?;
        x.set_item("offset_sd_ms", c.offset_sd_ms)?;
        x.set_item("drift_err_ppm", c.drift_err_ppm)?;
        x.set_item("drift_sd_ppm", c.drift_sd_ppm)?;
        x.set_item("converged", c.converged)?;
        x.set_item("converged_after_motion_s", c.converged_after_motion_s)?;
        list.append(x)?;
    }
    Ok(list)
}

/// `montecarlo`'s summary (without details) from the runs `montecarlo_run` made, one per index
/// 0 … runs − 1 in any order: bit-identical to `montecarlo` over the same runs.
#[pyfunction]
#[pyo3(signature = (scenario, runs, seed, parts, rate_hz=50.0, q_mm2_s3=None, clocks="online", methods=None, matched=false))]
fn montecarlo_combine<'py>(
    py: Python<'py>,
    scenario: &str,
    runs: usize,
    seed: u64,
    parts: Vec<Bound<'py, PyDict>>,
    rate_hz: f64,
    q_mm2_s3: Option<f64>,
    clocks: &str,
    methods: Option<Vec<String>>,
    matched: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let mut cfg = Config::new(scenario_from(scenario)?, runs, seed);
    cfg.options = options(rate_hz, q_mm2_s3, clocks)?;
    cfg.methods = methods_asked(methods)?;
    cfg.options.matched = matched;
    let bad = |what: String| InvalidInputError::new_err(format!("montecarlo_combine: {what}"));
    let mut slots: Vec<Option<engine::RunResult>> = (0..runs).map(|_| None).collect();
    for p in &parts {
        let get = |k: &str| p.get_item(k)?.ok_or_else(|| bad(format!("a run without {k:?}")));
        let index: usize = get("index")?.extract()?;
        if index >= runs || slots[index].is_some() {
            return Err(bad(format!("run index {index} is out of range or given twice")));
        }
        let mut scored = Vec::new();
        for x in get("scored")?.cast::<PyList>()?.iter() {
            let x = x.cast::<PyDict>()?.clone();
            let field = |k: &str| x.get_item(k)?.ok_or_else(|| bad(format!("a scored series without {k:?}")));
            scored.push(Scored {
                t_ns: field("t_ns")?.extract::<numpy::PyReadonlyArray1<i64>>()?.as_slice()?.to_vec(),
                err_mm: field("err_mm")?.extract::<numpy::PyReadonlyArray1<f64>>()?.as_slice()?.to_vec(),
                nees: field("nees")?.extract::<numpy::PyReadonlyArray1<f64>>()?.as_slice()?.to_vec(),
                occluded: field("occluded")?.extract::<numpy::PyReadonlyArray1<bool>>()?.as_slice()?.to_vec(),
                heading_err_deg: field("heading_err_deg")?.extract::<numpy::PyReadonlyArray1<f64>>()?.as_slice()?.to_vec(),
                heading_nees: field("heading_nees")?.extract::<numpy::PyReadonlyArray1<f64>>()?.as_slice()?.to_vec(),
            });
        }
        let mut clock_list = Vec::new();
        for c in get("clocks")?.cast::<PyList>()?.iter() {
            let c = c.cast::<PyDict>()?.clone();
            let f = |k: &str| c.get_item(k)?.ok_or_else(|| bad(format!("a clock without {k:?}")));
            clock_list.push(clock_scores::ClockScore {
                sensor: f("sensor")?.extract()?,
                offset_err_ms: f("offset_err_ms")?.extract()?,
                offset_sd_ms: f("offset_sd_ms")?.extract()?,
                drift_err_ppm: f("drift_err_ppm")?.extract()?,
                drift_sd_ppm: f("drift_sd_ppm")?.extract()?,
                converged: f("converged")?.extract()?,
                converged_after_motion_s: f("converged_after_motion_s")?.extract()?,
            });
        }
        slots[index] = Some(engine::RunResult { clocks: clock_list, scored, rejected: get("rejected")?.extract()?, pcrlb: get("pcrlb")?.extract()?, first: None });
    }
    let Some(results) = slots.into_iter().collect::<Option<Vec<_>>>() else {
        return Err(bad(format!("{} runs given, {runs} expected", parts.len())));
    };
    let mc = py
        .detach(|| {
            let methods = engine::methods_for(&cfg)?;
            engine::combine(&cfg, &methods, results)
        })
        .map_err(eval_err)?;
    summary_dict(py, &mc, clocks, false)
}

/// A built-in name, a scenario file's path, or a scenario's TOML text (what a remote worker gets:
/// it may not have the file).
fn scenario_from(spec: &str) -> PyResult<tiptrack_sim::Scenario> {
    if spec.contains('\n') {
        tiptrack_sim::Scenario::from_toml_str(spec).map_err(sim_err)
    } else {
        load_scenario(spec)
    }
}

/// The summary dict `montecarlo` returns.
fn summary_dict<'py>(py: Python<'py>, mc: &engine::MonteCarlo, clocks: &str, details: bool) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("scenario", &mc.scenario)?;
    d.set_item("runs", mc.runs)?;
    d.set_item("seed", mc.seed)?;
    d.set_item("clocks", clocks)?;
    d.set_item("methods", methods_to_dict(py, &mc)?)?;
    d.set_item("pcrlb_rmse_mm", mc.pcrlb_rmse_mm)?;
    let clocks_list = PyList::empty(py);
    for c in &mc.clocks {
        let x = PyDict::new(py);
        x.set_item("sensor", &c.sensor)?;
        x.set_item("runs", c.runs)?;
        x.set_item("converged_runs", c.converged_runs)?;
        x.set_item("converged_quickly_runs", c.converged_quickly_runs)?;
        x.set_item("offset_rmse_ms", c.offset_rmse_ms)?;
        x.set_item("offset_sd_ms", c.offset_sd_ms)?;
        x.set_item("drift_rmse_ppm", c.drift_rmse_ppm)?;
        x.set_item("drift_sd_ppm", c.drift_sd_ppm)?;
        x.set_item("offset_nees", c.offset_nees)?;
        x.set_item("drift_nees", c.drift_nees)?;
        x.set_item("band", vec![c.band.0, c.band.1])?;
        clocks_list.append(x)?;
    }
    d.set_item("clocks_found", clocks_list)?;
    if details {
        let det = PyDict::new(py);
        for m in &mc.methods {
            let x = PyDict::new(py);
            x.set_item("anees_t_ns", PyArray1::from_vec(py, m.anees_over_time.iter().map(|p| p.0).collect()))?;
            x.set_item("anees", PyArray1::from_vec(py, m.anees_over_time.iter().map(|p| p.1).collect()))?;
            x.set_item("errors_mm", PyArray1::from_slice(py, &m.errors_mm))?;
            det.set_item(m.name, x)?;
        }
        d.set_item("details", det)?;
        if let Some((rec, tracks)) = &mc.first {
            d.set_item("first", first_run(py, rec, tracks)?)?;
        }
    }
    Ok(d)
}

/// Run 0 for plots: truth, events, and per method its track and errors over time.
fn first_run<'py>(py: Python<'py>, rec: &Recording, tracks: &[TipTrack]) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("seed", rec.header.seed)?;
    d.set_item("truth_t_ns", PyArray1::from_vec(py, rec.truth.iter().map(|t| t.t_ns).collect()))?;
    let tip: Vec<Vec<f64>> = rec.truth.iter().map(|t| t.tip_mm.to_vec()).collect();
    d.set_item("truth_tip_mm", PyArray2::from_vec2(py, &tip)?)?;
    let ev = &rec.header.events;
    let e = PyDict::new(py);
    e.set_item("occlusions_ns", ev.occlusions_ns.iter().map(|x| x.to_vec()).collect::<Vec<_>>())?;
    e.set_item("deflections_ns", ev.deflections.iter().map(|x| vec![x.start_ns, x.end_ns]).collect::<Vec<_>>())?;
    e.set_item("metal_ns", ev.metal_ns.iter().map(|x| x.to_vec()).collect::<Vec<_>>())?;
    d.set_item("events", e)?;
    let t = PyDict::new(py);
    for tr in tracks {
        let x = track_to_dict(py, tr)?;
        let s = Scored::new(tr, &rec.truth, 0);
        x.set_item("err_t_ns", PyArray1::from_slice(py, &s.t_ns))?;
        x.set_item("err_mm", PyArray1::from_slice(py, &s.err_mm))?;
        t.set_item(&tr.method, x)?;
    }
    d.set_item("tracks", t)?;
    Ok(d)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(method_names, m)?)?;
    m.add_function(wrap_pyfunction!(applicable_methods, m)?)?;
    m.add_function(wrap_pyfunction!(replay, m)?)?;
    m.add_function(wrap_pyfunction!(config_for_recording, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(montecarlo, m)?)?;
    m.add_function(wrap_pyfunction!(montecarlo_run, m)?)?;
    m.add_function(wrap_pyfunction!(montecarlo_combine, m)?)?;
    Ok(())
}
