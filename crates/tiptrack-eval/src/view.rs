//! A simulated session split the way a real system meets it: what the estimator may see (a
//! configuration with datasheet noise figures and the calibrations *as measured*, and the samples
//! with their sensor timestamps and arrival times) and the truth (truth lines, `t_true_ns`, the
//! scenario, the seed, the events), which stays here, on the evaluation's side.
//!
//! [`config_for`] is the configuration a user would write for the session (`tiptrack simulate
//! --config-out`); [`inputs`] is what their PlusServer would send, quantised as the wire
//! quantises it (OpenIGTLink TRANSFORMs carry float32), so that `tiptrack replay --config` and
//! `tiptrack serve --replay --config` see the same numbers. The functions that read the truth
//! ([`with_true_clocks`], [`matched_config`]) are named yardsticks, never defaults.

use tiptrack_estimator::{Estimator, EstimatorConfig, FlexibleSegment, Mat4, Sample, SensorConfig, SensorKind, IDENTITY};
use tiptrack_sim::clock::clock_of;
use tiptrack_sim::{Payload, Pose, Recording};

pub const STYLUS: &str = "StylusToOpticalTracker";
pub const PROBE: &str = "ProbeToOpticalTracker";
pub const EM2: &str = "EM2ToEmTracker";
pub const EM0: &str = "EM0ToEmTracker";
pub const EM1: &str = "EM1ToEmTracker";
pub const US_TIP: &str = "TipInImage";

/// Process noise for a hand-guided instrument, mm²/s³ per axis (minimum-jerk moves, not white
/// acceleration), and the user's default (`tiptrack_estimator::config::default_q`): one figure.
/// Chosen from {1e3, 3e3, 1e4} over the eight built-in rooms and five of our own (faster moves, a
/// longer tool, a 25 s blackout, two metal objects, a 30/60 Hz pair; 20 runs, seeds 201–220):
/// `tiptrack`'s RMSE was lowest at 3e3 in 10 of 13; 1e3 left the fast room 17.7× overconfident
/// (ANEES; 11.9 at 3e3, 5.6 at 1e4) and 1e4 made the others underconfident (ANEES 0.9–1.7 of 3).
/// A fixed q is a compromise between slow and fast hands; an online q is the way past it.
pub const INSTRUMENT_Q_MM2_S3: f64 = 3.0e3;

/// Reorder windows: PLUS on the same machine delivers optical and EM within tens of ms; tracked
/// ultrasound needs ~150 (sensor-parameters.md: 82 ms temporal offset measured, plus processing).
const TRACKER_LATENCY_MAX_MS: f64 = 100.0;
const US_LATENCY_MAX_MS: f64 = 200.0;

/// One sample for the estimator: sensor index, its timestamp, its arrival, what it says.
#[derive(Debug, Clone, PartialEq)]
pub struct Input {
    pub sensor: usize,
    pub t_sensor_ns: i64,
    pub t_arrival_ns: i64,
    pub sample: Sample,
}

fn f32_matrix(m: &Mat4) -> Mat4 {
    // As an OpenIGTLink TRANSFORM carries it (12 float32; the bottom row is implied).
    let mut out = IDENTITY;
    for i in 0..3 {
        for j in 0..4 {
            out[i][j] = m[i][j] as f32 as f64;
        }
    }
    out
}

fn translation(p: [f64; 3]) -> Mat4 {
    let mut m = IDENTITY;
    for (i, v) in p.iter().enumerate() {
        m[i][3] = *v;
    }
    m
}

