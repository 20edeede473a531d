//! The motion's q found online (motion_noise.rs) from what moves between two samples, not from a
//! bias they share: an EM coil's uncorrected-distortion allowance (a field that moves with the
//! tip) must not make a fast move look slow.

mod common;

use common::{pose, uniform};
use tiptrack_estimator::{Estimator, EstimatorConfig, SensorConfig, SensorKind};

const MS: i64 = 1_000_000;

/// One EM coil at 40 Hz (0.1 mm of jitter) with the distortion allowance `distortion_sd_mm`: the
/// tip still for 3 s, then sweeps of ±20 mm at 1.3 Hz (170 mm/s); the q in force at the end of
/// each part (mm²/s³).
fn q_found(distortion_sd_mm: f64) -> (f64, f64) {
    let mut s = SensorConfig::new("em", "EM1ToEmTracker", SensorKind::Em);
    s.clock_offset_ms = Some(0.0);
    s.distortion_sd_mm = Some(distortion_sd_mm);
    let mut e = Estimator::new(&EstimatorConfig::with_sensors(vec![s])).unwrap();
    let mut still = f64::NAN;
    for k in 0..240u64 {
        let t = k as i64 * 25 * MS;
        let sec = t as f64 * 1e-9;
        let x = if sec < 3.0 { 0.0 } else { 20.0 * (std::f64::consts::TAU * 1.3 * (sec - 3.0)).sin() };
        let p = [x + 0.17 * uniform(k, 0), 0.17 * uniform(k, 1), -200.0 + 0.17 * uniform(k, 2)];
        e.on_sample(0, t, t + 5 * MS, &pose(p));
        if k == 119 {
            still = e.motion_q_mm2_s3();
        }
    }
    (still, e.motion_q_mm2_s3())
}

#[test]
fn a_distortion_allowance_does_not_hide_the_motion_from_the_q_bank() {
    let (still0, moving0) = q_found(0.0);
    let (still3, moving3) = q_found(3.0);
    eprintln!("q still / moving: allowance 0 mm {still0:.0} / {moving0:.0}, 3 mm {still3:.0} / {moving3:.0}");
    // The sweep (1400 mm/s² at its turns) is seen as motion: q well above the still hand's.
    // (The coil's jitter found online, 0.13 mm here, is below the datasheet's 0.28: scored at
    // it, the bank took part of the sweep for a 10× burst of noise, q 9780; geometry.rs
    // `bank_covariance` keeps the bank's R at the configured figure.)
    assert!(moving0 > 10.0 * still0, "allowance 0: q still {still0:.0}, moving {moving0:.0}");
    // And the same q whatever the allowance: it is no noise between two samples (with it in the
    // bank's R: 1202 / 30543 here; on r15-lab seed 5006 q stayed at the grid's floor for 0.15 s
    // into a 370 mm/s move, docs/results.md session 18).
    assert!((moving3 / moving0 - 1.0).abs() < 1e-9 && (still3 / still0 - 1.0).abs() < 1e-9, "allowance 3 mm: q {still3:.0} / {moving3:.0}");
}
