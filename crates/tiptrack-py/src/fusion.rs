//! Fusion center, centralized reference and the batch replay path for Python (issue 3).
//!
//! Sensors are named at construction and may be given by name or index. Refused tracks are not
//! exceptions: the engine counts them by reason (`rejections()`) and keeps the last reasons.

use crate::convert::{to_py_mat, to_py_vec, vector};
use crate::errors::{dim_err, ConfigError, DimensionError, InvalidInputError, NumericalError, TimeOrderError};
use crate::models::AnyModel;
use crate::tracker::{AnyTracker, EngineTrack, LocalTrack, LocalTracker};
use numpy::{PyArray1, PyArray2, PyArray3, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::collections::VecDeque;
use std::sync::Arc;
use tiptrack_core::fusion::{
    self as engine, CentralizedConfig, CiCriterion, FusionCenterConfig, FusionError, Method, Pipeline, Rejection, Rejections, ReorderStats,
    SensorEvent,
};
use tiptrack_core::local_tracker::{LocalTracker as EngineTracker, LocalTrackerConfig};
use tiptrack_core::models::{ConstantAcceleration, ConstantVelocity};
use tiptrack_core::{Clock, Matrix, Nanos, Vector};

/// How many rejection messages are kept.
const LAST_REASONS: usize = 16;

fn fusion_err(e: FusionError) -> PyErr {
    let msg = e.to_string();
    match e {
        FusionError::TooOld { .. } => TimeOrderError::new_err(msg),
        FusionError::NoTracks { .. } => InvalidInputError::new_err(msg),
        FusionError::DimensionMismatch { .. } => DimensionError::new_err(msg),
        FusionError::NotPositiveDefinite { .. } => NumericalError::new_err(msg),
        FusionError::BadParameter { .. } => ConfigError::new_err(msg),
    }
}

fn method(name: &str) -> PyResult<Method> {
    Ok(match name {
        "optimal" => Method::Optimal,
        "independent" => Method::Independent,
        "ci_trace" => Method::CovarianceIntersection(CiCriterion::Trace),
        "ci_det" => Method::CovarianceIntersection(CiCriterion::Determinant),
        "ci_full_trace" => Method::CovarianceIntersection(CiCriterion::FullTrace),
        "ci_full_det" => Method::CovarianceIntersection(CiCriterion::FullDeterminant),
        _ => {
            return Err(ConfigError::new_err(format!(
                "method {name:?}: must be 'optimal', 'independent', 'ci_trace', 'ci_det', 'ci_full_trace' or 'ci_full_det'"
            )))
        }
    })
}

fn method_name(m: Method) -> &'static str {
    match m {
        Method::Optimal => "optimal",
        Method::Independent => "independent",
        Method::CovarianceIntersection(CiCriterion::Trace) => "ci_trace",
        Method::CovarianceIntersection(CiCriterion::Determinant) => "ci_det",
        Method::CovarianceIntersection(CiCriterion::FullTrace) => "ci_full_trace",
        Method::CovarianceIntersection(CiCriterion::FullDeterminant) => "ci_full_det",
    }
}

fn rejections_dict<'py>(py: Python<'py>, r: &Rejections) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for (k, v) in [
        ("unknown_sensor", r.unknown_sensor),
        ("bad_input", r.bad_input),
        ("from_the_future", r.from_the_future),
        ("duplicate", r.duplicate),
        ("out_of_order_within_sensor", r.out_of_order_within_sensor),
        ("too_late", r.too_late),
        ("not_initialised", r.not_initialised),
    ] {
        d.set_item(k, v)?;
    }
    Ok(d)
}

fn reorder_dict<'py>(py: Python<'py>, s: &ReorderStats) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("in_order", s.in_order)?;
    d.set_item("late_replayed", s.late_replayed)?;
    d.set_item("replay_steps", s.replay_steps)?;
    d.set_item("max_replay_depth", s.max_replay_depth)?;
    d.set_item("committed", s.committed)?;
    Ok(d)
}

fn dense<'py>(py: Python<'py>, d: &nalgebra::DMatrix<f64>) -> Bound<'py, PyArray2<f64>> {
    PyArray2::from_owned_array(py, numpy::ndarray::Array2::from_shape_fn((d.nrows(), d.ncols()), |(i, j)| d[(i, j)]))
}

