//! Tracked ultrasound: the probe poses that have arrived, and the tip an image detection implies.
//!
//! tip = TrackerToReference · ProbeToTracker(t) · ImageToProbe · (x, y, 0), the probe pose
//! interpolated to the image time (translation linearly, rotation by slerp). Its covariance:
//! the image's in-plane σ and the elevation σ (the slab) rotated into Reference, the probe
//! calibration's σ, the probe position noise, and the probe's orientation noise over the lever
//! arm from the probe's origin to the tip.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use tiptrack_core::Nanos;

use crate::config::{Mat4, SensorConfig};
use crate::datasheet;
use crate::geometry::{lever_covariance, rotation_of, translation_of, Geometry};

/// A probe pose further than this from an image time is not used for it.
const MAX_GAP_NS: Nanos = 50_000_000;
/// Probe poses kept (a few seconds at 60 Hz: any image within the reorder window finds its pose).
const KEEP: usize = 512;

#[derive(Debug, Clone, Copy)]
struct Pose {
    r: Matrix3<f64>,
    t: Vector3<f64>,
}

pub(crate) struct Probe {
    /// (reference time, ProbeToReference) in arrival order.
    poses: std::collections::VecDeque<(Nanos, Pose)>,
    geometry: Geometry,
    image_r: Matrix3<f64>,
    image_t: Vector3<f64>,
    image_var: Vector3<f64>,
    calibration_var: f64,
    /// The probe marker's position noise (an optical tool's, datasheet.rs).
    probe_var: f64,
}

impl Probe {
    pub(crate) fn new(s: &SensorConfig) -> Option<Probe> {
        let m = s.image_to_probe?;
        let in_plane = s.noise().powi(2);
        let elevation = s.elevation_sd_mm.unwrap_or(datasheet::US_ELEVATION_SD_MM).powi(2);
        Some(Probe {
            poses: Default::default(),
            geometry: s.geometry(),
            image_r: rotation_of(&m),
            image_t: translation_of(&m),
            image_var: Vector3::new(in_plane, in_plane, elevation),
            calibration_var: datasheet::US_CALIBRATION_SD_MM.powi(2),
            probe_var: datasheet::noise_mm(crate::config::SensorKind::Optical, 6).powi(2),
        })
    }

    /// A probe pose stamped `t_ns` on the reference clock.
    pub(crate) fn pose(&mut self, t_ns: Nanos, matrix: &Mat4) {
        let (rr, tr) = self.geometry.to_reference();
        let p = Pose { r: rr * rotation_of(matrix), t: rr * translation_of(matrix) + tr };
        if self.poses.back().is_some_and(|(t, _)| *t >= t_ns) {
            return; // not after the last one: a repeat or a reordering; the earlier pose stands
        }
        if self.poses.len() == KEEP {
            self.poses.pop_front();
        }
        self.poses.push_back((t_ns, p));
    }

    fn at(&self, t: Nanos) -> Option<Pose> {
        let h = &self.poses;
        let k = h.partition_point(|(ti, _)| *ti <= t);
        let before = k.checked_sub(1).map(|i| h[i]);
        let after = h.get(k).copied();
        match (before, after) {
            (Some((t0, p0)), Some((t1, p1))) if t1 - t0 <= 2 * MAX_GAP_NS => {
                let a = (t - t0) as f64 / (t1 - t0) as f64;
                let q0 = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(p0.r));
                let q1 = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(p1.r));
                Some(Pose { r: q0.slerp(&q1, a).to_rotation_matrix().into_inner(), t: p0.t + (p1.t - p0.t) * a })
            }
            (Some((t0, p0)), _) if t - t0 <= MAX_GAP_NS => Some(p0),
            (_, Some((t1, p1))) if t1 - t <= MAX_GAP_NS => Some(p1),
            _ => None,
        }
    }

    /// A detection at image (x, y) in the probe frame, through the fixed `ImageToProbe`, with its
    /// covariance (image noise and the calibration's; the probe pose's is not in it).
    pub(crate) fn in_probe(&self, xy: [f64; 2]) -> (Vector3<f64>, Matrix3<f64>) {
        let z = self.image_r * Vector3::new(xy[0], xy[1], 0.0) + self.image_t;
        let r = self.image_r * Matrix3::from_diagonal(&self.image_var) * self.image_r.transpose() + Matrix3::identity() * self.calibration_var;
        (z, 0.5 * (r + r.transpose()))
    }

    /// The latest ProbeToReference (R, t), if any.
    pub(crate) fn latest(&self) -> Option<(Nanos, Matrix3<f64>, Vector3<f64>)> {
        self.poses.back().map(|(t, p)| (*t, p.r, p.t))
    }

    /// The tip a detection at image (x, y) taken at reference time `t` implies, with its
    /// covariance; `None` without a probe pose near `t`.
    pub(crate) fn tip(&self, t: Nanos, xy: [f64; 2]) -> Option<(Vector3<f64>, Matrix3<f64>)> {
        let p = self.at(t)?;
        let a = p.r * self.image_r;
        let in_probe = self.image_r * Vector3::new(xy[0], xy[1], 0.0) + self.image_t;
        let z = p.r * in_probe + p.t;
        let r = a * Matrix3::from_diagonal(&self.image_var) * a.transpose()
            + Matrix3::identity() * (self.calibration_var + self.probe_var)
            + lever_covariance(&(p.r * in_probe), self.geometry.orientation_var());
        Some((z, 0.5 * (r + r.transpose())))
    }
}
