//! Calibration for Python: pivot, paired-point registration, hand-eye, temporal, dwells.
//!
//! Thin: 4×4 numpy poses in, engine call (tiptrack_core::calib), numpy out. Every engine
//! CalibError becomes a specific exception (errors.rs): degenerate motion → CalibrationError.

use crate::convert::{to_py_mat, to_py_vec};
use crate::errors::{dim_err, PyEngineErr};
use nalgebra::{Matrix4, Vector3};
use numpy::{PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;
use tiptrack_core::calib::{self, CalibError, DwellOptions, PivotMethod, PivotOptions, PositionHandEyeOptions, TemporalOptions};
use tiptrack_core::Nanos;

fn engine(e: CalibError) -> PyErr {
    PyEngineErr::from(e).into()
}

/// Any array-like as a float64 ndarray (lists, int arrays), so callers need not cast.
fn as_f64<'py>(a: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
    a.py().import("numpy")?.call_method1("ascontiguousarray", (a, "float64"))
}

/// (n, 4, 4) poses.
fn poses(what: &str, a: &Bound<'_, PyAny>) -> PyResult<Vec<Matrix4<f64>>> {
    let arr = as_f64(a)?;
    let arr: PyReadonlyArray3<'_, f64> =
        arr.extract().map_err(|_| dim_err(what, "(n, 4, 4)".into(), format!("{}-d", arr.getattr("ndim").map(|d| d.to_string()).unwrap_or_default())))?;
    let sh = arr.shape();
    if sh[1] != 4 || sh[2] != 4 {
        return Err(dim_err(what, "(n, 4, 4)".into(), format!("({}, {}, {})", sh[0], sh[1], sh[2])));
    }
    let v = arr.as_array();
    Ok((0..sh[0]).map(|k| Matrix4::from_fn(|i, j| v[[k, i, j]])).collect())
}

/// (n, 3) points.
fn points(what: &str, a: &Bound<'_, PyAny>) -> PyResult<Vec<Vector3<f64>>> {
    let arr = as_f64(a)?;
    let arr: PyReadonlyArray2<'_, f64> = arr.extract().map_err(|_| dim_err(what, "(n, 3)".into(), "another shape".into()))?;
    let sh = arr.shape();
    if sh[1] != 3 {
        return Err(dim_err(what, "(n, 3)".into(), format!("({}, {})", sh[0], sh[1])));
    }
    let v = arr.as_array();
    Ok((0..sh[0]).map(|k| Vector3::new(v[[k, 0]], v[[k, 1]], v[[k, 2]])).collect())
}

fn point(what: &str, a: &Bound<'_, PyAny>) -> PyResult<Vector3<f64>> {
    let arr = as_f64(a)?;
    let arr: PyReadonlyArray1<'_, f64> = arr.extract().map_err(|_| dim_err(what, "(3,)".into(), "another shape".into()))?;
    match arr.as_slice() {
        Ok([x, y, z]) => Ok(Vector3::new(*x, *y, *z)),
        _ => Err(dim_err(what, "(3,)".into(), format!("({},)", arr.len()))),
    }
}

/// (n,) integer nanoseconds; floats are refused (seconds passed by mistake would be silently wrong).
fn times(what: &str, a: &Bound<'_, PyAny>) -> PyResult<Vec<Nanos>> {
    if let Ok(arr) = a.extract::<PyReadonlyArray1<'_, i64>>() {
        return Ok(arr.as_array().to_vec());
    }
    a.extract::<Vec<i64>>().map_err(|_| dim_err(what, "(n,) int64 nanoseconds".into(), a.get_type().to_string()))
}

fn rows3<'py>(py: Python<'py>, ps: &[Vector3<f64>]) -> Bound<'py, PyArray2<f64>> {
    let rows: Vec<Vec<f64>> = ps.iter().map(|p| vec![p.x, p.y, p.z]).collect();
    PyArray2::from_vec2(py, &rows).unwrap_or_else(|_| PyArray2::zeros(py, [0, 3], false))
}

// ---------------------------------------------------------------------------------------------
// Pivot

/// Result of [`pivot_calibration`]: tip in the tool frame, pivot in the tracker frame, mm.
#[pyclass(module = "tiptrack._tiptrack", frozen)]
pub struct PivotResult(calib::PivotResult);

