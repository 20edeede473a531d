//! Monte Carlo table of every method on the named scenarios, through the one estimator, as the
//! markdown rows of docs/results.md:
//! `cargo run --release -p tiptrack-eval --example table -- RUNS SEED SCENARIO...` (names or .toml paths)
//! (what `tiptrack montecarlo` computes, without Python). Columns: tip RMSE, RMSE while the
//! stylus is occluded, p95, max (mm),
//! position ANEES with its band, and the batch-means test (mean, band; `ok` when consistent).
//! HEADING=1: also each method's tip-axis error (deg, overall and occluded) and axis NEES, on stderr.

use tiptrack_eval::montecarlo::{self, Config};
use tiptrack_sim::Scenario;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let runs: usize = args.first().and_then(|a| a.parse().ok()).unwrap_or(10);
    let seed: u64 = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(1);
    println!("| scenario | method | RMSE | occluded | p95 | max | ANEES | band | batch-means NEES | refused |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for name in &args[2.min(args.len())..] {
        // A built-in name or the path of a scenario file (a room none of the built-ins is).
        let scenario = match Scenario::builtin(name) {
            Ok(s) => s,
            Err(_) => Scenario::from_toml_str(&std::fs::read_to_string(name).expect("a built-in name or a readable scenario file"))
                .expect("a valid scenario file"),
        };
        let mut cfg = Config::new(scenario, runs, seed);
        cfg.workers = 2;
        // Q=…: the process noise instead of the configuration's (mm²/s³); METHODS=a,b: only those.
        cfg.options.q_mm2_s3 = std::env::var("Q").ok().and_then(|q| q.parse().ok());
        // FIXED_Q=1: q held at its configured value (what the online q gains).
        cfg.options.fixed_q = std::env::var("FIXED_Q").is_ok();
        // DATASHEET_NOISE=1: the datasheet's noise figures throughout (what the online jitter gains).
        cfg.options.datasheet_noise = std::env::var("DATASHEET_NOISE").is_ok();
        if let Ok(list) = std::env::var("METHODS") {
            cfg.methods = Some(list.split(',').map(|m| tiptrack_eval::MethodName::parse(m).expect("a method")).collect());
        }
        let mc = montecarlo::run(&cfg, &|_, _| {}).expect("runs");
        for m in &mc.methods {
            let s = &m.summary;
            if std::env::var("HEADING").is_ok() {
                let f = |v: Option<f64>| v.map_or("–".to_string(), |x| format!("{x:.2}"));
                eprintln!("{name} {} heading {} occluded {} NEES {} {:?}", m.name, f(s.heading_rmse_deg), f(s.heading_rmse_occluded_deg), f(s.orientation_anees), s.orientation_anees_band);
            }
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
