//! Throughput of the native path (events through local trackers + fusion center, fused output at
//! 50 Hz). Ignored by default (timing, not correctness): `cargo test --release -- --ignored`.

mod fusion_common;

use fusion_common::issue3;
use std::time::Instant;
use tiptrack_core::fusion::{run_events, FusionCenter, FusionCenterConfig, Method, Pipeline, SensorEvent};
use tiptrack_core::models::ConstantVelocity;
use tiptrack_core::time::NS_PER_MS;

#[test]
#[ignore]
fn replay_events_throughput() {
    let mut sc = issue3();
    sc.duration_ns = 60_000 * NS_PER_MS;
    let run = sc.run(31, true);
    let events: Vec<SensorEvent> =
        run.events.iter().map(|e| SensorEvent { sensor: e.sensor, t_sensor_ns: e.t_sensor_ns, z: e.z, r: None, arrival_ns: e.arrival_ns }).collect();
    let center = FusionCenter::new(FusionCenterConfig { sensors: 3, window_ns: 150 * NS_PER_MS, future_tolerance_ns: NS_PER_MS }, Box::new(ConstantVelocity::new(sc.q))).unwrap();
    let mut p = Pipeline::new(sc.trackers(), center, None);
    let mut fused = 0usize;
    let t0 = Instant::now();
    let period = std::env::var("FUSION_PERIOD_NS").ok().and_then(|s| s.parse().ok()).unwrap_or(sc.fusion_period_ns);
    let n = run_events(&mut p, &events, period, Method::Optimal, |_| fused += 1);
    let dt = t0.elapsed().as_secs_f64();
    let st = p.center.reorder_stats();
    eprintln!(
        "{n} events, {fused} fusions in {dt:.3} s: {:.0} events/s ({:.2} µs/event incl. fusion); late {} of {n}, mean replay depth {:.1}",
        n as f64 / dt,
        1e6 * dt / n as f64,
        st.late_replayed,
        st.replay_steps as f64 / st.late_replayed.max(1) as f64
    );
    assert_eq!(n, events.len());
}
