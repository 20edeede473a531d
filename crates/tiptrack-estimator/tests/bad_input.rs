//! Bad input through the one estimator: each kind gets a counted rejection for its sensor, and
//! everything else keeps working (the other sensor's outputs, later good samples).

use tiptrack_estimator::{Estimator, EstimatorConfig, Sample, SensorConfig, SensorKind};

const MS: i64 = 1_000_000;

fn at(x: f64) -> Sample {
    // z = −200 mm: inside an Aurora field generator's volume (method tiptrack gates the EM by it).
    Sample::Pose { matrix: [[1.0, 0.0, 0.0, x], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, -200.0], [0.0, 0.0, 0.0, 1.0]] }
}

fn two_sensors() -> Estimator {
    let a = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
    let mut b = SensorConfig::new("em2", "EM2ToEmTracker", SensorKind::Em);
    b.clock_offset_ms = Some(0.0); // these tests are about refusals, not clocks
    Estimator::new(&EstimatorConfig::with_sensors(vec![a, b])).unwrap()
}

/// Both sensors at x (mm) every 20 ms from `from` for `n` steps, arriving 5 ms later.
fn feed(e: &mut Estimator, from: i64, n: i64, x: f64) -> i64 {
    let mut t = from;
    for _ in 0..n {
        e.on_sample(0, t, t + 5 * MS, &at(x));
        e.on_sample(1, t, t + 5 * MS, &at(x));
        t += 20 * MS;
    }
    t
}

fn tip_x(e: &mut Estimator, t: i64) -> f64 {
    e.output(t).expect("an output").tip_to_reference[0][3]
}

#[test]
fn each_kind_of_bad_input_is_counted_and_the_rest_keeps_working() {
    let mut e = two_sensors();
    let t = feed(&mut e, 1_000 * MS, 20, 10.0);
    let before = e.status();

    // NaN: refused by the local tracker, counted.
    let mut m = at(10.0);
    if let Sample::Pose { matrix } = &mut m {
        matrix[1][3] = f64::NAN;
    }
    e.on_sample(1, t, t + 5 * MS, &m);
    // Time going backwards, and a duplicate timestamp.
    e.on_sample(0, t - 100 * MS, t + 5 * MS, &at(10.0));
    e.on_sample(0, t - 20 * MS, t + 5 * MS, &at(10.0));
    let s = e.status();
    assert_eq!(s[1].rejected, before[1].rejected + 1, "NaN counted for em2: {:?}", s[1]);
    assert_eq!(s[0].rejected, before[0].rejected + 1, "backwards counted for optical: {:?}", s[0]);
    assert_eq!(s[0].duplicates, before[0].duplicates + 1, "duplicate counted: {:?}", s[0]);
    // From the future (stamped a second after its arrival: a wrong clock offset).
    e.on_sample(1, t + 1_000 * MS, t + 5 * MS, &at(10.0));
    let s = e.status();
    assert_eq!(s[1].center_rejected.unwrap().from_the_future, 1, "{:?}", s[1]);
    // The estimate is untouched by all of that.
    assert!((tip_x(&mut e, t) - 10.0).abs() < 0.05);

    // A 20 mm jump of one sensor (a cable pulled): gated, counted, not averaged in ...
    let mut t = t + 20 * MS;
    for _ in 0..2 {
        e.on_sample(0, t, t + 5 * MS, &at(10.0));
        e.on_sample(1, t, t + 5 * MS, &at(30.0));
        t += 20 * MS;
    }
    assert!((tip_x(&mut e, t) - 10.0).abs() < 0.1, "the jump is not absorbed: {}", tip_x(&mut e, t));
    let gated = e.status()[1].rejected;
    assert!(gated >= s[1].rejected + 2, "the jumped samples are refused and counted ({gated})");

    // A sensor that vanishes: after its stale timeout the output rests on the other one alone;
    // when it returns it is used again.
    let t_gone = t;
    for k in 0..30 {
        e.on_sample(0, t_gone + k * 20 * MS, t_gone + k * 20 * MS + 5 * MS, &at(10.0));
    }
    let t = t_gone + 30 * 20 * MS;
    assert_eq!(e.output(t).unwrap().sources, vec![0], "em2 stale after 200 ms");
    let t = feed(&mut e, t, 10, 10.0);
    let out = e.output(t).unwrap();
    assert_eq!(out.sources, vec![0, 1], "em2 back: {:?} {:?}", e.status()[1], e.em_corrections());
    assert!((out.tip_to_reference[0][3] - 10.0).abs() < 0.1);
}

