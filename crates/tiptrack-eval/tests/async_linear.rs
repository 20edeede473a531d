//! The linear-Gaussian case (`async-linear`: CV point, three position sensors at 60/40/20 Hz with
//! their own clocks and 5–120 ms delays), where the optimum is known: the centralized filter with
//! the true model, whose covariance is the PCRLB.

use tiptrack_eval::metrics::{pcrlb, Scored, WARMUP_NS};
use tiptrack_eval::montecarlo::{self, Config};
use tiptrack_eval::{methods, ClockSource, MethodName, Options};
use tiptrack_sim::{simulate, Scenario};

fn scenario(duration_s: f64) -> Scenario {
    let mut s = Scenario::builtin("async-linear").unwrap();
    s.duration_s = duration_s;
    s
}

#[test]
fn fused_is_near_centralized_consistent_and_independent_is_overconfident() {
    // 40 runs × 15 s: the M = 40 band for 3 degrees of freedom is [2.25, 3.83].
    let mut cfg = Config::new(scenario(15.0), 40, 100);
    cfg.workers = 2;
    cfg.options.clocks = ClockSource::Truth;
    // The filter's own consistency: against the scenario's exact model (the named yardstick).
    cfg.options.matched = true;
    cfg.methods = Some(vec![MethodName::Fused, MethodName::FusedIndependent, MethodName::Centralized]);
    let mc = montecarlo::run(&cfg, &|_, _| {}).unwrap();
    let [fused, independent, central] = [0, 1, 2].map(|k| &mc.methods[k].summary);
    for (name, s) in [("fused", fused), ("fused_independent", independent), ("centralized", central)] {
        eprintln!("{name:<18} RMSE {:.4} mm  ANEES {:.3}  band [{:.3}, {:.3}]", s.rmse_mm, s.anees, s.anees_band.0, s.anees_band.1);
    }
    let (lo, hi) = fused.anees_band;
    assert!(fused.rmse_mm <= 1.05 * central.rmse_mm, "fused RMSE {} > 1.05 × centralized {}", fused.rmse_mm, central.rmse_mm);
    assert!(fused.anees >= lo && fused.anees <= hi, "fused ANEES {} outside [{lo}, {hi}]", fused.anees);
    assert!(central.anees >= lo && central.anees <= hi, "centralized ANEES {} outside [{lo}, {hi}]", central.anees);
    assert!(independent.anees > hi, "fused_independent should be overconfident: ANEES {} ≤ {hi}", independent.anees);
    assert!(mc.methods.iter().all(|m| m.rejected == 0), "nothing may be refused with true clocks and a covering window");
    // The bound is below every estimator, and the centralized filter attains it (on average).
    let bound = mc.pcrlb_rmse_mm.expect("async-linear is linear-Gaussian");
    assert!(bound <= central.rmse_mm * 1.05 && bound >= central.rmse_mm * 0.9, "PCRLB {bound} vs centralized RMSE {}", central.rmse_mm);
}

#[test]
fn centralized_covariance_is_the_pcrlb() {
    let rec = simulate(&scenario(10.0), 7);
    let opts = Options { clocks: ClockSource::Truth, matched: true, ..Options::default() };
    let track = &methods::run(&rec, &[MethodName::Centralized], &opts).unwrap()[0];
    let sensors = methods::measurements(&rec, &opts).unwrap();
    let bound = pcrlb(&sensors, &[], &track.t_ns, opts.config_for(&rec).process_noise, tiptrack_estimator::estimator::INIT_VELOCITY_VAR, 1.0);
    let mut worst: f64 = 0.0;
    for (k, b) in bound.iter().enumerate() {
        let b = b.expect("every output time follows a measurement");
        for i in 0..3 {
            for j in 0..3 {
                let c = track.cov_mm2[k][i][j];
                worst = worst.max((c - b[(i, j)]).abs() / b[(i, i)].max(b[(j, j)]));
            }
        }
    }
    eprintln!("largest relative difference centralized P vs PCRLB over {} times: {worst:.2e}", bound.len());
    assert!(worst < 1e-8, "centralized covariance differs from the PCRLB by {worst:e} (relative)");
}

#[test]
fn every_output_uses_only_arrived_data() {
    // Causality: moving a late measurement later cannot change outputs before it arrives.
    let rec = simulate(&scenario(5.0), 3);
    let opts = Options::default();
    let a = methods::run(&rec, &[MethodName::Fused, MethodName::Centralized], &opts).unwrap();
    let mut later = rec.clone();
    let k = later.samples.iter().position(|s| s.t_arrival_ns > 2_000_000_000).unwrap();
    let old_arrival = later.samples[k].t_arrival_ns;
    // Delay every message from k on by 30 ms (keeps the arrival order).
    for s in &mut later.samples[k..] {
        s.t_arrival_ns += 30_000_000;
    }
    let b = methods::run(&later, &[MethodName::Fused, MethodName::Centralized], &opts).unwrap();
    for (x, y) in a.iter().zip(&b) {
        let before = x.t_ns.iter().take_while(|&&t| t < old_arrival).count();
        assert!(before > 50);
        assert_eq!(x.tip_mm[..before], y.tip_mm[..before], "{}", x.method);
        assert_eq!(x.cov_mm2[..before], y.cov_mm2[..before], "{}", x.method);
        assert_ne!(x.tip_mm[before..], y.tip_mm[before..], "{}: later outputs must see the delay", x.method);
    }
    let _ = Scored::new(&a[0], &rec.truth, WARMUP_NS);
}
