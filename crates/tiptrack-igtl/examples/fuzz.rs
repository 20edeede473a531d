//! Long deterministic fuzz run of the frame and message decoders.
//!
//! `cargo run --release -p tiptrack-igtl --example fuzz -- [INPUTS] [SEED]` (default 1 000 000
//! inputs, seed 1). Panics on the first invariant violation, printing the offending input.

#[path = "../tests/harness/mod.rs"]
mod harness;

use harness::{corpus, make_input, run_one, Rng, Stats, FUZZ_LIMITS};
use std::time::Instant;

fn main() {
    let mut args = std::env::args().skip(1);
    let inputs: u64 = args.next().map(|a| a.parse().expect("INPUTS must be an integer")).unwrap_or(1_000_000);
    let seed: u64 = args.next().map(|a| a.parse().expect("SEED must be an integer")).unwrap_or(1);
    let corpus = corpus();
    let mut rng = Rng(seed);
    let mut stats = Stats::default();
    let t0 = Instant::now();
    for _ in 0..inputs {
        let input = make_input(&mut rng, &corpus);
        run_one(&input, &mut rng, FUZZ_LIMITS, &mut stats);
    }
    let s = stats;
    println!(
        "fuzz: {} inputs ({} bytes, seed {seed}, limit {} B) in {:.1} s: {} frames, {} decoded, {} decode errors ({} CRC), {} framing errors, 0 panics",
        s.inputs, s.bytes, FUZZ_LIMITS.max_body_size, t0.elapsed().as_secs_f64(), s.frames, s.decoded, s.decode_errors, s.crc_errors, s.framing_errors
    );
}
