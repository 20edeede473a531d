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
    // Row-major, in fixed arrays sized for the largest state (9) and measurement (6): one update
    // per cycle should not cost four heap allocations.
    innovation: [f64; MAX_M],
    innovation_cov: [f64; MAX_M * MAX_M],
    gain: [f64; MAX_N * MAX_M],
    h: [f64; MAX_M * MAX_N],
}

const MAX_N: usize = 9;
const MAX_M: usize = 6;

fn rowmajor<const R: usize, const C: usize, const L: usize>(m: &tiptrack_core::Matrix<R, C>) -> [f64; L] {
    let mut out = [0.0; L];
    for i in 0..R {
        for j in 0..C {
            out[i * C + j] = m[(i, j)];
        }
    }
    out
}

impl UpdateInfo {
    pub fn from_update<const N: usize, const M: usize>(u: &Update<N, M>) -> Self {
        UpdateInfo {
            nis: u.nis,
            log_likelihood: u.log_likelihood,
            m: M,
            n: N,
            innovation: rowmajor(&u.innovation),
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
        PyArray1::from_slice(py, &self.innovation[..self.m])
    }
    /// Innovation covariance S.
    #[getter(S)]
    fn s<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        arr2(py, self.m, self.m, &self.innovation_cov[..self.m * self.m])
    }
    /// Gain K.
    #[getter(K)]
    fn k<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        arr2(py, self.n, self.m, &self.gain[..self.n * self.m])
    }
    /// The (effective) measurement matrix H used.
    #[getter(H)]
    fn h<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        arr2(py, self.m, self.n, &self.h[..self.m * self.n])
    }
    fn __repr__(&self) -> String {
        format!("UpdateInfo(nis={:.4}, log_likelihood={:.4})", self.nis, self.log_likelihood)
    }
}
