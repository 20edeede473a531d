//! `UnscentedKalmanFilter` for Python: 6-state (CV) or 9-state (CA, Singer) with the built-in
//! measurement models (position, range/bearing, pinhole).

use crate::convert::{dyn_matrix, matrix, to_py_mat, to_py_vec, vector};
use crate::errors::{dim_err, ConfigError, EngineResult};
use crate::models::{AnyMeasurement, AnyModel};
use crate::update::UpdateInfo;
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;
use tiptrack_core::filters::{check_covariance, check_finite, SigmaPoints, UnscentedKalmanFilter as Ukf};
use tiptrack_core::models::{MeasurementModel, MotionModel, Position};
use tiptrack_core::{Matrix, Nanos, Vector};

pub struct Inner<const N: usize> {
    ukf: Ukf<N>,
    model: Box<dyn MotionModel<N>>,
    meas: AnyMeasurement,
    r: Vec<f64>,
}

impl<const N: usize> Inner<N> {
    fn update_m<const M: usize>(&mut self, z: &[f64], r: &[f64], h: &dyn MeasurementModel<N, M>) -> EngineResult<UpdateInfo> {
        let z = Vector::<M>::from_column_slice(z);
        check_finite("measurement z", z.as_slice())?;
        let r = crate::convert::fixed_from_rowmajor::<M, M>(r);
        check_covariance("measurement covariance R", &r)?;
        Ok(UpdateInfo::from_update(&self.ukf.update(&z, h, &r)?))
    }

    fn update(&mut self, z: &[f64], r: Option<Vec<f64>>) -> PyResult<UpdateInfo> {
        let m = self.meas.dim();
        if z.len() != m {
            return Err(dim_err("z", format!("({m},)"), format!("({},)", z.len())));
        }
        let r = r.unwrap_or_else(|| self.r.clone());
        if r.len() != m * m {
            return Err(dim_err("R", format!("({m}, {m})"), format!("{} entries", r.len())));
        }
        let res = match self.meas.clone() {
            AnyMeasurement::Position => self.update_m::<3>(z, &r, &Position),
            AnyMeasurement::RangeBearing(rb) => self.update_m::<3>(z, &r, &rb),
            AnyMeasurement::Pinhole(ph) => self.update_m::<2>(z, &r, &ph),
        };
        res.map_err(PyErr::from)
    }
}

pub enum AnyUkf {
    U6(Inner<6>),
    U9(Inner<9>),
}

macro_rules! with_ukf {
    ($e:expr, $k:ident => $body:expr) => {
        match $e {
            AnyUkf::U6($k) => $body,
            AnyUkf::U9($k) => $body,
        }
    };
}

fn build<const N: usize>(
    x: &Bound<'_, PyAny>,
    p: &Bound<'_, PyAny>,
    model: &AnyModel,
    meas: AnyMeasurement,
    r: Vec<f64>,
    points: SigmaPoints,
) -> PyResult<Inner<N>> {
    let x = vector::<N>("x", x)?;
    let p = matrix::<N, N>("P", p)?;
    check_finite("x", x.as_slice()).map_err(crate::errors::PyEngineErr::from)?;
    check_covariance("P", &p).map_err(crate::errors::PyEngineErr::from)?;
    let ukf = Ukf::new(x, p, points).map_err(crate::errors::PyEngineErr::from)?;
    Ok(Inner { ukf, model: model.as_dyn::<N>()?, meas, r })
}

/// Unscented Kalman filter with scaled sigma points (α, β, κ).
#[pyclass(module = "tiptrack._tiptrack")]
pub struct UnscentedKalmanFilter {
    inner: AnyUkf,
}

#[pymethods]
impl UnscentedKalmanFilter {
    #[new]
    #[pyo3(signature = (x, P, *, model, measurement, R, alpha=0.5, beta=2.0, kappa=0.0))]
    #[allow(non_snake_case)]
    fn new(
        x: &Bound<'_, PyAny>,
        P: &Bound<'_, PyAny>,
        model: &Bound<'_, PyAny>,
        measurement: &Bound<'_, PyAny>,
        R: &Bound<'_, PyAny>,
        alpha: f64,
        beta: f64,
        kappa: f64,
    ) -> PyResult<Self> {
        let model = AnyModel::extract(model)?;
        let meas = AnyMeasurement::extract(measurement)?;
        let (r1, r2, r) = dyn_matrix("R", R)?;
        let m = meas.dim();
        if r1 != m || r2 != m {
            return Err(dim_err("R", format!("({m}, {m})"), format!("({r1}, {r2})")));
        }
        let points = SigmaPoints { alpha, beta, kappa };
        let inner = match model.dim() {
            6 => AnyUkf::U6(build::<6>(x, P, &model, meas, r, points)?),
            9 => AnyUkf::U9(build::<9>(x, P, &model, meas, r, points)?),
            d => return Err(ConfigError::new_err(format!("no UKF for a {d}-state model"))),
        };
        Ok(Self { inner })
    }

    #[getter]
    fn x<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        with_ukf!(&self.inner, k => to_py_vec(py, &k.ukf.x))
    }

    #[getter(P)]
    fn p<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        with_ukf!(&self.inner, k => to_py_mat(py, &k.ukf.p))
    }

    /// Sigma points through the motion model over `dt_ns`.
    fn predict(&mut self, dt_ns: Nanos) -> PyResult<()> {
        with_ukf!(&mut self.inner, k => k.ukf.predict_model(k.model.as_ref(), dt_ns).map_err(|e| PyErr::from(crate::errors::PyEngineErr::from(e))))
    }

    /// Update with `z` (and optionally another R). On error the filter is unchanged.
    #[pyo3(signature = (z, R=None))]
    #[allow(non_snake_case)]
    fn update(&mut self, z: &Bound<'_, PyAny>, R: Option<&Bound<'_, PyAny>>) -> PyResult<UpdateInfo> {
        let z = crate::convert::dyn_vector("z", z)?;
        let r = R.map(|r| dyn_matrix("R", r).map(|(_, _, d)| d)).transpose()?;
        with_ukf!(&mut self.inner, k => k.update(&z, r))
    }
}

#[allow(dead_code)]
fn unused(_: Matrix<1, 1>) {}