/// The configuration a user would have for `rec`: from its devices and its calibration frames
/// (as measured), datasheet noise figures, clocks found online. Reads no truth.
pub fn config_for(rec: &Recording) -> EstimatorConfig {
    let h = &rec.header;
    let has = |d: &str| h.devices.iter().any(|x| x.device == d);
    let frame = |f: &str| h.frames.get(f).map(Pose::from_mat4);
    let rate = |d: &str| h.devices.iter().find(|x| x.device == d).map_or(20.0, |x| x.rate_hz);
    // Three missed frames mark a sensor stale.
    let stale = |d: &str| (3000.0 / rate(d)).max(100.0);
    let optical_to_ref = frame("OpticalTrackerToReference").unwrap_or_else(Pose::identity);
    let tip_to_stylus = frame("TipToStylus");
    let mut sensors = Vec::new();
    if let (true, Some(tip)) = (has(STYLUS), tip_to_stylus) {
        let mut s = SensorConfig::new("optical", STYLUS, SensorKind::Optical);
        s.tip_offset_mm = tip.t.into();
        // The tool file's marker radius, and the pivot calibration's stated σ.
        s.marker_radius_mm = h.tools.get(STYLUS).map(|t| t.marker_radius_mm);
        s.tip_offset_sd_mm = h.frame_sd.get("TipToStylus").map(|c| c.translation_mm);
        s.to_reference = optical_to_ref.to_mat4();
        s.stale_timeout_ms = stale(STYLUS);
        s.latency_max_ms = TRACKER_LATENCY_MAX_MS;
        sensors.push(s);
    }
    if let (true, Some(em_to_ref)) = (has(EM2), frame("EmTrackerToReference")) {
        let mut s = SensorConfig::new("em2", EM2, SensorKind::Em);
        // The tip in the coil's frame with the tip straight (zero without the calibrations).
        if let (Some(e), Some(t)) = (frame("EM2ToStylus"), tip_to_stylus) {
            s.tip_offset_mm = e.inverse().compose(&t).t.into();
        }
        s.to_reference = em_to_ref.to_mat4();
        s.dof = rec.samples.iter().find(|x| x.device == EM2).and_then(|x| match x.payload {
            Payload::Pose { dof, .. } => Some(dof),
            _ => None,
        });
        s.stale_timeout_ms = stale(EM2);
        s.latency_max_ms = TRACKER_LATENCY_MAX_MS;
        // Its clock read from EM0, the shaft coil rigid with the marker: a flexing tip cannot
        // pass for a time shift.
        let optical = sensors.iter().any(|s: &SensorConfig| s.kind == SensorKind::Optical);
        if let (true, true, Some(em0)) = (has(EM0), optical, frame("EM0ToStylus")) {
            s.clock_via = Some(EM0.into());
            s.clock_via_offset_mm = Some(em0.t.into());
            // And from its axis as the hand-eye calibration puts it on the optical tool.
            s.clock_axis = Some(em0.r.column(2).normalize().into());
        }
        // The shaft coils where the calibrations put them on the optical tool (methods patent,
        // tiptrack learn the field from them).
        if optical {
            for (device, calibration) in [(EM0, "EM0ToStylus"), (EM1, "EM1ToStylus")] {
                if let (true, Some(c)) = (has(device), frame(calibration)) {
                    let dof = rec.samples.iter().find(|x| x.device == device).and_then(|x| match x.payload {
                        Payload::Pose { dof, .. } => Some(dof),
                        _ => None,
                    });
                    s.shaft_coils.push(tiptrack_estimator::ShaftCoil { device: device.into(), offset_mm: c.t.into(), dof });
                }
            }
        }
        // The flexible segment from the tool's calibrations as measured: its base is the end of
        // the rigid shaft (pivot-calibrated), it reaches the straight tip, and EM2 sits on it at
        // its straight distance from the base (at most the segment: EM2 at the tip measures a
        // hair longer or shorter than the tip by the calibrations' errors).
        if let (true, Some(end), Some(tip), Some(em2)) = (optical, frame("RigidEndToStylus"), tip_to_stylus, frame("EM2ToStylus")) {
            let length = (tip.t - end.t).norm();
            let coil = (em2.t - end.t).norm().min(length);
            // The shaft's axis from its two ends (pivot-calibrated, a shaft's length apart).
            let axis_from_mm = frame("ShaftToStylus").map(|a| a.t.into());
            s.flexible = Some(FlexibleSegment { base_mm: end.t.into(), length_mm: length, tip_beyond_mm: 0.0, coil_arc_mm: Some(coil), axis_from_mm });
        }
        sensors.push(s);
    }
    if let (true, true, Some(i2p)) = (has(US_TIP), has(PROBE), frame("ImageToProbe")) {
        let mut s = SensorConfig::new("us", US_TIP, SensorKind::Us);
        s.probe_device = Some(PROBE.into());
        s.image_to_probe = Some(i2p.to_mat4());
        s.to_reference = optical_to_ref.to_mat4();
        // Detections come only while the tip is in the image: staleness by the image rate.
        s.stale_timeout_ms = stale(US_TIP);
        s.latency_max_ms = US_LATENCY_MAX_MS;
        sensors.push(s);
    }
    for d in h.devices.iter().filter(|d| d.kind == "acoustic") {
        // Fewer than 4 beacons, or all in one plane, cannot fix the tip and the speed of sound:
        // the estimator refuses them (config.rs), and a user would leave the device out.
        let usable = |a: &&tiptrack_sim::recording::AcousticSetup| a.beacons_mm.len() >= 4 && tiptrack_estimator::config::beacons_span_space(&a.beacons_mm);
        let Some(setup) = h.acoustic.get(&d.device).filter(usable) else { continue };
        let mut s = SensorConfig::new(&d.sensor, &d.device, SensorKind::Acoustic);
        // The beacons as registered (in Reference) with the registration's stated σ: what the
        // user measured. The range noise and the speed of sound's spread are the datasheet's
        // (datasheet.rs), not the simulator's.
        s.beacons_mm = setup.beacons_mm.clone();
        s.beacon_sd_mm = Some(setup.beacon_sd_mm);
        s.stale_timeout_ms = (3000.0 / d.rate_hz).max(100.0);
        s.latency_max_ms = TRACKER_LATENCY_MAX_MS;
        sensors.push(s);
    }
    for d in h.devices.iter().filter(|d| d.kind == "position") {
        let mut s = SensorConfig::new(&d.sensor, &d.device, SensorKind::Position);
        s.stale_timeout_ms = (3000.0 / d.rate_hz).max(100.0);
        s.latency_max_ms = TRACKER_LATENCY_MAX_MS;
        sensors.push(s);
    }
    let mut c = EstimatorConfig::with_sensors(sensors);
    c.process_noise = INSTRUMENT_Q_MM2_S3;
    // A position sensor is the reference clock when there is no optical tracker.
    if !c.sensors.iter().any(|s| s.kind == SensorKind::Optical) {
        c.clock_reference = c.sensors.iter().find(|s| s.kind == SensorKind::Position).map(|s| s.name.clone());
        if let Some(r) = &c.clock_reference {
            for s in c.sensors.iter_mut().filter(|s| &s.name != r && s.kind == SensorKind::Position) {
                s.clock = Some(tiptrack_estimator::ClockMode::Online);
            }
        }
    }
    c
}

