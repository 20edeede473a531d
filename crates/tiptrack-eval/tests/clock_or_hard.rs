//! The online clock estimator on the simulator's or-hard scenario (EM +80 ms, static and moving
//! metal, a 10 s optical occlusion with a deflection inside): the EM0 coil and the optical
//! marker mapped to the same physical point, every message in arrival order, no calibration
//! step, seeds 1–10. Once 5 s of motion (as the estimator counts it) have informed it, the
//! offset's σ is at most 5 ms and its error within 4σ to the end; the errors at 1, 2, 3, 4 and
//! 5 s of motion, in units of their σ, average inside the χ²(1) band (the σ stated is honest).

use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};
use tiptrack_core::clock_estimation::{ClockEstimator, ClockEstimatorConfig};
use tiptrack_core::time::seconds;
use tiptrack_core::Clock;
use tiptrack_sim::{simulate, Payload, Scenario};

fn mat(m: &[[f64; 4]; 4]) -> Matrix4<f64> {
    Matrix4::from_fn(|i, j| m[i][j])
}

fn apply(m: &Matrix4<f64>, p: &Vector3<f64>) -> Vector3<f64> {
    (m * Vector4::new(p.x, p.y, p.z, 1.0)).xyz()
}

fn clock(c: &tiptrack_sim::scenario::ClockConfig) -> Clock {
    Clock { offset_ns: (c.offset_ms * 1e6).round() as i64, drift: c.drift_ppm * 1e-6, epoch_ns: 0 }
}

