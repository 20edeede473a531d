//! Issue 11: every effect of the realistic operating room, measured from the simulator's output
//! and checked against the published range it is meant to reproduce (sensor-parameters.md;
//! "Table A/C" below). Run with `--nocapture` to see the magnitudes.

use nalgebra::Vector3;
use tiptrack_sim::recording::Truth;
use tiptrack_sim::scenario::{DistortionKind, ProbeMotion};
use tiptrack_sim::{calibration, simulate, Payload, Pose, Scenario, World};

fn builtin(name: &str) -> Scenario {
    Scenario::builtin(name).unwrap()
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

fn percentile(v: &[f64], p: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((s.len() - 1) as f64 * p).round() as usize]
}

fn tip_distortion(t: &Truth) -> f64 {
    Vector3::from(t.em_distortion_mm.unwrap()[2]).norm()
}

/// Table A: static OR distortion 1–3 mm RMS, up to 5–7 mm at the edge; issue 11: RMS over the
/// workspace, not over a cube. The workspace is the instrument's (all three coils over the
/// session): scaled over the tip's path alone, EM0 saw 11–13 mm RMS.
#[test]
fn static_em_distortion_over_the_instrument_is_the_rooms() {
    let mut all_rms = Vec::new();
    let mut all_p99 = Vec::new();
    for seed in 0..8 {
        let mut s = builtin("distortion");
        s.distortion.metal.clear();
        let r = simulate(&s, seed);
        let d: Vec<f64> = r.truth.iter().map(tip_distortion).collect();
        let (m, p99, max) = (rms(&d), percentile(&d, 0.99), d.iter().cloned().fold(0.0, f64::max));
        let em0: Vec<f64> = r.truth.iter().map(|t| Vector3::from(t.em_distortion_mm.unwrap()[0]).norm()).collect();
        let every: Vec<f64> = r.truth.iter().flat_map(|t| t.em_distortion_mm.unwrap().map(|c| Vector3::from(c).norm())).collect();
        let (im, ip99) = (rms(&every), percentile(&every, 0.99));
        eprintln!("seed {seed}: tip RMS {m:.2} mm, p99 {p99:.2}, max {max:.2}; EM0 RMS {:.2} max {:.2}; all coils RMS {im:.2} p99 {ip99:.2}", rms(&em0), em0.iter().cloned().fold(0.0, f64::max));
        all_rms.push(im);
        all_p99.push(ip99);
        // Stated 2.5 mm over the instrument's coils (scaled on 120 instants; the truth grid has
        // 6000), less where the edge bound scales the field down.
        assert!((1.0..=3.0).contains(&im), "seed {seed}: RMS {im} mm outside Table A's 1–3 mm");
        assert!((0.3..=3.0).contains(&m), "seed {seed}: tip RMS {m} mm");
        assert!((3.5..=9.0).contains(&ip99), "seed {seed}: 99th percentile {ip99} mm (Table A: up to 5–7 mm at the edge)");
    }
    eprintln!("static distortion over the instrument's coils: RMS {all_rms:.2?}, p99 {all_p99:.2?}");
}

