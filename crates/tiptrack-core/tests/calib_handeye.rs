//! OT↔EM hand-eye calibration on synthetic marker/sensor poses with known EMToOptical and
//! SensorToMarker.

use nalgebra::{Matrix3, Matrix4, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tiptrack_core::calib::{
    hand_eye_axxb, hand_eye_axyb, hand_eye_position_only, rigid, rigid_inverse, rotation_angle_deg, rotation_exp,
    rotation_of, translation_of, CalibError, PositionHandEyeOptions, MIN_HAND_EYE_ROTATION_DEG,
};

mod handeye_common;

use handeye_common::{em_to_optical, gauss3, sensor_to_marker};

struct Noise {
    optical_mm: f64,
    optical_deg: f64,
    em_mm: f64,
    em_deg: f64,
}
const NOISE: Noise = Noise { optical_mm: 0.25, optical_deg: 0.1, em_mm: 0.5, em_deg: 0.3 };
const NO_NOISE: Noise = Noise { optical_mm: 0.0, optical_deg: 0.0, em_mm: 0.0, em_deg: 0.0 };

fn perturb(rng: &mut ChaCha8Rng, m: &Matrix4<f64>, mm: f64, deg: f64) -> Matrix4<f64> {
    let r = rotation_of(m) * rotation_exp(&gauss3(rng, deg.to_radians()));
    rigid(&r, &(translation_of(m) + gauss3(rng, mm)))
}

/// Marker poses with rotation vectors uniform in ±amp (deg, per axis) about a base orientation,
/// in a 200 mm working volume; EM poses B_i = X⁻¹ A_i Y. Returns noisy (A, B).
fn poses(rng: &mut ChaCha8Rng, n: usize, amp: [f64; 3], noise: &Noise) -> (Vec<Matrix4<f64>>, Vec<Matrix4<f64>>) {
    let (x, y) = (em_to_optical(), sensor_to_marker());
    let base = rotation_exp(&Vector3::new(0.2, 2.5, -0.3));
    let centre = Vector3::new(20.0, 10.0, -1500.0);
    let mut a = Vec::with_capacity(n);
    let mut b = Vec::with_capacity(n);
    for _ in 0..n {
        let w = Vector3::from_fn(|k, _| rng.random_range(-1.0..1.0) * amp[k].to_radians());
        let p = centre + Vector3::from_fn(|_, _| rng.random_range(-100.0..100.0));
        let ai = rigid(&(base * rotation_exp(&w)), &p);
        let bi = rigid_inverse(&x) * ai * y;
        a.push(perturb(rng, &ai, noise.optical_mm, noise.optical_deg));
        b.push(perturb(rng, &bi, noise.em_mm, noise.em_deg));
    }
    (a, b)
}

fn errors(m: &Matrix4<f64>, truth: &Matrix4<f64>) -> (f64, f64) {
    let r: Matrix3<f64> = rotation_of(m).transpose() * rotation_of(truth);
    ((translation_of(m) - translation_of(truth)).norm(), rotation_angle_deg(&r))
}

#[test]
fn calib_handeye_noise_free_is_exact() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let (a, b) = poses(&mut rng, 30, [40.0, 40.0, 40.0], &NO_NOISE);
    for (name, r) in [
        ("AX=XB", hand_eye_axxb(&a, &b, MIN_HAND_EYE_ROTATION_DEG).unwrap()),
        ("AX=YB", hand_eye_axyb(&a, &b, MIN_HAND_EYE_ROTATION_DEG).unwrap()),
    ] {
        let (ex_t, ex_r) = errors(&r.em_to_optical, &em_to_optical());
        let (ey_t, ey_r) = errors(&r.sensor_to_marker, &sensor_to_marker());
        assert!(ex_t < 1e-7 && ex_r < 1e-6 && ey_t < 1e-7 && ey_r < 1e-6, "{name}: {ex_t} {ex_r} {ey_t} {ey_r}");
        assert!(r.rms_translation_mm < 1e-7 && r.rms_rotation_deg < 1e-5, "{name}");
    }
    let p: Vec<Vector3<f64>> = b.iter().map(translation_of).collect();
    let r = hand_eye_position_only(&a, &p, &PositionHandEyeOptions::default()).unwrap();
    let (ex_t, ex_r) = errors(&r.em_to_optical, &em_to_optical());
    assert!(ex_t < 1e-6 && ex_r < 1e-6, "position-only: {ex_t} mm {ex_r}°");
    assert!((r.coil_in_marker - translation_of(&sensor_to_marker())).norm() < 1e-6);
}

