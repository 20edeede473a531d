//! Bad input gets a specific error that names what is wrong.

use tiptrack_eval::{methods, EvalError, MethodName, Options, TipTrack};
use tiptrack_sim::{simulate, Scenario};

fn short(name: &str) -> tiptrack_sim::Recording {
    let mut s = Scenario::builtin(name).unwrap();
    s.duration_s = 2.0;
    simulate(&s, 1)
}

#[test]
fn unknown_method_names_itself_and_the_known_ones() {
    let e = MethodName::parse("kalman").unwrap_err();
    assert!(matches!(&e, tiptrack_estimator::EstimatorError::Config { field, .. } if field == "method"));
    let msg = e.to_string();
    assert!(msg.contains("kalman") && msg.contains("fused_ci") && msg.contains("em_raw"), "{msg}");
    for m in MethodName::ALL {
        assert_eq!(MethodName::parse(m.name()).unwrap(), m);
    }
}

#[test]
fn missing_devices_and_frames_are_named() {
    let rec = short("async-linear");
    let e = methods::run(&rec, &[MethodName::EmRaw], &Options::default()).unwrap_err();
    assert!(matches!(&e, EvalError::MissingDevice { method, device, .. } if method == "em_raw" && device == "EM2ToEmTracker"), "{e}");
    assert!(e.to_string().contains("SensorAToReference"), "the message lists what there is: {e}");
    let e = methods::run(&rec, &[MethodName::OpticalRigid], &Options::default()).unwrap_err();
    assert!(matches!(&e, EvalError::MissingDevice { device, .. } if device == "StylusToOpticalTracker"), "{e}");

    let mut rec = short("nominal");
    rec.header.frames.remove("TipToStylus");
    let e = methods::run(&rec, &[MethodName::OpticalRigid], &Options::default()).unwrap_err();
    assert!(matches!(&e, EvalError::MissingFrame { frame, .. } if frame == "TipToStylus"), "{e}");
    // The other methods still run on what is there (EM2).
    assert!(!methods::run(&rec, &[MethodName::Fused, MethodName::EmRaw], &Options::default()).unwrap()[0].is_empty());

    rec.header.devices.retain(|d| d.sensor == "force");
    let e = methods::run(&rec, &[MethodName::Centralized], &Options::default()).unwrap_err();
    assert!(matches!(&e, EvalError::NoTipSensor { .. }), "{e}");
}

#[test]
fn bad_options_are_refused() {
    let rec = short("async-linear");
    let o = Options { rate_hz: 0.0, ..Options::default() };
    assert!(matches!(methods::run(&rec, &[MethodName::Fused], &o), Err(EvalError::BadOption { name: "rate_hz", .. })));
    let o = Options { q_mm2_s3: Some(f64::NAN), ..Options::default() };
    assert!(matches!(methods::run(&rec, &[MethodName::Fused], &o), Err(EvalError::BadOption { name: "q_mm2_s3", .. })));
}

#[test]
fn fused_track_file_round_trips_exactly_and_bad_files_name_the_line() {
    let rec = short("nominal");
    let t = &methods::run(&rec, &[MethodName::Fused], &Options::default()).unwrap()[0];
    let mut buf = Vec::new();
    t.write_jsonl(&mut buf).unwrap();
    assert_eq!(&TipTrack::read_jsonl(&buf[..]).unwrap(), t);

    let e = TipTrack::read_jsonl(&b"{\"format\": \"tiptrack-recording\"}\n"[..]).unwrap_err();
    assert!(matches!(e, EvalError::TrackFile { line: 1, .. }), "{e}");
    let mut broken = buf.clone();
    broken.extend_from_slice(b"{\"t_ns\": 1}\n");
    let lines = buf.iter().filter(|&&b| b == b'\n').count();
    let e = TipTrack::read_jsonl(&broken[..]).unwrap_err();
    assert!(matches!(e, EvalError::TrackFile { line, .. } if line == lines + 1), "{e}");
}
