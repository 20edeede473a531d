//! EM distortion blocks on synthetic data generated here: a smooth distortion field + noise + an
//! optical track. Fixed seeds, χ² bands (fusion-math.md §5), no timing.

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use tiptrack_core::em_distortion::map::{DistortionMap, MapConfig};
use tiptrack_core::em_distortion::map_kf::SpatioTemporalMap;
use tiptrack_core::em_distortion::patent::{patent_bias, EmSample, OpticalFix};
use tiptrack_core::em_distortion::{exp_so3, Pose};
use tiptrack_core::stats::{average_chi2_band, nees};
use tiptrack_core::time::seconds;
use tiptrack_core::Nanos;

fn g3(rng: &mut ChaCha8Rng, s: f64) -> Vector3<f64> {
    Vector3::from_fn(|_, _| rng.sample::<f64, _>(StandardNormal)) * s
}

/// A draw from the GP prior b ~ GP(0, σ² exp(−|x−x'|²/2ℓ²)) per axis, by random Fourier features
/// (Rahimi & Recht 2007): b(x) = σ √(2/D) Σ cos(ω_i·x + β_i), ω ~ N(0, I/ℓ²), β ~ U(0, 2π).
struct RffField {
    w: Vec<[Vector3<f64>; 3]>,
    beta: Vec<[f64; 3]>,
    sigma: f64,
}

impl RffField {
    fn new(rng: &mut ChaCha8Rng, sigma: f64, length: f64, features: usize) -> Self {
        let w = (0..features).map(|_| [g3(rng, 1.0 / length), g3(rng, 1.0 / length), g3(rng, 1.0 / length)]).collect();
        let beta = (0..features)
            .map(|_| [0, 1, 2].map(|_| rng.random_range(0.0..std::f64::consts::TAU)))
            .collect();
        RffField { w, beta, sigma }
    }
    /// A Matérn-3/2 draw, k(r) = σ²(1 + √3 r/ℓ) e^{−√3 r/ℓ}: ω ~ multivariate t with 3 dof, scale 1/ℓ
    /// (its spectral density ∝ (3/ℓ² + |ω|²)^{−(3/2 + 3/2)}).
    fn matern32(rng: &mut ChaCha8Rng, sigma: f64, length: f64, features: usize) -> Self {
        let t3 = |rng: &mut ChaCha8Rng| {
            let u: f64 = (0..3).map(|_| rng.sample::<f64, _>(StandardNormal).powi(2)).sum();
            g3(rng, 1.0) / (u / 3.0).sqrt() / length
        };
        let w = (0..features).map(|_| [t3(rng), t3(rng), t3(rng)]).collect();
        let beta = (0..features)
            .map(|_| [0, 1, 2].map(|_| rng.random_range(0.0..std::f64::consts::TAU)))
            .collect();
        RffField { w, beta, sigma }
    }
    fn at(&self, x: &Vector3<f64>) -> Vector3<f64> {
        let d = self.w.len() as f64;
        let mut b = Vector3::zeros();
        for (w, beta) in self.w.iter().zip(&self.beta) {
            for ax in 0..3 {
                b[ax] += (w[ax].dot(x) + beta[ax]).cos();
            }
        }
        b * self.sigma * (2.0 / d).sqrt()
    }
}

/// Smooth (Lissajous) coil path in a ~100 mm region of the EM volume.
fn path(t: f64, phase: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(
        50.0 * (0.31 * t + phase.x).sin(),
        40.0 * (0.23 * t + phase.y).sin(),
        -200.0 + 30.0 * (0.17 * t + phase.z).sin(),
    )
}

// ---------------------------------------------------------------------------------------------
// Patent WLS (Eq. 6–26)

struct PatentCase {
    prev: OpticalFix,
    now: OpticalFix,
    op_to_em: Pose,
    em: Vec<EmSample>,
    r_em: Matrix3<f64>,
    b: Vector3<f64>,
}

/// One optical interval: constant velocity (Eq. 10 exact), optical σ_op, EM σ_em, n EM samples
/// evenly spaced in (t_{k−1}, t_k].
fn patent_case(rng: &mut ChaCha8Rng, n: i64, s_op: f64, s_em: f64) -> PatentCase {
    let op_to_em = Pose::new(exp_so3(&g3(rng, 1.0)), g3(rng, 100.0));
    let vel = g3(rng, 50.0); // mm/s, optical frame
    let p0 = g3(rng, 50.0);
    let b = g3(rng, 2.0);
    let t_op: Nanos = 16_666_664; // divisible by 8
    let tk1: Nanos = 5_000_000_000;
    let tk = tk1 + t_op;
    let pos = |t: Nanos| p0 + vel * seconds(t - tk1);
    let r_op = Matrix3::identity() * s_op * s_op;
    let prev = OpticalFix { t: tk1, p: pos(tk1) + g3(rng, s_op), cov: r_op };
    let now = OpticalFix { t: tk, p: pos(tk) + g3(rng, s_op), cov: r_op };
    let em = (1..=n)
        .map(|i| {
            let t = tk1 + i * t_op / n;
            EmSample { t, z: op_to_em.apply(&pos(t)) + b + g3(rng, s_em) }
        })
        .collect();
    PatentCase { prev, now, op_to_em, em, r_em: Matrix3::identity() * s_em * s_em, b }
}

