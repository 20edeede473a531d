//! EM distortion from physics: what the tracker reports when the room adds fields to its own.
//!
//! The field generator (FG) is a planar array of emitter coils, dipoles μ_j at e_j in EmTracker.
//! A single-axis sensor coil at x with axis n measures V_j = n·B_j(x), the dipole field
//!     B(d; μ) = (3 d (d·μ) − μ |d|²) / |d|⁵,   d = x − e_j,
//! and the tracker solves the eight V_j for the five unknowns (x, n). Metal adds secondary fields
//! S_j (Kindratenko 2000; Nixon 1998):
//! * a conducting plane (table top) acts as the image of every emitter mirrored in it, moment
//!   μ − 2(μ·ν)ν (the normal field vanishes on a perfect conductor);
//! * a compact body (C-arm, instrument tray) at m is a dipole induced by the FG's field there,
//!   moment ∝ B_j(m) (US8228028B2), softened within 50 mm so it stays finite everywhere.
//!
//! The tracker, unaware of S, reports the (x', n') that best explains V + ΔV, ΔV_j = n·S_j(x).
//! To first order (the errors are mm against a 200–500 mm range) that is the least-squares step
//!     J [δx; a; b] = ΔV,   J_j = [nᵀ ∂B_j/∂x,  u·B_j,  w·B_j],   δn = a u + b w  (u, w ⊥ n),
//! so the error depends on where the coil is, which way it points, and where the FG and the
//! distorters are; it is smooth everywhere and grows away from the FG as the primary field
//! weakens (a coil 450 mm from the FG sees 3–4× the error of one at 220 mm). Every source is first
//! scaled to unit RMS over the instrument's coils (EM0, EM1, EM2 over the session, not only the
//! tip's path), then weighted, the sum scaled to the stated RMS, and scaled down if a coil's 95th
//! percentile would pass the edge figure (`World::new`).

use nalgebra::{Matrix5, Vector3, Vector5};

/// Internal length unit (mm): fields of order 1 at the working distances.
const UNIT_MM: f64 = 100.0;
/// Softening radius² of an induced dipole (50 mm), in internal units².
const CORE2: f64 = 0.25;

/// An emitter or a secondary source: dipole moment at a position (internal units), softened.
#[derive(Debug, Clone, Copy)]
struct Dipole {
    at: Vector3<f64>,
    moment: Vector3<f64>,
    core2: f64,
}

impl Dipole {
    /// B at x: (3 d (d·μ) − μ (|d|² + c²)) / (|d|² + c²)^{5/2}.
    fn field(&self, x: &Vector3<f64>) -> Vector3<f64> {
        let d = x - self.at;
        let r2 = d.norm_squared() + self.core2;
        let inv5 = 1.0 / (r2 * r2 * r2.sqrt());
        (d * (3.0 * d.dot(&self.moment)) - self.moment * r2) * inv5
    }

    /// B at x and nᵀ ∂B/∂x of an unsoftened dipole, sharing d and r (see `gradient_along`).
    fn field_and_gradient(&self, x: &Vector3<f64>, n: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
        let d = x - self.at;
        let r2 = d.norm_squared();
        let inv5 = 1.0 / (r2 * r2 * r2.sqrt());
        let (dm, nd, nm) = (d.dot(&self.moment), n.dot(&d), n.dot(&self.moment));
        let field = (d * (3.0 * dm) - self.moment * r2) * inv5;
        let gradient = (n * (3.0 * dm) + self.moment * (3.0 * nd) - d * (2.0 * nm)) * inv5 - d * (5.0 * (3.0 * nd * dm - nm * r2) * inv5 / r2);
        (field, gradient)
    }
}

/// One distorter: a secondary dipole for every emitter.
#[derive(Debug, Clone)]
pub struct Source {
    pub name: String,
    secondary: Vec<Dipole>,
}