#[test]
fn calib_handeye_noisy_6dof_recovers_truth() {
    // Monte Carlo, 40 runs of 60 poses with Polaris-like and Aurora-like noise. The yardstick is
    // an oracle that knows Y and takes R_X as the chordal mean of R_Ai R_Y R_Bi' and t_X as the
    // mean of t(A_i Y) − R_X t_Bi: nothing can beat it by much, and a solver that has to find Y
    // too may lose a small factor. RMS errors must stay within 3× the oracle's (rotation) and
    // within 3× its translation error plus the rotation error levered over 1.5 m.
    let mut rng = ChaCha8Rng::seed_from_u64(22);
    let (x, y) = (em_to_optical(), sensor_to_marker());
    let runs = 40;
    let mut sums = [[0.0f64; 4]; 3]; // [oracle, AX=XB, AX=YB] × [X mm², X deg², Y mm², Y deg²]
    let mut resid = [0.0f64; 2];
    for _ in 0..runs {
        let (a, b) = poses(&mut rng, 60, [40.0, 40.0, 40.0], &NOISE);
        let rs: Vec<Matrix3<f64>> = a.iter().zip(&b).map(|(ai, bi)| rotation_of(&(ai * y)) * rotation_of(bi).transpose()).collect();
        let r_oracle = tiptrack_core::calib::mean_rotation(&rs);
        let t_oracle = a.iter().zip(&b).map(|(ai, bi)| translation_of(&(ai * y)) - r_oracle * translation_of(bi)).sum::<Vector3<f64>>()
            / a.len() as f64;
        let oracle = rigid(&r_oracle, &t_oracle);
        let axxb = hand_eye_axxb(&a, &b, MIN_HAND_EYE_ROTATION_DEG).unwrap();
        let axyb = hand_eye_axyb(&a, &b, MIN_HAND_EYE_ROTATION_DEG).unwrap();
        for (k, (ex, ey)) in [(oracle, y), (axxb.em_to_optical, axxb.sensor_to_marker), (axyb.em_to_optical, axyb.sensor_to_marker)]
            .iter()
            .enumerate()
        {
            let (xt, xr) = errors(ex, &x);
            let (yt, yr) = errors(ey, &y);
            for (s, e) in sums[k].iter_mut().zip([xt, xr, yt, yr]) {
                *s += e * e;
            }
        }
        resid[0] += axyb.rms_translation_mm / runs as f64;
        resid[1] += axyb.rms_rotation_deg / runs as f64;
    }
    let rms = sums.map(|s| s.map(|v| (v / runs as f64).sqrt()));
    for (name, e) in ["oracle", "AX=XB", "AX=YB"].iter().zip(&rms) {
        eprintln!("{name}: EMToOptical {:.3} mm {:.4}°, SensorToMarker {:.3} mm {:.4}° (RMS over runs)", e[0], e[1], e[2], e[3]);
    }
    let lever = 1500.0 * rms[0][1].to_radians();
    for (name, e) in [("AX=XB", rms[1]), ("AX=YB", rms[2])] {
        assert!(e[1] < 3.0 * rms[0][1], "{name}: EMToOptical rotation RMS {}° vs oracle {}°", e[1], rms[0][1]);
        assert!(e[0] < 3.0 * (rms[0][0] + lever), "{name}: EMToOptical translation RMS {} mm", e[0]);
        // The sensor in the marker frame: 0.5 mm EM noise over 60 poses plus the rotation levered
        // over the 40 mm marker-to-sensor distance.
        assert!(e[3] < 3.0 * rms[0][1] && e[2] < 0.5, "{name}: SensorToMarker RMS {} mm {}°", e[2], e[3]);
    }
    // Residual per pose: √(0.25² + 0.5²)·√3 ≈ 0.97 mm; rotation √(0.1² + 0.3²)·√3·√(8/3π) ≈ 0.51°
    // (mean of a Maxwell-distributed angle).
    assert!(resid[0] > 0.7 && resid[0] < 1.2, "mean rms {} mm", resid[0]);
    assert!(resid[1] > 0.4 && resid[1] < 0.65, "mean rms {}°", resid[1]);
}

