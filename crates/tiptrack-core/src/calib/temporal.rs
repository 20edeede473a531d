//! Temporal calibration: the time offset between two tracking streams.
//!
//! Both streams are reduced to a frame-independent signal (tool speed |v|, or angular speed),
//! so the offset can be found before the trackers are registered (fusion-math §7). The signals
//! are sampled on one absolute grid, compared by normalised cross-correlation over a lag range,
//! and the peak is refined by a parabola through its neighbours, as PLUS'
//! `vtkPlusTemporalCalibrationAlgo` does with position signals.

use super::{check_points, check_poses, rotation_angle_deg, rotation_exp, rotation_log, rotation_of, CalibError};
use crate::time::{seconds, Nanos};
use nalgebra::{Matrix3, Matrix4, Vector3};

/// A signal sampled at t0_ns + k · step_ns; NaN where it is undefined (outside the data, gaps).
#[derive(Debug, Clone, PartialEq)]
pub struct GridSignal {
    pub t0_ns: Nanos,
    pub step_ns: Nanos,
    pub values: Vec<f64>,
    /// For messages: "mm/s" or "deg/s".
    pub unit: &'static str,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TemporalOptions {
    /// Resampling grid, ns (PLUS uses 1 ms).
    pub step_ns: Nanos,
    /// Lags searched: −max_lag ..= +max_lag, ns.
    pub max_lag_ns: Nanos,
    /// Velocity by the central difference (p(t + h) − p(t − h)) / 2h; h in ns. Wider smooths more.
    pub half_window_ns: Nanos,
    /// Samples further apart than this are a gap, not interpolated across, ns.
    pub max_gap_ns: Nanos,
    /// Least standard deviation of each signal, in its unit (mm/s or deg/s).
    pub min_signal_std: f64,
    /// Least overlap of the two signals at the best lag, ns.
    pub min_overlap_ns: Nanos,
    /// Least peak normalised correlation accepted.
    pub min_correlation: f64,
    /// Blocks of the delete-one-block jackknife behind `uncertainty_s`.
    pub jackknife_blocks: usize,
}

