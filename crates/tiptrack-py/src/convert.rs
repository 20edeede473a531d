//! numpy ↔ nalgebra at the boundary, with the shape named in every error.

use crate::errors::dim_err;
use numpy::{PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use tiptrack_core::{Matrix, Vector};

pub fn vector<const N: usize>(what: &str, a: &Bound<'_, PyAny>) -> PyResult<Vector<N>> {
    if let Ok(arr) = a.extract::<PyReadonlyArray1<'_, f64>>() {
        let s = arr.as_slice().map_err(|_| dim_err(what, format!("({N},) contiguous"), "a strided array".into()))?;
        if s.len() != N {
            return Err(dim_err(what, format!("({N},)"), format!("({},)", s.len())));
        }
        return Ok(Vector::<N>::from_column_slice(s));
    }
    let v: Vec<f64> = a.extract().map_err(|_| dim_err(what, format!("({N},) float"), a.get_type().to_string()))?;
    if v.len() != N {
        return Err(dim_err(what, format!("({N},)"), format!("({},)", v.len())));
    }
    Ok(Vector::<N>::from_column_slice(&v))
}

pub fn dyn_vector(what: &str, a: &Bound<'_, PyAny>) -> PyResult<Vec<f64>> {
    if let Ok(arr) = a.extract::<PyReadonlyArray1<'_, f64>>() {
        return Ok(arr.as_array().to_vec());
    }
    a.extract::<Vec<f64>>().map_err(|_| dim_err(what, "(n,) float".into(), a.get_type().to_string()))
}

pub fn matrix<const R: usize, const C: usize>(what: &str, a: &Bound<'_, PyAny>) -> PyResult<Matrix<R, C>> {
    let arr: PyReadonlyArray2<'_, f64> =
        a.extract().map_err(|_| dim_err(what, format!("({R}, {C}) float64 array"), a.get_type().to_string()))?;
    let sh = arr.shape();
    if sh != [R, C] {
        return Err(dim_err(what, format!("({R}, {C})"), format!("({}, {})", sh[0], sh[1])));
    }
    let v = arr.as_array();
    Ok(Matrix::<R, C>::from_fn(|i, j| v[[i, j]]))
}

/// A 2-D array's shape and row-major data.
pub fn dyn_matrix(what: &str, a: &Bound<'_, PyAny>) -> PyResult<(usize, usize, Vec<f64>)> {
    let arr: PyReadonlyArray2<'_, f64> =
        a.extract().map_err(|_| dim_err(what, "(r, c) float64 array".into(), a.get_type().to_string()))?;
    let sh = arr.shape();
    Ok((sh[0], sh[1], arr.as_array().iter().copied().collect()))
}

pub fn to_py_vec<'py, const N: usize>(py: Python<'py>, v: &Vector<N>) -> Bound<'py, PyArray1<f64>> {
    PyArray1::from_slice(py, v.as_slice())
}

pub fn to_py_mat<'py, const R: usize, const C: usize>(py: Python<'py>, m: &Matrix<R, C>) -> Bound<'py, PyArray2<f64>> {
    let rows: Vec<Vec<f64>> = (0..R).map(|i| (0..C).map(|j| m[(i, j)]).collect()).collect();
    PyArray2::from_vec2(py, &rows).expect("rows have equal length")
}

pub fn fixed_from_rowmajor<const R: usize, const C: usize>(data: &[f64]) -> Matrix<R, C> {
    Matrix::<R, C>::from_fn(|i, j| data[i * C + j])
}