/// Sensor by name or index; `sensors.len()` for an unknown one (the engine then counts it).
fn sensor_index(names: &[String], sensor: &Bound<'_, PyAny>) -> PyResult<(usize, Option<String>)> {
    if let Ok(i) = sensor.extract::<usize>() {
        return Ok((i, None));
    }
    let name: String = sensor.extract().map_err(|_| ConfigError::new_err(format!("sensor must be a name or an index, got {}", sensor.get_type())))?;
    match names.iter().position(|n| *n == name) {
        Some(i) => Ok((i, None)),
        None => Ok((names.len(), Some(format!("unknown sensor {name:?} (the center has {names:?})")))),
    }
}

fn config_checks(sensors: &[String], window_ns: Nanos, future_tolerance_ns: Nanos) -> PyResult<()> {
    if sensors.is_empty() {
        return Err(ConfigError::new_err("sensors: need at least one sensor name"));
    }
    for (i, n) in sensors.iter().enumerate() {
        if sensors[..i].contains(n) {
            return Err(ConfigError::new_err(format!("sensors: {n:?} is named twice")));
        }
    }
    if window_ns < 0 || future_tolerance_ns < 0 {
        return Err(ConfigError::new_err(format!("window_ns = {window_ns}, future_tolerance_ns = {future_tolerance_ns}: must be non-negative")));
    }
    Ok(())
}

/// A fused track at reference time `t_ns`.
#[pyclass(module = "tiptrack._tiptrack", frozen)]
pub struct FusedTrack {
    #[pyo3(get)]
    t_ns: Nanos,
    #[pyo3(get)]
    tracks_used: usize,
    #[pyo3(get)]
    method: &'static str,
    // Held inline, and the sensor names as indices into the center's shared list: a fusion
    // through Python then makes one small allocation besides the object (the arrays and the
    // names list are made when read).
    names: Arc<[String]>,
    used: Vec<usize>,
    x: [f64; 9],
    p: [f64; 81],
    n: usize,
}

impl FusedTrack {
    fn new<const N: usize>(f: &engine::FusedTrack<N>, names: Arc<[String]>, used: &[usize]) -> Self {
        let (mut x, mut p) = ([0.0; 9], [0.0; 81]);
        for i in 0..N {
            x[i] = f.x[i];
            for j in 0..N {
                p[i * N + j] = f.p[(i, j)];
            }
        }
        Self { t_ns: f.t_ns, tracks_used: f.tracks_used, method: method_name(f.method), names, used: used.to_vec(), x, p, n: N }
    }

    fn sensor_names(&self) -> Vec<&str> {
        self.used.iter().map(|&i| self.names[i].as_str()).collect()
    }
}

#[pymethods]
impl FusedTrack {
    /// Names of the sensors whose tracks went in.
    #[getter]
    fn sensors(&self) -> Vec<&str> {
        self.sensor_names()
    }
    #[getter]
    fn x<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.x[..self.n])
    }
    #[getter(P)]
    fn p<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let n = self.n;
        PyArray2::from_owned_array(py, numpy::ndarray::Array2::from_shape_vec((n, n), self.p[..n * n].to_vec()).expect("shape"))
    }
    fn __repr__(&self) -> String {
        format!("FusedTrack(t_ns={}, method={:?}, sensors={:?}, x={:?})", self.t_ns, self.method, self.sensor_names(), &self.x[..3])
    }
}

pub enum AnyCenter {
    C6(engine::FusionCenter<6>),
    C9(engine::FusionCenter<9>),
}

macro_rules! with_c {
    ($e:expr, $c:ident => $body:expr) => {
        match $e {
            AnyCenter::C6($c) => $body,
            AnyCenter::C9($c) => $body,
        }
    };
}

/// Track fusion center (the patent's Eq. 5): local tracks from the named sensors arrive late and
/// in any interleaving; `fuse(t_ns)` is the BLUE over the latest arrived track of each sensor with
/// their exact cross-covariances. `model` must be the local trackers' motion model.
#[pyclass(module = "tiptrack._tiptrack")]
pub struct FusionCenter {
    /// `None` only while `run_events` has lent it to the engine pipeline.
    inner: Option<AnyCenter>,
    /// Shared with every `FusedTrack` made here.
    names: Arc<[String]>,
    last: VecDeque<String>,
}