#[pymethods]
impl PivotResult {
    #[getter]
    fn tip_offset<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        to_py_vec(py, &self.0.tip_offset)
    }
    #[getter]
    fn pivot_point<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        to_py_vec(py, &self.0.pivot_point)
    }
    /// RMS 3-D tip scatter, mm (as PLUS / Slicer).
    #[getter]
    fn rms_mm(&self) -> f64 {
        self.0.rms_mm
    }
    /// Per-coordinate RMS, mm (scikit-surgery's residual_error; = rms_mm / √3).
    #[getter]
    fn rms_component_mm(&self) -> f64 {
        self.0.rms_component_mm
    }
    #[getter]
    fn tip_offset_cov<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        to_py_mat(py, &self.0.tip_offset_cov)
    }
    #[getter]
    fn pivot_point_cov<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        to_py_mat(py, &self.0.pivot_point_cov)
    }
    #[getter]
    fn inliers(&self) -> Vec<usize> {
        self.0.inliers.clone()
    }
    #[getter]
    fn rotation_spread_deg(&self) -> (f64, f64) {
        self.0.rotation_spread_deg
    }
    /// Lag-1 correlation of consecutive residuals, and the factor the covariances carry for it.
    #[getter]
    fn residual_lag1(&self) -> f64 {
        self.0.residual_lag1
    }
    #[getter]
    fn correlation_inflation(&self) -> f64 {
        self.0.correlation_inflation
    }
    /// `StylusTipToStylus` (4×4): identity rotation, the tip offset as translation.
    fn tip_to_tool<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        to_py_mat(py, &self.0.tip_to_tool())
    }
    fn __repr__(&self) -> String {
        let (t, p) = (self.0.tip_offset, self.0.pivot_point);
        format!(
            "PivotResult(tip_offset=[{:.3}, {:.3}, {:.3}], pivot_point=[{:.3}, {:.3}, {:.3}], rms_mm={:.3}, inliers={})",
            t.x, t.y, t.z, p.x, p.y, p.z, self.0.rms_mm, self.0.inliers.len()
        )
    }
}

/// Pivot calibration of (n, 4, 4) `ToolToTracker` poses (Yaniv, SPIE 9415 2015).
#[pyfunction]
#[pyo3(signature = (tool_to_tracker, method="lsq", *, min_rotation_deg=15.0, ransac_iterations=200,
                    ransac_threshold_mm=2.0, ransac_min_inlier_fraction=0.5, seed=0x7177))]
fn pivot_calibration(
    tool_to_tracker: &Bound<'_, PyAny>,
    method: &str,
    min_rotation_deg: f64,
    ransac_iterations: usize,
    ransac_threshold_mm: f64,
    ransac_min_inlier_fraction: f64,
    seed: u64,
) -> PyResult<PivotResult> {
    let method = match method {
        "lsq" => PivotMethod::LeastSquares,
        "sphere" => PivotMethod::SphereFit,
        "ransac" => PivotMethod::Ransac {
            iterations: ransac_iterations,
            threshold_mm: ransac_threshold_mm,
            min_inlier_fraction: ransac_min_inlier_fraction,
            seed,
        },
        other => return Err(crate::errors::ConfigError::new_err(format!("method must be 'lsq', 'sphere' or 'ransac', got {other:?}"))),
    };
    let ps = poses("tool_to_tracker", tool_to_tracker)?;
    calib::pivot_calibration(&ps, &PivotOptions { method, min_rotation_deg }).map(PivotResult).map_err(engine)
}

// ---------------------------------------------------------------------------------------------
// Paired-point registration

/// `MovingToFixed` from [`register_points`], with Fitzpatrick's predictions for its fiducials.
#[pyclass(module = "tiptrack._tiptrack", frozen)]
pub struct Registration {
    reg: calib::Registration,
    fixed: Vec<Vector3<f64>>,
}

