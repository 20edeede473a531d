//! A tiptrack recording replayed offline through the service engine as PlusServer would have sent
//! it (`tiptrack serve --replay rec.jsonl`): outputs on the configured grid, deterministic, and
//! the fused tip where the truth is.

mod common;

use common::short_recording;
use tiptrack_service::{config_for_recording, replay_recording, REPLAY_EPOCH_NS};

#[test]
fn a_simulator_recording_replays_through_the_default_method() {
    let rec = short_recording(5.0, 3);
    let config = config_for_recording(&rec, "unused:0");
    let a = replay_recording(&rec, config.clone(), None).unwrap();
    let b = replay_recording(&rec, config.clone(), None).unwrap();
    assert_eq!(a.outputs, b.outputs, "deterministic");
    // An em and an optical sensor: tiptrack by default.
    assert_eq!(a.pipeline, tiptrack_service::TIPTRACK_NAME);
    // Ticks at 60 Hz over the 5 s: every one after the first samples gives an output.
    assert!((295..=301).contains(&a.ticks), "{} ticks", a.ticks);
    assert!(a.outputs.len() as u64 + 5 >= a.ticks, "{} outputs of {} ticks", a.outputs.len(), a.ticks);
    let mut err: Vec<f64> = a
        .outputs
        .iter()
        .filter_map(|o| {
            let t = o.t_ns - REPLAY_EPOCH_NS;
            // Where the rigid model holds: marker seen, tip straight (through a deflection every
            // method is off by the unmodelled bend).
            let ev = &rec.header.events;
            if ev.occlusions_ns.iter().any(|o| t >= o[0] && t < o[1] + 500_000_000) || ev.deflections.iter().any(|d| t >= d.start_ns && t <= d.end_ns) {
                return None;
            }
            let k = rec.truth.partition_point(|x| x.t_ns < t);
            let x = rec.truth.get(k)?;
            Some((0..3).map(|i| (o.tip_to_reference[i][3] - x.tip_mm[i]).powi(2)).sum::<f64>().sqrt())
        })
        .collect();
    err.sort_by(f64::total_cmp);
    let median = err[err.len() / 2];
    eprintln!("median tip error {median:.3} mm over {} outputs", err.len());
    // A sanity check that the tip is where the truth is (accuracy is measured in
    // docs/results.md): 1.06 mm on the realistic room with measured calibrations and datasheet
    // noise figures (0.54–0.57 mm on the old room with the simulator's own figures).
    assert!(median < 2.0, "median {median} mm");
    assert!(a.sensors.iter().all(|s| s.counters.valid > 0), "{:?}", a.sensors.iter().map(|s| (&s.sensor, s.counters.valid)).collect::<Vec<_>>());
    // The motion's q in force is reported (in the summary JSON too), within the online grid
    // around the configured process_noise: q₀/√10 … q₀·10^2.5.
    let (q, q0) = (a.motion_q_mm2_s3.expect("the estimator reports its q"), config.process_noise);
    assert!(q >= q0 / 10f64.sqrt() * 0.999 && q <= q0 * 10f64.powf(2.5) * 1.001, "q {q} for q0 {q0}");
    assert!(a.summary_json().contains("\"motion_q_mm2_s3\""), "{}", a.summary_json());
}

#[test]
fn no_configured_sensor_is_a_config_error_naming_the_devices() {
    let rec = short_recording(1.0, 1);
    let mut config = config_for_recording(&rec, "unused:0");
    config.sensors.clear();
    let e = replay_recording(&rec, config, None).unwrap_err().to_string();
    assert!(e.contains("sensors") && e.contains("StylusToOpticalTracker"), "{e}");
}
