//! An acoustic sensor through the one estimator: bad ranges counted and the rest used, a beacon
//! that never answers, fewer than 3 ranges (the covariance grows along what they do not see), a
//! start from 3 ranges by another sensor's tip, and the configurations refused.

use nalgebra::Vector3;
use tiptrack_estimator::{Estimator, EstimatorConfig, Method, Sample, SensorConfig, SensorKind};

const MS: i64 = 1_000_000;
const BEACONS: [[f64; 3]; 5] = [[-150.0, -150.0, -100.0], [150.0, -150.0, -120.0], [0.0, 170.0, -90.0], [20.0, 10.0, 150.0], [-140.0, 120.0, 80.0]];

fn acoustic(beacons: &[[f64; 3]]) -> SensorConfig {
    let mut s = SensorConfig::new("acoustic", "AcousticRanges", SensorKind::Acoustic);
    s.beacons_mm = beacons.to_vec();
    s
}

fn estimator(sensors: Vec<SensorConfig>, method: Method) -> Estimator {
    let mut c = EstimatorConfig::with_sensors(sensors);
    c.method = method;
    Estimator::new(&c).unwrap()
}

fn ranges(p: Vector3<f64>, beacons: &[[f64; 3]]) -> Vec<f64> {
    beacons.iter().map(|b| (p - Vector3::from(*b)).norm()).collect()
}

const TIP: [f64; 3] = [12.0, -30.0, 20.0];

#[test]
fn bad_ranges_are_counted_and_the_good_ones_used() {
    let mut e = estimator(vec![acoustic(&BEACONS)], Method::AcousticOnly);
    let p = Vector3::from(TIP);
    let mut t = 1_000 * MS;
    for k in 0..40 {
        let mut r = ranges(p, &BEACONS);
        match k {
            10 => r[0] = -5.0,
            11 => r[1] = f64::INFINITY,
            12 => r[2] = 1e6,
            13 => r[3] += 25.0, // a late echo (multipath)
            _ => {}
        }
        r[4] = f64::NAN; // this beacon never answers
        e.on_sample(0, t, t + 5 * MS, &Sample::Ranges { mm: r });
        t += 50 * MS;
    }
    let s = &e.status()[0];
    let a = s.acoustic.expect("an acoustic status");
    assert_eq!((a.absurd, a.outliers, a.missing), (3, 1, 40), "{a:?}");
    assert_eq!(a.not_started, 0, "four beacons answer: the track starts");
    assert_eq!(s.updates, 40, "every epoch used (its good ranges)");
    let out = e.output(t).unwrap();
    let got = Vector3::new(out.tip_to_reference[0][3], out.tip_to_reference[1][3], out.tip_to_reference[2][3]);
    assert!((got - p).norm() < 0.05, "{got} vs {p}");
    // A wrong count of values is refused, not guessed.
    e.on_sample(0, t, t + 5 * MS, &Sample::Ranges { mm: vec![100.0; 3] });
    assert_eq!(e.status()[0].rejected, s.rejected + 1);
}

#[test]
fn four_beacons_one_silent_never_start_alone_but_start_from_another_sensors_tip() {
    let four = &BEACONS[..4];
    let silent = |p: Vector3<f64>| {
        let mut r = ranges(p, four);
        r[3] = f64::NAN;
        r
    };
    let p = Vector3::from(TIP);
    // Alone: three ranges have two mirror solutions; counted, no output made up.
    let mut e = estimator(vec![acoustic(four)], Method::AcousticOnly);
    for k in 0..10 {
        e.on_sample(0, k * 50 * MS, k * 50 * MS + 5 * MS, &Sample::Ranges { mm: silent(p) });
    }
    assert_eq!(e.status()[0].acoustic.unwrap().not_started, 10);
    assert!(e.output(500 * MS).is_none());
    // With an optical tool seeing the tip, the side is known: the ranges start and are used.
    let optical = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
    let mut e = estimator(vec![optical, acoustic(four)], Method::AcousticOnly);
    let pose = Sample::Pose { matrix: [[1.0, 0.0, 0.0, TIP[0] + 0.3], [0.0, 1.0, 0.0, TIP[1]], [0.0, 0.0, 1.0, TIP[2]], [0.0, 0.0, 0.0, 1.0]] };
    for k in 0..10 {
        let t = k * 50 * MS;
        e.on_sample(0, t, t + 2 * MS, &pose);
        e.on_sample(1, t + MS, t + 5 * MS, &Sample::Ranges { mm: silent(p) });
    }
    let a = e.status()[1].acoustic.unwrap();
    assert_eq!(a.not_started, 0, "{a:?}");
    let out = e.output(500 * MS).unwrap();
    let got = Vector3::new(out.tip_to_reference[0][3], out.tip_to_reference[1][3], out.tip_to_reference[2][3]);
    // Three ranges and the scale's prior: the point, not the hint (0.3 mm off) nor the mirror.
    assert!((got - p).norm() < 3.0 * out.position_cov[0][0].max(out.position_cov[1][1]).max(out.position_cov[2][2]).sqrt(), "{got} vs {p}");
}

