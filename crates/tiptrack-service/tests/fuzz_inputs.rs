//! Smoke run of the file-input fuzzers (the long runs: examples/fuzz_inputs.rs, figures in
//! docs/reliability.md): mutated recordings, configurations and scenarios give a value or a
//! specific error, never a panic; the corpus itself loads.

#[path = "fuzz_harness/mod.rs"]
mod fuzz_harness;

use fuzz_harness::{run_one, Corpus, Kind, Rng, Stats};

#[test]
fn the_corpus_is_valid() {
    let c = Corpus::new();
    assert_eq!(tiptrack_service::record::parse_recording(&c.recording).unwrap().records.len(), 7);
    for t in &c.configs {
        let cfg = tiptrack_service::ServiceConfig::from_toml(t, "corpus.toml").unwrap();
        tiptrack_service::configured(&cfg).unwrap();
    }
    for t in &c.scenarios {
        tiptrack_sim::Scenario::from_toml_str(t).unwrap();
    }
}

#[test]
fn mutated_inputs_never_panic() {
    let corpus = Corpus::new();
    for (kind, n) in [(Kind::Recording, 20_000), (Kind::Config, 3_000), (Kind::Scenario, 1_000)] {
        let mut rng = Rng(7);
        let mut stats = Stats::default();
        for _ in 0..n {
            run_one(kind, &mut rng, &corpus, &mut stats);
        }
        // Both outcomes are exercised: the mutations are neither all harmless nor all fatal.
        assert!(stats.ok > 0 && stats.errors > 0, "{kind:?}: {stats:?}");
        if kind == Kind::Recording {
            assert!(stats.torn > 0, "{stats:?}");
        }
    }
}
