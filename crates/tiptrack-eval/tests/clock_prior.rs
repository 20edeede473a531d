//! An online clock started where a temporal calibration put it (`clock_offset_ms` ±
//! `clock_offset_sd_ms` with `clock = "online"`): two trackers exported separately can be
//! 700 ms apart, beyond the default search (0 ± 100 ms, ±3σ). Started there, or searched wider
//! (0 ± 300 ms), the clock is found with an honest σ and the tip is fused; left at the default it
//! never finds the offset.

use tiptrack_core::stats::average_chi2_band;
use tiptrack_eval::methods::{Options, REPLAY_EPOCH_NS};
use tiptrack_eval::view;
use tiptrack_estimator::{ClockMode, EstimatorConfig, Estimator, Method};
use tiptrack_sim::{simulate, Recording, Scenario};

const OFFSET_MS: f64 = 700.0;
const SEEDS: std::ops::Range<u64> = 901..911;

fn room() -> Scenario {
    let mut sc = Scenario::builtin("nominal").unwrap();
    sc.sensors.em.clock.offset_ms = OFFSET_MS;
    sc
}

/// The EM clock's (offset error ms, σ ms, converged) at the end, and the tip RMSE (mm, 10 Hz
/// from 15 s on).
fn run(rec: &Recording, config: &EstimatorConfig) -> (f64, f64, bool, f64) {
    let mut est = Estimator::for_methods(config, &[Method::Tiptrack]).unwrap();
    let epoch = REPLAY_EPOCH_NS;
    let (mut next, mut se, mut n) = (15_000_000_000i64, 0.0, 0usize);
    for x in view::inputs(rec, config) {
        while next < x.t_arrival_ns {
            let tr = &rec.truth[rec.truth.partition_point(|t| t.t_ns < next).min(rec.truth.len() - 1)];
            if let Some(f) = est.output_as(epoch + next, Method::Tiptrack) {
                se += (0..3).map(|i| (f.tip_to_reference[i][3] - tr.tip_mm[i]).powi(2)).sum::<f64>();
                n += 1;
            }
            next += 100_000_000;
        }
        est.on_sample(x.sensor, epoch + x.t_sensor_ns, epoch + x.t_arrival_ns, &x.sample);
    }
    let em = config.sensors.iter().position(|s| s.name == "em2").unwrap();
    let c = est.clocks().swap_remove(em);
    let t = c.at_ns.unwrap() - epoch;
    let (truth, reference) = (view::true_clock_of(rec, "em2"), view::true_clock_of(rec, "optical"));
    let truth_ms = (truth.to_sensor(t) - reference.to_sensor(t)) as f64 * 1e-6;
    (c.offset_ms - truth_ms, c.offset_sd_ms.unwrap(), c.converged.unwrap(), (se / n.max(1) as f64).sqrt())
}

#[test]
fn an_online_clock_started_at_a_calibrated_offset_finds_it_honestly() {
    let (lo, hi) = average_chi2_band(SEEDS.count(), 1, 0.95);
    let (mut nees, mut rmse_prior, mut rmse_default) = (0.0, 0.0, 0.0);
    for seed in SEEDS {
        let rec = simulate(&room(), seed);
        let default = Options::default().config_for(&rec);
        // What `calibrate temporal` would give: 12 ms off, stated ± 15 ms.
        let mut started = default.clone();
        let em = started.sensors.iter_mut().find(|s| s.name == "em2").unwrap();
        em.clock = Some(ClockMode::Online);
        em.clock_offset_ms = Some(OFFSET_MS - 12.0);
        em.clock_offset_sd_ms = Some(15.0);
        let (e, sd, converged, rmse) = run(&rec, &started);
        let (e0, sd0, _, rmse0) = run(&rec, &default);
        // Known only roughly: 600 ± 100 ms (the default σ about another centre).
        let mut rough = default.clone();
        let em = rough.sensors.iter_mut().find(|s| s.name == "em2").unwrap();
        em.clock = Some(ClockMode::Online);
        em.clock_offset_ms = Some(OFFSET_MS - 100.0);
        let (er, sdr, converged_r, _) = run(&rec, &rough);
        eprintln!("seed {seed}: rough {er:+.2} ± {sdr:.2} ms (converged {converged_r})");
        assert!(converged_r && (er / sdr).abs() < 4.0, "seed {seed}: started 100 ms off, {er} ± {sdr} ms");
        // Not known at all, searched wider: 0 ± 300 ms (±900 ms).
        let mut wide = default.clone();
        let em = wide.sensors.iter_mut().find(|s| s.name == "em2").unwrap();
        em.clock = Some(ClockMode::Online);
        em.clock_offset_sd_ms = Some(300.0);
        let (ew, sdw, converged_w, _) = run(&rec, &wide);
        eprintln!("seed {seed}: wide {ew:+.2} ± {sdw:.2} ms (converged {converged_w})");
        assert!(converged_w && (ew / sdw).abs() < 4.0, "seed {seed}: searched over ±900 ms, {ew} ± {sdw} ms");
        eprintln!("seed {seed}: started {e:+.2} ± {sd:.2} ms (converged {converged}), tip {rmse:.3} mm; default {e0:+.1} ± {sd0:.1} ms, tip {rmse0:.3} mm");
        assert!(converged && (e / sd).abs() < 4.0, "seed {seed}: {e} ± {sd} ms");
        assert!(e0.abs() > 100.0, "seed {seed}: the default search found {e0} ms off a 700 ms offset");
        nees += (e / sd).powi(2) / SEEDS.count() as f64;
        rmse_prior += rmse / SEEDS.count() as f64;
        rmse_default += rmse0 / SEEDS.count() as f64;
    }
    eprintln!("offset NEES {nees:.2} in [{lo:.2}, {hi:.2}]; tip RMSE {rmse_prior:.3} mm started, {rmse_default:.3} mm default");
    assert!(nees <= hi, "offset NEES {nees} above {hi}");
    assert!(rmse_prior < 0.7 * rmse_default, "tip {rmse_prior} mm started vs {rmse_default} mm default");
}
