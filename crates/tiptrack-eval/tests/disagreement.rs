//! Issue 19: the disagreement alarm. A registration off by 20 mm raises it within 1 s on
//! `nominal`; with the registration as measured it stays quiet (seeds 301+, not looked at while
//! building; 50 runs of 201+: no false alarm, largest χ² 11.3 against 30.7, docs/serve.md).

use tiptrack_eval::alarms::bump_trial;
use tiptrack_sim::{simulate, Scenario};

#[test]
fn a_field_generator_bumped_20_mm_raises_the_alarm_within_a_second_and_none_before() {
    let sc = Scenario::builtin("nominal").unwrap();
    for seed in 301..306 {
        let t = bump_trial(&simulate(&sc, seed), 20.0, 30.0);
        assert_eq!(t.before_bump, 0, "seed {seed}: a false alarm with the registration right: {t:?}");
        let after = t.after_bump_s.unwrap_or(f64::INFINITY);
        assert!(after <= 1.0, "seed {seed}: raised {after} s after the bump: {t:?}");
    }
}
