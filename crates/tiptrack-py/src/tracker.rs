//! `LocalTracker` for Python: one per sensor, 3-D position measurements in, local tracks out.

use crate::convert::{matrix, to_py_mat, to_py_vec, vector};
use crate::errors::{dim_err, ConfigError, PyEngineErr};
use crate::models::AnyModel;
use crate::update::UpdateInfo;
use numpy::{PyArray1, PyArray2, PyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use tiptrack_core::local_tracker::{GateConfig, LocalTrack as Track, LocalTracker as Engine, LocalTrackerConfig};
use tiptrack_core::{Clock, Matrix, Nanos, Vector};

/// A local track: filtered estimate at reference time `t_ns` and the update that produced it.
#[pyclass(module = "tiptrack._tiptrack", frozen)]
pub struct LocalTrack {
    #[pyo3(get)]
    t_ns: Nanos,
    /// The tracker's sequence number of this track (0, 1, 2, …): the fusion center places a
    /// sensor's tracks in this order and counts the ones that never come.
    #[pyo3(get)]
    seq: u64,
    #[pyo3(get)]
    sensor: String,
    x: Vec<f64>,
    p: Vec<f64>,
    n: usize,
    update: Option<Py<UpdateInfo>>,
    /// The engine track, passed back to a fusion center without conversion (fusion.rs).
    pub(crate) engine: EngineTrack,
}

/// An engine track of either state size.
pub enum EngineTrack {
    T6(Track<6>),
    T9(Track<9>),
}

/// Engine tracks of the sizes the bindings instantiate.
pub trait IntoEngineTrack {
    fn engine_track(&self) -> EngineTrack;
}
impl IntoEngineTrack for Track<6> {
    fn engine_track(&self) -> EngineTrack {
        EngineTrack::T6(self.clone())
    }
}
impl IntoEngineTrack for Track<9> {
    fn engine_track(&self) -> EngineTrack {
        EngineTrack::T9(self.clone())
    }
}

impl LocalTrack {
    pub(crate) fn sensor_name(&self) -> &str {
        &self.sensor
    }

    fn new<const N: usize>(py: Python<'_>, sensor: &str, t: &Track<N>) -> PyResult<Self>
    where
        Track<N>: IntoEngineTrack,
    {
        let update = t.update.as_ref().map(|u| Py::new(py, UpdateInfo::from_update(u))).transpose()?;
        Ok(LocalTrack {
            engine: t.engine_track(),
            t_ns: t.t_ns,
            seq: t.seq,
            sensor: sensor.to_owned(),
            x: t.x.as_slice().to_vec(),
            p: (0..N).flat_map(|i| (0..N).map(move |j| t.p[(i, j)])).collect(),
            n: N,
            update,
        })
    }
}

#[pymethods]
impl LocalTrack {
    #[getter]
    fn x<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.x)
    }
    #[getter(P)]
    fn p<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        PyArray2::from_owned_array(py, numpy::ndarray::Array2::from_shape_vec((self.n, self.n), self.p.clone()).expect("shape"))
    }
    /// The update's diagnostics; None for the track that initialised the tracker.
    #[getter]
    fn update(&self, py: Python<'_>) -> Option<Py<UpdateInfo>> {
        self.update.as_ref().map(|u| u.clone_ref(py))
    }
    fn __repr__(&self) -> String {
        format!("LocalTrack(sensor={:?}, t_ns={}, x={:?})", self.sensor, self.t_ns, &self.x[..3])
    }
}

pub enum AnyTracker {
    T6(Engine<6>),
    T9(Engine<9>),
}

macro_rules! with_t {
    ($e:expr, $k:ident => $body:expr) => {
        match $e {
            AnyTracker::T6($k) => $body,
            AnyTracker::T9($k) => $body,
        }
    };
}

