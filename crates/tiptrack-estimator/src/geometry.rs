//! A sensor's sample → the tip in Reference, with its covariance.
//!
//! A pose `ToolToTracker` gives the tip p = R_ref (R_tool o + t_tool) + t_ref (o the tip offset
//! in the tool frame, `TrackerToReference` = (R_ref, t_ref)); its covariance is σ_n² I plus the
//! covariance of δθ × u for an orientation error δθ ~ N(0, σ_θ² I) on the lever arm
//! u = R o: σ_θ²(|u|² I − u u').

use nalgebra::{Matrix3, Vector3};
use tiptrack_core::Matrix;

/// 4×4 homogeneous matrix, row-major (`m[row][col]`), mm.
pub type Mat4 = [[f64; 4]; 4];

pub const IDENTITY: Mat4 = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];

#[derive(Debug, Clone)]
pub(crate) struct Geometry {
    tip_offset: Vector3<f64>,
    to_reference_r: Matrix3<f64>,
    to_reference_t: Vector3<f64>,
    /// The noise without the uncorrected-distortion allowance (the online clocks carry the
    /// sensor's bias against the reference as states of their own).
    clean_var: f64,
    distortion_var: f64,
    orientation_var: f64,
    /// The white noise as first configured (the datasheet's unless set): the q bank's floor.
    first_clean_var: f64,
    first_orientation_var: f64,
}

pub(crate) fn rotation_of(m: &Mat4) -> Matrix3<f64> {
    Matrix3::from_fn(|i, j| m[i][j])
}

pub(crate) fn translation_of(m: &Mat4) -> Vector3<f64> {
    Vector3::new(m[0][3], m[1][3], m[2][3])
}

/// The 4×4 of rotation `r` and translation `t`.
pub(crate) fn mat4(r: &Matrix3<f64>, t: &Vector3<f64>) -> Mat4 {
    let mut m = IDENTITY;
    for (i, row) in m.iter_mut().enumerate().take(3) {
        for (j, v) in row.iter_mut().enumerate().take(3) {
            *v = r[(i, j)];
        }
        row[3] = t[i];
    }
    m
}

impl Geometry {
    /// A tool with its tip at `tip_offset_mm` (tool frame), `ToolTrackerToReference`, position noise
    /// σ_n per axis with the uncorrected-distortion allowance σ_d beside it, orientation noise σ_θ.
    pub(crate) fn new(tip_offset_mm: [f64; 3], to_reference: &Mat4, noise_mm: f64, distortion_sd_mm: f64, orientation_noise_deg: f64) -> Self {
        Geometry {
            tip_offset: Vector3::from(tip_offset_mm),
            to_reference_r: rotation_of(to_reference),
            to_reference_t: translation_of(to_reference),
            clean_var: noise_mm.powi(2),
            distortion_var: distortion_sd_mm.powi(2),
            orientation_var: orientation_noise_deg.to_radians().powi(2),
            first_clean_var: noise_mm.powi(2),
            first_orientation_var: orientation_noise_deg.to_radians().powi(2),
        }
    }

    /// The white noise (position σ per axis, mm; orientation σ per axis, degrees) replaced, e.g.
    /// by the sensor's jitter measured online; the distortion allowance stays.
    pub(crate) fn set_white(&mut self, noise_mm: f64, orientation_noise_deg: f64) {
        self.clean_var = noise_mm.powi(2);
        self.orientation_var = orientation_noise_deg.to_radians().powi(2);
    }

    /// The white noise of `other` (the same sensor's geometry at another point) taken.
    pub(crate) fn set_white_from(&mut self, other: &Geometry) {
        self.clean_var = other.clean_var;
        self.orientation_var = other.orientation_var;
    }

    /// σ² per axis of the position's white noise.
    pub(crate) fn clean_var(&self) -> f64 {
        self.clean_var
    }

    /// The same tool with the point of interest at `offset` (tool frame) instead of the tip.
    pub(crate) fn at(&self, offset: [f64; 3]) -> Self {
        Geometry { tip_offset: Vector3::from(offset), ..self.clone() }
    }

