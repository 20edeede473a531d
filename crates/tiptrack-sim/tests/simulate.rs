//! End-to-end properties of the simulator, measured from its output.

use std::collections::BTreeMap;

use nalgebra::Vector3;
use tiptrack_sim::{simulate, Payload, Pose, Recording, Scenario, World};

fn builtin(name: &str) -> Scenario {
    Scenario::builtin(name).unwrap()
}

fn short(name: &str, seconds: f64) -> Scenario {
    let mut s = builtin(name);
    s.duration_s = seconds;
    s
}

fn jsonl(r: &Recording) -> Vec<u8> {
    let mut out = Vec::new();
    r.write_jsonl(&mut out).unwrap();
    out
}

#[test]
fn every_builtin_parses_and_runs() {
    assert_eq!(Scenario::names(), ["nominal", "async-linear", "distortion", "occlusion", "deflection", "ultrasound", "or-hard", "or-realistic", "or-ndi-rates", "acoustic"]);
    for name in Scenario::names() {
        let s = builtin(name);
        assert_eq!(s.name, *name);
        let r = simulate(&s, 1);
        assert!(!r.samples.is_empty(), "{name}");
        assert_eq!(r.truth.len(), 6000, "{name}: 60 s of truth at 100 Hz");
        assert!(r.samples.windows(2).all(|w| w[0].t_arrival_ns <= w[1].t_arrival_ns), "{name}: sorted by arrival");
    }
    assert!(Scenario::builtin("nope").unwrap_err().to_string().contains("or-hard"));
}

#[test]
fn same_seed_same_recording_other_seed_other_recording() {
    let s = short("or-hard", 20.0);
    let a = simulate(&s, 42);
    let b = simulate(&s, 42);
    assert_eq!(a, b);
    assert_eq!(jsonl(&a), jsonl(&b));
    let c = simulate(&s, 43);
    assert_ne!(a.samples, c.samples);
    assert_ne!(a.truth, c.truth);
}

