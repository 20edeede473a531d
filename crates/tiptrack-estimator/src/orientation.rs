//! The instrument's orientation, filtered (issue 14): one SO(3) error-state track
//! (`tiptrack_core::orientation_tracker`) of the anchor's tool frame (the optical tool's, else the
//! first EM sensor's), ToolToReference's rotation with angular velocity.
//!
//! The anchor's poses update it as rotations (σ_θ² I, its orientation noise as now known). Every
//! other sensor rigid with the instrument (an EM coil not on a flexible segment, a shaft coil)
//! learns its rotation to the anchor's frame while the anchor carries the track: the running mean
//! of C = R_srcᵀ R̂(t) over its last LEARN_FRAMES samples (R̂ the track at the sample's time),
//! or, for a 5-DoF coil, of its z in the tool frame b = R̂ᵀ R_src z. While the anchor is not seen
//! it updates the track as R_src C, a rotation (σ² its noise plus the field's turn of a coil,
//! deflection.rs's AXIS_ALLOWANCE_DEG, and at least the spread it showed while learning), or as
//! the axis b seen along R_src z (5-DoF: the roll unobserved). A sample older than the track's
//! last update is not used (counted `late`).

use nalgebra::{Matrix3, Vector3};
use serde::Serialize;
use tiptrack_core::em_distortion::{exp_so3, log_so3};
use tiptrack_core::orientation_tracker::{Innovation, OrientationEstimate, OrientationTracker, OrientationTrackerConfig};

use crate::deflection::AXIS_ALLOWANCE_DEG;
use tiptrack_core::TrackerError;
use tiptrack_core::Nanos;

/// The white angular acceleration PSDs (rad²/s³) the track runs at side by side: from a tool held
/// still on a bench to a flick of the wrist (a σ of 0.2–7 rad/s² over ~1 s). Each is scored by
/// its predictive likelihood of every measurement, forgotten by FORGET per measurement (~1 s);
/// the output is the best one's (as the position's q, motion_noise.rs).
const Q_GRID: [f64; 6] = [0.05, 0.2, 0.8, 3.2, 12.8, 51.2];
const FORGET: f64 = 0.98;
/// A hand's angular velocity's time constant, s (a turn of the wrist lasts about this long).
const RATE_TAU_S: f64 = 0.5;
/// A source's rotation to the anchor is averaged over this many samples before it updates.
const LEARN_FRAMES: u32 = 60;
/// Learned only from a track updated this recently (ns), and not from a sample this far (rad)
/// from the mean so far.
const LEARN_WITHIN_NS: Nanos = 100_000_000;
const LEARN_OUTLIER_RAD: f64 = 0.05;
const OUTLIERS_RESTART: u32 = 10;
/// The anchor carries the track while its last pose is at most this old (ns).
const ANCHOR_GAP_NS: Nanos = 100_000_000;

/// Predicted along the angular velocity this long past the last update (ns), then held, its σ
/// growing at HELD_RATE_SD (rad/s); current while updated within CURRENT_NS.
const HOLD_NS: Nanos = 200_000_000;
const HELD_RATE_SD: f64 = 0.5;
const CURRENT_NS: Nanos = 100_000_000;

/// The orientation at an output time (its covariance grown while held), whether the track was
/// updated within CURRENT_NS, and whether by the anchor itself.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Oriented {
    pub estimate: OrientationEstimate,
    pub current: bool,
    pub anchored: bool,
}

/// Which of a sensor's poses: its own, or one of its shaft coils'.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct SourceId {
    pub sensor: usize,
    pub coil: Option<usize>,
}

struct Source {
    id: SourceId,
    /// Running mean of C (SourceToTool's rotation) and the samples in it (6-DoF).
    to_tool: Option<(Matrix3<f64>, u32)>,
    /// Running mean of the source's z in the tool frame (5-DoF: its roll is arbitrary).
    axis: Option<(Vector3<f64>, u32)>,
    /// Samples in a row left out of the mean as outliers: past OUTLIERS_RESTART the mean is
    /// what was wrong (learned from a track not yet settled), and starts again.
    outliers: u32,
    /// σ² per axis (rad²) of its samples about the mean while learning: its noise and the field's
    /// turn of it as they are here (a distorted field turns a coil by degrees, the datasheet
    /// says 0.3°).
    spread: f64,
}

