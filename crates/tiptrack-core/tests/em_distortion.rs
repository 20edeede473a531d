//! EM distortion blocks on synthetic data generated here: a smooth distortion field + noise + an
//! optical track. Fixed seeds, χ² bands (fusion-math.md §5), no timing.

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use tiptrack_core::em_distortion::map::{DistortionMap, MapConfig};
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
}

/// EM0 and EM1 on a rigid shaft (60 mm apart) move along a smooth path for 20 s; each optical frame
/// (60 Hz) gives both coils' bias observation (noise 0.3 mm per axis). Query: a held-out point
/// 25–35 mm beyond EM1 (where EM2 is) at a random time, and a point 300 mm away.
fn map_run(seed: u64, field: &dyn Fn(&Vector3<f64>) -> Vector3<f64>, cfg: MapConfig) -> MapRun {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let phase = g3(&mut rng, 3.0);
    let mut map = DistortionMap::new(cfg);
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
            let y = field(&p) + g3(&mut rng, s_obs);
            map.observe(t, &p, &z, &y, &r);
        }
        if k == t_query {
            let off = g3(&mut rng, 1.0).normalize() * rng.random_range(25.0..35.0);
            query = Some((t, em1 + off));
        }
    }
    let (tq, xq) = query.unwrap();
    let _ = tq;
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
    }
}

#[test]
fn map_prediction_at_held_out_point_has_nees_in_band() {
    let m = 100;
    let (lo, hi) = average_chi2_band(m, 3, 0.95);
    let cfg = MapConfig { tau_s: 60.0, ..MapConfig::default() };
    let (mut near, mut far, mut err, mut raw, mut var) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for seed in 0..m {
        let mut rng = ChaCha8Rng::seed_from_u64(20_000 + seed as u64);
        let f = RffField::new(&mut rng, cfg.prior_sigma, cfg.length, 300);
        let r = map_run(30_000 + seed as u64, &|x| f.at(x), cfg);
        near += r.nees_near;
        far += r.nees_far;
        err += r.err_near;
        raw += r.raw_near;
        var += r.sd_near;
    }
    let mf = m as f64;
    let (near, far) = (near / mf, far / mf);
    eprintln!(
        "map (GP-drawn fields, M = {m}): ANEES near {near:.3}, far {far:.3}, band [{lo:.3}, {hi:.3}]; \
         RMS error at EM2 {:.3} mm (predicted {:.3} mm) vs raw distortion {:.3} mm",
        (err / mf).sqrt(),
        (var / mf).sqrt(),
        (raw / mf).sqrt()
    );
    assert!(near > lo && near < hi, "near ANEES {near} not in [{lo}, {hi}]");
    assert!(far > lo && far < hi, "far ANEES {far} not in [{lo}, {hi}]");
    assert!(err < 0.25 * raw, "map does not remove most of the distortion");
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
    let reps = 20_000;
    let time = |name: &str, n: usize, f: &mut dyn FnMut(usize)| {
        let t0 = Instant::now();
        for i in 0..n {
            f(i);
        }
        eprintln!("{name}: {:.3} µs/call", t0.elapsed().as_secs_f64() * 1e6 / n as f64);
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
    time("estimate_bend (pos + axis)", reps, &mut |_| {
        black_box(estimate_bend(&base, &bc, &seg, &k.p, &(Matrix3::identity() * 0.25), Some(&am), None));
    });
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
            time("map predict (cached factor)", reps, &mut |k| {
                black_box(map.predict(t, &Vector3::new(k as f64 * 1e-6, 0.0, -200.0), &z));
            });
        }
    }
}