#[pymethods]
impl Registration {
    /// `MovingToFixed` 4×4 [sR t; 0 1].
    #[getter]
    fn matrix<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        to_py_mat(py, &self.reg.matrix())
    }
    #[getter]
    fn rotation<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        to_py_mat(py, &self.reg.rotation)
    }
    #[getter]
    fn translation<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        to_py_vec(py, &self.reg.translation)
    }
    #[getter]
    fn scale(&self) -> f64 {
        self.reg.scale
    }
    /// RMS fiducial registration error, mm.
    #[getter]
    fn fre_mm(&self) -> f64 {
        self.reg.fre_mm
    }
    /// Expected RMS target registration error at `target` (fixed frame, mm) for an RMS fiducial
    /// localisation error `fle_rms` (mm): √⟨TRE²⟩ (Fitzpatrick, West & Maurer, IEEE TMI 17(5) 1998).
    fn expected_tre(&self, target: &Bound<'_, PyAny>, fle_rms: f64) -> PyResult<f64> {
        let t = point("target", target)?;
        calib::expected_tre_squared(&self.fixed, fle_rms * fle_rms, &t).map(f64::sqrt).map_err(engine)
    }
    /// Expected RMS FRE for an RMS FLE `fle_rms`: √((1 − 2/N) FLE²) (same reference).
    fn expected_fre(&self, fle_rms: f64) -> f64 {
        calib::expected_fre_squared(self.fixed.len(), fle_rms * fle_rms).sqrt()
    }
    fn apply<'py>(&self, py: Python<'py>, moving: &Bound<'_, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let ps: Vec<Vector3<f64>> = points("moving", moving)?.iter().map(|p| self.reg.apply(p)).collect();
        Ok(rows3(py, &ps))
    }
    fn __repr__(&self) -> String {
        format!("Registration(fre_mm={:.4}, scale={}, n={})", self.reg.fre_mm, self.reg.scale, self.fixed.len())
    }
}

/// Paired-point registration fixed ≈ s R moving + t (Arun 1987; scale: Umeyama 1991).
#[pyfunction]
#[pyo3(signature = (fixed, moving, scale=false))]
fn register_points(fixed: &Bound<'_, PyAny>, moving: &Bound<'_, PyAny>, scale: bool) -> PyResult<Registration> {
    let (f, m) = (points("fixed", fixed)?, points("moving", moving)?);
    let reg = calib::register_points(&f, &m, scale).map_err(engine)?;
    Ok(Registration { reg, fixed: f })
}

// ---------------------------------------------------------------------------------------------
// Hand-eye

// The signatures spell the engine's default out so that Python's signature (and the stubs) show
// the number; this keeps the two equal.
const _: () = assert!(calib::MIN_HAND_EYE_ROTATION_DEG == 10.0);

/// Result of [`hand_eye`]: X = `EMToOptical`, Y = `SensorToMarker` with A_i Y = X B_i.
#[pyclass(module = "tiptrack._tiptrack", frozen)]
pub struct HandEyeResult(calib::HandEyeResult);

#[pymethods]
impl HandEyeResult {
    #[getter]
    fn em_to_optical<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        to_py_mat(py, &self.0.em_to_optical)
    }
    #[getter]
    fn sensor_to_marker<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        to_py_mat(py, &self.0.sensor_to_marker)
    }
    #[getter]
    fn rms_translation_mm(&self) -> f64 {
        self.0.rms_translation_mm
    }
    #[getter]
    fn rms_rotation_deg(&self) -> f64 {
        self.0.rms_rotation_deg
    }
    #[getter]
    fn rotation_spread_deg(&self) -> (f64, f64) {
        self.0.rotation_spread_deg
    }
    /// 6×6 covariance of X over (δθ rad, δt mm): R̂ = R Exp(δθ), δθ about the EM axes; t̂ = t + δt.
    #[getter]
    fn em_to_optical_cov<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        to_py_mat(py, &self.0.em_to_optical_cov)
    }
    /// 6×6 covariance of Y over (δθ rad, δt mm), δθ about the sensor axes, δt in the marker frame.
    #[getter]
    fn sensor_to_marker_cov<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        to_py_mat(py, &self.0.sensor_to_marker_cov)
    }
    /// 1σ of X's rotation about each EM axis, degrees.
    #[getter]
    fn rotation_sd_deg<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        to_py_vec(py, &self.0.rotation_sd_deg())
    }
    /// 1σ of X's translation along each optical axis, mm.
    #[getter]
    fn translation_sd_mm<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        to_py_vec(py, &self.0.translation_sd_mm())
    }
    fn __repr__(&self) -> String {
        format!("HandEyeResult(rms_translation_mm={:.3}, rms_rotation_deg={:.3})", self.0.rms_translation_mm, self.0.rms_rotation_deg)
    }
}

