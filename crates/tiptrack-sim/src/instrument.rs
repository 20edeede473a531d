//! Geometry of the instrument (patent FIG. 2): where the marker body, the three EM coils and the
//! tip are, given the pose of the rigid shaft and the deflection of the flexible segment.
//!
//! `Shaft` frame: origin at the handle end of the rigid shaft, z along the shaft towards the
//! tip, x and y across it. The marker body (`Stylus`) is rigidly fixed to the handle. EM0 and
//! EM1 lie on the shaft axis with their coil axis along z. The flexible segment is a
//! constant-curvature arc: at total bend θ in the plane at angle φ about the shaft axis, the
//! point at arc length σ from the end of the rigid shaft is
//!     z = sin(κσ)/κ,   lateral (towards b = (cos φ, sin φ, 0)) = (1 − cos κσ)/κ,   κ = θ/L_flex,
//! and its tangent frame is the shaft frame turned by κσ about n = z × b. At θ = 0 this is the
//! straight extension (0, 0, σ).

use nalgebra::Vector3;

use crate::frame::{axis_angle, Pose};
use crate::scenario::Instrument;

/// Fixed dimensions of the instrument, mm.
#[derive(Debug, Clone)]
pub struct Geometry {
    pub rigid_length_mm: f64,
    pub flexible_length_mm: f64,
    pub em0_mm: f64,
    pub em1_mm: f64,
    /// Arc length of EM2 from the end of the rigid shaft.
    pub em2_arc_mm: f64,
    /// StylusToShaft: the marker body on the handle.
    pub stylus_to_shaft: Pose,
}

/// Every frame of the instrument at one instant, in Reference.
#[derive(Debug, Clone, Copy)]
pub struct InstrumentFrames {
    pub shaft: Pose,
    pub stylus: Pose,
    pub em0: Pose,
    pub em1: Pose,
    pub em2: Pose,
    pub tip: Pose,
}

impl Geometry {
    pub fn new(cfg: &Instrument) -> Geometry {
        Geometry {
            rigid_length_mm: cfg.rigid_length_mm,
            flexible_length_mm: cfg.flexible_length_mm,
            em0_mm: cfg.em0_mm,
            em1_mm: cfg.em1_mm,
            em2_arc_mm: cfg.flexible_length_mm - cfg.em2_from_tip_mm,
            stylus_to_shaft: Pose::translation(Vector3::from(cfg.marker_offset_mm)),
        }
    }

    /// Pose of the point at arc length `sigma` along the flexible segment, relative to the end of
    /// the rigid shaft (axes of the shaft frame), for total bend `theta` (rad) in plane `phi` (rad).
    pub fn arc_pose(&self, sigma: f64, theta: f64, phi: f64) -> Pose {
        let kappa = theta / self.flexible_length_mm;
        let bend = kappa * sigma;
        if bend.abs() < 1e-12 {
            return Pose::translation(Vector3::new(0.0, 0.0, sigma));
        }
        let b = Vector3::new(phi.cos(), phi.sin(), 0.0);
        let n = Vector3::new(-phi.sin(), phi.cos(), 0.0); // z × b
        let p = Vector3::new(0.0, 0.0, bend.sin() / kappa) + b * ((1.0 - bend.cos()) / kappa);
        Pose::new(axis_angle(&n, bend), p)
    }

    /// ∂/∂θ of the tip position of `arc_pose(L, θ, φ)`: with z = L sinθ/θ and
    /// lateral = L(1 − cosθ)/θ,  ∂z/∂θ = L(θ cosθ − sinθ)/θ²,  ∂lat/∂θ = L(θ sinθ − 1 + cosθ)/θ²
    /// (series near θ = 0: −Lθ/3 and L/2 − Lθ²/8).
    pub fn arc_tip_d_theta(&self, theta: f64, phi: f64) -> Vector3<f64> {
        let l = self.flexible_length_mm;
        let (dz, dlat) = if theta.abs() < 1e-4 {
            (-l * theta / 3.0, l * (0.5 - theta * theta / 8.0))
        } else {
            let (s, c) = theta.sin_cos();
            (l * (theta * c - s) / (theta * theta), l * (theta * s - 1.0 + c) / (theta * theta))
        };
        Vector3::new(0.0, 0.0, dz) + bending_direction(phi) * dlat
    }

    /// Rigid-shaft end in the shaft frame.
    pub fn rigid_end(&self) -> Pose {
        Pose::translation(Vector3::new(0.0, 0.0, self.rigid_length_mm))
    }

    fn on_shaft(s: f64) -> Pose {
        Pose::translation(Vector3::new(0.0, 0.0, s))
    }