#[test]
fn patent_wls_equals_brute_force_least_squares() {
    for seed in 0..20 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = 1 + (seed as i64 % 12);
        let c = patent_case(&mut rng, n, 0.25, 0.4);
        // Unequal R_EM to exercise the weights: R_EM full SPD.
        let a = Matrix3::from_fn(|i, j| if i == j { 0.5 } else { 0.1 * (i + 2 * j) as f64 });
        let r_em = a * a.transpose();
        let est = patent_bias(&c.prev, &c.now, &c.op_to_em, &c.em, &r_em).unwrap();
        // Brute force: δ (Eq. 14, 20), H (Eq. 21), R = diag(R_b) (Eq. 19, 22), b̂ by the normal
        // equations of J (Eq. 25) with general dense matrices.
        let nn = n as usize;
        let cc = c.op_to_em.r;
        let t_op = seconds(c.now.t - c.prev.t);
        let v = cc * (c.now.p - c.prev.p) / t_op;
        let z_oem = cc * c.now.p + c.op_to_em.t;
        let mut delta = DVector::zeros(3 * nn);
        let mut h = DMatrix::zeros(3 * nn, 3);
        let mut r = DMatrix::zeros(3 * nn, 3 * nn);
        let r_b = r_em + cc * c.now.cov * cc.transpose();
        for (i, s) in c.em.iter().enumerate() {
            let d = s.z + v * seconds(c.now.t - s.t) - z_oem;
            delta.fixed_rows_mut::<3>(3 * i).copy_from(&d);
            h.fixed_view_mut::<3, 3>(3 * i, 0).copy_from(&Matrix3::identity());
            r.fixed_view_mut::<3, 3>(3 * i, 3 * i).copy_from(&r_b);
        }
        let ri = r.clone().try_inverse().unwrap();
        let normal = h.transpose() * &ri * &h;
        let cov = normal.clone().try_inverse().unwrap();
        let b = &cov * h.transpose() * &ri * &delta;
        for k in 0..3 {
            assert!((b[k] - est.b[k]).abs() < 1e-9, "seed {seed}: {b} vs {}", est.b);
            for l in 0..3 {
                assert!((cov[(k, l)] - est.cov_eq26[(k, l)]).abs() < 1e-12);
            }
        }
        // Corrected covariance against the dense sandwich W Σ W', Σ = G Λ G' from the noise map
        // δ_i = v_EM,i − (1 − α_i) C v_OP,k − α_i C v_OP,k−1 (Eq. 9, 13, 16).
        let m = 3 * nn + 6;
        let mut g = DMatrix::zeros(3 * nn, m);
        let mut lam = DMatrix::zeros(m, m);
        for (i, s) in c.em.iter().enumerate() {
            let alpha = seconds(c.now.t - s.t) / t_op;
            g.fixed_view_mut::<3, 3>(3 * i, 3 * i).copy_from(&Matrix3::identity());
            g.fixed_view_mut::<3, 3>(3 * i, 3 * nn).copy_from(&(-(1.0 - alpha) * cc));
            g.fixed_view_mut::<3, 3>(3 * i, 3 * nn + 3).copy_from(&(-alpha * cc));
            lam.fixed_view_mut::<3, 3>(3 * i, 3 * i).copy_from(&r_em);
        }
        lam.fixed_view_mut::<3, 3>(3 * nn, 3 * nn).copy_from(&c.now.cov);
        lam.fixed_view_mut::<3, 3>(3 * nn + 3, 3 * nn + 3).copy_from(&c.prev.cov);
        let w = &cov * h.transpose() * &ri;
        let true_cov = &w * &g * lam * g.transpose() * w.transpose();
        for k in 0..3 {
            for l in 0..3 {
                assert!((true_cov[(k, l)] - est.cov_corrected[(k, l)]).abs() < 1e-12, "seed {seed}");
            }
        }
    }
}

#[test]
fn patent_corrected_covariance_is_consistent_where_eq26_is_overconfident() {
    let m = 500;
    let (lo, hi) = average_chi2_band(m, 3, 0.95);
    let (mut s26, mut sc) = (0.0, 0.0);
    for seed in 0..m {
        let mut rng = ChaCha8Rng::seed_from_u64(10_000 + seed as u64);
        // EM1 through the marker pose: the optically predicted coil has σ ≈ 0.25 mm per axis.
        let c = patent_case(&mut rng, 8, 0.25, 0.4);
        let est = patent_bias(&c.prev, &c.now, &c.op_to_em, &c.em, &c.r_em).unwrap();
        let e = est.b - c.b;
        s26 += nees(&e, &est.cov_eq26).unwrap();
        sc += nees(&e, &est.cov_corrected).unwrap();
    }
    let (a26, ac) = (s26 / m as f64, sc / m as f64);
    eprintln!("patent NEES over {m} runs: Eq. 26 {a26:.3}, corrected {ac:.3}, band [{lo:.3}, {hi:.3}]");
    assert!(ac > lo && ac < hi, "corrected ANEES {ac} not in [{lo}, {hi}]");
    assert!(a26 > hi, "Eq. 26 ANEES {a26} not above the band's top {hi}");
}

// ---------------------------------------------------------------------------------------------
// Distortion map