/// Local tracker of one sensor (Kalman filter over `model`, 3-D position measurements).
///
/// Measurements carry the sensor's clock; tracks carry the reference clock
/// (t_ref = t_sensor − offset, with drift). Timestamps must increase strictly: a duplicate or an
/// older one raises TimeOrderError and leaves the tracker untouched (the fusion center reorders
/// late data). A measurement whose NIS is above the χ²(3) quantile of `gate_probability` (None:
/// no gate) raises InvalidInputError and changes nothing; `reinit_after` such in a row
/// (None: never) re-initialise the tracker from the last one (a sensor that jumped).
/// `rejections()` counts refusals by reason.
#[pyclass(module = "tiptrack._tiptrack")]
pub struct LocalTracker {
    pub(crate) inner: AnyTracker,
}

fn make<const N: usize>(cfg: LocalTrackerConfig, gate: GateConfig, model: &AnyModel) -> PyResult<Engine<N>> {
    Engine::with_gate(cfg, gate, model.as_dyn::<N>()?).map_err(|e| PyEngineErr::from(e).into())
}

#[pymethods]
impl LocalTracker {
    #[new]
    // Defaults: gate_probability = 0.9999, reinit_after = 3 (shown as `...` in the signature).
    #[pyo3(signature = (sensor, model, R, *, clock_offset_ns=0, clock_drift=0.0, init_velocity_var=1e4, init_acceleration_var=1e6, gate_probability=Some(0.9999), reinit_after=Some(3)))]
    #[allow(non_snake_case, clippy::too_many_arguments)]
    fn new(
        sensor: String,
        model: &Bound<'_, PyAny>,
        R: &Bound<'_, PyAny>,
        clock_offset_ns: Nanos,
        clock_drift: f64,
        init_velocity_var: f64,
        init_acceleration_var: f64,
        gate_probability: Option<f64>,
        reinit_after: Option<u32>,
    ) -> PyResult<Self> {
        if let Some(p) = gate_probability {
            if !(p > 0.0 && p < 1.0) {
                return Err(ConfigError::new_err(format!("sensor '{sensor}': gate_probability = {p}: must be in (0, 1) or None")));
            }
        }
        if reinit_after == Some(0) {
            return Err(ConfigError::new_err(format!("sensor '{sensor}': reinit_after = 0: must be at least 1 or None")));
        }
        let gate = GateConfig { probability: gate_probability, reinit_after, restart_after_ns: None };
        let model = AnyModel::extract(model)?;
        for (k, v) in [("init_velocity_var", init_velocity_var), ("init_acceleration_var", init_acceleration_var)] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(ConfigError::new_err(format!("sensor '{sensor}': {k} = {v}: must be positive and finite")));
            }
        }
        if !clock_drift.is_finite() || clock_drift.abs() >= 0.01 {
            return Err(ConfigError::new_err(format!("sensor '{sensor}': clock_drift = {clock_drift}: must be finite and |drift| < 1e-2")));
        }
        let cfg = LocalTrackerConfig {
            sensor,
            clock: Clock { offset_ns: clock_offset_ns, drift: clock_drift, epoch_ns: 0 },
            r: matrix::<3, 3>("R", R)?,
            init_derivative_var: [init_velocity_var, init_acceleration_var],
        };
        let inner = match model.dim() {
            6 => AnyTracker::T6(make::<6>(cfg, gate, &model)?),
            _ => AnyTracker::T9(make::<9>(cfg, gate, &model)?),
        };
        Ok(Self { inner })
    }

    #[getter]
    fn sensor(&self) -> String {
        with_t!(&self.inner, t => t.sensor().to_owned())
    }

    #[getter]
    fn dim(&self) -> usize {
        with_t!(&self.inner, _t => match &self.inner { AnyTracker::T6(_) => 6, AnyTracker::T9(_) => 9 })
    }

    /// Refused measurements by reason ("gated", "non_finite", "bad_covariance", "duplicate",
    /// "time_went_backwards", "numerical") and "reinitialised" (after a run of gated ones).
    fn rejections<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let r = with_t!(&self.inner, t => t.rejections());
        let d = PyDict::new(py);
        for (k, v) in [
            ("gated", r.gated),
            ("reinitialised", r.reinitialised),
            ("non_finite", r.non_finite),
            ("bad_covariance", r.bad_covariance),
            ("duplicate", r.duplicate),
            ("time_went_backwards", r.time_went_backwards),
            ("numerical", r.numerical),
        ] {
            d.set_item(k, v)?;
        }
        Ok(d)
    }

    /// The χ²(3) NIS gate (inf without gating).
    #[getter]
    fn gate_threshold(&self) -> f64 {
        with_t!(&self.inner, t => t.gate_threshold())
    }

    /// Reference time of the last accepted measurement.
    #[getter]
    fn last_time_ns(&self) -> Option<Nanos> {
        with_t!(&self.inner, t => t.last_time())
    }

    /// Process one measurement (sensor time `t_ns`, position `z` in mm, optional covariance R).
    #[pyo3(signature = (t_ns, z, R=None))]
    #[allow(non_snake_case)]
    fn update(&mut self, py: Python<'_>, t_ns: Nanos, z: &Bound<'_, PyAny>, R: Option<&Bound<'_, PyAny>>) -> PyResult<LocalTrack> {
        let z = vector::<3>("z", z)?;
        let r = R.map(|r| matrix::<3, 3>("R", r)).transpose()?;
        with_t!(&mut self.inner, t => {
            let tr = t.update(t_ns, &z, r.as_ref()).map_err(PyEngineErr::from)?;
            LocalTrack::new(py, t.sensor(), &tr)
        })
    }

    /// The estimate predicted to reference time `t_ns` as (x, P), or None.
    fn predict_to<'py>(&self, py: Python<'py>, t_ns: Nanos) -> Option<(Bound<'py, PyArray1<f64>>, Bound<'py, PyArray2<f64>>)> {
        with_t!(&self.inner, t => t.predict_to(t_ns).map(|(x, p)| (to_py_vec(py, &x), to_py_mat(py, &p))))
    }

    /// Runs every row in one call: `t_ns` (n,) sensor times, `z` (n, 3). Refused rows are
    /// counted and skipped, the rest go on. Returns a dict with arrays `t_ns` (reference time),
    /// `x` (k, dim), `P` (k, dim, dim), `nis` (k,; NaN for the initialising row), `row` (k,; the
    /// input row of each track) and `rejected`: a list of (row, reason).
    fn run<'py>(&mut self, py: Python<'py>, t_ns: &Bound<'py, PyAny>, z: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyDict>> {
        let (t_ns, z) = (crate::errors::int64_array(py, "t_ns", t_ns)?, crate::errors::float64_array2(py, "z", z)?);
        let ts = t_ns.as_array();
        let zs = z.as_array();
        if zs.shape() != [ts.len(), 3] {
            return Err(dim_err("z", format!("({}, 3)", ts.len()), format!("{:?}", z.shape())));
        }
        with_t!(&mut self.inner, t => {
            let n = t.model().transition(0).nrows();
            let (mut tr, mut xs, mut ps, mut nis, mut rows, mut rejected) = (vec![], vec![], vec![], vec![], vec![], vec![]);
            for i in 0..ts.len() {
                let zi = Vector::<3>::new(zs[[i, 0]], zs[[i, 1]], zs[[i, 2]]);
                match t.update(ts[i], &zi, None) {
                    Ok(k) => {
                        tr.push(k.t_ns);
                        xs.extend_from_slice(k.x.as_slice());
                        for a in 0..n { for b in 0..n { ps.push(k.p[(a, b)]); } }
                        nis.push(k.update.as_ref().map_or(f64::NAN, |u| u.nis));
                        rows.push(i as i64);
                    }
                    Err(e) => rejected.push((i, e.to_string())),
                }
            }
            let k = tr.len();
            let d = PyDict::new(py);
            d.set_item("t_ns", PyArray1::from_vec(py, tr))?;
            d.set_item("x", PyArray2::from_owned_array(py, numpy::ndarray::Array2::from_shape_vec((k, n), xs).expect("shape")))?;
            d.set_item("P", PyArray3::from_owned_array(py, numpy::ndarray::Array3::from_shape_vec((k, n, n), ps).expect("shape")))?;
            d.set_item("nis", PyArray1::from_vec(py, nis))?;
            d.set_item("row", PyArray1::from_vec(py, rows))?;
            d.set_item("rejected", rejected)?;
            Ok(d)
        })
    }
}

#[allow(dead_code)]
fn unused(_: Matrix<1, 1>) {}
