//! The instrument's orientation as the estimator tracks it (orientation.rs, issue 14): the
//! output's rotation is the filtered tool's, with a covariance that holds; a rigid EM coil keeps it
//! through an optical dropout once its rotation to the tool is learned; a 5-DoF coil's roll is
//! never claimed; a pose that is no rotation is refused and counted while the rest goes on.

use nalgebra::{Matrix2, Matrix3, Rotation3, Vector2, Vector3};
use tiptrack_core::stats::average_chi2_band;
use tiptrack_estimator::{Estimator, EstimatorConfig, Method, Sample, SensorConfig, SensorKind};

const MS: i64 = 1_000_000;

/// N(0, 1) draws from a 64-bit LCG (Box–Muller).
struct Gauss(u64);

impl Gauss {
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }
    fn next(&mut self) -> f64 {
        let (a, b) = (self.uniform(), self.uniform());
        (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
    }
    fn vec3(&mut self, sd: f64) -> Vector3<f64> {
        Vector3::new(self.next(), self.next(), self.next()) * sd
    }
}

/// The tool's true rotation at `s` seconds (slow turns of ±20°, a steady roll) and position.
fn truth(s: f64) -> (Rotation3<f64>, Vector3<f64>) {
    let r = Rotation3::from_scaled_axis(Vector3::new(0.35 * (0.5 * s).sin(), 0.25 * (0.3 * s).cos(), 0.15 * s));
    (r, Vector3::new(40.0 * (0.9 * s).sin(), 25.0 * (0.6 * s).cos(), -200.0))
}

fn pose(r: &Rotation3<f64>, p: &Vector3<f64>) -> Sample {
    let m = r.matrix();
    Sample::Pose { matrix: [[m[(0, 0)], m[(0, 1)], m[(0, 2)], p.x], [m[(1, 0)], m[(1, 1)], m[(1, 2)], p.y], [m[(2, 0)], m[(2, 1)], m[(2, 2)], p.z], [0.0, 0.0, 0.0, 1.0]] }
}

fn optical() -> SensorConfig {
    let mut s = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
    s.tip_offset_mm = [0.0, 0.0, -150.0];
    s.noise_mm = Some(0.1);
    s.orientation_noise_deg = Some(0.2);
    s
}

/// A coil rigid on the tool, turned by `mount` from it (CoilToTool), `dof` 5 or 6.
fn coil(dof: u8) -> SensorConfig {
    let mut s = SensorConfig::new("em", "CoilToTracker", SensorKind::Em);
    s.dof = Some(dof);
    s.noise_mm = Some(0.3);
    s.orientation_noise_deg = Some(0.3);
    s.clock_offset_ms = Some(0.0);
    s.distortion_sd_mm = Some(0.0);
    s
}

fn mount() -> Rotation3<f64> {
    Rotation3::from_scaled_axis(Vector3::new(0.4, -0.3, 1.0))
}

/// 2-dof NEES of the output's z axis against the true one, in the plane across the estimate.
fn heading_nees(est: &Matrix3<f64>, cov: &[[f64; 3]; 3], truth: &Vector3<f64>) -> f64 {
    let a = est.column(2).into_owned();
    let helper = if a.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
    let b1 = (helper - a * a.dot(&helper)).normalize();
    let b2 = a.cross(&b1);
    let c = Matrix3::from_fn(|i, j| cov[i][j]);
    let e = Vector2::new(b1.dot(truth), b2.dot(truth));
    let s = Matrix2::new(b1.dot(&(c * b1)), b1.dot(&(c * b2)), b2.dot(&(c * b1)), b2.dot(&(c * b2)));
    (e.transpose() * s.try_inverse().unwrap() * e)[0]
}

fn angle_deg(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    Rotation3::from_matrix_unchecked(a.transpose() * b).angle().to_degrees()
}