struct MapRun {
    nees_near: f64,
    nees_far: f64,
    err_near: f64,
    raw_near: f64,
    sd_near: f64,
    /// |b(EM2) − b(EM1)|²: the error of [0039] (EM1's bias applied to EM2), with EM1's true bias.
    em1_near: f64,
}

/// EM0 and EM1 on a rigid shaft (60 mm apart) move along a smooth path for 20 s; each optical frame
/// (60 Hz) gives both coils' bias observation (noise 0.3 mm per axis). Query: a held-out point
/// 25–35 mm beyond EM1 (where EM2 is) at a random time, and a point 300 mm away.
/// Both maps behind one face.
trait MapLike {
    fn observe(&mut self, t: Nanos, pos: &Vector3<f64>, axis: &Vector3<f64>, y: &Vector3<f64>, cov: &Matrix3<f64>) -> bool;
    fn predict(&mut self, t: Nanos, pos: &Vector3<f64>, axis: &Vector3<f64>) -> tiptrack_core::em_distortion::MapPrediction;
}

impl MapLike for DistortionMap {
    fn observe(&mut self, t: Nanos, pos: &Vector3<f64>, axis: &Vector3<f64>, y: &Vector3<f64>, cov: &Matrix3<f64>) -> bool {
        DistortionMap::observe(self, t, pos, axis, y, cov)
    }
    fn predict(&mut self, t: Nanos, pos: &Vector3<f64>, axis: &Vector3<f64>) -> tiptrack_core::em_distortion::MapPrediction {
        DistortionMap::predict(self, t, pos, axis)
    }
}

impl MapLike for SpatioTemporalMap {
    fn observe(&mut self, t: Nanos, pos: &Vector3<f64>, axis: &Vector3<f64>, y: &Vector3<f64>, cov: &Matrix3<f64>) -> bool {
        SpatioTemporalMap::observe(self, t, pos, axis, y, cov)
    }
    fn predict(&mut self, t: Nanos, pos: &Vector3<f64>, axis: &Vector3<f64>) -> tiptrack_core::em_distortion::MapPrediction {
        SpatioTemporalMap::predict(self, t, pos, axis)
    }
}

fn map_run(seed: u64, field_t: &dyn Fn(f64, &Vector3<f64>) -> Vector3<f64>, cfg: MapConfig) -> MapRun {
    map_run_with(seed, field_t, DistortionMap::new(cfg))
}

fn map_run_with<M: MapLike>(seed: u64, field_t: &dyn Fn(f64, &Vector3<f64>) -> Vector3<f64>, mut map: M) -> MapRun {
    let t_end_s = seconds(1200 * 16_666_667);
    let field = |x: &Vector3<f64>| field_t(t_end_s, x);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let phase = g3(&mut rng, 3.0);
    let s_obs = 0.3;
    let r = Matrix3::identity() * s_obs * s_obs;
    let z = Vector3::z();
    let frames = 1200;
    let t_query = rng.random_range(200..frames);
    let mut query = None;
    for k in 0..frames {
        let t: Nanos = k * 16_666_667;
        let ts = seconds(t);
        let em1 = path(ts, &phase);
        let dir = (path(ts + 0.05, &phase) - em1).normalize().cross(&Vector3::new(0.3, 0.4, 0.86)).normalize();
        let em0 = em1 - dir * 60.0;
        for p in [em0, em1] {
            let y = field_t(ts, &p) + g3(&mut rng, s_obs);
            map.observe(t, &p, &z, &y, &r);
        }
        if k == t_query {
            let off = g3(&mut rng, 1.0).normalize() * rng.random_range(25.0..35.0);
            query = Some((em1, em1 + off));
        }
    }
    let (x_em1, xq) = query.unwrap();
    let t_end = frames * 16_666_667;
    let near = map.predict(t_end, &xq, &z);
    let far_x = xq + Vector3::new(300.0, 0.0, 0.0);
    let far = map.predict(t_end, &far_x, &z);
    let e_near = near.b - field(&xq);
    MapRun {
        nees_near: nees(&e_near, &near.cov).unwrap(),
        nees_far: nees(&(far.b - field(&far_x)), &far.cov).unwrap(),
        err_near: e_near.norm_squared(),
        raw_near: field(&xq).norm_squared(),
        sd_near: near.cov.trace(),
        em1_near: (field(&x_em1) - field(&xq)).norm_squared(),
    }
}