/// A sketch of a planar FG (Aurora Planar class): eight coils on a 180 mm square, axes mixed so
/// that the five unknowns are well determined everywhere in front of it. Positions mm.
fn emitters() -> Vec<Dipole> {
    let s = std::f64::consts::FRAC_1_SQRT_2;
    let layout: [([f64; 3], [f64; 3]); 8] = [
        ([-60.0, -60.0, 0.0], [0.0, 0.0, 1.0]),
        ([60.0, -60.0, 0.0], [1.0, 0.0, 0.0]),
        ([60.0, 60.0, 0.0], [0.0, 0.0, 1.0]),
        ([-60.0, 60.0, 0.0], [0.0, 1.0, 0.0]),
        ([0.0, -90.0, 0.0], [s, 0.0, s]),
        ([90.0, 0.0, 0.0], [0.0, s, s]),
        ([0.0, 90.0, 0.0], [-s, 0.0, s]),
        ([-90.0, 0.0, 0.0], [0.0, -s, s]),
    ];
    layout.iter().map(|(p, m)| Dipole { at: Vector3::from(*p) / UNIT_MM, moment: Vector3::from(*m), core2: 0.0 }).collect()
}

/// The FG, the room's distorters and their weights (set by `scale_to`).
#[derive(Debug, Clone)]
pub struct FieldModel {
    emitters: Vec<Dipole>,
    pub sources: Vec<Source>,
    pub weights: Vec<f64>,
    /// Per emitter, every source's secondary dipole with its weight folded into the moment.
    weighted: Vec<Vec<Dipole>>,
}

impl FieldModel {
    pub fn new() -> FieldModel {
        FieldModel { emitters: emitters(), sources: Vec::new(), weights: Vec::new(), weighted: Vec::new() }
    }

    /// A conducting plane through `point` (EmTracker mm) with normal along `point` (the FG side).
    pub fn add_plane(&mut self, name: &str, point: &Vector3<f64>) {
        let nu = point.normalize();
        let p = point / UNIT_MM;
        let secondary = self
            .emitters
            .iter()
            .map(|e| Dipole { at: e.at - nu * (2.0 * (e.at - p).dot(&nu)), moment: e.moment - nu * (2.0 * e.moment.dot(&nu)), core2: 0.0 })
            .collect();
        self.sources.push(Source { name: name.into(), secondary });
        self.weights.push(1.0);
        self.fold();
    }

    /// Fold the weights into the secondary dipoles (what `error` evaluates).
    fn fold(&mut self) {
        self.weighted = (0..self.emitters.len())
            .map(|j| {
                self.sources
                    .iter()
                    .zip(&self.weights)
                    .filter(|(_, &w)| w != 0.0)
                    .map(|(s, &w)| Dipole { moment: s.secondary[j].moment * w, ..s.secondary[j] })
                    .collect()
            })
            .collect();
    }

    /// A compact body at `at` (EmTracker mm): the dipole each emitter induces in it.
    pub fn add_dipole(&mut self, name: &str, at: &Vector3<f64>) {
        let m = at / UNIT_MM;
        let secondary = self.emitters.iter().map(|e| Dipole { at: m, moment: e.field(&m), core2: CORE2 }).collect();
        self.sources.push(Source { name: name.into(), secondary });
        self.weights.push(1.0);
        self.fold();
    }

    /// Position error (mm) and axis-rotation vector (rad) of a coil at `x_mm` with unit axis `n`,
    /// EmTracker axes, with the sources weighted by `weights`.
    pub fn error_weighted(&self, x_mm: &Vector3<f64>, n: &Vector3<f64>, weights: &[f64]) -> (Vector3<f64>, Vector3<f64>) {
        self.solve(x_mm, n, |j, x| self.sources.iter().zip(weights).filter(|(_, &wt)| wt != 0.0).map(|(s, &wt)| wt * n.dot(&s.secondary[j].field(x))).sum())
    }

    /// The least-squares step for the measurement perturbation `dv(j, x)` of emitter j.
    fn solve(&self, x_mm: &Vector3<f64>, n: &Vector3<f64>, dv: impl Fn(usize, &Vector3<f64>) -> f64) -> (Vector3<f64>, Vector3<f64>) {
        if self.sources.is_empty() {
            return (Vector3::zeros(), Vector3::zeros());
        }
        let x = x_mm / UNIT_MM;
        // u, w: an orthonormal pair across the coil axis.
        let helper = if n.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
        let u = (helper - n * helper.dot(n)).normalize();
        let w = n.cross(&u);
        let mut a = Matrix5::zeros();
        let mut b = Vector5::zeros();
        for (j, e) in self.emitters.iter().enumerate() {
            let (field, g) = e.field_and_gradient(&x, n);
            let row = Vector5::new(g.x, g.y, g.z, u.dot(&field), w.dot(&field));
            a += row * row.transpose();
            b += row * dv(j, &x);
        }
        let Some(chol) = a.cholesky() else { return (Vector3::zeros(), Vector3::zeros()) };
        let step = chol.solve(&b);
        let dn = u * step[3] + w * step[4];
        (Vector3::new(step[0], step[1], step[2]) * UNIT_MM, n.cross(&dn))
    }

