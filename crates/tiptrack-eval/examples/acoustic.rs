//! Inside the acoustic tracker over a window of one run (a diagnostic; reads the truth to score):
//! `cargo run --release -p tiptrack-eval --example acoustic -- SCENARIO SEED FROM_S TO_S`
//! Every 0.1 s: `acoustic_only`'s error and σ, the scale found against the true one, the counts.

use tiptrack_eval::methods::Options;
use tiptrack_eval::{metrics, view};
use tiptrack_estimator::{Estimator, Method};
use tiptrack_sim::{simulate, Scenario};

fn main() {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let name = a.first().map_or("acoustic", String::as_str);
    let seed: u64 = a.get(1).and_then(|x| x.parse().ok()).unwrap_or(1);
    let from: f64 = a.get(2).and_then(|x| x.parse().ok()).unwrap_or(0.0);
    let to: f64 = a.get(3).and_then(|x| x.parse().ok()).unwrap_or(60.0);
    let sc = if name.ends_with(".toml") { Scenario::from_toml_str(&std::fs::read_to_string(name).unwrap()).unwrap() } else { Scenario::builtin(name).unwrap() };
    let rec = simulate(&sc, seed);
    let mut config = Options::default().config_for(&rec);
    config.method = Method::AcousticOnly;
    let i = config.sensors.iter().position(|s| s.kind == tiptrack_estimator::SensorKind::Acoustic).expect("an acoustic sensor");
    let truth_scale = rec.header.events.acoustic.values().next().map_or(f64::NAN, |t| t.range_scale);
    let mut est = Estimator::new(&config).unwrap();
    let inputs = view::inputs(&rec, &config);
    let period = 100_000_000;
    let mut next = (from * 1e9) as i64;
    let mut k = 0;
    while next <= (to * 1e9) as i64 {
        while k < inputs.len() && inputs[k].t_arrival_ns <= next {
            let x = &inputs[k];
            est.on_sample(x.sensor, x.t_sensor_ns, x.t_arrival_ns, &x.sample);
            k += 1;
        }
        let s = est.status()[i].acoustic.unwrap();
        let (err, sd) = match (est.output(next), metrics::truth_at(&rec.truth, next)) {
            (Some(o), Some(p)) => {
                let e = nalgebra::Vector3::new(o.tip_to_reference[0][3], o.tip_to_reference[1][3], o.tip_to_reference[2][3]) - p;
                (e.norm(), (o.position_cov[0][0] + o.position_cov[1][1] + o.position_cov[2][2]).sqrt())
            }
            _ => (f64::NAN, f64::NAN),
        };
        println!(
            "{:6.1} s  err {err:7.2}  σ {sd:6.2}  k {:.4} ± {:.4} (true {truth_scale:.4})  outliers {} missing {} restarts {} under {}",
            next as f64 * 1e-9,
            s.scale.unwrap_or(f64::NAN),
            s.scale_sd.unwrap_or(f64::NAN),
            s.outliers,
            s.missing,
            s.restarts,
            s.underdetermined
        );
        next += period;
    }
}
