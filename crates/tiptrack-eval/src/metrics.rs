//! Tip error against the truth, NEES with its χ² band, NIS, and the PCRLB of the linear-Gaussian
//! case (Bar-Shalom, Li & Kirubarajan 2001, §5.4; Tichavsky, Muravchik & Nehorai 1998;
//! fusion-math.md §5).
//!
//! NEES here is of the tip position (3 degrees of freedom: every method gives a 3×3 covariance).
//! Over M runs, the per-time average ε̄_k has M·ε̄_k ~ χ²(3M) for a consistent estimator; the ANEES
//! reported is the time average of ε̄_k, whose spread is at most that of one ε̄_k, so the M-run
//! band applies to it — but leniently: over a long run the time average varies far less than one
//! ε̄_k, so that band accepts covariances that are off by tens of per cent. The summary therefore
//! also gives the batch-means test of the same series (tiptrack-core `stats::batch_nees_test`:
//! blocks of ≥ 5 correlation times estimated from ε̄'s autocorrelation, a Student-t band for
//! their mean), `nees_batch`, whose verdict `nees_consistent` is the one to read.

use nalgebra::{Matrix3, Vector3};
use tiptrack_core::models::{ConstantVelocity, MotionModel};
use tiptrack_core::stats::{average_chi2_band, batch_nees_test, nees, BatchNees};
use tiptrack_core::{Matrix, Nanos};
use tiptrack_sim::Truth;

use crate::methods::TipSensors;
use crate::track::{SensorNis, TipTrack};

/// Output times before this are the start-up transient and are not scored.
pub const WARMUP_NS: Nanos = 1_000_000_000;
pub const CONFIDENCE: f64 = 0.95;
pub const NEES_DOF: usize = 3;
/// Degrees of freedom of the tip axis' error (the plane across the axis).
pub const HEADING_DOF: usize = 2;

/// The true tip at `t_ns`: linear between the truth samples around it (10 ms apart by default);
/// `None` outside the truth's span.
pub fn truth_at(truth: &[Truth], t_ns: Nanos) -> Option<Vector3<f64>> {
    let k = truth.partition_point(|s| s.t_ns < t_ns);
    let b = truth.get(k)?;
    if b.t_ns == t_ns {
        return Some(Vector3::from(b.tip_mm));
    }
    let a = truth.get(k.checked_sub(1)?)?;
    let w = (t_ns - a.t_ns) as f64 / (b.t_ns - a.t_ns) as f64;
    Some(Vector3::from(a.tip_mm) * (1.0 - w) + Vector3::from(b.tip_mm) * w)
}

/// The true tip axis (z of TipToReference) at `t_ns`, between the truth instants around it.
pub fn axis_at(truth: &[Truth], t_ns: Nanos) -> Option<Vector3<f64>> {
    let k = truth.partition_point(|s| s.t_ns < t_ns);
    let z = |s: &Truth| s.tip_to_reference.map(|m| Vector3::new(m[0][2], m[1][2], m[2][2]));
    let b = z(truth.get(k)?)?;
    let Some(a) = k.checked_sub(1).and_then(|j| truth.get(j)).and_then(z) else { return Some(b) };
    let (ta, tb) = (truth[k - 1].t_ns, truth[k].t_ns);
    let w = if tb > ta { (t_ns - ta) as f64 / (tb - ta) as f64 } else { 1.0 };
    Some((a * (1.0 - w) + b * w).normalize())
}

