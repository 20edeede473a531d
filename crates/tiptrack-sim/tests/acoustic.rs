//! The acoustic range sensor, measured from the simulator's output: ranges are the true distances
//! × the session's speed-of-sound scale within the stated noise, multipath and blocked paths come
//! at their rates and are in the events, the header's beacons are off by the stated σ, and adding
//! the sensor changes nothing else.

use std::collections::BTreeSet;

use nalgebra::Vector3;
use tiptrack_sim::recording::AcousticTruth;
use tiptrack_sim::world::inside;
use tiptrack_sim::{simulate, Payload, Recording, Scenario, World};

const DEVICE: &str = "AcousticRanges";

fn acoustic(seconds: f64) -> Scenario {
    let mut s = Scenario::builtin("acoustic").unwrap();
    s.duration_s = seconds;
    s
}

/// Two-sided 99.9 % band of a χ² with n degrees of freedom (Wilson–Hilferty).
fn chi2_band(n: usize) -> (f64, f64) {
    let n = n as f64;
    let q = |z: f64| n * (1.0 - 2.0 / (9.0 * n) + z * (2.0 / (9.0 * n)).sqrt()).powi(3);
    (q(-3.29), q(3.29))
}

/// Two-sided 99.9 % band of a binomial count (normal approximation).
fn binomial_band(n: usize, p: f64) -> (f64, f64) {
    let (m, sd) = (n as f64 * p, (n as f64 * p * (1.0 - p)).sqrt());
    (m - 3.29 * sd, m + 3.29 * sd)
}

fn ranges(s: &tiptrack_sim::Sample) -> &[Option<f64>] {
    match &s.payload {
        Payload::Ranges { ranges_mm } => ranges_mm,
        other => panic!("{DEVICE} sent {other:?}"),
    }
}

/// Per range: (t_true_ns, beacon, reported, scale × true distance), with the truth of the session.
fn residuals<'a>(sc: &Scenario, r: &'a Recording, seed: u64) -> (Vec<(i64, usize, Option<f64>, f64)>, &'a AcousticTruth) {
    let world = World::new(sc, seed);
    let truth = &r.header.events.acoustic[DEVICE];
    let beacons: Vec<Vector3<f64>> = truth.beacons_mm.iter().map(|b| Vector3::new(b[0], b[1], b[2])).collect();
    let mut out = Vec::new();
    for s in r.samples_of(DEVICE) {
        let tip = world.tip(s.t_true_ns).position;
        let v = ranges(s);
        assert_eq!(v.len(), beacons.len());
        for (b, (reported, beacon)) in v.iter().zip(&beacons).enumerate() {
            out.push((s.t_true_ns, b, *reported, truth.range_scale * (tip - beacon).norm()));
        }
    }
    (out, truth)
}

#[test]
fn ranges_are_the_true_distances_times_the_scale_within_the_noise() {
    let (sc, seed) = (acoustic(60.0), 11);
    let r = simulate(&sc, seed);
    let cfg = &sc.sensors.acoustic[0];
    let (all, truth) = residuals(&sc, &r, seed);
    // One sample per tick at 20 Hz, in arrival order, with the sensor's id.
    assert!((1195..=1201).contains(&r.samples_of(DEVICE).count()));
    assert!(r.samples_of(DEVICE).all(|s| s.sensor == "acoustic"));
    let late: BTreeSet<(i64, usize)> = truth.multipath.iter().map(|m| (m.t_true_ns, m.beacon)).collect();
    let (mut n, mut sum, mut sum2) = (0usize, 0.0, 0.0);
    for &(t, b, reported, expected) in &all {
        let Some(x) = reported else { continue };
        if late.contains(&(t, b)) {
            continue;
        }
        let z = (x - expected) / cfg.range_noise_mm;
        n += 1;
        sum += z;
        sum2 += z * z;
    }
    let (lo, hi) = chi2_band(n);
    let mean = sum / n as f64;
    eprintln!("ranges: {n} direct, χ² {sum2:.1} in [{lo:.1}, {hi:.1}], mean z {mean:.4}, scale {:.5}", truth.range_scale);
    assert!(n > 4000, "{n}");
    assert!((lo..=hi).contains(&sum2), "χ² {sum2} of {n} outside [{lo}, {hi}]");
    assert!(mean.abs() < 3.29 / (n as f64).sqrt(), "{mean}");
    // The scale matters: without it the ranges are off by far more than the noise.
    let unscaled: f64 = all.iter().filter_map(|&(_, _, x, e)| x.map(|x| ((x - e / truth.range_scale) / cfg.range_noise_mm).powi(2))).sum();
    assert!((truth.range_scale - 1.0).abs() < 0.003 || unscaled > 2.0 * hi, "{unscaled}");
    // Scale = assumed / true speed.
    assert!((truth.range_scale * truth.speed_of_sound_m_s - cfg.speed_of_sound_m_s).abs() < 1e-9);
    assert_eq!(r.header.acoustic[DEVICE].speed_of_sound_m_s, 1540.0);
}