/// The samples of `rec` for the sensors of `config`, in arrival order, as the wire delivers them.
/// Samples of devices the configuration does not name are not delivered.
pub fn inputs(rec: &Recording, config: &EstimatorConfig) -> Vec<Input> {
    let find = |d: &str| config.sensors.iter().position(|s| s.device == d);
    let via = |d: &str| config.sensors.iter().position(|s| s.clock_via.as_deref() == Some(d));
    let probe = |d: &str| config.sensors.iter().position(|s| s.probe_device.as_deref() == Some(d));
    let coil = |d: &str| config.sensors.iter().enumerate().find_map(|(i, s)| s.shaft_coils.iter().position(|c| c.device == d).map(|j| (i, j)));
    let mut out = Vec::with_capacity(rec.samples.len());
    for s in &rec.samples {
        let (sensor, sample) = match (&s.payload, find(&s.device)) {
            (Payload::Pose { matrix, .. }, Some(i)) => (i, Sample::Pose { matrix: f32_matrix(matrix) }),
            (Payload::Position { position_mm }, Some(i)) => (i, Sample::Pose { matrix: f32_matrix(&translation(*position_mm)) }),
            // A SENSOR message's values (float64), NaN for a beacon that did not answer.
            (Payload::Ranges { ranges_mm }, Some(i)) => (i, Sample::Ranges { mm: ranges_mm.iter().map(|r| r.unwrap_or(f64::NAN)).collect() }),
            (Payload::UsTip { position_mm }, Some(i)) => {
                (i, Sample::Pose { matrix: f32_matrix(&translation([position_mm[0], position_mm[1], 0.0])) })
            }
            (Payload::Pose { matrix, .. }, None) => match (coil(&s.device), via(&s.device), probe(&s.device)) {
                // A shaft coil that is also the clock_via informs the clock through the estimator.
                (Some((i, index)), _, _) => (i, Sample::ShaftCoil { index, matrix: f32_matrix(matrix) }),
                (None, Some(i), _) => (i, Sample::ClockVia { matrix: f32_matrix(matrix) }),
                (None, None, Some(i)) => (i, Sample::Probe { matrix: f32_matrix(matrix) }),
                _ => continue,
            },
            _ => continue,
        };
        out.push(Input { sensor, t_sensor_ns: s.t_sensor_ns, t_arrival_ns: s.t_arrival_ns, sample });
    }
    out
}

