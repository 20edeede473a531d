//! Monte Carlo from the command line, natively (no Python), with its wall time:
//! `cargo run --release -p tiptrack-eval --example montecarlo -- SCENARIO [RUNS] [SEED] [WORKERS]` (a name or a .toml path)
//! (`METHODS=fused,tiptrack` runs only those; `Q=3000` sets the process noise).

use std::time::Instant;

use tiptrack_eval::montecarlo::{run, Config};
use tiptrack_sim::Scenario;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let name = a.get(1).map_or("nominal", String::as_str);
    // A built-in name or the path of a scenario file.
    let scenario = Scenario::builtin(name).unwrap_or_else(|_| {
        Scenario::from_toml_str(&std::fs::read_to_string(name).expect("a built-in name or a readable scenario file")).expect("a valid scenario file")
    });
    let mut cfg = Config::new(scenario, a.get(2).and_then(|s| s.parse().ok()).unwrap_or(10), a.get(3).and_then(|s| s.parse().ok()).unwrap_or(1));
    cfg.workers = a.get(4).and_then(|s| s.parse().ok()).unwrap_or(2);
    if let Ok(list) = std::env::var("METHODS") {
        cfg.methods = Some(list.split(',').map(|m| tiptrack_eval::MethodName::parse(m).expect("a method name")).collect());
    }
    // RIGID=1: the session as a rigid tool with one EM coil (view::rigid).
    cfg.options.rigid = std::env::var("RIGID").is_ok_and(|v| v == "1");
    // Q=…: the process noise instead of the configuration's (mm²/s³).
    cfg.options.q_mm2_s3 = std::env::var("Q").ok().and_then(|q| q.parse().ok());
    // DATASHEET_NOISE=1: the datasheet's noise figures throughout (what the online jitter gains).
    cfg.options.datasheet_noise = std::env::var("DATASHEET_NOISE").is_ok();
    let t0 = Instant::now();
    let mc = run(&cfg, &|_, _| {}).expect("the Monte Carlo runs");
    let dt = t0.elapsed().as_secs_f64();
    println!("{} runs of {} (seed {}), {} workers: {dt:.2} s", mc.runs, mc.scenario, mc.seed, cfg.workers);
    for m in &mc.methods {
        let s = &m.summary;
        println!(
            "{:<18} rmse {:7.3} (occluded {:>7})  p95 {:7.3}  max {:7.3}  anees {:8.3} [{:.3}, {:.3}] inside {:4.0}%  rejected {}",
            m.name,
            s.rmse_mm,
            s.rmse_occluded_mm.map_or("–".into(), |r| format!("{r:.3}")),
            s.p95_mm,
            s.max_mm,
            s.anees,
            s.anees_band.0,
            s.anees_band.1,
            100.0 * s.inside,
            m.rejected
        );
    }
    for c in &mc.clocks {
        println!(
            "clock {:<12} converged {}/{} (within {} s of motion: {}); offset error RMS {:.2} ms (σ {:.2}); NEES {:.2} in [{:.2}, {:.2}]; drift {:.1} ppm (σ {:.1}) NEES {:.2}",
            c.sensor, c.converged_runs, c.runs, tiptrack_eval::clock_scores::QUICK_MOTION_S, c.converged_quickly_runs, c.offset_rmse_ms, c.offset_sd_ms, c.offset_nees, c.band.0, c.band.1, c.drift_rmse_ppm, c.drift_sd_ppm, c.drift_nees
        );
    }
    if let Some(b) = mc.pcrlb_rmse_mm {
        println!("{:<18} rmse {b:7.3}", "pcrlb");
    }
}