impl Default for TemporalOptions {
    fn default() -> Self {
        Self {
            step_ns: 2_000_000,
            max_lag_ns: 1_000_000_000,
            half_window_ns: 25_000_000,
            max_gap_ns: 250_000_000,
            min_signal_std: 1.0,
            min_overlap_ns: 5_000_000_000,
            min_correlation: 0.5,
            jackknife_blocks: 10,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct TemporalResult {
    /// d such that moving(t) ≈ fixed(t − d): subtract d from the moving stream's time stamps to
    /// put them on the fixed stream's clock. Positive when the moving stream is late.
    pub offset_s: f64,
    /// `offset_s` to the nearest nanosecond.
    pub offset_ns: Nanos,
    /// Standard uncertainty of `offset_s` (delete-one-block jackknife), s.
    pub uncertainty_s: f64,
    /// Normalised cross-correlation at the peak.
    pub peak_correlation: f64,
    /// The correlation curve: lag (s) and NCC (NaN where the overlap was too short).
    pub lags_s: Vec<f64>,
    pub correlation: Vec<f64>,
}

fn check_times(what: &'static str, input: &'static str, ts: &[Nanos]) -> Result<(), CalibError> {
    match ts.windows(2).position(|w| w[1] <= w[0]) {
        Some(i) => Err(CalibError::TimeNotIncreasing { what, input, index: i + 1 }),
        None => Ok(()),
    }
}

/// Grid indices k with t0 + k·step inside [first, last], for the grid of absolute multiples of step.
fn grid_range(first: Nanos, last: Nanos, step: Nanos) -> (Nanos, usize) {
    let k0 = first.div_euclid(step) + Nanos::from(first.rem_euclid(step) != 0);
    let k1 = last.div_euclid(step);
    (k0 * step, (k1 - k0 + 1).max(0) as usize)
}

/// Index j of the sample interval [t_j, t_{j+1}] containing t (t inside the data), moving `hint` forward.
fn bracket(ts: &[Nanos], t: Nanos, hint: &mut usize) -> usize {
    while *hint + 2 < ts.len() && ts[*hint + 1] < t {
        *hint += 1;
    }
    while *hint > 0 && ts[*hint] > t {
        *hint -= 1;
    }
    *hint
}

/// Speed |v(t)| in mm/s on the grid of multiples of `opts.step_ns`, with
/// v(t) = (p(t + h) − p(t − h)) / 2h from linearly interpolated positions. Frame-independent.
pub fn speed_signal(samples: &[(Nanos, Vector3<f64>)], opts: &TemporalOptions) -> Result<GridSignal, CalibError> {
    let ts: Vec<Nanos> = samples.iter().map(|s| s.0).collect();
    let ps: Vec<Vector3<f64>> = samples.iter().map(|s| s.1).collect();
    check_times("temporal", "samples", &ts)?;
    check_points("temporal", "samples", &ps)?;
    let interp = |t: Nanos, hint: &mut usize| -> Option<Vector3<f64>> {
        let j = bracket(&ts, t, hint);
        let (ta, tb) = (ts[j], ts[j + 1]);
        (tb - ta <= opts.max_gap_ns).then(|| {
            let s = (t - ta) as f64 / (tb - ta) as f64;
            ps[j] * (1.0 - s) + ps[j + 1] * s
        })
    };
    sample_on_grid(&ts, opts, "mm/s", |t, h1, h2| {
        let h = opts.half_window_ns;
        Some((interp(t + h, h2)? - interp(t - h, h1)?).norm() / seconds(2 * h))
    })
}

/// Angular speed in deg/s on the grid: the angle of R(t − h)' R(t + h) over 2h, with rotations
/// interpolated geodesically between samples. Frame-independent.
pub fn angular_speed_signal(poses: &[(Nanos, Matrix4<f64>)], opts: &TemporalOptions) -> Result<GridSignal, CalibError> {
    let ts: Vec<Nanos> = poses.iter().map(|s| s.0).collect();
    let ms: Vec<Matrix4<f64>> = poses.iter().map(|s| s.1).collect();
    check_times("temporal", "poses", &ts)?;
    check_poses("temporal", "poses", &ms)?;
    let rs: Vec<Matrix3<f64>> = ms.iter().map(rotation_of).collect();
    let interp = |t: Nanos, hint: &mut usize| -> Option<Matrix3<f64>> {
        let j = bracket(&ts, t, hint);
        let (ta, tb) = (ts[j], ts[j + 1]);
        (tb - ta <= opts.max_gap_ns).then(|| {
            let s = (t - ta) as f64 / (tb - ta) as f64;
            rs[j] * rotation_exp(&(rotation_log(&(rs[j].transpose() * rs[j + 1])) * s))
        })
    };
    sample_on_grid(&ts, opts, "deg/s", |t, h1, h2| {
        let h = opts.half_window_ns;
        let (ra, rb) = (interp(t - h, h1)?, interp(t + h, h2)?);
        Some(rotation_angle_deg(&(ra.transpose() * rb)) / seconds(2 * h))
    })
}

fn sample_on_grid(
    ts: &[Nanos],
    opts: &TemporalOptions,
    unit: &'static str,
    mut f: impl FnMut(Nanos, &mut usize, &mut usize) -> Option<f64>,
) -> Result<GridSignal, CalibError> {
    check_options(opts)?;
    if ts.len() < 2 {
        return Err(CalibError::TooFew { what: "temporal", items: "samples", need: 2, got: ts.len() });
    }
    let h = opts.half_window_ns;
    let (t0, n) = grid_range(ts[0] + h, ts[ts.len() - 1] - h, opts.step_ns);
    let (mut h1, mut h2) = (0, 0);
    let values = (0..n).map(|k| f(t0 + k as Nanos * opts.step_ns, &mut h1, &mut h2).unwrap_or(f64::NAN)).collect();
    Ok(GridSignal { t0_ns: t0, step_ns: opts.step_ns, values, unit })
}

fn check_options(o: &TemporalOptions) -> Result<(), CalibError> {
    let bad = |name, value: Nanos, why| Err(CalibError::BadParameter { name, value: value as f64, why });
    if o.step_ns <= 0 {
        return bad("step_ns", o.step_ns, "must be > 0");
    }
    if o.half_window_ns <= 0 {
        return bad("half_window_ns", o.half_window_ns, "must be > 0");
    }
    if o.max_lag_ns < 2 * o.step_ns {
        return bad("max_lag_ns", o.max_lag_ns, "must be ≥ 2 grid steps");
    }
    if o.jackknife_blocks < 3 {
        return bad("jackknife_blocks", o.jackknife_blocks as Nanos, "must be ≥ 3");
    }
    Ok(())
}

/// Temporal calibration of two position streams by their speeds: see [`temporal_offset`].
pub fn temporal_calibration(
    fixed: &[(Nanos, Vector3<f64>)],
    moving: &[(Nanos, Vector3<f64>)],
    opts: &TemporalOptions,
) -> Result<TemporalResult, CalibError> {
    let f = speed_signal(fixed, opts)?;
    let m = speed_signal(moving, opts)?;
    temporal_offset(&f, &m, opts)
}

fn std_dev(v: &[f64]) -> f64 {
    let (n, s, s2) = v.iter().filter(|x| x.is_finite()).fold((0.0, 0.0, 0.0), |(n, s, s2), x| (n + 1.0, s + x, s2 + x * x));
    if n < 2.0 {
        return 0.0;
    }
    ((s2 - s * s / n) / (n - 1.0)).max(0.0).sqrt()
}

/// Pearson correlation of f[k] and m[k + shift] over k in `ks` where both are finite; with the
/// number of pairs used.
fn ncc(f: &[f64], m: &[f64], shift: isize, ks: std::ops::Range<usize>, skip: Option<std::ops::Range<usize>>) -> (f64, usize) {
    let (mut n, mut sf, mut sm, mut sff, mut smm, mut sfm) = (0usize, 0.0, 0.0, 0.0, 0.0, 0.0);
    let lo = ks.start.max((-shift).max(0) as usize);
    let hi = ks.end.min((m.len() as isize - shift).max(0) as usize);
    for k in lo..hi {
        if skip.as_ref().is_some_and(|s| s.contains(&k)) {
            continue;
        }
        let (a, b) = (f[k], m[(k as isize + shift) as usize]);
        if a.is_finite() && b.is_finite() {
            n += 1;
            sf += a;
            sm += b;
            sff += a * a;
            smm += b * b;
            sfm += a * b;
        }
    }
    if n < 3 {
        return (f64::NAN, n);
    }
    let nf = n as f64;
    let cov = sfm - sf * sm / nf;
    let den = ((sff - sf * sf / nf) * (smm - sm * sm / nf)).sqrt();
    (if den > 0.0 { cov / den } else { f64::NAN }, n)
}

/// Vertex of the parabola through (−1, c₋), (0, c₀), (1, c₊): δ = (c₋ − c₊) / 2(c₋ − 2c₀ + c₊).
fn parabolic_peak(cm: f64, c0: f64, cp: f64) -> f64 {
    let den = cm - 2.0 * c0 + cp;
    if den < 0.0 {
        (0.5 * (cm - cp) / den).clamp(-0.5, 0.5)
    } else {
        0.0
    }
}

/// Time offset d with moving(t) ≈ fixed(t − d), by normalised cross-correlation of two signals
/// on the same grid, a parabolic sub-sample peak, and a delete-one-block jackknife for its
/// uncertainty (Efron & Tibshirani, An Introduction to the Bootstrap, 1993, §11).
pub fn temporal_offset(fixed: &GridSignal, moving: &GridSignal, opts: &TemporalOptions) -> Result<TemporalResult, CalibError> {
    check_options(opts)?;
    if fixed.step_ns != moving.step_ns || fixed.step_ns != opts.step_ns {
        return Err(CalibError::BadParameter {
            name: "step_ns",
            value: moving.step_ns as f64,
            why: "both signals must be sampled on the options' grid",
        });
    }
    let step = opts.step_ns;
    for (stream, s) in [("fixed", fixed), ("moving", moving)] {
        let sd = std_dev(&s.values);
        if sd.is_nan() || sd < opts.min_signal_std {
            return Err(CalibError::TemporalNoMotion { stream, std: sd, need: opts.min_signal_std, unit: s.unit });
        }
    }
    // Both grids are multiples of step, so their origins differ by a whole number of steps.
    let base = ((fixed.t0_ns - moving.t0_ns) / step) as isize;
    let max_lag = (opts.max_lag_ns / step) as isize;
    let min_pairs = (opts.min_overlap_ns / step).max(3) as usize;
    let (f, m) = (&fixed.values[..], &moving.values[..]);

    let lags: Vec<isize> = (-max_lag..=max_lag).collect();
    let mut best_overlap = 0;
    let corr: Vec<f64> = lags
        .iter()
        .map(|&l| {
            let (c, n) = ncc(f, m, base + l, 0..f.len(), None);
            best_overlap = best_overlap.max(n);
            if n >= min_pairs { c } else { f64::NAN }
        })
        .collect();
    if best_overlap < min_pairs {
        return Err(CalibError::TemporalShortOverlap {
            overlap_s: seconds(best_overlap as Nanos * step),
            need_s: seconds(opts.min_overlap_ns),
        });
    }
    let (ipk, &peak) = corr
        .iter()
        .enumerate()
        .filter(|(_, c)| c.is_finite())
        .max_by(|a, b| a.1.total_cmp(b.1))
        .expect("some lag has enough overlap");
    if peak < opts.min_correlation {
        return Err(CalibError::TemporalNoCorrelation { peak, need: opts.min_correlation });
    }
    let at_edge = ipk == 0 || ipk + 1 == corr.len() || !corr[ipk - 1].is_finite() || !corr[ipk + 1].is_finite();
    if at_edge {
        return Err(CalibError::TemporalPeakAtEdge {
            lag_s: seconds(lags[ipk] as Nanos * step),
            max_lag_s: seconds(opts.max_lag_ns),
        });
    }
    let lag_of = |i: usize, c: &[f64]| lags[i] as f64 + parabolic_peak(c[i - 1], c[i], c[i + 1]);
    let d_steps = lag_of(ipk, &corr);

    // Jackknife: drop one contiguous block of the fixed signal at a time, re-find the peak near
    // the full-data one. Blocks keep the serial correlation of the signal inside them.
    let b = opts.jackknife_blocks;
    let span = f.len().div_ceil(b);
    let w = 20isize;
    let local_lags: Vec<isize> = (lags[ipk] - w..=lags[ipk] + w).collect();
    let mut reps = Vec::with_capacity(b);
    for blk in 0..b {
        let skip = blk * span..((blk + 1) * span).min(f.len());
        let c: Vec<f64> = local_lags.iter().map(|&l| ncc(f, m, base + l, 0..f.len(), Some(skip.clone())).0).collect();
        let Some((i, _)) = c.iter().enumerate().filter(|(_, x)| x.is_finite()).max_by(|a, b| a.1.total_cmp(b.1)) else {
            continue;
        };
        if i == 0 || i + 1 == c.len() || !c[i - 1].is_finite() || !c[i + 1].is_finite() {
            continue;
        }
        reps.push(local_lags[i] as f64 + parabolic_peak(c[i - 1], c[i], c[i + 1]));
    }
    let uncertainty_steps = if reps.len() >= 3 {
        let k = reps.len() as f64;
        let mean = reps.iter().sum::<f64>() / k;
        ((k - 1.0) / k * reps.iter().map(|r| (r - mean).powi(2)).sum::<f64>()).sqrt()
    } else {
        f64::INFINITY
    };
    let step_s = seconds(step);
    let offset_s = d_steps * step_s;
    Ok(TemporalResult {
        offset_s,
        offset_ns: (d_steps * step as f64).round() as Nanos,
        uncertainty_s: uncertainty_steps * step_s,
        peak_correlation: peak,
        lags_s: lags.iter().map(|&l| l as f64 * step_s).collect(),
        correlation: corr,
    })
}