/// Table A (Nakamoto 2008; Feuerstein 2009; sensor-parameters.md): 1–3 mm RMS over the workspace,
/// up to 5–7 mm at the edge of the volume. Held at every coil the instrument carries, not only at
/// the tip: EM1 and EM2 (in the workspace) RMS ≤ 3 mm; EM0 (near the handle, 390–505 mm from the
/// FG, at the far end of the 550 mm deep volume) RMS ≤ 5 mm; every coil's 95th percentile ≤ 7 mm.
/// Before the fix EM0 saw 11–13 mm RMS in or-hard, distortion and or-realistic, 5.4 mm in nominal.
#[test]
fn static_em_distortion_is_the_rooms_at_every_coil() {
    for name in ["nominal", "distortion", "or-hard", "or-realistic"] {
        for seed in 0..4 {
            let mut s = builtin(name);
            s.distortion.metal.clear();
            let stated = s.distortion.static_rms_mm;
            let r = simulate(&s, seed);
            let coil = |c: usize| -> Vec<f64> { r.truth.iter().map(|t| Vector3::from(t.em_distortion_mm.unwrap()[c]).norm()).collect() };
            let d = [coil(0), coil(1), coil(2)];
            let every: Vec<f64> = d.concat();
            let figures: Vec<String> = (0..3).map(|c| format!("EM{c} RMS {:.2} p95 {:.2}", rms(&d[c]), percentile(&d[c], 0.95))).collect();
            eprintln!("{name:12} seed {seed}: {}; all coils RMS {:.2} (stated {stated})", figures.join(", "), rms(&every));
            for (c, v) in d.iter().enumerate() {
                let (m, p95) = (rms(v), percentile(v, 0.95));
                let rms_bound = if c == 0 { 5.0 } else { 3.0 };
                assert!(m <= rms_bound, "{name} seed {seed}: EM{c} RMS {m:.2} mm > {rms_bound} mm");
                assert!(p95 <= 7.0, "{name} seed {seed}: EM{c} p95 {p95:.2} mm > 7 mm (edge of the volume)");
            }
            let all = rms(&every);
            assert!(all >= 0.6 * stated && all <= 3.0, "{name} seed {seed}: RMS over the instrument {all:.2} mm (stated {stated})");
        }
    }
}

/// The field depends on the coil's axis, not only its position, and is smooth everywhere: no
/// clamp, no kink, far outside the workspace too.
#[test]
fn static_em_distortion_depends_on_orientation_and_is_smooth() {
    let s = builtin("distortion");
    let world = World::new(&s, 3);
    let motion = world.instrument().unwrap();
    let tip = motion.state(10_000_000_000).frames.tip;
    let turned = Pose::new(tiptrack_sim::frame::rot_x(1.2) * tip.r, tip.t);
    let (a, b) = (world.em_displacement(&tip, 0), world.em_displacement(&turned, 0));
    eprintln!("same point, two axes: {a:.3?} vs {b:.3?}");
    assert!((a - b).norm() > 0.1 * a.norm().max(0.1), "orientation dependence {a} vs {b}");
    // Along a 600 mm line through the workspace, across the FG's direction, 1 mm steps: second
    // differences stay tiny (the polynomial kind had a kink where it was clamped).
    let across = (tip.t - world.field_generator()).cross(&Vector3::new(0.3, 0.2, 1.0)).normalize();
    let step = |k: i32| world.em_displacement(&Pose::new(tip.r, tip.t + across * (k as f64)), 0);
    let mut worst: f64 = 0.0;
    for k in -300..300 {
        worst = worst.max((step(k + 1) - step(k) * 2.0 + step(k - 1)).norm());
    }
    eprintln!("largest second difference over 1 m at 1 mm steps: {worst:.2e} mm");
    assert!(worst < 1e-2, "{worst}");
    // The polynomial kind is still there, and different.
    let mut p = s.clone();
    p.distortion.kind = DistortionKind::Polynomial;
    let wp = World::new(&p, 3);
    assert!((wp.em_displacement(&tip, 0) - a).norm() > 1e-6);
}

/// Table A: a local distorter peaks at 4 mm (steel) to 11 mm (Al disk) within about 2 cm.
#[test]
fn moving_metal_peaks_within_two_centimetres() {
    let s = builtin("or-realistic");
    let world = World::new(&s, 1);
    let metal = &world.distortion.metal[0];
    let m = metal.position(30.0);
    let fg = world.field_generator();
    let peak = (0..=20)
        .flat_map(|r| [Vector3::x(), Vector3::y(), Vector3::z()].map(|d| metal.displacement(&(m + d * r as f64), &fg, 30.0).norm()))
        .fold(0.0, f64::max);
    let at_10cm = metal.displacement(&(m + Vector3::x() * 100.0), &fg, 30.0).norm();
    eprintln!("metal: peak within 2 cm {peak:.2} mm, at 10 cm {at_10cm:.3} mm");
    assert!((4.0..=11.0).contains(&peak), "{peak}");
    // Table C (Stevens 2010): negligible beyond 10 cm.
    assert!(at_10cm < 0.25, "{at_10cm}");
}

