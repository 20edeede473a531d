//! `async-linear` is the linear-Gaussian check of the fusion centre: issue 11 must not change a
//! byte of its samples or truth (the header's resolved scenario gains the new keys' defaults).

use tiptrack_sim::{simulate, Scenario};

/// FNV-1a over every line after the header.
fn body_hash(name: &str, seed: u64) -> u64 {
    let mut out = Vec::new();
    simulate(&Scenario::builtin(name).unwrap(), seed).write_jsonl(&mut out).unwrap();
    let start = out.iter().position(|&b| b == b'\n').unwrap() + 1;
    out[start..].iter().fold(0xCBF2_9CE4_8422_2325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01B3))
}

#[test]
fn async_linear_samples_and_truth_are_unchanged() {
    // Hashes taken on commit 8f6a3a4, before issue 11.
    let got = [body_hash("async-linear", 1), body_hash("async-linear", 8)];
    eprintln!("async-linear body hashes: {got:?}");
    assert_eq!(got, [4280547319110176309, 9969002124279068991]);
}
