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

/// FNV-1a over the whole recording, header included.
fn file_hash(name: &str, seed: u64) -> u64 {
    let mut out = Vec::new();
    simulate(&Scenario::builtin(name).unwrap(), seed).write_jsonl(&mut out).unwrap();
    out.iter().fold(0xCBF2_9CE4_8422_2325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01B3))
}

#[test]
fn existing_scenarios_are_byte_identical() {
    // Hashes of the whole files (header included) taken on commit 62d1cf8, before the acoustic
    // sensor: adding it must not change a byte of any scenario that does not use it.
    let names = ["nominal", "async-linear", "distortion", "occlusion", "deflection", "ultrasound", "or-hard", "or-realistic", "or-ndi-rates"];
    let got: Vec<(&str, u64)> = names.iter().map(|&n| (n, file_hash(n, 3))).collect();
    eprintln!("file hashes: {got:?}");
    let want: [(&str, u64); 9] = [
        ("nominal", 17497786873043058771),
        ("async-linear", 5755675517001418356),
        ("distortion", 16768870107089702479),
        ("occlusion", 4236917478809419860),
        ("deflection", 9888393772512062691),
        ("ultrasound", 8093227940767215327),
        ("or-hard", 5714718348476105776),
        ("or-realistic", 5214031441503074017),
        ("or-ndi-rates", 15660075165690301135),
    ];
    assert_eq!(got, want);
}
