//! Dwell detection: stationary periods of a tracked stylus and where it rested.
//!
//! For landmark recordings (PLUS `…PhantomRegistration.igs.mha`): the operator holds the stylus
//! tip on each landmark for a moment; each such dwell gives one fiducial position.

use super::pivot::solve_least_squares;
use super::{check_poses, mean_rotation, principal_rotation_spread, rotation_log, rotation_of, translation_of, CalibError};
use crate::time::Nanos;
use nalgebra::{Matrix3, Matrix4, Vector3};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DwellOptions {
    /// A sample belongs to the dwell while it is within this distance of the dwell's running mean, mm.
    pub radius_mm: f64,
    /// Shortest dwell reported, ns.
    pub min_duration_ns: Nanos,
    /// A longer gap between samples ends a dwell (tracking was lost), ns.
    pub max_gap_ns: Nanos,
    /// The point tracked, in the tool frame (zero: the tool origin; the calibrated tip otherwise), mm.
    pub tip_offset: Vector3<f64>,
}

impl Default for DwellOptions {
    fn default() -> Self {
        Self { radius_mm: 1.5, min_duration_ns: 1_000_000_000, max_gap_ns: 500_000_000, tip_offset: Vector3::zeros() }
    }
}

/// One stationary period.
#[derive(Debug, Clone, PartialEq)]
pub struct Dwell {
    pub start_ns: Nanos,
    pub end_ns: Nanos,
    /// Indices of its first and last pose.
    pub first: usize,
    pub last: usize,
    /// Mean position of the tracked point, in the poses' target frame, mm.
    pub position: Vector3<f64>,
    /// RMS distance of the samples used from `position`, mm.
    pub rms_mm: f64,
    /// Samples averaged into `position`.
    pub samples: usize,
    /// Peak-to-peak rotation of the tool during the dwell, degrees: large for a landmark touched
    /// by pivoting, near zero for a tool lying still.
    pub rotation_deg: f64,
}

/// Stationary periods of `tool_to_frame` poses (time stamps increasing), in time order.
///
/// Greedy: a run grows while each new point is within `radius_mm` of the run's running mean and
/// no gap exceeds `max_gap_ns`; runs lasting `min_duration_ns` are dwells. The position is the
/// mean of the run's points within radius/2 of its coordinate-wise median, so the approach and
/// departure that the running mean tolerates at the run's ends do not pull it.
pub fn detect_dwells(tool_to_frame: &[(Nanos, Matrix4<f64>)], opts: &DwellOptions) -> Result<Vec<Dwell>, CalibError> {
    const WHAT: &str = "dwell";
    if opts.radius_mm.is_nan() || opts.radius_mm <= 0.0 {
        return Err(CalibError::BadParameter { name: "radius_mm", value: opts.radius_mm, why: "must be > 0" });
    }
    if opts.min_duration_ns <= 0 {
        return Err(CalibError::BadParameter {
            name: "min_duration_ns",
            value: opts.min_duration_ns as f64,
            why: "must be > 0",
        });
    }
    let poses: Vec<Matrix4<f64>> = tool_to_frame.iter().map(|p| p.1).collect();
    check_poses(WHAT, "tool_to_frame", &poses)?;
    if let Some(i) = tool_to_frame.windows(2).position(|w| w[1].0 <= w[0].0) {
        return Err(CalibError::TimeNotIncreasing { what: WHAT, input: "tool_to_frame", index: i + 1 });
    }
    let ts: Vec<Nanos> = tool_to_frame.iter().map(|p| p.0).collect();
    let q: Vec<Vector3<f64>> = poses.iter().map(|m| rotation_of(m) * opts.tip_offset + translation_of(m)).collect();

    let mut dwells = Vec::new();
    let mut i = 0;
    while i < q.len() {
        let mut sum = q[i];
        let mut j = i + 1;
        while j < q.len() && ts[j] - ts[j - 1] <= opts.max_gap_ns && (q[j] - sum / (j - i) as f64).norm() <= opts.radius_mm {
            sum += q[j];
            j += 1;
        }
        if ts[j - 1] - ts[i] >= opts.min_duration_ns {
            dwells.push(summarise(&ts, &q, &poses, i, j - 1, opts.radius_mm));
            i = j;
        } else {
            i += 1;
        }
    }
    Ok(dwells)
}