#[test]
fn multipath_comes_at_its_rate_late_by_the_configured_amount() {
    let (sc, mut n, mut k) = (acoustic(60.0), 0usize, 0usize);
    let cfg = &sc.sensors.acoustic[0];
    for seed in 1..=4 {
        let r = simulate(&sc, seed);
        let (all, truth) = residuals(&sc, &r, seed);
        n += all.iter().filter(|x| x.2.is_some()).count();
        k += truth.multipath.len();
        for m in &truth.multipath {
            assert!((cfg.multipath_extra_mm[0]..=cfg.multipath_extra_mm[1]).contains(&m.extra_mm), "{m:?}");
            let &(_, _, x, e) = all.iter().find(|x| (x.0, x.1) == (m.t_true_ns, m.beacon)).expect("a multipath range was reported");
            let z = (x.expect("not blocked") - e - m.extra_mm) / cfg.range_noise_mm;
            assert!(z.abs() < 5.0, "{m:?}: {z}");
        }
    }
    let (lo, hi) = binomial_band(n, cfg.multipath_probability);
    eprintln!("multipath: {k} of {n} ranges ({:.2} %), band [{lo:.0}, {hi:.0}]", 100.0 * k as f64 / n as f64);
    assert!((lo..=hi).contains(&(k as f64)), "{k} of {n}");
}

#[test]
fn blocked_beacons_give_no_range_exactly_while_blocked_at_a_plausible_rate() {
    let (sc, seed) = (acoustic(600.0), 3);
    let r = simulate(&sc, seed);
    let cfg = &sc.sensors.acoustic[0];
    let truth = &r.header.events.acoustic[DEVICE];
    assert_eq!(truth.blocked_ns.len(), 4);
    let (mut none, mut total) = (0usize, 0usize);
    for s in r.samples_of(DEVICE) {
        for (b, x) in ranges(s).iter().enumerate() {
            assert_eq!(x.is_none(), inside(&truth.blocked_ns[b], s.t_true_ns), "beacon {b} at {}", s.t_true_ns);
            none += usize::from(x.is_none());
            total += 1;
        }
    }
    // A renewal process: exponential gaps of mean 60/per_minute s, then a log-uniform blocked
    // interval of mean (hi − lo)/ln(hi/lo).
    let (lo, hi) = (cfg.blocked_min_s, cfg.blocked_max_s);
    let mean_len = (hi - lo) / (hi / lo).ln();
    let gap = 60.0 / cfg.blocked_per_minute;
    let expected = mean_len / (mean_len + gap);
    let fraction = none as f64 / total as f64;
    let episodes: usize = truth.blocked_ns.iter().map(Vec::len).sum();
    let expected_episodes = 4.0 * sc.duration_s / (mean_len + gap);
    eprintln!("blocked: {:.2} % of ranges (expected {:.2} %), {episodes} episodes (expected {expected_episodes:.0})", 100.0 * fraction, 100.0 * expected);
    assert!((0.6 * expected..=1.6 * expected).contains(&fraction), "{fraction}");
    let sd = expected_episodes.sqrt();
    assert!((episodes as f64 - expected_episodes).abs() < 3.29 * sd, "{episodes}");
    for iv in truth.blocked_ns.iter().flatten() {
        let len = (iv[1] - iv[0]) as f64 * 1e-9;
        assert!(len >= lo - 1e-9, "{iv:?}");
    }
}

