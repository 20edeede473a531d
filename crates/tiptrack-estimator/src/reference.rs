//! A tracked patient reference (a sensor of kind `reference`, e.g. `ReferenceToOpticalTracker`):
//! the output frame moves with it, as in every PLUS / Slicer navigation setup where the patient
//! and the camera both move.
//!
//! A following sensor's pose `ToolToTracker` becomes `ToolToReference = RefToTracker(t)⁻¹ ·
//! TrackerToRefTracker · ToolToTracker` before anything else sees it (clocks, trackers, EM
//! correction work in Reference as before). `RefToTracker(t)` is interpolated between the two
//! reference poses around t (translation linearly, rotation by slerp) or, after the newest one
//! (PLUS sends the tools of one frame in any order), held if younger than the reference's
//! `stale_timeout_ms`. With none usable the sample is refused and counted (`without_reference`).
//!
//! The reference marker's own error moves every point it maps: σ_ref² I plus its orientation
//! error on the lever from the marker to the point, σ_θ²(|p|² I − p p') with p the point in
//! Reference (geometry.rs's lever term). A pose held for h after the newest one is also off by
//! how far the patient moved meanwhile: with the reference's last velocity v and turn rate ω
//! (from its two newest poses), e = (v + ω × p) h of unknown direction, |e|²/3 per axis.
//! Samples of one frame share that error; it is added to each measurement's covariance as
//! independent (conservative for one sensor, and the fusion of
//! two followers then slightly overweights their agreement).

use std::collections::VecDeque;

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use serde::Serialize;
use tiptrack_core::Matrix;

use crate::config::{ReferenceLost, SensorConfig};
use crate::geometry::Mat4;
use crate::geometry::{lever_covariance, mat4, rotation_of, translation_of};


/// Reference poses kept: two frames bracket any sample within the reorder window at 60 Hz+.
const HISTORY: usize = 64;

#[derive(Debug, Clone)]
pub(crate) struct TrackedReference {
    pub(crate) sensor: usize,
    stale_ns: i64,
    noise_var: f64,
    orientation_var: f64,
    /// (time on the reference clock, ReferenceToTracker rotation, translation), oldest first.
    history: VecDeque<(i64, UnitQuaternion<f64>, Vector3<f64>)>,
    last_arrival_ns: Option<i64>,
    pub(crate) updates: u64,
    pub(crate) invalid: u64,
    /// Times the reference came back after being lost (no valid pose within its stale timeout).
    lost_events: u64,
}

/// The reference's state in a status message.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReferenceStatus {
    /// `ok`, `lost` (no valid pose within its stale timeout) or `never_seen`.
    pub state: &'static str,
    /// Times it came back after being lost.
    pub lost_events: u64,
    /// Samples the sender marked invalid (out of view).
    pub invalid: u64,
    /// What the output does while lost.
    pub on_lost: ReferenceLost,
}

impl TrackedReference {
    pub(crate) fn new(sensor: usize, s: &SensorConfig) -> Self {
        TrackedReference {
            sensor,
            stale_ns: s.stale_timeout_ns(),
            noise_var: s.noise().powi(2),
            orientation_var: s.orientation_noise().to_radians().powi(2),
            history: VecDeque::with_capacity(HISTORY),
            last_arrival_ns: None,
            updates: 0,
            invalid: 0,
            lost_events: 0,
        }
    }

    /// A valid reference pose at `t_ns` (reference clock). Out-of-order poses are dropped: the
    /// history stays sorted.
    pub(crate) fn on_pose(&mut self, t_ns: i64, arrival_ns: i64, m: &Mat4) {
        if self.history.back().is_some_and(|b| b.0 >= t_ns) {
            return;
        }
        let r = Rotation3::from_matrix_unchecked(rotation_of(m));
        if self.history.len() == HISTORY {
            self.history.pop_front();
        }
        self.history.push_back((t_ns, UnitQuaternion::from_rotation_matrix(&r), translation_of(m)));
        if self.last_arrival_ns.is_some_and(|a| arrival_ns - a > self.stale_ns) {
            self.lost_events += 1;
        }
        self.last_arrival_ns = Some(arrival_ns);
        self.updates += 1;
    }

    /// Whether a valid pose arrived within the stale timeout before `now_ns` (arrival clock).
    pub(crate) fn is_live(&self, now_ns: i64) -> bool {
        self.last_arrival_ns.is_some_and(|a| now_ns - a <= self.stale_ns)
    }

    /// ReferenceToTracker at `t_ns` (rotation, translation), if the history covers it.
    fn at(&self, t_ns: i64) -> Option<(Matrix3<f64>, Vector3<f64>)> {
        let newest = self.history.back()?;
        if t_ns >= newest.0 {
            return (t_ns - newest.0 <= self.stale_ns).then(|| (newest.1.to_rotation_matrix().into_inner(), newest.2));
        }
        let k = self.history.partition_point(|h| h.0 <= t_ns);
        if k == 0 {
            let oldest = &self.history[0];
            return (oldest.0 - t_ns <= self.stale_ns).then(|| (oldest.1.to_rotation_matrix().into_inner(), oldest.2));
        }
        let (a, b) = (&self.history[k - 1], &self.history[k]);
        let w = (t_ns - a.0) as f64 / (b.0 - a.0) as f64;
        Some((a.1.slerp(&b.1, w).to_rotation_matrix().into_inner(), a.2 + (b.2 - a.2) * w))
    }