/// Issue 11: pivot 0.2–0.5 mm, hand-eye 0.5 mm / 0.3°, EM↔optical registration 0.5–1 mm.
#[test]
fn calibration_errors_have_the_published_size() {
    let s = builtin("or-realistic");
    let truth = Pose::from_translation_euler_deg([10.0, 20.0, 30.0], [5.0, 10.0, 15.0]);
    for (name, (lo, hi), (dlo, dhi)) in [
        ("TipToStylus", (0.2, 0.5), (0.0, 0.0)),
        ("EM1ToStylus", (0.4, 0.6), (0.25, 0.35)),
        ("EmTrackerToReference", (0.5, 1.0), (0.1, 0.3)),
    ] {
        let (mut dt, mut dr) = (Vec::new(), Vec::new());
        for seed in 0..400 {
            let m = calibration::measured(&s.calibration, name, &truth, seed);
            dt.push((m.t - truth.t).norm());
            dr.push(((((m.r * truth.r.transpose()).trace() - 1.0) / 2.0).clamp(-1.0, 1.0)).acos().to_degrees());
        }
        let (t, r) = (rms(&dt), rms(&dr));
        eprintln!("{name}: translation RMS {t:.3} mm, rotation RMS {r:.3}°");
        assert!((lo..=hi).contains(&t), "{name}: {t} mm");
        assert!((dlo..=dhi + 1e-12).contains(&r), "{name}: {r}°");
    }
    // The header holds the measured frames, the truth side the true ones.
    let r = simulate(&Scenario { duration_s: 1.0, ..s }, 4);
    let ev = &r.header.events.true_frames;
    for name in ["EmTrackerToReference", "EM0ToStylus", "EM1ToStylus", "EM2ToStylus", "TipToStylus"] {
        let (given, real) = (Pose::from_mat4(&r.header.frames[name]), Pose::from_mat4(&ev[name]));
        assert!((given.t - real.t).norm() > 0.0 && (given.t - real.t).norm() < 3.0, "{name}");
    }
}

/// What the header says each calibration states of itself (`frame_sd`) is the size of the errors
/// drawn: per axis, (error / σ)² averages 1 inside its χ² band over 400 sessions; and the tool
/// definition's marker radius is the markers' RMS distance from their centroid.
#[test]
fn the_stated_calibration_sigmas_are_the_errors_drawn() {
    let s = Scenario { duration_s: 0.5, ..builtin("or-realistic") };
    let mut sum: std::collections::BTreeMap<String, (f64, usize)> = Default::default();
    for seed in 0..400 {
        let r = simulate(&s, seed);
        for (name, sd) in &r.header.frame_sd {
            if name == "ImageToProbe" {
                continue; // the probe keeps its own convention (its truth is events.image_to_probe)
            }
            let (given, real) = (Pose::from_mat4(&r.header.frames[name]), Pose::from_mat4(&r.header.events.true_frames[name]));
            let e = sum.entry(name.clone()).or_default();
            for i in 0..3 {
                e.0 += ((given.t[i] - real.t[i]) / sd.translation_mm).powi(2);
            }
            e.1 += 3;
        }
        if seed == 0 {
            let radius = r.header.tools["StylusToOpticalTracker"].marker_radius_mm;
            assert!((radius - tiptrack_sim::instrument::marker_rms_radius(s.instrument.marker_radius_mm)).abs() < 1e-12);
            assert!((35.0..45.0).contains(&radius), "{radius}");
            assert!((r.header.frame_sd["TipToStylus"].translation_mm - s.calibration.pivot_mm / 3f64.sqrt()).abs() < 1e-12);
        }
    }
    for name in ["TipToStylus", "EM0ToStylus", "EM1ToStylus", "EM2ToStylus", "EmTrackerToReference"] {
        let (ss, n) = sum[name];
        let m = ss / n as f64;
        // χ²(n)/n: mean 1, σ √(2/n) (n = 1200); 4σ either side.
        let band = 4.0 * (2.0 / n as f64).sqrt();
        eprintln!("{name}: mean (error/σ)² {m:.3} over {n}");
        assert!((m - 1.0).abs() < band, "{name}: {m} outside 1 ± {band}");
    }
}

