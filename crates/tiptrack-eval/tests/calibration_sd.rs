//! Calibrations 2–3× worse than the defaults (a room like docs/rooms/r13-calib): what the
//! calibrations state of themselves (the recording header's `frame_sd`, what `tiptrack calibrate`
//! reports; config_for puts the pivot's into `tip_offset_sd_mm`) keeps `tiptrack` honest. Stated
//! exact, its NEES is above its band (batch means: 3.9 against [2.4, 3.6]); with them, inside the
//! 10-run band and no longer above the batch band (1.8: underconfident, as `tiptrack` is while the
//! optical is seen: the tracks' extrapolation over the latency, docs/results.md session 17; until
//! session 16, 4.6 and 2.3, when the tip coil's correction switched between its two maps). Seeds
//! 601+, not used for tuning.

use tiptrack_eval::metrics::{summarize, Scored, WARMUP_NS};
use tiptrack_eval::methods::{run, Options};
use tiptrack_eval::MethodName;
use tiptrack_sim::{simulate, Scenario};

const ROOM: &str = r#"
name = "calibrations-worse"
duration_s = 40.0
[calibration]
registration_mm = 2.0
registration_deg = 0.6
hand_eye_mm = 1.5
hand_eye_deg = 0.8
pivot_mm = 0.8
[distortion]
static_rms_mm = 1.5
[sensors.optical]
occlusions = [{ start_s = 20.0, duration_s = 5.0 }]
"#;

#[test]
fn the_calibrations_stated_sigma_makes_the_tip_covariance_honest() {
    let sc = Scenario::from_toml_str(ROOM).unwrap();
    let (mut stated, mut exact) = (Vec::new(), Vec::new());
    for seed in 601..611 {
        let rec = simulate(&sc, seed);
        assert!(rec.header.frame_sd.contains_key("TipToStylus"));
        let t = run(&rec, &[MethodName::Tiptrack], &Options::default()).unwrap().remove(0);
        stated.push(Scored::new(&t, &rec.truth, WARMUP_NS));
        let mut blind = rec.clone();
        blind.header.frame_sd.clear();
        let t = run(&blind, &[MethodName::Tiptrack], &Options::default()).unwrap().remove(0);
        exact.push(Scored::new(&t, &rec.truth, WARMUP_NS));
    }
    let (s, e) = (summarize(&stated), summarize(&exact));
    println!("stated: RMSE {:.3} ANEES {:.2} {:?} {:?}; exact: RMSE {:.3} ANEES {:.2} {:?}", s.rmse_mm, s.anees, s.anees_band, s.nees_batch, e.rmse_mm, e.anees, e.nees_batch);
    // Taken as exact, the pivot's error is unaccounted for: the batch-means test (which respects
    // the errors' correlation in time) finds the NEES above its band.
    let b = e.nees_batch.expect("long enough to test");
    assert!(!b.consistent && b.mean > b.band.1, "taken as exact: batch NEES {:.2} in {:?}", b.mean, b.band);
    assert!(s.anees >= s.anees_band.0 && s.anees <= s.anees_band.1, "ANEES {:.2} outside {:?}", s.anees, s.anees_band);
    // With the σ the overconfidence is gone: the batch-means NEES is not above its band.
    let sb = s.nees_batch.expect("long enough to test");
    assert!(sb.mean <= sb.band.1 && s.anees < e.anees, "stated: batch NEES {:.2} in {:?} (exact {:.2})", sb.mean, sb.band, e.anees);
    // The σ only widens the covariance: the tip is the same.
    assert!((s.rmse_mm - e.rmse_mm).abs() < 1e-9);
}
