//! Studies for Python (`tiptrack sweep`): a scenario point (a scenario with dotted keys set, checked
//! by the simulator's own parser) and the per-seed results of a list of seeds of one point, so that
//! a sweep can hand any chunk of seeds to any worker and get the same numbers back.

use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString};
use tiptrack_eval::montecarlo::{self as engine, Config};
use tiptrack_eval::MethodName;
use tiptrack_sim::{Scenario, SimError};

use crate::errors::ConfigError;
use crate::eval::{eval_err, methods_to_dict, options};
use crate::sim::load_scenario;

/// A Python scalar as a TOML value of the type the resolved scenario has at that key (an integer
/// given for a float key is a float; a float for an integer key must be whole).
fn to_toml(key: &str, v: &Bound<'_, PyAny>, old: Option<&toml::Value>) -> PyResult<toml::Value> {
    let bad = |want: &str| ConfigError::new_err(format!("{key} = {v}: expects {want}"));
    Ok(match old {
        Some(toml::Value::Float(_)) if v.is_instance_of::<PyInt>() || v.is_instance_of::<PyFloat>() => {
            if v.is_instance_of::<PyBool>() {
                return Err(bad("a number"));
            }
            toml::Value::Float(v.extract::<f64>()?)
        }
        Some(toml::Value::Integer(_)) => {
            let x: f64 = if v.is_instance_of::<PyBool>() { return Err(bad("an integer")) } else { v.extract().map_err(|_| bad("an integer"))? };
            if x.fract() != 0.0 || !x.is_finite() {
                return Err(bad("an integer"));
            }
            toml::Value::Integer(x as i64)
        }
        Some(toml::Value::Boolean(_)) => toml::Value::Boolean(v.extract().map_err(|_| bad("true or false"))?),
        Some(toml::Value::String(_)) => toml::Value::String(v.extract().map_err(|_| bad("a string"))?),
        Some(toml::Value::Float(_)) => return Err(bad("a number")),
        Some(_) => return Err(bad("a scalar key (give a key inside this table or array)")),
        // An optional key the resolved scenario leaves out: the parser decides.
        None if v.is_instance_of::<PyBool>() => toml::Value::Boolean(v.extract()?),
        None if v.is_instance_of::<PyInt>() => toml::Value::Integer(v.extract()?),
        None if v.is_instance_of::<PyFloat>() => toml::Value::Float(v.extract()?),
        None if v.is_instance_of::<PyString>() => toml::Value::String(v.extract()?),
        None => return Err(bad("a number, a boolean or a string")),
    })
}

/// The child `p` of a table, or element `p` of an array; `at` is the dotted path down to it.
fn child<'a>(node: &'a mut toml::Value, p: &str, key: &str, at: &str) -> PyResult<&'a mut toml::Value> {
    match node {
        toml::Value::Table(t) => {
            let known = t.keys().cloned().collect::<Vec<_>>().join(", ");
            t.get_mut(p).ok_or_else(|| ConfigError::new_err(format!("unknown scenario key {key:?}: no {at:?} (known there: {known})")))
        }
        toml::Value::Array(a) => {
            let n = a.len();
            let k = p.parse::<usize>().ok().filter(|&k| k < n);
            let why = if n == 0 { "the array there is empty".to_string() } else { format!("give an index 0 to {} (the array there has {n})", n - 1) };
            k.and_then(|k| a.get_mut(k)).ok_or_else(|| ConfigError::new_err(format!("scenario key {key:?}: no {at:?}: {why}")))
        }
        _ => Err(ConfigError::new_err(format!("scenario key {key:?}: {at:?} is inside a value, not a table"))),
    }
}

/// Sets `key` (dotted; an array element by its index, `motion.deflections.0.angle_deg`) in
/// `root`. Returns the known keys beside it when the resolved scenario does not have the key (an
/// optional key, or an unknown one: the parser tells which).
fn set(root: &mut toml::Value, key: &str, v: &Bound<'_, PyAny>) -> PyResult<Option<String>> {
    let parts: Vec<&str> = key.split('.').collect();
    let (last, inner) = parts.split_last().expect("split gives at least one part");
    let mut node = root;
    for i in 0..inner.len() {
        node = child(node, inner[i], key, &parts[..=i].join("."))?;
    }
    if let toml::Value::Table(t) = node {
        if !t.contains_key(*last) {
            let known = t.keys().cloned().collect::<Vec<_>>().join(", ");
            t.insert((*last).to_string(), to_toml(key, v, None)?);
            return Ok(Some(known));
        }
    }
    let slot = child(node, last, key, key)?;
    *slot = to_toml(key, v, Some(slot))?;
    Ok(None)
}

