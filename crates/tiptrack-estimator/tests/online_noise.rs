//! Each pose sensor's white noise found from its own samples (noise_jitter.rs): the figures a
//! configuration leaves to the datasheet are replaced by the jitter the stream shows, a
//! configured figure is kept, and `online_noise = false` keeps the datasheet's.

#[allow(dead_code)]
mod common;

use nalgebra::{Rotation3, Vector3};
use tiptrack_estimator::datasheet;
use tiptrack_estimator::{Estimator, EstimatorConfig, Method, Sample, SensorConfig, SensorKind};

const MS: i64 = 1_000_000;

/// N(0, 1) from two of the shared uniforms (Box–Muller).
fn gauss(k: u64, axis: u64) -> f64 {
    let u1 = 0.5 * (common::uniform(k, 2 * axis) + 1.0) + 1e-12;
    let u2 = 0.5 * (common::uniform(k, 2 * axis + 1) + 1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// A hand-held tool at time `s` (sweeps of ±40 mm, slow turns) with white noise: σ_p mm per
/// axis, σ_r rad about the tool's x and y, σ_roll about its z.
fn pose(k: u64, s: f64, sigma_p: f64, sigma_r: f64, sigma_roll: f64) -> Sample {
    let p = Vector3::new(40.0 * (1.3 * s).sin(), 25.0 * (0.7 * s).cos(), -200.0 + 10.0 * (0.4 * s).sin())
        + Vector3::new(gauss(k, 0), gauss(k, 1), gauss(k, 2)) * sigma_p;
    let turn = Rotation3::from_scaled_axis(Vector3::new(0.3 * (0.5 * s).sin(), 0.2 * (0.3 * s).cos(), 0.1 * s));
    let r = turn * Rotation3::from_scaled_axis(Vector3::new(gauss(k, 3) * sigma_r, gauss(k, 4) * sigma_r, gauss(k, 5) * sigma_roll));
    let m = r.matrix();
    Sample::Pose { matrix: [[m[(0, 0)], m[(0, 1)], m[(0, 2)], p.x], [m[(1, 0)], m[(1, 1)], m[(1, 2)], p.y], [m[(2, 0)], m[(2, 1)], m[(2, 2)], p.z], [0.0, 0.0, 0.0, 1.0]] }
}

fn optical() -> SensorConfig {
    let mut s = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
    s.tip_offset_mm = [0.0, 0.0, -150.0];
    s
}

/// 20 s of the sensors at 60 Hz (sensor 0) and 40 Hz (sensor 1, if any); the estimator after.
fn run(config: &EstimatorConfig, sigma: [(f64, f64, f64); 2]) -> Estimator {
    let mut e = Estimator::for_methods(config, &[Method::OpticalRigid]).unwrap();
    let (mut k, mut t) = (0u64, 0i64);
    while t < 20_000 * MS {
        for (i, period) in [(0usize, 50 * MS / 3), (1, 25 * MS)] {
            if i < config.sensors.len() && t % period < MS {
                let (p, r, roll) = sigma[i];
                e.on_sample(i, t, t + 10 * MS, &pose(k, t as f64 * 1e-9, p, r, roll));
                k += 1;
            }
        }
        t += MS;
    }
    e
}

#[test]
fn the_jitter_a_stream_shows_replaces_the_datasheets_figures() {
    // A bench optical tracker: 0.06 mm and 0.08° against the datasheet's 0.144 mm and 0.2°.
    let (sp, sr) = (0.06, 0.08f64.to_radians());
    let config = EstimatorConfig::with_sensors(vec![optical()]);
    let mut e = run(&config, [(sp, sr, sr), (0.0, 0.0, 0.0)]);
    let n = e.status()[0].noise.expect("an optical sensor's noise is found online");
    assert!(n.measured);
    // ~400 overlapping windows: the MAD's relative σ ~6 %, ±15 % is beyond 2.5σ.
    assert!((n.noise_mm / sp - 1.0).abs() < 0.15, "{} mm for {sp}", n.noise_mm);
    assert!((n.orientation_noise_deg / sr.to_degrees() - 1.0).abs() < 0.15, "{}° for {}°", n.orientation_noise_deg, sr.to_degrees());
    // The tip's covariance is the measured one's: σ_n² + σ_θ² |o|² across the 150 mm lever.
    let cov = |e: &mut Estimator| {
        let o = e.output_as(20_000 * MS, Method::OpticalRigid).expect("an output");
        (0..3).map(|i| o.position_cov[i][i]).sum::<f64>()
    };
    let mut fixed = config.clone();
    fixed.online_noise = false;
    let mut d = run(&fixed, [(sp, sr, sr), (0.0, 0.0, 0.0)]);
    assert!(d.status()[0].noise.is_none(), "datasheet figures throughout");
    let (ce, cd) = (cov(&mut e), cov(&mut d));
    assert!(ce < 0.5 * cd, "{ce} against the datasheet's {cd}");
}

#[test]
fn a_configured_figure_is_kept_and_a_five_dof_coils_roll_is_left_out() {
    // The optical's position noise configured (kept), its orientation left to the datasheet
    // (found); a 5-DoF EM coil whose roll is arbitrary (10° of noise) and whose axis jitters 0.1°.
    let mut o = optical();
    o.noise_mm = Some(0.2);
    let mut em = SensorConfig::new("em2", "EM2ToEmTracker", SensorKind::Em);
    em.dof = Some(5);
    em.clock_offset_ms = Some(0.0);
    let config = EstimatorConfig::with_sensors(vec![o, em]);
    let (sr, ax, roll, sp) = (0.08f64.to_radians(), 0.1f64.to_radians(), 10f64.to_radians(), 0.15);
    let e = run(&config, [(0.06, sr, sr), (sp, ax, roll)]);
    let st = e.status();
    let (no, ne) = (st[0].noise.unwrap(), st[1].noise.unwrap());
    assert_eq!(no.noise_mm, 0.2, "configured: kept");
    assert!((no.orientation_noise_deg / sr.to_degrees() - 1.0).abs() < 0.15, "{}", no.orientation_noise_deg);
    assert!((ne.noise_mm / sp - 1.0).abs() < 0.15, "{} mm for {sp}", ne.noise_mm);
    assert!((ne.orientation_noise_deg / ax.to_degrees() - 1.0).abs() < 0.15, "{}° for {}° (the roll's 10° left out)", ne.orientation_noise_deg, ax.to_degrees());
    // A figure below a quarter of the datasheet's is not taken: a still-quieter coil floors.
    let e = run(&config, [(0.06, sr, sr), (0.01, ax, roll)]);
    let floor = 0.25 * datasheet::noise_mm(SensorKind::Em, 5);
    assert!((e.status()[1].noise.unwrap().noise_mm - floor).abs() < 1e-12, "{:?}", e.status()[1].noise);
}

#[test]
fn a_shaft_coils_noise_is_found_from_its_own_poses() {
    // tiptrack learns the field at a shaft coil (EM1, 6-DoF): its R and axis σ from its jitter
    // (0.12 mm, 0.1°) rather than the datasheet's 0.28 mm, 0.3°.
    let mut em = SensorConfig::new("em2", "EM2ToEmTracker", SensorKind::Em);
    em.clock_offset_ms = Some(0.0);
    em.shaft_coils = vec![tiptrack_estimator::ShaftCoil { device: "EM1ToEmTracker".into(), offset_mm: [0.0, 0.0, -100.0], dof: None }];
    let mut config = EstimatorConfig::with_sensors(vec![optical(), em]);
    config.method = Method::Tiptrack;
    let (sp, sr) = (0.12, 0.1f64.to_radians());
    let coil_noise = |config: &EstimatorConfig| {
        let mut e = Estimator::for_methods(config, &[Method::Tiptrack]).unwrap();
        for k in 0..800u64 {
            let t = k as i64 * 25 * MS;
            let Sample::Pose { matrix } = pose(k, t as f64 * 1e-9, sp, sr, sr) else { unreachable!() };
            e.on_sample(1, t, t + 10 * MS, &Sample::ShaftCoil { index: 0, matrix });
        }
        e.em_corrections().into_iter().find(|c| c.method == "tiptrack").and_then(|c| c.coil_noise)
    };
    let n = coil_noise(&config).expect("the shaft coil's noise is found online");
    assert!(n.measured && (n.noise_mm / sp - 1.0).abs() < 0.15, "{n:?} for {sp} mm");
    assert!((n.orientation_noise_deg / sr.to_degrees() - 1.0).abs() < 0.15, "{n:?} for {}°", sr.to_degrees());
    config.online_noise = false;
    assert!(coil_noise(&config).is_none(), "the datasheet's throughout");
}
