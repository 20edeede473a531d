//! Monte Carlo evidence for issue 3 on the linear-Gaussian 3-D case: three sensors at 60 / 40 / 20
//! Hz, own clocks, arrival delays 5–120 ms. All four methods run on the same event stream:
//! optimal fusion, naive independent fusion, covariance intersection, centralized KF.

mod fusion_common;

use fusion_common::{issue3, ungated, Run, Scenario};
use tiptrack_core::fusion::{CentralizedConfig, CentralizedFilter, CiCriterion, FusionCenter, FusionCenterConfig, Method};
use std::sync::Arc;

use tiptrack_core::models::{ConstantVelocity, MotionModel, QSchedule, ScheduledVelocity};
use tiptrack_core::stats::{average_chi2_band, nees};
use tiptrack_core::time::NS_PER_MS;
use tiptrack_core::{Nanos, Vector};

const RUNS: usize = 100;
const WARMUP_NS: Nanos = 1_000 * NS_PER_MS;
const METHODS: [&str; 4] = ["fused", "fused_independent", "fused_ci", "centralized"];

/// Per method: Σ over runs of NEES at each scored fusion time, and Σ of squared position error.
struct Tally {
    nees: [Vec<f64>; 4],
    sq_pos: [f64; 4],
    count: usize,
}

fn one_run(sc: &Scenario, run: &Run, tally: &mut Tally) {
    one_run_with(sc, run, tally, &|| Box::new(ConstantVelocity::new(sc.q)));
}

fn one_run_with(sc: &Scenario, run: &Run, tally: &mut Tally, model: &dyn Fn() -> Box<dyn MotionModel<6>>) {
    let mut trackers = sc.trackers_with(model);
    let window = 150 * NS_PER_MS;
    let cfg = FusionCenterConfig { sensors: 3, window_ns: window, future_tolerance_ns: NS_PER_MS };
    let mut center = FusionCenter::new(cfg, model()).unwrap();
    let ccfg = CentralizedConfig { sensors: 3, window_ns: window, future_tolerance_ns: NS_PER_MS, init_derivative_var: [sc.v0_var; 2] };
    let mut central = CentralizedFilter::new(ccfg, model()).unwrap();
    let methods = [Method::Optimal, Method::Independent, Method::CovarianceIntersection(CiCriterion::Trace)];
    let mut ev = run.events.iter().peekable();
    let mut k_scored = 0;
    for &tk in &run.fusion_times {
        // Everything that arrived by t_k, then the fusion at t_k.
        while let Some(e) = ev.next_if(|e| e.arrival_ns <= tk) {
            let Some(track) = ungated(trackers[e.sensor].update(e.t_sensor_ns, &e.z, None)) else { continue };
            center.on_track(e.sensor, &track, e.arrival_ns).unwrap();
            central.on_measurement(e.sensor, track.t_ns, &e.z, &sc.sensors[e.sensor].r, e.arrival_ns).unwrap();
        }
        if tk < WARMUP_NS {
            continue;
        }
        let truth = run.truth(tk);
        let mut score = |m: usize, x: Vector<6>, p: &tiptrack_core::Matrix<6, 6>| {
            let err = truth - x;
            tally.nees[m][k_scored] += nees(&err, p).unwrap();
            tally.sq_pos[m] += err.fixed_rows::<3>(0).norm_squared();
        };
        for (m, &method) in methods.iter().enumerate() {
            let f = center.fuse_with(tk, method).unwrap();
            assert_eq!(f.tracks_used, 3);
            score(m, f.x, &f.p);
        }
        let c = central.estimate(tk).unwrap();
        score(3, c.x, &c.p);
        k_scored += 1;
    }
    assert_eq!(center.rejections().total(), 0);
    assert!(center.reorder_stats().late_replayed > 0, "the delays must reorder the arrivals");
    tally.count += k_scored;
}