/// Optical residuals (measured − true stylus position) split into noise (frame-to-frame
/// differences) and systematic error (what is left after averaging 30 frames).
fn optical_residuals(s: &Scenario, seed: u64) -> (Vec<[f64; 2]>, Vec<f64>) {
    let r = simulate(s, seed);
    let world = World::new(s, seed);
    let motion = world.instrument().unwrap();
    let res: Vec<(Vector3<f64>, Vector3<f64>)> = r
        .samples_of("StylusToOpticalTracker")
        .filter_map(|x| match x.payload {
            Payload::Pose { matrix, .. } => {
                let truth = motion.stylus(x.t_true_ns);
                Some((Pose::from_mat4(&matrix).t - truth.t, truth.t.normalize()))
            }
            _ => None,
        })
        .collect();
    let noise: Vec<[f64; 2]> = res
        .windows(2)
        .map(|w| {
            let d = (w[1].0 - w[0].0) / 2f64.sqrt();
            let along = d.dot(&w[1].1);
            [along, ((d - w[1].1 * along).norm_squared() / 2.0).sqrt()]
        })
        .collect();
    let systematic: Vec<f64> = res.chunks(30).map(|c| (c.iter().map(|x| x.0).sum::<Vector3<f64>>() / c.len() as f64).norm()).collect();
    (noise, systematic)
}

/// Table C: depth : lateral σ = 3 : 1 (range 3–6); Table A: jitter 0.05–0.1 mm, systematic
/// 0.12–0.25 mm RMS, with an orientation part.
#[test]
fn optical_noise_is_worse_in_depth_and_the_systematic_error_turns_the_body() {
    let mut s = builtin("nominal");
    s.sensors.optical.random_occlusions.per_minute = 0.0;
    let (noise, systematic) = optical_residuals(&s, 2);
    let depth = rms(&noise.iter().map(|n| n[0]).collect::<Vec<_>>());
    let lateral = rms(&noise.iter().map(|n| n[1]).collect::<Vec<_>>());
    let sys = rms(&systematic);
    eprintln!("optical: lateral σ {lateral:.3} mm, depth σ {depth:.3} mm (ratio {:.2}), systematic RMS {sys:.3} mm", depth / lateral);
    assert!((0.05..=0.1).contains(&lateral), "{lateral}");
    assert!((2.5..=6.0).contains(&(depth / lateral)), "{}", depth / lateral);
    assert!((0.08..=0.3).contains(&sys), "{sys}");
    // Noise off: what is left is the systematic error, and it has an orientation part.
    s.sensors.optical.noise_mm = 0.0;
    let r = simulate(&Scenario { duration_s: 20.0, ..s.clone() }, 2);
    let world = World::new(&Scenario { duration_s: 20.0, ..s }, 2);
    let motion = world.instrument().unwrap();
    let angles: Vec<f64> = r
        .samples_of("StylusToOpticalTracker")
        .filter_map(|x| match x.payload {
            Payload::Pose { matrix, .. } => {
                let d = Pose::from_mat4(&matrix).r * motion.stylus(x.t_true_ns).r.transpose();
                Some((((d.trace() - 1.0) / 2.0).clamp(-1.0, 1.0)).acos().to_degrees())
            }
            _ => None,
        })
        .collect();
    let (a, amax) = (rms(&angles), angles.iter().cloned().fold(0.0, f64::max));
    eprintln!("optical systematic orientation error: RMS {a:.4}°, max {amax:.4}°");
    assert!(a > 0.01 && amax < 1.0, "{a}° {amax}°");
}

