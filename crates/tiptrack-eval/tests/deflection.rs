//! Issue 12, deflection as state (method `tiptrack` with the flexible segment the recording's
//! calibrations give): through the 30° pushed and the 60° steered bends of `deflection` (the first
//! 30 s), the tip stays within ~1 mm where `fused` follows the rigid optical tip 10 mm off, and its
//! covariance says so. Seeds 501+ were never used while building.

use tiptrack_eval::metrics::{summarize, Scored, Summary, WARMUP_NS};
use tiptrack_eval::methods::{run_with_corrections, Options};
use tiptrack_eval::MethodName;
use tiptrack_sim::{simulate, Scenario};

const RUNS: u64 = 4;
const SEED: u64 = 501;

fn pooled() -> (Summary, Summary, Vec<tiptrack_estimator::DeflectionStatus>) {
    let mut sc = Scenario::builtin("deflection").unwrap();
    sc.duration_s = 30.0;
    let methods = [MethodName::Fused, MethodName::Tiptrack];
    let (mut fused, mut tiptrack, mut states) = (Vec::new(), Vec::new(), Vec::new());
    for k in 0..RUNS {
        let rec = simulate(&sc, SEED + k);
        let (tracks, corrections) = run_with_corrections(&rec, &methods, &Options::default()).unwrap();
        fused.push(Scored::new(&tracks[0], &rec.truth, WARMUP_NS));
        tiptrack.push(Scored::new(&tracks[1], &rec.truth, WARMUP_NS));
        states.extend(corrections.into_iter().filter(|c| c.method == "tiptrack").filter_map(|c| c.deflection));
    }
    (summarize(&fused), summarize(&tiptrack), states)
}

#[test]
fn the_bent_tip_is_tracked_through_the_segment_with_an_honest_covariance() {
    let (f, t, states) = pooled();
    println!("fused    RMSE {:.3} p95 {:.3} ANEES {:.2}", f.rmse_mm, f.p95_mm, f.anees);
    println!("tiptrack RMSE {:.3} p95 {:.3} ANEES {:.2} band [{:.2}, {:.2}]", t.rmse_mm, t.p95_mm, t.anees, t.anees_band.0, t.anees_band.1);
    // Measured (deterministic; 4 runs × 30 s, seeds 501–504): tiptrack RMSE 0.971 mm, p95 1.633,
    // ANEES 1.97 in [1.10, 5.83]; fused 5.676 mm. Six 4-run blocks (seeds 501–524) gave RMSE
    // 0.933–1.088 (σ ≈ 0.05) and p95 1.58–1.64: the bounds sit above the worst block by ≥ 2σ.
    assert!(t.rmse_mm < 1.2, "tiptrack RMSE {:.3} mm", t.rmse_mm);
    assert!(t.p95_mm < 1.9, "tiptrack p95 {:.3} mm", t.p95_mm);
    assert!(f.rmse_mm > 3.0 * t.rmse_mm, "fused {:.3} mm vs tiptrack {:.3} mm", f.rmse_mm, t.rmse_mm);
    // The covariance is neither far too small nor far too large: ANEES inside its 4-run band.
    assert!(t.anees > t.anees_band.0 && t.anees < t.anees_band.1, "ANEES {:.2} not in [{:.2}, {:.2}]", t.anees, t.anees_band.0, t.anees_band.1);
    // Every run found its bend from the tip coil against the shaft, and ended straight.
    assert_eq!(states.len() as u64, RUNS);
    for s in &states {
        assert!(s.updates > 500 && s.rejected * 100 < s.updates, "{s:?}");
        assert!(s.theta_deg < 5.0 && s.p_bending < 0.5, "the tip ends straight: {s:?}");
    }
}
