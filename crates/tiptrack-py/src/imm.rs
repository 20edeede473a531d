//! `Imm` for Python: two or more mode-matched KFs sharing a 6- or 9-state space.

use crate::convert::{dyn_matrix, matrix, to_py_mat, to_py_vec, vector};
use crate::errors::{dim_err, ConfigError, EngineResult, PyEngineErr};
use crate::models::AnyModel;
use crate::update::UpdateInfo;
use nalgebra::DMatrix;
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;
use tiptrack_core::filters::{check_covariance, check_finite, Imm as EngineImm, ModeTransition};
use tiptrack_core::models::Position;
use tiptrack_core::{Matrix, Nanos, Vector};

pub enum AnyImm {
    I6(EngineImm<6>, Matrix<3, 3>),
    I9(EngineImm<9>, Matrix<3, 3>),
}

macro_rules! with_imm {
    ($e:expr, $k:ident, $r:ident => $body:expr) => {
        match $e {
            AnyImm::I6($k, $r) => $body,
            AnyImm::I9($k, $r) => $body,
        }
    };
}

fn build<const N: usize>(
    x: &Bound<'_, PyAny>,
    p: &Bound<'_, PyAny>,
    models: &[AnyModel],
    mu: Vec<f64>,
    t: ModeTransition,
) -> PyResult<EngineImm<N>> {
    let x = vector::<N>("x", x)?;
    let p = matrix::<N, N>("P", p)?;
    check_finite("x", x.as_slice()).map_err(PyEngineErr::from)?;
    check_covariance("P", &p).map_err(PyEngineErr::from)?;
    let ms = models.iter().map(|m| m.as_dyn::<N>()).collect::<PyResult<Vec<_>>>()?;
    Ok(EngineImm::new(x, p, ms, mu, t).map_err(PyEngineErr::from)?)
}

fn update<const N: usize>(f: &mut EngineImm<N>, z: &Vector<3>, r: &Matrix<3, 3>) -> EngineResult<(Vec<UpdateInfo>, f64)> {
    check_finite("measurement z", z.as_slice())?;
    let u = f.update(z, &Position::matrix::<N>(), r)?;
    Ok((u.modes.iter().map(UpdateInfo::from_update).collect(), u.log_likelihood))
}

/// Interacting multiple model estimator over position measurements with covariance `R`.
///
/// Mode switching: `sojourn_times` (mean seconds in each mode; p(Δt) = expm(Λ Δt)), or a rate
/// generator `rates` (1/s, rows sum to 0), or a fixed per-step matrix `transition` (rows sum to 1).
#[pyclass(module = "tiptrack._tiptrack")]
pub struct Imm {
    inner: AnyImm,
}

#[pymethods]
impl Imm {
    #[new]
    #[pyo3(signature = (x, P, *, models, mu, R, sojourn_times=None, rates=None, transition=None))]
    #[allow(non_snake_case)]
    fn new(
        x: &Bound<'_, PyAny>,
        P: &Bound<'_, PyAny>,
        models: Vec<Bound<'_, PyAny>>,
        mu: Vec<f64>,
        R: &Bound<'_, PyAny>,
        sojourn_times: Option<Vec<f64>>,
        rates: Option<&Bound<'_, PyAny>>,
        transition: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let models = models.iter().map(AnyModel::extract).collect::<PyResult<Vec<_>>>()?;
        let square = |what: &str, a: &Bound<'_, PyAny>| -> PyResult<DMatrix<f64>> {
            let (r, c, d) = dyn_matrix(what, a)?;
            Ok(DMatrix::from_row_slice(r, c, &d))
        };
        let t = match (sojourn_times, rates, transition) {
            (Some(s), None, None) => ModeTransition::from_sojourn_times(&s).map_err(PyEngineErr::from)?,
            (None, Some(r), None) => ModeTransition::Rates(square("rates", r)?),
            (None, None, Some(p)) => ModeTransition::PerStep(square("transition", p)?),
            _ => return Err(ConfigError::new_err("give exactly one of sojourn_times, rates, transition")),
        };
        let r = matrix::<3, 3>("R", R)?;
        check_covariance("R", &r).map_err(PyEngineErr::from)?;
        let dim = models.first().map(|m| m.dim()).unwrap_or(0);
        let inner = match dim {
            6 => AnyImm::I6(build::<6>(x, P, &models, mu, t)?, r),
            9 => AnyImm::I9(build::<9>(x, P, &models, mu, t)?, r),
            _ => return Err(ConfigError::new_err("an IMM needs at least two models of the same dimension")),
        };
        Ok(Self { inner })
    }

    /// Combined estimate.
    #[getter]
    fn x<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        with_imm!(&self.inner, f, _r => to_py_vec(py, &f.estimate().x))
    }

    #[getter(P)]
    fn p<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        with_imm!(&self.inner, f, _r => to_py_mat(py, &f.estimate().p))
    }

    /// Mode probabilities.
    #[getter]
    fn mu(&self) -> Vec<f64> {
        with_imm!(&self.inner, f, _r => f.mu.clone())
    }

    /// Per-mode estimates [(x, P), ...].
    fn modes<'py>(&self, py: Python<'py>) -> Vec<(Bound<'py, PyArray1<f64>>, Bound<'py, PyArray2<f64>>)> {
        with_imm!(&self.inner, f, _r => f.filters.iter().map(|k| (to_py_vec(py, &k.x), to_py_mat(py, &k.p))).collect())
    }

    /// Mixing with p(dt) and each mode's prediction. Non-finite mode probabilities raise
    /// NumericalError and change nothing.
    fn predict(&mut self, dt_ns: Nanos) -> PyResult<()> {
        with_imm!(&mut self.inner, f, _r => f.predict(dt_ns).map_err(|e| PyEngineErr::from(e).into()))
    }

    /// Update every mode with position `z`; returns (per-mode updates, mixture log-likelihood).
    #[pyo3(signature = (z, R=None))]
    #[allow(non_snake_case)]
    fn update(&mut self, z: &Bound<'_, PyAny>, R: Option<&Bound<'_, PyAny>>) -> PyResult<(Vec<UpdateInfo>, f64)> {
        let z = vector::<3>("z", z).map_err(|_| dim_err("z", "(3,)".into(), "another shape".into()))?;
        let r_in = R.map(|r| matrix::<3, 3>("R", r)).transpose()?;
        with_imm!(&mut self.inner, f, r => {
            let r = r_in.unwrap_or(*r);
            check_covariance("R", &r).map_err(PyEngineErr::from)?;
            Ok(update(f, &z, &r)?)
        })
    }
}
