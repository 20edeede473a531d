//! End to end over loopback: simulated PlusServer → serve → a client, with recording, then
//! replay of the recording, compared bit for bit.

mod common;

use std::time::Duration;

use common::{named, short_recording, temp_dir, TestClient};
use tiptrack_igtl::Content;
use tiptrack_service::{
    config_for_recording, replay_file, spawn, spawn_standin, ServeOptions, StandInOptions, TIPTRACK_NAME,
};

#[test]
fn live_run_then_bit_exact_replay() {
    let rec = short_recording(1.5, 3);
    let standin = spawn_standin(
        &rec,
        StandInOptions { listen: "127.0.0.1:0".into(), realtime: true, log: false, ..Default::default() },
    )
    .unwrap();
    let dir = temp_dir("loopback");
    let record = dir.join("live.ttrec");
    let mut config = config_for_recording(&rec, &standin.local_addr().to_string());
    config.listen = "127.0.0.1:0".into();
    config.record = Some(record.display().to_string());
    config.log = false;
    let service = spawn(config, ServeOptions { keep_outputs: true, ..Default::default() }).unwrap();
    let started = std::time::Instant::now();
    let last_arrival = Duration::from_nanos(rec.samples.last().unwrap().t_arrival_ns as u64);

    // A v2 client gets the covariance as metadata, a v1 client only in the STRING.
    let mut v2 = TestClient::connect(service.listen_addr(), true);
    let mut v1 = TestClient::connect(service.listen_addr(), false);
    let enough = |m: &[tiptrack_igtl::Message]| named(m, "TipToReference").count() >= 20;
    // Status goes out at 2 Hz; the second one comes after data has flowed.
    let got2 = v2.collect(Duration::from_secs(4), |m| enough(m) && named(m, "opticalStatus").count() >= 2);
    let got1 = v1.collect(Duration::from_secs(2), enough);
    // Let the whole recording play out (real time), then a little more.
    std::thread::sleep((last_arrival + Duration::from_millis(300)).saturating_sub(started.elapsed()));
    service.stop();
    let live = service.join().unwrap();
    standin.stop();
    let stand = standin.join().unwrap();

    let tips2: Vec<_> = named(&got2, "TipToReference").collect();
    assert!(tips2.len() >= 20, "v2 client got {} TipToReference", tips2.len());
    let cov = tips2.last().unwrap().metadata.get_str("PositionCovariance").expect("covariance metadata");
    let cov: Vec<f64> = cov.split(' ').map(|v| v.parse().unwrap()).collect();
    assert_eq!(cov.len(), 9);
    assert!(cov[0] > 0.0 && cov[0] < 1.0, "position variance {} mm²", cov[0]);
    assert!(named(&got1, "TipToReference").all(|m| m.version == 1 && m.metadata.is_empty()));
    assert!(named(&got1, "TipCovariance").count() >= 10);
    let status = named(&got2, "opticalStatus").last().expect("per-sensor status");
    let Content::String(s) = &status.content else { panic!("status is a STRING") };
    let j: serde_json::Value = serde_json::from_str(s.as_str().unwrap()).unwrap();
    assert!(j["received"].as_u64().unwrap() > 0 && j["bad_crc"] == 0, "{j}");
    // The default method (tiptrack: an em and an optical sensor) fuses at a fusion center, whose
    // refusals are reported per sensor.
    assert_eq!(j["estimator"]["center_rejected"]["too_late"], 0, "{j}");
    let service_status = named(&got2, "TipTrackStatus").last().expect("service status");
    let Content::String(s) = &service_status.content else { panic!("status is a STRING") };
    assert!(s.as_str().unwrap().contains(&format!("\"pipeline\":\"{TIPTRACK_NAME}\"")));
    // The motion's q in force, a positive figure (found online by default).
    let sj: serde_json::Value = serde_json::from_str(s.as_str().unwrap()).unwrap();
    assert!(sj["motion_q_mm2_s3"].as_f64().is_some_and(|q| q > 0.0), "{sj}");
    assert_eq!(live.pipeline, TIPTRACK_NAME);
    let src = tips2.last().unwrap().metadata.get_str("TipTrackSources").expect("sources metadata");
    assert_eq!(src, "optical,em2", "both sensors fused");
    // The tip's axis through the bend state (a flexible segment is configured): its covariance
    // across the axis, rad², as metadata beside the rotation.
    let axis = tips2.last().unwrap().metadata.get_str("TipAxisCovariance").expect("axis covariance metadata");
    let axis: Vec<f64> = axis.split(' ').map(|v| v.parse().unwrap()).collect();
    assert!(axis.len() == 9 && axis.iter().all(|v| v.is_finite()), "{axis:?}");
    assert!(axis[0] + axis[4] + axis[8] > 0.0 && axis[0] + axis[4] + axis[8] < 0.1, "axis variance {axis:?} rad²");
    // And the whole pose's 6×6 covariance (position mm², rotation vector rad²; issue 14).
    let pose = tips2.last().unwrap().metadata.get_str("TipPoseCovariance").expect("pose covariance metadata");
    let pose: Vec<f64> = pose.split(' ').map(|v| v.parse().unwrap()).collect();
    assert!(pose.len() == 36 && pose.iter().all(|v| v.is_finite()), "{pose:?}");
    assert!((0..6).all(|i| pose[7 * i] > 0.0), "a positive variance on every axis: {pose:?}");
    assert!((0..3).all(|i| pose[7 * (i + 3)] < 0.01), "rotation variance {pose:?} rad²");

    // The service saw the stand-in's messages with their status metadata.
    let optical = &live.sensors[0];
    let sent_optical = rec.samples_of("StylusToOpticalTracker").count() as u64;
    assert!(optical.counters.received >= sent_optical * 8 / 10, "{} of {sent_optical}", optical.counters.received);
    assert_eq!(optical.counters.invalid_status + optical.counters.bad_crc + optical.counters.malformed, 0);
    assert_eq!(optical.counters.last_status.as_deref(), Some("OK"));
    assert!(live.outputs.len() as u64 > live.ticks / 2, "{} outputs in {} ticks", live.outputs.len(), live.ticks);

    // Accuracy sanity against the truth (within a few mm; tests/fused_vs_interim.rs compares).
    let epoch = stand.epoch_ns.unwrap();
    let mut errs: Vec<f64> = live
        .outputs
        .iter()
        .filter_map(|o| {
            let t = o.t_ns - epoch;
            let k = rec.truth.partition_point(|x| x.t_ns < t);
            let tr = rec.truth.get(k)?;
            let p = [o.tip_to_reference[0][3], o.tip_to_reference[1][3], o.tip_to_reference[2][3]];
            Some(((p[0] - tr.tip_mm[0]).powi(2) + (p[1] - tr.tip_mm[1]).powi(2) + (p[2] - tr.tip_mm[2]).powi(2)).sqrt())
        })
        .collect();
    errs.sort_by(f64::total_cmp);
    let median = errs[errs.len() / 2];
    eprintln!("median tip error {median:.3} mm over {} outputs", errs.len());
    assert!(median < 5.0, "median tip error {median} mm");

    // Replay: same outputs, bit for bit, at the same tick times.
    let re = replay_file(&record).unwrap();
    assert!(re.clean_end && re.torn_tail.is_none());
    assert_eq!((re.recorded_pipeline.as_str(), re.pipeline.as_str()), (TIPTRACK_NAME, TIPTRACK_NAME));
    assert_eq!(re.ticks, live.ticks);
    assert_eq!(re.frames, live.frames);
    assert_eq!(re.outputs.len(), live.outputs.len());
    for (a, b) in live.outputs.iter().zip(&re.outputs) {
        assert_eq!(a.t_ns, b.t_ns);
        let bits = |o: &tiptrack_service::FusedTip| {
            o.tip_to_reference
                .iter()
                .flatten()
                .chain(o.position_cov.iter().flatten())
                .map(|v| v.to_bits())
                .collect::<Vec<_>>()
        };
        assert_eq!(bits(a), bits(b), "output at {}", a.t_ns);
    }
    assert_eq!(
        re.sensors.iter().map(|s| &s.counters).collect::<Vec<_>>(),
        live.sensors.iter().map(|s| &s.counters).collect::<Vec<_>>()
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `serve --scenario S --truth`: the stand-in's TrueTipToReference reaches the clients beside the
/// fused tip, and is not reported as a device nobody configured.
#[test]
fn the_stand_ins_truth_is_forwarded_to_clients() {
    let rec = short_recording(1.0, 4);
    let standin = spawn_standin(
        &rec,
        StandInOptions { listen: "127.0.0.1:0".into(), realtime: true, truth: true, log: false, ..Default::default() },
    )
    .unwrap();
    let mut config = config_for_recording(&rec, &standin.local_addr().to_string());
    config.listen = "127.0.0.1:0".into();
    config.log = false;
    let forward = vec![tiptrack_service::standin::TRUTH_DEVICE.to_string()];
    let service = spawn(config, ServeOptions { forward, ..Default::default() }).unwrap();
    let mut client = TestClient::connect(service.listen_addr(), true);
    let got = client.collect(Duration::from_secs(4), |m| named(m, "TrueTipToReference").count() >= 10 && named(m, "TipToReference").count() >= 10);
    service.stop();
    let _ = service.join().unwrap();
    standin.stop();
    let _ = standin.join();
    assert!(named(&got, "TrueTipToReference").count() >= 10, "truth forwarded: {}", named(&got, "TrueTipToReference").count());
    assert!(named(&got, "TipToReference").count() >= 10);
}