/// What the orientation track knows (in the status).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct OrientationStatus {
    /// σ of the rotation about each Reference axis (degrees) and its angular velocity (°/s).
    pub sd_deg: [f64; 3],
    pub rate_deg_s: [f64; 3],
    pub updates: u64,
    pub gated: u64,
    pub restarted: u64,
    /// Refused: not a rotation (det ≤ 0, |R'R − I| > ORTHONORMAL_TOLERANCE), non-finite, a bad
    /// covariance.
    pub not_a_rotation: u64,
    pub non_finite: u64,
    /// Older than the track's last update.
    pub late: u64,
    /// The angular acceleration PSD in force (rad²/s³).
    pub q_rad2_s3: f64,
}

pub(crate) struct ToolOrientation {
    pub anchor: usize,
    /// One track per q of Q_GRID, with its discounted log-likelihood.
    bank: Vec<(OrientationTracker, f64)>,
    sources: Vec<Source>,
    late: u64,
    /// The anchor's latest pose time.
    anchor_t: Option<Nanos>,
}

/// What one measurement is to the track.
enum Seen<'a> {
    Rotation(&'a Matrix3<f64>, f64),
    Axis(Vector3<f64>, Vector3<f64>, f64),
}

impl ToolOrientation {
    pub(crate) fn new(anchor: usize, name: &str) -> Self {
        let bank = Q_GRID.iter().map(|&q| (OrientationTracker::new(OrientationTrackerConfig { rate_tau_s: Some(RATE_TAU_S), ..OrientationTrackerConfig::new(name, q) }), 0.0)).collect();
        ToolOrientation { anchor, bank, sources: Vec::new(), late: 0, anchor_t: None }
    }

    /// The bank's best track (the highest score; the first of equals).
    fn best(&self) -> &OrientationTracker {
        let k = self.bank.iter().enumerate().fold(0, |b, (i, (_, s))| if *s > self.bank[b].1 { i } else { b });
        &self.bank[k].0
    }

    /// Every track of the bank updated, each scored (refusals are counted by each track: the
    /// status reports the best one's).
    fn update(&mut self, t_ns: Nanos, seen: Seen) {
        for (tracker, score) in &mut self.bank {
            let r: Result<Innovation, TrackerError> = match seen {
                Seen::Rotation(r, var) => tracker.update_rotation(t_ns, r, &(Matrix3::identity() * var)),
                Seen::Axis(body, measured, var) => tracker.update_axis(t_ns, &body, &measured, var),
            };
            match r {
                Ok(i) if i.dof > 0 => *score = FORGET * *score + i.log_likelihood(),
                // Gated: at least as unlikely as its NIS says.
                Err(TrackerError::Gated { nis, .. }) => *score = FORGET * *score - 0.5 * nis,
                _ => {}
            }
        }
    }

    /// A pose of the anchor at `t_ns` (reference clock): its rotation ToolToReference, σ² per axis,
    /// its degrees of freedom (a 5-DoF coil: its z only, the tool frame's roll is then unknown).
    pub(crate) fn on_anchor(&mut self, t_ns: Nanos, rotation: &Matrix3<f64>, var: f64, dof: u8) {
        self.anchor_t = Some(self.anchor_t.map_or(t_ns, |t| t.max(t_ns)));
        if dof == 5 {
            self.update(t_ns, Seen::Axis(Vector3::z(), rotation * Vector3::z(), var));
        } else {
            self.update(t_ns, Seen::Rotation(rotation, var));
        }
    }

