//! Cost of placing samples with live clocks (`clock_estimation::live`): an optical reference at
//! 60 Hz and an EM sensor at 40 Hz, 50 ms offset; 10 s still (the 31-hypothesis bank cannot
//! collapse without motion), 10 s moving (it collapses), 10 s moving. Prints per phase the
//! median / p99 / max µs of one optical + EM step.
//!
//!     cargo run --release -p tiptrack-core --example live_cost
use std::time::Instant;
use tiptrack_core::clock_estimation::{LiveClocks, LiveRole, LiveSensor, OffsetFilterConfig};
use tiptrack_core::{Matrix, Vector};
fn main() {
    let r = Matrix::<3, 3>::identity() * 0.04;
    let s = vec![
        LiveSensor { name: "optical".into(), role: LiveRole::Reference { group: 0 }, r, filter: OffsetFilterConfig::default() },
        LiveSensor { name: "em".into(), role: LiveRole::Online { group: 0, feeds: true }, r, filter: OffsetFilterConfig::default() },
    ];
    let mut live = LiveClocks::new(&s, &[r]).unwrap();
    let path = |t: f64, moving: bool| if moving { Vector::<3>::new(40.0 * (1.3 * t).sin(), 30.0 * (0.7 * t).cos(), 10.0 * t.sin()) } else { Vector::<3>::new(1.0, 2.0, 3.0) };
    let mut per_phase = vec![Vec::new(), Vec::new(), Vec::new()];
    for k in 0..2400i64 {
        let t = k * 16_666_667;
        let ts = t as f64 * 1e-9;
        let phase = if ts < 10.0 { 0 } else if ts < 20.0 { 1 } else { 2 };
        let moving = phase > 0;
        let t0 = Instant::now();
        live.sample(0, t, &path(ts, moving), &r);
        if k % 3 != 0 {
            live.sample(1, t + 50_000_000, &path(ts, moving), &r);
        }
        per_phase[phase].push(t0.elapsed().as_nanos() as f64 / 1e3);
    }
    for (p, mut v) in per_phase.into_iter().enumerate() {
        v.sort_by(f64::total_cmp);
        eprintln!("phase {p}: median {:.1} us p99 {:.1} max {:.1}; estimate at the end (converged, σ ms): {:?}", v[v.len() / 2], v[v.len() * 99 / 100], v[v.len() - 1], live.estimate(1).map(|e| (e.converged, e.offset_sd_ns * 1e-6)));
    }
}
