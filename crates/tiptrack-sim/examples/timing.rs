//! Time `simulate` on the built-in scenarios:
//! `cargo run --release -p tiptrack-sim --example timing [scenario] [runs]`.

use std::time::Instant;

use tiptrack_sim::{simulate, Scenario};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let names: Vec<&str> = match args.get(1) {
        Some(n) => vec![n.as_str()],
        None => Scenario::names().to_vec(),
    };
    let runs: u64 = args.get(2).and_then(|r| r.parse().ok()).unwrap_or(20);
    for name in names {
        let s = Scenario::builtin(name).expect("a built-in scenario");
        let mut best = f64::INFINITY;
        let mut messages = 0;
        for seed in 0..runs {
            let start = Instant::now();
            let r = simulate(&s, seed);
            best = best.min(start.elapsed().as_secs_f64() * 1e3);
            messages = r.samples.len();
        }
        println!("{name:>12}: best {best:6.2} ms per {:.0} s run ({runs} runs), {messages} messages", s.duration_s);
    }
}