#[test]
fn fused_is_near_centralized_consistent_and_naive_is_overconfident() {
    let sc = issue3();
    let k = sc.fusion_times_after(WARMUP_NS);
    let mut tally = Tally { nees: std::array::from_fn(|_| vec![0.0; k]), sq_pos: [0.0; 4], count: 0 };
    for r in 0..RUNS {
        let run = sc.run(1000 + r as u64, true);
        one_run(&sc, &run, &mut tally);
    }
    let (lo, hi) = average_chi2_band(RUNS, 6, 0.95);
    let mut anees = [0.0; 4];
    let mut inside = [0.0; 4];
    for m in 0..4 {
        let per_time: Vec<f64> = tally.nees[m].iter().map(|s| s / RUNS as f64).collect();
        anees[m] = per_time.iter().sum::<f64>() / k as f64;
        inside[m] = per_time.iter().filter(|&&a| a >= lo && a <= hi).count() as f64 / k as f64;
    }
    let rmse: Vec<f64> = tally.sq_pos.iter().map(|s| (s / tally.count as f64).sqrt()).collect();
    for m in 0..4 {
        eprintln!(
            "{:<18} position RMSE {:.4} mm  ANEES {:.3}  (band [{lo:.3}, {hi:.3}], {:.0}% of {k} fusion times inside)",
            METHODS[m],
            rmse[m],
            anees[m],
            100.0 * inside[m]
        );
    }
    let ratio = rmse[0] / rmse[3];
    eprintln!("fused / centralized RMSE = {ratio:.4} over {RUNS} runs");
    assert!(ratio <= 1.05, "fused RMSE {:.4} > 1.05 × centralized {:.4}", rmse[0], rmse[3]);
    // The time average of per-time ANEES has at most the spread of one of them, so the M-run band applies.
    assert!(anees[0] >= lo && anees[0] <= hi, "fused ANEES {} outside [{lo}, {hi}]", anees[0]);
    assert!(anees[3] >= lo && anees[3] <= hi, "centralized ANEES {} outside [{lo}, {hi}]", anees[3]);
    assert!(anees[1] > hi, "naive independent fusion should be overconfident: ANEES {} ≤ {hi}", anees[1]);
    // CI is conservative: never above the band.
    assert!(anees[2] <= hi, "CI ANEES {} above {hi}", anees[2]);
}

/// The same with q changing ×40 every 0.3 s (a hand that pauses and moves), the truth moved by
/// the same schedule: the trackers, the joint covariance, the fused prediction and the
/// centralized filter must all add each block's own Q (the `_over` path), or the fused ANEES
/// leaves its band: measured 6.06 in [5.34, 6.70]; with the filters' `_over` covariance calls
/// replaced by the dt ones (the latest q, 2000, throughout) 3.75.
#[test]
fn a_q_that_changes_in_time_keeps_the_fusion_exact_and_consistent() {
    let sc = issue3();
    let schedule = Arc::new(QSchedule::new(50.0, 50 * NS_PER_MS));
    for b in 0..(sc.duration_ns / (50 * NS_PER_MS) + 2) {
        let q = if (b / 6) % 2 == 0 { 50.0 } else { 2000.0 };
        schedule.decide(b * 50 * NS_PER_MS, q);
    }
    let model = ScheduledVelocity::new(schedule.clone(), 0.0);
    let k = sc.fusion_times_after(WARMUP_NS);
    let mut tally = Tally { nees: std::array::from_fn(|_| vec![0.0; k]), sq_pos: [0.0; 4], count: 0 };
    for r in 0..RUNS {
        let run = sc.run_with(5000 + r as u64, true, &model);
        one_run_with(&sc, &run, &mut tally, &|| Box::new(model.clone()));
    }
    let (lo, hi) = average_chi2_band(RUNS, 6, 0.95);
    let anees: Vec<f64> = (0..4).map(|m| tally.nees[m].iter().sum::<f64>() / (RUNS * k) as f64).collect();
    let rmse: Vec<f64> = tally.sq_pos.iter().map(|s| (s / tally.count as f64).sqrt()).collect();
    eprintln!("scheduled q: ANEES fused {:.3} centralized {:.3} (band [{lo:.3}, {hi:.3}]); RMSE fused {:.4} centralized {:.4}", anees[0], anees[3], rmse[0], rmse[3]);
    assert!(anees[0] >= lo && anees[0] <= hi, "fused ANEES {} outside [{lo}, {hi}]", anees[0]);
    assert!(anees[3] >= lo && anees[3] <= hi, "centralized ANEES {} outside [{lo}, {hi}]", anees[3]);
    assert!(rmse[0] / rmse[3] <= 1.05, "fused RMSE {:.4} > 1.05 × centralized {:.4}", rmse[0], rmse[3]);
}
