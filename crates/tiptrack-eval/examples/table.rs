//! Monte Carlo table of every method on the named scenarios, through the one estimator, as the
//! markdown rows of docs/results.md:
//! `cargo run --release -p tiptrack-eval --example table -- RUNS SEED SCENARIO...`
//! (what `tiptrack montecarlo` computes, without Python). Columns: tip RMSE, RMSE while the
//! stylus is occluded, p95, max (mm),
//! position ANEES with its band, and the batch-means test (mean, band; `ok` when consistent).

use tiptrack_eval::montecarlo::{self, Config};
use tiptrack_sim::Scenario;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let runs: usize = args.first().and_then(|a| a.parse().ok()).unwrap_or(10);
    let seed: u64 = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(1);
    println!("| scenario | method | RMSE | occluded | p95 | max | ANEES | band | batch-means NEES | refused |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for name in &args[2.min(args.len())..] {
        let mut cfg = Config::new(Scenario::builtin(name).expect("a built-in scenario"), runs, seed);
        cfg.workers = 2;
        let mc = montecarlo::run(&cfg, &|_, _| {}).expect("runs");
        for m in &mc.methods {
            let s = &m.summary;
            let batch = s.nees_batch.as_ref().map_or("–".to_string(), |b| {
                format!("{:.2} [{:.2}, {:.2}] {}", b.mean, b.band.0, b.band.1, if b.consistent { "ok" } else { "out" })
            });
            println!(
                "| {name} | {} | {:.3} | {} | {:.3} | {:.2} | {:.2} | [{:.2}, {:.2}] | {batch} | {} |",
                m.name,
                s.rmse_mm,
                s.rmse_occluded_mm.map_or("–".into(), |r| format!("{r:.3}")),
                s.p95_mm,
                s.max_mm,
                s.anees,
                s.anees_band.0,
                s.anees_band.1,
                m.rejected
            );
        }
    }
}
