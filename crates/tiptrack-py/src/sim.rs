//! The simulator for Python: built-in scenarios, a scenario from a TOML file, one run to a JSONL
//! recording and/or to numpy arrays.

use std::fs::File;
use std::io::{BufReader, BufWriter, Write};
use std::path::Path;

use numpy::{PyArray1, PyArray2, PyArray3};
use pyo3::exceptions::PyOSError;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use tiptrack_sim::{simulate as sim_run, Payload, Recording, Scenario, SimError};

use crate::errors::{ConfigError, InvalidInputError};

/// Simulator error → Python: scenario problems are ConfigError, unreadable recordings
/// InvalidInputError, files OSError (FileNotFoundError for a missing one).
pub fn sim_err(e: SimError) -> PyErr {
    match e {
        SimError::Toml(_) | SimError::Invalid(_) | SimError::UnknownScenario { .. } => ConfigError::new_err(e.to_string()),
        SimError::Recording { .. } => InvalidInputError::new_err(e.to_string()),
        SimError::Io(io) => PyErr::from(io),
    }
}

pub fn io_err(path: &str, e: std::io::Error) -> PyErr {
    let msg = format!("{path}: {e}");
    match e.kind() {
        std::io::ErrorKind::NotFound => pyo3::exceptions::PyFileNotFoundError::new_err(msg),
        _ => PyOSError::new_err(msg),
    }
}

/// A scenario by built-in name, or from a TOML file if `spec` names a file (or ends in `.toml`).
pub fn load_scenario(spec: &str) -> PyResult<Scenario> {
    if spec.ends_with(".toml") || Path::new(spec).is_file() {
        let text = std::fs::read_to_string(spec).map_err(|e| io_err(spec, e))?;
        return Scenario::from_toml_str(&text).map_err(|e| ConfigError::new_err(format!("{spec}: {e}")));
    }
    Scenario::builtin(spec).map_err(|e| ConfigError::new_err(format!("{e} (or give the path of a scenario .toml file)")))
}

pub fn read_recording(path: &str) -> PyResult<Recording> {
    let f = File::open(path).map_err(|e| io_err(path, e))?;
    Recording::read_jsonl(BufReader::new(f)).map_err(|e| match e {
        SimError::Io(io) => io_err(path, io),
        e => InvalidInputError::new_err(format!("{path}: {e}")),
    })
}

pub fn write_recording(rec: &Recording, path: &str) -> PyResult<()> {
    let f = File::create(path).map_err(|e| io_err(path, e))?;
    let mut w = BufWriter::new(f);
    rec.write_jsonl(&mut w).map_err(sim_err)?;
    w.flush().map_err(|e| io_err(path, e))
}

/// Names of the built-in scenarios.
#[pyfunction]
fn scenario_names() -> Vec<&'static str> {
    Scenario::names().to_vec()
}

/// A scenario (built-in name or TOML path) with every default resolved: (name, description, TOML).
#[pyfunction]
fn scenario_info(scenario: &str) -> PyResult<(String, String, String)> {
    let s = load_scenario(scenario)?;
    Ok((s.name.clone(), s.description.clone(), s.to_toml_string()))
}

/// Per device: times and values as arrays (pose (n, 4, 4), position/force (n, 3), us_tip (n, 2)).
fn samples_to_dict<'py>(py: Python<'py>, rec: &Recording) -> PyResult<Bound<'py, PyDict>> {
    let out = PyDict::new(py);
    for d in &rec.header.devices {
        // Invalid samples (status only, no value) are left out so the arrays stay aligned.
        let s: Vec<_> = rec.samples_of(&d.device).filter(|x| !matches!(x.payload, Payload::Invalid { .. })).collect();
        let dd = PyDict::new(py);
        dd.set_item("sensor", &d.sensor)?;
        dd.set_item("type", &d.kind)?;
        dd.set_item("t_sensor_ns", PyArray1::from_vec(py, s.iter().map(|x| x.t_sensor_ns).collect()))?;
        dd.set_item("t_arrival_ns", PyArray1::from_vec(py, s.iter().map(|x| x.t_arrival_ns).collect()))?;
        dd.set_item("t_true_ns", PyArray1::from_vec(py, s.iter().map(|x| x.t_true_ns).collect()))?;
        let mut mats: Vec<Vec<Vec<f64>>> = Vec::new();
        let mut rows: Vec<Vec<f64>> = Vec::new();
        for x in &s {
            match &x.payload {
                Payload::Pose { matrix, .. } => mats.push(matrix.iter().map(|r| r.to_vec()).collect()),
                Payload::Position { position_mm } => rows.push(position_mm.to_vec()),
                Payload::Force { force_n } => rows.push(force_n.to_vec()),
                Payload::UsTip { position_mm } => rows.push(position_mm.to_vec()),
                // One column per beacon, NaN where it did not answer.
                Payload::Ranges { ranges_mm } => rows.push(ranges_mm.iter().map(|r| r.unwrap_or(f64::NAN)).collect()),
                Payload::Invalid { .. } => {}
            }
        }
        if d.kind == "pose" {
            let a = if mats.is_empty() { PyArray3::zeros(py, [0, 4, 4], false) } else { PyArray3::from_vec3(py, &mats)? };
            dd.set_item("matrix", a)?;
        } else {
            let w = match d.kind.as_str() {
                "us_tip" => 2,
                "acoustic" => rec.header.acoustic.get(&d.device).map_or(0, |a| a.beacons_mm.len()),
                _ => 3,
            };
            let a = if rows.is_empty() { PyArray2::zeros(py, [0, w], false) } else { PyArray2::from_vec2(py, &rows)? };
            dd.set_item("value", a)?;
        }
        out.set_item(&d.device, dd)?;
    }
    Ok(out)
}

/// Simulate one run of `scenario` (built-in name or TOML path) from `seed`; with `out`, also write
/// the JSONL recording there. Returns {"scenario", "seed", "truth_t_ns", "truth_tip_mm",
/// "samples": {device: {...}}} (arrays).
#[pyfunction]
#[pyo3(signature = (scenario, seed, out=None))]
fn simulate<'py>(py: Python<'py>, scenario: &str, seed: u64, out: Option<&str>) -> PyResult<Bound<'py, PyDict>> {
    let sc = load_scenario(scenario)?;
    let rec = py.detach(|| sim_run(&sc, seed));
    if let Some(path) = out {
        py.detach(|| write_recording(&rec, path))?;
    }
    let d = PyDict::new(py);
    d.set_item("scenario", &sc.name)?;
    d.set_item("seed", seed)?;
    d.set_item("truth_t_ns", PyArray1::from_vec(py, rec.truth.iter().map(|t| t.t_ns).collect()))?;
    let tip: Vec<Vec<f64>> = rec.truth.iter().map(|t| t.tip_mm.to_vec()).collect();
    d.set_item("truth_tip_mm", if tip.is_empty() { PyArray2::zeros(py, [0, 3], false) } else { PyArray2::from_vec2(py, &tip)? })?;
    d.set_item("samples", samples_to_dict(py, &rec)?)?;
    Ok(d)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(scenario_names, m)?)?;
    m.add_function(wrap_pyfunction!(scenario_info, m)?)?;
    m.add_function(wrap_pyfunction!(simulate, m)?)?;
    Ok(())
}