/// The scenario (built-in name, TOML path or TOML text) with each (dotted key, value) set, checked
/// by the simulator's parser and `validate` (an unknown key or an impossible value is a
/// ConfigError naming the key), as its resolved TOML: the point's identity.
#[pyfunction]
fn scenario_point(scenario: &str, overrides: Vec<(String, Bound<'_, PyAny>)>) -> PyResult<String> {
    let base = if scenario.contains('\n') { Scenario::from_toml_str(scenario).map_err(crate::sim::sim_err)? } else { load_scenario(scenario)? };
    let mut root: toml::Value = toml::from_str(&base.to_toml_string()).map_err(|e| ConfigError::new_err(e.to_string()))?;
    let mut absent = Vec::new();
    for (k, v) in &overrides {
        if let Some(known) = set(&mut root, k, v)? {
            absent.push((k, known));
        }
    }
    let text = toml::to_string(&root).map_err(|e| ConfigError::new_err(e.to_string()))?;
    let what = overrides.iter().map(|(k, v)| format!("{k} = {v}")).collect::<Vec<_>>().join(", ");
    let point = Scenario::from_toml_str(&text).map_err(|e| {
        // The parser's message quotes the generated text: name the user's key instead.
        let field = |k: &str| format!("`{}`", k.rsplit('.').next().unwrap_or(k));
        match absent.iter().find(|(k, _)| matches!(&e, SimError::Toml(m) if m.contains(&field(k)))) {
            Some((k, known)) => ConfigError::new_err(format!("unknown scenario key {k:?} (known beside it: {known})")),
            None => ConfigError::new_err(format!("scenario point {what}: {e}")),
        }
    })?;
    Ok(point.to_toml_string())
}

/// Runs each seed of `scenario_toml` (resolved TOML text) through `methods` (None: every method
/// the scenario has the sensors for, and the oracle beside `tiptrack`), one run per seed, with the
/// GIL released. Returns, per seed in the order given, {"seed", "methods": {name: summary, with
/// "rejected"}, "clocks_found": [per online clock, this run: {"sensor", "offset_err_ms",
/// "drift_err_ppm", "offset_sd_ms", "drift_sd_ppm", "converged"}]}: exactly what
/// `montecarlo(..., runs=1, seed)` reports for that seed.
#[pyfunction]
#[pyo3(signature = (scenario_toml, seeds, methods=None, rate_hz=50.0, q_mm2_s3=None, clocks="online"))]
fn montecarlo_seeds<'py>(
    py: Python<'py>,
    scenario_toml: &str,
    seeds: Vec<u64>,
    methods: Option<Vec<String>>,
    rate_hz: f64,
    q_mm2_s3: Option<f64>,
    clocks: &str,
) -> PyResult<Bound<'py, PyList>> {
    let sc = Scenario::from_toml_str(scenario_toml).map_err(crate::sim::sim_err)?;
    let mut names = methods.map(|m| m.iter().map(|n| MethodName::parse(n).map_err(|e| ConfigError::new_err(e.to_string()))).collect::<PyResult<Vec<_>>>()).transpose()?;
    let opts = options(rate_hz, q_mm2_s3, clocks)?;
    let runs = py.detach(|| {
        seeds
            .iter()
            .map(|&seed| {
                let mut cfg = Config::new(sc.clone(), 1, seed);
                cfg.options = opts.clone();
                cfg.methods = names.clone();
                let mc = engine::run(&cfg, &|_, _| {})?;
                // The methods the first run found applicable hold for every seed of the point.
                names.get_or_insert_with(|| mc.methods.iter().filter(|m| m.name != "oracle").map(|m| m.method).collect());
                Ok(mc)
            })
            .collect::<Result<Vec<_>, _>>()
    })
    .map_err(eval_err)?;
    let out = PyList::empty(py);
    for mc in &runs {
        let d = PyDict::new(py);
        d.set_item("seed", mc.seed)?;
        d.set_item("methods", methods_to_dict(py, mc)?)?;
        let cl = PyList::empty(py);
        for c in &mc.clocks {
            // One run: the RMS over runs is this run's error's size.
            let x = PyDict::new(py);
            x.set_item("sensor", &c.sensor)?;
            x.set_item("offset_err_ms", c.offset_rmse_ms)?;
            x.set_item("offset_sd_ms", c.offset_sd_ms)?;
            x.set_item("drift_err_ppm", c.drift_rmse_ppm)?;
            x.set_item("drift_sd_ppm", c.drift_sd_ppm)?;
            x.set_item("converged", c.converged_runs == 1)?;
            cl.append(x)?;
        }
        d.set_item("clocks_found", cl)?;
        out.append(d)?;
    }
    Ok(out)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(scenario_point, m)?)?;
    m.add_function(wrap_pyfunction!(montecarlo_seeds, m)?)?;
    Ok(())
}
