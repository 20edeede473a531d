//! tiptrack-sim: a simulated operating room with ground truth.
//!
//! An instrument (rigid shaft, flexible tip, marker body on the handle, EM coils EM0/EM1/EM2,
//! tip force sensor; the instrument of US 2013/0030286 FIG. 2) moves through a trocar. An
//! optical tracker, an EM tracker with a distorted field, a tracked ultrasound probe, the
//! force sensor and acoustic range sensors (a transducer at the tip, beacons around) observe it,
//! each at its own rate, with its own clock and latency. The result is a [`Recording`]: every
//! message as it would arrive, sorted by arrival, plus the ground truth.
//!
//! Everything is a deterministic function of the scenario and the seed:
//! ```
//! let scenario = tiptrack_sim::Scenario::builtin("nominal").unwrap();
//! let a = tiptrack_sim::simulate(&scenario, 7);
//! let b = tiptrack_sim::simulate(&scenario, 7);
//! assert_eq!(a, b);
//! ```

pub mod calibration;
pub mod clock;
pub mod distortion;
pub mod error;
pub mod field;
pub mod frame;
pub mod instrument;
pub mod motion;
pub mod probe;
pub mod recording;
pub mod rng;
pub mod scenario;
pub mod sensors;
pub mod smooth_field;
pub mod world;

use std::collections::BTreeMap;

pub use error::{Problem, SimError};
pub use frame::{Mat4, Pose};
pub use recording::{Header, Payload, Recording, Sample, Truth};
pub use scenario::Scenario;
pub use world::World;

use clock::Tick;
use recording::{ContactEvent, DeflectionEvent, Events};
use sensors::{acoustic, em, force, optical, position, ultrasound};

/// Simulate one run of `scenario` from `seed`. The scenario is assumed valid (as returned by
/// `Scenario::builtin` / `from_toml_str`); call `Scenario::validate` on one built by hand.
pub fn simulate(scenario: &Scenario, seed: u64) -> Recording {
    let mut world = World::new(scenario, seed);
    let s = &scenario.sensors;

    // 1. When every sensor samples (independent of what it sees).
    let optical_ticks = if s.optical.enabled { optical::ticks(&world, seed) } else { Vec::new() };
    let em_ticks = if s.em.enabled { em::ticks(&world, seed) } else { Vec::new() };
    let us_ticks = if world.probe.is_some() { ultrasound::ticks(&world, seed) } else { Vec::new() };
    let force_ticks = if s.force.enabled { force::ticks(&world, seed) } else { Vec::new() };
    let position_ticks: Vec<Vec<Tick>> = s.position.iter().map(|p| position::ticks(&world, p, seed)).collect();
    let acoustic_ticks: Vec<Vec<Tick>> = s.acoustic.iter().map(|a| acoustic::ticks(&world, a, seed)).collect();
    let truth_times = world.truth_times();

    // 2. The point target is drawn exactly at every instant anyone looks at it.
    if scenario.motion.model == scenario::MotionModel::Point {
        let mut times = truth_times.clone();
        times.extend(position_ticks.iter().flatten().map(|t| t.t_true_ns));
        times.extend(acoustic_ticks.iter().flatten().map(|t| t.t_true_ns));
        world.attach_point(times, seed);
    }

    // 3. What each sensor reports.
    let capacity = 2 * optical_ticks.len() + 3 * em_ticks.len() + us_ticks.len() + force_ticks.len() + position_ticks.iter().map(Vec::len).sum::<usize>()
        + acoustic_ticks.iter().map(Vec::len).sum::<usize>();
    let mut samples = Vec::with_capacity(capacity);
    let mut outliers = Vec::new();
    samples.extend(optical::measure(&world, &optical_ticks, seed, &mut outliers));
    samples.extend(em::measure(&world, &em_ticks, seed, &mut outliers));
    let mut false_detections = Vec::new();
    samples.extend(ultrasound::measure(&world, &us_ticks, seed, &mut false_detections));
    samples.extend(force::measure(&world, &force_ticks, seed));
    for (cfg, ticks) in s.position.iter().zip(&position_ticks) {
        samples.extend(position::measure(&world, cfg, ticks, seed));
    }
    let mut acoustic_setups = BTreeMap::new();
    let mut acoustic_truths = BTreeMap::new();
    for (cfg, ticks) in s.acoustic.iter().zip(&acoustic_ticks) {
        let session = acoustic::session(&world, cfg, seed);
        let mut multipath = Vec::new();
        samples.extend(acoustic::measure(&world, cfg, &session, ticks, seed, &mut multipath));
        acoustic_setups.insert(cfg.device_name(), acoustic::setup(cfg, &session));
        acoustic_truths.insert(cfg.device_name(), acoustic::truth(cfg, &session, multipath));
    }
    let samples = sort_by_arrival(samples);

    let truth = truth_times.iter().map(|&t| world.truth(t)).collect();
    let mut header = header(&world, seed);
    outliers.sort_by(|a, b| (a.t_true_ns, &a.device).cmp(&(b.t_true_ns, &b.device)));
    header.events.outliers = outliers;
    header.events.us_false_detections_ns = false_detections;
    header.acoustic = acoustic_setups;
    header.events.acoustic = acoustic_truths;
    Recording { header, samples, truth }
}