/// 6-DoF hand-eye from paired (n, 4, 4) `MarkerToOptical` (A) and `SensorToEM` (B) poses:
/// "axxb" Park & Martin 1994 on relative motions, "axyb" Shah 2013 on the poses.
#[pyfunction]
#[pyo3(signature = (marker_to_optical, sensor_to_em, method="axxb", *, min_rotation_deg=10.0))]
fn hand_eye(marker_to_optical: &Bound<'_, PyAny>, sensor_to_em: &Bound<'_, PyAny>, method: &str, min_rotation_deg: f64) -> PyResult<HandEyeResult> {
    let (a, b) = (poses("marker_to_optical", marker_to_optical)?, poses("sensor_to_em", sensor_to_em)?);
    let r = match method {
        "axxb" => calib::hand_eye_axxb(&a, &b, min_rotation_deg),
        "axyb" => calib::hand_eye_axyb(&a, &b, min_rotation_deg),
        other => return Err(crate::errors::ConfigError::new_err(format!("method must be 'axxb' or 'axyb', got {other:?}"))),
    };
    r.map(HandEyeResult).map_err(engine)
}

/// Result of [`hand_eye_position_only`].
#[pyclass(module = "tiptrack._tiptrack", frozen)]
pub struct PositionHandEyeResult(calib::PositionHandEyeResult);

#[pymethods]
impl PositionHandEyeResult {
    #[getter]
    fn em_to_optical<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        to_py_mat(py, &self.0.em_to_optical)
    }
    /// The coil in the marker frame, mm.
    #[getter]
    fn coil_in_marker<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        to_py_vec(py, &self.0.coil_in_marker)
    }
    #[getter]
    fn rms_mm(&self) -> f64 {
        self.0.rms_mm
    }
    #[getter]
    fn iterations(&self) -> usize {
        self.0.iterations
    }
    #[getter]
    fn rotation_spread_deg(&self) -> (f64, f64) {
        self.0.rotation_spread_deg
    }
    /// 6×6 covariance of X over (δθ rad, δt mm), as HandEyeResult.em_to_optical_cov.
    #[getter]
    fn em_to_optical_cov<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        to_py_mat(py, &self.0.em_to_optical_cov)
    }
    /// 3×3 covariance of coil_in_marker, mm² (the coil's orientation there is not observable).
    #[getter]
    fn coil_in_marker_cov<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        to_py_mat(py, &self.0.coil_in_marker_cov)
    }
    #[getter]
    fn rotation_sd_deg<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        to_py_vec(py, &self.0.rotation_sd_deg())
    }
    #[getter]
    fn translation_sd_mm<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        to_py_vec(py, &self.0.translation_sd_mm())
    }
    fn __repr__(&self) -> String {
        format!("PositionHandEyeResult(rms_mm={:.3}, iterations={})", self.0.rms_mm, self.0.iterations)
    }
}

/// Hand-eye for a position-only coil: X p_i = R_i y + t_i, (n, 4, 4) `MarkerToOptical`, (n, 3) coil in EM.
/// With `coil_prior_mm` (y's prior mean, marker frame) and `coil_prior_sd_mm` (its σ per axis):
/// the prior-regularised solver for motion that does not determine y (no least rotation needed;
/// `coil_in_marker_cov` shows which directions the prior set).
#[pyfunction]
#[pyo3(signature = (marker_to_optical, coil_in_em, *, min_rotation_deg=10.0,
                    max_iterations=500, tolerance_mm=1e-9, coil_prior_mm=None, coil_prior_sd_mm=None))]
#[allow(clippy::too_many_arguments)]
fn hand_eye_position_only(
    marker_to_optical: &Bound<'_, PyAny>,
    coil_in_em: &Bound<'_, PyAny>,
    min_rotation_deg: f64,
    max_iterations: usize,
    tolerance_mm: f64,
    coil_prior_mm: Option<Vec<f64>>,
    coil_prior_sd_mm: Option<f64>,
) -> PyResult<PositionHandEyeResult> {
    let (a, p) = (poses("marker_to_optical", marker_to_optical)?, points("coil_in_em", coil_in_em)?);
    match (coil_prior_mm, coil_prior_sd_mm) {
        (None, None) => {
            let opts = PositionHandEyeOptions { min_rotation_deg, max_iterations, tolerance_mm };
            calib::hand_eye_position_only(&a, &p, &opts).map(PositionHandEyeResult).map_err(engine)
        }
        (Some(y0), Some(sd)) => {
            if y0.len() != 3 {
                return Err(dim_err("coil_prior_mm", "3 numbers".into(), format!("{}", y0.len())));
            }
            let y0 = Vector3::new(y0[0], y0[1], y0[2]);
            calib::hand_eye_position_only_with_prior(&a, &p, &y0, sd, max_iterations).map(PositionHandEyeResult).map_err(engine)
        }
        _ => Err(crate::errors::ConfigError::new_err("give coil_prior_mm and coil_prior_sd_mm together")),
    }
}