/// The angle (degrees) between an estimated tip axis and the true one, and, with the estimate's
/// covariance (rad², across the axis), the NEES of the error in the plane across the estimate
/// (2 dof; NaN without a covariance or where it is not positive definite there).
pub fn heading_error(estimate: &Vector3<f64>, truth: &Vector3<f64>, cov: Option<[[f64; 3]; 3]>) -> (f64, f64) {
    let a = estimate.normalize();
    let angle = a.dot(truth).clamp(-1.0, 1.0).acos().to_degrees();
    let nees = cov.map_or(f64::NAN, |c| {
        let c = Matrix3::from_fn(|i, j| c[i][j]);
        // A basis of the plane across a.
        let helper = if a.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
        let b1 = (helper - a * a.dot(&helper)).normalize();
        let b2 = a.cross(&b1);
        let e = truth - a;
        let e2 = nalgebra::Vector2::new(b1.dot(&e), b2.dot(&e));
        let c2 = nalgebra::Matrix2::new(b1.dot(&(c * b1)), b1.dot(&(c * b2)), b2.dot(&(c * b1)), b2.dot(&(c * b2)));
        c2.try_inverse().filter(|_| c2.determinant() > 0.0).map_or(f64::NAN, |inv| (e2.transpose() * inv * e2)[0])
    });
    (angle, nees)
}

/// Whether the marker was occluded at `t_ns` (the truth sample at or after it).
fn occluded_at(truth: &[Truth], t_ns: Nanos) -> bool {
    let k = truth.partition_point(|s| s.t_ns < t_ns);
    truth.get(k).and_then(|s| s.optical_occluded).unwrap_or(false)
}

/// The `p`-quantile of sorted values, linear between order statistics (numpy's default).
pub fn quantile_sorted(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let h = p * (sorted.len() - 1) as f64;
    let (lo, hi) = (h.floor() as usize, h.ceil() as usize);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// One track scored against the truth: error and position NEES at each scored output time.
#[derive(Debug, Clone, PartialEq)]
pub struct Scored {
    pub t_ns: Vec<Nanos>,
    /// |estimate − truth|, mm.
    pub err_mm: Vec<f64>,
    /// x̃' P⁻¹ x̃ of the position; NaN where P is not positive definite.
    pub nees: Vec<f64>,
    /// The instrument's optical marker was occluded then (truth).
    pub occluded: Vec<bool>,
    /// Angle between the output's tip axis (z of TipToReference) and the true tip's, degrees
    /// (NaN where the track or the truth has no axis).
    pub heading_err_deg: Vec<f64>,
    /// NEES of the axis error across the axis (2 dof) where the method states the axis'
    /// covariance; NaN elsewhere.
    pub heading_nees: Vec<f64>,
}

/// The summary of one run (or of pooled runs).
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    pub n: usize,
    pub rmse_mm: f64,
    /// RMSE over the output times while the marker was occluded (`None`: never occluded).
    pub rmse_occluded_mm: Option<f64>,
    pub p95_mm: f64,
    pub max_mm: f64,
    /// Mean position NEES (over times; over runs per time first, in Monte Carlo).
    pub anees: f64,
    pub anees_band: (f64, f64),
    /// Fraction of times whose (run-averaged) NEES lies inside the band.
    pub inside: f64,
    /// Batch-means test of the per-time (run-averaged) NEES series at `CONFIDENCE`: its mean,
    /// band, p-value, correlation time and verdict. `None` for fewer than 20 scored times.
    pub nees_batch: Option<BatchNees>,
    /// RMS of the tip axis' angular error (degrees), overall and while occluded (`None`: no axis
    /// scored, or never occluded).
    pub heading_rmse_deg: Option<f64>,
    pub heading_rmse_occluded_deg: Option<f64>,
    /// The axis NEES (2 dof) averaged as the position ANEES is, with its band (`None` where the
    /// method states no axis covariance).
    pub orientation_anees: Option<f64>,
    pub orientation_anees_band: Option<(f64, f64)>,
}

impl Summary {
    /// The batch-means verdict (`None` when the series was too short to test).
    pub fn nees_consistent(&self) -> Option<bool> {
        self.nees_batch.map(|b| b.consistent)
    }
}

