//! Inside `tiptrack` over a window of one run (a diagnostic; reads the truth to score, as every
//! evaluation does; the estimator never sees it):
//! `cargo run --release -p tiptrack-eval --example inspect -- SCENARIO SEED FROM_S TO_S [truth]`
//! Every 0.1 s: tiptrack's and fused's error, tiptrack's σ, the sources, the EM correction's tip
//! bias against the true distortion at EM2, and the bend state against the true bend.

use tiptrack_eval::methods::{ClockSource, Options, REPLAY_EPOCH_NS};
use tiptrack_eval::view;
use tiptrack_estimator::{Estimator, Method};
use tiptrack_sim::{simulate, Scenario};

fn main() {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let name = a.first().map_or("or-hard", String::as_str);
    let seed: u64 = a.get(1).and_then(|x| x.parse().ok()).unwrap_or(1);
    let from: f64 = a.get(2).and_then(|x| x.parse().ok()).unwrap_or(0.0);
    let to: f64 = a.get(3).and_then(|x| x.parse().ok()).unwrap_or(60.0);
    let clocks = if a.get(4).map(String::as_str) == Some("truth") { ClockSource::Truth } else { ClockSource::Online };
    let sc = if name.ends_with(".toml") { Scenario::from_toml_str(&std::fs::read_to_string(name).unwrap()).unwrap() } else { Scenario::builtin(name).unwrap() };
    let rec = simulate(&sc, seed);
    // ORACLE=1: the recording with the true distortion taken out of the EM (view::oracle).
    let rec = if std::env::var("ORACLE").is_ok() { view::oracle(&rec) } else { rec };
    let opts = Options { clocks, ..Options::default() };
    let mut config = opts.config_for(&rec);
    if std::env::var("NOFLEX").is_ok() {
        config.sensors.iter_mut().for_each(|s| s.flexible = None);
    }
    config.method = Method::Tiptrack;
    let mut est = Estimator::for_methods(&config, &[Method::Tiptrack, Method::Fused]).unwrap();
    let names: Vec<String> = config.sensors.iter().map(|s| s.name.clone()).collect();
    let inputs = view::inputs(&rec, &config);
    // PERIOD_MS=…: every that many ms instead of 100.
    let period = std::env::var("PERIOD_MS").ok().and_then(|v| v.parse::<i64>().ok()).map_or(100_000_000, |ms| ms * 1_000_000);
    let epoch = REPLAY_EPOCH_NS;
    let mut next = (epoch + inputs[0].t_arrival_ns).div_euclid(period) * period + period;
    for x in &inputs {
        let arrival = epoch + x.t_arrival_ns;
        while next < arrival {
            let ts = (next - epoch) as f64 * 1e-9;
            // CLOCKS=MS: every MS ms (a multiple of 100) the online clocks instead (offset, σ,
            // drift, what the samples did).
            // NOISE=MS: every MS ms the sensors' white noise found online.
            if let Some(ms) = std::env::var("NOISE").ok().and_then(|v| v.parse::<i64>().ok()) {
                if ts >= from && ts <= to && (next - epoch) % (ms.max(100) * 1_000_000) < period {
                    for s in est.status().iter().filter(|s| s.noise.is_some()) {
                        let n = s.noise.unwrap();
                        println!("{ts:6.1} noise {}: {:.3} mm, {:.3}°, measured {}", s.sensor, n.noise_mm, n.orientation_noise_deg, n.measured);
                    }
                }
            } else if let Some(ms) = std::env::var("CLOCKS").ok().and_then(|v| v.parse::<i64>().ok()) {
                if ts >= from && ts <= to && (next - epoch) % (ms.max(100) * 1_000_000) < period {
                    for (n, c) in names.iter().zip(est.clocks()).filter(|(_, c)| c.source == "online") {
                        println!(
                            "{ts:6.1} clock {n}: {:+.2} ± {:.2} ms, drift {:+.0} ± {:.0} ppm, motion {:.1} s, {:?}",
                            c.offset_ms,
                            c.offset_sd_ms.unwrap_or(f64::NAN),
                            c.drift_ppm.unwrap_or(f64::NAN),
                            c.drift_sd_ppm.unwrap_or(f64::NAN),
                            c.motion_s.unwrap_or(0.0),
                            c.samples
                        );
                    }
                }
            } else if ts >= from && ts <= to {
                let j = rec.truth.partition_point(|t| t.t_ns < next - epoch).min(rec.truth.len() - 1);
                let tr = &rec.truth[j];
                let err = |f: &tiptrack_estimator::FusedTip| {
                    let p = &f.tip_to_reference;
                    [p[0][3] - tr.tip_mm[0], p[1][3] - tr.tip_mm[1], p[2][3] - tr.tip_mm[2]]
                };
                let t = est.output_as(next, Method::Tiptrack);
                let f = est.output_as(next, Method::Fused);
                let n = |v: [f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                let c = est.em_corrections().into_iter().find(|c| c.method == "tiptrack");
                let gates = c.as_ref().map(|c| (c.tip_gate.jump, c.tip_gate.nis, c.coil_gate.jump, c.coil_gate.nis));
                let (tb, defl, tbc) = c.map_or((None, None, None), |c| (c.tip_bias_mm, c.deflection, c.tip_bias_cov));
                let d2 = tr.em_distortion_mm.map(|d| d[2]);
                let src: Vec<&str> = t.as_ref().map_or(vec![], |t| t.sources.iter().map(|&i| names[i].as_str()).collect());
                println!(
                    "{ts:6.1} tt {:6.2} sd {:5.2} mapsd {:5.2} fused {:6.2} src {:?} tipbias {:?} trueEM2 {:?} bend {:.1}/{:.1}±{:.1} pb {:.2} (true {:.1}) occl {} gates(tip jump,nis; coil jump,nis) {:?} q {:.0}",
                    t.as_ref().map_or(f64::NAN, |t| n(err(t))),
                    t.as_ref().map_or(f64::NAN, |t| (t.position_cov[0][0] + t.position_cov[1][1] + t.position_cov[2][2]).sqrt()),
                    tbc.map_or(f64::NAN, |c| (c[0][0] + c[1][1] + c[2][2]).sqrt()),
                    f.as_ref().map_or(f64::NAN, |f| n(err(f))),
                    src,
                    tb.map(|b| b.map(|v| (v * 10.0).round() / 10.0)),
                    d2.map(|b| b.map(|v| (v * 10.0).round() / 10.0)),
                    defl.as_ref().map_or(f64::NAN, |d| d.theta_deg),
                    defl.as_ref().map_or(f64::NAN, |d| d.phi_deg),
                    defl.as_ref().map_or(f64::NAN, |d| d.theta_sd_deg),
                    defl.as_ref().map_or(f64::NAN, |d| d.p_bending),
                    tr.deflection_deg.unwrap_or(0.0),
                    tr.optical_occluded.unwrap_or(false),
                    gates,
                    est.motion_q_mm2_s3(),
                );
            }
            next += period;
        }
        est.on_sample(x.sensor, epoch + x.t_sensor_ns, arrival, &x.sample);
    }
    for (n, c) in names.iter().zip(est.clocks()) {
        println!("clock {n}: {c:?}");
    }
    let truth_clocks = &rec.header.events;
    let _ = truth_clocks;
}