/// Partial occlusion (Vicra manual: MISSING; phantom markers give wrong poses) and EM failure
/// modes, at the rates or-realistic states (rates nf in the literature: documented choices).
#[test]
fn dropouts_and_outliers_come_at_their_rates_with_plus_statuses() {
    let s = builtin("or-realistic");
    let r = simulate(&s, 5);
    let count = |device: &str, status: &str| r.samples_of(device).filter(|x| matches!(&x.payload, Payload::Invalid { status: w } if w == status)).count();
    let total = |device: &str| r.samples_of(device).count() as f64;
    let optical_missing = count("StylusToOpticalTracker", "MISSING") as f64 / total("StylusToOpticalTracker");
    let em_missing = count("EM1ToEmTracker", "MISSING") as f64 / total("EM1ToEmTracker");
    eprintln!("MISSING: optical {optical_missing:.4}, EM1 {em_missing:.4}");
    assert!((optical_missing - s.sensors.optical.dropout_probability).abs() < 0.01, "{optical_missing}");
    assert!((em_missing - s.sensors.em.dropout_probability).abs() < 0.006, "{em_missing}");
    // Outliers: in the truth, and far off (EM: outlier_mm), at about the stated rate.
    let ev = &r.header.events.outliers;
    let em_out = ev.iter().filter(|o| o.device.starts_with("EM")).count() as f64 / (3.0 * total("EM1ToEmTracker"));
    eprintln!("outliers: {} in all, EM rate {em_out:.4}", ev.len());
    assert!(ev.iter().any(|o| o.device == "StylusToOpticalTracker"));
    assert!((em_out - s.sensors.em.outlier_probability).abs() < 0.002, "{em_out}");
    let world = World::new(&s, 5);
    let motion = world.instrument().unwrap();
    for o in ev.iter().filter(|o| o.device == "EM1ToEmTracker") {
        let x = r.samples_of("EM1ToEmTracker").find(|x| x.t_true_ns == o.t_true_ns).unwrap();
        let Payload::Pose { matrix, .. } = x.payload else { panic!("an outlier is a pose") };
        let coil = world.coil_poses(&motion.state(x.t_true_ns).frames, x.t_true_ns)[1];
        let off = (world.em_tracker_to_reference.compose(&Pose::from_mat4(&matrix)).t - coil.t).norm();
        assert!(off > 0.8 * s.sensors.em.outlier_mm[0], "{off}");
    }
}

/// EM noise bursts (cautery): σ × burst_noise_factor inside the episodes; the volume: outside
/// it OUT_OF_VOLUME, near its edge the noise grows.
#[test]
fn em_bursts_and_the_volume_edge() {
    let mut s = builtin("nominal");
    s.duration_s = 30.0;
    s.sensors.em.bursts = vec![tiptrack_sim::scenario::Interval { start_s: 10.0, duration_s: 5.0 }];
    let r = simulate(&s, 7);
    let world = World::new(&s, 7);
    let motion = world.instrument().unwrap();
    let (mut quiet, mut burst) = (Vec::new(), Vec::new());
    let mut last: Option<(i64, Vector3<f64>)> = None;
    for x in r.samples_of("EM1ToEmTracker") {
        let Payload::Pose { matrix, .. } = x.payload else { continue };
        let coil = world.coil_poses(&motion.state(x.t_true_ns).frames, x.t_true_ns)[1];
        let res = world.em_tracker_to_reference.compose(&Pose::from_mat4(&matrix)).t - coil.t - world.em_displacement(&coil, x.t_true_ns);
        let _ = last.replace((x.t_true_ns, res));
        let into = if world.em_burst(x.t_true_ns) { &mut burst } else { &mut quiet };
        into.extend(res.iter().copied());
    }
    let ratio = rms(&burst) / rms(&quiet);
    eprintln!("EM noise: quiet {:.3} mm, cautery burst {:.3} mm (×{ratio:.1})", rms(&quiet), rms(&burst));
    assert!((0.14..=0.35).contains(&rms(&quiet)), "Table A: 0.14–0.3 mm");
    assert!((ratio / s.sensors.em.burst_noise_factor - 1.0).abs() < 0.2, "{ratio}");
    // Volume: status outside; noise factor 1 deep inside, 1 + gain at the boundary.
    let v = &s.sensors.em.volume;
    use tiptrack_sim::sensors::em::{edge_factor, inside_by_mm};
    assert!(inside_by_mm(v, &Vector3::new(0.0, 0.0, -300.0)) > 0.0);
    assert!(inside_by_mm(v, &Vector3::new(0.0, 0.0, -600.0)) < 0.0);
    assert!(inside_by_mm(v, &Vector3::new(260.0, 0.0, -300.0)) < 0.0);
    assert_eq!(edge_factor(v, 200.0), 1.0);
    assert!((edge_factor(v, 0.0) - 1.0 - v.edge_noise_gain).abs() < 1e-12);
    // Far from the FG (EM0 at the far end of a steep pivot) the coil leaves the volume.
    let mut far = s.clone();
    far.sensors.em.volume.depth_mm = [50.0, 380.0];
    let r = simulate(&far, 7);
    let oov = r.samples_of("EM0ToEmTracker").filter(|x| matches!(&x.payload, Payload::Invalid { status } if status == "OUT_OF_VOLUME")).count();
    eprintln!("EM0 out of a 380 mm deep volume: {oov} of {}", r.samples_of("EM0ToEmTracker").count());
    assert!(oov > 0);
}