#[test]
fn the_header_beacons_are_off_by_the_stated_sigma_and_the_speed_by_its_own() {
    let sc = acoustic(1.0);
    let cfg = &sc.sensors.acoustic[0];
    let (mut beacon_chi2, mut n, mut speed_chi2, mut seeds) = (0.0, 0usize, 0.0, 0usize);
    for seed in 0..200 {
        let r = simulate(&sc, seed);
        let setup = &r.header.acoustic[DEVICE];
        let truth = &r.header.events.acoustic[DEVICE];
        assert_eq!(truth.beacons_mm, cfg.beacons_mm);
        assert_eq!((setup.beacon_sd_mm, setup.range_sd_mm, setup.speed_of_sound_rel_sd), (0.3, 0.5, 0.015));
        for (known, real) in setup.beacons_mm.iter().zip(&truth.beacons_mm) {
            for i in 0..3 {
                beacon_chi2 += ((known[i] - real[i]) / setup.beacon_sd_mm).powi(2);
                n += 1;
            }
        }
        let e = truth.speed_of_sound_m_s / setup.speed_of_sound_m_s - 1.0;
        assert!(e.abs() <= 3.0 * cfg.speed_of_sound_error + 1e-12, "{e}");
        speed_chi2 += (e / cfg.speed_of_sound_error).powi(2);
        seeds += 1;
    }
    let (lo, hi) = chi2_band(n);
    eprintln!("beacon registration: χ² {beacon_chi2:.1} of {n} in [{lo:.1}, {hi:.1}]");
    assert!((lo..=hi).contains(&beacon_chi2));
    // e is N(0, σ²) truncated at ±3σ: its variance is 0.973 σ², inside the χ² band.
    let (lo, hi) = chi2_band(seeds);
    eprintln!("speed of sound: χ² {speed_chi2:.1} of {seeds} in [{lo:.1}, {hi:.1}]");
    assert!((lo..=hi).contains(&speed_chi2));
}

#[test]
fn same_seed_same_bytes_other_seed_other_ranges() {
    let jsonl = |r: &Recording| {
        let mut out = Vec::new();
        r.write_jsonl(&mut out).unwrap();
        out
    };
    let sc = acoustic(10.0);
    let (a, b, c) = (simulate(&sc, 42), simulate(&sc, 42), simulate(&sc, 43));
    assert_eq!(jsonl(&a), jsonl(&b));
    let ranges_of = |r: &Recording| r.samples_of(DEVICE).map(|s| ranges(s).to_vec()).collect::<Vec<_>>();
    assert_ne!(ranges_of(&a), ranges_of(&c));
    assert_ne!(a.header.acoustic, c.header.acoustic);
}

#[test]
fn adding_the_sensor_changes_no_other_sensor() {
    let mut without = Scenario::builtin("or-hard").unwrap();
    without.duration_s = 20.0;
    let mut with = without.clone();
    with.sensors.acoustic.push(Default::default());
    let (a, b) = (simulate(&without, 9), simulate(&with, 9));
    let others: Vec<_> = b.samples.iter().filter(|s| s.device != DEVICE).cloned().collect();
    assert_eq!(a.samples, others);
    assert_eq!(a.truth, b.truth);
    let mut header = b.header.clone();
    header.acoustic.clear();
    header.events.acoustic.clear();
    header.devices.retain(|d| d.device != DEVICE);
    header.scenario.sensors.acoustic.clear();
    assert_eq!(a.header, header);
    assert!(b.header.devices.iter().any(|d| d.device == DEVICE && d.sensor == "acoustic" && d.kind == "acoustic" && d.rate_hz == 20.0));
}

fn err(text: &str) -> String {
    Scenario::from_toml_str(text).unwrap_err().to_string()
}

