//! One estimator: a simulated session through the evaluation (`tiptrack replay --config`: the
//! recording's samples straight into the estimator) and through the service (`tiptrack serve
//! --replay --config`: every sample encoded as PlusServer sends it, decoded by the engine) gives
//! the same tip at the same output times, bit for bit, for every method.

use tiptrack_eval::{methods, ClockSource, MethodName, Options};
use tiptrack_service::{by_name, config_for_recording, replay_recording, Engine, REPLAY_EPOCH_NS};
use tiptrack_sim::{simulate, Scenario};

fn same_through_both(name: &str, seed: u64, duration_s: f64, method: MethodName) {
    let mut sc = Scenario::builtin(name).unwrap();
    sc.duration_s = duration_s;
    let rec = simulate(&sc, seed);
    let mut config = config_for_recording(&rec, "unused:0");
    config.method = Some(method);
    let live = replay_recording(&rec, config.clone(), None).unwrap();
    let opts = Options { rate_hz: config.rate_hz, q_mm2_s3: None, fixed_q: false, datasheet_noise: false, clocks: ClockSource::Online, config: Some(config.estimator()), matched: false, rigid: false };
    let offline = &methods::run(&rec, &[method], &opts).unwrap()[0];
    assert!(live.outputs.len() > 100, "{name}: {} outputs", live.outputs.len());
    assert_eq!(live.outputs.len(), offline.len(), "{name} {}: as many outputs", method.name());
    for (k, o) in live.outputs.iter().enumerate() {
        assert_eq!(o.t_ns - REPLAY_EPOCH_NS, offline.t_ns[k], "{name}: output time {k}");
        let tip = [o.tip_to_reference[0][3], o.tip_to_reference[1][3], o.tip_to_reference[2][3]];
        assert_eq!(tip, offline.tip_mm[k], "{name} {}: tip at output {k}", method.name());
        assert_eq!(o.position_cov, offline.cov_mm2[k], "{name} {}: covariance at output {k}", method.name());
    }
}

#[test]
fn replay_and_serve_replay_give_the_same_tip_bit_for_bit() {
    // The case (nominal, seed 5), and or-hard (online EM clock via EM0, ultrasound
    // through the tracked probe), for the default method and the centralized one.
    same_through_both("nominal", 5, 8.0, MethodName::Fused);
    same_through_both("or-hard", 2, 8.0, MethodName::Fused);
    same_through_both("or-hard", 2, 6.0, MethodName::Centralized);
    same_through_both("nominal", 5, 4.0, MethodName::EmRaw);
    // The shaft coils routed by the engine as by the evaluation (EM1 and EM0, which is also the clock_via).
    same_through_both("or-hard", 2, 8.0, MethodName::Tiptrack);
    same_through_both("nominal", 5, 4.0, MethodName::Patent);
    // Acoustic ranges as SENSOR messages (mm, NaN for a beacon that did not answer).
    same_through_both("acoustic", 3, 6.0, MethodName::AcousticOnly);
    same_through_both("acoustic", 3, 6.0, MethodName::Centralized);
    same_through_both("acoustic", 3, 6.0, MethodName::Tiptrack);
}

#[test]
fn every_method_is_a_configuration_of_the_service() {
    // A room with every kind a method needs (optical, EM with shaft coils, acoustic ranges).
    let mut sc = Scenario::builtin("acoustic").unwrap();
    sc.duration_s = 2.0;
    let rec = simulate(&sc, 1);
    let config = config_for_recording(&rec, "unused:0");
    for m in tiptrack_estimator::Method::ALL {
        let p = by_name(m.name(), &config).unwrap();
        assert_eq!(Engine::new(config.clone(), p).pipeline_name(), m.name());
    }
    let e = by_name("kalman", &config).err().unwrap().to_string();
    assert!(e.contains("method") && e.contains("fused_ci"), "{e}");
}