#[test]
fn a_sensor_that_jumped_for_good_is_gated_then_reinitialised_and_the_reasons_are_counted() {
    let mut e = two_sensors();
    let mut t = feed(&mut e, 1_000 * MS, 20, 10.0);
    let before = e.status()[1].clone();
    assert_eq!(before.tracker.gated + before.tracker.reinitialised, 0, "{:?}", before.tracker);
    // em2 re-seated 20 mm away and staying there: the first samples of the run are gated, the
    // one that completes `gate_reinit_after` (3) restarts its tracker there, the rest are used.
    for _ in 0..8 {
        e.on_sample(0, t, t + 5 * MS, &at(10.0));
        e.on_sample(1, t, t + 5 * MS, &at(30.0));
        t += 20 * MS;
    }
    let s = e.status()[1].clone();
    assert_eq!(s.tracker.gated, 2, "{:?}", s.tracker);
    assert_eq!(s.tracker.reinitialised, 1, "{:?}", s.tracker);
    assert_eq!(s.rejected, before.rejected + 2, "the gated ones are refusals, the restart is not: {s:?}");
    assert!(s.updates > before.updates, "em2 is used again after its restart: {s:?}");
    // NaN and time going backwards are told apart.
    let mut m = at(30.0);
    if let Sample::Pose { matrix } = &mut m {
        matrix[0][3] = f64::NAN;
    }
    e.on_sample(1, t, t + 5 * MS, &m);
    e.on_sample(1, t - 200 * MS, t + 6 * MS, &at(30.0));
    let s = e.status()[1].clone();
    assert_eq!((s.tracker.non_finite, s.tracker.time_went_backwards), (1, 1), "{:?}", s.tracker);
    assert_eq!(e.status()[0].tracker, Default::default(), "the optical refused nothing");
}

#[test]
fn a_track_too_late_for_the_center_is_a_counted_gap_with_an_explicit_fallback() {
    let mut e = two_sensors();
    let mut t = feed(&mut e, 1_000 * MS, 20, 10.0);
    let s0 = e.status()[1].center_sequence.expect("tiptrack fuses tracks");
    assert!(s0.exact && s0.gaps == 0 && s0.fallbacks == 0, "{s0:?}");
    // em2's sample of time t arrives 1.5 s late (a stalled cable), after optical samples to then.
    let late = t;
    for _ in 0..75 {
        e.on_sample(0, t, t + 5 * MS, &at(10.0));
        t += 20 * MS;
    }
    e.on_sample(1, late, late + 1_500 * MS, &at(10.0));
    let t = feed(&mut e, t, 20, 10.0);
    let s = e.status()[1].clone();
    let q = s.center_sequence.unwrap();
    assert_eq!(s.center_rejected.unwrap().too_late, 1, "{s:?}");
    assert_eq!(q.gaps, 1, "the refused track is a gap in em2's chain: {q:?}");
    // After 1.5 s without em2 its next track starts afresh: exact again (no fallback needed).
    assert!(q.exact, "{q:?}");
    assert!((tip_x(&mut e, t) - 10.0).abs() < 0.1);
}