impl FusionCenter {
    fn center(&self) -> &AnyCenter {
        self.inner.as_ref().expect("the center is only lent out during run_events")
    }

    fn remember(&mut self, reason: String) {
        if self.last.len() == LAST_REASONS {
            self.last.pop_front();
        }
        self.last.push_back(reason);
    }

    fn names_of(&self, used: &[usize]) -> Vec<String> {
        used.iter().map(|&i| self.names[i].clone()).collect()
    }
}

fn new_center<const N: usize>(cfg: FusionCenterConfig, model: &AnyModel) -> PyResult<engine::FusionCenter<N>> {
    engine::FusionCenter::new(cfg, model.as_dyn::<N>()?).map_err(fusion_err)
}

/// A stand-in tracker for the moment the real one is lent to the engine pipeline (run_events).
fn placeholder(of: &AnyTracker) -> AnyTracker {
    let cfg = LocalTrackerConfig { sensor: String::new(), clock: Clock::with_offset(0), r: Matrix::<3, 3>::identity(), init_derivative_var: [1.0, 1.0] };
    match of {
        AnyTracker::T6(_) => AnyTracker::T6(EngineTracker::new(cfg, Box::new(ConstantVelocity::new(1.0))).expect("valid")),
        AnyTracker::T9(_) => AnyTracker::T9(EngineTracker::new(cfg, Box::new(ConstantAcceleration::new(1.0))).expect("valid")),
    }
}

/// The batch inputs, checked once.
struct Events {
    sensor: Vec<usize>,
    t: Vec<Nanos>,
    z: Vec<Vector<3>>,
    r: Option<Vec<Matrix<3, 3>>>,
    arrival: Vec<Nanos>,
}

impl Events {
    fn get(&self, i: usize) -> SensorEvent {
        SensorEvent { sensor: self.sensor[i], t_sensor_ns: self.t[i], z: self.z[i], r: self.r.as_ref().map(|r| r[i]), arrival_ns: self.arrival[i] }
    }
}

#[pymethods]
impl FusionCenter {
    #[new]
    #[pyo3(signature = (sensors, model, window_ns, future_tolerance_ns=1_000_000))]
    fn new(sensors: Vec<String>, model: &Bound<'_, PyAny>, window_ns: Nanos, future_tolerance_ns: Nanos) -> PyResult<Self> {
        config_checks(&sensors, window_ns, future_tolerance_ns)?;
        let model = AnyModel::extract(model)?;
        let cfg = FusionCenterConfig { sensors: sensors.len(), window_ns, future_tolerance_ns };
        let inner = match model.dim() {
            6 => AnyCenter::C6(new_center::<6>(cfg, &model)?),
            _ => AnyCenter::C9(new_center::<9>(cfg, &model)?),
        };
        Ok(Self { inner: Some(inner), names: sensors.into(), last: VecDeque::new() })
    }

    #[getter]
    fn sensors(&self) -> Vec<String> {
        self.names.to_vec()
    }

    #[getter]
    fn dim(&self) -> usize {
        match self.center() {
            AnyCenter::C6(_) => 6,
            AnyCenter::C9(_) => 9,
        }
    }

    #[getter]
    fn window_ns(&self) -> Nanos {
        with_c!(self.center(), c => c.config().window_ns)
    }

    /// The latest arrival time seen (None before the first track).
    #[getter]
    fn now_ns(&self) -> Option<Nanos> {
        with_c!(self.center(), c => c.now_ns())
    }

