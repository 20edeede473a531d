//! Issue 12: the bend's process noise enters the tip's motion model weighted by the bending mode's
//! probability (deflection.rs `tip_process_noise`, em_correction.rs `decide_bend`), not at all
//! times. Carried always, `tiptrack` stated about twice the variance of its error on a tool whose
//! tip seldom bends (nominal ANEES 1.2 against a band from 1.7: docs/results.md, session 19).
//! Seeds 901+ were never used while building.

use tiptrack_eval::metrics::{summarize, Scored, WARMUP_NS};
use tiptrack_eval::methods::{run, Options};
use tiptrack_eval::MethodName;
use tiptrack_sim::{simulate, Scenario};

#[test]
fn where_the_tip_seldom_bends_the_stated_covariance_is_the_error_s() {
    let mut sc = Scenario::builtin("nominal").unwrap();
    sc.duration_s = 30.0;
    let scored: Vec<Scored> = (0..4)
        .map(|k| {
            let rec = simulate(&sc, 901 + k);
            let t = run(&rec, &[MethodName::Tiptrack], &Options::default()).unwrap().remove(0);
            Scored::new(&t, &rec.truth, WARMUP_NS)
        })
        .collect();
    let s = summarize(&scored);
    println!("tiptrack RMSE {:.3} ANEES {:.2} band [{:.2}, {:.2}]", s.rmse_mm, s.anees, s.anees_band.0, s.anees_band.1);
    // Measured: RMSE 0.737 mm, ANEES 1.42 in [1.10, 5.83]; with the bend's noise at all times
    // RMSE 0.711, ANEES 1.00 (under the band: this test failed).
    assert!(s.anees > s.anees_band.0 && s.anees < s.anees_band.1, "ANEES {:.2} not in [{:.2}, {:.2}]", s.anees, s.anees_band.0, s.anees_band.1);
    assert!(s.rmse_mm < 1.0, "RMSE {:.3} mm", s.rmse_mm);
}
