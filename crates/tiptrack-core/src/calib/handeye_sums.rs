//! The normal equations of the 6-DoF hand-eye solvers (handeye.rs) as sums over poses or motions.
//!
//! Every sum is linear in its data terms, and the right-hand sides are linear in R_X once the data
//! is fixed (vec(P R Q) = (Q' ⊗ P) vec R), so one pose can be taken out and put back without
//! touching the others: handeye_cov.rs perturbs one pose at a time through the same equations.

use super::register::procrustes_rotation;
use super::{nearest_rotation, rigid, rigid_inverse, rotation_log, rotation_of, translation_of};
use nalgebra::{Matrix3, Matrix4, Matrix6, SMatrix, SVector, Vector3, Vector6};

fn vec9(r: &Matrix3<f64>) -> SVector<f64, 9> {
    SVector::from_column_slice(r.as_slice())
}

/// The relative motion from pose i to pose j, (A_ij, B_ij) = (A_j A_i⁻¹, B_j B_i⁻¹).
pub(crate) fn motion(
    (ai, bi): (&Matrix4<f64>, &Matrix4<f64>),
    (aj, bj): (&Matrix4<f64>, &Matrix4<f64>),
) -> (Matrix4<f64>, Matrix4<f64>) {
    (aj * rigid_inverse(ai), bj * rigid_inverse(bi))
}

/// AX = XB (Park & Martin) summed over motions.
#[derive(Debug, Clone, Default)]
pub(crate) struct MotionSums {
    /// Σ log R_Bij (log R_Aij)': R_X is its Procrustes rotation.
    h: Matrix3<f64>,
    /// Σ M'M with M = R_Aij − I.
    mtm: Matrix3<f64>,
    /// Σ t_Bij' ⊗ M', so that Σ M' R_X t_Bij = mt_b · vec R_X.
    mt_b: SMatrix<f64, 3, 9>,
    /// Σ M' t_Aij.
    mt_a: Vector3<f64>,
}

impl MotionSums {
    pub(crate) fn add(&mut self, (aij, bij): &(Matrix4<f64>, Matrix4<f64>), w: f64) {
        let m = rotation_of(aij) - Matrix3::identity();
        self.h += rotation_log(&rotation_of(bij)) * rotation_log(&rotation_of(aij)).transpose() * w;
        self.mtm += m.transpose() * m * w;
        self.mt_b += translation_of(bij).transpose().kronecker(&m.transpose()) * w;
        self.mt_a += m.transpose() * translation_of(aij) * w;
    }

    /// log R_Aij = R_X log R_Bij as Procrustes (reflection-safe form of Park–Martin's
    /// (M'M)^(−½)M'), then (R_Aij − I) t_X = R_X t_Bij − t_Aij; `None` if the latter is singular.
    pub(crate) fn solve(&self) -> Option<Matrix4<f64>> {
        let (r_x, _, _) = procrustes_rotation(&self.h);
        let t_x = self.mtm.cholesky()?.solve(&(self.mt_b * vec9(&r_x) - self.mt_a));
        Some(rigid(&r_x, &t_x))
    }
}

/// Y given X for AX = XB: the chordal mean of R_Ai' R_X R_Bi and the mean of t(A_i⁻¹ X B_i), as
/// sums linear in X (vec(P R Q) = (Q' ⊗ P) vec R).
#[derive(Debug, Clone, Default)]
pub(crate) struct MeanYSums {
    /// Σ R_Bi' ⊗ R_Ai'.
    rot: SMatrix<f64, 9, 9>,
    /// Σ t_Bi' ⊗ R_Ai'.
    t_b: SMatrix<f64, 3, 9>,
    /// Σ R_Ai'.
    t_x: Matrix3<f64>,
    /// Σ R_Ai' t_Ai.
    t_a: Vector3<f64>,
    n: f64,
}

impl MeanYSums {
    pub(crate) fn add(&mut self, ai: &Matrix4<f64>, bi: &Matrix4<f64>, w: f64) {
        let ra_t = rotation_of(ai).transpose();
        self.rot += rotation_of(bi).transpose().kronecker(&ra_t) * w;
        self.t_b += translation_of(bi).transpose().kronecker(&ra_t) * w;
        self.t_x += ra_t * w;
        self.t_a += ra_t * translation_of(ai) * w;
        self.n += w;
    }

    pub(crate) fn solve(&self, x: &Matrix4<f64>) -> Matrix4<f64> {
        let vr = vec9(&rotation_of(x));
        let r_y = nearest_rotation(&Matrix3::from_column_slice((self.rot * vr).as_slice()));
        let t_y = (self.t_b * vr + self.t_x * translation_of(x) - self.t_a) / self.n;
        rigid(&r_y, &t_y)
    }
}

/// AX = YB sums over poses (Shah): K = Σ R_Bi ⊗ R_Ai and the normal equations of
/// [R_Ai −I][t_Y; t_X] = R_X t_Bi − t_Ai, linear in R_X as for [`MotionSums`].
#[derive(Debug, Clone, Default)]
pub(crate) struct PoseSums {
    k: SMatrix<f64, 9, 9>,
    /// Σ C_i'C_i with C_i = [R_Ai −I].
    ctc: Matrix6<f64>,
    /// Σ t_Bi' ⊗ C_i'.
    ct_b: SMatrix<f64, 6, 9>,
    /// Σ C_i' t_Ai.
    ct_a: Vector6<f64>,
}

impl PoseSums {
    pub(crate) fn add(&mut self, ai: &Matrix4<f64>, bi: &Matrix4<f64>, w: f64) {
        let mut c = SMatrix::<f64, 3, 6>::zeros();
        c.fixed_view_mut::<3, 3>(0, 0).copy_from(&rotation_of(ai));
        c.fixed_view_mut::<3, 3>(0, 3).copy_from(&-Matrix3::identity());
        self.k += rotation_of(bi).kronecker(&rotation_of(ai)) * w;
        self.ctc += c.transpose() * c * w;
        self.ct_b += translation_of(bi).transpose().kronecker(&c.transpose()) * w;
        self.ct_a += c.transpose() * translation_of(ai) * w;
    }

    /// vec(R_X) = (R_Bi ⊗ R_Ai) vec(R_Y) for every i, so vec(R_X), vec(R_Y) are the top singular
    /// pair of K, each projected onto SO(3); then the translations by least squares.
    pub(crate) fn solve(&self) -> Option<(Matrix4<f64>, Matrix4<f64>)> {
        let svd = self.k.svd(true, true);
        let top = svd.singular_values.imax();
        let u = svd.u?.column(top).into_owned();
        let v = svd.v_t?.row(top).transpose();
        // Column-major vec⁻¹; (u, v) is defined up to a common sign, fixed by det R_Y > 0.
        let mut m_x = Matrix3::from_column_slice(u.as_slice());
        let mut m_y = Matrix3::from_column_slice(v.as_slice());
        if m_y.determinant() < 0.0 {
            m_x = -m_x;
            m_y = -m_y;
        }
        let (r_x, r_y) = (nearest_rotation(&m_x), nearest_rotation(&m_y));
        let t = self.ctc.cholesky()?.solve(&(self.ct_b * vec9(&r_x) - self.ct_a));
        let (t_y, t_x) = (t.fixed_rows::<3>(0).into_owned(), t.fixed_rows::<3>(3).into_owned());
        Some((rigid(&r_x, &t_x), rigid(&r_y, &t_y)))
    }
}
