//! The one estimator over a simulated room, every input in arrival order, an output every 1/60 s
//! (the loop of `tiptrack bench`'s replay_estimator row), for instruction counts:
//! `valgrind --tool=callgrind target/release/examples/replay_cost tiptrack or-hard 30`.
use std::hint::black_box;
use std::time::Instant;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let method = a.get(1).map_or("tiptrack", |s| s.as_str());
    let room = a.get(2).map_or("or-hard", |s| s.as_str());
    let seconds: f64 = a.get(3).map_or(30.0, |s| s.parse().expect("seconds"));
    let mut sc = tiptrack_sim::Scenario::builtin(room).expect("a built-in room");
    sc.duration_s = seconds;
    let rec = tiptrack_sim::simulate(&sc, 1);
    let mut config = tiptrack_eval::view::config_for(&rec);
    config.method = tiptrack_estimator::Method::parse(method).expect("a method");
    let inputs = tiptrack_eval::view::inputs(&rec, &config);
    let t0 = Instant::now();
    replay(&config, &inputs);
    let dt = t0.elapsed().as_secs_f64();
    println!("{method} on {room} ({seconds} s): {} inputs, {:.2} µs per input", inputs.len(), dt * 1e6 / inputs.len() as f64);
    // Each input's own time (its sample and the outputs due before it): the tail a live
    // service's latency shows.
    let mut each = per_input(&config, &inputs);
    each.sort_by(f64::total_cmp);
    let q = |f: f64| each[((each.len() - 1) as f64 * f) as usize];
    println!("per input: median {:.1} µs, p99 {:.1}, p99.9 {:.1}, max {:.1}", q(0.5), q(0.99), q(0.999), q(1.0));
}

fn per_input(config: &tiptrack_estimator::EstimatorConfig, inputs: &[tiptrack_eval::view::Input]) -> Vec<f64> {
    let period = 1_000_000_000 / 60;
    let mut est = tiptrack_estimator::Estimator::new(config).expect("estimator");
    let mut next = inputs.first().map_or(0, |i| i.t_arrival_ns) + period;
    inputs
        .iter()
        .map(|x| {
            let t = Instant::now();
            while next < x.t_arrival_ns {
                black_box(est.output(next));
                next += period;
            }
            est.on_sample(x.sensor, x.t_sensor_ns, x.t_arrival_ns, &x.sample);
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect()
}

/// The timed part (callgrind: `--toggle-collect='*replay_cost::replay*'`).
#[inline(never)]
fn replay(config: &tiptrack_estimator::EstimatorConfig, inputs: &[tiptrack_eval::view::Input]) {
    let period = 1_000_000_000 / 60;
    let mut est = tiptrack_estimator::Estimator::new(config).expect("estimator");
    let mut next = inputs.first().map_or(0, |i| i.t_arrival_ns) + period;
    for x in inputs {
        while next < x.t_arrival_ns {
            black_box(est.output(next));
            next += period;
        }
        est.on_sample(x.sensor, x.t_sensor_ns, x.t_arrival_ns, &x.sample);
    }
}