#[test]
fn a_non_positive_definite_or_contradictory_configuration_is_refused_naming_the_key() {
    let mut a = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
    a.noise_mm = Some(0.0);
    let e = Estimator::new(&EstimatorConfig::with_sensors(vec![a])).err().unwrap().to_string();
    assert!(e.contains("sensors[0].noise_mm"), "{e}");
    let mut c = EstimatorConfig::with_sensors(vec![SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical)]);
    c.method = tiptrack_estimator::Method::EmRaw;
    let e = Estimator::new(&c).err().unwrap().to_string();
    assert!(e.contains("method") && e.contains("em_raw needs an em sensor"), "{e}");
    c.method = tiptrack_estimator::Method::Fused;
    c.process_noise = -1.0;
    assert!(Estimator::new(&c).err().unwrap().to_string().contains("process_noise"));
}

#[test]
fn ultrasound_clutter_far_from_every_live_track_is_counted_not_fused() {
    // An optical stylus at x = 10 mm, and a tracked probe (image = probe, at the tip's depth) whose
    // detections are the tip's position in the image.
    let a = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
    let mut us = SensorConfig::new("us", "TipInImage", SensorKind::Us);
    us.probe_device = Some("ProbeToTracker".into());
    us.image_to_probe = Some(tiptrack_estimator::IDENTITY);
    us.clock_offset_ms = Some(0.0);
    let mut e = Estimator::new(&EstimatorConfig::with_sensors(vec![a, us])).unwrap();
    let mut probe = tiptrack_estimator::IDENTITY;
    probe[2][3] = -200.0; // the image plane through the tip
    let probe = Sample::Probe { matrix: probe };
    let mut t = 1_000 * MS;
    let step = |e: &mut Estimator, t: i64, us_x: Option<f64>| {
        e.on_sample(0, t, t + 5 * MS, &at(10.0));
        e.on_sample(1, t, t + 5 * MS, &probe);
        if let Some(x) = us_x {
            e.on_sample(1, t, t + 6 * MS, &Sample::ImagePoint { xy: [x, 0.0] });
        }
    };
    for _ in 0..20 {
        step(&mut e, t, None);
        t += 20 * MS;
    }
    // Clutter 30 mm off (a reverberation): refused and counted; the tip is where the optical is.
    for _ in 0..3 {
        step(&mut e, t, Some(40.0));
        t += 20 * MS;
    }
    let s = e.status();
    assert_eq!(s[1].clutter, 3, "{:?}", s[1]);
    assert_eq!(s[1].updates, 0, "no clutter reaches the fusion: {:?}", s[1]);
    assert!(s[1].rejected >= 3);
    // A detection at the tip (within the noise) is taken.
    for _ in 0..3 {
        step(&mut e, t, Some(10.5));
        t += 20 * MS;
    }
    let s = e.status();
    assert_eq!(s[1].clutter, 3, "{:?}", s[1]);
    assert_eq!(s[1].updates, 3, "{:?}", s[1]);
    assert!((tip_x(&mut e, t - 20 * MS) - 10.0).abs() < 0.5);
}

#[test]
fn an_em_tool_reported_in_another_frame_than_the_field_generators_is_still_used() {
    // PLUS often sends a tool relative to a reference coil: coordinates round the origin, outside
    // the generator's volume. tiptrack (the default with optical + em) drops the volume test after
    // the first second of such samples and uses the EM.
    let a = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
    let mut b = SensorConfig::new("em2", "EM2ToEMReference", SensorKind::Em);
    b.clock_offset_ms = Some(0.0);
    let mut e = Estimator::new(&EstimatorConfig::with_sensors(vec![a, b])).unwrap();
    assert_eq!(e.method(), tiptrack_estimator::Method::Tiptrack);
    let near_origin = |x: f64| Sample::Pose { matrix: [[1.0, 0.0, 0.0, x], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 5.0], [0.0, 0.0, 0.0, 1.0]] };
    let mut t = 1_000 * MS;
    for _ in 0..100 {
        e.on_sample(0, t, t + 5 * MS, &near_origin(10.0));
        e.on_sample(1, t, t + 5 * MS, &near_origin(10.0));
        t += 20 * MS;
    }
    let c = &e.em_corrections()[0];
    assert!(!c.tip_gate.volume_checked, "{c:?}");
    assert!(c.tip_gate.outside_volume <= 40 && c.corrected > 50, "{c:?}");
    assert_eq!(e.output(t).unwrap().sources, vec![0, 1]);
}

