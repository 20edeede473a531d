//! The disagreement alarm over Monte Carlo runs: false alarms with the registration as measured,
//! and the time to the alarm when the EM registration goes off by `OFFSET_MM` (default 20, along
//! x) at 30 s (tiptrack_eval::alarms::bump_trial).
//!
//! `cargo run --release -p tiptrack-eval --example disagreement -- SCENARIO RUNS SEED [OFFSET_MM]`

use tiptrack_estimator::DisagreementStatus;
use tiptrack_eval::alarms::bump_trial;
use tiptrack_sim::{simulate, Scenario};

const BUMP_S: f64 = 30.0;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let sc = Scenario::builtin(a.get(1).map_or("nominal", |s| s.as_str())).unwrap();
    let runs: u64 = a.get(2).and_then(|s| s.parse().ok()).unwrap_or(10);
    let seed: u64 = a.get(3).and_then(|s| s.parse().ok()).unwrap_or(1);
    let offset: f64 = a.get(4).and_then(|s| s.parse().ok()).unwrap_or(20.0);
    let (mut false_alarm_runs, mut detected, mut worst, mut slowest) = (0, 0, 0.0f64, 0.0f64);
    for k in 0..runs {
        let t = bump_trial(&simulate(&sc, seed + k), offset, BUMP_S);
        false_alarm_runs += u64::from(t.before_bump > 0);
        worst = worst.max(t.chi2_before_max);
        if let Some(s) = t.after_bump_s {
            detected += 1;
            slowest = slowest.max(s);
        }
        println!("seed {:>4}: {t:?}", seed + k);
    }
    println!(
        "{}: {runs} runs; before the bump alarms in {false_alarm_runs} runs (largest χ² {worst:.1}, threshold {:.1}); \
         {offset} mm at {BUMP_S} s detected in {detected}, slowest {slowest:.2} s after",
        sc.name,
        DisagreementStatus::THRESHOLD
    );
}
