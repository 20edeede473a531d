//! The tiptrack EM correction over a recording with a given configuration (a diagnostic):
//! `cargo run --release -p tiptrack-eval --example map_trace -- REC.jsonl CONFIG.json > trace.csv`
//! Every 50 ms: t (s, recording), the correction at the tip (mm) and its σ per axis, map size,
//! inflations, resets, frames.

use std::io::BufReader;

use tiptrack_eval::methods::REPLAY_EPOCH_NS;
use tiptrack_eval::view;
use tiptrack_estimator::{Estimator, EstimatorConfig, Method};
use tiptrack_sim::Recording;

fn main() {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let rec = Recording::read_jsonl(BufReader::new(std::fs::File::open(&a[0]).unwrap())).unwrap();
    let mut config = EstimatorConfig::from_json(&std::fs::read_to_string(&a[1]).unwrap()).unwrap();
    config.method = Method::Tiptrack;
    let mut est = Estimator::for_methods(&config, &[Method::Tiptrack]).unwrap();
    let inputs = view::inputs(&rec, &config);
    let period = 50_000_000;
    let epoch = REPLAY_EPOCH_NS;
    let mut next = (epoch + inputs[0].t_arrival_ns).div_euclid(period) * period + period;
    println!("t,bx,by,bz,sx,sy,sz,points,inflations,resets,frames,ox,oy,oz");
    for x in &inputs {
        let arrival = epoch + x.t_arrival_ns;
        while next < arrival {
            if let Some(c) = est.em_corrections().into_iter().find(|c| c.method == "tiptrack") {
                if let (Some(b), Some(cv)) = (c.tip_bias_mm, c.tip_bias_cov) {
                    println!(
                        "{:.3},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{},{},{},{},{:.4},{:.4},{:.4}",
                        (next - epoch) as f64 * 1e-9,
                        b[0], b[1], b[2],
                        cv[0][0].sqrt(), cv[1][1].sqrt(), cv[2][2].sqrt(),
                        c.map_points, c.inflations, c.resets, c.frames,
                        c.bias_mm.map_or(f64::NAN, |b| b[0]), c.bias_mm.map_or(f64::NAN, |b| b[1]), c.bias_mm.map_or(f64::NAN, |b| b[2])
                    );
                }
            }
            next += period;
        }
        est.on_sample(x.sensor, epoch + x.t_sensor_ns, arrival, &x.sample);
    }
}