    pub fn error(&self, x_mm: &Vector3<f64>, n: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
        self.solve(x_mm, n, |j, x| self.weighted[j].iter().map(|s| n.dot(&s.field(x))).sum())
    }

    /// Multiply every weight by `factor` (the whole field scales with it).
    pub fn rescale(&mut self, factor: f64) {
        self.weights.iter_mut().for_each(|w| *w *= factor);
        self.fold();
    }

    /// Weights so that each source alone has unit RMS over `coils` (position mm, axis), times
    /// its relative `share`, and the sum has RMS `rms_mm`.
    pub fn scale_to(&mut self, coils: &[(Vector3<f64>, Vector3<f64>)], shares: &[f64], rms_mm: f64) {
        let rms = |model: &FieldModel, weights: &[f64]| {
            let sum: f64 = coils.iter().map(|(x, n)| model.error_weighted(x, n, weights).0.norm_squared()).sum();
            (sum / coils.len().max(1) as f64).sqrt()
        };
        let k = self.sources.len();
        let mut weights = vec![0.0; k];
        for s in 0..k {
            let mut one = vec![0.0; k];
            one[s] = 1.0;
            let r = rms(self, &one);
            weights[s] = if r > 0.0 { shares[s] / r } else { 0.0 };
        }
        let total = rms(self, &weights);
        let scale = if total > 0.0 { rms_mm / total } else { 0.0 };
        self.weights = weights.iter().map(|w| w * scale).collect();
        self.fold();
    }
}

impl Default for FieldModel {
    fn default() -> Self {
        FieldModel::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gradient_matches_differences() {
        let d = Dipole { at: Vector3::new(0.1, -0.2, 0.0), moment: Vector3::new(0.3, 0.5, 0.8), core2: 0.0 };
        let x = Vector3::new(-0.8, 0.5, -1.9);
        let n = Vector3::new(0.2, 0.3, 0.9).normalize();
        let h = 1e-6;
        let numeric = Vector3::from_fn(|k, _| {
            let e = Vector3::from_fn(|i, _| if i == k { h } else { 0.0 });
            n.dot(&(d.field(&(x + e)) - d.field(&(x - e)))) / (2.0 * h)
        });
        let (field, analytic) = d.field_and_gradient(&x, &n);
        assert!((numeric - analytic).norm() < 1e-6 * numeric.norm(), "{numeric} vs {analytic}");
        assert_eq!(field, d.field(&x));
    }

    #[test]
    fn image_cancels_the_normal_field_on_the_plane() {
        let mut f = FieldModel::new();
        f.add_plane("table", &Vector3::new(0.0, 0.0, 40.0));
        let q = Vector3::new(0.3, -0.7, 0.4);
        for (e, s) in f.emitters.iter().zip(&f.sources[0].secondary) {
            assert!((e.field(&q).z + s.field(&q).z).abs() < 1e-9);
        }
    }

    #[test]
    fn the_error_depends_on_the_coil_axis_and_is_linear_in_the_weights() {
        let mut f = FieldModel::new();
        f.add_plane("table", &Vector3::new(0.0, 0.0, 40.0));
        f.add_dipole("c-arm", &Vector3::new(300.0, 100.0, -250.0));
        let x = Vector3::new(-80.0, 50.0, -200.0);
        let (a, _) = f.error(&x, &Vector3::z());
        let (b, _) = f.error(&x, &Vector3::x());
        assert!((a - b).norm() > 0.05 * a.norm(), "{a} vs {b}");
        let doubled = f.error_weighted(&x, &Vector3::z(), &[2.0, 2.0]).0;
        assert!((doubled - a * 2.0).norm() < 1e-12 * a.norm().max(1.0));
    }
}