#[test]
fn calib_handeye_position_only_alternation_recovers_truth() {
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let (a, b) = poses(&mut rng, 150, [40.0, 40.0, 40.0], &NOISE);
    // A 3-DoF coil: only the EM positions are used.
    let p: Vec<Vector3<f64>> = b.iter().map(translation_of).collect();
    let r = hand_eye_position_only(&a, &p, &PositionHandEyeOptions::default()).unwrap();
    let (ex_t, ex_r) = errors(&r.em_to_optical, &em_to_optical());
    let ey = (r.coil_in_marker - translation_of(&sensor_to_marker())).norm();
    eprintln!("position-only: EMToOptical {ex_t:.3} mm {ex_r:.4}°, coil {ey:.3} mm, rms {:.3} mm, {} iterations", r.rms_mm, r.iterations);
    // Positions only, 200 mm volume: rotation from 0.5 mm noise over ~100 mm lever, /√150.
    assert!(ex_r < 0.1 && ex_t < 3.0 && ey < 1.0);
    assert!(r.rms_mm > 0.7 && r.rms_mm < 1.4, "rms {}", r.rms_mm);
}

#[test]
fn calib_handeye_pure_translation_says_which_motion_is_missing() {
    let mut rng = ChaCha8Rng::seed_from_u64(24);
    let (a, b) = poses(&mut rng, 40, [0.3, 0.3, 0.3], &NOISE);
    for res in [hand_eye_axxb(&a, &b, MIN_HAND_EYE_ROTATION_DEG), hand_eye_axyb(&a, &b, MIN_HAND_EYE_ROTATION_DEG)] {
        let err = res.unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, CalibError::HandEyePureTranslation { max_deg, .. } if max_deg < 2.0), "{err:?}");
        assert!(msg.starts_with("hand-eye: pure translation, rotation between pose pairs ≤ "), "{msg}");
        assert!(msg.ends_with("need ≥ 10° about two non-parallel axes"), "{msg}");
        eprintln!("{msg}");
    }
    let p: Vec<Vector3<f64>> = b.iter().map(translation_of).collect();
    let err = hand_eye_position_only(&a, &p, &PositionHandEyeOptions::default()).unwrap_err();
    assert!(matches!(err, CalibError::HandEyePureTranslation { .. }), "{err:?}");
}

#[test]
fn calib_handeye_rotation_about_one_axis_is_rejected() {
    let mut rng = ChaCha8Rng::seed_from_u64(25);
    // Turning the tool about one axis only: the translation along it stays unknown.
    let (a, b) = poses(&mut rng, 40, [0.0, 60.0, 0.0], &NOISE);
    let err = hand_eye_axyb(&a, &b, MIN_HAND_EYE_ROTATION_DEG).unwrap_err();
    assert!(matches!(err, CalibError::HandEyeSingleAxis { .. }), "{err:?}");
    assert!(err.to_string().contains("about two non-parallel axes"));
    assert!(matches!(hand_eye_axxb(&a, &b, MIN_HAND_EYE_ROTATION_DEG), Err(CalibError::HandEyeSingleAxis { .. })));
}

#[test]
fn calib_handeye_rejects_bad_input() {
    let mut rng = ChaCha8Rng::seed_from_u64(26);
    let (a, b) = poses(&mut rng, 10, [40.0, 40.0, 40.0], &NOISE);
    assert!(matches!(hand_eye_axxb(&a, &b[..9], 10.0), Err(CalibError::LengthMismatch { n_a: 10, n_b: 9, .. })));
    assert!(matches!(hand_eye_axyb(&a[..2], &b[..2], 10.0), Err(CalibError::TooFew { need: 3, got: 2, .. })));
    let p = vec![Vector3::zeros(); 4];
    assert!(matches!(
        hand_eye_position_only(&a[..4], &p, &PositionHandEyeOptions::default()),
        Err(CalibError::TooFew { need: 5, got: 4, .. })
    ));
}
