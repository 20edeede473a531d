//! Temporal offset refined on registered positions: once the hand-eye maps a coil into the
//! optical frame, the coil's EM position and the same point through the marker differ by
//! v·ε where the offset is off by ε, beside a bias that varies slowly along the path (the
//! field's distortion, the calibration's residual). Gauss–Newton on ε with both residual and
//! velocity high-passed (each minus its centred moving mean over `window_ns`) leaves the slow
//! bias out:
//!
//! ```text
//! r_i = m(t_i + d) − f_i,   ε = −Σ HP(v_i)·HP(r_i) / Σ |HP(v_i)|²,   d ← d + ε
//! ```
//!
//! A speed cross-correlation (temporal.rs) compares two points' speeds, which differ on a
//! turning tool (v + ω × r at each point); the registered positions compare the same point.
//! Several coils add their sums. σ by the delete-one-block jackknife (the residuals are
//! correlated in time: a white-noise σ would be several times too small); with 10 blocks it is
//! itself uncertain, and on the tests' noisy streams a little small (mean (error/σ)² 1.6).

use super::CalibError;
use crate::time::Nanos;
use nalgebra::Vector3;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineOptions {
    /// High-pass window: the bias is taken as constant over it, ns.
    pub window_ns: Nanos,
    /// Moving samples further apart than this are a gap, not interpolated across, ns.
    pub max_gap_ns: Nanos,
    /// Gauss–Newton steps at most (each re-interpolates at the new offset and judges the outliers again).
    pub iterations: usize,
    /// Stop when a step is below this, ns.
    pub tolerance_ns: f64,
    /// Blocks of the delete-one-block jackknife behind `uncertainty_s`.
    pub jackknife_blocks: usize,
    /// Least RMS high-passed speed of the fixed points over the pairs, mm/s (no motion, no offset).
    pub min_speed_mm_s: f64,
}

impl Default for RefineOptions {
    fn default() -> Self {
        Self { window_ns: 1_000_000_000, max_gap_ns: 100_000_000, iterations: 12, tolerance_ns: 1e3, jackknife_blocks: 10, min_speed_mm_s: 5.0 }
    }
}

/// The same point seen by two streams in one frame: `fixed` (e.g. the coil's origin through the
/// optical marker) and `moving` (the coil's EM position mapped by the hand-eye), each (time on
/// its own clock, mm), time-ordered.
#[derive(Debug, Clone, Copy)]
pub struct RegisteredPair<'a> {
    pub fixed: &'a [(Nanos, Vector3<f64>)],
    pub moving: &'a [(Nanos, Vector3<f64>)],
}

#[derive(Debug, Clone, PartialEq)]
pub struct RefinedOffset {
    /// d: moving(t) ≈ fixed(t − d), as `TemporalResult::offset_s`.
    pub offset_s: f64,
    pub offset_ns: Nanos,
    /// σ of `offset_s`, s: the delete-one-block jackknife's, or the pairs' spread about the
    /// offset where that is larger.
    pub uncertainty_s: f64,
    /// The jackknife's σ alone, s.
    pub jackknife_s: f64,
    /// Each pair's own offset (one Gauss–Newton step on its points alone from `offset_s`), s.
    pub pair_offsets_s: Vec<f64>,
    /// Fixed points used (inside the moving stream's span at the final offset, no gap, not outliers).
    pub points: usize,
    /// Fixed points left out as outliers (`OUTLIER_FACTOR`).
    pub outliers: usize,
    /// RMS of the high-passed residual at the final offset, mm.
    pub rms_mm: f64,
    /// Gauss–Newton steps taken.
    pub iterations: usize,
}

/// The moving stream at time `t` (its own clock) by linear interpolation, `None` outside it or
/// across a gap.
fn at(m: &[(Nanos, Vector3<f64>)], t: Nanos, max_gap_ns: Nanos) -> Option<Vector3<f64>> {
    let j = m.partition_point(|s| s.0 <= t);
    if j == 0 || j >= m.len() {
        return None;
    }
    let ((t0, p0), (t1, p1)) = (m[j - 1], m[j]);
    if t1 - t0 > max_gap_ns {
        return None;
    }
    Some(p0 + (p1 - p0) * ((t - t0) as f64 / (t1 - t0) as f64))
}

