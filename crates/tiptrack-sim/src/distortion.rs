//! EM field distortion: what the EM tracker reports minus where the coil really is.
//!
//! Two parts, after Table A of the sensor notes:
//! * a static field of the room (table, C-arm, tray), tied to the field generator and so defined
//!   in `EmTracker` coordinates: by default from physics (`field.rs`: the tracker's own solve of
//!   its emitters' fields plus the distorters' secondary fields, depending on the coil's position
//!   and axis); or, as kind "polynomial", a random polynomial of degree 2–4 over a cube scaled to a
//!   given RMS (Nakamoto 2008; Kindratenko 2000), the field before issue 11;
//! * moving metal objects, each a dipole-like distorter whose effect falls off as r⁻³ outside a
//!   core radius (Hummel 2005; Bien 2014; Nixon 1998), excited by the field generator (its
//!   dipole axis points at the FG), fading in and out over seconds as it is brought in and out.
//!
//! The same polynomial type also gives the optical tracker its small smooth systematic error.

use nalgebra::Vector3;

use nalgebra::Matrix3;

use crate::field::FieldModel;
use crate::frame::rotation_vector;
use crate::motion::{min_jerk, Envelope};
use crate::rng::Rng;
use crate::scenario::MetalObject;

/// A smooth random vector field: a polynomial of degree ≤ `degree` in the coordinates relative
/// to `centre`, scaled by `extent` (so the workspace cube is [-1, 1]³), held constant along the
/// outward normal outside the cube.
#[derive(Debug, Clone)]
pub struct PolyField {
    centre: Vector3<f64>,
    extent: f64,
    degree: usize,
    /// (exponents of x, y, z; vector coefficient), i-major then j then k.
    terms: Vec<([usize; 3], Vector3<f64>)>,
}

impl PolyField {
    /// Random coefficients, rescaled so that the field's RMS over the workspace cube is `rms`.
    pub fn random(rng: &mut Rng, centre: Vector3<f64>, extent: f64, degree: u32, rms: f64) -> PolyField {
        let degree = degree as usize;
        let mut terms = Vec::new();
        for i in 0..=degree {
            for j in 0..=degree - i {
                for k in 0..=degree - i - j {
                    terms.push(([i, j, k], rng.normal3(1.0)));
                }
            }
        }
        let mut field = PolyField { centre, extent, degree, terms };
        let now = field.rms_over_workspace();
        let scale = if now > 0.0 { rms / now } else { 0.0 };
        for (_, c) in &mut field.terms {
            *c *= scale;
        }
        field
    }

    pub fn zero() -> PolyField {
        PolyField { centre: Vector3::zeros(), extent: 1.0, degree: 0, terms: Vec::new() }
    }

    /// RMS magnitude over a 7×7×7 grid of the workspace cube.
    pub fn rms_over_workspace(&self) -> f64 {
        let n = 7;
        let mut sum = 0.0;
        for a in 0..n {
            for b in 0..n {
                for c in 0..n {
                    let u = |k: usize| -1.0 + 2.0 * k as f64 / (n - 1) as f64;
                    let p = self.centre + Vector3::new(u(a), u(b), u(c)) * self.extent;
                    sum += self.at(&p).norm_squared();
                }
            }
        }
        (sum / (n * n * n) as f64).sqrt()
    }

    pub fn at(&self, p: &Vector3<f64>) -> Vector3<f64> {
        // Outside the workspace cube the polynomial would be extrapolated (EM0, 240 mm behind the
        // tip, saw ~50 mm): hold the field at its value on the cube's surface instead, so it
        // stays mm-scale everywhere, as measured rooms are (sensor-parameters.md Table A).
        let u = ((p - self.centre) / self.extent).map(|v| v.clamp(-1.0, 1.0));
        // Walk the monomials x^i y^j z^k (i + j + k ≤ degree) in the order `random` made them.
        let mut terms = self.terms.iter();
        let mut acc = Vector3::zeros();
        let mut xi = 1.0;
        for i in 0..=self.degree {
            let mut xiyj = xi;
            for j in 0..=self.degree - i {
                let mut m = xiyj;
                for _ in 0..=self.degree - i - j {
                    if let Some((_, c)) = terms.next() {
                        acc += c * m;
                    }
                    m *= u.z;
                }
                xiyj *= u.y;
            }
            xi *= u.x;
        }
        acc
    }
}

/// One metal object in the room, positions in Reference.
#[derive(Debug, Clone)]
pub struct Metal {
    presence: Envelope,
    peak_mm: f64,
    core_radius_mm: f64,
    /// (t_s, position in Reference)
    path: Vec<(f64, Vector3<f64>)>,
}

impl Metal {
    pub fn new(cfg: &MetalObject, workspace_centre: &Vector3<f64>) -> Metal {
        let fade = cfg.fade_s.min(0.5 * (cfg.disappear_s - cfg.appear_s));
        Metal {
            presence: Envelope { rise0: cfg.appear_s, rise1: cfg.appear_s + fade, fall0: cfg.disappear_s - fade, fall1: cfg.disappear_s },
            peak_mm: cfg.peak_mm,
            core_radius_mm: cfg.core_radius_mm,
            path: cfg.path.iter().map(|w| (w[0], workspace_centre + Vector3::new(w[1], w[2], w[3]))).collect(),
        }
    }

    /// Where the object is at time t: minimum-jerk between waypoints, held outside them.
    pub fn position(&self, t: f64) -> Vector3<f64> {
        let k = self.path.partition_point(|(tw, _)| *tw <= t);
        if k == 0 {
            return self.path[0].1;
        }
        if k == self.path.len() {
            return self.path[k - 1].1;
        }
        let (t0, p0) = self.path[k - 1];
        let (t1, p1) = self.path[k];
        p0 + (p1 - p0) * min_jerk((t - t0) / (t1 - t0))
    }

