//! Long deterministic fuzz run of the service's file inputs (tests/fuzz_harness).
//!
//! `cargo run --release -p tiptrack-service --example fuzz_inputs -- KIND [INPUTS] [SEED]`, KIND
//! one of `recording`, `config`, `scenario` (default 100 000 inputs, seed 1). Panics on the first
//! violation, printing the offending input.

#[path = "../tests/fuzz_harness/mod.rs"]
mod fuzz_harness;

use fuzz_harness::{run_one, Corpus, Kind, Rng, Stats};
use std::time::Instant;

fn main() {
    let mut args = std::env::args().skip(1);
    let kind_name = args.next().unwrap_or_else(|| {
        eprintln!("usage: fuzz_inputs recording|config|scenario [INPUTS] [SEED]");
        std::process::exit(2)
    });
    let kind = Kind::parse(&kind_name).unwrap_or_else(|| {
        eprintln!("unknown kind {kind_name:?}: recording, config or scenario");
        std::process::exit(2)
    });
    let inputs: u64 = args.next().map(|a| a.parse().expect("INPUTS must be an integer")).unwrap_or(100_000);
    let seed: u64 = args.next().map(|a| a.parse().expect("SEED must be an integer")).unwrap_or(1);
    let corpus = Corpus::new();
    let mut rng = Rng(seed);
    let mut stats = Stats::default();
    let t0 = Instant::now();
    for _ in 0..inputs {
        run_one(kind, &mut rng, &corpus, &mut stats);
    }
    println!(
        "fuzz {kind_name}: {} inputs (seed {seed}) in {:.1} s: {} read, {} specific errors, {} torn tails, slowest input {:.1} ms, 0 panics",
        stats.inputs,
        t0.elapsed().as_secs_f64(),
        stats.ok,
        stats.errors,
        stats.torn,
        stats.slowest.as_secs_f64() * 1e3
    );
}