impl Scored {
    /// Scores `track` at its output times from `warmup_ns` on that lie within the truth.
    pub fn new(track: &TipTrack, truth: &[Truth], warmup_ns: Nanos) -> Scored {
        let mut s = Scored { t_ns: Vec::new(), err_mm: Vec::new(), nees: Vec::new(), occluded: Vec::new(), heading_err_deg: Vec::new(), heading_nees: Vec::new() };
        for k in 0..track.len() {
            let t = track.t_ns[k];
            if t < warmup_ns {
                continue;
            }
            let Some(x) = truth_at(truth, t) else { continue };
            let e = x - Vector3::from(track.tip_mm[k]);
            let p = Matrix3::from_fn(|i, j| track.cov_mm2[k][i][j]);
            s.t_ns.push(t);
            s.err_mm.push(e.norm());
            s.nees.push(nees(&e, &p).unwrap_or(f64::NAN));
            s.occluded.push(occluded_at(truth, t));
            let (err, nees) = match (track.heading.get(k).copied().flatten(), axis_at(truth, t)) {
                (Some(a), Some(truth_axis)) => heading_error(&Vector3::from(a), &truth_axis, track.heading_cov.get(k).copied().flatten()),
                _ => (f64::NAN, f64::NAN),
            };
            s.heading_err_deg.push(err);
            s.heading_nees.push(nees);
        }
        s
    }

    /// Single-run summary: the band is that of one NEES value (M = 1).
    pub fn summary(&self) -> Summary {
        summarize(std::slice::from_ref(self))
    }
}

/// Pools runs (each scored on the same output grid): RMSE, p95 and max over every error; ANEES as
/// the time average of the per-time average over runs, with the band for M = runs.
pub fn summarize(runs: &[Scored]) -> Summary {
    let mut all: Vec<f64> = runs.iter().flat_map(|r| r.err_mm.iter().copied()).collect();
    let n = all.len();
    let rmse_mm = (all.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt();
    let hidden: Vec<f64> = runs.iter().flat_map(|r| r.err_mm.iter().zip(&r.occluded).filter(|(_, &o)| o).map(|(e, _)| e * e)).collect();
    let rmse_occluded_mm = (!hidden.is_empty()).then(|| (hidden.iter().sum::<f64>() / hidden.len() as f64).sqrt());
    all.sort_by(f64::total_cmp);
    let per_time = nees_over_time(runs);
    let m = runs.len().max(1);
    let anees_band = average_chi2_band(m, NEES_DOF, CONFIDENCE);
    let valid: Vec<f64> = per_time.iter().map(|&(_, v)| v).filter(|v| v.is_finite()).collect();
    let anees = valid.iter().sum::<f64>() / valid.len() as f64;
    let inside = valid.iter().filter(|&&v| v >= anees_band.0 && v <= anees_band.1).count() as f64 / valid.len() as f64;
    let nees_batch = batch_nees_test(&valid, NEES_DOF, CONFIDENCE);
    let rms_of = |keep: &dyn Fn(bool) -> bool| {
        let v: Vec<f64> = runs.iter().flat_map(|r| r.heading_err_deg.iter().zip(&r.occluded).filter(|(e, &o)| e.is_finite() && keep(o)).map(|(e, _)| e * e)).collect();
        (!v.is_empty()).then(|| (v.iter().sum::<f64>() / v.len() as f64).sqrt())
    };
    let (heading_rmse_deg, heading_rmse_occluded_deg) = (rms_of(&|_| true), rms_of(&|o| o));
    // As the position ANEES: per time over runs, then over time; only times with a stated axis.
    let per_time: Vec<f64> = mean_over_runs(runs, |r| &r.heading_nees, true).into_iter().map(|(_, v)| v).collect();
    let orientation_anees = (!per_time.is_empty()).then(|| per_time.iter().sum::<f64>() / per_time.len() as f64);
    let orientation_anees_band = orientation_anees.map(|_| average_chi2_band(m, HEADING_DOF, CONFIDENCE));
    Summary {
        n,
        rmse_mm,
        rmse_occluded_mm,
        p95_mm: quantile_sorted(&all, 0.95),
        max_mm: all.last().copied().unwrap_or(f64::NAN),
        anees,
        anees_band,
        inside,
        nees_batch,
        heading_rmse_deg,
        heading_rmse_occluded_deg,
        orientation_anees,
        orientation_anees_band,
    }
}

/// Average NEES over runs at each output time any run was scored at, in time order.
pub fn nees_over_time(runs: &[Scored]) -> Vec<(Nanos, f64)> {
    mean_over_runs(runs, |r| &r.nees, false)
}

/// The mean over runs of one per-output series at each time any run has it, in time order;
/// `finite_only`: values that are not finite are left out (a NaN is kept otherwise, and makes
/// that time's mean NaN).
fn mean_over_runs(runs: &[Scored], series: impl Fn(&Scored) -> &[f64], finite_only: bool) -> Vec<(Nanos, f64)> {
    let mut acc: std::collections::BTreeMap<Nanos, (f64, usize)> = std::collections::BTreeMap::new();
    for r in runs {
        for (&t, &v) in r.t_ns.iter().zip(series(r)).filter(|(_, v)| !finite_only || v.is_finite()) {
            let e = acc.entry(t).or_insert((0.0, 0));
            e.0 += v;
            e.1 += 1;
        }
    }
    acc.into_iter().map(|(t, (s, c))| (t, s / c as f64)).collect()
}

/// NIS of a local tracker against its band: the mean of `count` independent χ²(3) values.
pub fn nis_band(n: &SensorNis) -> (f64, f64) {
    average_chi2_band(n.count.max(1) as usize, 3, CONFIDENCE)
}

/// The information one epoch of an acoustic sensor's ranges carries about (p, v, k), at the true
/// tip, beacons and scale: Σ h h'/σ² with h = [k u', 0, d] (the scale k in the 7th place). Truth
/// side: the evaluation's, for the PCRLB.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeInformation {
    pub t_ns: Nanos,
    pub arrival_ns: Nanos,
    pub sensor: usize,
    pub info: Matrix<7, 7>,
}