    /// All frames, given ShaftToReference and the deflection.
    pub fn frames(&self, shaft: &Pose, theta: f64, phi: f64) -> InstrumentFrames {
        let end = shaft.compose(&self.rigid_end());
        InstrumentFrames {
            shaft: *shaft,
            stylus: shaft.compose(&self.stylus_to_shaft),
            em0: shaft.compose(&Self::on_shaft(self.em0_mm)),
            em1: shaft.compose(&Self::on_shaft(self.em1_mm)),
            em2: end.compose(&self.arc_pose(self.em2_arc_mm, theta, phi)),
            tip: end.compose(&self.arc_pose(self.flexible_length_mm, theta, phi)),
        }
    }

    /// Fixed calibrations an estimator is given: each frame relative to the marker body with the
    /// tip straight (`EM2ToStylus` and `TipToStylus` hold only while the tip is undeflected).
    pub fn calibrations(&self) -> Vec<(&'static str, Pose)> {
        let shaft_to_stylus = self.stylus_to_shaft.inverse();
        let f = self.frames(&Pose::identity(), 0.0, 0.0);
        vec![
            ("ShaftToStylus", shaft_to_stylus),
            ("EM0ToStylus", shaft_to_stylus.compose(&f.em0)),
            ("EM1ToStylus", shaft_to_stylus.compose(&f.em1)),
            ("RigidEndToStylus", shaft_to_stylus.compose(&self.rigid_end())),
            ("EM2ToStylus", shaft_to_stylus.compose(&f.em2)),
            ("TipToStylus", shaft_to_stylus.compose(&f.tip)),
        ]
    }
}

/// Lateral direction of the bending plane in the shaft frame.
pub fn bending_direction(phi: f64) -> Vector3<f64> {
    Vector3::new(phi.cos(), phi.sin(), 0.0)
}

/// Tip tangent (unit) in Reference.
pub fn tangent(pose: &Pose) -> Vector3<f64> {
    pose.r * Vector3::z()
}


#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::Pose;

    fn geometry() -> Geometry {
        Geometry::new(&Instrument::default())
    }

    #[test]
    fn undeflected_tip_is_the_straight_extension() {
        let g = geometry();
        let shaft = Pose::from_translation_euler_deg([10.0, 20.0, -1500.0], [20.0, -30.0, 45.0]);
        let f = g.frames(&shaft, 0.0, 1.234);
        let straight = shaft.apply(&Vector3::new(0.0, 0.0, 330.0 + 30.0));
        assert!((f.tip.t - straight).norm() < 1e-9);
        // A vanishing bend converges to the same point (the arc formula, not the special case).
        let f = g.frames(&shaft, 1e-9, 0.7);
        assert!((f.tip.t - straight).norm() < 1e-6);
    }

    #[test]
    fn arc_geometry_at_90_degrees() {
        let g = geometry();
        let theta = std::f64::consts::FRAC_PI_2;
        let phi = 0.3;
        let p = g.arc_pose(30.0, theta, phi);
        let r = 30.0 / theta;
        // Quarter circle: forward r, sideways r, tangent along b.
        assert!((p.t - (Vector3::new(0.0, 0.0, r) + bending_direction(phi) * r)).norm() < 1e-9);
        assert!((p.r * Vector3::z() - bending_direction(phi)).norm() < 1e-9);
        // The chord is shorter than the arc, and the arc length is preserved: |p| = 2r sin(θ/2).
        assert!((p.t.norm() - 2.0 * r * (theta / 2.0).sin()).abs() < 1e-9);
    }

    #[test]
    fn coils_sit_on_the_shaft() {
        let g = geometry();
        let f = g.frames(&Pose::identity(), 0.5, 0.0);
        assert_eq!(f.em0.t, Vector3::new(0.0, 0.0, 120.0));
        assert_eq!(f.em1.t, Vector3::new(0.0, 0.0, 330.0));
        assert!((f.em2.t - f.tip.t).norm() < 1e-12);
    }
}

/// RMS distance of the markers of `marker_layout(r)` from their centroid (the tool definition's
/// figure for the orientation noise).
pub fn marker_rms_radius(r: f64) -> f64 {
    let m = marker_layout(r);
    let c: Vector3<f64> = m.iter().sum::<Vector3<f64>>() / 4.0;
    (m.iter().map(|q| (q - c).norm_squared()).sum::<f64>() / 4.0).sqrt()
}

/// Four coplanar markers of a body of radius r, in the body frame (an irregular layout, as
/// marker bodies must be for the tracker to tell them apart).
pub fn marker_layout(r: f64) -> [Vector3<f64>; 4] {
    [Vector3::new(r, 0.0, 0.0), Vector3::new(-0.3 * r, 0.95 * r, 0.0), Vector3::new(-0.8 * r, -0.6 * r, 0.0), Vector3::new(0.25 * r, -0.97 * r, 0.0)]
}