#[test]
fn jsonl_round_trip_is_exact() {
    let r = simulate(&short("or-hard", 10.0), 5);
    let bytes = jsonl(&r);
    let back = Recording::read_jsonl(&bytes[..]).unwrap();
    assert_eq!(back, r);
    assert_eq!(jsonl(&back), bytes);
    // The header is the first line and says what it is.
    let first = bytes.split(|&b| b == b'\n').next().unwrap();
    let header: serde_json::Value = serde_json::from_slice(first).unwrap();
    assert_eq!(header["format"], "tiptrack-recording");
    assert_eq!(header["version"], 1);
    assert_eq!(header["seed"], 5);
    assert_eq!(header["scenario"]["name"], "or-hard");
    assert!(header["frames"]["EmTrackerToReference"].is_array());
    // Point-target recordings too (instrument fields absent).
    let r = simulate(&short("async-linear", 5.0), 9);
    assert_eq!(Recording::read_jsonl(&jsonl(&r)[..]).unwrap(), r);
    // Acoustic ranges, with blocked beacons (`null`) and multipath, and their header and events.
    let mut s = short("acoustic", 10.0);
    s.sensors.acoustic[0].blocked_per_minute = 30.0;
    let r = simulate(&s, 5);
    let bytes = jsonl(&r);
    let back = Recording::read_jsonl(&bytes[..]).unwrap();
    assert_eq!(back, r);
    assert_eq!(jsonl(&back), bytes);
    let text = String::from_utf8(bytes).unwrap();
    assert!(text.lines().any(|l| l.contains(r#""type":"ranges","ranges_mm":["#) && l.contains("null")));
    assert!(!r.header.acoustic.is_empty() && !r.header.events.acoustic["AcousticRanges"].multipath.is_empty());
}

#[test]
fn bad_recordings_are_refused_with_the_line() {
    let r = simulate(&short("nominal", 1.0), 1);
    let mut bytes = jsonl(&r);
    bytes.extend_from_slice(b"{\"kind\": \"sample\", \"device\": 3}\n");
    let e = Recording::read_jsonl(&bytes[..]).unwrap_err().to_string();
    let lines = bytes.iter().filter(|&&b| b == b'\n').count();
    assert!(e.contains(&format!("line {lines}")), "{e}");
    assert!(Recording::read_jsonl(&b"{\"format\": \"other\"}\n"[..]).is_err());
}

/// Mean and standard deviation.
fn stats(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    (m, (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt())
}

#[test]
fn rates_clocks_and_latencies_are_as_configured() {
    let s = builtin("or-hard");
    let r = simulate(&s, 3);
    let sc = &s.sensors;
    // (device, rate, clock offset ms, drift ppm, latency mean ms)
    let cases = [
        ("StylusToOpticalTracker", sc.optical.rate_hz, sc.optical.clock, sc.optical.latency),
        ("EM2ToEmTracker", sc.em.rate_hz, sc.em.clock, sc.em.latency),
        ("Force", sc.force.rate_hz, sc.force.clock, sc.force.latency),
        ("ProbeToOpticalTracker", sc.optical.rate_hz, sc.optical.clock, sc.optical.latency),
    ];
    for (device, rate, clock, latency) in cases {
        let v: Vec<_> = r.samples_of(device).collect();
        // Period on the sensor's own clock (median step; occlusions make a few long steps).
        let mut steps: Vec<i64> = v.windows(2).map(|w| w[1].t_sensor_ns - w[0].t_sensor_ns).collect();
        steps.sort_unstable();
        let period_ms = steps[steps.len() / 2] as f64 * 1e-6;
        assert!((period_ms - 1e3 / rate).abs() < 3.0 * clock.jitter_ms + 0.01, "{device}: period {period_ms} ms");
        // Clock: t_sensor − t_true = offset + drift·t_true (+ jitter).
        let offsets: Vec<f64> = v
            .iter()
            .map(|x| (x.t_sensor_ns - x.t_true_ns) as f64 * 1e-6 - clock.drift_ppm * 1e-6 * x.t_true_ns as f64 * 1e-6)
            .collect();
        let (m, sd) = stats(&offsets);
        assert!((m - clock.offset_ms).abs() < 0.1, "{device}: offset {m} ms");
        assert!((sd - clock.jitter_ms).abs() < 0.2 * clock.jitter_ms + 0.01, "{device}: jitter {sd} ms");
        // Latency: arrival − true instant.
        let lat: Vec<f64> = v.iter().map(|x| (x.t_arrival_ns - x.t_true_ns) as f64 * 1e-6).collect();
        let (m, sd) = stats(&lat);
        assert!((m - latency.mean_ms).abs() < 0.15 * latency.sd_ms + 0.5, "{device}: latency {m} ms");
        assert!(sd < 1.2 * latency.sd_ms, "{device}: latency sd {sd} ms");
        assert!(lat.iter().all(|&l| l >= latency.min_ms - 1e-6), "{device}");
    }
    // US detections carry the US clock and its 80–150 ms video lag.
    let us: Vec<f64> = r.samples_of("TipInImage").map(|x| (x.t_arrival_ns - x.t_true_ns) as f64 * 1e-6).collect();
    assert!(!us.is_empty());
    assert!(us.iter().all(|&l| (80.0..=150.0 + 1e-6).contains(&l)));
    // EM clock offset of or-hard.
    assert_eq!(sc.em.clock.offset_ms, 80.0);
}

#[test]
fn async_linear_is_linear_gaussian() {
    let s = builtin("async-linear");
    let r = simulate(&s, 8);
    let q = s.point.q_mm2_s3;
    // Velocity increments over the 10 ms truth grid have variance q·dt per axis.
    let dt = 0.01;
    let dv: Vec<f64> = r.truth.windows(2).flat_map(|w| (0..3).map(move |k| w[1].tip_velocity_mm_s[k] - w[0].tip_velocity_mm_s[k])).collect();
    let (_, sd) = stats(&dv);
    assert!((sd * sd / (q * dt) - 1.0).abs() < 0.05, "velocity increment variance {} vs {}", sd * sd, q * dt);
    assert!(r.truth.iter().all(|t| t.tip_to_reference.is_none() && t.deflection_deg.is_none()));
    // Each sensor: rate, noise, latency range 5–120 ms.
    let mut world = World::new(&s, 8);
    let times: Vec<i64> = r.samples.iter().map(|x| x.t_true_ns).chain(r.truth.iter().map(|t| t.t_ns)).collect();
    world.attach_point(times, 8);
    let mut per: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
    for x in &r.samples {
        let Payload::Position { position_mm } = x.payload else { panic!("only positions") };
        let truth = world.tip(x.t_true_ns).position;
        per.entry(&x.device).or_default().extend((0..3).map(|k| position_mm[k] - truth[k]));
        let lat = (x.t_arrival_ns - x.t_true_ns) as f64 * 1e-6;
        assert!((5.0..=120.0).contains(&lat), "{lat}");
    }
    assert_eq!(per.len(), 3);
    for cfg in &s.sensors.position {
        let e = &per[format!("{}ToReference", cfg.name).as_str()];
        let (m, sd) = stats(e);
        assert!(m.abs() < 0.05 * cfg.noise_mm * 3.0, "{}: bias {m}", cfg.name);
        assert!((sd / cfg.noise_mm - 1.0).abs() < 0.05, "{}: noise {sd}", cfg.name);
        assert!(((e.len() / 3) as f64 - cfg.rate_hz * 60.0).abs() <= 1.0, "{}: count", cfg.name);
    }
}

#[test]
fn occluded_marker_is_not_reported() {
    let s = builtin("occlusion");
    let r = simulate(&s, 4);
    let occl = &r.header.events.occlusions_ns;
    assert!(occl.iter().any(|iv| iv[0] <= 20_000_000_000 && iv[1] >= 35_000_000_000), "the scripted 15 s blackout");
    assert!(occl.len() > 3, "random bursts too");
    let inside = |t: i64| occl.iter().any(|iv| iv[0] <= t && t < iv[1]);
    let stylus: Vec<_> = r.samples_of("StylusToOpticalTracker").collect();
    assert!(stylus.iter().all(|x| !inside(x.t_true_ns)));
    assert!(!stylus.iter().any(|x| (20_000_000_000..35_000_000_000).contains(&x.t_true_ns)));
    // Every frame outside the occlusions is there.
    let dark: i64 = occl.iter().map(|iv| iv[1].min(60_000_000_000) - iv[0]).sum();
    let expected = (60e9 - dark as f64) / 1e9 * 60.0;
    assert!((stylus.len() as f64 - expected).abs() < 2.0 * occl.len() as f64 + 2.0, "{} vs {expected}", stylus.len());
    // The truth flags the same intervals.
    assert!(r.truth.iter().all(|t| t.optical_occluded == Some(inside(t.t_ns))));
    // EM is not affected.
    assert!((r.samples_of("EM0ToEmTracker").count() as f64 - 2400.0).abs() <= 1.0);
}

/// `sensors.optical.invalid_frames`: what reaches the stream of a frame without a valid pose.
#[test]
fn invalid_optical_frames_are_sent_as_plus_would_send_them() {
    let from = |text: &str| Scenario::from_toml_str(text).unwrap();
    let base = "name = \"x\"\nduration_s = 20.0\n[sensors.optical]\ndropout_probability = 0.05\nocclusions = [{ start_s = 5.0, duration_s = 4.0 }]\n";
    let count = |r: &Recording, inside_blackout: bool| {
        r.samples_of("StylusToOpticalTracker")
            .filter(|x| matches!(&x.payload, Payload::Invalid { status } if status == "MISSING"))
            .filter(|x| (5_000_000_000..9_000_000_000).contains(&x.t_true_ns) == inside_blackout)
            .count()
    };
    let valid = |r: &Recording| r.samples_of("StylusToOpticalTracker").filter(|x| matches!(x.payload, Payload::Pose { .. })).count();
    let partial = simulate(&from(base), 3);
    let all = simulate(&from(&format!("{base}invalid_frames = \"all\"\n")), 3);
    let none = simulate(&from(&format!("{base}invalid_frames = \"none\"\n")), 3);
    // The default: partial occlusions are MISSING, the blackout is silence.
    assert_eq!(count(&partial, true), 0);
    let dropped = count(&partial, false);
    assert!((25..=60).contains(&dropped), "{dropped} MISSING frames at 5 % of ~960");
    // "all": the blackout's 4 s at 60 Hz are MISSING frames too; the same poses otherwise.
    let blackout = count(&all, true);
    assert!((238..=242).contains(&blackout), "{blackout}");
    assert_eq!(count(&all, false), dropped);
    assert_eq!(valid(&all), valid(&partial));
    // "none": PlusServer's default, nothing invalid is sent; the valid poses are the same.
    assert_eq!(count(&none, true) + count(&none, false), 0);
    assert_eq!(valid(&none), valid(&partial));
    assert!(Scenario::from_toml_str(&format!("{base}invalid_frames = \"some\"\n")).is_err());
}

#[test]
fn distortion_near_the_metal_is_in_the_configured_range() {
    let s = builtin("distortion");
    let world = World::new(&s, 2);
    let metal = &world.distortion.metal[0];
    let cfg = &s.distortion.metal[0];
    let t = 30.0;
    let m = metal.position(t);
    let fg = world.field_generator();
    for dir in [Vector3::x(), Vector3::y(), Vector3::z(), Vector3::new(1.0, -1.0, 1.0).normalize()] {
        // Within a few mm of the object: between half and all of the peak (dipole shape).
        let d = metal.displacement(&(m + dir * 3.0), &fg, t).norm();
        assert!(d >= 0.5 * cfg.peak_mm && d <= cfg.peak_mm, "{d}");
        // Far away it is gone: r⁻³.
        let far = metal.displacement(&(m + dir * 300.0), &fg, t).norm();
        assert!(far < 0.01 * cfg.peak_mm, "{far}");
    }
    // Absent before it appears.
    assert_eq!(metal.displacement(&m, &fg, 5.0).norm(), 0.0);
    // The recording's truth shows the static field everywhere and the metal while present.
    let r = simulate(&s, 2);
    let at = |t: &tiptrack_sim::Truth| Vector3::from(t.em_distortion_mm.unwrap()[2]).norm();
    let before: Vec<f64> = r.truth.iter().filter(|t| t.t_ns < 10_000_000_000).map(at).collect();
    let during: Vec<f64> = r.truth.iter().filter(|t| t.metal_present == Some(true)).map(at).collect();
    let (mb, _) = stats(&before);
    assert!((0.3..=8.0).contains(&mb), "static distortion at the tip {mb} mm");
    assert!(during.iter().cloned().fold(0.0, f64::max) > mb + 2.0, "the metal adds mm");
}

#[test]
fn em_samples_are_truth_plus_distortion_plus_noise() {
    let s = short("distortion", 20.0);
    let r = simulate(&s, 6);
    let world = World::new(&s, 6);
    let em_to_ref = world.em_tracker_to_reference;
    let motion = world.instrument().unwrap();
    let mut residuals = Vec::new();
    for x in r.samples_of("EM1ToEmTracker") {
        let Payload::Pose { matrix, dof } = x.payload else { panic!() };
        assert_eq!(dof, 6);
        let measured = em_to_ref.compose(&Pose::from_mat4(&matrix)).t;
        let coil = world.coil_poses(&motion.state(x.t_true_ns).frames, x.t_true_ns)[1];
        let expected = coil.t + world.em_displacement(&coil, x.t_true_ns);
        residuals.extend((measured - expected).iter().copied());
    }
    let (m, sd) = stats(&residuals);
    assert!(m.abs() < 0.02, "{m}");
    assert!((0.14..=0.35).contains(&sd), "EM noise {sd} mm (Table A: 0.14–0.3 mm)");
    // EM2 is a 5-DoF coil.
    assert!(r.samples_of("EM2ToEmTracker").all(|x| matches!(x.payload, Payload::Pose { dof: 5, .. })));
}

#[test]
fn deflection_follows_the_script_and_the_force_announces_it() {
    let s = builtin("deflection");
    let r = simulate(&s, 1);
    let at = |t_s: f64| &r.truth[(t_s * 100.0).round() as usize];
    // 90° held from 40 s to 45 s in plane 210°.
    let t = at(42.0);
    assert!((t.deflection_deg.unwrap() - 90.0).abs() < 1e-9);
    assert!((t.plane_deg.unwrap() - 210.0).abs() < 1e-9);
    // Tip to EM1 (end of the rigid shaft) is the chord of a 30 mm arc bent by 90°: 2R sin(θ/2).
    let tip = Vector3::from(t.tip_mm);
    let em1 = Vector3::from(t.em_mm.unwrap()[1]);
    let theta = std::f64::consts::FRAC_PI_2;
    let chord = 2.0 * (30.0 / theta) * (theta / 2.0).sin();
    assert!(((tip - em1).norm() - chord).abs() < 1e-9);
    // Straight tip: 30 mm beyond EM1 along the shaft.
    let t = at(5.0);
    if t.deflection_deg.unwrap() == 0.0 {
        assert!(((Vector3::from(t.tip_mm) - Vector3::from(t.em_mm.unwrap()[1])).norm() - 30.0).abs() < 1e-9);
    }
    assert!(r.header.events.deflections.len() >= 3);
    // No preload announces a deflection; a contact deflection is felt (bending_stiffness·θ),
    // a steered one is not.
    let mut quiet = s.clone();
    quiet.motion.random_contacts.per_minute = 0.0;
    quiet.motion.random_deflections.per_minute = 0.0;
    let r = simulate(&quiet, 1);
    let at = |t_s: f64| &r.truth[(t_s * 100.0).round() as usize];
    let f = |t: &tiptrack_sim::Truth| Vector3::from(t.force_n.unwrap()).norm();
    assert!(f(at(21.9)) < 1e-9, "nothing before the 60° deflection at 22 s");
    assert!(f(at(25.0)) < 1e-9, "the 60° deflection is steered: {}", f(at(25.0)));
    let k = s.instrument.bending_stiffness_n_per_rad;
    assert!((f(at(42.0)) - k * std::f64::consts::FRAC_PI_2).abs() < 1e-9, "the 90° one is tissue: {}", f(at(42.0)));
    let causes: Vec<&str> = r.header.events.deflections.iter().map(|d| d.cause.as_str()).collect();
    assert_eq!(causes, ["contact", "steer", "contact"]);
}

#[test]
fn ultrasound_sees_the_tip_only_inside_the_slab() {
    let s = builtin("ultrasound");
    let r = simulate(&s, 12);
    let world = World::new(&s, 12);
    let probe = world.probe.as_ref().unwrap();
    let motion = world.instrument().unwrap();
    let cfg = &s.sensors.ultrasound;
    // Clutter (reported in the truth) is not the tip; the probe sweeps on its own, so the tip is
    // in the slab only part of the time.
    let clutter = &r.header.events.us_false_detections_ns;
    let all = r.samples_of("TipInImage").count();
    let detections: Vec<_> = r.samples_of("TipInImage").filter(|x| !clutter.contains(&x.t_true_ns)).collect();
    let frames = (60.0 * cfg.rate_hz) as usize;
    eprintln!("ultrasound: {} tip detections and {} clutter of {frames} frames", detections.len(), all - detections.len());
    assert!(detections.len() > frames / 50 && detections.len() < frames, "{} detections of {frames} frames", detections.len());
    let mut in_plane = Vec::new();
    for x in &detections {
        let q = probe.image_to_reference(world.instrument(), x.t_true_ns).inverse().apply(&motion.state(x.t_true_ns).frames.tip.t);
        assert!(q.z.abs() <= 0.5 * cfg.slab_thickness_mm, "elevation {}", q.z);
        let Payload::UsTip { position_mm } = x.payload else { panic!() };
        in_plane.push(position_mm[0] - q.x);
        in_plane.push(position_mm[1] - q.y);
    }
    let (_, sd) = stats(&in_plane);
    assert!((sd / cfg.in_plane_noise_mm - 1.0).abs() < 0.15, "in-plane error {sd}");
    // The truth's elevation agrees: outside the slab, no detection arrives for that instant.
    let outside = r.truth.iter().filter(|t| t.tip_elevation_mm.unwrap().abs() > 0.5 * cfg.slab_thickness_mm).count();
    assert!(outside > 0, "the tip does leave the slab");
    // The probe pose is reported by the optical tracker with the ImageToProbe calibration in the header.
    let stated = Pose::from_mat4(&r.header.frames["ImageToProbe"]);
    let real = Pose::from_mat4(&r.header.events.image_to_probe.expect("the true calibration is recorded"));
    let off = (stated.t - real.t).norm();
    assert!(off > 0.0 && off < 5.0 * cfg.calibration_error_mm, "calibration error {off} mm");
    // Located through the true calibration, a detection lies within noise + slab of the tip.
    let x = detections[0];
    let Payload::UsTip { position_mm } = x.payload else { panic!() };
    let image = probe.image_to_reference(world.instrument(), x.t_true_ns);
    let probe_pose = probe.probe_to_reference(&image);
    let located = probe_pose.compose(&real).apply(&Vector3::new(position_mm[0], position_mm[1], 0.0));
    assert!((located - motion.tip_position(x.t_true_ns)).norm() < 0.5 * cfg.slab_thickness_mm + 5.0 * cfg.in_plane_noise_mm);
    assert!(r.samples_of("ProbeToOpticalTracker").count() > 3000);
}

fn err(text: &str) -> String {
    Scenario::from_toml_str(text).unwrap_err().to_string()
}

#[test]
fn bad_scenarios_name_the_key_and_the_problem() {
    let e = err("[sensors.optical]\nrate_hzz = 60.0\n");
    assert!(e.contains("rate_hzz") && e.contains("unknown field"), "{e}");
    let e = err("[sensors.optical]\nrate_hz = -60\n");
    assert!(e.contains("sensors.optical.rate_hz = -60: must be > 0"), "{e}");
    let e = err("duration_s = 10.0\n[sensors.em]\nlatency = { mean_ms = 20000.0, sd_ms = 1.0, min_ms = 0.0, max_ms = 30000.0 }\n");
    assert!(e.contains("sensors.em.latency.mean_ms = 20000: latency longer than the run"), "{e}");
    let e = err("[instrument]\nrigid_length_mm = 30.0\nflexible_length_mm = 40.0\n");
    assert!(e.contains("instrument.flexible_length_mm = 40: flexible segment longer than the rigid shaft"), "{e}");
    let e = err("[instrument]\nem1_mm = 400.0\n");
    assert!(e.contains("instrument.em1_mm = 400: EM1 beyond the rigid shaft"), "{e}");
    let e = err("[[motion.deflections]]\nangle_deg = 200.0\n");
    assert!(e.contains("motion.deflections[0].angle_deg = 200: must be in [-180, 180]"), "{e}");
    let e = err("[motion.random_deflections]\nangle_deg = [10.0, 190.0]\n");
    assert!(e.contains("motion.random_deflections.angle_deg") && e.contains("180"), "{e}");
    let e = err("[instrument]\nem0_mm = 250.0\n");
    assert!(e.contains("instrument.em0_mm = 250: EM0 enters the body"), "{e}");
    // Several problems are all reported.
    let e = Scenario::from_toml_str("duration_s = -1.0\n[sensors.force]\nrate_hz = 0.0\n").unwrap_err();
    let keys: Vec<&str> = e.problems().iter().map(|p| p.key.as_str()).collect();
    assert!(keys.contains(&"duration_s") && keys.contains(&"sensors.force.rate_hz"), "{keys:?}");
    // A resolved scenario survives TOML and JSON.
    let s = builtin("or-hard");
    assert_eq!(Scenario::from_toml_str(&s.to_toml_string()).unwrap(), s);
}