#[test]
fn a_configured_field_volume_is_the_one_gated_by_and_a_bad_one_is_refused() {
    // A tabletop generator, poses in a frame centred on it: the configured volume holds.
    let a = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
    let mut b = SensorConfig::new("em2", "EM2ToEmTracker", SensorKind::Em);
    b.clock_offset_ms = Some(0.0);
    b.field_volume_mm = Some([[-300.0, -300.0, 0.0], [300.0, 300.0, 600.0]]);
    let mut e = Estimator::new(&EstimatorConfig::with_sensors(vec![a.clone(), b.clone()])).unwrap();
    let at_z = |x: f64, z: f64| Sample::Pose { matrix: [[1.0, 0.0, 0.0, x], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]] };
    // Moving out through its far face (z = 600 mm) at 50 mm/s: inside, then refused.
    let mut t = 1_000 * MS;
    for k in 0..50 {
        let z = 570.5 + k as f64;
        e.on_sample(0, t, t + 5 * MS, &at_z(10.0, z));
        e.on_sample(1, t, t + 5 * MS, &at_z(10.0, z));
        t += 20 * MS;
    }
    let c = &e.em_corrections()[0];
    assert!(c.tip_gate.volume_checked && c.tip_gate.outside_volume == 20 && c.tip_gate.accepted == 30, "{:?}", c.tip_gate);
    for bad in [[[0.0, 0.0, 0.0], [0.0, 1.0, 1.0]], [[f64::NAN, 0.0, 0.0], [1.0, 1.0, 1.0]]] {
        b.field_volume_mm = Some(bad);
        let err = Estimator::new(&EstimatorConfig::with_sensors(vec![a.clone(), b.clone()])).err().expect("refused").to_string();
        assert!(err.contains("field_volume_mm"), "{err}");
    }
}

/// A sensor whose stamps jump by +1 h and back, its clock found online: the jumped sample is
/// refused as from the future before its clock learns from it, and the samples after it are
/// placed and used as before (it used to leave the clock's last time an hour ahead: every later
/// sample held back or refused for the hour).
#[test]
fn an_hour_jump_in_an_online_clocks_stamps_costs_one_sample() {
    let a = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
    let b = SensorConfig::new("em2", "EM2ToEmTracker", SensorKind::Em); // no clock_offset_ms: online
    let mut e = Estimator::new(&EstimatorConfig::with_sensors(vec![a, b])).unwrap();
    let hour = 3_600_000 * MS;
    let mut t = 1_000 * MS;
    let mut used_before = 0;
    for k in 0..600 {
        let x = 10.0 + 40.0 * (k as f64 * 0.02).sin();
        e.on_sample(0, t, t + 5 * MS, &at(x));
        let stamp = if k == 300 { t + 30 * MS + hour } else { t + 30 * MS };
        e.on_sample(1, stamp, t + 25 * MS, &at(x));
        if k == 299 {
            used_before = e.status()[1].updates;
        }
        t += 20 * MS;
    }
    let s = &e.status()[1];
    let future = s.center_rejected.as_ref().map_or(0, |c| c.from_the_future);
    assert!(future >= 1, "{s:?}");
    assert!(s.updates >= used_before + 290, "the samples after the jump are used: {} then {}", used_before, s.updates);
    assert!(e.clocks()[1].held.unwrap_or(0) < 5, "{:?}", e.clocks()[1]);
}
