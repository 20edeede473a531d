//! What an update did, as a Python object (arrays made on access).

use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;
use tiptrack_core::filters::Update;

#[pyclass(module = "tiptrack._tiptrack", frozen)]
pub struct UpdateInfo {
    #[pyo3(get)]
    pub nis: f64,
    #[pyo3(get)]
    log_likelihood: f64,
    m: usize,
    n: usize,
    innovation: Vec<f64>,
    innovation_cov: Vec<f64>,
    gain: Vec<f64>,
    h: Vec<f64>,
}

fn rowmajor<const R: usize, const C: usize>(m: &tiptrack_core::Matrix<R, C>) -> Vec<f64> {
    (0..R).flat_map(|i| (0..C).map(move |j| m[(i, j)])).collect()
}

impl UpdateInfo {
    pub fn from_update<const N: usize, const M: usize>(u: &Update<N, M>) -> Self {
        UpdateInfo {
            nis: u.nis,
            log_likelihood: u.log_likelihood,
            m: M,
            n: N,
            innovation: u.innovation.as_slice().to_vec(),
            innovation_cov: rowmajor(&u.innovation_cov),
            gain: rowmajor(&u.gain),
            h: rowmajor(&u.h),
        }
    }
}

fn arr2<'py>(py: Python<'py>, r: usize, c: usize, d: &[f64]) -> Bound<'py, PyArray2<f64>> {
    PyArray2::from_owned_array(py, numpy::ndarray::Array2::from_shape_vec((r, c), d.to_vec()).expect("shape"))
}

#[pymethods]
impl UpdateInfo {
    /// Innovation ν = z − h(x̂⁻).
    #[getter]
    fn innovation<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.innovation)
    }
    /// Innovation covariance S.
    #[getter(S)]
    fn s<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        arr2(py, self.m, self.m, &self.innovation_cov)
    }
    /// Gain K.
    #[getter(K)]
    fn k<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        arr2(py, self.n, self.m, &self.gain)
    }
    /// The (effective) measurement matrix H used.
    #[getter(H)]
    fn h<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        arr2(py, self.m, self.n, &self.h)
    }
    fn __repr__(&self) -> String {
        format!("UpdateInfo(nis={:.4}, log_likelihood={:.4})", self.nis, self.log_likelihood)
    }
}
