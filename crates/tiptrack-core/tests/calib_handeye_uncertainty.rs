//! Is the stated hand-eye uncertainty honest? Monte Carlo over synthetic marker/sensor poses with
//! known EMToOptical (X), SensorToMarker (Y) and Polaris/Aurora-like noise on both trackers: the
//! NEES of each estimate against its stated covariance, averaged over the runs, must fall in the
//! 95 % χ² band. Error vectors: (log(R_trueᵀ R̂), t̂ − t_true), rad and mm, as the covariances.

use nalgebra::{Matrix1, Matrix3, Matrix4, Vector1, Vector3, Vector6};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tiptrack_core::calib::{
    hand_eye_axxb, hand_eye_axyb, hand_eye_position_only, rigid, rigid_inverse, rotation_exp, rotation_log,
    rotation_of, translation_of, HandEyeResult, PositionHandEyeOptions, MIN_HAND_EYE_ROTATION_DEG,
};
use tiptrack_core::stats::{average_chi2_band, nees};

mod handeye_common;

use handeye_common::{em_to_optical, gauss3, sensor_to_marker};

/// Polaris 0.25 mm / 0.1°, Aurora 0.5 mm / 0.3° per pose, isotropic, on both trackers.
fn perturb(rng: &mut ChaCha8Rng, m: &Matrix4<f64>, mm: f64, deg: f64) -> Matrix4<f64> {
    let r = rotation_of(m) * rotation_exp(&gauss3(rng, deg.to_radians()));
    rigid(&r, &(translation_of(m) + gauss3(rng, mm)))
}

/// n marker poses, rotation vectors uniform in ±amp (deg, per axis of the marker) about a base
/// orientation, in a 200 mm working volume; EM poses B_i = X⁻¹ A_i Y. Returns noisy (A, B).
fn poses(rng: &mut ChaCha8Rng, n: usize, amp: [f64; 3]) -> (Vec<Matrix4<f64>>, Vec<Matrix4<f64>>) {
    let (x, y) = (em_to_optical(), sensor_to_marker());
    let base = rotation_exp(&Vector3::new(0.2, 2.5, -0.3));
    let centre = Vector3::new(20.0, 10.0, -1500.0);
    (0..n)
        .map(|_| {
            let w = Vector3::from_fn(|k, _| rng.random_range(-1.0..1.0) * amp[k].to_radians());
            let p = centre + Vector3::from_fn(|_, _| rng.random_range(-100.0..100.0));
            let ai = rigid(&(base * rotation_exp(&w)), &p);
            let bi = rigid_inverse(&x) * ai * y;
            (perturb(rng, &ai, 0.25, 0.1), perturb(rng, &bi, 0.5, 0.3))
        })
        .unzip()
}

fn error(estimate: &Matrix4<f64>, truth: &Matrix4<f64>) -> Vector6<f64> {
    let w = rotation_log(&(rotation_of(truth).transpose() * rotation_of(estimate)));
    let t = translation_of(estimate) - translation_of(truth);
    Vector6::new(w.x, w.y, w.z, t.x, t.y, t.z)
}

/// Running ANEES of one estimate, and of the same error against a covariance scaled by 0.25
/// (σ halved: a deliberately overconfident statement, which the band must catch).
#[derive(Default)]
struct Anees {
    sum: f64,
    sum_overconfident: f64,
    runs: usize,
}

impl Anees {
    fn add<const N: usize>(&mut self, e: &nalgebra::SVector<f64, N>, cov: &nalgebra::SMatrix<f64, N, N>) {
        self.sum += nees(e, cov).expect("covariance positive definite");
        self.sum_overconfident += nees(e, &(cov * 0.25)).unwrap();
        self.runs += 1;
    }
    /// Asserts the ANEES inside the 95 % χ²(dof) band and the overconfident one above it.
    fn check(&self, name: &str, dof: usize) {
        let (anees, over) = (self.sum / self.runs as f64, self.sum_overconfident / self.runs as f64);
        let (lo, hi) = average_chi2_band(self.runs, dof, 0.95);
        eprintln!("{name}: ANEES {anees:.3} in [{lo:.3}, {hi:.3}] (M = {}, dof {dof}); σ/2: {over:.2}", self.runs);
        assert!(anees > lo && anees < hi, "{name}: ANEES {anees:.3} outside [{lo:.3}, {hi:.3}]");
        assert!(over > hi, "{name}: an overconfident covariance passes ({over:.3} ≤ {hi:.3})");
    }
}