    /// A pose of another rigid source at `t_ns`: its rotation SourceToReference, σ² per axis of its
    /// orientation noise, its degrees of freedom (5: the z axis only).
    pub(crate) fn on_source(&mut self, id: SourceId, dof: u8, t_ns: Nanos, rotation: &Matrix3<f64>, var: f64) {
        let k = match self.sources.iter().position(|s| s.id == id) {
            Some(k) => k,
            None => {
                self.sources.push(Source { id, to_tool: None, axis: None, outliers: 0, spread: 0.0 });
                self.sources.len() - 1
            }
        };
        let src = &self.sources[k];
        let var = (var + AXIS_ALLOWANCE_DEG.to_radians().powi(2)).max(src.spread);
        let (to_tool, axis) = (src.to_tool.filter(|(_, n)| *n >= LEARN_FRAMES), src.axis.filter(|(_, n)| *n >= LEARN_FRAMES));
        // While the anchor is seen it carries the track alone (a coil's turn by the field is a
        // bias its rotation to the tool only partly holds); the sources keep it when it is not.
        let anchored = self.anchor_t.is_some_and(|t| t_ns - t <= ANCHOR_GAP_NS);
        if (to_tool.is_some() || axis.is_some()) && !anchored {
            if self.best().last_time().is_some_and(|t| t_ns < t) {
                self.late += 1;
                return;
            }
            match (to_tool, axis) {
                (_, Some((body, _))) if dof == 5 => self.update(t_ns, Seen::Axis(body, rotation * Vector3::z(), var)),
                (Some((c, _)), _) => self.update(t_ns, Seen::Rotation(&(rotation * c), var)),
                _ => {}
            }
            return;
        }
        // Learning C = R_src' R̂(t) while the anchor carries the track: R̂ at t from its last
        // update, either way along its angular velocity; a running mean over the last
        // LEARN_FRAMES (the field's turn of the coil where it is now).
        if !anchored {
            return;
        }
        let Some(est) = self.best().estimate().filter(|e| (t_ns - e.t_ns).abs() <= LEARN_WITHIN_NS) else { return };
        let at_t = exp_so3(&(est.rate * ((t_ns - est.t_ns) as f64 * 1e-9))) * est.rotation;
        let c = rotation.transpose() * at_t;
        let s = &mut self.sources[k];
        // How far this sample is from the mean so far (a wrong pose: an EM outlier turns it ~10°).
        let off = if dof == 5 { s.axis.map(|(m, n)| (m.angle(&(c.transpose() * Vector3::z())), n)) } else { s.to_tool.map(|(m, n)| (log_so3(&(m.transpose() * c)).norm(), n)) };
        if let Some((off, n)) = off {
            if n >= 5 && off > LEARN_OUTLIER_RAD {
                s.outliers += 1;
                if s.outliers < OUTLIERS_RESTART {
                    return;
                }
                (s.to_tool, s.axis, s.spread) = (None, None, 0.0);
            } else if n >= 5 {
                // The mean's spread, per axis (2 across a 5-DoF coil's axis, 3 otherwise).
                let w = 1.0 / (n.min(LEARN_FRAMES) + 1) as f64;
                s.spread += (off * off / if dof == 5 { 2.0 } else { 3.0 } - s.spread) * w;
            }
        }
        s.outliers = 0;
        if dof == 5 {
            // Its z in the tool frame, R̂' R_src z (= C' z).
            let b = c.transpose() * Vector3::z();
            s.axis = Some(match s.axis {
                None => (b, 1),
                Some((m, n)) => ((m * n.min(LEARN_FRAMES) as f64 + b).normalize(), n + 1),
            });
            return;
        }
        s.to_tool = Some(match s.to_tool {
            None => (c, 1),
            Some((m, n)) => {
                let w = 1.0 / (n.min(LEARN_FRAMES) + 1) as f64;
                let d = log_so3(&(m.transpose() * c)) * w;
                (m * exp_so3(&d), n + 1)
            }
        });
    }

    /// The orientation at `t_ns`: predicted from the last update along its angular velocity for
    /// at most HOLD_NS, then held, its σ growing as an unknown rate's (HELD_RATE_SD); never
    /// backwards.
    pub(crate) fn at(&self, t_ns: Nanos) -> Option<Oriented> {
        let best = self.best();
        let last = best.last_time()?;
        let mut estimate = best.predict_to(t_ns.min(last + HOLD_NS))?;
        let held = (t_ns - last - HOLD_NS).max(0) as f64 * 1e-9;
        for i in 0..3 {
            estimate.cov[(i, i)] += (HELD_RATE_SD * held).powi(2);
        }
        let anchored = self.anchor_t.is_some_and(|t| t_ns - t <= CURRENT_NS);
        Some(Oriented { estimate, current: t_ns - last <= CURRENT_NS, anchored })
    }

    pub(crate) fn status(&self) -> OrientationStatus {
        let best = self.best();
        let r = best.rejections();
        let (sd_deg, rate_deg_s) = best.estimate().map_or(([f64::NAN; 3], [f64::NAN; 3]), |e| {
            (std::array::from_fn(|i| e.cov[(i, i)].sqrt().to_degrees()), std::array::from_fn(|i| e.rate[i].to_degrees()))
        });
        OrientationStatus {
            sd_deg,
            rate_deg_s,
            updates: best.updates(),
            gated: r.gated,
            restarted: r.restarted,
            not_a_rotation: r.not_a_rotation,
            non_finite: r.non_finite + r.bad_covariance,
            late: self.late + r.time_went_backwards,
            q_rad2_s3: best.angular_q(),
        }
    }
}