/// A fixed point of a pair against the moving stream: its index in the pair's fixed stream, its
/// time, HP(v), HP(r), and whether it is taken (not an outlier).
type Point = (usize, Nanos, Vector3<f64>, Vector3<f64>, bool);

/// Per fixed point of a pair at offset `d_ns`: HP(v), HP(r), the moving means over the points
/// not in `outlier` (indexed by the fixed stream); points without a moving value left out.
fn high_passed(pair: &RegisteredPair<'_>, d_ns: f64, outlier: &[bool], opts: &RefineOptions) -> Vec<Point> {
    // The velocity from the fixed stream's central differences, whose noise is not the moving
    // value's: the moving stream's own slope between the two samples it interpolates shares
    // their noise, in a measure that goes with where t falls between them, and the step had
    // fixed points a sample period apart (3 and 24 ms on a 40 Hz coil whose clock was 20 ms).
    let f = pair.fixed;
    let raw: Vec<(usize, Nanos, Vector3<f64>, Vector3<f64>)> = (1..f.len().saturating_sub(1))
        .filter(|&i| f[i + 1].0 - f[i - 1].0 <= 2 * opts.max_gap_ns)
        .filter_map(|i| {
            let (t, p) = f[i];
            let v = (f[i + 1].1 - f[i - 1].1) / ((f[i + 1].0 - f[i - 1].0) as f64 * 1e-9);
            at(pair.moving, t + d_ns.round() as Nanos, opts.max_gap_ns).map(|m| (i, t, v, m - p))
        })
        .collect();
    // Centred moving means over the points taken, by two pointers over the (time-ordered) points.
    let half = opts.window_ns / 2;
    let (mut lo, mut hi, mut n) = (0usize, 0usize, 0usize);
    let (mut sv, mut sr) = (Vector3::zeros(), Vector3::zeros());
    let mut out = Vec::with_capacity(raw.len());
    for j in 0..raw.len() {
        let t = raw[j].1;
        while hi < raw.len() && raw[hi].1 <= t + half {
            if !outlier[raw[hi].0] {
                sv += raw[hi].2;
                sr += raw[hi].3;
                n += 1;
            }
            hi += 1;
        }
        while raw[lo].1 < t - half {
            if !outlier[raw[lo].0] {
                sv -= raw[lo].2;
                sr -= raw[lo].3;
                n -= 1;
            }
            lo += 1;
        }
        let (i, _, v, r) = raw[j];
        if n > 0 {
            out.push((i, t, v - sv / n as f64, r - sr / n as f64, !outlier[i]));
        }
    }
    out
}

/// Σ HP(v)·HP(r) and Σ |HP(v)|² of the points taken whose time is not in `skip`.
fn sums(points: &[Vec<Point>], skip: Option<(Nanos, Nanos)>) -> (f64, f64) {
    let (mut vr, mut vv) = (0.0, 0.0);
    for (_, t, v, r, taken) in points.iter().flatten() {
        if !taken || skip.is_some_and(|(a, b)| *t >= a && *t < b) {
            continue;
        }
        vr += v.dot(r);
        vv += v.norm_squared();
    }
    (vr, vv)
}

/// A residual beyond this many times the median residual's norm is an outlier (a 3-D Gaussian's
/// norm has median 1.54 σ; 2.6 × that is 4 σ, χ²₃'s 99.9 %): an EM sample in a cautery burst or
/// a jump, a coil on a tip segment that bends, which least squares would follow.
const OUTLIER_FACTOR: f64 = 2.6;

