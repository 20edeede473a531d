//! The one estimator over a simulated room, every input in arrival order, an output every 1/60 s
//! (`view::drive`, the loop of `tiptrack bench`'s replay_estimator row), for instruction counts
//! and the per-input tail:
//! `valgrind --tool=callgrind --toggle-collect='*replay_cost::replay*' target/release/examples/replay_cost tiptrack or-hard 120`.
use std::time::Instant;

use tiptrack_estimator::{Estimator, EstimatorConfig};
use tiptrack_eval::view::{self, Input};

const PERIOD_NS: i64 = 1_000_000_000 / 60;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let method = a.get(1).map_or("tiptrack", |s| s.as_str());
    let room = a.get(2).map_or("or-hard", |s| s.as_str());
    let seconds: f64 = a.get(3).map_or(30.0, |s| s.parse().expect("seconds"));
    let mut sc = tiptrack_sim::Scenario::builtin(room).expect("a built-in room");
    sc.duration_s = seconds;
    let rec = tiptrack_sim::simulate(&sc, 1);
    let mut config = view::config_for(&rec);
    config.method = tiptrack_estimator::Method::parse(method).expect("a method");
    let inputs = view::inputs(&rec, &config);
    let t0 = Instant::now();
    replay(&config, &inputs);
    let dt = t0.elapsed().as_secs_f64();
    println!("{method} on {room} ({seconds} s): {} inputs, {:.2} µs per input", inputs.len(), dt * 1e6 / inputs.len() as f64);
    let mut each = Vec::with_capacity(inputs.len());
    view::drive(&mut Estimator::new(&config).expect("estimator"), &inputs, PERIOD_NS, Some(&mut each));
    each.sort_by(f64::total_cmp);
    let q = |f: f64| each[((each.len() - 1) as f64 * f) as usize];
    println!("per input: median {:.1} µs, p99 {:.1}, p99.9 {:.1}, max {:.1}", q(0.5), q(0.99), q(0.999), q(1.0));
}

/// The timed part (callgrind: `--toggle-collect='*replay_cost::replay*'`).
#[inline(never)]
fn replay(config: &EstimatorConfig, inputs: &[Input]) {
    view::drive(&mut Estimator::new(config).expect("estimator"), inputs, PERIOD_NS, None);
}