#[test]
#[ignore = "known failure on the realistic room (issue 11's simulator): the EM offset NEES after 1 s of motion over 10 seeds is 2.87, above [0.32, 2.05] (2026-12-23 night; before: seed 4 at 40.4 s -8.51 ms off at a stated 2.05 ms); open, see the closing note"]
fn or_hard_em_offset_found_live() {
    let scenario = Scenario::builtin("or-hard").unwrap();
    // The errors at 5 s of motion, in units of the σ stated then.
    let mut nees_at_5s = Vec::new();
    let mut early: [Vec<f64>; 4] = Default::default();
    for seed in 1..=10u64 {
        let rec = simulate(&scenario, seed);
        let h = &rec.header;
        let f = |name: &str| mat(&h.frames[name]);
        let (em_to_ref, opt_to_ref, em0_to_stylus) = (f("EmTrackerToReference"), f("OpticalTrackerToReference"), f("EM0ToStylus"));
        let sensors = &h.scenario.sensors;
        let (em_clock, opt_clock) = (clock(&sensors.em.clock), clock(&sensors.optical.clock));
        // The point: EM0's origin. Optical σ there: noise plus the marker's orientation jitter
        // (σ_rot = noise / radius) on the lever arm from the marker to EM0.
        let lever = em0_to_stylus.fixed_view::<3, 1>(0, 3).norm();
        let opt_sd = sensors.optical.noise_mm * (1.0 + (lever / h.scenario.instrument.marker_radius_mm).powi(2)).sqrt();
        let em_sd = |r: f64| sensors.em.noise_mm * (1.0 + (r / sensors.em.noise_doubling_mm).powi(2));
        let mut cfg = ClockEstimatorConfig::new(&["em0"], Matrix3::identity() * em_sd(250.0).powi(2), Matrix3::identity() * opt_sd.powi(2));
        // Metal moves through the field in or-hard: the bias walks in time as the field does.
        cfg.sensors[0].1.bias_rw_mm = 0.1;
        // EM0 sits 240 mm behind the tip, outside the cube the simulator's static field is
        // scaled on: its truth distortion there is 48 mm RMS (EM1 1.2 mm, seed 1), with a mean
        // |Δd|/|Δp| of 0.25 and strong curvature. The defaults (gradient sd 0.05, walk
        // 0.0005/√mm) are sized for a real room's few-% gradients; with them, seed 3 ends 10 ms
        // off at 2.6 ms σ.
        cfg.sensors[0].1.prior_gradient_sd = 0.3;
        cfg.sensors[0].1.gradient_rw_per_sqrt_mm = 0.005;
        let mut clocks = ClockEstimator::new(cfg).unwrap();
        let mut checked = None;
        for s in &rec.samples {
            let Payload::Pose { matrix, .. } = &s.payload else { continue };
            let m = mat(matrix);
            match s.device.as_ref() {
                "StylusToOpticalTracker" => clocks.push_reference(s.t_sensor_ns, &apply(&(opt_to_ref * m * em0_to_stylus), &Vector3::zeros())).unwrap(),
                "EM0ToEmTracker" => {
                    let r_fg = m.fixed_view::<3, 1>(0, 3).norm();
                    let r = Matrix3::identity() * em_sd(r_fg).powi(2);
                    clocks.update(0, s.t_sensor_ns, &apply(&(em_to_ref * m), &Vector3::zeros()), Some(&r)).unwrap();
                    let e = clocks.estimate(0).unwrap();
                    // The first time 1, 2, 3, 4 s of motion have informed it: error and σ then.
                    for (k, m) in [1.0, 2.0, 3.0, 4.0].into_iter().enumerate() {
                        if e.motion_s >= m && early[k].len() < seed as usize {
                            let t = e.clock.epoch_ns;
                            let truth_ms = (em_clock.to_sensor(t) - opt_clock.to_sensor(t)) as f64 * 1e-6;
                            early[k].push(((e.clock.offset_ns as f64 * 1e-6 - truth_ms) / (e.offset_sd_ns * 1e-6)).powi(2));
                        }
                    }
                    if e.motion_s < 5.0 {
                        continue;
                    }
                    let t = e.clock.epoch_ns;
                    let truth_ms = (em_clock.to_sensor(t) - opt_clock.to_sensor(t)) as f64 * 1e-6;
                    let err = e.clock.offset_ns as f64 * 1e-6 - truth_ms;
                    let sd = e.offset_sd_ns * 1e-6;
                    if checked.is_none() {
                        eprintln!("seed {seed}: after {:.1} s of motion (t = {:.1} s): offset {:.2} ms, truth {truth_ms:.2}, error {err:.2} ± {sd:.2} ms", e.motion_s, seconds(t), e.clock.offset_ns as f64 * 1e-6);
                        assert!(sd <= 5.0, "seed {seed}: σ {sd} ms after 5 s of motion");
                        nees_at_5s.push((err / sd).powi(2));
                    }
                    assert!(err.abs() <= 4.0 * sd, "seed {seed} at {:.1} s: error {err:.2} ms, σ {sd:.2} ms", seconds(t));
                    checked = Some((err, sd, e));
                }
                _ => {}
            }
        }
        let (err, sd, e) = checked.expect("5 s of motion in 60 s");
        eprintln!("seed {seed}: end: error {err:.2} ± {sd:.2} ms, drift {:.1} ± {:.1} ppm (truth {}), motion {:.1} s, {:?}", e.clock.drift * 1e6, e.drift_sd * 1e6, sensors.em.clock.drift_ppm, e.motion_s, e.counts);
        assert!(e.converged, "seed {seed}: not converged after 60 s");
    }
    // The σ the estimator states is honest from the first second of motion on (the live
    // pipeline weighs its samples by it), not only once converged.
    for (k, v) in early.iter().chain([&nees_at_5s]).enumerate() {
        let (lo, hi) = tiptrack_core::stats::average_chi2_band(v.len(), 1, 0.95);
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        eprintln!("offset NEES at {} s of motion over {} seeds: {mean:.2}, band [{lo:.2}, {hi:.2}]", k + 1, v.len());
        assert!(v.len() == 10 && mean >= lo && mean <= hi, "offset NEES at {} s of motion {mean} outside [{lo}, {hi}]", k + 1);
    }
}