/// Every epoch of ranges of `rec`'s acoustic devices as [`RangeInformation`]: at the true time,
/// tip, beacons and scale, σ the device's stated one; `sensor` by the order of `sensors` (the
/// configuration's names). Ranges that did not arrive add nothing.
pub fn range_information(rec: &tiptrack_sim::Recording, sensors: &[String]) -> Vec<RangeInformation> {
    let mut out = Vec::new();
    for (device, truth) in &rec.header.events.acoustic {
        let Some(setup) = rec.header.acoustic.get(device) else { continue };
        let Some(name) = rec.header.devices.iter().find(|d| &d.device == device).map(|d| d.sensor.clone()) else { continue };
        let Some(sensor) = sensors.iter().position(|s| *s == name) else { continue };
        let var = setup.range_sd_mm.powi(2);
        for x in rec.samples.iter().filter(|x| x.device == device.as_str()) {
            let tiptrack_sim::Payload::Ranges { ranges_mm } = &x.payload else { continue };
            let Some(p) = truth_at(&rec.truth, x.t_true_ns) else { continue };
            let mut info = Matrix::<7, 7>::zeros();
            for (b, r) in truth.beacons_mm.iter().zip(ranges_mm) {
                if r.is_none() {
                    continue;
                }
                let d = p - Vector3::from(*b);
                let n = d.norm();
                let u = d / n;
                let mut h = tiptrack_core::Vector::<7>::zeros();
                for j in 0..3 {
                    h[j] = truth.range_scale * u[j];
                }
                h[6] = n;
                info += h * h.transpose() / var;
            }
            out.push(RangeInformation { t_ns: x.t_true_ns, arrival_ns: x.t_arrival_ns, sensor, info });
        }
    }
    out
}

