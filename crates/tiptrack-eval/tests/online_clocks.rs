//! Online clocks (`ClockSource::Online`): every sensor's clock found live inside the fused
//! pipeline, sample by sample in arrival order, with nothing taken from the scenario's clocks.
//! What it costs against knowing the clocks, and whether the clocks it reports are honest.

use tiptrack_core::stats::average_chi2_band;
use tiptrack_eval::metrics::Summary;
use tiptrack_eval::montecarlo::{self, Config};
use tiptrack_eval::{ClockSource, MethodName, Options, TipSensors};
use tiptrack_sim::clock::clock_of;
use tiptrack_sim::{simulate, Scenario};

const RUNS: usize = 10;

fn fused(name: &str, clocks: ClockSource) -> Summary {
    let mut cfg = Config::new(Scenario::builtin(name).unwrap(), RUNS, 1);
    cfg.workers = 2;
    cfg.methods = Some(vec![MethodName::Fused]);
    cfg.options = Options { clocks, ..Options::default() };
    montecarlo::run(&cfg, &|_, _| {}).unwrap().methods[0].summary.clone()
}

#[test]
fn or_hard_fused_with_clocks_found_live_is_near_known_clocks() {
    // 10 runs × 60 s, seeds 1–10 (EM +80 ms, 20 ppm; ultrasound −20 ms).
    let [truth, online, none] = [ClockSource::Truth, ClockSource::Online, ClockSource::Reference].map(|c| fused("or-hard", c));
    for (n, s) in [("truth", &truth), ("online", &online), ("reference", &none)] {
        eprintln!("or-hard fused, clocks {n:<9}: RMSE {:.3} mm, ANEES {:.2}", s.rmse_mm, s.anees);
    }
    // Finding the clocks live costs at most 10 % against being given them …
    assert!(online.rmse_mm <= 1.10 * truth.rmse_mm, "online {} vs truth {}", online.rmse_mm, truth.rmse_mm);
    // … and is far better than ignoring them.
    assert!(online.rmse_mm <= 0.5 * none.rmse_mm, "online {} vs reference {}", online.rmse_mm, none.rmse_mm);
    // Not less honest than with the true clocks (the model mismatch of deflection and
    // distortion dominates both: neither is modelled yet).
    assert!(online.anees <= 1.10 * truth.anees, "ANEES online {} vs truth {}", online.anees, truth.anees);
}

#[test]
fn linear_case_with_clocks_found_live_stays_optimal_and_consistent() {
    // async-linear: SensorB +35 ms, SensorC −60 ms against SensorA (the reference clock).
    let (truth, online) = (fused("async-linear", ClockSource::Truth), fused("async-linear", ClockSource::Online));
    eprintln!("async-linear fused RMSE {:.4} (truth clocks) vs {:.4} mm (online), ANEES {:.3}", truth.rmse_mm, online.rmse_mm, online.anees);
    assert!(online.rmse_mm <= 1.05 * truth.rmse_mm);
    let (lo, hi) = online.anees_band;
    assert!(online.anees >= lo && online.anees <= hi, "ANEES {} outside [{lo}, {hi}]", online.anees);
}

/// Normalised squared errors of the offset (at the estimate's epoch) and drift of every clock found.
fn clock_nees(name: &str, seeds: std::ops::RangeInclusive<u64>) -> (Vec<f64>, Vec<f64>) {
    let (mut off, mut drift) = (Vec::new(), Vec::new());
    for seed in seeds {
        let rec = simulate(&Scenario::builtin(name).unwrap(), seed);
        let sc = &rec.header.scenario.sensors;
        let found = TipSensors::from_recording(&rec, &ClockSource::Online);
        assert_eq!(found.clock_refused, 0);
        let reference = if sc.optical.enabled { clock_of(&sc.optical.clock) } else { clock_of(&sc.position[0].clock) };
        for (sensor, e) in &found.clocks_found {
            let truth = match sensor.as_str() {
                "em" => clock_of(&sc.em.clock),
                "ultrasound" => continue, // the tip is in the image too rarely to converge in 60 s
                p => clock_of(&sc.position.iter().find(|s| s.name == p).unwrap().clock),
            };
            assert!(e.converged || name == "async-linear", "{name} seed {seed}: {sensor} not converged: {e:?}");
            let t = e.clock.epoch_ns;
            let truth_ms = (truth.to_sensor(t) - reference.to_sensor(t)) as f64 * 1e-6;
            let err_ms = e.clock.offset_ns as f64 * 1e-6 - truth_ms;
            let d_err = e.clock.drift - (truth.drift - reference.drift);
            eprintln!("{name} seed {seed} {sensor}: offset error {err_ms:+.2} ± {:.2} ms, drift error {:+.1} ± {:.1} ppm", e.offset_sd_ns * 1e-6, d_err * 1e6, e.drift_sd * 1e6);
            off.push((err_ms / (e.offset_sd_ns * 1e-6)).powi(2));
            drift.push((d_err / e.drift_sd).powi(2));
        }
    }
    (off, drift)
}

#[test]
fn the_clocks_found_are_within_their_stated_uncertainty() {
    // EM on or-hard and nominal, SensorB and SensorC on async-linear, seeds 1–10 each: at the
    // end of 60 s the offset and drift errors, normalised by the σ reported, average inside
    // the 95 % χ²(1) band over the clocks.
    let mut off = Vec::new();
    let mut drift = Vec::new();
    for name in ["or-hard", "nominal", "async-linear"] {
        let (o, d) = clock_nees(name, 1..=RUNS as u64);
        off.extend(o);
        drift.extend(d);
    }
    let (lo, hi) = average_chi2_band(off.len(), 1, 0.95);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    eprintln!("{} clocks: offset NEES {:.2}, drift NEES {:.2}, band [{lo:.2}, {hi:.2}]", off.len(), mean(&off), mean(&drift));
    assert!(mean(&off) >= lo && mean(&off) <= hi, "offset NEES {} outside [{lo}, {hi}]", mean(&off));
    assert!(mean(&drift) >= lo && mean(&drift) <= hi, "drift NEES {} outside [{lo}, {hi}]", mean(&drift));
}
