//! A tool calibration's stated σ (`tip_offset_sd_mm`) is a bias of the whole session: no data
//! averages it down, so the outputs anchored to that tool carry it whole, and nothing else moves.

use tiptrack_estimator::{Estimator, EstimatorConfig, Method, Sample, SensorConfig, SensorKind};

const MS: i64 = 1_000_000;

fn at(x: f64) -> Sample {
    Sample::Pose { matrix: [[1.0, 0.0, 0.0, x], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, -200.0], [0.0, 0.0, 0.0, 1.0]] }
}

fn config(sd: Option<f64>) -> EstimatorConfig {
    let mut a = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
    a.tip_offset_mm = [0.0, 0.0, -150.0];
    a.tip_offset_sd_mm = sd;
    let mut b = SensorConfig::new("em2", "EM2ToEmTracker", SensorKind::Em);
    b.clock_offset_ms = Some(0.0);
    EstimatorConfig::with_sensors(vec![a, b])
}

/// The position covariance of each method after 2 s of both sensors, and the tip.
fn outputs(sd: Option<f64>) -> Vec<(Method, [[f64; 3]; 3], f64)> {
    let methods = [Method::OpticalRigid, Method::EmRaw, Method::Fused, Method::Tiptrack];
    let mut e = Estimator::for_methods(&config(sd), &methods).unwrap();
    let mut t = 0;
    for k in 0..100 {
        let x = 0.05 * k as f64;
        e.on_sample(0, t, t + 5 * MS, &at(x));
        e.on_sample(1, t, t + 5 * MS, &at(x));
        t += 20 * MS;
    }
    methods.iter().map(|&m| {
        let o = e.output_as(t, m).expect("an output");
        (m, o.position_cov, o.tip_to_reference[0][3])
    }).collect()
}

#[test]
fn the_tip_calibrations_sigma_is_carried_where_the_tip_is_anchored_to_it() {
    let sd = 0.4;
    let (without, with) = (outputs(None), outputs(Some(sd)));
    for ((m, p0, x0), (_, p1, x1)) in without.iter().zip(&with) {
        assert_eq!(x0, x1, "{m:?}: the estimate does not move");
        // Carried whole by the optical tool's own tip and by the EM corrected against it; not
        // by the raw EM coil, nor (not modelled) by a fusion that weighs both.
        let carried = matches!(m, Method::OpticalRigid | Method::Tiptrack);
        for i in 0..3 {
            for j in 0..3 {
                let want = p0[i][j] + if carried && i == j { sd * sd } else { 0.0 };
                assert!((p1[i][j] - want).abs() < 1e-12, "{m:?} [{i}][{j}]: {} against {want}", p1[i][j]);
            }
        }
    }
}