/// `inputs` through `est` as `serve --replay` runs them without the transport, an output every
/// `period_ns` of arrival time on the way (the loop `tiptrack bench`'s replay_estimator row and
/// the `replay_cost` example time). With `each`, every input's own time in µs (its sample and
/// the outputs due before it): the tail a live service's latency carries.
pub fn drive(est: &mut Estimator, inputs: &[Input], period_ns: i64, mut each: Option<&mut Vec<f64>>) {
    let mut next = inputs.first().map_or(0, |i| i.t_arrival_ns) + period_ns;
    for x in inputs {
        let t0 = each.is_some().then(std::time::Instant::now);
        while next < x.t_arrival_ns {
            std::hint::black_box(est.output(next));
            next += period_ns;
        }
        est.on_sample(x.sensor, x.t_sensor_ns, x.t_arrival_ns, &x.sample);
        if let (Some(e), Some(t0)) = (each.as_deref_mut(), t0) {
            e.push(t0.elapsed().as_secs_f64() * 1e6);
        }
    }
}

/// The session as a rigid tool carrying one EM coil — a Polaris marker and one Aurora sensor on
/// the same tool, as most real recordings are: the EM sensor is EM1 (on the rigid shaft), its tip
/// offset the measured calibrations' (EM1ToStylus⁻¹ · TipToStylus), no shaft coils, its clock read
/// from its own tip. Reads no truth. Unchanged without EM1 or its calibration.
pub fn rigid(mut config: EstimatorConfig, rec: &Recording) -> EstimatorConfig {
    let frame = |f: &str| rec.header.frames.get(f).map(Pose::from_mat4);
    let (Some(e1), Some(tip)) = (frame("EM1ToStylus"), frame("TipToStylus")) else { return config };
    if !rec.header.devices.iter().any(|d| d.device == EM1) {
        return config;
    }
    for s in config.sensors.iter_mut().filter(|s| s.kind == SensorKind::Em) {
        s.name = "em1".into();
        s.device = EM1.into();
        s.tip_offset_mm = e1.inverse().compose(&tip).t.into();
        s.shaft_coils.clear();
        s.flexible = None;
        s.clock_via = None;
        s.clock_via_offset_mm = None;
        s.clock_axis = Some(e1.r.column(2).normalize().into());
        s.dof = rec.samples.iter().find(|x| x.device == EM1).and_then(|x| match x.payload {
            Payload::Pose { dof, .. } => Some(dof),
            _ => None,
        });
    }
    config
}

/// Truth: the simulator's clock of a sensor of the configuration (by kind; a position sensor
/// by name).
pub fn true_clock(rec: &Recording, kind: SensorKind, name: &str) -> tiptrack_core::Clock {
    let sc = &rec.header.scenario.sensors;
    match kind {
        // The simulator has no patient reference marker; one would be on the optical tracker.
        SensorKind::Optical | SensorKind::Reference => clock_of(&sc.optical.clock),
        SensorKind::Em => clock_of(&sc.em.clock),
        SensorKind::Us => clock_of(&sc.ultrasound.clock),
        SensorKind::Force => clock_of(&sc.force.clock),
        SensorKind::Position => sc.position.iter().find(|p| p.name == name).map_or(tiptrack_core::Clock::REFERENCE, |p| clock_of(&p.clock)),
        SensorKind::Acoustic => sc.acoustic.iter().find(|p| p.name == name).map_or(tiptrack_core::Clock::REFERENCE, |p| clock_of(&p.clock)),
    }
}

/// Truth: the clock of sensor `name` of `rec`'s own configuration (config_for).
pub fn true_clock_of(rec: &Recording, name: &str) -> tiptrack_core::Clock {
    let c = config_for(rec);
    let r = rigid(c.clone(), rec);
    let kind = c.sensors.iter().chain(&r.sensors).find(|s| s.name == name).map_or(SensorKind::Position, |s| s.kind);
    true_clock(rec, kind, name)
}