    /// A local track of `sensor` (name or index) arrives at reference time `arrival_ns`.
    /// Returns True if it was accepted; a refused track is counted by reason (`rejections()`,
    /// `last_rejections`) and changes nothing. A track from a tracker named like another of the
    /// center's sensors raises InvalidInputError (a wiring mistake, not a data problem).
    fn on_track(&mut self, sensor: &Bound<'_, PyAny>, track: &Bound<'_, LocalTrack>, arrival_ns: Nanos) -> PyResult<bool> {
        let (i, unknown) = sensor_index(&self.names, sensor)?;
        let track = track.get();
        if let Some(slot) = self.names.get(i) {
            if track.sensor_name() != slot && self.names.iter().any(|n| n == track.sensor_name()) {
                return Err(InvalidInputError::new_err(format!("a track of sensor {:?} was given as sensor {slot:?}", track.sensor_name())));
            }
        }
        let res: Result<(), Rejection> = match (self.inner.as_mut().expect("not lent"), &track.engine) {
            (AnyCenter::C6(c), EngineTrack::T6(t)) => c.on_track(i, t, arrival_ns).map(|_| ()),
            (AnyCenter::C9(c), EngineTrack::T9(t)) => c.on_track(i, t, arrival_ns).map(|_| ()),
            (_, EngineTrack::T6(_)) => return Err(dim_err("track", format!("a {}-state track", self.dim()), "a 6-state track".into())),
            (_, EngineTrack::T9(_)) => return Err(dim_err("track", format!("a {}-state track", self.dim()), "a 9-state track".into())),
        };
        match res {
            Ok(()) => Ok(true),
            Err(e) => {
                let named = match (&e, unknown) {
                    (Rejection::UnknownSensor { .. }, Some(msg)) => msg,
                    _ => {
                        let name = self.names.get(i).map_or_else(|| i.to_string(), |n| format!("{n:?}"));
                        format!("sensor {name}: {e}")
                    }
                };
                self.remember(named);
                Ok(false)
            }
        }
    }

