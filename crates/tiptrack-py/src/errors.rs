//! The exception hierarchy, declared once, and the mapping from engine errors to it.

use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use tiptrack_core::calib::CalibError;
use tiptrack_core::{FilterError, TrackerError};

create_exception!(_tiptrack, TiptrackError, PyValueError, "Base class of every tiptrack error.");
create_exception!(_tiptrack, InvalidInputError, TiptrackError, "An input value was refused (NaN, non-symmetric or non-positive-definite covariance, ...); nothing changed.");
create_exception!(_tiptrack, DimensionError, InvalidInputError, "An array has the wrong shape for the state or measurement.");
create_exception!(_tiptrack, TimeOrderError, InvalidInputError, "A timestamp is a duplicate or goes backwards beyond the stated policy.");
create_exception!(_tiptrack, NumericalError, TiptrackError, "A filter step failed numerically (e.g. innovation covariance not positive definite); nothing changed.");
create_exception!(_tiptrack, ConfigError, TiptrackError, "A configuration contradicts itself or has a bad value.");
create_exception!(_tiptrack, CalibrationError, TiptrackError, "A calibration cannot be computed from these data (too little or the wrong motion, too few or collinear points, no convergence); the message says what is missing and how much is needed.");

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("TiptrackError", py.get_type::<TiptrackError>())?;
    m.add("InvalidInputError", py.get_type::<InvalidInputError>())?;
    m.add("DimensionError", py.get_type::<DimensionError>())?;
    m.add("TimeOrderError", py.get_type::<TimeOrderError>())?;
    m.add("NumericalError", py.get_type::<NumericalError>())?;
    m.add("ConfigError", py.get_type::<ConfigError>())?;
    m.add("CalibrationError", py.get_type::<CalibrationError>())?;
    Ok(())
}

/// Engine error → specific Python exception. A newtype because of the orphan rule.
pub struct PyEngineErr(pub PyErr);

impl From<PyEngineErr> for PyErr {
    fn from(e: PyEngineErr) -> PyErr {
        e.0
    }
}

/// The exception class for a filter error, raised with `msg`.
fn filter_exception(e: &FilterError, msg: String) -> PyErr {
    match e {
        FilterError::InnovationNotPositiveDefinite { .. } | FilterError::CovarianceNotPositiveDefinite | FilterError::ModeLikelihoodsVanished
        | FilterError::NonFiniteModeProbabilities { .. } => {
            NumericalError::new_err(msg)
        }
        FilterError::BadTransitionRates(_) | FilterError::BadModeProbabilities { .. } | FilterError::BadParameter { .. } => {
            ConfigError::new_err(msg)
        }
        FilterError::NonFinite { .. } | FilterError::NonFiniteEntry { .. } | FilterError::NotSymmetric { .. } | FilterError::NotPositiveDefinite { .. } => {
            InvalidInputError::new_err(msg)
        }
    }
}

impl From<FilterError> for PyEngineErr {
    fn from(e: FilterError) -> Self {
        PyEngineErr(filter_exception(&e, e.to_string()))
    }
}

impl From<TrackerError> for PyEngineErr {
    fn from(e: TrackerError) -> Self {
        let msg = e.to_string();
        PyEngineErr(match &e {
            TrackerError::TimeWentBackwards { .. } | TrackerError::DuplicateTimestamp { .. } => TimeOrderError::new_err(msg),
            TrackerError::Filter { source, .. } => filter_exception(source, msg),
            TrackerError::Invalid { .. } | TrackerError::Gated { .. } => InvalidInputError::new_err(msg),
        })
    }
}

/// Bad arrays keep their usual classes; what the data cannot support is a CalibrationError.
impl From<CalibError> for PyEngineErr {
    fn from(e: CalibError) -> Self {
        let msg = e.to_string();
        PyEngineErr(match &e {
            CalibError::LengthMismatch { .. } => DimensionError::new_err(msg),
            CalibError::NonFinite { .. } | CalibError::NotRigid { .. } => InvalidInputError::new_err(msg),
            CalibError::TimeNotIncreasing { .. } => TimeOrderError::new_err(msg),
            CalibError::BadParameter { .. } => ConfigError::new_err(msg),
            _ => CalibrationError::new_err(msg),
        })
    }
}

pub type EngineResult<T> = Result<T, PyEngineErr>;

pub fn dim_err(what: &str, want: String, got: String) -> PyErr {
    DimensionError::new_err(format!("{what} must have shape {want}, got {got}"))
}

/// `a` as a numpy array of `dtype` if its dtype's kind is one of `kinds` (e.g. "iu"), converting
/// it; otherwise `refused(dtype)` as the error.
fn converted<'py>(py: Python<'py>, a: &Bound<'py, PyAny>, kinds: &str, dtype: &str, refused: impl Fn(&Bound<'py, PyAny>) -> String) -> PyResult<Bound<'py, PyAny>> {
    let arr = py.import("numpy")?.call_method1("asarray", (a,))?;
    let given = arr.getattr("dtype")?;
    let kind: String = given.getattr("kind")?.extract()?;
    if kind.len() != 1 || !kinds.contains(kind.as_str()) {
        return Err(InvalidInputError::new_err(refused(&given)));
    }
    arr.call_method1("astype", (dtype,))
}

fn shape_err(what: &str, want: &str, arr: &Bound<'_, PyAny>) -> PyErr {
    dim_err(what, want.into(), arr.getattr("shape").map(|s| s.to_string()).unwrap_or_default())
}

/// `a` as int64 nanoseconds: any integer array (int32, uint64, a list) is taken; floats are
/// refused naming the dtype (seconds passed for nanoseconds is the usual mistake).
pub fn int64_array<'py>(py: Python<'py>, what: &str, a: &Bound<'py, PyAny>) -> PyResult<numpy::PyReadonlyArray1<'py, i64>> {
    if let Ok(arr) = a.extract::<numpy::PyReadonlyArray1<'py, i64>>() {
        return Ok(arr);
    }
    let arr = converted(py, a, "iu", "int64", |d| {
        format!("{what} must be integer nanoseconds (any integer dtype), got dtype {d}: e.g. np.round(t_s * 1e9).astype(np.int64)")
    })?;
    arr.extract().map_err(|_| shape_err(what, "(n,)", &arr))
}

/// `a` as a float64 matrix: float32 or integer arrays (and nested lists) are converted.
pub fn float64_array2<'py>(py: Python<'py>, what: &str, a: &Bound<'py, PyAny>) -> PyResult<numpy::PyReadonlyArray2<'py, f64>> {
    if let Ok(arr) = a.extract::<numpy::PyReadonlyArray2<'py, f64>>() {
        return Ok(arr);
    }
    let arr = converted(py, a, "fiu", "float64", |d| format!("{what} must be numbers, got dtype {d}"))?;
    arr.extract().map_err(|_| shape_err(what, "(n, m)", &arr))
}
