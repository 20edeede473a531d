//! Paired-point registration, FRE and Fitzpatrick's TRE prediction on synthetic fiducials.

use nalgebra::{Matrix3, Vector3};
use rand::{RngExt, SeedableRng};

use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use tiptrack_core::calib::{expected_fre_squared, expected_tre_squared, register_points, rotation_exp, CalibError};

fn gauss3(rng: &mut ChaCha8Rng, sigma: f64) -> Vector3<f64> {
    Vector3::from_fn(|_, _| rng.sample::<f64, _>(StandardNormal) * sigma)
}

fn truth() -> (Matrix3<f64>, Vector3<f64>) {
    (rotation_exp(&Vector3::new(0.4, -2.0, 0.9)), Vector3::new(-120.0, 35.0, 880.0))
}

/// Six fiducials on a phantom, a few centimetres apart, and a target deep below them.
fn fiducials() -> Vec<Vector3<f64>> {
    [[0.0, 0.0, 0.0], [60.0, 5.0, 0.0], [10.0, 70.0, 4.0], [65.0, 72.0, 10.0], [30.0, 30.0, 40.0], [-20.0, 40.0, 15.0]]
        .iter()
        .map(|p| Vector3::new(p[0], p[1], p[2]))
        .collect()
}
const TARGET: Vector3<f64> = Vector3::new(35.0, 20.0, -90.0);

#[test]
fn calib_register_noise_free_is_exact_and_follows_sksurgery_convention() {
    let (r, t) = truth();
    let moving = fiducials();
    let fixed: Vec<Vector3<f64>> = moving.iter().map(|m| r * m + t).collect();
    let reg = register_points(&fixed, &moving, false).unwrap();
    // orthogonal_procrustes(fixed, moving): fixed ≈ R moving + t.
    assert!((reg.rotation - r).norm() < 1e-12);
    assert!((reg.translation - t).norm() < 1e-9);
    assert!(reg.fre_mm < 1e-9);
    assert_eq!(reg.scale, 1.0);
    let m4 = reg.matrix();
    assert!((m4.fixed_view::<3, 3>(0, 0) - r).norm() < 1e-12 && (m4[(3, 3)] - 1.0).abs() == 0.0);
}

#[test]
fn calib_register_coplanar_points_give_a_rotation_not_a_reflection() {
    // Three points are coplanar; without the reflection fix the SVD solution can have det = −1.
    let (r, t) = truth();
    let moving = [Vector3::new(0.0, 0.0, 0.0), Vector3::new(50.0, 0.0, 0.0), Vector3::new(0.0, 80.0, 0.0)];
    let exact: Vec<Vector3<f64>> = moving.iter().map(|m| r * m + t).collect();
    let reg = register_points(&exact, &moving, false).unwrap();
    assert!((reg.rotation - r).norm() < 1e-12, "{}", reg.rotation);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for _ in 0..200 {
        let fixed: Vec<Vector3<f64>> = moving.iter().map(|m| r * m + t + gauss3(&mut rng, 0.5)).collect();
        let reg = register_points(&fixed, &moving, false).unwrap();
        assert!((reg.rotation.determinant() - 1.0).abs() < 1e-12);
        // 0.5 mm over a 50–80 mm triangle: about 1° (1σ); a reflection would be ~180° off.
        let angle = ((reg.rotation.transpose() * r).trace() - 1.0).mul_add(0.5, 0.0).clamp(-1.0, 1.0).acos().to_degrees();
        assert!(angle < 5.0, "rotation error {angle}°");
    }
}

#[test]
fn calib_register_umeyama_recovers_scale() {
    let (r, t) = truth();
    let moving = fiducials();
    let s = 0.9731;
    let fixed: Vec<Vector3<f64>> = moving.iter().map(|m| r * m * s + t).collect();
    let reg = register_points(&fixed, &moving, true).unwrap();
    assert!((reg.scale - s).abs() < 1e-12, "scale {}", reg.scale);
    assert!((reg.rotation - r).norm() < 1e-12);
    assert!((reg.apply(&moving[2]) - fixed[2]).norm() < 1e-9);
    // Without scale the residual shows the 2.7% size error.
    assert!(register_points(&fixed, &moving, false).unwrap().fre_mm > 0.5);
}