#[test]
fn map_prediction_at_held_out_point_has_nees_in_band() {
    let m = 100;
    let (lo, hi) = average_chi2_band(m, 3, 0.95);
    // Static fields: the matched model is all static (nothing to forget).
    let cfg = MapConfig { static_fraction: 1.0, ..MapConfig::default() };
    let (mut near, mut far, mut err, mut raw, mut var, mut em1) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    let (mut kf_near, mut kf_err) = (0.0, 0.0);
    for seed in 0..m {
        let mut rng = ChaCha8Rng::seed_from_u64(20_000 + seed as u64);
        let f = RffField::new(&mut rng, cfg.prior_sigma, cfg.length, 300);
        let r = map_run(30_000 + seed as u64, &|_, x| f.at(x), cfg);
        let rk = map_run_with(30_000 + seed as u64, &|_, x| f.at(x), SpatioTemporalMap::new(cfg));
        kf_near += rk.nees_near;
        kf_err += rk.err_near;
        near += r.nees_near;
        far += r.nees_far;
        err += r.err_near;
        raw += r.raw_near;
        var += r.sd_near;
        em1 += r.em1_near;
    }
    let mf = m as f64;
    let (near, far) = (near / mf, far / mf);
    eprintln!(
        "map (GP-drawn fields, M = {m}): ANEES near {near:.3}, far {far:.3}, band [{lo:.3}, {hi:.3}]; \
         RMS error at EM2 {:.3} mm (predicted {:.3} mm) vs raw distortion {:.3} mm, [0039] EM1's true bias {:.3} mm",
        (err / mf).sqrt(),
        (var / mf).sqrt(),
        (raw / mf).sqrt(),
        (em1 / mf).sqrt()
    );
    let kf_near = kf_near / mf;
    eprintln!("spatio-temporal KF map, same runs: ANEES near {kf_near:.3}, RMS error at EM2 {:.3} mm", (kf_err / mf).sqrt());
    assert!(kf_near > lo && kf_near < hi, "KF map near ANEES {kf_near} not in [{lo}, {hi}]");
    assert!(near > lo && near < hi, "near ANEES {near} not in [{lo}, {hi}]");
    assert!(far > lo && far < hi, "far ANEES {far} not in [{lo}, {hi}]");
    assert!(err < 0.25 * raw, "map does not remove most of the distortion");
    assert!(err < em1, "map at EM2 not better than EM1's (true) bias applied to EM2");
}

/// Fields like sensor-parameters.md Table B (not drawn from the map's prior): a static quadratic
/// field (≈ 2 mm RMS over the work region) plus a local metal distorter, a softened r⁻³ bump of
/// 6 mm peak and 20 mm radius near the path. Figures printed; asserted: the map removes most of the
/// distortion at EM2 and beats [0039] (EM1's true bias applied to EM2).
#[test]
fn map_on_polynomial_plus_dipole_fields() {
    let m = 100;
    let (lo, hi) = average_chi2_band(m, 3, 0.95);
    // Static fields: the matched model is a correlation time τ far beyond the 20 s run.
    let cfg = MapConfig { static_fraction: 1.0, ..MapConfig::default() };
    let (mut near, mut err, mut raw, mut em1) = (0.0, 0.0, 0.0, 0.0);
    let (mut kf_near, mut kf_err) = (0.0, 0.0);
    for seed in 0..m {
        let mut rng = ChaCha8Rng::seed_from_u64(60_000 + seed as u64);
        let c0 = g3(&mut rng, 1.0);
        let lin = Matrix3::from_fn(|_, _| rng.sample::<f64, _>(StandardNormal)) * (1.2 / 50.0);
        let quad: Vec<Matrix3<f64>> = (0..3).map(|_| Matrix3::from_fn(|_, _| rng.sample::<f64, _>(StandardNormal)) * (0.6 / 2500.0)).collect();
        let centre = Vector3::new(0.0, 0.0, -200.0);
        let metal = centre + g3(&mut rng, 30.0);
        let moment = g3(&mut rng, 1.0).normalize() * 6.0;
        let field = move |x: &Vector3<f64>| {
            let d = x - centre;
            let q = Vector3::new(d.dot(&(quad[0] * d)), d.dot(&(quad[1] * d)), d.dot(&(quad[2] * d)));
            let r = (x - metal).norm() / 20.0;
            c0 + lin * d + q + moment / (1.0 + r * r * r)
        };
        let r = map_run(70_000 + seed as u64, &|_, x| field(x), cfg);
        let rk = map_run_with(70_000 + seed as u64, &|_, x| field(x), SpatioTemporalMap::new(cfg));
        kf_near += rk.nees_near;
        kf_err += rk.err_near;
        near += r.nees_near;
        err += r.err_near;
        raw += r.raw_near;
        em1 += r.em1_near;
    }
    let mf = m as f64;
    let near = near / mf;
    eprintln!(
        "map (quadratic + dipole fields, M = {m}): ANEES near {near:.3} (band [{lo:.3}, {hi:.3}]); RMS error at EM2 {:.3} mm \
         vs raw distortion {:.3} mm, [0039] EM1's true bias {:.3} mm",
        (err / mf).sqrt(),
        (raw / mf).sqrt(),
        (em1 / mf).sqrt()
    );
    eprintln!("spatio-temporal KF map, same runs: ANEES near {:.3}, RMS error at EM2 {:.3} mm", kf_near / mf, (kf_err / mf).sqrt());
    assert!(err < 0.25 * raw, "map does not remove most of the distortion");
    assert!(err < em1, "map at EM2 not better than EM1's (true) bias applied to EM2");
    assert!(kf_err < 0.25 * raw && kf_err < em1, "KF map: {} vs raw {raw}, [0039] {em1}", kf_err);
}

