//! Random and mutated-valid input to the frame decoder and message decoder: never a panic, never
//! a body buffer above the limit, every accepted message re-encodes to a fixed point. The long
//! run is `cargo run --release -p tiptrack-igtl --example fuzz -- 1000000`.

mod harness;

use harness::{corpus, make_input, run_one, Rng, Stats, FUZZ_LIMITS};
use proptest::prelude::*;
use tiptrack_igtl::{FrameDecoder, Limits, Message};

#[test]
fn deterministic_mutation_loop() {
    let corpus = corpus();
    let mut rng = Rng(0x5EED);
    let mut stats = Stats::default();
    for _ in 0..20_000 {
        let input = make_input(&mut rng, &corpus);
        run_one(&input, &mut rng, FUZZ_LIMITS, &mut stats);
    }
    // The mix must actually reach every path.
    assert!(stats.decoded > 1000 && stats.decode_errors > 1000, "{stats:?}");
    assert!(stats.crc_errors > 100 && stats.framing_errors > 100, "{stats:?}");
}

#[test]
fn whole_corpus_decodes() {
    for bytes in corpus() {
        Message::from_bytes(&bytes).unwrap();
    }
}

proptest! {
    #[test]
    fn random_bytes_never_panic(input in proptest::collection::vec(any::<u8>(), 0..400), seed in any::<u64>()) {
        let mut stats = Stats::default();
        run_one(&input, &mut Rng(seed), FUZZ_LIMITS, &mut stats);
        run_one(&input, &mut Rng(seed), Limits::default(), &mut stats);
    }

    #[test]
    fn mutated_frames_never_panic(seed in any::<u64>()) {
        let corpus = corpus();
        let mut rng = Rng(seed);
        let mut stats = Stats::default();
        for _ in 0..20 {
            let input = make_input(&mut rng, &corpus);
            run_one(&input, &mut rng, FUZZ_LIMITS, &mut stats);
        }
    }

    #[test]
    fn chunking_does_not_matter(cuts in proptest::collection::vec(0usize..2000, 0..12)) {
        let stream: Vec<u8> = corpus().concat();
        let mut whole = FrameDecoder::default();
        whole.push(&stream);
        let mut expected = Vec::new();
        while let Some(f) = whole.next_frame().unwrap() { expected.push(f); }

        let mut cuts: Vec<usize> = cuts.into_iter().map(|c| c % (stream.len() + 1)).collect();
        cuts.sort_unstable();
        let mut dec = FrameDecoder::default();
        let mut got = Vec::new();
        let mut start = 0;
        for c in cuts.into_iter().chain([stream.len()]) {
            dec.push(&stream[start..c]);
            start = c;
            while let Some(f) = dec.next_frame().unwrap() { got.push(f); }
        }
        prop_assert_eq!(got, expected);
    }
}
