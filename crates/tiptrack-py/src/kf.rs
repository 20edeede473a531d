//! `KalmanFilter` for Python: any state size in {1, 2, 3, 4, 6, 9}, measurement size in {1, 2, 3, 6}.
//!
//! The engine filter is fixed-size; this wrapper picks the instantiation from the shapes given.

use crate::convert::{dyn_matrix, fixed_from_rowmajor, matrix, to_py_mat, to_py_vec};
use crate::errors::{dim_err, EngineResult, NumericalError};
use crate::models::AnyModel;
use crate::update::UpdateInfo;
use numpy::{PyArray1, PyArray2, PyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;
use tiptrack_core::filters::{check_covariance, check_finite, check_finite_matrix, KalmanFilter as Kf};
use tiptrack_core::models::MotionModel;
use tiptrack_core::{Matrix, Nanos, Vector};

/// A measurement model stored as (m, n, row-major H) and (m, row-major R).
#[derive(Clone)]
pub struct StoredMeasurement {
    pub m: usize,
    /// H = [I₃ 0]: the structured position update applies.
    pub is_position: bool,
    pub h: Vec<f64>,
    pub r: Vec<f64>,
}

pub struct Inner<const N: usize> {
    pub kf: Kf<N>,
    pub f: Option<Matrix<N, N>>,
    pub q: Option<Matrix<N, N>>,
    pub model: Option<Box<dyn MotionModel<N>>>,
    pub meas: Option<StoredMeasurement>,
}

impl<const N: usize> Inner<N> {
    fn predict(&mut self, dt_ns: Option<Nanos>, f: Option<&Bound<'_, PyAny>>, q: Option<&Bound<'_, PyAny>>) -> PyResult<()> {
        if let (Some(dt), Some(model)) = (dt_ns, self.model.as_ref()) {
            if f.is_some() || q.is_some() {
                return Err(crate::errors::ConfigError::new_err("give either dt_ns (with the filter's model) or F and Q, not both"));
            }
            self.kf.predict_model(model.as_ref(), dt);
            return Ok(());
        }
        let f = match f {
            Some(f) => matrix::<N, N>("F", f)?,
            None => self.f.ok_or_else(|| crate::errors::ConfigError::new_err("predict needs dt_ns and a model, or F and Q"))?,
        };
        let q = match q {
            Some(q) => matrix::<N, N>("Q", q)?,
            None => self.q.ok_or_else(|| crate::errors::ConfigError::new_err("predict needs Q"))?,
        };
        check_finite_matrix("F", &f).map_err(crate::errors::PyEngineErr::from)?;
        check_finite_matrix("Q", &q).map_err(crate::errors::PyEngineErr::from)?;
        self.kf.predict(&f, &q);
        Ok(())
    }

    fn update(&mut self, z: &[f64], h: Option<&Bound<'_, PyAny>>, r: Option<&Bound<'_, PyAny>>) -> PyResult<UpdateInfo> {
        let m = z.len();
        let given_h = h.map(|h| shaped("H", h, m, N)).transpose()?;
        let given_r = r.map(|r| shaped("R", r, m, m)).transpose()?;
        let stored = match &self.meas {
            Some(s) if s.m == m => Some(s),
            Some(s) if given_h.is_none() || given_r.is_none() => return Err(dim_err("z", format!("({},)", s.m), format!("({m},)"))),
            _ => None,
        };
        let h = match (&given_h, stored) {
            (Some(h), _) => h.as_slice(),
            (None, Some(s)) => s.h.as_slice(),
            (None, None) => return Err(crate::errors::ConfigError::new_err("update needs H (none stored on the filter)")),
        };
        // A stored R was checked when it was stored.
        let (r, check_r) = match (&given_r, stored) {
            (Some(r), _) => (r.as_slice(), true),
            (None, Some(s)) => (s.r.as_slice(), false),
            (None, None) => return Err(crate::errors::ConfigError::new_err("update needs R (none stored on the filter)")),
        };
        let kf = &mut self.kf;
        if given_h.is_none() && stored.is_some_and(|s| s.is_position) {
            return update_position(kf, z, r, check_r).map_err(PyErr::from);
        }
        let res = match m {
            1 => update_m::<N, 1>(kf, z, h, r, check_r),
            2 => update_m::<N, 2>(kf, z, h, r, check_r),
            3 => update_m::<N, 3>(kf, z, h, r, check_r),
            6 => update_m::<N, 6>(kf, z, h, r, check_r),
            _ => return Err(dim_err("z", "(1|2|3|6,)".into(), format!("({m},)"))),
        };
        res.map_err(PyErr::from)
    }
}

fn update_m<const N: usize, const M: usize>(kf: &mut Kf<N>, z: &[f64], h: &[f64], r: &[f64], check_r: bool) -> EngineResult<UpdateInfo> {
    let z = Vector::<M>::from_column_slice(z);
    check_finite("measurement z", z.as_slice())?;
    let h = fixed_from_rowmajor::<M, N>(h);
    check_finite_matrix("H", &h)?;
    let r = fixed_from_rowmajor::<M, M>(r);
    if check_r {
        check_covariance("measurement covariance R", &r)?;
    }
    let up = kf.update(&z, &h, &r)?;
    Ok(UpdateInfo::from_update(&up))
}

fn update_position<const N: usize>(kf: &mut Kf<N>, z: &[f64], r: &[f64], check_r: bool) -> EngineResult<UpdateInfo> {
    let z = Vector::<3>::from_column_slice(z);
    check_finite("measurement z", z.as_slice())?;
    let r = fixed_from_rowmajor::<3, 3>(r);
    if check_r {
        check_covariance("measurement covariance R", &r)?;
    }
    Ok(UpdateInfo::from_update(&kf.update_position(&z, &r)?))
}

/// A 2-D array of the given shape, row-major.
fn shaped(what: &str, a: &Bound<'_, PyAny>, rows: usize, cols: usize) -> PyResult<Vec<f64>> {
    let (r, c, d) = dyn_matrix(what, a)?;
    if r != rows || c != cols {
        return Err(dim_err(what, format!("({rows}, {cols})"), format!("({r}, {c})")));
    }
    Ok(d)
}

/// R stored on a filter must be a finite, symmetric, positive-definite m×m matrix.
fn check_stored_r(m: usize, r: &[f64]) -> PyResult<()> {
    let rm = nalgebra::DMatrix::from_row_slice(m, m, r);
    let bad = |msg: &str| crate::errors::InvalidInputError::new_err(format!("measurement covariance R {msg}"));
    if r.iter().any(|v| !v.is_finite()) {
        return Err(bad("contains a non-finite value"));
    }
    if (&rm - rm.transpose()).abs().max() > 1e-9 * rm.abs().max() {
        return Err(bad("is not symmetric"));
    }
    if nalgebra::Cholesky::new(rm).is_none() {
        return Err(bad("is not positive definite"));
    }
    Ok(())
}

macro_rules! sizes {
    ($($v:ident = $n:literal),*) => {
        pub enum AnyKf { $($v(Inner<$n>)),* }
        macro_rules! with_kf {
            ($e:expr, $k:ident => $body:expr) => { match $e { $(AnyKf::$v($k) => $body),* } };
        }
        fn build(x: &[f64], p: &Bound<'_, PyAny>) -> PyResult<AnyKf> {
            match x.len() {
                $($n => {
                    let p = matrix::<$n, $n>("P", p)?;
                    check_covariance("P", &p).map_err(crate::errors::PyEngineErr::from)?;
                    let x = Vector::<$n>::from_column_slice(x);
                    check_finite("x", x.as_slice()).map_err(crate::errors::PyEngineErr::from)?;
                    Ok(AnyKf::$v(Inner { kf: Kf::new(x, p), f: None, q: None, model: None, meas: None }))
                })*
                n => Err(dim_err("x", "(1|2|3|4|6|9,)".into(), format!("({n},)"))),
            }
        }
    };
}
sizes!(K1 = 1, K2 = 2, K3 = 3, K4 = 4, K6 = 6, K9 = 9);

/// Linear Kalman filter with the Joseph-form update.
///
/// Either give `model` (then `predict(dt_ns)`), or `F` and `Q` (then `predict()`), or pass F and Q
/// to each `predict`. `H` and `R` given here are used by `update(z)` unless others are passed.
#[pyclass(module = "tiptrack._tiptrack")]
pub struct KalmanFilter {
    inner: AnyKf,
}

#[pymethods]
impl KalmanFilter {
    #[new]
    #[pyo3(signature = (x, P, *, model=None, F=None, Q=None, H=None, R=None))]
    #[allow(non_snake_case)]
    fn new(
        x: &Bound<'_, PyAny>,
        P: &Bound<'_, PyAny>,
        model: Option<&Bound<'_, PyAny>>,
        F: Option<&Bound<'_, PyAny>>,
        Q: Option<&Bound<'_, PyAny>>,
        H: Option<&Bound<'_, PyAny>>,
        R: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let xv = crate::convert::dyn_vector("x", x)?;
        let mut inner = build(&xv, P)?;
        let model = model.map(AnyModel::extract).transpose()?;
        let meas = match (H, R) {
            (Some(h), Some(r)) => {
                let (m, n, hd) = dyn_matrix("H", h)?;
                if n != xv.len() {
                    return Err(dim_err("H", format!("(m, {})", xv.len()), format!("({m}, {n})")));
                }
                let (r1, r2, rd) = dyn_matrix("R", r)?;
                if r1 != m || r2 != m {
                    return Err(dim_err("R", format!("({m}, {m})"), format!("({r1}, {r2})")));
                }
                check_stored_r(m, &rd)?;
                let n = xv.len();
                let is_position = m == 3 && n >= 3 && (0..3).all(|i| (0..n).all(|j| hd[i * n + j] == if i == j { 1.0 } else { 0.0 }));
                Some(StoredMeasurement { m, is_position, h: hd, r: rd })
            }
            (None, None) => None,
            _ => return Err(crate::errors::ConfigError::new_err("give H and R together")),
        };
        with_kf!(&mut inner, k => {
            if let Some(m) = &model { k.model = Some(m.as_dyn()?); }
            if let Some(f) = F { k.f = Some(matrix("F", f)?); }
            if let Some(q) = Q { k.q = Some(matrix("Q", q)?); }
            k.meas = meas;
        });
        Ok(Self { inner })
    }

    #[getter]
    fn dim(&self) -> usize {
        with_kf!(&self.inner, k => k.kf.x.len())
    }

    /// State estimate x.
    #[getter]
    fn x<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        with_kf!(&self.inner, k => to_py_vec(py, &k.kf.x))
    }

    /// State covariance P.
    #[getter(P)]
    fn p<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        with_kf!(&self.inner, k => to_py_mat(py, &k.kf.p))
    }

    /// Predict over `dt_ns` with the filter's model, or with F and Q (given here or stored).
    #[pyo3(signature = (dt_ns=None, F=None, Q=None))]
    #[allow(non_snake_case)]
    fn predict(&mut self, dt_ns: Option<Nanos>, F: Option<&Bound<'_, PyAny>>, Q: Option<&Bound<'_, PyAny>>) -> PyResult<()> {
        with_kf!(&mut self.inner, k => k.predict(dt_ns, F, Q))
    }

    /// Update with measurement `z` (H and R given here or stored). Returns the update's diagnostics.
    /// On error the filter is unchanged.
    #[pyo3(signature = (z, H=None, R=None))]
    #[allow(non_snake_case)]
    fn update(&mut self, z: &Bound<'_, PyAny>, H: Option<&Bound<'_, PyAny>>, R: Option<&Bound<'_, PyAny>>) -> PyResult<UpdateInfo> {
        let z = crate::convert::dyn_vector("z", z)?;
        with_kf!(&mut self.inner, k => k.update(&z, H, R))
    }

    /// Runs predict(dt) + update(z) for every row in one call: `t_ns` (n,) int64 increasing,
    /// `z` (n, m). The first row only updates. Needs a model and stored H, R.
    /// Returns (x (n, dim), P (n, dim, dim), nis (n,)). Stops with an error at the first bad row,
    /// naming it; rows before it are applied.
    fn batch<'py>(
        &mut self,
        py: Python<'py>,
        t_ns: &Bound<'py, PyAny>,
        z: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray3<f64>>, Bound<'py, PyArray1<f64>>)> {
        let (t_ns, z) = (crate::errors::int64_array(py, "t_ns", t_ns)?, crate::errors::float64_array2(py, "z", z)?);
        let t = t_ns.as_array();
        let zs = z.as_array();
        if zs.shape()[0] != t.len() {
            return Err(dim_err("z", format!("({}, m)", t.len()), format!("{:?}", z.shape())));
        }
        with_kf!(&mut self.inner, k => {
            let n = k.kf.x.len();
            let mut xs = Vec::with_capacity(t.len() * n);
            let mut ps = Vec::with_capacity(t.len() * n * n);
            let mut nis = Vec::with_capacity(t.len());
            for i in 0..t.len() {
                if i > 0 {
                    let dt = t[i] - t[i - 1];
                    if dt < 0 {
                        return Err(crate::errors::TimeOrderError::new_err(format!("row {i}: t_ns = {} is before row {}'s {}", t[i], i - 1, t[i - 1])));
                    }
                    k.predict(Some(dt), None, None)?;
                }
                let zi: Vec<f64> = zs.row(i).to_vec();
                let up = k.update(&zi, None, None).map_err(|e| Python::attach(|py| {
                    let msg = format!("row {i}: {}", e.value(py));
                    PyErr::from_type(e.get_type(py), msg)
                }))?;
                xs.extend_from_slice(k.kf.x.as_slice());
                for r in 0..n { for c in 0..n { ps.push(k.kf.p[(r, c)]); } }
                nis.push(up.nis);
            }
            let xa = numpy::ndarray::Array2::from_shape_vec((t.len(), n), xs).expect("shape");
            let pa = numpy::ndarray::Array3::from_shape_vec((t.len(), n, n), ps).expect("shape");
            Ok((PyArray2::from_owned_array(py, xa), PyArray3::from_owned_array(py, pa), PyArray1::from_vec(py, nis)))
        })
    }

    fn __repr__(&self) -> String {
        format!("KalmanFilter(dim={})", self.dim())
    }
}

#[allow(dead_code)]
fn numerical(msg: String) -> PyErr {
    NumericalError::new_err(msg)
}
