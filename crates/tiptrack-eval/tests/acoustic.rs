//! Acoustic ranges through the one estimator: the range-only tracker against its bound on a CV
//! point (`acoustic-point.toml`: four beacons at 20 Hz, 0.5 mm, the speed of sound 1.5 % off), and
//! what the ranges add to optical + EM through an optical occlusion under moving metal (the
//! built-in `acoustic` against itself without the acoustic sensor).

use tiptrack_eval::montecarlo::{self, Config};
use tiptrack_eval::MethodName;
use tiptrack_sim::Scenario;

fn point() -> Scenario {
    Scenario::from_toml_str(include_str!("acoustic-point.toml")).unwrap()
}

#[test]
fn acoustic_only_is_near_its_bound_and_consistent() {
    // 20 runs × 20 s, seeds 700+ (not the ones the scenario was written with).
    let mut cfg = Config::new(point(), 20, 700);
    cfg.workers = 2;
    // Against the bound: the point's own q and no gate (the named yardstick, view::matched_config).
    cfg.options.matched = true;
    cfg.methods = Some(vec![MethodName::AcousticOnly, MethodName::Centralized]);
    let mc = montecarlo::run(&cfg, &|_, _| {}).unwrap();
    let bound = mc.pcrlb_rmse_mm.expect("a CV point seen by ranges has its PCRLB");
    for m in &mc.methods {
        let s = &m.summary;
        eprintln!("{:<14} RMSE {:.4} mm (PCRLB {bound:.4})  ANEES {:.3} band [{:.3}, {:.3}]  batch {:?}", m.name, s.rmse_mm, s.anees, s.anees_band.0, s.anees_band.1, s.nees_batch.as_ref().map(|b| (b.mean, b.band)));
        assert!(s.rmse_mm >= 0.95 * bound, "{}: RMSE {} below the bound {bound}", m.name, s.rmse_mm);
        assert!(s.rmse_mm <= 1.2 * bound, "{}: RMSE {} beyond 1.2 × the PCRLB {bound}", m.name, s.rmse_mm);
        assert!(s.anees >= s.anees_band.0 && s.anees <= s.anees_band.1, "{}: ANEES {} outside {:?}", m.name, s.anees, s.anees_band);
        assert_eq!(m.rejected, 0, "{}: nothing to refuse on clean ranges", m.name);
    }
}

#[test]
fn acoustic_ranges_lower_the_error_through_an_optical_occlusion_under_moving_metal() {
    // The built-in room with and without its acoustic sensor, same seeds (910+: not the ones it
    // was tuned or shown on), 40 s: the 10 s blackout at 20 s with the metal passing.
    let mut with = Scenario::builtin("acoustic").unwrap();
    with.duration_s = 40.0;
    let mut without = with.clone();
    without.sensors.acoustic.clear();
    let run = |sc: &Scenario| {
        let mut cfg = Config::new(sc.clone(), 4, 910);
        cfg.workers = 2;
        cfg.methods = Some(vec![MethodName::Fused, MethodName::Tiptrack, MethodName::Centralized]);
        cfg.oracle = false;
        montecarlo::run(&cfg, &|_, _| {}).unwrap()
    };
    let (a, b) = (run(&with), run(&without));
    for (m, n) in a.methods.iter().zip(&b.methods) {
        let (x, y) = (m.summary.rmse_occluded_mm.unwrap(), n.summary.rmse_occluded_mm.unwrap());
        eprintln!("{:<12} occluded RMSE {x:.3} mm with ranges, {y:.3} without; ANEES {:.2} vs {:.2}", m.name, m.summary.anees, n.summary.anees);
        assert!(x < 0.9 * y, "{}: {x} with ranges, {y} without", m.name);
    }
}

#[test]
fn an_acoustic_clock_of_its_own_is_found_online_from_its_multilaterations() {
    // The acoustic box on a clock of its own, 30 ms ahead drifting 10 ppm (the built-in room's is
    // the fusing machine's): found against the optical from each epoch's multilateration.
    let mut sc = Scenario::builtin("acoustic").unwrap();
    sc.duration_s = 30.0;
    sc.sensors.acoustic[0].clock = tiptrack_sim::scenario::ClockConfig { offset_ms: 30.0, drift_ppm: 10.0, jitter_ms: 0.5 };
    let mut cfg = Config::new(sc, 6, 930);
    cfg.workers = 2;
    cfg.oracle = false;
    cfg.methods = Some(vec![MethodName::AcousticOnly, MethodName::Tiptrack]);
    let mc = montecarlo::run(&cfg, &|_, _| {}).unwrap();
    let c = mc.clocks.iter().find(|c| c.sensor == "acoustic").expect("the acoustic clock is scored");
    eprintln!("acoustic clock: offset error RMS {:.2} ms (σ {:.2}), NEES {:.2} in {:?}, converged {}/{}", c.offset_rmse_ms, c.offset_sd_ms, c.offset_nees, c.band, c.converged_runs, c.runs);
    // Within a few ms, and not claimed surer than it is (its σ stays above the 2 ms that counts as
    // converged in most runs: 2.3 ms stated for 1.2 ms RMS, seeds 930+ — on the safe side).
    assert!(c.offset_rmse_ms < 3.0 && c.offset_sd_ms < 5.0, "offset error RMS {} ms, σ {}", c.offset_rmse_ms, c.offset_sd_ms);
    assert!(c.offset_nees <= c.band.1, "offset NEES {} above {:?}", c.offset_nees, c.band);
    let a = &mc.methods[0].summary;
    assert!(a.anees <= a.anees_band.1, "acoustic_only ANEES {} above {:?}", a.anees, a.anees_band);
}