// ---------------------------------------------------------------------------------------------
// Temporal

/// Result of [`temporal_calibration`]: moving(t) ≈ fixed(t − offset).
#[pyclass(module = "tiptrack._tiptrack", frozen)]
pub struct TemporalResult(calib::TemporalResult);

#[pymethods]
impl TemporalResult {
    /// d, s: subtract it from the moving stream's time stamps; positive when the moving stream is late.
    #[getter]
    fn offset_s(&self) -> f64 {
        self.0.offset_s
    }
    #[getter]
    fn offset_ns(&self) -> Nanos {
        self.0.offset_ns
    }
    /// Standard uncertainty of offset_s (block jackknife), s.
    #[getter]
    fn uncertainty_s(&self) -> f64 {
        self.0.uncertainty_s
    }
    #[getter]
    fn peak_correlation(&self) -> f64 {
        self.0.peak_correlation
    }
    #[getter]
    fn lags_s<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.0.lags_s)
    }
    #[getter]
    fn correlation<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.0.correlation)
    }
    fn __repr__(&self) -> String {
        format!(
            "TemporalResult(offset_s={:+.6}, uncertainty_s={:.6}, peak_correlation={:.3})",
            self.0.offset_s, self.0.uncertainty_s, self.0.peak_correlation
        )
    }
}

/// A stream for the temporal calibration: (n, 3) positions (speed) or (n, 4, 4) poses (speed of
/// the translation, or angular speed).
fn stream_signal(what: &str, t: &Bound<'_, PyAny>, x: &Bound<'_, PyAny>, signal: &str, opts: &TemporalOptions) -> PyResult<calib::temporal::GridSignal> {
    let ts = times(&format!("{what}_t_ns"), t)?;
    let ndim: usize = as_f64(x)?.getattr("ndim")?.extract()?;
    let n_x: usize = x.len()?;
    if n_x != ts.len() {
        return Err(dim_err(&format!("{what}_pos"), format!("({}, ...) like {what}_t_ns", ts.len()), format!("({n_x}, ...)")));
    }
    let r = match (signal, ndim) {
        ("speed", 2) => {
            let ps = points(&format!("{what}_pos"), x)?;
            calib::speed_signal(&ts.into_iter().zip(ps).collect::<Vec<_>>(), opts)
        }
        ("speed", 3) => {
            let ps = poses(&format!("{what}_pos"), x)?;
            let s: Vec<_> = ts.into_iter().zip(ps.iter().map(calib::translation_of)).collect();
            calib::speed_signal(&s, opts)
        }
        ("angular", 3) => {
            let ps = poses(&format!("{what}_pos"), x)?;
            calib::angular_speed_signal(&ts.into_iter().zip(ps).collect::<Vec<_>>(), opts)
        }
        ("angular", _) => return Err(dim_err(&format!("{what}_pos"), "(n, 4, 4) poses for signal='angular'".into(), format!("{ndim}-d"))),
        ("speed", _) => return Err(dim_err(&format!("{what}_pos"), "(n, 3) or (n, 4, 4)".into(), format!("{ndim}-d"))),
        (other, _) => return Err(crate::errors::ConfigError::new_err(format!("signal must be 'speed' or 'angular', got {other:?}"))),
    };
    r.map_err(engine)
}

/// Time offset between two streams by cross-correlating their speeds (frame-independent, so the
/// trackers need not be registered); as PLUS' vtkPlusTemporalCalibrationAlgo with |v| signals.
#[pyfunction]
#[pyo3(signature = (fixed_t_ns, fixed_pos, moving_t_ns, moving_pos, *, signal="speed", step_ns=2_000_000,
                    max_lag_ns=1_000_000_000, half_window_ns=25_000_000, max_gap_ns=250_000_000, min_signal_std=1.0,
                    min_overlap_ns=5_000_000_000, min_correlation=0.5, jackknife_blocks=10))]