    /// Refused tracks so far, per reason.
    fn rejections<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        with_c!(self.center(), c => rejections_dict(py, &c.rejections()))
    }

    /// The last refused tracks' reasons, oldest first (at most 16).
    #[getter]
    fn last_rejections(&self) -> Vec<String> {
        self.last.iter().cloned().collect()
    }

    /// What the reorder buffer did (in-order and late tracks, replay depth, committed events).
    fn reorder_stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        with_c!(self.center(), c => reorder_dict(py, &c.reorder_stats()))
    }

    /// Per sensor (in the center's order): a dict with "sensor", "exact" (the joint covariance
    /// describes its latest applied track exactly: no fallback in progress), "next_seq", "held"
    /// (tracks waiting for an earlier one), "reordered", "gaps" (sequence numbers given up),
    /// "fallbacks" (re-initialisations after a gap) and "resync_residual" (None when exact).
    fn sensor_status<'py>(&self, py: Python<'py>) -> PyResult<Vec<Bound<'py, PyDict>>> {
        let st = with_c!(self.center(), c => c.sensor_status());
        st.iter()
            .zip(self.names.iter())
            .map(|(s, name)| {
                let d = PyDict::new(py);
                d.set_item("sensor", name)?;
                d.set_item("exact", s.exact)?;
                d.set_item("next_seq", s.next_seq)?;
                d.set_item("held", s.held)?;
                d.set_item("reordered", s.reordered)?;
                d.set_item("gaps", s.gaps)?;
                d.set_item("fallbacks", s.fallbacks)?;
                d.set_item("resync_residual", s.resync_residual)?;
                Ok(d)
            })
            .collect()
    }

    /// Optimal fusions whose joint covariance was singular (start-up) and needed diagonal loading.
    #[getter]
    fn regularised_fusions(&self) -> u64 {
        with_c!(self.center(), c => c.regularised_fusions())
    }

    /// Fusion at reference time `t_ns` over the tracks arrived so far. `method`: "optimal" (BLUE
    /// with the exact cross-covariances; a sensor resynchronising after a gap is combined by
    /// covariance intersection), "independent" (ignores them; overconfident, for comparison),
    /// "ci_trace" / "ci_det" (covariance intersection minimising tr / det of the position block),
    /// "ci_full_trace" / "ci_full_det" (of the whole covariance).
    #[pyo3(signature = (t_ns, method="optimal"))]
    fn fuse(&mut self, t_ns: Nanos, method: &str) -> PyResult<FusedTrack> {
        let m = self::method(method)?;
        let names = self.names.clone();
        with_c!(self.inner.as_mut().expect("not lent"), c => {
            let f = c.fuse_with(t_ns, m).map_err(fusion_err)?;
            Ok(FusedTrack::new(&f, names, c.used_sensors()))
        })
    }

    /// The gains L_i of the last optimal fusion, (m, n, n), in the order of its `sensors`.
    fn gains<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        with_c!(self.center(), c => {
            let g = c.gains();
            let n = g.first().map_or(self.dim(), |m| m.nrows());
            PyArray3::from_owned_array(py, numpy::ndarray::Array3::from_shape_fn((g.len(), n, n), |(k, i, j)| g[k][(i, j)]))
        })
    }

    /// For inspection: the sensors with a track by `t_ns`, their tracks (m, n) and their joint
    /// error covariance Σ (m·n, m·n), all predicted to `t_ns`.
    fn joint<'py>(&self, py: Python<'py>, t_ns: Nanos) -> PyResult<(Vec<String>, Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>)> {
        with_c!(self.center(), c => {
            let (used, xs, cov) = c.joint_at(t_ns).map_err(fusion_err)?;
            let n = xs[0].len();
            let x = numpy::ndarray::Array2::from_shape_fn((xs.len(), n), |(k, i)| xs[k][i]);
            Ok((self.names_of(&used), PyArray2::from_owned_array(py, x), dense(py, &cov.to_dense())))
        })
    }

    /// The patent's terms at `t_ns` with the last of `joint(t_ns)`'s sensors as reference:
    /// dict with "M" = [M_ij] ((m−1)n square), "N" = [N_1; …; N_{m−1}] ((m−1)n × n), "M_n" (n × n)
    /// and "sensors".
    fn patent_terms<'py>(&self, py: Python<'py>, t_ns: Nanos) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        with_c!(self.center(), c => {
            let (used, _, _) = c.joint_at(t_ns).map_err(fusion_err)?;
            let t = c.patent_terms(t_ns).map_err(fusion_err)?;
            d.set_item("M", dense(py, &t.m))?;
            d.set_item("N", dense(py, &t.n))?;
            d.set_item("M_n", to_py_mat(py, &t.m_n))?;
            d.set_item("sensors", self.names_of(&used))?;
        });
        Ok(d)
    }

    /// Runs raw sensor events through `trackers` (one per sensor, in the center's order), this
    /// center and optionally `centralized`, fusing with `method` every `fusion_period_ns` on the
    /// reference clock: one call for the whole stream. Events are in arrival order: `sensor` (k,)
    /// indices, `t_sensor_ns` (k,) on each sensor's clock, `z` (k, 3), `R` (k, 3, 3) or None (the
    /// trackers' defaults), `arrival_ns` (k,). Returns a dict: "t_ns" (f,), "x" (f, n),
    /// "P" (f, n, n), "tracks_used" (f,), and counts "accepted", "tracker_errors", "unknown_sensor"
    /// (refusals by the center are in `rejections()`).
    #[pyo3(signature = (trackers, sensor, t_sensor_ns, z, arrival_ns, *, R=None, fusion_period_ns=20_000_000, method="optimal", centralized=None))]
    #[allow(non_snake_case)]
    fn run_events<'py>(
        &mut self,
        py: Python<'py>,
        trackers: Vec<PyRefMut<'py, LocalTracker>>,
        sensor: &Bound<'py, PyAny>,
        t_sensor_ns: &Bound<'py, PyAny>,
        z: &Bound<'py, PyAny>,
        arrival_ns: &Bound<'py, PyAny>,
        R: Option<PyReadonlyArray3<'py, f64>>,
        fusion_period_ns: Nanos,
        method: &str,
        centralized: Option<PyRefMut<'py, CentralizedFilter>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        use crate::errors::{float64_array2, int64_array};
        let (sensor, t_sensor_ns) = (int64_array(py, "sensor", sensor)?, int64_array(py, "t_sensor_ns", t_sensor_ns)?);
        let (z, arrival_ns) = (float64_array2(py, "z", z)?, int64_array(py, "arrival_ns", arrival_ns)?);
        let m = self::method(method)?;
        if trackers.len() != self.names.len() {
            return Err(ConfigError::new_err(format!("need one tracker per sensor ({}), got {}", self.names.len(), trackers.len())));
        }
        if fusion_period_ns <= 0 {
            return Err(ConfigError::new_err(format!("fusion_period_ns = {fusion_period_ns}: must be positive")));
        }
        let k = sensor.len();
        let (s, t, zs, a) = (sensor.as_array(), t_sensor_ns.as_array(), z.as_array(), arrival_ns.as_array());
        if t.len() != k || a.len() != k {
            return Err(dim_err("t_sensor_ns / arrival_ns", format!("({k},)"), format!("({},) / ({},)", t.len(), a.len())));
        }
        if zs.shape() != [k, 3] {
            return Err(dim_err("z", format!("({k}, 3)"), format!("{:?}", z.shape())));
        }
        let r = match &R {
            Some(r) if r.shape() != [k, 3, 3] => return Err(dim_err("R", format!("({k}, 3, 3)"), format!("{:?}", r.shape()))),
            Some(r) => {
                let r = r.as_array();
                Some((0..k).map(|e| Matrix::<3, 3>::from_fn(|i, j| r[[e, i, j]])).collect())
            }
            None => None,
        };
        if a.iter().zip(a.iter().skip(1)).any(|(x, y)| y < x) {
            return Err(TimeOrderError::new_err("arrival_ns must be in arrival order (non-decreasing)"));
        }
        // Negative sensor indices become "unknown" (counted), like any index out of range.
        let ev = Events {
            sensor: s.iter().map(|&i| usize::try_from(i).unwrap_or(usize::MAX)).collect(),
            t: t.to_vec(),
            z: (0..k).map(|e| Vector::<3>::new(zs[[e, 0]], zs[[e, 1]], zs[[e, 2]])).collect(),
            r,
            arrival: a.to_vec(),
        };
        let mut trackers = trackers;
        let mut centralized = centralized;
        let center = self.inner.take().expect("not lent");
        let (center, out) = match center {
            AnyCenter::C6(c) => {
                let (c, o) = run::<6>(py, c, &mut trackers, centralized.as_deref_mut(), &ev, fusion_period_ns, m)?;
                (AnyCenter::C6(c), o)
            }
            AnyCenter::C9(c) => {
                let (c, o) = run::<9>(py, c, &mut trackers, centralized.as_deref_mut(), &ev, fusion_period_ns, m)?;
                (AnyCenter::C9(c), o)
            }
        };
        self.inner = Some(center);
        out
    }

    fn __repr__(&self) -> String {
        format!("FusionCenter(sensors={:?}, dim={}, window_ns={})", self.names, self.dim(), self.window_ns())
    }
}