/// Messages by arrival; ties keep the order in which they were produced (a fixed sensor order,
/// then each sensor's own sending order). Sorts small integer keys and moves each message once.
fn sort_by_arrival(samples: Vec<Sample>) -> Vec<Sample> {
    let mut keys: Vec<(i64, usize)> = samples.iter().enumerate().map(|(k, s)| (s.t_arrival_ns, k)).collect();
    keys.sort_unstable();
    let mut slots: Vec<Option<Sample>> = samples.into_iter().map(Some).collect();
    keys.into_iter().map(|(_, k)| slots[k].take().expect("each message is placed once")).collect()
}

fn header(world: &World, seed: u64) -> Header {
    let sc = &world.scenario;
    // True frames; the header gets them as measured (calibration.rs), the truth keeps them.
    let mut true_frames: Vec<(String, Pose)> =
        vec![("EmTrackerToReference".into(), world.em_tracker_to_reference), ("OpticalTrackerToReference".into(), Pose::identity())];
    let mut frames = BTreeMap::new();
    let mut events = Events::default();
    if let Some(probe) = &world.probe {
        // The ultrasound calibration keeps its convention: the stated one is the measurement.
        frames.insert("ImageToProbe".to_string(), probe.image_to_probe.to_mat4());
        events.image_to_probe = Some(probe.true_image_to_probe.to_mat4());
        events.true_frames.insert("ImageToProbe".to_string(), probe.true_image_to_probe.to_mat4());
    }
    let ns = |s: f64| clock::s_to_ns(s);
    if let Some(m) = world.instrument() {
        true_frames.extend(m.geometry.calibrations().into_iter().map(|(n, p)| (n.to_string(), p)));
    }
    // Point scenarios have nothing to calibrate: their frames stay exact (async-linear unchanged).
    let calibrated = world.instrument().is_some();
    let mut frame_sd = BTreeMap::new();
    for (name, truth) in &true_frames {
        let given = if calibrated { calibration::measured(&sc.calibration, name, truth, seed) } else { *truth };
        frames.insert(name.clone(), given.to_mat4());
        if calibrated {
            events.true_frames.insert(name.clone(), truth.to_mat4());
            if let Some(sd) = calibration::stated_sd(&sc.calibration, name) {
                frame_sd.insert(name.clone(), sd);
            }
        }
    }
    if world.probe.is_some() {
        // Its error is N(0, calibration_error_mm²) per axis (probe.rs).
        let sd = sc.sensors.ultrasound.calibration_error_mm;
        frame_sd.insert("ImageToProbe".to_string(), recording::FrameSd { translation_mm: sd, rotation_deg: 0.0 });
    }
    let mut tools = BTreeMap::new();
    if world.instrument().is_some() && sc.sensors.optical.enabled {
        tools.insert(optical::STYLUS.to_string(), recording::ToolDefinition { marker_radius_mm: instrument::marker_rms_radius(sc.instrument.marker_radius_mm) });
    }
    if let Some(m) = world.instrument() {
        events.deflections = m
            .deflections
            .iter()
            .map(|d| DeflectionEvent {
                start_ns: ns(d.envelope.rise0),
                end_ns: ns(d.envelope.fall1),
                angle_deg: d.angle_rad.to_degrees(),
                plane_deg: d.plane_rad.to_degrees(),
                cause: if d.steer { "steer" } else { "contact" }.into(),
            })
            .collect();
        events.contacts = m
            .contacts
            .iter()
            .map(|c| ContactEvent { start_ns: ns(c.envelope.rise0), end_ns: ns(c.envelope.fall1), force_n: c.force_n })
            .collect();
        events.occlusions_ns = world.occlusions.clone();
        events.metal_ns = sc.distortion.metal.iter().map(|m| [ns(m.appear_s), ns(m.disappear_s)]).collect();
        events.em_bursts_ns = world.em_bursts.clone();
        events.probe_occlusions_ns = world.probe_occlusions.clone();
        events.patient_shifts = m
            .shifts
            .iter()
            .map(|s| recording::ShiftEvent { start_ns: ns(s.t0), end_ns: ns(s.t1), shift_mm: [s.by.x, s.by.y, s.by.z] })
            .collect();
        events.coil_slips = world
            .slips
            .iter()
            .map(|sl| recording::SlipEvent {
                coil: format!("EM{}", sl.coil),
                start_ns: ns(sl.at_s),
                end_ns: ns(sl.at_s + sl.duration_s),
                shift_mm: sl.shift_mm,
            })
            .collect();
    }
    let mut devices = Vec::new();
    if sc.sensors.optical.enabled && world.instrument().is_some() {
        devices.extend(optical::devices(world));
    }
    if sc.sensors.em.enabled && world.instrument().is_some() {
        devices.extend(em::devices(world));
    }
    if world.probe.is_some() {
        devices.extend(ultrasound::devices(world));
    }
    if sc.sensors.force.enabled && world.instrument().is_some() {
        devices.extend(force::devices(world));
    }
    devices.extend(position::devices(world));
    devices.extend(acoustic::devices(world));
    Header {
        format: recording::FORMAT.into(),
        version: recording::VERSION,
        scenario: sc.clone(),
        seed,
        frames,
        frame_sd,
        tools,
        devices,
        acoustic: BTreeMap::new(),
        events,
    }
}
