//! Consistency statistics: NEES, and χ² quantiles for the ANEES / NIS bands
//! (Bar-Shalom, Li & Kirubarajan 2001, §5.4), and a batch-means test of the time-averaged ANEES
//! that respects the errors' correlation in time (`batch_nees_test`).
//!
//! Why another test. Over M runs, ε̄_k = (1/M) Σ_m ε_k^m has M·ε̄_k ~ χ²(M n) at each time k, and
//! the usual check puts the time average of ε̄_k into that M-run band. But the time average of K
//! values has a spread between that of one ε̄_k (the errors perfectly correlated in time) and
//! that of K independent ones, so the M-run band is too wide by up to √K_eff (K_eff = K/τ, τ the
//! integrated autocorrelation time of ε̄): it accepts a covariance off by 15 % over a long run.
//! Taking all M·K values as independent (the χ²(M K n) band) is too narrow by √τ: it rejects a
//! consistent filter whose errors are correlated. The batch-means test estimates τ from ε̄'s
//! autocorrelation (Sokal's automatic window), cuts ε̄ into 10 ≤ B ≤ 20 blocks of ≥ 5τ samples
//! where the series is long enough (else `short_blocks`), whose
//! means are nearly independent and nearly Gaussian, and compares their mean with n by a
//! Student-t test on B − 1 degrees of freedom: no χ² assumption on ε̄ and no independence in time.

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

/// Regularised incomplete beta I_x(a, b) (Numerical Recipes §6.4: continued fraction by Lentz).
pub fn beta_inc(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let ln_front = ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln();
    // The continued fraction converges fast for x < (a + 1)/(a + b + 2); use the symmetry otherwise.
    if x > (a + 1.0) / (a + b + 2.0) {
        return 1.0 - beta_inc(b, a, 1.0 - x);
    }
    let tiny = 1e-300;
    let (qab, qap, qam) = (a + b, a + 1.0, a - 1.0);
    let mut c = 1.0;
    let mut d = 1.0 - qab * x / qap;
    if d.abs() < tiny {
        d = tiny;
    }
    d = 1.0 / d;
    let mut h = d;
    for m in 1..10_000 {
        let m = m as f64;
        let m2 = 2.0 * m;
        let aa = m * (b - m) * x / ((qam + m2) * (a + m2));
        d = 1.0 + aa * d;
        d = if d.abs() < tiny { tiny } else { d };
        c = 1.0 + aa / c;
        c = if c.abs() < tiny { tiny } else { c };
        d = 1.0 / d;
        h *= d * c;
        let aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2));
        d = 1.0 + aa * d;
        d = if d.abs() < tiny { tiny } else { d };
        c = 1.0 + aa / c;
        c = if c.abs() < tiny { tiny } else { c };
        d = 1.0 / d;
        let del = d * c;
        h *= del;
        if (del - 1.0).abs() < 1e-16 {
            break;
        }
    }
    ln_front.exp() * h / a
}

/// Student-t cumulative distribution with `nu` degrees of freedom.
pub fn student_t_cdf(t: f64, nu: f64) -> f64 {
    let tail = 0.5 * beta_inc(0.5 * nu, 0.5, nu / (nu + t * t));
    if t >= 0.0 {
        1.0 - tail
    } else {
        tail
    }
}

