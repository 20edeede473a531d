//! Pivot calibration on synthetic poses with known tip offset and pivot point.

use nalgebra::{Matrix4, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use tiptrack_core::calib::{pivot_calibration, rigid, rotation_exp, CalibError, PivotMethod, PivotOptions};
use tiptrack_core::stats::average_chi2_band;

const TIP: Vector3<f64> = Vector3::new(3.0, -2.0, -160.0);
const PIVOT: Vector3<f64> = Vector3::new(100.0, -50.0, 1200.0);

fn gauss3(rng: &mut ChaCha8Rng, sigma: f64) -> Vector3<f64> {
    Vector3::from_fn(|_, _| rng.sample::<f64, _>(StandardNormal) * sigma)
}

/// Tool rocked about its tip: rotation vectors uniform in ±`amp_deg` about x and y (and ±`spin_deg`
/// about z), on top of a fixed base orientation; translation noise σ_t, rotation noise σ_r (rad).
fn pivot_poses(rng: &mut ChaCha8Rng, n: usize, amp: [f64; 3], sigma_t: f64, sigma_r: f64) -> Vec<Matrix4<f64>> {
    let base = rotation_exp(&Vector3::new(0.3, -1.1, 0.4));
    (0..n)
        .map(|_| {
            let w = Vector3::from_fn(|k, _| rng.random_range(-1.0..1.0) * amp[k].to_radians());
            let r = base * rotation_exp(&w);
            let t = PIVOT - r * TIP + gauss3(rng, sigma_t);
            // The tracker reports a slightly wrong orientation too.
            rigid(&(r * rotation_exp(&gauss3(rng, sigma_r))), &t)
        })
        .collect()
}

fn opts(method: PivotMethod) -> PivotOptions {
    PivotOptions { method, ..PivotOptions::default() }
}

#[test]
fn calib_pivot_noise_free_is_exact_for_every_method() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let poses = pivot_poses(&mut rng, 60, [30.0, 30.0, 20.0], 0.0, 0.0);
    for m in [PivotMethod::LeastSquares, PivotMethod::SphereFit, PivotMethod::RANSAC_DEFAULT] {
        let r = pivot_calibration(&poses, &opts(m)).unwrap();
        assert!((r.tip_offset - TIP).norm() < 1e-8, "{m:?}: tip {:?}", r.tip_offset);
        assert!((r.pivot_point - PIVOT).norm() < 1e-8, "{m:?}: pivot {:?}", r.pivot_point);
        assert!(r.rms_mm < 1e-8);
        assert_eq!(r.inliers.len(), 60);
        // 4×4 StylusTipToStylus carries the offset.
        assert_eq!(r.tip_to_tool()[(2, 3)], r.tip_offset.z);
    }
}

#[test]
fn calib_pivot_tip_uncertainty_is_consistent_over_monte_carlo() {
    // NEES of the tip offset against its stated covariance, averaged over 300 runs, must fall in
    // the 99% χ²(3) band; the stated uncertainty is neither optimistic nor pessimistic.
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let runs = 300;
    for method in [PivotMethod::LeastSquares, PivotMethod::SphereFit] {
        let mut sum = 0.0;
        for _ in 0..runs {
            let poses = pivot_poses(&mut rng, 100, [25.0, 25.0, 10.0], 0.25, 0.0);
            let r = pivot_calibration(&poses, &opts(method)).unwrap();
            let e = r.tip_offset - TIP;
            sum += (e.transpose() * r.tip_offset_cov.try_inverse().unwrap() * e)[0];
        }
        let anees = sum / runs as f64;
        let (lo, hi) = average_chi2_band(runs, 3, 0.99);
        eprintln!("{method:?}: tip ANEES {anees:.3} in [{lo:.3}, {hi:.3}]");
        assert!(anees > lo && anees < hi, "{method:?}: ANEES {anees} outside [{lo}, {hi}]");
    }
}

#[test]
fn calib_pivot_with_rotation_noise_recovers_within_stated_sigma() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    // Polaris-like: 0.25 mm and 0.1° per pose.
    let poses = pivot_poses(&mut rng, 400, [30.0, 30.0, 30.0], 0.25, 0.1f64.to_radians());
    let r = pivot_calibration(&poses, &PivotOptions::default()).unwrap();
    let e = r.tip_offset - TIP;
    let nees = (e.transpose() * r.tip_offset_cov.try_inverse().unwrap() * e)[0];
    let sigma = r.tip_offset_cov.trace().sqrt();
    eprintln!("tip error {:.3} mm, stated 1σ (trace) {sigma:.3} mm, NEES {nees:.2}, rms {:.3} mm", e.norm(), r.rms_mm);
    // χ²(3) 99.9% quantile.
    assert!(nees < 16.27, "NEES {nees}");
    // The 3-D RMS is √3 × scikit-surgery's per-coordinate residual.
    assert!((r.rms_mm / r.rms_component_mm - 3f64.sqrt()).abs() < 1e-12);
    // Tip scatter of 0.25 mm/axis and 0.1° at 160 mm (0.28 mm): ≈ √3 · 0.37 mm.
    assert!(r.rms_mm > 0.5 && r.rms_mm < 0.8, "rms {}", r.rms_mm);
}