#[test]
fn calib_handeye_6dof_covariance_is_consistent_over_monte_carlo() {
    // 200 runs of 60 poses rotated ±40° about each axis.
    let mut rng = ChaCha8Rng::seed_from_u64(61);
    let (x, y) = (em_to_optical(), sensor_to_marker());
    let mut stats: [[Anees; 2]; 2] = Default::default(); // [AX=XB, AX=YB] × [X, Y]
    for _ in 0..200 {
        let (a, b) = poses(&mut rng, 60, [40.0, 40.0, 40.0]);
        let results = [hand_eye_axxb(&a, &b, MIN_HAND_EYE_ROTATION_DEG), hand_eye_axyb(&a, &b, MIN_HAND_EYE_ROTATION_DEG)];
        for (s, r) in stats.iter_mut().zip(results) {
            let r = r.unwrap();
            s[0].add(&error(&r.em_to_optical, &x), &r.em_to_optical_cov);
            s[1].add(&error(&r.sensor_to_marker, &y), &r.sensor_to_marker_cov);
        }
    }
    for (name, s) in ["AX=XB", "AX=YB"].iter().zip(&stats) {
        s[0].check(&format!("{name} EMToOptical"), 6);
        s[1].check(&format!("{name} SensorToMarker"), 6);
    }
}

#[test]
fn calib_handeye_position_only_covariance_is_consistent_over_monte_carlo() {
    // A 3-DoF coil: X is still fully determined (the coil positions fill a volume), and so is the
    // coil's position y in the marker frame (dof 3); its orientation there is not observable.
    let mut rng = ChaCha8Rng::seed_from_u64(62);
    let (x, y) = (em_to_optical(), translation_of(&sensor_to_marker()));
    let (mut sx, mut sy) = (Anees::default(), Anees::default());
    for _ in 0..200 {
        let (a, b) = poses(&mut rng, 60, [40.0, 40.0, 40.0]);
        let p: Vec<Vector3<f64>> = b.iter().map(translation_of).collect();
        let r = hand_eye_position_only(&a, &p, &PositionHandEyeOptions::default()).unwrap();
        sx.add(&error(&r.em_to_optical, &x), &r.em_to_optical_cov);
        sy.add(&(r.coil_in_marker - y), &r.coil_in_marker_cov);
    }
    sx.check("position-only EMToOptical", 6);
    sy.check("position-only coil in marker", 3);
}

/// The largest stated translation σ of X and the error along its direction, normalised.
fn weakest_translation(r: &HandEyeResult, x: &Matrix4<f64>) -> (f64, f64) {
    let cov: Matrix3<f64> = r.em_to_optical_cov.fixed_view::<3, 3>(3, 3).into_owned();
    let eig = cov.symmetric_eigen();
    let k = eig.eigenvalues.imax();
    let u = eig.eigenvectors.column(k);
    let e = error(&r.em_to_optical, x).fixed_rows::<3>(3).dot(&u);
    (eig.eigenvalues[k].sqrt(), e * e / eig.eigenvalues[k])
}

#[test]
fn calib_handeye_near_single_axis_motion_states_a_large_uncertainty() {
    // Turned ±60° about the marker's y axis but only ±6° about x and z: just past the 10° check,
    // nearly the single-axis case in which t_X along the turning axis is not observable. The stated
    // σ of t_X along its weakest direction must grow with the true error, so the ANEES stays in band
    // and so does the 1-D normalised error along that direction (dof 1); and it must grow a lot:
    // the off-axis rotation that pins that component is ~1/7 of the well-conditioned case's.
    let x = em_to_optical();
    let runs = 100;
    let mut sd = [[0.0f64; 2]; 2]; // [well, near-degenerate] × [AX=XB, AX=YB]: mean weakest σ
    for (case, (amp, seed)) in [([40.0, 40.0, 40.0], 63), ([6.0, 60.0, 6.0], 64)].into_iter().enumerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut stats: [(Anees, Anees); 2] = Default::default();
        for _ in 0..runs {
            let (a, b) = poses(&mut rng, 60, amp);
            let results = [hand_eye_axxb(&a, &b, MIN_HAND_EYE_ROTATION_DEG), hand_eye_axyb(&a, &b, MIN_HAND_EYE_ROTATION_DEG)];
            for (k, r) in results.into_iter().enumerate() {
                let r = r.unwrap();
                stats[k].0.add(&error(&r.em_to_optical, &x), &r.em_to_optical_cov);
                let (s, z2) = weakest_translation(&r, &x);
                // The error along that direction over its stated σ: a 1-D NEES against variance 1.
                stats[k].1.add(&Vector1::new(z2.sqrt()), &Matrix1::new(1.0));
                sd[case][k] += s / runs as f64;
            }
        }
        for (k, name) in ["AX=XB", "AX=YB"].iter().enumerate() {
            let what = if case == 0 { "well-conditioned" } else { "near single-axis" };
            stats[k].0.check(&format!("{name} {what} EMToOptical"), 6);
            stats[k].1.check(&format!("{name} {what} t_X along its weakest direction"), 1);
            eprintln!("{name} {what}: mean stated σ of t_X along its weakest direction {:.3} mm", sd[case][k]);
        }
    }
    for (k, name) in ["AX=XB", "AX=YB"].iter().enumerate() {
        assert!(sd[1][k] > 3.0 * sd[0][k], "{name}: weakest σ {:.3} mm vs {:.3} mm well-conditioned", sd[1][k], sd[0][k]);
    }
}
