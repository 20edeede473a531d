//! Monte Carlo table of every method on the named scenarios, through the one estimator:
//! `cargo run --release -p tiptrack-eval --example table -- RUNS SEED SCENARIO...`
//! (what `tiptrack montecarlo` prints, for one run of the engine without Python).

use tiptrack_eval::montecarlo::{self, Config};
use tiptrack_sim::Scenario;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let runs: usize = args.first().and_then(|a| a.parse().ok()).unwrap_or(10);
    let seed: u64 = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(1);
    for name in &args[2.min(args.len())..] {
        let mut cfg = Config::new(Scenario::builtin(name).expect("a built-in scenario"), runs, seed);
        cfg.workers = 2;
        let mc = montecarlo::run(&cfg, &|_, _| {}).expect("runs");
        println!("{name}: {runs} runs from seed {seed}");
        for m in &mc.methods {
            let s = &m.summary;
            println!(
                "  {:<18} RMSE {:>7.3}  p95 {:>7.3}  ANEES {:>9.2} [{:.2}, {:.2}]  rejected {}",
                m.method.name(), s.rmse_mm, s.p95_mm, s.anees, s.anees_band.0, s.anees_band.1, m.rejected
            );
        }
    }
}