/// Metal objects that move: the field is a static draw (σ_s² = σ_p²/2) plus a dynamic draw
/// (σ_d² = σ_p²/2) replaced by a new independent draw at Poisson times of mean interval τ = 2 s
/// (its time correlation is then exactly e^{−Δt/τ}: the maps' model), and a single switch at 10 s.
/// Asserted: the spatio-temporal KF map (`map_kf`) is consistent (ANEES in band) on the Poisson
/// fields; the anchor map without forgetting is overconfident, and with forgetting much less so.
/// **Known limitation of the anchor map, recorded here:** it is not consistent under such fast
/// dynamics (ANEES 5.6): each anchor's temporal posterior is exact alone, but its GP treats the
/// anchors' errors as independent while the unknown present dynamic field they share is spatially
/// correlated; `map_kf` carries that correlation in its state covariance.
#[test]
fn map_forgets_moved_distorters() {
    let m = 100;
    let (lo, hi) = average_chi2_band(m, 3, 0.95);
    let mut res = Vec::new();
    for (poisson, static_fraction, kf) in [(true, 0.5, false), (true, 1.0, false), (false, 0.5, false), (true, 0.5, true), (false, 0.5, true)] {
        let cfg = MapConfig { tau_s: 2.0, static_fraction, ..MapConfig::default() };
        let (mut near, mut err) = (0.0, 0.0);
        for seed in 0..m {
            let mut rng = ChaCha8Rng::seed_from_u64(80_000 + seed as u64);
            let s = cfg.prior_sigma / 2f64.sqrt();
            let fixed = RffField::new(&mut rng, s, cfg.length, 300);
            // (start time, dynamic field) pieces.
            let mut pieces = vec![(f64::NEG_INFINITY, RffField::new(&mut rng, s, cfg.length, 300))];
            let mut t = 0.0;
            loop {
                t += if poisson { -cfg.tau_s * (1.0 - rng.random_range(0.0..1.0f64)).ln() } else if t == 0.0 { 10.0 } else { f64::INFINITY };
                if t > 20.0 {
                    break;
                }
                pieces.push((t, RffField::new(&mut rng, s, cfg.length, 300)));
            }
            let field = |t: f64, x: &Vector3<f64>| {
                let d = &pieces.iter().rev().find(|(t0, _)| *t0 <= t).expect("first piece starts at −∞").1;
                fixed.at(x) + d.at(x)
            };
            let r = if kf { map_run_with(90_000 + seed as u64, &field, SpatioTemporalMap::new(cfg)) } else { map_run(90_000 + seed as u64, &field, cfg) };
            near += r.nees_near;
            err += r.err_near;
        }
        res.push((near / m as f64, (err / m as f64).sqrt()));
    }
    eprintln!(
        "map with moving distorters (M = {m}, band [{lo:.3}, {hi:.3}]): Poisson switches, forgetting: ANEES {:.3} (RMS {:.3} mm); \
         no forgetting: {:.3} (RMS {:.3} mm); one switch at 10 s, forgetting: {:.3} (RMS {:.3} mm); \
         spatio-temporal KF map: Poisson {:.3} (RMS {:.3} mm), one switch {:.3} (RMS {:.3} mm)",
        res[0].0, res[0].1, res[1].0, res[1].1, res[2].0, res[2].1, res[3].0, res[3].1, res[4].0, res[4].1
    );
    assert!(res[3].0 > lo && res[3].0 < hi, "spatio-temporal KF map ANEES {} not in [{lo}, {hi}]", res[3].0);
    assert!(res[1].0 > hi, "no-forgetting map ANEES {} not above the band", res[1].0);
    assert!(res[0].0 < 0.25 * res[1].0 && res[0].1 < res[1].1, "forgetting no longer helps: {res:?}");
}

// ---------------------------------------------------------------------------------------------
// Pipeline: gate → change detection → random-walk bias, one coil moving through a GP-drawn field,
// a distorter appearing at 6 s, and (in the dirty run) a NaN, a 25 mm cable-pull jump and a sample
// outside the field generator's volume.

use tiptrack_core::em_distortion::bias_state::{BiasState, SmoothBiasState};

/// The two bias models behind one face for the pipeline (one per run: size does not matter).
#[allow(clippy::large_enum_variant)]
enum Model {
    RandomWalk(BiasState),
    Smooth(SmoothBiasState),
}

impl Model {
    fn predict(&mut self, t: Nanos, ds: f64) {
        match self {
            Model::RandomWalk(b) => b.predict_moved(t, ds, 2.0, 40.0),
            Model::Smooth(b) => {
                b.predict(t, ds);
            }
        }
    }
    fn bias(&self) -> (Vector3<f64>, Matrix3<f64>) {
        match self {
            Model::RandomWalk(b) => (b.b, b.p),
            Model::Smooth(b) => b.bias(),
        }
    }
    fn innovation(&self, z: &Vector3<f64>, r: &Matrix3<f64>, p: &Vector3<f64>, c: &Matrix3<f64>) -> (Vector3<f64>, Matrix3<f64>) {
        match self {
            Model::RandomWalk(b) => b.innovation(z, r, p, c, &Matrix3::zeros()),
            Model::Smooth(b) => b.innovation(z, r, p, c, &nalgebra::SMatrix::zeros()),
        }
    }
    fn update(&mut self, z: &Vector3<f64>, r: &Matrix3<f64>, p: &Vector3<f64>, c: &Matrix3<f64>) {
        match self {
            Model::RandomWalk(b) => {
                b.update(z, r, p, c, &Matrix3::zeros()).unwrap();
            }
            Model::Smooth(b) => {
                b.update(z, r, p, c, &nalgebra::SMatrix::zeros()).unwrap();
            }
        }
    }
    fn inflate(&mut self, f: f64) {
        match self {
            Model::RandomWalk(b) => b.inflate(f),
            Model::Smooth(b) => b.inflate(f),
        }
    }
    fn reset(&mut self) {
        match self {
            Model::RandomWalk(b) => b.reset(Vector3::zeros(), 2.0),
            Model::Smooth(b) => b.reset(),
        }
    }
}
use tiptrack_core::em_distortion::change::{ChangeConfig, ChangeDecision, ChangeDetector};
use tiptrack_core::em_distortion::outliers::{Gate, GateConfig, RejectionCounts};