/// A cable jerk: EM2 slips 3 mm along the shaft at 40 s; the header's EM2ToStylus does not know.
#[test]
fn a_cable_jerk_moves_the_coil_and_not_the_calibration() {
    let s = builtin("or-realistic");
    let world = World::new(&s, 1);
    let motion = world.instrument().unwrap();
    let at = |t_s: f64| {
        let t = (t_s * 1e9) as i64;
        let f = motion.state(t).frames;
        (world.coil_poses(&f, t)[2].t - f.em2.t).norm()
    };
    assert!(at(39.9) < 1e-12);
    assert!((at(41.0) - 3.0).abs() < 1e-9, "{}", at(41.0));
    let r = simulate(&Scenario { duration_s: 1.0, ..s }, 1);
    assert_eq!(r.header.events.coil_slips.len(), 1);
    assert_eq!(r.header.events.coil_slips[0].coil, "EM2");
}

/// No oracles: the probe's motion does not depend on the instrument's; it sweeps ±sweep_mm and
/// dwells; its markers are occluded now and then; clutter comes at its rate.
#[test]
fn the_probe_moves_on_its_own_and_clutter_is_reported_in_the_truth() {
    let mut s = builtin("ultrasound");
    assert_eq!(s.sensors.ultrasound.probe_motion, ProbeMotion::Sweep);
    s.sensors.ultrasound.probe_occlusions.per_minute = 6.0;
    let r = simulate(&s, 3);
    let mut other = s.clone();
    other.motion.pivot_deg = 5.0;
    other.motion.random_contacts.per_minute = 0.0;
    other.motion.breathing.amplitude_mm = 0.0;
    let mut same = s.clone();
    same.motion.breathing.amplitude_mm = 0.0;
    let (a, b) = (simulate(&same, 3), simulate(&other, 3));
    assert!(a.truth.iter().zip(&b.truth).all(|(x, y)| x.probe_to_reference == y.probe_to_reference), "the probe ignores the instrument");
    assert!(a.truth.iter().zip(&b.truth).any(|(x, y)| x.tip_mm != y.tip_mm));
    // Sweeps and dwells: elevation (probe z in Reference would mix axes; use the image origin).
    let origins: Vec<Vector3<f64>> = a.truth.iter().map(|t| Pose::from_mat4(&t.probe_to_reference.unwrap()).t).collect();
    let still = origins.windows(2).filter(|w| (w[1] - w[0]).norm() < 1e-6).count() as f64 / origins.len() as f64;
    let span = origins.iter().map(|o| (o - origins[0]).norm()).fold(0.0, f64::max);
    eprintln!("probe: still {:.0} % of the time, moves up to {span:.1} mm", 100.0 * still);
    assert!(still > 0.2 && span > s.sensors.ultrasound.sweep_mm);
    // Probe occlusions: no probe pose inside them.
    let occl = &r.header.events.probe_occlusions_ns;
    assert!(!occl.is_empty());
    assert!(r.samples_of("ProbeToOpticalTracker").all(|x| !occl.iter().any(|iv| iv[0] <= x.t_true_ns && x.t_true_ns < iv[1])));
    // Clutter: about false_positive_probability of the frames, each in the truth.
    let frames = r.samples_of("TipInImage").count().max(1);
    let clutter = r.header.events.us_false_detections_ns.len() as f64 / (60.0 * s.sensors.ultrasound.rate_hz);
    eprintln!("ultrasound: {frames} detections, clutter rate {clutter:.3}");
    assert!((clutter - s.sensors.ultrasound.false_positive_probability).abs() < 0.015, "{clutter}");
}