/// Engine trackers and centralized filter of a given size, moved out of their Python objects.
trait Sized6or9<const N: usize> {
    fn take_tracker(t: &mut AnyTracker) -> Option<EngineTracker<N>>;
    fn put_tracker(t: EngineTracker<N>) -> AnyTracker;
    fn take_central(c: &mut AnyCentral) -> Option<engine::CentralizedFilter<N>>;
    fn put_central(c: engine::CentralizedFilter<N>) -> AnyCentral;
}

struct Sizes;

impl Sized6or9<6> for Sizes {
    fn take_tracker(t: &mut AnyTracker) -> Option<EngineTracker<6>> {
        match t {
            AnyTracker::T6(_) => match std::mem::replace(t, placeholder(t)) {
                AnyTracker::T6(e) => Some(e),
                _ => unreachable!(),
            },
            _ => None,
        }
    }
    fn put_tracker(t: EngineTracker<6>) -> AnyTracker {
        AnyTracker::T6(t)
    }
    fn take_central(c: &mut AnyCentral) -> Option<engine::CentralizedFilter<6>> {
        match std::mem::replace(c, AnyCentral::Lent) {
            AnyCentral::C6(e) => Some(e),
            other => {
                *c = other;
                None
            }
        }
    }
    fn put_central(c: engine::CentralizedFilter<6>) -> AnyCentral {
        AnyCentral::C6(c)
    }
}