struct PipelineOut {
    b: Vector3<f64>,
    p: Matrix3<f64>,
    counts: RejectionCounts,
    detected: Option<i64>,
    pre_step_alarms: u32,
    nees_pre: f64,
    nees_end: f64,
}

const STEP_FRAME: i64 = 360;
const OUTLIER_FRAMES: [i64; 3] = [100, 200, 300];

fn pipeline_run(seed: u64, dirty: bool, smooth: bool, matern: bool) -> PipelineOut {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let field = if matern { RffField::matern32(&mut rng, 2.0, 40.0, 300) } else { RffField::new(&mut rng, 2.0, 40.0, 300) };
    let phase = g3(&mut rng, 3.0);
    let step = Vector3::new(4.0, -2.0, 1.0);
    let (s_op, s_em) = (0.25, 0.4);
    let (r_op, r_em) = (Matrix3::identity() * s_op * s_op, Matrix3::identity() * s_em * s_em);
    let mut st = if smooth {
        Model::Smooth(SmoothBiasState::new(0, 2.0, 40.0, 0.01))
    } else {
        Model::RandomWalk(BiasState::new(0, Vector3::zeros(), 2.0, 0.01))
    };
    let mut gate = Gate::new(GateConfig::default());
    let mut change = ChangeDetector::new(ChangeConfig::default());
    // Path length per frame from the optical fixes over a 10-frame baseline (what a filtered optical
    // track gives); raw frame-to-frame differences would add |Δnoise| ≈ 0.6 mm to every 0.3 mm step.
    let mut fixes: std::collections::VecDeque<Vector3<f64>> = std::collections::VecDeque::new();
    let (mut detected, mut pre, mut nees_pre) = (None, 0, 0.0);
    let mut b_true = Vector3::zeros();
    for k in 0..600i64 {
        let t: Nanos = k * 16_666_667;
        let x = path(seconds(t), &phase);
        b_true = field.at(&x) + if k >= STEP_FRAME { step } else { Vector3::zeros() };
        // Draw every random number in both runs so that they see the same noise.
        let p_op = x + g3(&mut rng, s_op);
        let z_good = x + b_true + g3(&mut rng, s_em);
        fixes.push_back(p_op);
        if fixes.len() > 11 {
            fixes.pop_front();
        }
        let moved = if fixes.len() > 1 { (fixes[fixes.len() - 1] - fixes[0]).norm() / (fixes.len() - 1) as f64 } else { 0.0 };
        st.predict(t, moved);
        if k == STEP_FRAME - 1 {
            let (b, p) = st.bias();
            nees_pre = nees(&(b - b_true), &p).unwrap();
        }
        let z = if OUTLIER_FRAMES.contains(&k) {
            if !dirty {
                continue; // the clean run: the coil is silent at these frames
            }
            match k {
                100 => Vector3::new(f64::NAN, 0.0, 0.0),
                200 => z_good + Vector3::new(25.0, 0.0, 0.0),
                _ => Vector3::new(0.0, 0.0, 10.0),
            }
        } else {
            z_good
        };
        if gate.check_sample(t, &z).is_err() {
            continue;
        }
        // The optical fix is a fresh measurement, never used before: its error is independent of
        // the bias error, so the cross-covariance input is 0 (bias_state docs).
        let (nu, s) = st.innovation(&z, &r_em, &p_op, &r_op);
        let nis = nees(&nu, &s).unwrap();
        let decision = change.push(nis);
        match decision {
            ChangeDecision::Reset { .. } => st.reset(),
            ChangeDecision::Inflate { factor } => st.inflate(factor),
            _ => {}
        }
        if matches!(decision, ChangeDecision::Reset { .. } | ChangeDecision::Inflate { .. }) {
            if k < STEP_FRAME {
                pre += 1;
            } else if detected.is_none() {
                detected = Some(k - STEP_FRAME + 1);
            }
        }
        let (nu, s) = st.innovation(&z, &r_em, &p_op, &r_op);
        if gate.check_nis(&nu, &s).is_ok() {
            st.update(&z, &r_em, &p_op, &r_op);
        }
    }
    let (b, p) = st.bias();
    PipelineOut {
        b,
        p,
        counts: gate.counts(),
        detected,
        pre_step_alarms: pre,
        nees_pre,
        nees_end: nees(&(b - b_true), &p).unwrap(),
    }
}

#[test]
fn outliers_are_counted_and_never_reach_the_bias() {
    for seed in 0..10 {
        let smooth = seed % 2 == 0;
        let clean = pipeline_run(40_000 + seed, false, smooth, true);
        let dirty = pipeline_run(40_000 + seed, true, smooth, true);
        assert_eq!(clean.b, dirty.b, "seed {seed}: an outlier changed the bias");
        assert_eq!(clean.p, dirty.p);
        let (c, d) = (clean.counts, dirty.counts);
        assert_eq!((d.non_finite, d.jump, d.outside_volume), (c.non_finite + 1, c.jump + 1, c.outside_volume + 1), "seed {seed}: {d:?} vs {c:?}");
        assert_eq!((d.accepted, d.nis), (c.accepted, c.nis));
    }
}

