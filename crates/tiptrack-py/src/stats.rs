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

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(average_chi2_band, m)?)?;
    m.add_function(wrap_pyfunction!(chi2_quantile, m)?)?;
    m.add_function(wrap_pyfunction!(nees, m)?)?;
    Ok(())
}
