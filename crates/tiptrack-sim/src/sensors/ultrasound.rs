//! Tracked ultrasound: a probe, tracked by the optical tracker, images a plane; the tip is
//! detected in the image only while it lies inside the beam slab (|elevation| ≤ thickness/2)
//! and within the field of view.
//!
//! `Image` frame: x lateral, y depth (away from the transducer), z elevation (across the beam),
//! mm; the image spans x ∈ [0, width], y ∈ [0, depth]. The image plane contains the trocar axis
//! (an in-plane approach), looking across it, centred on the workspace centre. The probe moves on
//! its own (`probe_motion = "sweep"`): minimum-jerk sweeps across the beam (elevation), slides
//! and fan tilts between random targets, with dwells, and it rides on the breathing patient; it
//! does not know where the tip is. (The old `"follow"` mode, centred on where the true tip was
//! `follow_lag_s` ago, is an oracle kept for old scenarios.) Its markers can be occluded. The
//! detection error is thin in-plane (Table A: 0.5–2 mm) and thick across the beam: the
//! elevation is not measured at all, the tip is anywhere in the slab. Detections are missed, and
//! clutter (reverberations, bright reflectors) is reported instead of the tip now and then.

use nalgebra::Vector3;

use crate::clock::{schedule, Tick};
use crate::recording::{Device, Payload, Sample};
use crate::rng::Rng;
use crate::scenario::UltrasoundConfig;
use crate::sensors::sample;
use crate::world::World;

pub const SENSOR: &str = "ultrasound";
pub const DEVICE: &str = "TipInImage";

pub fn devices(world: &World) -> Vec<Device> {
    vec![Device { device: DEVICE.into(), sensor: SENSOR.into(), kind: "us_tip".into(), rate_hz: world.scenario.sensors.ultrasound.rate_hz }]
}

pub fn ticks(world: &World, seed: u64) -> Vec<Tick> {
    let u = &world.scenario.sensors.ultrasound;
    schedule(u.rate_hz, &u.clock, &u.latency, world.duration_ns, &mut Rng::stream(seed, "sensors.ultrasound.clock"))
}

/// Is the image point `q` inside the beam slab and the field of view?
pub fn visible(cfg: &UltrasoundConfig, q: &Vector3<f64>) -> bool {
    q.z.abs() <= 0.5 * cfg.slab_thickness_mm && (0.0..=cfg.image_width_mm).contains(&q.x) && (0.0..=cfg.image_depth_mm).contains(&q.y)
}

pub fn measure(world: &World, ticks: &[Tick], seed: u64, false_detections: &mut Vec<i64>) -> Vec<Sample> {
    let mut rng = Rng::stream(seed, "sensors.ultrasound.noise");
    let mut clutter = Rng::stream(seed, "sensors.ultrasound.clutter");
    let (Some(probe), Some(motion)) = (&world.probe, world.instrument()) else { return Vec::new() };
    let cfg = &world.scenario.sensors.ultrasound;
    let mut out = Vec::new();
    for tick in ticks {
        let t = tick.t_true_ns;
        let tip = motion.tip_position(t);
        let q = probe.image_to_reference(world.instrument(), t).inverse().apply(&tip);
        // Draw the detection and the noise every frame so that the stream does not depend on
        // which frames happened to see the tip.
        let detected = rng.uniform() < cfg.detection_probability;
        let (nx, ny) = (rng.normal() * cfg.in_plane_noise_mm, rng.normal() * cfg.in_plane_noise_mm);
        let (c, cx, cy) = (clutter.uniform(), clutter.uniform(), clutter.uniform());
        if c < cfg.false_positive_probability {
            out.push(sample(DEVICE, SENSOR, tick, Payload::UsTip { position_mm: [cx * cfg.image_width_mm, cy * cfg.image_depth_mm] }));
            false_detections.push(t);
        } else if detected && visible(cfg, &q) {
            out.push(sample(DEVICE, SENSOR, tick, Payload::UsTip { position_mm: [q.x + nx, q.y + ny] }));
        }
    }
    out
}