    /// `ToolToTracker` → `ToolToReference` at `t_ns`, the tool's tracker mapped to the reference's
    /// tracker by `to_ref_tracker` first (identity for a tool of the same tracker).
    pub(crate) fn map(&self, t_ns: i64, to_ref_tracker: &Mat4, m: &Mat4) -> Option<Mat4> {
        let (r, t) = self.at(t_ns)?;
        let (ri, ti) = (r.transpose(), -(r.transpose() * t));
        let (rt, tt) = (rotation_of(to_ref_tracker), translation_of(to_ref_tracker));
        let (rm, tm) = (rotation_of(m), translation_of(m));
        Some(mat4(&(ri * rt * rm), &(ri * (rt * tm + tt) + ti)))
    }

    /// How long the newest pose is held for a point at `t_ns` (0 when two poses bracket it), s.
    pub(crate) fn hold_s(&self, t_ns: i64) -> f64 {
        self.history.back().map_or(0.0, |n| (t_ns - n.0).max(0) as f64 * 1e-9)
    }

    /// The covariance the reference's own error adds to a point `p` in Reference, its newest pose
    /// held `hold_s` for it.
    pub(crate) fn covariance(&self, p: &Vector3<f64>, hold_s: f64) -> Matrix<3, 3> {
        let mut c = lever_covariance(p, self.orientation_var) + Matrix3::identity() * self.noise_var;
        let n = self.history.len();
        if hold_s > 0.0 && n >= 2 {
            let (a, b) = (&self.history[n - 2], &self.history[n - 1]);
            let dt = (b.0 - a.0) as f64 * 1e-9;
            if dt > 0.0 {
                // In Reference axes (the newest pose's): the marker's velocity and turn rate.
                let r_b = b.1.to_rotation_matrix();
                let v = r_b.inverse() * (b.2 - a.2) / dt;
                let w = (a.1.inverse() * b.1).scaled_axis() / dt;
                let e = (v + w.cross(p)) * hold_s;
                c += Matrix3::identity() * (e.norm_squared() / 3.0);
            }
        }
        c
    }

    pub(crate) fn status(&self, now_ns: Option<i64>, on_lost: ReferenceLost) -> ReferenceStatus {
        let state = match (self.last_arrival_ns, now_ns) {
            (None, _) => "never_seen",
            (Some(a), Some(now)) if now - a > self.stale_ns => "lost",
            _ => "ok",
        };
        ReferenceStatus { state, lost_events: self.lost_events, invalid: self.invalid, on_lost }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{SensorKind, IDENTITY};

    fn pose(angle_z: f64, t: [f64; 3]) -> Mat4 {
        let r = Rotation3::from_axis_angle(&Vector3::z_axis(), angle_z);
        let mut m = IDENTITY;
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = r[(i, j)];
            }
            m[i][3] = t[i];
        }
        m
    }

    #[test]
    fn a_point_fixed_to_the_patient_stays_put_while_the_reference_moves() {
        let s = SensorConfig::new("ref", "ReferenceToOpticalTracker", SensorKind::Reference);
        let mut r = TrackedReference::new(0, &s);
        // The patient (reference) turns and shifts; a tool held still relative to it moves with it.
        let tool_in_ref = pose(0.3, [10.0, -20.0, 50.0]);
        for k in 0..5 {
            let t = k * 50_000_000;
            r.on_pose(t, t, &pose(0.1 * k as f64, [5.0 * k as f64, 0.0, -1000.0]));
        }
        let mul = |a: &Mat4, b: &Mat4| -> Mat4 { std::array::from_fn(|i| std::array::from_fn(|j| (0..4).map(|k| a[i][k] * b[k][j]).sum())) };
        for (t, k) in [(100_000_000_i64, 2.0), (125_000_000, 2.5), (230_000_000, 4.0)] {
            let ref_now = pose(0.1 * k, [5.0 * k, 0.0, -1000.0]);
            let tool_in_tracker = mul(&ref_now, &tool_in_ref);
            let back = r.map(t, &IDENTITY, &tool_in_tracker).expect("covered");
            for i in 0..3 {
                for j in 0..4 {
                    assert!((back[i][j] - tool_in_ref[i][j]).abs() < 1e-9, "t {t}: {back:?}");
                }
            }
        }
        // A held pose carries how far the patient may have moved: the marker went 5 mm per 50 ms,
        // so 50 ms after its newest pose a point is ~5 mm off (|e|²/3 per axis, plus the turn);
        // bracketed, nothing is added.
        let p = Vector3::new(10.0, -20.0, 50.0);
        let base = r.covariance(&p, 0.0).trace();
        assert!((r.covariance(&p, r.hold_s(150_000_000)).trace() - base).abs() < 1e-12, "bracketed: no hold");
        let held = r.covariance(&p, r.hold_s(250_000_000)).trace() - base;
        assert!(held > 25.0 && held < 60.0, "held 50 ms: {held} mm² (≥ the 5 mm move)");
        // Older than the stale timeout after the newest pose: refused, not extrapolated.
        assert!(r.map(200_000_000 + s.stale_timeout_ns() + 1, &IDENTITY, &IDENTITY).is_none());
    }
}
