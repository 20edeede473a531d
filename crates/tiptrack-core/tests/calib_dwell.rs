//! Dwell detection: synthetic landmark touches with known positions, and the PLUS landmark
//! recording `EightLandmarkPointsTrackedForPhantomRegistration.igs.mha`.

use nalgebra::{Matrix4, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use tiptrack_core::calib::{detect_dwells, detect_pivot_dwells, rigid, rigid_inverse, rotation_exp, CalibError, DwellOptions};
use tiptrack_core::time::{from_seconds, Nanos};

fn gauss3(rng: &mut ChaCha8Rng, sigma: f64) -> Vector3<f64> {
    Vector3::from_fn(|_, _| rng.sample::<f64, _>(StandardNormal) * sigma)
}

#[test]
fn calib_dwell_finds_synthetic_landmarks() {
    // Five landmarks, 2–3 s dwells joined by 1.5 s moves, 20 Hz, 0.2 mm noise; the stylus also
    // tilts a little about its tip while resting, so the tip offset matters.
    let mut rng = ChaCha8Rng::seed_from_u64(41);
    let tip = Vector3::new(0.0, 0.0, -150.0);
    let marks: Vec<Vector3<f64>> =
        (0..5).map(|k| Vector3::new(40.0 * k as f64, 25.0 * (k % 2) as f64, -1400.0 + 10.0 * k as f64)).collect();
    let mut poses: Vec<(Nanos, Matrix4<f64>)> = Vec::new();
    let mut t = 0.0;
    let dt = 0.05;
    let mut truth_windows = Vec::new();
    for (k, m) in marks.iter().enumerate() {
        let dwell = 2.0 + 0.25 * k as f64;
        let start = t;
        while t < start + dwell {
            let r = rotation_exp(&(gauss3(&mut rng, 0.5f64.to_radians()) + Vector3::new(0.3, 0.1, 0.0)));
            let p = m - r * tip + gauss3(&mut rng, 0.2);
            poses.push((from_seconds(t), rigid(&r, &p)));
            t += dt;
        }
        truth_windows.push((start, t));
        if let Some(next) = marks.get(k + 1) {
            let s0 = t;
            while t < s0 + 1.5 {
                let s = (t - s0) / 1.5;
                let q = m + (next - m) * s + Vector3::new(0.0, 0.0, 30.0 * (std::f64::consts::PI * s).sin());
                let r = rotation_exp(&Vector3::new(0.3, 0.1, 0.0));
                poses.push((from_seconds(t), rigid(&r, &(q - r * tip))));
                t += dt;
            }
        }
    }
    let opts = DwellOptions { tip_offset: tip, ..DwellOptions::default() };
    let dwells = detect_dwells(&poses, &opts).unwrap();
    assert_eq!(dwells.len(), 5, "{dwells:#?}");
    for ((d, m), (t0, t1)) in dwells.iter().zip(&marks).zip(&truth_windows) {
        let err = (d.position - m).norm();
        // Mean of ≥ 30 samples of 0.2 mm/axis noise: 1σ ≈ 0.06 mm in 3-D.
        assert!(err < 0.25, "landmark off by {err} mm");
        assert!(d.rms_mm < 0.5);
        let (s, e) = (d.start_ns as f64 * 1e-9, d.end_ns as f64 * 1e-9);
        assert!(s > t0 - 0.2 && e < t1 + 0.2 && e - s > 0.8 * (t1 - t0), "window {s}..{e} vs {t0}..{t1}");
    }
    // Without the tip offset the tilt moves the tracked origin (0.5° at 150 mm ≈ 1.3 mm): the
    // radius must then be wider, which is why the option exists.
    let origin = detect_dwells(&poses, &DwellOptions::default()).unwrap();
    assert!(origin.len() != 5 || origin.iter().any(|d| d.rms_mm > 0.5));
}

#[test]
fn calib_dwell_rejects_bad_input() {
    let p = vec![(0, Matrix4::identity()), (0, Matrix4::identity())];
    assert!(matches!(detect_dwells(&p, &DwellOptions::default()), Err(CalibError::TimeNotIncreasing { index: 1, .. })));
    let opts = DwellOptions { radius_mm: 0.0, ..DwellOptions::default() };
    assert!(matches!(detect_dwells(&p, &opts), Err(CalibError::BadParameter { name: "radius_mm", .. })));
    assert_eq!(detect_dwells(&[], &DwellOptions::default()).unwrap(), vec![]);
}

/// Minimal reader for this test only (the project's PLUS reader lives in the Python face):
/// `Seq_FrameNNNN_<Name>Transform = 16 numbers`, `…TransformStatus`, `…Timestamp` (s).
fn read_plus(path: &str, from: &str, to: &str) -> Option<Vec<(Nanos, Matrix4<f64>, bool)>> {
    let bytes = std::fs::read(path).ok()?;
    let text = String::from_utf8_lossy(&bytes);
    // Per frame: time stamp, `from` pose, `to` pose, all statuses OK.
    type Frame = (Option<f64>, Option<Matrix4<f64>>, Option<Matrix4<f64>>, bool);
    let mut frames: std::collections::BTreeMap<usize, Frame> = Default::default();
    for line in text.lines() {
        let Some(rest) = line.strip_prefix("Seq_Frame") else { continue };
        let Some((key, value)) = rest.split_once(" = ") else { continue };
        let Some((num, field)) = key.split_once('_') else { continue };
        let Ok(i) = num.parse::<usize>() else { continue };
        let f = frames.entry(i).or_insert((None, None, None, true));
        let matrix = || {
            let v: Vec<f64> = value.split_whitespace().filter_map(|x| x.parse().ok()).collect();
            (v.len() == 16).then(|| Matrix4::from_row_slice(&v))
        };
        if field == "Timestamp" {
            f.0 = value.trim().parse().ok();
        } else if field == format!("{from}Transform") {
            f.1 = matrix();
        } else if field == format!("{to}Transform") {
            f.2 = matrix();
        } else if field.ends_with("TransformStatus") && value.trim() != "OK" {
            f.3 = false;
        }
    }
    Some(
        frames
            .values()
            .filter_map(|(t, a, b, ok)| Some((from_seconds((*t)?), rigid_inverse(&(*b)?) * (*a)?, *ok)))
            .collect(),
    )
}

#[test]
fn calib_dwell_finds_the_eight_plus_landmarks() {
    // The shared data sit beside the repository (../shared/data/plus); TIPTRACK_PLUS_DATA overrides.
    let dir = std::env::var("TIPTRACK_PLUS_DATA")
        .unwrap_or_else(|_| concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data/plus").to_string());
    let path = format!("{dir}/EightLandmarkPointsTrackedForPhantomRegistration.igs.mha");
    let Some(frames) = read_plus(&path, "StylusToTracker", "ReferenceToTracker") else {
        eprintln!("skipped: {path} not found");
        return;
    };
    // StylusToReference, valid frames only.
    let poses: Vec<(Nanos, Matrix4<f64>)> = frames.iter().filter(|f| f.2).map(|f| (f.0, f.1)).collect();
    assert!(poses.len() > 900, "{} valid frames", poses.len());
    let (tip, dwells) = detect_pivot_dwells(&poses, &DwellOptions::default(), 5.0).unwrap();
    eprintln!("tip offset {tip:?}");
    for d in &dwells {
        eprintln!(
            "{:7.2}–{:7.2} s  ({:7.2}, {:7.2}, {:7.2}) mm  rms {:.2} mm  n {}  rotation {:.1}°",
            d.start_ns as f64 * 1e-9,
            d.end_ns as f64 * 1e-9,
            d.position.x,
            d.position.y,
            d.position.z,
            d.rms_mm,
            d.samples,
            d.rotation_deg
        );
    }
    // Eight pivoted touches; the tool lying still at the start and end is a dwell too, unrotated.
    let landmarks: Vec<_> = dwells.iter().filter(|d| d.rotation_deg >= 5.0).collect();
    assert_eq!(landmarks.len(), 8, "{dwells:#?}");
    assert!(dwells.iter().all(|d| d.rotation_deg.is_finite()));
    assert!(dwells.iter().filter(|d| d.rotation_deg < 5.0).all(|d| d.rotation_deg < 1.0));
    // The phantom: four landmarks on each of two parallel faces 133 mm apart, each within the
    // tip scatter of its face's mean height.
    let mut z: Vec<f64> = landmarks.iter().map(|d| d.position.z).collect();
    z.sort_by(f64::total_cmp);
    let (low, high) = (&z[..4], &z[4..]);
    assert!(low.iter().all(|v| (v - low[0]).abs() < 1.5) && high.iter().all(|v| (v - high[0]).abs() < 1.5), "{z:?}");
    assert!((high[0] - low[0] - 133.0).abs() < 3.0, "{z:?}");
    assert!(landmarks.iter().all(|d| d.rms_mm < 1.0 && d.samples >= 40));
    let tip = tip.expect("pivots found");
    assert!((tip.norm() - 111.4).abs() < 2.0, "tip {tip}");
}
