//! A smooth random vector field over a tracker's whole volume: a sum of plane waves
//! e(p) = Σ_k a_k sin(w_k·p + φ_k) with wavelengths of 0.4–1.5 m. It is the optical tracker's
//! volumetric systematic error (Table A: 0.12–0.25 mm RMS, spatially smooth; Wiles 2004):
//! continuous everywhere, with no cube to leave, and different at each marker of a body, so the
//! fitted body pose gets an orientation error as well.

use nalgebra::Vector3;

use crate::rng::Rng;

#[derive(Debug, Clone)]
pub struct SmoothField {
    /// (wave vector rad/mm, phase, vector amplitude mm)
    waves: Vec<(Vector3<f64>, f64, Vector3<f64>)>,
}

impl SmoothField {
    pub fn zero() -> SmoothField {
        SmoothField { waves: Vec::new() }
    }

    /// Eight random waves, scaled so that the RMS over `points` is `rms`.
    pub fn random(rng: &mut Rng, points: &[Vector3<f64>], rms: f64) -> SmoothField {
        let waves = (0..8)
            .map(|_| {
                let wavelength = rng.log_range(400.0, 1500.0);
                let k = rng.normal3(1.0).normalize() * (std::f64::consts::TAU / wavelength);
                (k, rng.range(0.0, std::f64::consts::TAU), rng.normal3(1.0))
            })
            .collect();
        let mut field = SmoothField { waves };
        let now = (points.iter().map(|p| field.at(p).norm_squared()).sum::<f64>() / points.len().max(1) as f64).sqrt();
        let scale = if now > 0.0 { rms / now } else { 0.0 };
        for (_, _, a) in &mut field.waves {
            *a *= scale;
        }
        field
    }

    pub fn at(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.waves.iter().map(|(k, phase, a)| a * (k.dot(p) + phase).sin()).sum()
    }
}