/// Yardstick (reads the truth): every sensor's clock configured to the simulator's true offset
/// and drift.
pub fn with_true_clocks(mut config: EstimatorConfig, rec: &Recording) -> EstimatorConfig {
    for s in &mut config.sensors {
        let clock = true_clock(rec, s.kind, &s.name);
        s.clock = Some(tiptrack_estimator::ClockMode::Configured);
        s.clock_offset_ms = Some(clock.offset_ns as f64 * 1e-6);
        s.clock_drift_ppm = Some(clock.drift * 1e6);
        s.clock_via = None;
        s.clock_via_offset_mm = None;
    }
    config
}

/// Every clock taken as the reference clock (what ignoring the clocks costs).
pub fn with_reference_clocks(mut config: EstimatorConfig) -> EstimatorConfig {
    for s in &mut config.sensors {
        s.clock = Some(tiptrack_estimator::ClockMode::Configured);
        s.clock_offset_ms = None;
        s.clock_drift_ppm = None;
        s.clock_via = None;
        s.clock_via_offset_mm = None;
    }
    config
}

/// The linear-Gaussian check (reads the truth): a point-target scenario's exact model — its
/// process noise and each position sensor's noise — so that consistency of the filter itself is
/// what is tested. Only for the `point` motion model (`async-linear`), and only when asked for
/// (`Options::matched`, `tiptrack montecarlo --matched`): a yardstick, not the default.
pub fn matched_config(mut config: EstimatorConfig, rec: &Recording) -> EstimatorConfig {
    let sc = &rec.header.scenario;
    if sc.motion.model != tiptrack_sim::scenario::MotionModel::Point {
        return config;
    }
    config.process_noise = sc.point.q_mm2_s3;
    // Its exact q is known: nothing to find online.
    config.adaptive_process_noise = false;
    // The check counts every refusal: no gate (a consistent sensor loses 1 in 10⁴ to it).
    config.gate_probability = 0.0;
    for s in config.sensors.iter_mut().filter(|s| s.kind == SensorKind::Position) {
        if let Some(p) = sc.sensors.position.iter().find(|p| p.name == s.name) {
            s.noise_mm = Some(p.noise_mm);
            // A window that covers every delay: nothing is refused for lateness.
            s.latency_max_ms = p.latency.max_ms + 20.0;
        }
    }
    config
}

/// Yardstick (reads the truth): `rec` with the true EM distortion taken off every coil's reported
/// position — what the `oracle` row runs `tiptrack` on (issue 12: how much of the gap is the
/// method's). The distortion's turn of the coil axis stays (the truth does not record it), and
/// the noise, outliers and calibration errors stay: only the field's bias is known.
pub fn oracle(rec: &Recording) -> Recording {
    let em_to_ref = rec.header.events.true_frames.get("EmTrackerToReference").or_else(|| rec.header.frames.get("EmTrackerToReference"));
    let Some(em_to_ref) = em_to_ref.map(Pose::from_mat4) else { return rec.clone() };
    let ref_to_em = em_to_ref.r.transpose();
    let truth = &rec.truth;
    // The true distortion (Reference axes) of coil k at t, linear between truth instants.
    let distortion = |k: usize, t: i64| -> Option<nalgebra::Vector3<f64>> {
        let i = truth.partition_point(|s| s.t_ns < t);
        let b = truth.get(i)?;
        let db = nalgebra::Vector3::from(b.em_distortion_mm?[k]);
        let Some(a) = i.checked_sub(1).and_then(|j| truth.get(j)) else { return Some(db) };
        let da = nalgebra::Vector3::from(a.em_distortion_mm?[k]);
        let w = if b.t_ns > a.t_ns { (t - a.t_ns) as f64 / (b.t_ns - a.t_ns) as f64 } else { 1.0 };
        Some(da * (1.0 - w) + db * w)
    };
    let mut out = rec.clone();
    for s in &mut out.samples {
        let Some(k) = [EM0, EM1, EM2].iter().position(|d| *d == s.device) else { continue };
        let Payload::Pose { matrix, .. } = &mut s.payload else { continue };
        let Some(d) = distortion(k, s.t_true_ns) else { continue };
        let d_em = ref_to_em * d;
        for (i, row) in matrix.iter_mut().enumerate().take(3) {
            row[3] -= d_em[i];
        }
    }
    out
}
