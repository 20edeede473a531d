//! Rigid transforms `AToB` (map points from frame A to frame B, as PLUS and Slicer name them)
//! and their 4×4 row-major form.

use nalgebra::{Matrix3, Rotation3, Unit, Vector3};

/// A 4×4 homogeneous matrix, row-major: `m[row][col]`, as written in recordings.
pub type Mat4 = [[f64; 4]; 4];

/// Rigid transform `p_B = r · p_A + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub r: Matrix3<f64>,
    pub t: Vector3<f64>,
}

impl Pose {
    pub fn identity() -> Pose {
        Pose { r: Matrix3::identity(), t: Vector3::zeros() }
    }

    pub fn new(r: Matrix3<f64>, t: Vector3<f64>) -> Pose {
        Pose { r, t }
    }

    pub fn translation(t: Vector3<f64>) -> Pose {
        Pose { r: Matrix3::identity(), t }
    }

    /// `self ∘ inner`: if self is BToC and inner is AToB, the result is AToC.
    pub fn compose(&self, inner: &Pose) -> Pose {
        Pose { r: self.r * inner.r, t: self.r * inner.t + self.t }
    }

    pub fn inverse(&self) -> Pose {
        let rt = self.r.transpose();
        Pose { r: rt, t: -(rt * self.t) }
    }

    pub fn apply(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.r * p + self.t
    }

    pub fn to_mat4(&self) -> Mat4 {
        let mut m = [[0.0; 4]; 4];
        for (i, row) in m.iter_mut().enumerate().take(3) {
            for (j, v) in row.iter_mut().enumerate().take(3) {
                *v = self.r[(i, j)];
            }
            row[3] = self.t[i];
        }
        m[3][3] = 1.0;
        m
    }

    pub fn from_mat4(m: &Mat4) -> Pose {
        let r = Matrix3::from_fn(|i, j| m[i][j]);
        Pose { r, t: Vector3::new(m[0][3], m[1][3], m[2][3]) }
    }

    /// Translation in mm and rotation as fixed-axis angles in degrees, applied x, then y, then z
    /// (`R = Rz · Ry · Rx`), the convention of the scenario file.
    pub fn from_translation_euler_deg(t: [f64; 3], rot_deg: [f64; 3]) -> Pose {
        Pose { r: euler_xyz_deg(rot_deg), t: Vector3::from(t) }
    }
}

/// `Rz(c) · Ry(b) · Rx(a)` for angles `[a, b, c]` in degrees.
pub fn euler_xyz_deg(rot_deg: [f64; 3]) -> Matrix3<f64> {
    let [a, b, c] = rot_deg.map(f64::to_radians);
    rot_z(c) * rot_y(b) * rot_x(a)
}

/// Rotation about x by `a` radians.
pub fn rot_x(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

/// Rotation about y by `a` radians.
pub fn rot_y(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}

/// Rotation about z by `a` radians.
pub fn rot_z(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// Rotation by the vector `w` (axis · angle in radians); small `w` are the noise of a pose.
pub fn rotation_vector(w: &Vector3<f64>) -> Matrix3<f64> {
    *Rotation3::new(*w).matrix()
}

/// Rotation about a unit axis by `angle` radians.
pub fn axis_angle(axis: &Vector3<f64>, angle: f64) -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Unit::new_normalize(*axis), angle).matrix()
}

/// The smallest rotation taking +z onto the unit vector `dir`: how a 5-DoF coil, whose roll is
/// unobservable, is reported (roll fixed by this convention).
pub fn z_onto(dir: &Vector3<f64>) -> Matrix3<f64> {
    let z = Vector3::z();
    let d = dir.normalize();
    let axis = z.cross(&d);
    let s = axis.norm();
    let c = z.dot(&d);
    if s < 1e-12 {
        return if c > 0.0 { Matrix3::identity() } else { axis_angle(&Vector3::x(), std::f64::consts::PI) };
    }
    axis_angle(&(axis / s), s.atan2(c))
}

pub fn v3(a: [f64; 3]) -> Vector3<f64> {
    Vector3::from(a)
}

pub fn arr3(v: &Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compose_inverse_and_mat4_round_trip() {
        let a = Pose::from_translation_euler_deg([10.0, -20.0, 30.0], [10.0, 20.0, 30.0]);
        let i = a.compose(&a.inverse());
        assert!((i.r - Matrix3::identity()).norm() < 1e-12 && i.t.norm() < 1e-12);
        assert_eq!(Pose::from_mat4(&a.to_mat4()), a);
        let m = a.to_mat4();
        assert_eq!(m[0][3], 10.0);
        assert_eq!(m[3], [0.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn elementary_rotations_agree_with_axis_angle() {
        for a in [-2.0, 0.3, 1.0] {
            assert!((rot_x(a) - axis_angle(&Vector3::x(), a)).norm() < 1e-12);
            assert!((rot_y(a) - axis_angle(&Vector3::y(), a)).norm() < 1e-12);
            assert!((rot_z(a) - axis_angle(&Vector3::z(), a)).norm() < 1e-12);
        }
    }

    #[test]
    fn z_onto_maps_z_to_dir() {
        for d in [Vector3::new(1.0, 2.0, 3.0), Vector3::new(0.0, 0.0, -1.0), Vector3::z()] {
            let r = z_onto(&d);
            assert!((r * Vector3::z() - d.normalize()).norm() < 1e-12);
        }
    }
}