#[allow(clippy::too_many_arguments)]
fn temporal_calibration(
    fixed_t_ns: &Bound<'_, PyAny>,
    fixed_pos: &Bound<'_, PyAny>,
    moving_t_ns: &Bound<'_, PyAny>,
    moving_pos: &Bound<'_, PyAny>,
    signal: &str,
    step_ns: Nanos,
    max_lag_ns: Nanos,
    half_window_ns: Nanos,
    max_gap_ns: Nanos,
    min_signal_std: f64,
    min_overlap_ns: Nanos,
    min_correlation: f64,
    jackknife_blocks: usize,
) -> PyResult<TemporalResult> {
    let opts = TemporalOptions {
        step_ns,
        max_lag_ns,
        half_window_ns,
        max_gap_ns,
        min_signal_std,
        min_overlap_ns,
        min_correlation,
        jackknife_blocks,
    };
    let f = stream_signal("fixed", fixed_t_ns, fixed_pos, signal, &opts)?;
    let m = stream_signal("moving", moving_t_ns, moving_pos, signal, &opts)?;
    calib::temporal_offset(&f, &m, &opts).map(TemporalResult).map_err(engine)
}

/// Result of [`temporal_refine`]: moving(t) ≈ fixed(t − offset), from registered positions.
#[pyclass(module = "tiptrack._tiptrack", frozen)]
pub struct RefinedOffset(calib::RefinedOffset);

#[pymethods]
impl RefinedOffset {
    /// d, s, as TemporalResult.offset_s.
    #[getter]
    fn offset_s(&self) -> f64 {
        self.0.offset_s
    }
    #[getter]
    fn offset_ns(&self) -> Nanos {
        self.0.offset_ns
    }
    /// Standard uncertainty of offset_s (block jackknife), s.
    #[getter]
    fn uncertainty_s(&self) -> f64 {
        self.0.uncertainty_s
    }
    /// The jackknife's σ alone, s (uncertainty_s is at least the pairs' spread too).
    #[getter]
    fn jackknife_s(&self) -> f64 {
        self.0.jackknife_s
    }
    /// Each pair's own offset, s.
    #[getter]
    fn pair_offsets_s<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.0.pair_offsets_s)
    }
    /// Fixed points used.
    #[getter]
    fn points(&self) -> usize {
        self.0.points
    }
    /// Fixed points left out as outliers.
    #[getter]
    fn outliers(&self) -> usize {
        self.0.outliers
    }
    /// RMS of the high-passed residual at the offset, mm.
    #[getter]
    fn rms_mm(&self) -> f64 {
        self.0.rms_mm
    }
    #[getter]
    fn iterations(&self) -> usize {
        self.0.iterations
    }
    fn __repr__(&self) -> String {
        format!("RefinedOffset(offset_s={:+.6}, uncertainty_s={:.6}, points={})", self.0.offset_s, self.0.uncertainty_s, self.0.points)
    }
}

/// A temporal offset refined on registered positions (the same point seen by both streams in one
/// frame, after a hand-eye): Gauss–Newton on the high-passed residual against the velocity.
/// `pairs`: (fixed_t_ns, fixed_pos, moving_t_ns, moving_pos) per point, e.g. per coil.
#[pyfunction]
#[pyo3(signature = (pairs, offset_ns, *, window_ns=1_000_000_000, max_gap_ns=100_000_000, iterations=8, jackknife_blocks=10,
                    min_speed_mm_s=5.0))]
fn temporal_refine(
    pairs: &Bound<'_, PyAny>,
    offset_ns: Nanos,
    window_ns: Nanos,
    max_gap_ns: Nanos,
    iterations: usize,
    jackknife_blocks: usize,
    min_speed_mm_s: f64,
) -> PyResult<RefinedOffset> {
    let mut data = Vec::new();
    for (k, item) in pairs.try_iter()?.enumerate() {
        let item = item?;
        if item.len()? != 4 {
            return Err(dim_err(&format!("pairs[{k}]"), "(fixed_t_ns, fixed_pos, moving_t_ns, moving_pos)".into(), format!("{} items", item.len()?)));
        }
        let stream = |i: usize, what: &str| -> PyResult<Vec<(Nanos, Vector3<f64>)>> {
            let t = times(&format!("pairs[{k}].{what}_t_ns"), &item.get_item(i)?)?;
            let x = points(&format!("pairs[{k}].{what}_pos"), &item.get_item(i + 1)?)?;
            if t.len() != x.len() {
                return Err(dim_err(&format!("pairs[{k}].{what}_pos"), format!("({}, 3) like its times", t.len()), format!("({}, 3)", x.len())));
            }
            Ok(t.into_iter().zip(x).collect())
        };
        data.push((stream(0, "fixed")?, stream(2, "moving")?));
    }
    let refs: Vec<calib::RegisteredPair<'_>> = data.iter().map(|(f, m)| calib::RegisteredPair { fixed: f, moving: m }).collect();
    let opts = calib::RefineOptions { window_ns, max_gap_ns, iterations, jackknife_blocks, min_speed_mm_s, ..calib::RefineOptions::default() };
    calib::refine_offset(&refs, offset_ns, &opts).map(RefinedOffset).map_err(engine)
}