#[test]
fn the_output_rotation_is_the_filtered_tools_and_its_covariance_holds() {
    let sd = 0.2f64.to_radians();
    let (mut nees, mut n, mut err2, mut raw2) = (0.0, 0, 0.0, 0.0);
    for run in 0..8u64 {
        let mut g = Gauss(1000 + run);
        let mut e = Estimator::for_methods(&EstimatorConfig::with_sensors(vec![optical()]), &[Method::Fused]).unwrap();
        for k in 0..=1200i64 {
            let t = k * 50 * MS / 3;
            let s = t as f64 * 1e-9;
            let (r, p) = truth(s);
            let seen = Rotation3::from_scaled_axis(g.vec3(sd)) * r;
            e.on_sample(0, t, t + 5 * MS, &pose(&seen, &(p + g.vec3(0.1))));
            // Scored every 2 s after the first (errors 2 s apart are nearly independent).
            if k >= 120 && k % 120 == 0 {
                let o = e.output_as(t, Method::Fused).expect("an output");
                let est = Matrix3::from_fn(|i, j| o.tip_to_reference[i][j]);
                let cov = o.heading_cov.expect("the tracked orientation states the axis' covariance");
                assert!(o.rotation_cov.is_some());
                nees += heading_nees(&est, &cov, &(r * Vector3::z()));
                n += 1;
                err2 += angle_deg(&est, r.matrix()).powi(2);
                raw2 += angle_deg(seen.matrix(), r.matrix()).powi(2);
            }
        }
        let st = e.orientation().expect("a track");
        assert_eq!((st.not_a_rotation, st.non_finite), (0, 0));
    }
    let (lo, hi) = average_chi2_band(n, 2, 0.99);
    let anees = nees / n as f64;
    assert!(anees > lo && anees < hi, "heading ANEES {anees:.2} outside [{lo:.2}, {hi:.2}] over {n}");
    // Filtered: well under one pose's error (3-D RMS 0.35°).
    let (rms, raw) = ((err2 / n as f64).sqrt(), (raw2 / n as f64).sqrt());
    assert!(rms < 0.7 * raw, "rotation RMS {rms:.3}° against the poses' {raw:.3}°");
}

/// The tool's rotation error (degrees) at most, and at the end, once the optical is lost at 10 s
/// with a rigid coil of `dof` on the tool.
fn through_a_dropout(dof: u8) -> (f64, f64) {
    let config = EstimatorConfig::with_sensors(vec![optical(), coil(dof)]);
    let mut e = Estimator::for_methods(&config, &[Method::Fused]).unwrap();
    let mut g = Gauss(7);
    let c = mount();
    let (mut worst, mut axis_worst): (f64, f64) = (0.0, 0.0);
    for k in 0..=20_000 {
        let t = k as i64 * MS;
        let s = t as f64 * 1e-9;
        let (r, p) = truth(s);
        if k % 17 == 0 && k < 10_000 {
            e.on_sample(0, t, t + 5 * MS, &pose(&(Rotation3::from_scaled_axis(g.vec3(0.2f64.to_radians())) * r), &p));
        }
        if k % 25 == 0 {
            let mut rc = Rotation3::from_scaled_axis(g.vec3(0.3f64.to_radians())) * r * c.inverse();
            if dof == 5 {
                // Its z only: the smallest turn from the tracker's z onto it.
                rc = Rotation3::rotation_between(&Vector3::z(), &(rc * Vector3::z())).unwrap();
            }
            e.on_sample(1, t, t + 20 * MS, &pose(&rc, &(p + r * Vector3::new(0.0, 10.0, 0.0))));
        }
        if k >= 11_000 && k % 500 == 0 {
            let o = e.output_as(t, Method::Fused).expect("an output");
            let est = Matrix3::from_fn(|i, j| o.tip_to_reference[i][j]);
            worst = worst.max(angle_deg(&est, r.matrix()));
            // The coil's own axis in the tool frame, b = C⁻¹ z: what a 5-DoF coil sees.
            let b = c.inverse() * Vector3::z();
            axis_worst = axis_worst.max((est * b).angle(&(r * b)).to_degrees());
        }
    }
    assert!(e.orientation().unwrap().updates > 500);
    (worst, axis_worst)
}