    /// Tip position and tool orientation in Reference from a ToolToTracker pose.
    pub(crate) fn tip(&self, matrix: &Mat4) -> (Vector3<f64>, Matrix3<f64>) {
        let r_tool = rotation_of(matrix);
        let tip = self.to_reference_r * (r_tool * self.tip_offset + translation_of(matrix)) + self.to_reference_t;
        (tip, self.to_reference_r * r_tool)
    }

    /// The tip's covariance for a tool at orientation `rotation` (in Reference).
    pub(crate) fn covariance(&self, rotation: &Matrix3<f64>) -> Matrix<3, 3> {
        let u = rotation * self.tip_offset;
        lever_covariance(&u, self.orientation_var) + Matrix3::identity() * self.noise_var()
    }

    /// The same without the distortion allowance: the sample-to-sample (white) part, what the q
    /// bank scores a sample with (an uncorrected field is a bias that moves with the tip, not
    /// noise between two samples 25 ms apart; counted as noise there it makes every motion
    /// look slower than it is).
    pub(crate) fn white_covariance(&self, rotation: &Matrix3<f64>) -> Matrix<3, 3> {
        let u = rotation * self.tip_offset;
        lever_covariance(&u, self.orientation_var) + Matrix3::identity() * self.clean_var
    }

    /// The white covariance the q bank scores a sample with: never below the configured figures'
    /// (motion_noise.rs weighs noise 10× and 100× R against motion; at a quiet tracker's measured
    /// jitter, 10× R is a fast hand's innovation, and motion read as a burst of noise made q
    /// lag it: r5-fast's occluded RMSE +15 %, docs/results.md session 21).
    pub(crate) fn bank_covariance(&self, rotation: &Matrix3<f64>) -> Matrix<3, 3> {
        let u = rotation * self.tip_offset;
        lever_covariance(&u, self.orientation_var.max(self.first_orientation_var)) + Matrix3::identity() * self.clean_var.max(self.first_clean_var)
    }

    /// An isotropic σ² that covers the tip's covariance in every orientation:
    /// σ_n² + σ_θ² |o|².
    #[cfg(test)]
    pub(crate) fn isotropic_var(&self) -> f64 {
        self.noise_var() + self.orientation_var * self.tip_offset.norm_squared()
    }

    /// The same without the distortion allowance: what the online clocks take for a stream (they
    /// estimate the sensor's bias against the reference themselves).
    pub(crate) fn clock_var(&self) -> f64 {
        self.clean_var + self.orientation_var * self.tip_offset.norm_squared()
    }

    /// σ² of the position per axis (the distortion allowance included).
    pub(crate) fn noise_var(&self) -> f64 {
        self.clean_var + self.distortion_var
    }

    pub(crate) fn orientation_var(&self) -> f64 {
        self.orientation_var
    }

    pub(crate) fn to_reference(&self) -> (Matrix3<f64>, Vector3<f64>) {
        (self.to_reference_r, self.to_reference_t)
    }
}

/// The covariance of δθ × u for δθ ~ N(0, var I).
pub(crate) fn lever_covariance(u: &Vector3<f64>, var: f64) -> Matrix3<f64> {
    (Matrix3::identity() * u.norm_squared() - u * u.transpose()) * var
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orientation_noise_acts_across_the_lever_arm() {
        let c = Geometry::new([0.0, 0.0, 100.0], &IDENTITY, 0.2, 0.0, 0.0).covariance(&Matrix3::identity());
        assert!((c - Matrix3::identity() * 0.04).abs().max() < 1e-15, "σ_n² I alone without orientation noise");
        let g = Geometry::new([0.0, 0.0, 100.0], &IDENTITY, 0.2, 0.0, 1.0);
        let across = 0.04 + (100.0 * 1f64.to_radians()).powi(2);
        let c = g.covariance(&Matrix3::identity());
        assert!((c[(0, 0)] - across).abs() < 1e-12 && (c[(1, 1)] - across).abs() < 1e-12);
        assert!((c[(2, 2)] - 0.04).abs() < 1e-12 && c[(0, 2)].abs() < 1e-12, "none along the lever: {c}");
        // The tool turned 90° about x: the lever now points along −y.
        let r = Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0);
        let c = g.covariance(&r);
        assert!((c[(1, 1)] - 0.04).abs() < 1e-12 && (c[(2, 2)] - across).abs() < 1e-12);
        assert!((g.isotropic_var() - across).abs() < 1e-12);
    }
}