/// The offset d refined from `offset_ns` on registered pairs (module docs).
pub fn refine_offset(pairs: &[RegisteredPair<'_>], offset_ns: Nanos, opts: &RefineOptions) -> Result<RefinedOffset, CalibError> {
    const WHAT: &str = "temporal refine";
    if !(opts.window_ns > 0 && opts.max_gap_ns > 0) {
        return Err(CalibError::BadParameter { name: "window_ns / max_gap_ns", value: opts.window_ns.min(opts.max_gap_ns) as f64, why: "must be > 0" });
    }
    if opts.jackknife_blocks < 2 {
        return Err(CalibError::BadParameter { name: "jackknife_blocks", value: opts.jackknife_blocks as f64, why: "must be ≥ 2" });
    }
    for p in pairs {
        for (input, s) in [("fixed", p.fixed), ("moving", p.moving)] {
            if let Some(i) = s.windows(2).position(|w| w[1].0 <= w[0].0) {
                return Err(CalibError::TimeNotIncreasing { what: WHAT, input, index: i + 1 });
            }
            if let Some(index) = s.iter().position(|(_, x)| x.iter().any(|v| !v.is_finite())) {
                return Err(CalibError::NonFinite { what: WHAT, input, index });
            }
        }
    }
    let mut outlier: Vec<Vec<bool>> = pairs.iter().map(|p| vec![false; p.fixed.len()]).collect();
    let mut d = offset_ns as f64;
    let mut iterations = 0;
    let mut points: Vec<Vec<Point>>;
    loop {
        points = pairs.iter().zip(&outlier).map(|(p, o)| high_passed(p, d, o, opts)).collect();
        let n = points.iter().flatten().filter(|p| p.4).count();
        if n < 20 {
            return Err(CalibError::TooFew { what: WHAT, items: "fixed points with a moving value around them", need: 20, got: n });
        }
        let (vr, vv) = sums(&points, None);
        let speed = (vv / n as f64).sqrt();
        if speed < opts.min_speed_mm_s {
            return Err(CalibError::TemporalNoMotion { stream: "fixed", std: speed, need: opts.min_speed_mm_s, unit: "mm/s" });
        }
        // r(d + ε) ≈ r(d) + v ε (the moving point later by ε).
        let step_s = -vr / vv;
        d += step_s * 1e9;
        iterations += 1;
        // The outliers against the residual after the step, every point judged again.
        let mut norms: Vec<f64> = points.iter().flatten().filter(|p| p.4).map(|(_, _, v, r, _)| (r + v * step_s).norm()).collect();
        let mid = norms.len() / 2;
        let median = *norms.select_nth_unstable_by(mid, f64::total_cmp).1;
        let mut changed = false;
        for (pts, o) in points.iter().zip(outlier.iter_mut()) {
            for (i, _, v, r, _) in pts {
                let out = (r + v * step_s).norm() > OUTLIER_FACTOR * median;
                changed |= o[*i] != out;
                o[*i] = out;
            }
        }
        if (step_s * 1e9).abs() < opts.tolerance_ns && !changed || iterations >= opts.iterations {
            break;
        }
    }
    points = pairs.iter().zip(&outlier).map(|(p, o)| high_passed(p, d, o, opts)).collect();
    let (vr, vv) = sums(&points, None);
    let n = points.iter().flatten().filter(|p| p.4).count();
    let rms = (points.iter().flatten().filter(|p| p.4).map(|(_, _, v, r, _)| (r + v * (-vr / vv)).norm_squared()).sum::<f64>() / n as f64).sqrt();
    // Jackknife over equal spans of the fixed points' times.
    let (t0, t1) = points.iter().flatten().fold((Nanos::MAX, Nanos::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
    let k = opts.jackknife_blocks;
    let span = (t1 - t0 + 1) as f64 / k as f64;
    let est: Vec<f64> = (0..k)
        .map(|b| {
            let (a, e) = (t0 + (b as f64 * span) as Nanos, t0 + ((b + 1) as f64 * span) as Nanos);
            let (vr, vv) = sums(&points, Some((a, e)));
            -vr / vv
        })
        .filter(|e| e.is_finite())
        .collect();
    let mean = est.iter().sum::<f64>() / est.len() as f64;
    let jk = ((est.len() as f64 - 1.0) / est.len() as f64 * est.iter().map(|e| (e - mean).powi(2)).sum::<f64>()).sqrt();
    // Each pair's own offset from here (one step on its sums alone): the pairs see one clock, so
    // their spread is an error the jackknife does not see (a coil on a tip that bends, a field
    // that moves with the tool); σ is at least it.
    let pair_offsets_s: Vec<f64> = points
        .iter()
        .map(|p| {
            let (vr, vv) = sums(std::slice::from_ref(p), None);
            d * 1e-9 - vr / vv
        })
        .collect();
    let spread = if pair_offsets_s.len() >= 2 {
        let rms = (pair_offsets_s.iter().filter(|x| x.is_finite()).map(|x| (x - d * 1e-9).powi(2)).sum::<f64>() / (pair_offsets_s.len() - 1) as f64).sqrt();
        if rms.is_finite() { rms } else { 0.0 }
    } else {
        0.0
    };
    let outliers = outlier.iter().flatten().filter(|&&o| o).count();
    Ok(RefinedOffset {
        offset_s: d * 1e-9,
        offset_ns: d.round() as Nanos,
        uncertainty_s: jk.max(spread),
        jackknife_s: jk,
        pair_offsets_s,
        points: n,
        outliers,
        rms_mm: rms,
        iterations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A point moving in 3-D with speed changes, seen by `fixed` at 20 Hz and by `moving` at 40 Hz
    /// with its stamps `d` late, the moving one with a slowly varying bias (a field along the path).
    fn streams(d_ns: Nanos, bias_mm: f64) -> (Vec<(Nanos, Vector3<f64>)>, Vec<(Nanos, Vector3<f64>)>) {
        let x = |t: f64| Vector3::new(60.0 * (1.1 * t).sin(), 40.0 * (1.7 * t + 0.3).sin(), 30.0 * (0.8 * t).sin() + 10.0 * (3.1 * t).sin());
        let fixed = (0..400).map(|i| (i * 50_000_000, x(i as f64 * 0.05))).collect();
        let moving = (0..800)
            .map(|i| {
                let t = i as f64 * 0.025 + 0.0123;
                let p = x(t);
                let b = Vector3::new((p[0] / 40.0).sin(), (p[1] / 25.0).cos(), (p[2] / 30.0).sin()) * bias_mm;
                ((t * 1e9).round() as Nanos + d_ns, p + b)
            })
            .collect();
        (fixed, moving)
    }

    #[test]
    fn a_wrong_offset_is_refined_to_the_true_one_despite_a_bias_along_the_path() {
        let (f, m) = streams(20_000_000, 1.5);
        let pair = [RegisteredPair { fixed: &f, moving: &m }];
        for start in [0, 12_000_000, 35_000_000] {
            let r = refine_offset(&pair, start, &RefineOptions::default()).unwrap();
            // The bias's change along the path within the window is what is left (1.5 mm over
            // ~30 mm, the tool at up to 100 mm/s): within 2 ms and 3σ; σ says so (1.5 ms).
            let err = r.offset_s - 0.020;
            assert!(err.abs() < 2e-3 && err.abs() < 3.0 * r.uncertainty_s, "{r:?}");
            assert!(r.uncertainty_s < 2.5e-3, "{r:?}");
        }
        // Without the bias: exact to the interpolation's error.
        let (f, m) = streams(20_000_000, 0.0);
        let r = refine_offset(&[RegisteredPair { fixed: &f, moving: &m }], 5_000_000, &RefineOptions::default()).unwrap();
        assert!((r.offset_s - 0.020).abs() < 2e-4, "{r:?}");
    }

    #[test]
    fn noisy_samples_find_the_offset_from_any_start_in_the_search() {
        // 0.2 mm of white noise per axis on each stream (with the moving stream's own slope as
        // the velocity the step stopped a sample period off: high_passed).
        let mut gauss = crate::test_gauss::gauss(0x2545_f491);
        let (mut f, mut m) = streams(20_000_000, 0.0);
        for (_, p) in f.iter_mut().chain(m.iter_mut()) {
            *p += Vector3::new(gauss(), gauss(), gauss()) * 0.2;
        }
        for start in [0, 10_000_000, 30_000_000, 40_000_000] {
            let r = refine_offset(&[RegisteredPair { fixed: &f, moving: &m }], start, &RefineOptions::default()).unwrap();
            // Over 30 other noise streams: error RMS 0.6 ms, mean (error/σ)² 1.6 (a 10-block
            // jackknife's σ is itself uncertain: t₉ would give 1.3).
            let err = r.offset_s - 0.020;
            assert!(err.abs() < 1.5e-3 && err.abs() < 4.0 * r.uncertainty_s, "from {start}: {r:?}");
        }
    }

    #[test]
    fn a_burst_of_wild_samples_is_left_out() {
        // 0.2 mm of noise, and 2 s of a cautery burst on the moving stream (errors of 5–20 mm,
        // sample by sample): least squares over it was 10 ms off on or-ndi-rates.
        let mut gauss = crate::test_gauss::gauss(77);
        let (mut f, mut m) = streams(20_000_000, 0.0);
        for (_, p) in f.iter_mut().chain(m.iter_mut()) {
            *p += Vector3::new(gauss(), gauss(), gauss()) * 0.2;
        }
        for (_, p) in &mut m[200..280] {
            *p += Vector3::new(gauss(), gauss(), gauss()) * 8.0;
        }
        let r = refine_offset(&[RegisteredPair { fixed: &f, moving: &m }], 5_000_000, &RefineOptions::default()).unwrap();
        let err = r.offset_s - 0.020;
        assert!(err.abs() < 1.5e-3 && err.abs() < 4.0 * r.uncertainty_s && r.outliers >= 30, "{r:?}");
    }

    #[test]
    fn two_pairs_that_disagree_widen_the_sigma_to_their_spread() {
        // The same motion seen by two coils, one of them 6 ms late on its own (as a coil on a
        // segment that lags the tool would seem): the offset between them, σ covering both.
        let (f, m) = streams(20_000_000, 0.0);
        let late: Vec<(Nanos, Vector3<f64>)> = m.iter().map(|&(t, p)| (t + 6_000_000, p)).collect();
        let one = refine_offset(&[RegisteredPair { fixed: &f, moving: &m }], 0, &RefineOptions::default()).unwrap();
        let two = refine_offset(&[RegisteredPair { fixed: &f, moving: &m }, RegisteredPair { fixed: &f, moving: &late }], 0, &RefineOptions::default()).unwrap();
        assert!(one.uncertainty_s < 2e-4 && one.pair_offsets_s.len() == 1, "{one:?}");
        assert!((two.offset_s - 0.023).abs() < 1e-3 && two.uncertainty_s > 3e-3 && two.jackknife_s < two.uncertainty_s, "{two:?}");
        assert!((two.pair_offsets_s[0] - 0.020).abs() < 5e-4 && (two.pair_offsets_s[1] - 0.026).abs() < 5e-4, "{two:?}");
    }

    #[test]
    fn no_motion_and_too_few_points_are_refused() {
        let still: Vec<(Nanos, Vector3<f64>)> = (0..100).map(|i| (i * 50_000_000, Vector3::new(1.0, 2.0, 3.0))).collect();
        let e = refine_offset(&[RegisteredPair { fixed: &still, moving: &still }], 0, &RefineOptions::default()).unwrap_err();
        assert!(matches!(e, CalibError::TemporalNoMotion { .. }), "{e}");
        let (f, m) = streams(0, 0.0);
        let e = refine_offset(&[RegisteredPair { fixed: &f[..10], moving: &m }], 0, &RefineOptions::default()).unwrap_err();
        assert!(matches!(e, CalibError::TooFew { .. }), "{e}");
        let mut back = m.clone();
        back.swap(3, 4);
        let e = refine_offset(&[RegisteredPair { fixed: &f, moving: &back }], 0, &RefineOptions::default()).unwrap_err();
        assert!(matches!(e, CalibError::TimeNotIncreasing { input: "moving", .. }), "{e}");
    }
}