fn summarise(ts: &[Nanos], q: &[Vector3<f64>], poses: &[Matrix4<f64>], first: usize, last: usize, radius: f64) -> Dwell {
    let run = &q[first..=last];
    let median = Vector3::from_fn(|c, _| {
        let mut v: Vec<f64> = run.iter().map(|p| p[c]).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    });
    let mut core: Vec<&Vector3<f64>> = run.iter().filter(|p| (*p - median).norm() <= radius / 2.0).collect();
    if core.len() * 2 < run.len() {
        core = run.iter().collect();
    }
    let mean = core.iter().copied().sum::<Vector3<f64>>() / core.len() as f64;
    let rms = (core.iter().map(|p| (*p - mean).norm_squared()).sum::<f64>() / core.len() as f64).sqrt();
    Dwell {
        rotation_deg: rotation_spread(&poses[first..=last]).0,
        start_ns: ts[first],
        end_ns: ts[last],
        first,
        last,
        position: mean,
        rms_mm: rms,
        samples: core.len(),
    }
}

/// Landmarks touched by pivoting (PLUS' landmark protocol): the tip rests on the landmark while
/// the stylus is rocked, so the tool origin moves and only the tip dwells.
///
/// The tip offset is unknown, so it is estimated first: a pivot calibration (least squares, as
/// [`crate::calib::pivot_calibration`]) on every window of `min_duration_ns` that is rocked by at
/// least `min_rotation_deg` about two axes; windows whose tip scatter is within radius/2 are pivots,
/// and the coordinate-wise median of their tip offsets is the tip. Then [`detect_dwells`] runs on
/// the tip. Returns the tip offset (tool frame, mm) and the dwells; `None` for the offset (and
/// dwells of the tool origin) when no window pivots.
pub fn detect_pivot_dwells(
    tool_to_frame: &[(Nanos, Matrix4<f64>)],
    opts: &DwellOptions,
    min_rotation_deg: f64,
) -> Result<(Option<Vector3<f64>>, Vec<Dwell>), CalibError> {
    // Validates the input and parameters once.
    let plain = detect_dwells(tool_to_frame, opts)?;
    let poses: Vec<Matrix4<f64>> = tool_to_frame.iter().map(|p| p.1).collect();
    let ts: Vec<Nanos> = tool_to_frame.iter().map(|p| p.0).collect();
    let mut tips: Vec<Vector3<f64>> = Vec::new();
    let mut j = 0;
    for i in 0..poses.len() {
        while j < poses.len() && ts[j] - ts[i] < opts.min_duration_ns {
            j += 1;
        }
        if j >= poses.len() {
            break;
        }
        let idx: Vec<usize> = (i..=j).collect();
        if idx.len() < 6 {
            continue;
        }
        if rotation_spread(&poses[i..=j]).1 < min_rotation_deg {
            continue;
        }
        let Some((tip, pivot)) = solve_least_squares(&poses, &idx) else { continue };
        let worst = idx
            .iter()
            .map(|&k| (rotation_of(&poses[k]) * tip + translation_of(&poses[k]) - pivot).norm())
            .fold(0.0, f64::max);
        if worst <= opts.radius_mm / 2.0 {
            tips.push(tip);
        }
    }
    if tips.is_empty() {
        return Ok((None, plain));
    }
    let tip = Vector3::from_fn(|c, _| {
        let mut v: Vec<f64> = tips.iter().map(|t| t[c]).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    });
    let dwells = detect_dwells(tool_to_frame, &DwellOptions { tip_offset: tip, ..*opts })?;
    Ok((Some(tip), dwells))
}

/// Peak-to-peak rotation about the first two principal axes, degrees.
fn rotation_spread(poses: &[Matrix4<f64>]) -> (f64, f64) {
    let rs: Vec<Matrix3<f64>> = poses.iter().map(rotation_of).collect();
    let mean = mean_rotation(&rs);
    let ws: Vec<Vector3<f64>> = rs.iter().map(|r| rotation_log(&(mean.transpose() * r))).collect();
    principal_rotation_spread(&ws)
}
