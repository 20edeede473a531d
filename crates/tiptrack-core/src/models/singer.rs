//! Singer model: acceleration is a first-order Gauss–Markov process (Singer, IEEE TAES 6(4) 1970).

use super::MotionModel;
use crate::time::seconds;
use crate::{Matrix, Nanos};

/// Singer model with maneuver rate `alpha` (1/s) and acceleration standard deviation `sigma_m` (mm/s²).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Singer {
    pub alpha: f64,
    pub sigma_m: f64,
}

impl Singer {
    pub fn new(alpha: f64, sigma_m: f64) -> Self {
        Self { alpha, sigma_m }
    }

    /// Per-axis F (3×3).
    fn f_axis(&self, t: f64) -> [[f64; 3]; 3] {
        let a = self.alpha;
        let e = (-a * t).exp();
        // (αT − 1 + e^{−αT})/α² and (1 − e^{−αT})/α, in forms that stay accurate for tiny αT.
        let em1 = -(-a * t).exp_m1(); // 1 − e^{−αT}
        let x = a * t;
        let f13 = if x < 1e-3 {
            t * t * (0.5 - x / 6.0 + x * x / 24.0)
        } else {
            (x - em1) / (a * a)
        };
        let f23 = em1 / a;
        [[1.0, t, f13], [0.0, 1.0, f23], [0.0, 0.0, e]]
    }

    /// Per-axis Q (3×3): exact integral ∫₀ᵀ Φ(s) G q Gᵀ Φ(s)ᵀ ds, q = 2ασ², by Gauss–Legendre
    /// quadrature of the (smooth, analytic) integrand. Exact composition follows from exactness of
    /// the integral; 8 nodes on [0, T] integrate it to rounding for αT ≲ 2, and the interval is
    /// split for longer ones.
    fn q_axis(&self, t: f64) -> [[f64; 3]; 3] {
        let qc = 2.0 * self.alpha * self.sigma_m * self.sigma_m;
        let pieces = ((self.alpha * t) / 0.5).ceil().max(1.0) as usize;
        let h = t / pieces as f64;
        let mut out = [[0.0; 3]; 3];
        for k in 0..pieces {
            let s0 = k as f64 * h;
            for (node, w) in GL8 {
                let s = s0 + 0.5 * h * (node + 1.0);
                // Column of Φ(s) for the acceleration input: [f13, f23, e^{−αs}].
                let f = self.f_axis(s);
                let g = [f[0][2], f[1][2], f[2][2]];
                for i in 0..3 {
                    for j in 0..3 {
                        out[i][j] += 0.5 * h * w * qc * g[i] * g[j];
                    }
                }
            }
        }
        out
    }
}

/// 8-point Gauss–Legendre nodes and weights on [−1, 1].
const GL8: [(f64, f64); 8] = [
    (-0.960_289_856_497_536_2, 0.101_228_536_290_376_26),
    (-0.796_666_477_413_626_7, 0.222_381_034_453_374_47),
    (-0.525_532_409_916_329_0, 0.313_706_645_877_887_3),
    (-0.183_434_642_495_649_8, 0.362_683_783_378_362_0),
    (0.183_434_642_495_649_8, 0.362_683_783_378_362_0),
    (0.525_532_409_916_329_0, 0.313_706_645_877_887_3),
    (0.796_666_477_413_626_7, 0.222_381_034_453_374_47),
    (0.960_289_856_497_536_2, 0.101_228_536_290_376_26),
];

impl MotionModel<9> for Singer {
    fn transition(&self, dt_ns: Nanos) -> Matrix<9, 9> {
        super::kron_i3::<3, 9>(&self.f_axis(seconds(dt_ns)))
    }

    fn process_noise(&self, dt_ns: Nanos) -> Matrix<9, 9> {
        super::kron_i3::<3, 9>(&self.q_axis(seconds(dt_ns)))
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{composition_error, transition_composes};
    use super::*;

    /// Singer's closed-form q11…q33 (q = 2ασ²), valid where αT is not tiny.
    fn closed_form(alpha: f64, sigma: f64, t: f64) -> [[f64; 3]; 3] {
        let a = alpha;
        let (e1, e2) = ((-a * t).exp(), (-2.0 * a * t).exp());
        let q = 2.0 * a * sigma * sigma;
        let q11 = (1.0 - e2 + 2.0 * a * t + 2.0 * (a * t).powi(3) / 3.0 - 2.0 * (a * t).powi(2) - 4.0 * a * t * e1)
            / (2.0 * a.powi(5));
        let q12 = (e2 + 1.0 - 2.0 * e1 + 2.0 * a * t * e1 - 2.0 * a * t + (a * t).powi(2)) / (2.0 * a.powi(4));
        let q13 = (1.0 - e2 - 2.0 * a * t * e1) / (2.0 * a.powi(3));
        let q22 = (4.0 * e1 - 3.0 - e2 + 2.0 * a * t) / (2.0 * a.powi(3));
        let q23 = (e2 + 1.0 - 2.0 * e1) / (2.0 * a * a);
        let q33 = (1.0 - e2) / (2.0 * a);
        [[q * q11, q * q12, q * q13], [q * q12, q * q22, q * q23], [q * q13, q * q23, q * q33]]
    }

    #[test]
    fn quadrature_matches_singer_closed_form() {
        for (alpha, t) in [(1.0, 0.5), (0.2, 2.0), (5.0, 1.0), (10.0, 3.0)] {
            let m = Singer::new(alpha, 300.0);
            let got = m.q_axis(t);
            let want = closed_form(alpha, 300.0, t);
            for i in 0..3 {
                for j in 0..3 {
                    let rel = (got[i][j] - want[i][j]).abs() / want[i][i].abs().max(want[j][j].abs());
                    assert!(rel < 1e-9, "alpha={alpha} t={t} ({i},{j}) got {} want {}", got[i][j], want[i][j]);
                }
            }
        }
    }

    #[test]
    fn q_composes_over_split_intervals() {
        let m = Singer::new(2.0, 500.0);
        for (a, b) in [(16_666_667, 25_000_000), (1, 3), (0, 10_000_000), (2_000_000_000, 1_500_000_000)] {
            assert!(composition_error(&m, a, b) < 1e-10, "a={a} b={b}: {}", composition_error(&m, a, b));
            assert!(transition_composes(&m, a, b) < 1e-12);
        }
    }
}