// ---------------------------------------------------------------------------------------------
// Jitter

/// Result of [`pose_jitter`]: a tracker's white noise, σ per axis.
#[pyclass(module = "tiptrack._tiptrack", frozen)]
pub struct Jitter(calib::Jitter);

#[pymethods]
impl Jitter {
    /// σ of the position per tracker axis, mm.
    #[getter]
    fn position_sd_mm<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.0.position_sd_mm)
    }
    /// σ of the orientation per tool axis, degrees.
    #[getter]
    fn orientation_sd_deg<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.0.orientation_sd_deg)
    }
    /// RMS over the axes of the σ's (a `noise_mm` / `orientation_noise_deg` for tiptrack.toml).
    #[getter]
    fn position_rms_sd_mm(&self) -> f64 {
        self.0.position_rms_sd_mm
    }
    #[getter]
    fn orientation_rms_sd_deg(&self) -> f64 {
        self.0.orientation_rms_sd_deg
    }
    /// Windows (poses with their neighbours, no gap) the σ's are from.
    #[getter]
    fn windows(&self) -> usize {
        self.0.windows
    }
    fn __repr__(&self) -> String {
        format!("Jitter(position_rms_sd_mm={:.4}, orientation_rms_sd_deg={:.4}, windows={})", self.0.position_rms_sd_mm, self.0.orientation_rms_sd_deg, self.0.windows)
    }
}

/// A tracker's jitter from a recording of a moving tool: each pose against a cubic through its
/// neighbours in time, a robust σ per axis (tiptrack-core calib/jitter.rs).
#[pyfunction]
fn pose_jitter(t_ns: &Bound<'_, PyAny>, tool_to_tracker: &Bound<'_, PyAny>) -> PyResult<Jitter> {
    let ts = times("t_ns", t_ns)?;
    let ps = poses("tool_to_tracker", tool_to_tracker)?;
    calib::pose_jitter(&ts, &ps).map(Jitter).map_err(engine)
}

// ---------------------------------------------------------------------------------------------
// Dwells

/// One stationary period of a tracked point.
#[pyclass(module = "tiptrack._tiptrack", frozen)]
pub struct Dwell(calib::Dwell);

#[pymethods]
impl Dwell {
    #[getter]
    fn start_ns(&self) -> Nanos {
        self.0.start_ns
    }
    #[getter]
    fn end_ns(&self) -> Nanos {
        self.0.end_ns
    }
    /// Indices of the first and last pose of the dwell.
    #[getter]
    fn first(&self) -> usize {
        self.0.first
    }
    #[getter]
    fn last(&self) -> usize {
        self.0.last
    }
    /// Mean position of the tracked point in the poses' target frame, mm.
    #[getter]
    fn position<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        to_py_vec(py, &self.0.position)
    }
    #[getter]
    fn rms_mm(&self) -> f64 {
        self.0.rms_mm
    }
    #[getter]
    fn samples(&self) -> usize {
        self.0.samples
    }
    /// Peak-to-peak tool rotation during the dwell, degrees (large for a pivoted landmark touch).
    #[getter]
    fn rotation_deg(&self) -> f64 {
        self.0.rotation_deg
    }
    fn __repr__(&self) -> String {
        let p = self.0.position;
        format!(
            "Dwell({:.3}..{:.3} s, position=[{:.2}, {:.2}, {:.2}], rms_mm={:.2}, rotation_deg={:.1})",
            self.0.start_ns as f64 * 1e-9,
            self.0.end_ns as f64 * 1e-9,
            p.x,
            p.y,
            p.z,
            self.0.rms_mm,
            self.0.rotation_deg
        )
    }
}