impl Sized6or9<9> for Sizes {
    fn take_tracker(t: &mut AnyTracker) -> Option<EngineTracker<9>> {
        match t {
            AnyTracker::T9(_) => match std::mem::replace(t, placeholder(t)) {
                AnyTracker::T9(e) => Some(e),
                _ => unreachable!(),
            },
            _ => None,
        }
    }
    fn put_tracker(t: EngineTracker<9>) -> AnyTracker {
        AnyTracker::T9(t)
    }
    fn take_central(c: &mut AnyCentral) -> Option<engine::CentralizedFilter<9>> {
        match std::mem::replace(c, AnyCentral::Lent) {
            AnyCentral::C9(e) => Some(e),
            other => {
                *c = other;
                None
            }
        }
    }
    fn put_central(c: engine::CentralizedFilter<9>) -> AnyCentral {
        AnyCentral::C9(c)
    }
}

/// The engine's `run_events` on the lent pieces; everything is given back before returning.
fn run<'py, const N: usize>(
    py: Python<'py>,
    center: engine::FusionCenter<N>,
    trackers: &mut [PyRefMut<'py, LocalTracker>],
    centralized: Option<&mut CentralizedFilter>,
    ev: &Events,
    period: Nanos,
    m: Method,
) -> PyResult<(engine::FusionCenter<N>, PyResult<Bound<'py, PyDict>>)>
where
    Sizes: Sized6or9<N>,
{
    let mut lent = Vec::with_capacity(trackers.len());
    for (i, t) in trackers.iter_mut().enumerate() {
        match <Sizes as Sized6or9<N>>::take_tracker(&mut t.inner) {
            Some(e) => lent.push(e),
            None => {
                for (t, e) in trackers.iter_mut().zip(lent) {
                    t.inner = <Sizes as Sized6or9<N>>::put_tracker(e);
                }
                return Ok((center, Err(dim_err(&format!("trackers[{i}]"), format!("a {N}-state tracker"), "another size".into()))));
            }
        }
    }
    let central = match centralized {
        Some(c) => match <Sizes as Sized6or9<N>>::take_central(&mut c.inner) {
            Some(e) => Some((c, e)),
            None => {
                for (t, e) in trackers.iter_mut().zip(lent) {
                    t.inner = <Sizes as Sized6or9<N>>::put_tracker(e);
                }
                return Ok((center, Err(dim_err("centralized", format!("a {N}-state filter"), "another size".into()))));
            }
        },
        None => None,
    };
    let (central_py, central_engine) = match central {
        Some((c, e)) => (Some(c), Some(e)),
        None => (None, None),
    };
    let events: Vec<SensorEvent> = (0..ev.t.len()).map(|i| ev.get(i)).collect();
    let mut p = Pipeline::new(lent, center, central_engine);
    let (mut ts, mut xs, mut ps, mut used) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let accepted = engine::run_events(&mut p, &events, period, m, |f| {
        ts.push(f.t_ns);
        xs.extend_from_slice(f.x.as_slice());
        for i in 0..N {
            for j in 0..N {
                ps.push(f.p[(i, j)]);
            }
        }
        used.push(f.tracks_used as i64);
    });
    let Pipeline { trackers: back, center, centralized, tracker_errors, unknown_sensor } = p;
    for (t, e) in trackers.iter_mut().zip(back) {
        t.inner = <Sizes as Sized6or9<N>>::put_tracker(e);
    }
    if let (Some(c), Some(e)) = (central_py, centralized) {
        c.inner = <Sizes as Sized6or9<N>>::put_central(e);
    }
    let f = ts.len();
    let out = (|| {
        let d = PyDict::new(py);
        d.set_item("t_ns", PyArray1::from_vec(py, ts))?;
        d.set_item("x", PyArray2::from_owned_array(py, numpy::ndarray::Array2::from_shape_vec((f, N), xs).expect("shape")))?;
        d.set_item("P", PyArray3::from_owned_array(py, numpy::ndarray::Array3::from_shape_vec((f, N, N), ps).expect("shape")))?;
        d.set_item("tracks_used", PyArray1::from_vec(py, used))?;
        d.set_item("accepted", accepted)?;
        d.set_item("tracker_errors", tracker_errors)?;
        d.set_item("unknown_sensor", unknown_sensor)?;
        Ok(d)
    })();
    Ok((center, out))
}

pub enum AnyCentral {
    C6(engine::CentralizedFilter<6>),
    C9(engine::CentralizedFilter<9>),
    /// Only while `FusionCenter.run_events` has lent it to the engine pipeline.
    Lent,
}

macro_rules! with_z {
    ($e:expr, $c:ident => $body:expr) => {
        match $e {
            AnyCentral::C6($c) => $body,
            AnyCentral::C9($c) => $body,
            AnyCentral::Lent => unreachable!("the centralized filter is only lent out during run_events"),
        }
    };
}

/// Centralized reference: one Kalman filter over every raw position measurement of every sensor,
/// late ones placed at their time by buffer-and-replay. With the same delays it is the optimum
/// the fusion center is measured against.
#[pyclass(module = "tiptrack._tiptrack")]
pub struct CentralizedFilter {
    inner: AnyCentral,
    names: Vec<String>,
}

fn new_central<const N: usize>(cfg: CentralizedConfig, model: &AnyModel) -> PyResult<engine::CentralizedFilter<N>> {
    engine::CentralizedFilter::new(cfg, model.as_dyn::<N>()?).map_err(fusion_err)
}

#[pymethods]
impl CentralizedFilter {
    #[new]
    #[pyo3(signature = (sensors, model, window_ns, future_tolerance_ns=1_000_000, *, init_velocity_var=1e4, init_acceleration_var=1e6))]
    fn new(
        sensors: Vec<String>,
        model: &Bound<'_, PyAny>,
        window_ns: Nanos,
        future_tolerance_ns: Nanos,
        init_velocity_var: f64,
        init_acceleration_var: f64,
    ) -> PyResult<Self> {
        config_checks(&sensors, window_ns, future_tolerance_ns)?;
        for (k, v) in [("init_velocity_var", init_velocity_var), ("init_acceleration_var", init_acceleration_var)] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(ConfigError::new_err(format!("{k} = {v}: must be positive and finite")));
            }
        }
        let model = AnyModel::extract(model)?;
        let cfg = CentralizedConfig { sensors: sensors.len(), window_ns, future_tolerance_ns, init_derivative_var: [init_velocity_var, init_acceleration_var] };
        let inner = match model.dim() {
            6 => AnyCentral::C6(new_central::<6>(cfg, &model)?),
            _ => AnyCentral::C9(new_central::<9>(cfg, &model)?),
        };
        Ok(Self { inner, names: sensors })
    }

    #[getter]
    fn sensors(&self) -> Vec<String> {
        self.names.clone()
    }

    /// Measurement `z` (covariance `R`) of `sensor` (name or index), taken at *reference* time
    /// `t_ns`, arrives at `arrival_ns`. True if accepted; refusals are counted (`rejections()`).
    #[pyo3(signature = (sensor, t_ns, z, R, arrival_ns))]
    #[allow(non_snake_case)]
    fn on_measurement(&mut self, sensor: &Bound<'_, PyAny>, t_ns: Nanos, z: &Bound<'_, PyAny>, R: &Bound<'_, PyAny>, arrival_ns: Nanos) -> PyResult<bool> {
        let (i, _) = sensor_index(&self.names, sensor)?;
        let z = vector::<3>("z", z)?;
        let r = crate::convert::matrix::<3, 3>("R", R)?;
        Ok(with_z!(&mut self.inner, c => c.on_measurement(i, t_ns, &z, &r, arrival_ns).is_ok()))
    }

    /// The estimate (x, P) at reference time `t_ns` from the measurements arrived so far.
    fn estimate<'py>(&self, py: Python<'py>, t_ns: Nanos) -> PyResult<(Bound<'py, PyArray1<f64>>, Bound<'py, PyArray2<f64>>)> {
        with_z!(&self.inner, c => {
            let g = c.estimate(t_ns).map_err(fusion_err)?;
            Ok((to_py_vec(py, &g.x), to_py_mat(py, &g.p)))
        })
    }

    fn rejections<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        with_z!(&self.inner, c => rejections_dict(py, &c.rejections()))
    }

    fn reorder_stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        with_z!(&self.inner, c => reorder_dict(py, &c.reorder_stats()))
    }

    /// Updates the filter refused (S not positive definite); the state was then only predicted.
    #[getter]
    fn filter_failures(&self) -> u64 {
        with_z!(&self.inner, c => c.filter_failures())
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<FusionCenter>()?;
    m.add_class::<FusedTrack>()?;
    m.add_class::<CentralizedFilter>()?;
    Ok(())
}