#[test]
fn two_ranges_leave_a_direction_unobserved_and_the_covariance_says_which() {
    let mut e = estimator(vec![acoustic(&BEACONS[..4])], Method::AcousticOnly);
    let p = Vector3::from(TIP);
    let mut t = 0;
    // 1 s of four ranges, then 0.25 s of two (the tracker takes 5 such epochs, then coasts).
    for k in 0..25 {
        let mut r = ranges(p, &BEACONS[..4]);
        if k >= 20 {
            r[2] = f64::NAN;
            r[3] = f64::NAN;
        }
        e.on_sample(0, t, t + 5 * MS, &Sample::Ranges { mm: r });
        t += 50 * MS;
    }
    let a = e.status()[0].acoustic.unwrap();
    assert_eq!(a.underdetermined, 5, "{a:?}");
    t -= 45 * MS;
    let out = e.output(t).unwrap();
    let c = nalgebra::Matrix3::from_fn(|i, j| out.position_cov[i][j]);
    // Two ranges fix two directions; across both lines of sight (as seen from the estimate: it
    // has wandered along the unobserved one) nothing is known but the motion's spread.
    let q = Vector3::new(out.tip_to_reference[0][3], out.tip_to_reference[1][3], out.tip_to_reference[2][3]);
    let u0 = (q - Vector3::from(BEACONS[0])).normalize();
    let u1 = (q - Vector3::from(BEACONS[1])).normalize();
    let across = u0.cross(&u1).normalize();
    let eig = c.symmetric_eigen();
    let k = eig.eigenvalues.imax();
    let angle = eig.eigenvectors.column(k).dot(&across).abs().min(1.0).acos().to_degrees();
    assert!(eig.eigenvalues[k] > 10.0 * eig.eigenvalues.min(), "{:?}", eig.eigenvalues);
    assert!(angle < 10.0, "largest σ² {:.1} is {angle:.1}° from across the lines of sight", eig.eigenvalues[k]);
    for b in &BEACONS[..2] {
        let (got, want) = ((q - Vector3::from(*b)).norm(), (p - Vector3::from(*b)).norm());
        assert!((got - want).abs() < 1.0, "the two ranges still hold the estimate: {got} vs {want}");
    }
}

#[test]
fn an_acoustic_configuration_that_cannot_work_is_refused_naming_the_key() {
    let refused = |s: SensorConfig, key: &str| {
        let e = Estimator::new(&EstimatorConfig::with_sensors(vec![s])).err().expect("refused").to_string();
        assert!(e.contains(key), "{key}: {e}");
    };
    refused(acoustic(&BEACONS[..3]), "beacons_mm");
    refused(acoustic(&[[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0, 100.0, 0.0], [100.0, 100.0, 0.0]]), "beacons_mm");
    refused(acoustic(&[[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [200.0, 0.0, 0.0], [300.0, 0.0, 0.0]]), "beacons_mm");
    refused(acoustic(&[[0.0, 0.0, f64::NAN], [100.0, 0.0, 0.0], [0.0, 100.0, 0.0], [0.0, 0.0, 100.0]]), "beacons_mm");
    let mut s = acoustic(&BEACONS);
    s.speed_of_sound_sd = Some(0.5);
    refused(s, "speed_of_sound_sd");
    let mut s = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
    s.beacons_mm = BEACONS.to_vec();
    refused(s, "beacons_mm");
    // Online is its default beside an optical tracker; a drift contradicts it.
    let optical = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
    let mut s = acoustic(&BEACONS);
    s.clock = Some(tiptrack_estimator::ClockMode::Online);
    s.clock_drift_ppm = Some(5.0);
    let e = Estimator::new(&EstimatorConfig::with_sensors(vec![optical, s])).err().unwrap().to_string();
    assert!(e.contains("clock_drift_ppm"), "{e}");
    let e = Estimator::new(&{
        let mut c = EstimatorConfig::with_sensors(vec![SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical)]);
        c.method = Method::AcousticOnly;
        c
    })
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("acoustic_only needs an acoustic sensor"), "{e}");
}
