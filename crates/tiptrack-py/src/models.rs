//! Motion and measurement models as Python classes.

use crate::convert::{matrix, to_py_mat, vector};
use numpy::PyArray2;
use pyo3::prelude::*;
use tiptrack_core::models::{self, MotionModel};
use tiptrack_core::{Matrix, Nanos};

/// The methods every motion-model class has (`dim`, `transition`, `process_noise`), with the
/// class's own methods in `{ ... }`.
macro_rules! motion_model_class {
    ($name:ident, $dim:literal, { $($own:tt)* }) => {
        #[pymethods]
        impl $name {
            $($own)*
            #[getter]
            fn dim(&self) -> usize {
                $dim
            }
            /// F over `dt_ns`.
            fn transition<'py>(&self, py: Python<'py>, dt_ns: Nanos) -> Bound<'py, PyArray2<f64>> {
                to_py_mat(py, &self.inner.transition(dt_ns))
            }
            /// Q over `dt_ns`.
            fn process_noise<'py>(&self, py: Python<'py>, dt_ns: Nanos) -> Bound<'py, PyArray2<f64>> {
                to_py_mat(py, &self.inner.process_noise(dt_ns))
            }
        }
    };
}

/// Constant velocity, continuous white-noise acceleration; state [p(3), v(3)].
#[pyclass(module = "tiptrack._tiptrack", frozen)]
#[derive(Clone)]
pub struct ConstantVelocity {
    pub inner: models::ConstantVelocity,
}

motion_model_class!(ConstantVelocity, 6, {
    #[new]
    fn new(q: f64) -> PyResult<Self> {
        positive("q", q)?;
        Ok(Self { inner: models::ConstantVelocity::new(q) })
    }
    #[getter]
    fn q(&self) -> f64 {
        self.inner.q
    }
    fn __repr__(&self) -> String {
        format!("ConstantVelocity(q={})", self.inner.q)
    }
});

/// Constant acceleration, continuous white-noise jerk; state [p(3), v(3), a(3)].
#[pyclass(module = "tiptrack._tiptrack", frozen)]
#[derive(Clone)]
pub struct ConstantAcceleration {
    pub inner: models::ConstantAcceleration,
}

motion_model_class!(ConstantAcceleration, 9, {
    #[new]
    fn new(q: f64) -> PyResult<Self> {
        positive("q", q)?;
        Ok(Self { inner: models::ConstantAcceleration::new(q) })
    }
    #[getter]
    fn q(&self) -> f64 {
        self.inner.q
    }
    fn __repr__(&self) -> String {
        format!("ConstantAcceleration(q={})", self.inner.q)
    }
});

/// Singer model (acceleration as a Gauss–Markov process); state [p(3), v(3), a(3)].
#[pyclass(module = "tiptrack._tiptrack", frozen)]
#[derive(Clone)]
pub struct Singer {
    pub inner: models::Singer,
}

motion_model_class!(Singer, 9, {
    #[new]
    fn new(alpha: f64, sigma_m: f64) -> PyResult<Self> {
        positive("alpha", alpha)?;
        positive("sigma_m", sigma_m)?;
        Ok(Self { inner: models::Singer::new(alpha, sigma_m) })
    }
    #[getter]
    fn alpha(&self) -> f64 {
        self.inner.alpha
    }
    #[getter]
    fn sigma_m(&self) -> f64 {
        self.inner.sigma_m
    }
    fn __repr__(&self) -> String {
        format!("Singer(alpha={}, sigma_m={})", self.inner.alpha, self.inner.sigma_m)
    }
});

fn positive(name: &str, v: f64) -> PyResult<()> {
    if v > 0.0 && v.is_finite() {
        Ok(())
    } else {
        Err(crate::errors::ConfigError::new_err(format!("{name} = {v}: must be positive and finite")))
    }
}

/// Any motion model handed in from Python.
#[derive(Clone)]
pub enum AnyModel {
    Cv(models::ConstantVelocity),
    Ca(models::ConstantAcceleration),
    Singer(models::Singer),
}

impl AnyModel {
    pub fn extract(obj: &Bound<'_, PyAny>) -> PyResult<Self> {
        if let Ok(m) = obj.cast::<ConstantVelocity>() {
            return Ok(AnyModel::Cv(m.get().inner));
        }
        if let Ok(m) = obj.cast::<ConstantAcceleration>() {
            return Ok(AnyModel::Ca(m.get().inner));
        }
        if let Ok(m) = obj.cast::<Singer>() {
            return Ok(AnyModel::Singer(m.get().inner));
        }
        Err(pyo3::exceptions::PyTypeError::new_err(format!(
            "model must be ConstantVelocity, ConstantAcceleration or Singer, got {}",
            obj.get_type()
        )))
    }

