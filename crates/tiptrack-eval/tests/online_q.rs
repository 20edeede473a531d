//! The motion's q found online (tiptrack-estimator motion_noise.rs) against the fixed q, on a
//! room of fast hands that none of the built-ins is (short quick moves, few pauses), seeds 301+
//! (never used while building it). What a user relies on: a tip that keeps up with a quick hand,
//! and a covariance that does not claim the precision of a slow one.

use tiptrack_eval::methods::{run, Options};
use tiptrack_eval::metrics::{summarize, Scored, Summary, WARMUP_NS};
use tiptrack_eval::MethodName;
use tiptrack_sim::{simulate, Scenario};

const QUICK: &str = r#"
name = "quick-hands"
duration_s = 30.0
[motion]
move_s = [0.25, 0.9]
pause_s = [0.0, 0.3]
pivot_deg = 30.0
[distortion]
static_rms_mm = 1.5
[sensors.optical]
random_occlusions = { per_minute = 6.0, min_s = 0.3, max_s = 2.0 }
"#;

fn pooled(sc: &Scenario, fixed_q: bool, seeds: std::ops::Range<u64>) -> Summary {
    let opts = Options { fixed_q, ..Options::default() };
    let scored: Vec<Scored> = seeds
        .map(|seed| {
            let rec = simulate(sc, seed);
            let t = run(&rec, &[MethodName::Tiptrack], &opts).unwrap();
            Scored::new(&t[0], &rec.truth, WARMUP_NS)
        })
        .collect();
    summarize(&scored)
}

#[test]
fn quick_hands_are_followed_and_the_covariance_says_so() {
    let sc = Scenario::from_toml_str(QUICK).unwrap();
    let online = pooled(&sc, false, 301..304);
    let fixed = pooled(&sc, true, 301..304);
    eprintln!(
        "quick hands, tiptrack, 3 runs: online q RMSE {:.3} mm ANEES {:.2}; fixed q RMSE {:.3} mm ANEES {:.2} (band [{:.2}, {:.2}])",
        online.rmse_mm, online.anees, fixed.rmse_mm, fixed.anees, online.anees_band.0, online.anees_band.1
    );
    assert!(online.rmse_mm < 0.8 * fixed.rmse_mm, "online q RMSE {:.3} not < 0.8 × fixed {:.3}", online.rmse_mm, fixed.rmse_mm);
    // The fixed q claims a slow hand's precision; the online q's claim is near its band.
    assert!(fixed.anees > online.anees_band.1, "fixed q ANEES {:.2} is expected above the band", fixed.anees);
    assert!(online.anees < 0.5 * fixed.anees, "online q ANEES {:.2} not < half the fixed q's {:.2}", online.anees, fixed.anees);
}

/// q is decided from the samples alone, never from which methods run: `fused` alone (a replay)
/// and `fused` beside every other method (montecarlo's one pass) give the same numbers. Failed
/// when shaft coils decided blocks only for the EM-correcting methods.
#[test]
fn a_methods_numbers_do_not_depend_on_the_methods_beside_it() {
    let mut sc = Scenario::builtin("or-hard").unwrap();
    sc.duration_s = 12.0;
    let rec = simulate(&sc, 305);
    let alone = run(&rec, &[MethodName::Fused], &Options::default()).unwrap();
    let all = [MethodName::EmRaw, MethodName::Fused, MethodName::Centralized, MethodName::Patent, MethodName::Tiptrack];
    let beside = run(&rec, &all, &Options::default()).unwrap();
    assert_eq!(alone[0].tip_mm, beside[1].tip_mm);
    assert_eq!(alone[0].cov_mm2, beside[1].cov_mm2);
}