#[test]
fn calib_register_fre_and_tre_match_fitzpatrick_over_monte_carlo() {
    // FLE isotropic, σ = 0.3 mm per axis on the fixed side: ⟨FLE²⟩ = 3σ².
    let (r, t) = truth();
    let moving = fiducials();
    let sigma = 0.3;
    let fle2 = 3.0 * sigma * sigma;
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let runs = 4000;
    let (mut fre2, mut tre2) = (0.0, 0.0);
    for _ in 0..runs {
        let fixed: Vec<Vector3<f64>> = moving.iter().map(|m| r * m + t + gauss3(&mut rng, sigma)).collect();
        let reg = register_points(&fixed, &moving, false).unwrap();
        fre2 += reg.fre_mm.powi(2);
        tre2 += (reg.apply(&TARGET) - (r * TARGET + t)).norm_squared();
    }
    let (fre2, tre2) = (fre2 / runs as f64, tre2 / runs as f64);
    let fre2_pred = expected_fre_squared(moving.len(), fle2);
    let tre2_pred = expected_tre_squared(&moving, fle2, &TARGET).unwrap();
    eprintln!("⟨FRE²⟩ {fre2:.4} vs predicted {fre2_pred:.4}; ⟨TRE²⟩ {tre2:.4} vs predicted {tre2_pred:.4} mm²");
    // TRE² and FRE² are ~χ²-distributed: the relative standard error of the mean over 4000 runs
    // is ≈ 2% (TRE², 3 dof) and ≈ 1% (FRE²); 6% leaves room for Fitzpatrick's first-order terms.
    assert!((fre2 / fre2_pred - 1.0).abs() < 0.06);
    assert!((tre2 / tre2_pred - 1.0).abs() < 0.06);
    // The prediction grows away from the fiducials' centroid, as it must.
    let far = expected_tre_squared(&moving, fle2, &(TARGET * 3.0)).unwrap();
    assert!(far > 4.0 * tre2_pred);
}

#[test]
fn calib_register_tre_matches_sksurgery_closed_form() {
    // A hand-computable case: fiducials on the axes, ±a; target on the x axis at distance x.
    let a = 10.0;
    let fids: Vec<Vector3<f64>> = [Vector3::x(), -Vector3::x(), Vector3::y(), -Vector3::y(), Vector3::z(), -Vector3::z()]
        .iter()
        .map(|v| v * a)
        .collect();
    // Covariance eigenvalues λ = a²/3 each, so f_k² = 2a²/3; d_x = 0, d_y = d_z = x.
    let x = 30.0;
    let expected = 1.0 / 6.0 * (1.0 + (2.0 * x * x / (2.0 * a * a / 3.0)) / 3.0);
    let got = expected_tre_squared(&fids, 1.0, &Vector3::new(x, 0.0, 0.0)).unwrap();
    assert!((got - expected).abs() < 1e-12, "{got} vs {expected}");
}

#[test]
fn calib_register_rejects_degenerate_input() {
    let line: Vec<Vector3<f64>> = (0..5).map(|i| Vector3::new(i as f64 * 10.0, i as f64 * 5.0, 1.0)).collect();
    let other = fiducials()[..5].to_vec();
    let err = register_points(&other, &line, false).unwrap_err();
    assert!(matches!(err, CalibError::CollinearPoints { .. }), "{err:?}");
    eprintln!("{err}");
    assert!(matches!(register_points(&line, &other, false), Err(CalibError::CollinearPoints { .. })));
    assert!(matches!(
        register_points(&other[..2], &other[..2], false),
        Err(CalibError::TooFew { need: 3, got: 2, .. })
    ));
    assert!(matches!(
        register_points(&other[..4], &other[..3], false),
        Err(CalibError::LengthMismatch { n_a: 4, n_b: 3, .. })
    ));
    let mut bad = other.clone();
    bad[1].y = f64::INFINITY;
    assert!(matches!(register_points(&bad, &other, false), Err(CalibError::NonFinite { index: 1, .. })));
}
