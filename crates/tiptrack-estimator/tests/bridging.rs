//! `tiptrack` bridging an optical dropout with the EM alone (a rigid tool, one coil at the tip):
//! the map's error there is one bias shared by every sample, so the samples are filtered with
//! their own noise (the track follows a fast move) and the map's covariance is stated once, on
//! the output.

mod common;

use common::{pose, uniform as jitter};
use tiptrack_estimator::{Estimator, EstimatorConfig, Method, SensorConfig, SensorKind};

const MS: i64 = 1_000_000;
/// The EM coil's error against the optical: what the map learns while both are seen.
const BIAS: [f64; 3] = [0.8, -0.5, 0.4];

/// `tiptrack` over a rigid tool: an optical marker 150 mm above the tip, an EM coil at it.
fn estimator() -> Estimator {
    let mut a = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
    a.tip_offset_mm = [0.0, 0.0, -150.0];
    let mut b = SensorConfig::new("em", "EM1ToEmTracker", SensorKind::Em);
    b.clock_offset_ms = Some(0.0);
    Estimator::for_methods(&EstimatorConfig::with_sensors(vec![a, b]), &[Method::Tiptrack]).unwrap()
}

/// The tip: slow sweeps over ±20 mm for 6 s, then (the optical gone) fast ones over the same
/// ground: 170 mm/s, 1400 mm/s² at the peaks.
fn tip(t: f64) -> [f64; 3] {
    let period = if t < 6.0 { 3.0 } else { 0.75 };
    [20.0 * (std::f64::consts::TAU * t / period).sin(), 5.0 * (t / 2.0).sin(), -200.0]
}

#[test]
fn the_em_alone_follows_a_fast_move_and_states_the_maps_error_whole() {
    let mut e = estimator();
    let (mut sq, mut n, mut nees, mut map_var) = (0.0, 0, 0.0, f64::INFINITY);
    for k in 0..320 {
        let t = k * 25 * MS;
        let s = t as f64 * 1e-9;
        let p = tip(s);
        if s < 6.0 && k % 2 == 0 {
            // The optical tool's origin is 150 mm above the tip.
            e.on_sample(0, t, t + 5 * MS, &pose([p[0], p[1], p[2] + 150.0]));
        }
        e.on_sample(1, t, t + 5 * MS, &pose([p[0] + BIAS[0], p[1] + BIAS[1], p[2] + BIAS[2]]));
        if s >= 6.3 {
            let o = e.output_as(t + 5 * MS, Method::Tiptrack).expect("an output while bridging");
            let v = tip(s + 0.005);
            let d = [o.tip_to_reference[0][3] - v[0], o.tip_to_reference[1][3] - v[1], o.tip_to_reference[2][3] - v[2]];
            sq += d.iter().map(|x| x * x).sum::<f64>();
            n += 1;
            let c = nalgebra::Matrix3::from_fn(|i, j| o.position_cov[i][j]);
            nees += nalgebra::Vector3::from(d).dot(&(c.try_inverse().unwrap() * nalgebra::Vector3::from(d)));
            let st = e.em_corrections().into_iter().find(|c| c.method == "tiptrack").unwrap();
            let bc = st.tip_bias_cov.expect("the map's covariance at the tip");
            map_var = map_var.min((0..3).map(|i| o.position_cov[i][i] - bc[i][i]).fold(f64::INFINITY, f64::min));
        }
    }
    let rmse = (sq / n as f64).sqrt();
    eprintln!("bridging: RMSE {rmse:.3} mm, mean NEES {:.2}, output var − map var ≥ {map_var:.4} mm²", nees / n as f64);
    // The bias is learned (the raw coil is 1.03 mm off) and a 1400 mm/s² move is followed
    // (deterministic: 0.160 mm; with the map's covariance taken as white noise in R, 0.251).
    assert!(rmse < 0.2, "bridging RMSE {rmse:.3} mm");
    // The map's covariance is on the output whole (not averaged down by the filter).
    assert!(map_var >= 0.0, "the output's variance is below the map's by {:.3} mm²", -map_var);
    assert!(nees / (n as f64) < 3.0, "mean NEES {:.2} while bridging", nees / n as f64);
}


#[test]
fn a_burst_of_em_noise_while_bridging_is_not_followed() {
    let mut e = estimator();
    // Slow sweeps throughout; the optical gone at 6 s; from 7 to 9 s the coil's noise is ~10× the
    // datasheet's (cautery): ±5 mm uniform, 2.9 mm σ an axis.
    let slow = |t: f64| [20.0 * (std::f64::consts::TAU * t / 3.0).sin(), 5.0 * (t / 2.0).sin(), -200.0];
    let (mut sq, mut raw, mut n) = (0.0, 0.0, 0);
    for k in 0..360u64 {
        let t = k as i64 * 25 * MS;
        let s = t as f64 * 1e-9;
        let p = slow(s);
        if s < 6.0 && k % 2 == 0 {
            e.on_sample(0, t, t + 5 * MS, &pose([p[0], p[1], p[2] + 150.0]));
        }
        let burst = (7.0..9.0).contains(&s);
        let w: [f64; 3] = std::array::from_fn(|i| if burst { 5.0 * jitter(k, i as u64) } else { 0.0 });
        e.on_sample(1, t, t + 5 * MS, &pose([p[0] + BIAS[0] + w[0], p[1] + BIAS[1] + w[1], p[2] + BIAS[2] + w[2]]));
        if (7.5..9.0).contains(&s) {
            let o = e.output_as(t + 5 * MS, Method::Tiptrack).expect("an output while bridging");
            let v = slow(s + 0.005);
            sq += (0..3).map(|i| (o.tip_to_reference[i][3] - v[i]).powi(2)).sum::<f64>();
            raw += w.iter().map(|x| x * x).sum::<f64>();
            n += 1;
        }
    }
    let (rmse, raw) = ((sq / n as f64).sqrt(), (raw / n as f64).sqrt());
    eprintln!("burst while bridging: RMSE {rmse:.3} mm against the coil's noise {raw:.3} mm");
    // The noise as the samples show it (R̂ = E[νν'] − HPH'): 3.78 mm (deterministic); with the
    // map's covariance in R instead (no bridging) 6.53, with the noise scaled by the NIS ratio 5.40.
    assert!(rmse < 0.85 * raw, "RMSE {rmse:.3} mm in a burst of {raw:.3} mm");
}
