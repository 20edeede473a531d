//! `ClockEstimator`: the engine's online clock offset/drift estimator (clock_estimation), fed
//! message by message in arrival order. Thin: conversion and error mapping only.

use crate::convert::{matrix, vector};
use crate::errors::{ConfigError, InvalidInputError, TimeOrderError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use tiptrack_core::clock_estimation::{ClockError, ClockEstimator as Engine, ClockEstimatorConfig};
use tiptrack_core::Matrix;

fn engine(e: ClockError) -> PyErr {
    let msg = e.to_string();
    match e {
        ClockError::TimeNotIncreasing { .. } => TimeOrderError::new_err(msg),
        ClockError::BadParameter { .. } => ConfigError::new_err(msg),
        ClockError::UnknownSensor { .. } => InvalidInputError::new_err(msg),
        ClockError::NonFinite { .. } | ClockError::BadCovariance { .. } => InvalidInputError::new_err(msg),
    }
}

/// Online clock offset and drift of each sensor against the reference sensor, found from the
/// motion itself. Times are integer ns (reference clock for `push_reference`, each sensor's
/// own clock for `update`); positions in mm in the reference frame; R in mm².
#[pyclass(module = "tiptrack._tiptrack")]
pub struct ClockEstimator {
    inner: Engine,
    names: Vec<String>,
}

impl ClockEstimator {
    fn index(&self, sensor: &Bound<'_, PyAny>) -> PyResult<usize> {
        if let Ok(i) = sensor.extract::<usize>() {
            return Ok(i);
        }
        let name: String = sensor.extract().map_err(|_| InvalidInputError::new_err("sensor must be a name or an index"))?;
        self.names.iter().position(|n| *n == name).ok_or_else(|| InvalidInputError::new_err(format!("clock estimator: no sensor '{name}' (sensors: {:?})", self.names)))
    }
}

#[pymethods]
impl ClockEstimator {
    #[new]
    #[pyo3(signature = (sensors, R, reference_R, *, prior_offset_ns=0, prior_offset_sd_ns=100_000_000, jitter_ns=500_000, max_wait_ns=500_000_000))]
    #[allow(non_snake_case, clippy::too_many_arguments)]
    fn new(
        sensors: Vec<String>,
        R: &Bound<'_, PyAny>,
        reference_R: &Bound<'_, PyAny>,
        prior_offset_ns: i64,
        prior_offset_sd_ns: i64,
        jitter_ns: i64,
        max_wait_ns: i64,
    ) -> PyResult<Self> {
        if sensors.is_empty() {
            return Err(ConfigError::new_err("clock estimator: no sensors"));
        }
        let r: Matrix<3, 3> = matrix("R", R)?;
        let reference_r: Matrix<3, 3> = matrix("reference_R", reference_R)?;
        let names: Vec<&str> = sensors.iter().map(String::as_str).collect();
        let mut config = ClockEstimatorConfig::new(&names, r, reference_r);
        for (_, c) in &mut config.sensors {
            c.prior_offset_ms = prior_offset_ns as f64 * 1e-6;
            c.prior_offset_sd_ms = prior_offset_sd_ns as f64 * 1e-6;
            c.jitter_ms = jitter_ns as f64 * 1e-6;
        }
        config.max_wait_ns = max_wait_ns;
        let inner = Engine::new(config).map_err(engine)?;
        Ok(Self { inner, names: sensors })
    }

    /// A reference sample: time on the reference clock (ns, increasing), position (3,) mm.
    fn push_reference(&mut self, t_ns: i64, z: &Bound<'_, PyAny>) -> PyResult<()> {
        let z = vector::<3>("z", z)?;
        self.inner.push_reference(t_ns, &z).map_err(engine)
    }

    /// A sample of `sensor` (name or index) at its own time (ns, increasing per sensor).
    #[pyo3(signature = (sensor, t_sensor_ns, z, R=None))]
    #[allow(non_snake_case)]
    fn update(&mut self, sensor: &Bound<'_, PyAny>, t_sensor_ns: i64, z: &Bound<'_, PyAny>, R: Option<&Bound<'_, PyAny>>) -> PyResult<()> {
        let s = self.index(sensor)?;
        let z = vector::<3>("z", z)?;
        let r: Option<Matrix<3, 3>> = R.map(|r| matrix("R", r)).transpose()?;
        self.inner.update(s, t_sensor_ns, &z, r.as_ref()).map_err(engine)
    }

    /// Processes every waiting sample (end of a recording).
    fn flush(&mut self) {
        self.inner.flush();
    }

    /// The sensor's estimate: offset t_sensor − t_ref (ns) at `epoch_ns` (reference clock),
    /// drift (dimensionless), 1σ of both, `converged`, seconds of motion used, sample counts.
    fn estimate<'py>(&self, py: Python<'py>, sensor: &Bound<'_, PyAny>) -> PyResult<Bound<'py, PyDict>> {
        let s = self.index(sensor)?;
        let e = self.inner.estimate(s).ok_or_else(|| engine(ClockError::UnknownSensor { index: s, count: self.names.len() }))?;
        let d = PyDict::new(py);
        d.set_item("offset_ns", e.clock.offset_ns)?;
        d.set_item("offset_sd_ns", e.offset_sd_ns)?;
        d.set_item("drift", e.clock.drift)?;
        d.set_item("drift_sd", e.drift_sd)?;
        d.set_item("epoch_ns", e.clock.epoch_ns)?;
        d.set_item("converged", e.converged)?;
        d.set_item("motion_s", e.motion_s)?;
        let c = PyDict::new(py);
        c.set_item("updated", e.counts.updated)?;
        c.set_item("still", e.counts.still)?;
        c.set_item("no_reference", e.counts.no_reference)?;
        c.set_item("gated", e.counts.gated)?;
        c.set_item("resets", e.counts.resets)?;
        c.set_item("pending", e.pending)?;
        d.set_item("counts", c)?;
        Ok(d)
    }

    /// Sensor time `t_sensor_ns` of `sensor` on the reference clock, by the current estimate.
    fn to_reference(&self, sensor: &Bound<'_, PyAny>, t_sensor_ns: i64) -> PyResult<i64> {
        let s = self.index(sensor)?;
        Ok(self.inner.estimate(s).expect("index checked").clock.to_reference(t_sensor_ns))
    }

    #[getter]
    fn sensors(&self) -> Vec<String> {
        self.names.clone()
    }

    fn __repr__(&self) -> String {
        format!("ClockEstimator(sensors={:?})", self.names)
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<ClockEstimator>()
}