#[test]
fn bad_acoustic_configs_name_the_key_and_the_problem() {
    let e = err("[[sensors.acoustic]]\nbeacons_mm = []\n");
    assert!(e.contains("sensors.acoustic[0].beacons_mm = []: needs at least one beacon"), "{e}");
    let e = err("[[sensors.acoustic]]\nbeacons_mm = [[0.0, 0.0, 0.0], [nan, 1.0, 2.0]]\n");
    assert!(e.contains("sensors.acoustic[0].beacons_mm[1] = [NaN, 1, 2]: must be finite"), "{e}");
    let e = err("[[sensors.acoustic]]\nrange_noise_mm = -0.5\n");
    assert!(e.contains("sensors.acoustic[0].range_noise_mm = -0.5: must be > 0"), "{e}");
    let e = err("[[sensors.acoustic]]\nmultipath_probability = 1.5\n");
    assert!(e.contains("sensors.acoustic[0].multipath_probability = 1.5: must be in [0, 1]"), "{e}");
    let e = err("[[sensors.acoustic]]\nmultipath_extra_mm = [0.0, 30.0]\n");
    assert!(e.contains("sensors.acoustic[0].multipath_extra_mm = [0, 30]: must be [lo, hi] with 0 < lo"), "{e}");
    let e = err("[[sensors.acoustic]]\nblocked_min_s = 2.0\nblocked_max_s = 1.0\n");
    assert!(e.contains("sensors.acoustic[0].blocked_max_s = 1: must be ≥ blocked_min_s = 2"), "{e}");
    let e = err("[[sensors.acoustic]]\nspeed_of_sound_error = 0.5\n");
    assert!(e.contains("sensors.acoustic[0].speed_of_sound_error = 0.5: must be in [0, 0.2]"), "{e}");
    let e = err("[[sensors.acoustic]]\nrate_hz = 0.0\n");
    assert!(e.contains("sensors.acoustic[0].rate_hz = 0: must be > 0"), "{e}");
    let e = err("[[sensors.acoustic]]\n[[sensors.acoustic]]\n");
    assert!(e.contains("sensors.acoustic[1].name = \"acoustic\": duplicate sensor or device name (AcousticRanges)"), "{e}");
    let e = err("[[sensors.acoustic]]\nname = \"em\"\n");
    assert!(e.contains("sensors.acoustic[0].name = \"em\": is another sensor's id"), "{e}");
    let e = err("[[sensors.acoustic]]\nbeacon_sd_mm = 0.3\n");
    assert!(e.contains("beacon_sd_mm") && e.contains("unknown field"), "{e}");
    // Every problem at once.
    let e = Scenario::from_toml_str("[[sensors.acoustic]]\nbeacons_mm = []\nrange_noise_mm = -1.0\nmultipath_probability = 2.0\n").unwrap_err();
    assert_eq!(e.problems().len(), 3, "{e}");
    // The resolved scenario survives TOML, and defaults fill what a file does not state.
    let s = Scenario::builtin("acoustic").unwrap();
    assert_eq!(Scenario::from_toml_str(&s.to_toml_string()).unwrap(), s);
    let a = &s.sensors.acoustic[0];
    assert_eq!((a.name.as_str(), a.rate_hz, a.range_noise_mm, a.beacons_mm.len(), a.speed_of_sound_m_s), ("acoustic", 20.0, 0.5, 4, 1540.0));
    // A scenario without the sensor writes no `acoustic` key (its recordings are unchanged).
    assert!(!Scenario::builtin("or-hard").unwrap().to_toml_string().contains("acoustic"));
}

#[test]
fn the_default_beacons_surround_the_workspace() {
    // 220–270 mm from the workspace centre, spanning a tetrahedron (not coplanar), and every tip
    // position of the scenario 100–400 mm from every beacon.
    let sc = acoustic(60.0);
    let b: Vec<Vector3<f64>> = sc.sensors.acoustic[0].beacons_mm.iter().map(|p| Vector3::new(p[0], p[1], p[2])).collect();
    let volume = (b[1] - b[0]).cross(&(b[2] - b[0])).dot(&(b[3] - b[0])).abs() / 6.0;
    assert!(volume > 1e6, "{volume} mm³");
    let r = simulate(&sc, 1);
    let (mut near, mut far) = (f64::INFINITY, 0.0f64);
    for t in &r.truth {
        let tip = Vector3::new(t.tip_mm[0], t.tip_mm[1], t.tip_mm[2]);
        for p in &b {
            let d = (tip - p).norm();
            near = near.min(d);
            far = far.max(d);
        }
    }
    eprintln!("tip to beacons: {near:.0}–{far:.0} mm, tetrahedron {:.2e} mm³", volume);
    assert!(near > 100.0 && far < 400.0, "{near} {far}");
}
