//! Consistency statistics for Python.

use crate::convert::{dyn_matrix, dyn_vector};
use crate::errors::{dim_err, NumericalError};
use pyo3::prelude::*;
use tiptrack_core::stats;

/// Two-sided band (lo, hi) for the average of `runs` χ²(`dof`) values, e.g. ANEES over M runs.
#[pyfunction]
#[pyo3(signature = (runs, dof, confidence=0.95))]
fn average_chi2_band(runs: usize, dof: usize, confidence: f64) -> PyResult<(f64, f64)> {
    if runs == 0 || dof == 0 || !(confidence > 0.0 && confidence < 1.0) {
        return Err(crate::errors::ConfigError::new_err("need runs ≥ 1, dof ≥ 1 and 0 < confidence < 1"));
    }
    Ok(stats::average_chi2_band(runs, dof, confidence))
}

/// χ²(dof) quantile.
#[pyfunction]
fn chi2_quantile(p: f64, dof: f64) -> PyResult<f64> {
    if !(p > 0.0 && p < 1.0 && dof > 0.0) {
        return Err(crate::errors::ConfigError::new_err("need 0 < p < 1 and dof > 0"));
    }
    Ok(stats::chi2_quantile(p, dof))
}

/// Student-t(nu) quantile (the confidence bands of a study's means over seeds).
#[pyfunction]
fn student_t_quantile(p: f64, nu: f64) -> PyResult<f64> {
    if !(p > 0.0 && p < 1.0 && nu > 0.0) {
        return Err(crate::errors::ConfigError::new_err("need 0 < p < 1 and nu > 0"));
    }
    Ok(stats::student_t_quantile(p, nu))
}

/// NEES e' P⁻¹ e (unnormalised; mean n for a consistent estimator).
#[pyfunction]
#[allow(non_snake_case)]
fn nees(err: &Bound<'_, PyAny>, P: &Bound<'_, PyAny>) -> PyResult<f64> {
    let e = dyn_vector("err", err)?;
    let (r, c, p) = dyn_matrix("P", P)?;
    if r != e.len() || c != e.len() {
        return Err(dim_err("P", format!("({0}, {0})", e.len()), format!("({r}, {c})")));
    }
    let pm = nalgebra::DMatrix::from_row_slice(r, c, &p);
    let ch = nalgebra::Cholesky::new(pm).ok_or_else(|| NumericalError::new_err("P is not positive definite"))?;
    let ev = nalgebra::DVector::from_column_slice(&e);
    Ok(ev.dot(&ch.solve(&ev)))
}

/// Batch-means test that the mean of a NEES series (in time order: per time, the NEES averaged
/// over runs) is `dof`, respecting its correlation in time. Returns a dict ("mean", "band",
/// "p_value", "consistent", "batches", "batch_len", "corr_time", "short_blocks"), or None for a
/// series too short (fewer than 20 finite values) or constant.
#[pyfunction]
#[pyo3(signature = (nees, dof, confidence=0.95))]
fn batch_nees_test<'py>(py: Python<'py>, nees: Vec<f64>, dof: usize, confidence: f64) -> PyResult<Option<Bound<'py, pyo3::types::PyDict>>> {
    if dof == 0 || !(confidence > 0.0 && confidence < 1.0) {
        return Err(crate::errors::ConfigError::new_err("need dof ≥ 1 and 0 < confidence < 1"));
    }
    let Some(b) = stats::batch_nees_test(&nees, dof, confidence) else { return Ok(None) };
    let d = pyo3::types::PyDict::new(py);
    d.set_item("mean", b.mean)?;
    d.set_item("band", (b.band.0, b.band.1))?;
    d.set_item("p_value", b.p_value)?;
    d.set_item("consistent", b.consistent)?;
    d.set_item("batches", b.batches)?;
    d.set_item("batch_len", b.batch_len)?;
    d.set_item("corr_time", b.corr_time)?;
    d.set_item("short_blocks", b.short_blocks)?;
    Ok(Some(d))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(batch_nees_test, m)?)?;
    m.add_function(wrap_pyfunction!(average_chi2_band, m)?)?;
    m.add_function(wrap_pyfunction!(chi2_quantile, m)?)?;
    m.add_function(wrap_pyfunction!(student_t_quantile, m)?)?;
    m.add_function(wrap_pyfunction!(nees, m)?)?;
    Ok(())
}