/// (ANEES before the step, 4 s after it, worst detection delay, alarms before the step, NIS rejections).
fn pipeline_stats(m: usize, smooth: bool, matern: bool) -> (f64, f64, i64, u32, u64) {
    let (mut pre, mut end, mut worst, mut alarms, mut nis_rej) = (0.0, 0.0, 0, 0, 0);
    for seed in 0..m {
        let r = pipeline_run(50_000 + seed as u64, true, smooth, matern);
        pre += r.nees_pre;
        end += r.nees_end;
        let d = r.detected.unwrap_or_else(|| panic!("seed {seed}: distorter not detected"));
        worst = worst.max(d);
        alarms += r.pre_step_alarms;
        nis_rej += r.counts.nis;
    }
    (pre / m as f64, end / m as f64, worst, alarms, nis_rej)
}

/// Field drawn from the model's own prior (Matérn-3/2, σ = 2 mm, ℓ = 40 mm): ANEES in band. On an
/// SE-kernel field (smoother than the model) it must not be overconfident (it is conservative).
#[test]
fn pipeline_smooth_bias_detects_a_distorter_and_stays_consistent() {
    let m = 100;
    let (lo, hi) = average_chi2_band(m, 3, 0.95);
    let (pre, end, worst, alarms, nis_rej) = pipeline_stats(m, true, true);
    eprintln!(
        "pipeline, smooth bias, Matern-3/2 fields (M = {m}): ANEES before the step {pre:.3}, 4 s after it {end:.3}, \
         band [{lo:.3}, {hi:.3}]; worst detection delay {worst} samples; {alarms} alarms before the step; {nis_rej} NIS rejections"
    );
    assert!(worst <= ChangeConfig::default().window as i64);
    assert!(pre > lo && pre < hi, "pre-step ANEES {pre} not in [{lo}, {hi}]");
    assert!(end > lo && end < hi, "post-step ANEES {end} not in [{lo}, {hi}]");
    let (pre, end, worst, alarms, _) = pipeline_stats(m, true, false);
    eprintln!(
        "pipeline, smooth bias, SE fields (M = {m}): ANEES before the step {pre:.3}, 4 s after it {end:.3}; \
         worst detection delay {worst} samples; {alarms} alarms before the step"
    );
    assert!(pre < hi && end < hi, "overconfident on SE fields: {pre}, {end}");
}

/// The random-walk bias on a moving coil is overconfident (its increments are independent, the
/// field's are not): this records the finding that motivates `SmoothBiasState`.
#[test]
fn pipeline_random_walk_bias_is_overconfident_on_a_moving_coil() {
    let m = 100;
    let (_, hi) = average_chi2_band(m, 3, 0.95);
    let (pre, end, worst, alarms, nis_rej) = pipeline_stats(m, false, false);
    eprintln!(
        "pipeline, random-walk bias, SE fields (M = {m}): ANEES before the step {pre:.3}, 4 s after it {end:.3} (band top {hi:.3}); \
         worst detection delay {worst} samples; {alarms} alarms before the step; {nis_rej} NIS rejections"
    );
    assert!(pre > hi, "random-walk ANEES {pre} no longer above the band: revisit the bias_state docs");
}

// ---------------------------------------------------------------------------------------------
// Cost (printed, never asserted: no timed tests). Run with
// `cargo test -p tiptrack-core --release --test em_distortion -- --ignored --nocapture`.