/// Contacts: the force is k·indentation and the tip advances by F/k (Table C: liver ≈ 1.8 N/mm);
/// the force is not square to the tip (contact_cone_deg).
#[test]
fn contact_pushes_the_tissue_and_the_force_leans() {
    let mut s = builtin("nominal");
    s.motion.random_deflections.per_minute = 0.0;
    s.motion.breathing.amplitude_mm = 0.0;
    s.motion.contacts = vec![tiptrack_sim::scenario::ContactEpisode { start_s: 10.0, ramp_s: 0.3, hold_s: 2.0, force_n: 2.0 }];
    s.motion.random_contacts.per_minute = 0.0;
    let r = simulate(&s, 2);
    let held = &r.truth[1150];
    let f = Vector3::from(held.force_n.unwrap());
    let lean = (-f.z / f.norm()).acos().to_degrees();
    eprintln!("contact: |F| {:.3} N, {lean:.1}° off the tip axis", f.norm());
    assert!((f.norm() - 2.0).abs() < 1e-9 && lean <= s.motion.contact_cone_deg + 1e-9);
    let mut soft = s.clone();
    soft.instrument.tissue_stiffness_n_per_mm = 2.0 * s.instrument.tissue_stiffness_n_per_mm;
    let r2 = simulate(&soft, 2);
    let advance = (Vector3::from(held.tip_mm) - Vector3::from(r2.truth[1150].tip_mm)).norm();
    let expected = 2.0 / s.instrument.tissue_stiffness_n_per_mm - 2.0 / soft.instrument.tissue_stiffness_n_per_mm;
    eprintln!("indentation difference {advance:.3} mm (expected ≈ {expected:.3} mm)");
    assert!((advance - expected).abs() < 0.2 * expected + 0.02, "{advance}");
}

/// Motion: the fulcrum breathes (issue 11: ±1–3 mm at 0.2–0.3 Hz) and the shaft bends slightly
/// under a lateral tip load (w = F d³/3EI: ~0.3 mm at 1 N, 150 mm).
#[test]
fn the_fulcrum_breathes_and_the_shaft_bends_slightly() {
    let s = builtin("nominal");
    let world = World::new(&s, 4);
    let m = world.instrument().unwrap();
    let along: Vec<f64> = (0..6000).map(|k| (m.fulcrum_at(k as f64 * 0.01) - m.fulcrum).norm()).collect();
    let amplitude = along.iter().cloned().fold(0.0, f64::max);
    // Zero crossings of one component give the frequency.
    let y: Vec<f64> = (0..6000).map(|k| (m.fulcrum_at(k as f64 * 0.01) - m.fulcrum).y).collect();
    let crossings = y.windows(2).filter(|w| w[0] < 0.0 && w[1] >= 0.0).count() as f64 / 60.0;
    eprintln!("breathing: ±{amplitude:.2} mm at {crossings:.3} Hz");
    assert!((1.0..=3.0).contains(&amplitude) && (0.2..=0.3).contains(&crossings));
    let mut rigid = s.clone();
    rigid.instrument.shaft_rigidity_n_mm2 = 1e18;
    let (a, b) = (simulate(&s, 4), simulate(&rigid, 4));
    let bend: Vec<f64> = a.truth.iter().zip(&b.truth).map(|(x, y)| (Vector3::from(x.tip_mm) - Vector3::from(y.tip_mm)).norm()).collect();
    let max = bend.iter().cloned().fold(0.0, f64::max);
    eprintln!("shaft bend at the tip: max {max:.3} mm, RMS {:.3} mm", rms(&bend));
    assert!(max > 0.01 && max < 2.0, "{max}");
    // Patient shifts (or-realistic): steps in the truth, 1–5 mm.
    let r = simulate(&builtin("or-realistic"), 9);
    for sh in &r.header.events.patient_shifts {
        let size = Vector3::from(sh.shift_mm).norm();
        assert!((1.0..=5.0).contains(&size), "{size}");
    }
}