    /// 0 (absent) … 1 (fully present).
    pub fn presence(&self, t: f64) -> f64 {
        self.presence.at(t)
    }

    /// Displacement of a coil at `p` (Reference) with the field generator at `fg`:
    /// peak · (3(ŵ·r̂)r̂ − ŵ)/2 / (1 + (r/r₀)³), ŵ the unit vector from the object to the FG.
    /// |3(ŵ·r̂)r̂ − ŵ| lies in [1, 2], so the magnitude is between ½ and 1 of
    /// peak/(1 + (r/r₀)³): up to `peak_mm` at the object, half of it at r₀ on the dipole axis.
    pub fn displacement(&self, p: &Vector3<f64>, fg: &Vector3<f64>, t: f64) -> Vector3<f64> {
        let presence = self.presence(t);
        if presence == 0.0 {
            return Vector3::zeros();
        }
        let m = self.position(t);
        let w = (fg - m).try_normalize(1e-9).unwrap_or_else(Vector3::z);
        let d = p - m;
        let r = d.norm();
        let r_hat = if r > 1e-9 { d / r } else { w };
        let shape = (r_hat * (3.0 * w.dot(&r_hat)) - w) * 0.5;
        let falloff = 1.0 / (1.0 + (r / self.core_radius_mm).powi(3));
        shape * (presence * self.peak_mm * falloff)
    }
}

/// The static field of the room, in EmTracker coordinates.
#[derive(Debug, Clone)]
pub enum StaticField {
    /// Position error from a polynomial of position; orientation error coupled to it.
    Polynomial(PolyField),
    /// Position and axis error from the FG's fields and the distorters' (`field.rs`).
    Physics(FieldModel),
}

/// The whole distortion of the room.
#[derive(Debug, Clone)]
pub struct Distortion {
    pub static_field: StaticField,
    pub metal: Vec<Metal>,
    /// Orientation error per mm of displacement, rad/mm (polynomial field and metal objects).
    pub orientation_rad_per_mm: f64,
}

impl Distortion {
    /// Error of a coil, EmTracker axes: position shift (mm) and the rotation error that
    /// multiplies its true orientation. `p_ref` is its true position in Reference, `p_em` and
    /// `axis_em` its position and coil axis in EmTracker, `ref_to_em` the rotation Reference →
    /// EmTracker, `fg` the FG origin in Reference.
    #[allow(clippy::too_many_arguments)]
    pub fn error(&self, p_ref: &Vector3<f64>, p_em: &Vector3<f64>, axis_em: &Vector3<f64>, ref_to_em: &Matrix3<f64>, fg: &Vector3<f64>, t: f64) -> (Vector3<f64>, Matrix3<f64>) {
        let metal_ref: Vector3<f64> = self.metal.iter().map(|m| m.displacement(p_ref, fg, t)).sum();
        let metal = ref_to_em * metal_ref;
        match &self.static_field {
            StaticField::Polynomial(f) => {
                let shift = f.at(p_em) + metal;
                (shift, self.rotation_error(&shift))
            }
            StaticField::Physics(f) => {
                let (dx, w) = f.error(p_em, axis_em);
                (dx + metal, rotation_vector(&(w + metal * self.orientation_rad_per_mm)))
            }
        }
    }

    /// Is any metal object present at time t?
    pub fn metal_present(&self, t: f64) -> bool {
        self.metal.iter().any(|m| m.presence(t) > 0.0)
    }

    /// The orientation error that goes with a displacement (a phenomenological coupling:
    /// distorted fields bend the measured coil axis as well as move its position).
    pub fn rotation_error(&self, displacement: &Vector3<f64>) -> nalgebra::Matrix3<f64> {
        rotation_vector(&(displacement * self.orientation_rad_per_mm))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polynomial_evaluates_its_monomials() {
        let mut rng = Rng::stream(5, "d");
        let f = PolyField::random(&mut rng, Vector3::new(1.0, 2.0, 3.0), 10.0, 4, 1.0);
        let p = Vector3::new(7.0, -4.0, 12.0);
        let u: Vector3<f64> = (p - Vector3::new(1.0, 2.0, 3.0)) / 10.0;
        let direct = f.terms.iter().fold(Vector3::zeros(), |acc, (e, c)| acc + c * (u.x.powi(e[0] as i32) * u.y.powi(e[1] as i32) * u.z.powi(e[2] as i32)));
        assert!((f.at(&p) - direct).norm() < 1e-12 * direct.norm().max(1.0));
    }

    #[test]
    fn static_field_has_the_requested_rms() {
        let mut rng = Rng::stream(5, "d");
        let f = PolyField::random(&mut rng, Vector3::new(10.0, 20.0, 30.0), 75.0, 3, 1.5);
        assert!((f.rms_over_workspace() - 1.5).abs() < 1e-9);
    }

    #[test]
    fn metal_falls_off_as_inverse_cube() {
        let cfg = MetalObject { peak_mm: 10.0, core_radius_mm: 20.0, path: vec![[0.0, 0.0, 0.0, 0.0]], ..Default::default() };
        let m = Metal::new(&cfg, &Vector3::zeros());
        let fg = Vector3::new(0.0, 0.0, -300.0);
        let t = 10.0;
        let near = m.displacement(&Vector3::new(0.0, 0.0, -2.0), &fg, t).norm();
        assert!((9.0..=10.0).contains(&near), "{near}");
        let at = |r: f64| m.displacement(&Vector3::new(0.0, 0.0, -r), &fg, t).norm();
        // Far away: doubling the distance divides the effect by ~8.
        let ratio = at(200.0) / at(400.0);
        assert!((7.5..8.1).contains(&ratio), "{ratio}");
    }
}