#[test]
#[ignore = "prints per-call cost; not a pass/fail test"]
fn cost_report() {
    use std::hint::black_box;
    use std::time::Instant;
    use tiptrack_core::em_distortion::bend::{estimate_bend, tip_kinematics, AxisMeasurement, BendSegment};
    use tiptrack_core::em_distortion::bias_state::{cross_after_update, BiasState};
    use tiptrack_core::em_distortion::change::{ChangeConfig, ChangeDetector};
    use tiptrack_core::em_distortion::outliers::{Gate, GateConfig};
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let reps = 400_000;
    // This thread's CPU time (ns) from /proc/thread-self/schedstat (Linux), so that the figures do
    // not depend on how many other jobs share the cores; wall time is printed beside it.
    let cpu_ns = || -> Option<f64> {
        std::fs::read_to_string("/proc/thread-self/schedstat").ok()?.split_whitespace().next()?.parse().ok()
    };
    let time = |name: &str, n: usize, f: &mut dyn FnMut(usize)| {
        let (t0, c0) = (Instant::now(), cpu_ns());
        for i in 0..n {
            f(i);
        }
        let wall = t0.elapsed().as_secs_f64() * 1e6 / n as f64;
        let cpu = cpu_ns().zip(c0).map(|(c1, c0)| (c1 - c0) * 1e-3 / n as f64);
        eprintln!("{name}: {:.3} µs/call CPU ({wall:.3} µs wall)", cpu.unwrap_or(f64::NAN));
    };
    let c = patent_case(&mut rng, 8, 0.25, 0.4);
    time("patent_bias (n = 8)", reps, &mut |_| {
        black_box(patent_bias(&c.prev, &c.now, &c.op_to_em, &c.em, &c.r_em).unwrap());
    });
    let mut st = BiasState::new(0, Vector3::zeros(), 2.0, 0.1);
    let r = Matrix3::identity() * 0.16;
    let mut p_bx = Matrix3::zeros();
    time("BiasState predict + update + cross_after_update", reps, &mut |i| {
        st.predict(i as i64 * 4_000_000);
        let u = st.update(&Vector3::new(1.0, 0.0, 0.0), &r, &Vector3::zeros(), &r, &p_bx).unwrap();
        p_bx = cross_after_update(&u.gain, &p_bx, &r);
    });
    let mut sm = SmoothBiasState::new(0, 2.0, 40.0, 0.01);
    let mut p_ax = nalgebra::SMatrix::<f64, 6, 3>::zeros();
    time("SmoothBiasState predict + update + smooth_cross_after_update", reps, &mut |i| {
        let f = sm.predict(i as i64 * 4_000_000, 0.3);
        p_ax = f * p_ax;
        let u = sm.update(&Vector3::new(1.0, 0.0, 0.0), &r, &Vector3::zeros(), &r, &p_ax).unwrap();
        p_ax = tiptrack_core::em_distortion::bias_state::smooth_cross_after_update(&u.gain, &p_ax, &r);
    });
    let mut d = ChangeDetector::new(ChangeConfig::default());
    time("ChangeDetector::push (W = 10)", reps, &mut |i| {
        black_box(d.push((i % 7) as f64));
    });
    let mut g = Gate::new(GateConfig::default());
    time("Gate check_sample + check_nis", reps, &mut |i| {
        let _ = black_box(g.check_sample(i as i64, &Vector3::new(0.0, 0.0, -200.0)));
        let _ = black_box(g.check_nis(&Vector3::new(0.1, 0.0, 0.0), &r));
    });
    let seg = BendSegment { length: 30.0, tip_offset: 4.0 };
    let base = Pose::new(exp_so3(&Vector3::new(0.1, 0.2, 0.3)), Vector3::new(0.0, 0.0, -200.0));
    time("tip_kinematics", reps, &mut |i| {
        black_box(tip_kinematics(&base, &seg, &nalgebra::Vector2::new(0.3 + i as f64 * 1e-9, 0.2)));
    });
    let k = tip_kinematics(&base, &seg, &nalgebra::Vector2::new(0.6, -0.4));
    let am = AxisMeasurement { a: k.a, sigma: 0.01 };
    let bc = nalgebra::Matrix6::identity() * 1e-4;
    time("estimate_bend (pos + axis)", reps / 10, &mut |_| {
        black_box(estimate_bend(&base, &bc, &seg, &k.p, &(Matrix3::identity() * 0.25), Some(&am), None));
    });
    // Spatio-temporal KF map, full (32 inducing points), one observe per optical frame, a query each.
    {
        let mut map = SpatioTemporalMap::new(MapConfig::default());
        let phase = Vector3::new(0.1, 0.2, 0.3);
        let z = Vector3::z();
        for k in 0..2000 {
            let p = path(k as f64 / 60.0, &phase);
            map.observe(k * 16_666_667, &p, &z, &Vector3::new(1.0, 0.0, 0.0), &(Matrix3::identity() * 0.09));
        }
        let mut t = 2000 * 16_666_667;
        time(&format!("SpatioTemporalMap observe, {} inducing points", map.len()), 2000, &mut |_| {
            t += 16_666_667;
            let p = path(t as f64 * 1e-9, &phase);
            map.observe(t, &p, &z, &Vector3::new(1.0, 0.0, 0.0), &(Matrix3::identity() * 0.09));
        });
        time("SpatioTemporalMap predict", 20_000, &mut |k| {
            black_box(map.predict(t + k as i64, &Vector3::new(k as f64 * 1e-6, 0.0, -200.0), &z));
        });
    }
    // Map: full of anchors, one observe per optical frame (60 Hz), a query after each.
    for (label, refresh_ns) in [("rebuild at every query", 0), ("rebuild every 100 ms (default)", 100_000_000)] {
        let mut map = DistortionMap::new(MapConfig { refresh_ns, ..MapConfig::default() });
        let phase = Vector3::new(0.1, 0.2, 0.3);
        let z = Vector3::z();
        for k in 0..2000 {
            let p = path(k as f64 / 60.0, &phase);
            map.observe(k * 16_666_667, &p, &z, &Vector3::new(1.0, 0.0, 0.0), &(Matrix3::identity() * 0.09));
        }
        let mut t = 2000 * 16_666_667;
        time(&format!("map observe + predict, {} anchors, {label}", map.len()), 2000, &mut |k| {
            t += 16_666_667;
            let p = path(t as f64 * 1e-9, &phase);
            map.observe(t, &p, &z, &Vector3::new(1.0, 0.0, 0.0), &(Matrix3::identity() * 0.09));
            black_box(map.predict(t, &(p + Vector3::new(0.0, 0.0, 30.0 + k as f64 * 1e-9)), &z));
        });
        if refresh_ns > 0 {
            time("map predict (cached factor)", reps / 10, &mut |k| {
                black_box(map.predict(t, &Vector3::new(k as f64 * 1e-6, 0.0, -200.0), &z));
            });
        }
    }
}
