//! An ultrasound sensor's online clock is read in its probe's frame: a still tip imaged by a
//! sweeping probe moves in the image, and that motion (not the tip's in Reference) tells the clock.

use tiptrack_estimator::{Estimator, EstimatorConfig, Sample, SensorConfig, SensorKind, IDENTITY};

const MS: i64 = 1_000_000;

fn pose(x: f64) -> [[f64; 4]; 4] {
    let mut m = IDENTITY;
    m[0][3] = x;
    m[2][3] = -200.0;
    m
}

#[test]
fn a_still_tip_under_a_sweeping_probe_gives_the_ultrasound_clock() {
    let stylus = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
    let mut us = SensorConfig::new("us", "TipInImage", SensorKind::Us);
    us.probe_device = Some("ProbeToTracker".into());
    us.image_to_probe = Some(IDENTITY);
    // No clock_offset_ms: the clock is found online against the optical.
    let mut e = Estimator::new(&EstimatorConfig::with_sensors(vec![stylus, us])).unwrap();
    let offset_ns = 60 * MS;
    // The probe slides ±20 mm along the image's x every 2 s; the tip stays at x = 10 mm.
    let probe_x = |t: i64| 20.0 * (std::f64::consts::PI * (t as f64 * 1e-9)).sin();
    for k in 0..1500 {
        let t = 1_000 * MS + k * 20 * MS;
        e.on_sample(0, t, t + 5 * MS, &Sample::Pose { matrix: pose(10.0) });
        e.on_sample(1, t, t + 5 * MS, &Sample::Probe { matrix: pose(probe_x(t)) });
        if k % 2 == 0 {
            // The detection of the image taken at t, stamped on the scanner's clock, 80 ms late.
            e.on_sample(1, t + offset_ns, t + 80 * MS, &Sample::ImagePoint { xy: [10.0 - probe_x(t), 0.0] });
        }
    }
    let c = &e.clocks()[1];
    let sd = c.offset_sd_ms.expect("an online clock");
    assert!(c.motion_s.unwrap_or(0.0) > 10.0, "the probe's sweep is motion: {c:?}");
    assert!((c.offset_ms - 60.0).abs() < (3.0 * sd).max(1.0), "offset {} ± {sd} ms, true 60", c.offset_ms);
    assert!(sd < 5.0, "{c:?}");
}