#[test]
fn a_rigid_coil_keeps_the_orientation_through_an_optical_dropout() {
    let (worst, _) = through_a_dropout(6);
    assert!(worst < 1.5, "the coil kept the tool's rotation within {worst:.2}°");
    // A 5-DoF coil keeps its own axis' part of it (the roll about it is not seen).
    let (_, axis) = through_a_dropout(5);
    assert!(axis < 1.5, "a 5-DoF coil kept its axis in the tool within {axis:.2}°");
}

#[test]
fn a_five_dof_coil_alone_finds_the_axis_and_never_claims_the_roll() {
    let config = EstimatorConfig::with_sensors(vec![coil(5)]);
    let mut e = Estimator::for_methods(&config, &[Method::Fused]).unwrap();
    let mut g = Gauss(11);
    let mut last = None;
    for k in 0..400 {
        let t = k as i64 * 25 * MS;
        let (r, p) = truth(t as f64 * 1e-9);
        let axis = Rotation3::from_scaled_axis(g.vec3(0.3f64.to_radians())) * r * Vector3::z();
        // A 5-DoF coil's rotation: its z, any roll (the smallest turn from Reference's z).
        let seen = Rotation3::rotation_between(&Vector3::z(), &axis).unwrap();
        e.on_sample(0, t, t + 20 * MS, &pose(&seen, &p));
        last = Some((t, r));
    }
    let (t, r) = last.unwrap();
    let o = e.output_as(t, Method::Fused).unwrap();
    let est = Matrix3::from_fn(|i, j| o.tip_to_reference[i][j]);
    let a = est.column(2).into_owned();
    assert!(a.angle(&(r * Vector3::z())).to_degrees() < 1.0);
    let rc = Matrix3::from_fn(|i, j| o.rotation_cov.unwrap()[i][j]);
    let roll_sd = (a.transpose() * rc * a)[0].sqrt();
    assert!(roll_sd > 3.0, "roll σ {:.1}° claims a value", roll_sd.to_degrees());
    let h = Matrix3::from_fn(|i, j| o.heading_cov.unwrap()[i][j]);
    assert!(h.trace().sqrt().to_degrees() < 0.5, "the axis is known: σ {:.2}°", h.trace().sqrt().to_degrees());
}

#[test]
fn a_pose_that_is_no_rotation_is_refused_and_counted_and_the_rest_goes_on() {
    let mut e = Estimator::for_methods(&EstimatorConfig::with_sensors(vec![optical()]), &[Method::Fused]).unwrap();
    let (r, p) = truth(0.0);
    for k in 0..30 {
        let t = k as i64 * 20 * MS;
        let sample = match k {
            // A scale (wrong units in a matrix), a reflection, a NaN.
            10 => pose(&Rotation3::from_matrix_unchecked(r.matrix() * 1.01), &p),
            11 => pose(&Rotation3::from_matrix_unchecked(r.matrix() * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0))), &p),
            12 => {
                let mut m = pose(&r, &p);
                if let Sample::Pose { matrix } = &mut m {
                    matrix[0][1] = f64::NAN;
                }
                m
            }
            _ => pose(&r, &p),
        };
        e.on_sample(0, t, t + 5 * MS, &sample);
    }
    let st = &e.status()[0];
    assert_eq!(st.not_a_rotation, 3, "{st:?}");
    assert!(st.rejected >= 3);
    assert!(st.updates >= 26, "the good poses all used: {}", st.updates);
    let o = e.output_as(29 * 20 * MS, Method::Fused).unwrap();
    assert!(angle_deg(&Matrix3::from_fn(|i, j| o.tip_to_reference[i][j]), r.matrix()) < 0.2);
}