/// Old spellings still load with their meaning, with a warning naming the new key; contradictory
/// new values are refused naming the key.
#[test]
fn old_keys_warn_and_bad_new_values_are_refused() {
    let (s, warnings) = Scenario::from_toml_str_with_warnings("[sensors.ultrasound]\nenabled = true\nfollow = true\n").unwrap();
    assert_eq!(s.sensors.ultrasound.probe_motion, ProbeMotion::Follow);
    assert!(warnings.len() == 1 && warnings[0].contains("sensors.ultrasound.probe_motion"), "{warnings:?}");
    let (s, _) = Scenario::from_toml_str_with_warnings("[sensors.ultrasound]\nfollow = false\n").unwrap();
    assert_eq!(s.sensors.ultrasound.probe_motion, ProbeMotion::Fixed);
    assert_eq!(Scenario::from_toml_str(&s.to_toml_string()).unwrap(), s, "the resolved scenario uses the new key");
    for (text, key) in [
        ("[sensors.em.volume]\ndepth_mm = [500.0, 100.0]\n", "sensors.em.volume.depth_mm"),
        ("[sensors.em.volume]\nedge_mm = 400.0\n", "sensors.em.volume.edge_mm"),
        ("[[distortion.sources]]\nweight = -1.0\n", "distortion.sources[0].weight"),
        ("[distortion]\nsources = []\n", "distortion.sources"),
        ("[sensors.optical]\ndepth_ratio = 0.5\n", "sensors.optical.depth_ratio"),
        ("[sensors.optical]\ndropout_probability = 0.7\noutlier_probability = 0.5\n", "sensors.optical.outlier_probability"),
        ("[sensors.em]\nslips = [{ coil = 3 }]\n", "sensors.em.slips[0].coil"),
        ("[calibration]\nhand_eye_deg = 45.0\n", "calibration.hand_eye_deg"),
        ("[motion.breathing]\ndirection = [0.0, 0.0, 0.0]\n", "motion.breathing.direction"),
    ] {
        let e = Scenario::from_toml_str(text).unwrap_err();
        assert!(e.problems().iter().any(|p| p.key == key), "{text}: {e}");
    }
}

#[test]
fn or_realistic_is_deterministic() {
    let s = Scenario { duration_s: 15.0, ..builtin("or-realistic") };
    let (a, b) = (simulate(&s, 11), simulate(&s, 11));
    let bytes = |r: &tiptrack_sim::Recording| {
        let mut out = Vec::new();
        r.write_jsonl(&mut out).unwrap();
        out
    };
    assert_eq!(bytes(&a), bytes(&b));
    assert_ne!(a.samples, simulate(&s, 12).samples);
}

/// Not a bound (shared cores): the cost of `simulate`, printed.
#[test]
fn simulate_timings() {
    for name in ["or-hard", "or-realistic", "or-ndi-rates"] {
        let s = builtin(name);
        let start = std::time::Instant::now();
        for seed in 0..3 {
            std::hint::black_box(simulate(&s, seed));
        }
        eprintln!("simulate({name}, 60 s): {:.1} ms per run (test profile)", start.elapsed().as_secs_f64() / 3.0 * 1e3);
    }
}