fn dwell_options(radius_mm: f64, min_duration_ns: Nanos, max_gap_ns: Nanos, tip_offset: Option<&Bound<'_, PyAny>>) -> PyResult<DwellOptions> {
    let tip_offset = tip_offset.map(|t| point("tip_offset", t)).transpose()?.unwrap_or_else(Vector3::zeros);
    Ok(DwellOptions { radius_mm, min_duration_ns, max_gap_ns, tip_offset })
}

fn stamped(t_ns: &Bound<'_, PyAny>, tool_to_frame: &Bound<'_, PyAny>) -> PyResult<Vec<(Nanos, Matrix4<f64>)>> {
    let (ts, ps) = (times("t_ns", t_ns)?, poses("tool_to_frame", tool_to_frame)?);
    if ts.len() != ps.len() {
        return Err(dim_err("tool_to_frame", format!("({}, 4, 4) like t_ns", ts.len()), format!("({}, 4, 4)", ps.len())));
    }
    Ok(ts.into_iter().zip(ps).collect())
}

/// Stationary periods of the point `tip_offset` (tool frame; default the tool origin).
#[pyfunction]
#[pyo3(signature = (t_ns, tool_to_frame, *, radius_mm=1.5, min_duration_ns=1_000_000_000, max_gap_ns=500_000_000, tip_offset=None))]
fn detect_dwells(
    t_ns: &Bound<'_, PyAny>,
    tool_to_frame: &Bound<'_, PyAny>,
    radius_mm: f64,
    min_duration_ns: Nanos,
    max_gap_ns: Nanos,
    tip_offset: Option<&Bound<'_, PyAny>>,
) -> PyResult<Vec<Dwell>> {
    let opts = dwell_options(radius_mm, min_duration_ns, max_gap_ns, tip_offset)?;
    let d = calib::detect_dwells(&stamped(t_ns, tool_to_frame)?, &opts).map_err(engine)?;
    Ok(d.into_iter().map(Dwell).collect())
}

/// Landmarks touched by pivoting: estimates the tip offset from the pivoting windows, then the
/// dwells of the tip. Returns (tip_offset or None when nothing pivots, dwells).
#[pyfunction]
#[pyo3(signature = (t_ns, tool_to_frame, *, radius_mm=1.5, min_duration_ns=1_000_000_000, max_gap_ns=500_000_000,
                    min_rotation_deg=5.0))]
fn detect_pivot_dwells<'py>(
    py: Python<'py>,
    t_ns: &Bound<'_, PyAny>,
    tool_to_frame: &Bound<'_, PyAny>,
    radius_mm: f64,
    min_duration_ns: Nanos,
    max_gap_ns: Nanos,
    min_rotation_deg: f64,
) -> PyResult<(Option<Bound<'py, PyArray1<f64>>>, Vec<Dwell>)> {
    let opts = dwell_options(radius_mm, min_duration_ns, max_gap_ns, None)?;
    let (tip, d) = calib::detect_pivot_dwells(&stamped(t_ns, tool_to_frame)?, &opts, min_rotation_deg).map_err(engine)?;
    Ok((tip.map(|t| to_py_vec(py, &t)), d.into_iter().map(Dwell).collect()))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PivotResult>()?;
    m.add_class::<Registration>()?;
    m.add_class::<HandEyeResult>()?;
    m.add_class::<PositionHandEyeResult>()?;
    m.add_class::<TemporalResult>()?;
    m.add_class::<RefinedOffset>()?;
    m.add_class::<Dwell>()?;
    m.add_class::<Jitter>()?;
    m.add_function(wrap_pyfunction!(pose_jitter, m)?)?;
    m.add_function(wrap_pyfunction!(pivot_calibration, m)?)?;
    m.add_function(wrap_pyfunction!(register_points, m)?)?;
    m.add_function(wrap_pyfunction!(hand_eye, m)?)?;
    m.add_function(wrap_pyfunction!(hand_eye_position_only, m)?)?;
    m.add_function(wrap_pyfunction!(temporal_calibration, m)?)?;
    m.add_function(wrap_pyfunction!(temporal_refine, m)?)?;
    m.add_function(wrap_pyfunction!(detect_dwells, m)?)?;
    m.add_function(wrap_pyfunction!(detect_pivot_dwells, m)?)?;
    Ok(())
}
