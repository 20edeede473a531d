//! Issue 14: the tip's axis. `tiptrack` gives the axis of the bent tip (the tracked tool's
//! rotation turned through the bend state) with its covariance; the other methods give the tracked
//! tool's rotation (the rigid shaft's while the tip is bent). Seeds 701+, not used for tuning.

use nalgebra::Vector3;
use tiptrack_eval::methods::{run, Options};
use tiptrack_eval::metrics::{heading_error, summarize, Scored, WARMUP_NS};
use tiptrack_eval::MethodName;
use tiptrack_sim::{simulate, Scenario};

#[test]
fn the_heading_error_and_its_nees_across_the_axis() {
    let a = Vector3::z();
    // 1 mrad off about x, against σ = 1 mrad across the axis: angle 0.0573°, NEES 1.
    let truth = Vector3::new(0.0, -1e-3, 1.0).normalize();
    let s2 = 1e-6;
    let cov = [[s2, 0.0, 0.0], [0.0, s2, 0.0], [0.0, 0.0, 0.0]];
    let (angle, nees) = heading_error(&a, &truth, Some(cov));
    assert!((angle - 1e-3f64.atan().to_degrees()).abs() < 1e-9, "{angle}");
    assert!((nees - 1.0).abs() < 1e-5, "{nees}");
    assert!(heading_error(&a, &truth, None).1.is_nan(), "no covariance, no NEES");
}

#[test]
fn tiptrack_gives_the_bent_tips_axis_with_an_honest_covariance() {
    let sc = Scenario { duration_s: 40.0, ..Scenario::builtin("deflection").unwrap() };
    let methods = [MethodName::Fused, MethodName::Tiptrack];
    let mut scored: Vec<Vec<Scored>> = vec![Vec::new(); methods.len()];
    for seed in 701..709 {
        let rec = simulate(&sc, seed);
        for (i, t) in run(&rec, &methods, &Options::default()).unwrap().iter().enumerate() {
            scored[i].push(Scored::new(t, &rec.truth, WARMUP_NS));
        }
    }
    let (fused, tiptrack) = (summarize(&scored[0]), summarize(&scored[1]));
    println!(
        "axis RMS error: fused {:?}°, tiptrack {:?}° (occluded {:?}); tiptrack axis NEES {:?} in {:?}",
        fused.heading_rmse_deg, tiptrack.heading_rmse_deg, tiptrack.heading_rmse_occluded_deg, tiptrack.orientation_anees, tiptrack.orientation_anees_band
    );
    let (f, t) = (fused.heading_rmse_deg.unwrap(), tiptrack.heading_rmse_deg.unwrap());
    // The borrowed rotation is the shaft's while the tip is bent (30–90° on this room).
    assert!(f > 10.0 * t, "fused {f}° against tiptrack {t}°");
    assert!(t < 2.0, "tiptrack's axis {t}° off");
    assert!(tiptrack.heading_rmse_occluded_deg.unwrap() < 2.0, "through the occlusions: {:?}", tiptrack.heading_rmse_occluded_deg);
    // fused tracks the tool's orientation (a rigid instrument): its axis covariance is the shaft's,
    // far too small for a bent tip — the method does not model the bend, and its NEES says so.
    let (fused_nees, (_, hi_f)) = (fused.orientation_anees.unwrap(), fused.orientation_anees_band.unwrap());
    assert!(fused_nees > 10.0 * hi_f, "fused's axis NEES {fused_nees:.1} on a bending tip");
    // Never overconfident. Conservative since the tool's rotation is tracked (0.68 against
    // [0.86, 3.61]; 1.34 when the optical's raw rotation was used): what is left of the stated
    // covariance is the bend's (the straight mode lets u wander 1.7° over 0.5 s where a straight
    // tip's u is a constant of the session; with the bend's term ×¼ the ANEES is 2.33) — issue 14.
    let (nees, (lo, hi)) = (tiptrack.orientation_anees.unwrap(), tiptrack.orientation_anees_band.unwrap());
    assert!(nees <= hi, "axis ANEES {nees:.2} above [{lo:.2}, {hi:.2}]: overconfident");
}
