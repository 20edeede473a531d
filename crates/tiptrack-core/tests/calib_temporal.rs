//! Temporal calibration on two synthetic streams of one tool, seen by trackers with different
//! rates, noise, frames and clocks.

use nalgebra::{Matrix4, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use tiptrack_core::calib::{
    angular_speed_signal, rigid, rotation_exp, temporal_calibration, temporal_offset, CalibError, TemporalOptions,
};
use tiptrack_core::time::{from_seconds, seconds, Nanos};

fn gauss3(rng: &mut ChaCha8Rng, sigma: f64) -> Vector3<f64> {
    Vector3::from_fn(|_, _| rng.sample::<f64, _>(StandardNormal) * sigma)
}

/// Hand motion: per axis, a sum of sinusoids of 0.1–1.2 Hz and 5–30 mm with random phases.
struct Motion {
    terms: Vec<(usize, f64, f64, f64)>, // axis, amplitude mm, frequency Hz, phase
}

impl Motion {
    fn new(rng: &mut ChaCha8Rng) -> Self {
        let terms = (0..12)
            .map(|k| (k % 3, rng.random_range(5.0..30.0), rng.random_range(0.1..1.2), rng.random_range(0.0..std::f64::consts::TAU)))
            .collect();
        Self { terms }
    }
    fn at(&self, t: f64) -> Vector3<f64> {
        let mut p = Vector3::new(0.0, 0.0, -1500.0);
        for &(axis, a, f, ph) in &self.terms {
            p[axis] += a * (std::f64::consts::TAU * f * t + ph).sin();
        }
        p
    }
    /// Orientation: the same signals, scaled to radians, as a rotation vector.
    fn rotation_at(&self, t: f64) -> nalgebra::Matrix3<f64> {
        rotation_exp(&((self.at(t) - Vector3::new(0.0, 0.0, -1500.0)) * 0.01))
    }
}

/// Samples at `rate_hz` with ±`jitter` s time-stamp jitter over [t0, t0 + duration], stamped
/// `clock_offset` s late, in the frame `frame` (a rigid map), with position noise σ.
fn stream(
    rng: &mut ChaCha8Rng,
    m: &Motion,
    rate_hz: f64,
    duration: f64,
    clock_offset: f64,
    frame: &Matrix4<f64>,
    sigma: f64,
) -> Vec<(Nanos, Vector3<f64>)> {
    let n = (duration * rate_hz) as usize;
    (0..n)
        .map(|i| {
            let t = i as f64 / rate_hz + rng.random_range(-1e-3..1e-3);
            let p = m.at(t);
            let q = (frame * p.push(1.0)).xyz() + gauss3(rng, sigma);
            (from_seconds(t + clock_offset), q)
        })
        .collect()
}

fn em_frame() -> Matrix4<f64> {
    rigid(&rotation_exp(&Vector3::new(1.2, -0.4, 2.1)), &Vector3::new(150.0, -220.0, -1450.0))
}

#[test]
fn calib_temporal_recovers_offset_before_registration() {
    // Optical 60 Hz 0.25 mm in its frame; EM 40 Hz 0.5 mm in an unregistered frame, 73.4 ms late.
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let m = Motion::new(&mut rng);
    let d = 0.0734;
    let fixed = stream(&mut rng, &m, 60.0, 20.0, 0.0, &Matrix4::identity(), 0.25);
    let moving = stream(&mut rng, &m, 40.0, 20.0, d, &em_frame(), 0.5);
    let r = temporal_calibration(&fixed, &moving, &TemporalOptions::default()).unwrap();
    eprintln!("offset {:.5} s (true {d}), ± {:.5} s, peak NCC {:.3}", r.offset_s, r.uncertainty_s, r.peak_correlation);
    assert!((r.offset_s - d).abs() < 3.0 * r.uncertainty_s, "error {} vs u {}", r.offset_s - d, r.uncertainty_s);
    assert!(r.uncertainty_s < 2e-3 && r.uncertainty_s > 0.0);
    assert!(r.peak_correlation > 0.9);
    assert!((seconds(r.offset_ns) - r.offset_s).abs() < 1e-9);
    assert_eq!(r.lags_s.len(), r.correlation.len());
}

#[test]
fn calib_temporal_uncertainty_is_honest_over_monte_carlo() {
    // z = (d̂ − d)/u over 30 independent recordings; a jackknife u with 10 blocks makes z ~ t(9),
    // E z² = 9/7, and the mean of 30 such z² has a standard error ≈ 0.42.
    let mut rng = ChaCha8Rng::seed_from_u64(32);
    let runs = 30;
    let (mut z2, mut err2, mut u2) = (0.0, 0.0, 0.0);
    for k in 0..runs {
        let m = Motion::new(&mut rng);
        let d = rng.random_range(-0.3..0.3);
        let fixed = stream(&mut rng, &m, 60.0, 20.0, 0.0, &Matrix4::identity(), 0.25);
        let moving = stream(&mut rng, &m, 40.0, 20.0, d, &em_frame(), 0.5);
        let r = temporal_calibration(&fixed, &moving, &TemporalOptions::default()).unwrap_or_else(|e| panic!("run {k}: {e}"));
        z2 += ((r.offset_s - d) / r.uncertainty_s).powi(2) / runs as f64;
        err2 += (r.offset_s - d).powi(2) / runs as f64;
        u2 += r.uncertainty_s.powi(2) / runs as f64;
    }
    eprintln!("mean z² {z2:.3}; RMS error {:.3} ms, RMS stated u {:.3} ms", err2.sqrt() * 1e3, u2.sqrt() * 1e3);
    assert!(z2 > 0.4 && z2 < 2.6, "mean z² {z2}");
}

#[test]
fn calib_temporal_angular_speed_also_aligns_streams() {
    let mut rng = ChaCha8Rng::seed_from_u64(33);
    let m = Motion::new(&mut rng);
    let d = -0.041;
    let frame = em_frame();
    let mk = |rate: f64, off: f64, rng: &mut ChaCha8Rng, sigma_rad: f64, in_em: bool| -> Vec<(Nanos, Matrix4<f64>)> {
        (0..(20.0 * rate) as usize)
            .map(|i| {
                let t = i as f64 / rate;
                let r = m.rotation_at(t) * rotation_exp(&gauss3(rng, sigma_rad));
                let pose = rigid(&r, &m.at(t));
                (from_seconds(t + off), if in_em { frame * pose } else { pose })
            })
            .collect()
    };
    let opts = TemporalOptions { half_window_ns: 40_000_000, ..TemporalOptions::default() };
    let a = angular_speed_signal(&mk(60.0, 0.0, &mut rng, 0.1f64.to_radians(), false), &opts).unwrap();
    let b = angular_speed_signal(&mk(40.0, d, &mut rng, 0.3f64.to_radians(), true), &opts).unwrap();
    assert_eq!(a.unit, "deg/s");
    let r = temporal_offset(&a, &b, &opts).unwrap();
    eprintln!("angular: offset {:.5} s (true {d}) ± {:.5} s", r.offset_s, r.uncertainty_s);
    assert!((r.offset_s - d).abs() < 3.0 * r.uncertainty_s && r.uncertainty_s < 3e-3);
}

#[test]
fn calib_temporal_no_motion_says_so() {
    let mut rng = ChaCha8Rng::seed_from_u64(34);
    let still: Vec<(Nanos, Vector3<f64>)> = (0..600).map(|i| (i * 16_666_667, Vector3::new(1.0, 2.0, 3.0))).collect();
    let m = Motion::new(&mut rng);
    let moving = stream(&mut rng, &m, 40.0, 10.0, 0.0, &em_frame(), 0.5);
    let err = temporal_calibration(&still, &moving, &TemporalOptions::default()).unwrap_err();
    eprintln!("{err}");
    assert!(matches!(err, CalibError::TemporalNoMotion { stream: "fixed", std, .. } if std < 0.01), "{err:?}");
    assert!(err.to_string().starts_with("temporal: no motion in the fixed stream, speed std 0.00 mm/s, need ≥ 1.0 mm/s"));

    // Held still but noisy: the speed is all noise, so the streams cannot correlate.
    let noisy: Vec<(Nanos, Vector3<f64>)> =
        (0..1200).map(|i| (i * 16_666_667, Vector3::new(1.0, 2.0, 3.0) + gauss3(&mut rng, 0.25))).collect();
    let moving = stream(&mut rng, &m, 40.0, 20.0, 0.0, &em_frame(), 0.5);
    let err = temporal_calibration(&noisy, &moving, &TemporalOptions::default()).unwrap_err();
    eprintln!("{err}");
    assert!(matches!(err, CalibError::TemporalNoCorrelation { .. }), "{err:?}");
}

#[test]
fn calib_temporal_offset_beyond_the_lag_range_is_an_error_not_an_answer() {
    let mut rng = ChaCha8Rng::seed_from_u64(35);
    let m = Motion::new(&mut rng);
    let fixed = stream(&mut rng, &m, 60.0, 20.0, 0.0, &Matrix4::identity(), 0.25);
    let moving = stream(&mut rng, &m, 40.0, 20.0, 1.6, &em_frame(), 0.5);
    let opts = TemporalOptions { max_lag_ns: 1_000_000_000, ..TemporalOptions::default() };
    let err = temporal_calibration(&fixed, &moving, &opts).unwrap_err();
    eprintln!("{err}");
    assert!(matches!(err, CalibError::TemporalPeakAtEdge { .. } | CalibError::TemporalNoCorrelation { .. }), "{err:?}");
    // Widened, it is found.
    let opts = TemporalOptions { max_lag_ns: 2_000_000_000, ..opts };
    let r = temporal_calibration(&fixed, &moving, &opts).unwrap();
    assert!((r.offset_s - 1.6).abs() < 3.0 * r.uncertainty_s, "{} ± {}", r.offset_s, r.uncertainty_s);
}

#[test]
fn calib_temporal_rejects_bad_input() {
    let mut rng = ChaCha8Rng::seed_from_u64(36);
    let m = Motion::new(&mut rng);
    let mut fixed = stream(&mut rng, &m, 60.0, 10.0, 0.0, &Matrix4::identity(), 0.25);
    let moving = stream(&mut rng, &m, 40.0, 10.0, 0.0, &Matrix4::identity(), 0.25);
    // Too short to overlap 5 s at every lag... it is 10 s, so ask for 12.
    let opts = TemporalOptions { min_overlap_ns: 12_000_000_000, ..TemporalOptions::default() };
    assert!(matches!(temporal_calibration(&fixed, &moving, &opts), Err(CalibError::TemporalShortOverlap { .. })));
    fixed.swap(10, 11);
    assert!(matches!(
        temporal_calibration(&fixed, &moving, &TemporalOptions::default()),
        Err(CalibError::TimeNotIncreasing { index: 11, .. })
    ));
}