/// Latency-aware PCRLB of the CV model with position measurements (H = [I 0]) and epochs of
/// ranges (with the speed-of-sound scale k, prior variance `scale_var`, as a constant 7th state)
/// at each of `times`, over the measurements that have arrived by then (fusion-math.md §5), in
/// information form:
///
/// J ← (Q + F J⁻¹ F')⁻¹ + Σ H' R⁻¹ H  at each measurement time, in time order (ties by sensor),
///
/// starting, like the filters, from J = diag(R⁻¹, V⁻¹, 1/σ_k²) at the first measurement (a first
/// epoch of ranges: its information + diag(0, V⁻¹, 1/σ_k²)). Returns the motion block of J⁻¹
/// predicted to each output time (`None` before any measurement has arrived). For position
/// measurements only it is the centralized filter's covariance, computed another way (k then
/// stays at its prior, apart).
pub fn pcrlb(sensors: &TipSensors, ranges: &[RangeInformation], times: &[Nanos], q: f64, init_velocity_var: f64, scale_var: f64) -> Vec<Option<Matrix<6, 6>>> {
    let model = ConstantVelocity::new(q);
    let ms = &sensors.measurements;
    // Events: positions (index < ms.len()), then range epochs.
    let n = ms.len();
    let time = |i: usize| if i < n { (ms[i].t_ns, ms[i].sensor) } else { (ranges[i - n].t_ns, ranges[i - n].sensor) };
    let arrival = |i: usize| if i < n { ms[i].arrival_ns } else { ranges[i - n].arrival_ns };
    let mut order: Vec<usize> = (0..n + ranges.len()).collect();
    order.sort_by_key(|&i| time(i));
    let added = |i: usize| -> Matrix<7, 7> {
        if i < n {
            let r_inv = ms[i].r.try_inverse().expect("measurement covariances are positive definite");
            let mut h_r_h = Matrix::<7, 7>::zeros();
            h_r_h.fixed_view_mut::<3, 3>(0, 0).copy_from(&r_inv);
            h_r_h
        } else {
            ranges[i - n].info
        }
    };
    let predict = |j: &Matrix<7, 7>, dt: Nanos| -> Matrix<7, 7> {
        let c = inverse7(j);
        let mut p = c;
        let motion: Matrix<6, 6> = c.fixed_view::<6, 6>(0, 0).into_owned();
        p.fixed_view_mut::<6, 6>(0, 0).copy_from(&model.predict_covariance(&motion, dt));
        let f = model.transition(dt);
        let cross: Matrix<6, 1> = f * c.fixed_view::<6, 1>(0, 6);
        p.fixed_view_mut::<6, 1>(0, 6).copy_from(&cross);
        p.fixed_view_mut::<1, 6>(6, 0).copy_from(&cross.transpose());
        p
    };
    let info = |j: Option<(Nanos, Matrix<7, 7>)>, i: usize| -> (Nanos, Matrix<7, 7>) {
        let t = time(i).0;
        match j {
            None => {
                let mut j0 = added(i);
                for k in 3..6 {
                    j0[(k, k)] += 1.0 / init_velocity_var;
                }
                j0[(6, 6)] += 1.0 / scale_var;
                (t, j0)
            }
            Some((t0, j)) => (t, inverse7(&predict(&j, t - t0)) + added(i)),
        }
    };
    // `committed`: J after the longest time-ordered prefix of measurements that have all arrived.
    let mut committed: Option<(Nanos, Matrix<7, 7>)> = None;
    let mut prefix = 0;
    let mut out = Vec::with_capacity(times.len());
    for &t in times {
        while prefix < order.len() && arrival(order[prefix]) <= t && time(order[prefix]).0 <= t {
            committed = Some(info(committed, order[prefix]));
            prefix += 1;
        }
        let mut j = committed;
        for &i in order[prefix..].iter().take_while(|&&i| time(i).0 <= t) {
            if arrival(i) <= t {
                j = Some(info(j, i));
            }
        }
        out.push(j.map(|(t0, j)| predict(&j, t - t0).fixed_view::<6, 6>(0, 0).into_owned()));
    }
    out
}

fn inverse7(m: &Matrix<7, 7>) -> Matrix<7, 7> {
    let c = nalgebra::Cholesky::new(*m).expect("an information matrix of this recursion is positive definite");
    let i = c.inverse();
    0.5 * (i + i.transpose())
}