    pub fn dim(&self) -> usize {
        match self {
            AnyModel::Cv(_) => 6,
            _ => 9,
        }
    }

    /// The model as `MotionModel<N>`, if its dimension is N.
    pub fn as_dyn<const N: usize>(&self) -> PyResult<Box<dyn MotionModel<N>>> {
        let b: Option<Box<dyn std::any::Any>> = match self {
            AnyModel::Cv(m) if N == 6 => Some(Box::new(Box::new(*m) as Box<dyn MotionModel<6>>)),
            AnyModel::Ca(m) if N == 9 => Some(Box::new(Box::new(*m) as Box<dyn MotionModel<9>>)),
            AnyModel::Singer(m) if N == 9 => Some(Box::new(Box::new(*m) as Box<dyn MotionModel<9>>)),
            _ => None,
        };
        b.and_then(|b| b.downcast::<Box<dyn MotionModel<N>>>().ok().map(|b| *b)).ok_or_else(|| {
            crate::errors::DimensionError::new_err(format!("a {}-state model cannot drive a {}-state filter", self.dim(), N))
        })
    }
}

/// Measurement models for the EKF/UKF.
#[pyclass(module = "tiptrack._tiptrack", frozen)]
#[derive(Clone)]
pub struct PositionMeasurement {}

#[pymethods]
impl PositionMeasurement {
    #[new]
    fn new() -> Self {
        Self {}
    }
    #[getter]
    fn dim(&self) -> usize {
        3
    }
}

/// Range (mm), azimuth and elevation (rad) of the tip from `origin` (mm).
#[pyclass(module = "tiptrack._tiptrack", frozen)]
#[derive(Clone)]
pub struct RangeBearing {
    pub inner: models::RangeBearing,
}

#[pymethods]
impl RangeBearing {
    #[new]
    fn new(origin: &Bound<'_, PyAny>) -> PyResult<Self> {
        Ok(Self { inner: models::RangeBearing { origin: vector::<3>("origin", origin)? } })
    }
    #[getter]
    fn dim(&self) -> usize {
        3
    }
}

/// Pinhole camera: pixel (u, v) of the tip; `reference_to_camera` is a 4×4 rigid transform.
#[pyclass(module = "tiptrack._tiptrack", frozen)]
#[derive(Clone)]
pub struct Pinhole {
    pub inner: models::Pinhole,
}

#[pymethods]
impl Pinhole {
    #[new]
    fn new(reference_to_camera: &Bound<'_, PyAny>, fx: f64, fy: f64, cx: f64, cy: f64) -> PyResult<Self> {
        let m: Matrix<4, 4> = matrix::<4, 4>("reference_to_camera", reference_to_camera)?;
        let r = m.fixed_view::<3, 3>(0, 0).into_owned();
        let t = m.fixed_view::<3, 1>(0, 3).into_owned();
        Ok(Self { inner: models::Pinhole { r, t, fx, fy, cx, cy } })
    }
    #[getter]
    fn dim(&self) -> usize {
        2
    }
}

/// Any measurement model from Python.
#[derive(Clone)]
pub enum AnyMeasurement {
    Position,
    RangeBearing(models::RangeBearing),
    Pinhole(models::Pinhole),
}

impl AnyMeasurement {
    pub fn extract(obj: &Bound<'_, PyAny>) -> PyResult<Self> {
        if obj.cast::<PositionMeasurement>().is_ok() {
            return Ok(AnyMeasurement::Position);
        }
        if let Ok(m) = obj.cast::<RangeBearing>() {
            return Ok(AnyMeasurement::RangeBearing(m.get().inner));
        }
        if let Ok(m) = obj.cast::<Pinhole>() {
            return Ok(AnyMeasurement::Pinhole(m.get().inner));
        }
        Err(pyo3::exceptions::PyTypeError::new_err(format!(
            "measurement must be PositionMeasurement, RangeBearing or Pinhole, got {}",
            obj.get_type()
        )))
    }
    pub fn dim(&self) -> usize {
        match self {
            AnyMeasurement::Pinhole(_) => 2,
            _ => 3,
        }
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<ConstantVelocity>()?;
    m.add_class::<ConstantAcceleration>()?;
    m.add_class::<Singer>()?;
    m.add_class::<PositionMeasurement>()?;
    m.add_class::<RangeBearing>()?;
    m.add_class::<Pinhole>()?;
    Ok(())
}
