//! The native replay path (issue-3 scenario: 3 sensors at 60 / 40 / 20 Hz, own clocks, arrival
//! delays 5–120 ms; local trackers + fusion center, optimal fusion every 20 ms), for timing and
//! instruction counting:
//! `valgrind --tool=callgrind --toggle-collect='*replay_events::replay*' target/release/examples/replay_events 60`
//! (seconds simulated; 120 events per second).
//! `--dump FILE` writes every fused x and P (text, full precision) to compare two builds.

#[path = "../tests/fusion_common/mod.rs"]
mod fusion_common;

use fusion_common::issue3;
use std::io::Write;
use tiptrack_core::fusion::{run_events, FusionCenter, FusionCenterConfig, Method, Pipeline, SensorEvent};
use tiptrack_core::models::ConstantVelocity;
use tiptrack_core::time::NS_PER_MS;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let seconds: i64 = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(60);
    let dump = args.iter().position(|a| a == "--dump").and_then(|i| args.get(i + 1)).cloned();
    let mut sc = issue3();
    sc.duration_ns = seconds * 1_000 * NS_PER_MS;
    let run = sc.run(31, true);
    let events: Vec<SensorEvent> =
        run.events.iter().map(|e| SensorEvent { sensor: e.sensor, t_sensor_ns: e.t_sensor_ns, z: e.z, r: None, arrival_ns: e.arrival_ns }).collect();
    let cfg = FusionCenterConfig { sensors: 3, window_ns: 150 * NS_PER_MS, future_tolerance_ns: NS_PER_MS };
    let center = FusionCenter::new(cfg, Box::new(ConstantVelocity::new(sc.q))).unwrap();
    let mut p = Pipeline::new(sc.trackers(), center, None);
    let mut out = dump.map(|f| std::io::BufWriter::new(std::fs::File::create(f).unwrap()));
    let mut fused = 0usize;
    let t0 = std::time::Instant::now();
    let n = replay(&mut p, &events, sc.fusion_period_ns, |f| {
        fused += 1;
        if let Some(o) = out.as_mut() {
            let v: Vec<String> = f.x.iter().chain(f.p.iter()).map(|v| format!("{v:e}")).collect();
            writeln!(o, "{} {}", f.t_ns, v.join(" ")).unwrap();
        }
    });
    let dt = t0.elapsed().as_secs_f64();
    let st = p.center.reorder_stats();
    println!(
        "{n} events, {fused} fusions in {dt:.3} s: {:.0} events/s ({:.3} µs/event incl. fusion); late {}, mean replay depth {:.2}",
        n as f64 / dt,
        1e6 * dt / n as f64,
        st.late_replayed,
        st.replay_steps as f64 / st.late_replayed.max(1) as f64
    );
}

/// Not inlined, so that `valgrind --tool=callgrind --toggle-collect='*replay_events::replay*'`
/// counts the replay alone (without making the scenario).
#[inline(never)]
fn replay(p: &mut Pipeline<6>, events: &[SensorEvent], period: tiptrack_core::Nanos, on_fused: impl FnMut(&tiptrack_core::fusion::FusedTrack<6>)) -> usize {
    run_events(p, events, period, Method::Optimal, on_fused)
}