#[test]
fn calib_pivot_ransac_rejects_outlier_poses() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut poses = pivot_poses(&mut rng, 200, [30.0, 30.0, 10.0], 0.2, 0.0);
    // 25% of the poses: the tip slipped off the divot by 10–30 mm.
    let bad: Vec<usize> = (0..200).filter(|i| i % 4 == 1).collect();
    for &i in &bad {
        let dir = gauss3(&mut rng, 1.0).normalize();
        let slip = dir * rng.random_range(10.0..30.0);
        poses[i][(0, 3)] += slip.x;
        poses[i][(1, 3)] += slip.y;
        poses[i][(2, 3)] += slip.z;
    }
    let ls = pivot_calibration(&poses, &PivotOptions::default()).unwrap();
    let rs = pivot_calibration(&poses, &opts(PivotMethod::RANSAC_DEFAULT)).unwrap();
    let (e_ls, e_rs) = ((ls.tip_offset - TIP).norm(), (rs.tip_offset - TIP).norm());
    eprintln!("tip error: LS {e_ls:.3} mm, RANSAC {e_rs:.3} mm with {} inliers", rs.inliers.len());
    assert!(rs.inliers.iter().all(|i| !bad.contains(i)), "an outlier was kept");
    assert!(rs.inliers.len() >= 145, "only {} inliers", rs.inliers.len());
    let nees = ((rs.tip_offset - TIP).transpose() * rs.tip_offset_cov.try_inverse().unwrap() * (rs.tip_offset - TIP))[0];
    assert!(nees < 16.27, "RANSAC NEES {nees}");
    assert!(e_ls > 5.0 * e_rs, "outliers should spoil plain least squares");
}

#[test]
fn calib_pivot_ransac_without_consensus_says_so() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let poses = pivot_poses(&mut rng, 50, [30.0, 30.0, 10.0], 5.0, 0.0);
    let m = PivotMethod::Ransac { iterations: 50, threshold_mm: 0.5, min_inlier_fraction: 0.8, seed: 9 };
    match pivot_calibration(&poses, &opts(m)) {
        Err(e @ CalibError::RansacNoConsensus { n: 50, need: 40, .. }) => eprintln!("{e}"),
        other => panic!("expected RansacNoConsensus, got {other:?}"),
    }
}

#[test]
fn calib_pivot_too_little_rotation_says_how_much_is_needed() {
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let poses = pivot_poses(&mut rng, 100, [1.0, 1.0, 1.0], 0.25, 0.0);
    let err = pivot_calibration(&poses, &PivotOptions::default()).unwrap_err();
    let msg = err.to_string();
    eprintln!("{msg}");
    match err {
        CalibError::PivotTooLittleRotation { spread_deg, need_deg } => {
            assert!(spread_deg > 1.5 && spread_deg < 2.9, "spread {spread_deg}");
            assert_eq!(need_deg, 15.0);
        }
        other => panic!("expected PivotTooLittleRotation, got {other:?}"),
    }
    assert!(msg.starts_with("pivot: rotation spread ") && msg.ends_with("is too small, need ≥ 15°"), "{msg}");
}

#[test]
fn calib_pivot_rotation_about_one_axis_is_rejected() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    // Spinning the stylus about its own axis: the tip along that axis is unobservable.
    let poses = pivot_poses(&mut rng, 100, [0.0, 0.0, 90.0], 0.1, 0.0);
    for m in [PivotMethod::LeastSquares, PivotMethod::SphereFit, PivotMethod::RANSAC_DEFAULT] {
        match pivot_calibration(&poses, &opts(m)) {
            Err(e @ CalibError::PivotSingleAxis { .. }) => assert!(e.to_string().contains("second, non-parallel axis")),
            other => panic!("{m:?}: expected PivotSingleAxis, got {other:?}"),
        }
    }
}

#[test]
fn calib_pivot_rejects_bad_input() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let mut poses = pivot_poses(&mut rng, 20, [30.0, 30.0, 10.0], 0.1, 0.0);
    assert!(matches!(pivot_calibration(&poses[..2], &PivotOptions::default()), Err(CalibError::TooFew { need: 3, got: 2, .. })));
    poses[3][(0, 0)] = 2.0;
    assert!(matches!(pivot_calibration(&poses, &PivotOptions::default()), Err(CalibError::NotRigid { index: 3, .. })));
    poses[3][(0, 0)] = f64::NAN;
    assert!(matches!(pivot_calibration(&poses, &PivotOptions::default()), Err(CalibError::NonFinite { index: 3, .. })));
}