/// Student-t quantile (the t with student_t_cdf(t, nu) = p), by bisection (to 1e-12 relative).
pub fn student_t_quantile(p: f64, nu: f64) -> f64 {
    assert!(p > 0.0 && p < 1.0 && nu > 0.0, "student_t_quantile needs 0 < p < 1 and nu > 0");
    if p < 0.5 {
        return -student_t_quantile(1.0 - p, nu);
    }
    let (mut lo, mut hi) = (0.0, 1.0);
    while student_t_cdf(hi, nu) < p {
        hi *= 2.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if student_t_cdf(mid, nu) < p {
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

/// Integrated autocorrelation time τ = 1 + 2 Σ_{ℓ=1}^{W} ρ_ℓ of a series, with Sokal's automatic
/// window (the smallest W ≥ 5 τ(W), at most half the series). 1 for an uncorrelated series; the
/// series' mean has variance τ σ² / K. `None` for fewer than 4 values or a constant series.
pub fn integrated_autocorrelation_time(series: &[f64]) -> Option<f64> {
    let k = series.len();
    if k < 4 {
        return None;
    }
    let mean = series.iter().sum::<f64>() / k as f64;
    let d: Vec<f64> = series.iter().map(|v| v - mean).collect();
    let c0 = d.iter().map(|v| v * v).sum::<f64>() / k as f64;
    if !(c0 > 0.0) || !c0.is_finite() {
        return None;
    }
    let mut tau = 1.0;
    for lag in 1..=k / 2 {
        let c = d[..k - lag].iter().zip(&d[lag..]).map(|(a, b)| a * b).sum::<f64>() / k as f64;
        tau += 2.0 * c / c0;
        if lag as f64 >= 5.0 * tau {
            break;
        }
    }
    Some(tau.max(1.0))
}

/// Blocks of at least this many correlation times.
pub const BATCH_CORRELATION_TIMES: f64 = 5.0;
/// At least this many blocks (fewer: shorter blocks, `BatchNees::short_blocks`).
pub const MIN_BATCHES: usize = 10;
/// At most this many blocks: an estimated τ from one series is noisy (its spread is ~±40 % for
/// 100 τ samples), and more, shorter blocks would follow an underestimate; 20 blocks of a series
/// of ≥ 100 τ are still ≥ 5 τ long.
pub const MAX_BATCHES: usize = 20;

/// The batch-means consistency test of a NEES series (module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchNees {
    /// The mean of the batch means (the time-averaged ANEES over the blocks used).
    pub mean: f64,
    /// Its two-sided band at the confidence asked for, around `dof`.
    pub band: (f64, f64),
    /// Two-sided p-value of mean = dof.
    pub p_value: f64,
    /// `mean` lies inside `band`, and the band is narrower than ±dof (a wider one decides nothing).
    pub consistent: bool,
    pub batches: usize,
    pub batch_len: usize,
    /// Estimated integrated autocorrelation time of the series (samples).
    pub corr_time: f64,
    /// The series was too short for `MIN_BATCHES` blocks of `BATCH_CORRELATION_TIMES` τ: the
    /// blocks are shorter and the test may reject a consistent estimator more often than it should.
    pub short_blocks: bool,
}

/// Batch-means test that the mean of `nees` (in time order: per time, the NEES averaged over
/// runs, or a single run's NEES) is `dof`, at confidence `conf` (e.g. 0.95). Non-finite values
/// are left out. `None` if fewer than 2·`MIN_BATCHES` finite values remain (or all are equal).
pub fn batch_nees_test(nees: &[f64], dof: usize, conf: f64) -> Option<BatchNees> {
    let v: Vec<f64> = nees.iter().copied().filter(|x| x.is_finite()).collect();
    let k = v.len();
    if k < 2 * MIN_BATCHES {
        return None;
    }
    let tau = integrated_autocorrelation_time(&v)?;
    let want = (BATCH_CORRELATION_TIMES * tau).ceil() as usize;
    let batches = (k / want.max(1)).clamp(MIN_BATCHES, MAX_BATCHES);
    let batch_len = k / batches;
    // The leading remainder is left out (the start-up end of the series is the likelier outlier).
    let used = &v[k - batches * batch_len..];
    let means: Vec<f64> = used.chunks_exact(batch_len).map(|c| c.iter().sum::<f64>() / batch_len as f64).collect();
    let b = batches as f64;
    let mean = means.iter().sum::<f64>() / b;
    let var = means.iter().map(|m| (m - mean) * (m - mean)).sum::<f64>() / (b - 1.0);
    if !(var > 0.0) {
        return None;
    }
    let se = (var / b).sqrt();
    let nu = b - 1.0;
    let h = student_t_quantile(0.5 * (1.0 + conf), nu) * se;
    let n = dof as f64;
    let t = (mean - n) / se;
    let p_value = 2.0 * (1.0 - student_t_cdf(t.abs(), nu));
    Some(BatchNees {
        mean,
        band: ((n - h).max(0.0), n + h),
        p_value,
        // A band wider than dof itself cannot tell a consistent estimator from one twice as
        // confident as it should be (batch means that vary wildly: an estimator consistent in some
        // stretches and far off in others): the test has decided nothing, which is not a pass.
        consistent: (mean - n).abs() <= h && h < n,
        batches,
        batch_len,
        corr_time: tau,
        short_blocks: batch_len < want,
    })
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

    #[test]
    fn student_t_matches_tables() {
        // t_{0.975}(ν) for ν = 1, 5, 19, 30 (standard tables).
        for (nu, q) in [(1.0, 12.706), (5.0, 2.571), (19.0, 2.093), (30.0, 2.042)] {
            assert!((student_t_quantile(0.975, nu) - q).abs() < 1e-3, "ν = {nu}");
        }
        assert!((student_t_cdf(0.0, 7.0) - 0.5).abs() < 1e-15);
        assert!((beta_inc(2.0, 3.0, 0.4) - 0.5248).abs() < 1e-12);
    }

    /// SplitMix64 with Box–Muller normals (seeded, the same on every platform).
    struct Rng(u64, Option<f64>);
    impl Rng {
        fn uniform(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
        }
        fn normal(&mut self) -> f64 {
            if let Some(s) = self.1.take() {
                return s;
            }
            let (u1, u2) = (1.0 - self.uniform(), self.uniform());
            let (r, a) = ((-2.0 * u1.ln()).sqrt(), 2.0 * std::f64::consts::PI * u2);
            self.1 = Some(r * a.sin());
            r * a.cos()
        }
    }

    const RUNS: usize = 10;
    const TIMES: usize = 2000;
    const PHI: f64 = 0.95;
    const SEEDS: u64 = 200;

    /// One Monte Carlo experiment: `RUNS` runs of an AR(1) error x_k = φ x_{k−1} + √(1−φ²) w_k,
    /// w ~ N(0, P) with P = L L' known (stationary covariance P), scored with the reported
    /// covariance `scale`·P. Returns the per-time NEES averaged over runs.
    fn experiment(seed: u64, scale: f64) -> Vec<f64> {
        let l = Matrix::<3, 3>::new(2.0, 0.0, 0.0, 0.6, 1.0, 0.0, -0.4, 0.3, 0.5);
        let p = l * l.transpose();
        let reported = p * scale;
        let mut rng = Rng(seed, None);
        let mut acc = vec![0.0; TIMES];
        for _ in 0..RUNS {
            let mut x = l * Vector::<3>::from_fn(|_, _| rng.normal());
            for a in acc.iter_mut() {
                *a += nees(&x, &reported).unwrap() / RUNS as f64;
                let w = l * Vector::<3>::from_fn(|_, _| rng.normal());
                x = x * PHI + w * (1.0 - PHI * PHI).sqrt();
            }
        }
        acc
    }

    /// Counts, over `SEEDS` fixed seeds, how often each test rejects:
    /// (batch means, the M-run band on the time average, the χ²(M K n) "all independent" band).
    fn rejections(scale: f64, seed0: u64) -> (u64, u64, u64) {
        let (lo_m, hi_m) = average_chi2_band(RUNS, 3, 0.95);
        let (lo_all, hi_all) = average_chi2_band(RUNS * TIMES, 3, 0.95);
        let (mut batch, mut plain, mut iid, mut tau) = (0, 0, 0, 0.0);
        for s in 0..SEEDS {
            let e = experiment(seed0 + s, scale);
            let t = batch_nees_test(&e, 3, 0.95).unwrap();
            assert!(t.batches >= MIN_BATCHES && t.batches <= MAX_BATCHES && t.batch_len >= 100, "{t:?}");
            tau += t.corr_time / SEEDS as f64;
            let mean = e.iter().sum::<f64>() / e.len() as f64;
            batch += u64::from(!t.consistent);
            plain += u64::from(!(lo_m..=hi_m).contains(&mean));
            iid += u64::from(!(lo_all..=hi_all).contains(&mean));
        }
        // AR(1) with φ: the NEES (sums of squares) correlate as φ^{2ℓ}, τ = (1 + φ²)/(1 − φ²)
        // = 19.5; one estimate from 2000 samples has a spread of ~±8, their mean over the seeds
        // is within a few per cent (less the truncation of the window).
        eprintln!("mean estimated τ {tau:.2} (exact 19.5)");
        assert!((tau - 19.5).abs() < 2.0, "mean estimated τ = {tau}");
        (batch, plain, iid)
    }

    /// The 99.9 % two-sided band of a Binomial(n, p) count, from its CDF.
    fn binomial_band(n: u64, p: f64) -> (u64, u64) {
        let pmf = |k: u64| (ln_gamma(n as f64 + 1.0) - ln_gamma(k as f64 + 1.0) - ln_gamma((n - k) as f64 + 1.0) + k as f64 * p.ln() + (n - k) as f64 * (1.0 - p).ln()).exp();
        let (mut cdf, mut lo, mut hi) = (0.0, None, n);
        for k in 0..=n {
            cdf += pmf(k);
            if lo.is_none() && cdf >= 0.0005 {
                lo = Some(k);
            }
            if cdf >= 0.9995 {
                hi = k;
                break;
            }
        }
        (lo.unwrap_or(0), hi)
    }

    #[test]
    fn batch_means_hold_the_nominal_rate_where_the_plain_bands_do_not() {
        // Consistent: the batch test rejects at its nominal 5 % (binomial band over the seeds);
        // the M-run band never rejects (lenient); the all-independent band rejects most.
        let (batch, plain, iid) = rejections(1.0, 50_000);
        let (lo, hi) = binomial_band(SEEDS, 0.05);
        eprintln!("consistent: batch {batch}, M-run band {plain}, χ²(MKn) band {iid} of {SEEDS} rejected (nominal band [{lo}, {hi}])");
        assert!((lo..=hi).contains(&batch), "batch means rejected {batch} of {SEEDS}, outside [{lo}, {hi}]");
        assert_eq!(plain, 0);
        assert!(iid > SEEDS / 2, "the all-independent band should wrongly reject most: {iid}");

        // Covariance reported 0.85× too small: the M-run band still accepts every experiment
        // (ANEES ≈ 3.5 inside [1.68, 4.70]); the batch test rejects.
        let (batch, plain, _) = rejections(0.85, 60_000);
        eprintln!("P × 0.85: batch {batch}, M-run band {plain} of {SEEDS} rejected");
        assert!(batch >= SEEDS * 95 / 100, "batch means rejected only {batch} of {SEEDS}");
        assert_eq!(plain, 0, "the M-run band was expected to accept these (lenient)");

        // Covariance ×0.5 (NEES doubled): both reject every one.
        let (batch, plain, _) = rejections(0.5, 70_000);
        assert_eq!((batch, plain), (SEEDS, SEEDS));
    }

    #[test]
    fn autocorrelation_time_of_white_and_ar1_series() {
        let mut rng = Rng(7, None);
        let white: Vec<f64> = (0..20_000).map(|_| rng.normal()).collect();
        let t = integrated_autocorrelation_time(&white).unwrap();
        assert!((t - 1.0).abs() < 0.1, "white τ = {t}");
        let mut x = 0.0;
        let ar: Vec<f64> = (0..50_000).map(|_| { x = 0.9 * x + rng.normal(); x }).collect();
        let t = integrated_autocorrelation_time(&ar).unwrap();
        assert!((t - 19.0).abs() < 3.0, "AR(0.9) τ = {t}, expected (1 + φ)/(1 − φ) = 19");
        assert!(batch_nees_test(&[3.0; 100], 3, 0.95).is_none());
        assert!(batch_nees_test(&[1.0, 2.0], 3, 0.95).is_none());
    }
}
