//! Consistency statistics: NEES, and χ² quantiles for the ANEES / NIS bands
//! (Bar-Shalom, Li & Kirubarajan 2001, §5.4).

use crate::{Matrix, Vector};

/// NEES ε = x̃' P⁻¹ x̃ (unnormalised: its mean is n). `None` if P is not positive definite.
pub fn nees<const N: usize>(err: &Vector<N>, p: &Matrix<N, N>) -> Option<f64> {
    let c = nalgebra::Cholesky::new(*p)?;
    let y = c.l().solve_lower_triangular(err)?;
    Some(y.norm_squared())
}

/// Regularised lower incomplete gamma P(a, x) (Numerical Recipes §6.2: series below a + 1,
/// continued fraction above).
pub fn gamma_p(a: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    let ln_pre = a * x.ln() - x - ln_gamma(a);
    if x < a + 1.0 {
        let (mut sum, mut term, mut ap) = (1.0 / a, 1.0 / a, a);
        for _ in 0..10_000 {
            ap += 1.0;
            term *= x / ap;
            sum += term;
            if term.abs() < sum.abs() * 1e-16 {
                break;
            }
        }
        (sum.ln() + ln_pre).exp()
    } else {
        // Lentz's method for the continued fraction of Q(a, x).
        let tiny = 1e-300;
        let mut b = x + 1.0 - a;
        let mut c = 1.0 / tiny;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..10_000 {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < tiny {
                d = tiny;
            }
            c = b + an / c;
            if c.abs() < tiny {
                c = tiny;
            }
            d = 1.0 / d;
            let delta = d * c;
            h *= delta;
            if (delta - 1.0).abs() < 1e-16 {
                break;
            }
        }
        1.0 - (ln_pre.exp() * h)
    }
}

/// ln Γ(x), Lanczos approximation (g = 7, n = 9), |error| < 1e-14 for x > 0.
pub fn ln_gamma(x: f64) -> f64 {
    const G: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = G[0];
    let t = x + 7.5;
    for (i, g) in G.iter().enumerate().skip(1) {
        a += g / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// χ²(k) cumulative distribution.
pub fn chi2_cdf(x: f64, k: f64) -> f64 {
    gamma_p(0.5 * k, 0.5 * x)
}

/// χ²(k) quantile: the x with chi2_cdf(x, k) = p, by bisection on a bracket (to 1e-12 relative).
pub fn chi2_quantile(p: f64, k: f64) -> f64 {
    assert!(p > 0.0 && p < 1.0 && k > 0.0, "chi2_quantile needs 0 < p < 1 and k > 0");
    let (mut lo, mut hi) = (0.0, k.max(1.0));
    while chi2_cdf(hi, k) < p {
        hi *= 2.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if chi2_cdf(mid, k) < p {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo < 1e-12 * hi {
            break;
        }
    }
    0.5 * (lo + hi)
}

/// Two-sided band for the average of `runs` independent χ²(`dof`) values (ANEES over M runs:
/// M·ε̄ ~ χ²(M n)), at confidence `conf` (e.g. 0.95).
pub fn average_chi2_band(runs: usize, dof: usize, conf: f64) -> (f64, f64) {
    let k = (runs * dof) as f64;
    let a = 0.5 * (1.0 - conf);
    (chi2_quantile(a, k) / runs as f64, chi2_quantile(1.0 - a, k) / runs as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bands_match_the_published_table() {
        // fusion-math.md §5 (computed there with scipy).
        for (m, n, lo, hi) in [(50, 2, 1.484, 2.591), (100, 2, 1.627, 2.411), (50, 3, 2.360, 3.716), (100, 3, 2.539, 3.499), (100, 6, 5.340, 6.698)] {
            let (a, b) = average_chi2_band(m, n, 0.95);
            assert!((a - lo).abs() < 6e-4 && (b - hi).abs() < 6e-4, "M={m} n={n}: [{a}, {b}]");
        }
    }

    #[test]
    fn single_run_gates() {
        for (k, g) in [(1.0, 6.635), (2.0, 9.210), (3.0, 11.345), (6.0, 16.812)] {
            assert!((chi2_quantile(0.99, k) - g).abs() < 1e-3);
        }
    }

    #[test]
    fn nees_of_unit_error() {
        let p = Matrix::<2, 2>::new(4.0, 0.0, 0.0, 1.0);
        assert!((nees(&Vector::<2>::new(2.0, 1.0), &p).unwrap() - 2.0).abs() < 1e-15);
    }
}
