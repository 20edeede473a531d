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

use nalgebra::{Matrix3, Vector3};

use crate::clock::{s_to_ns, schedule, Tick};
use crate::frame::{rot_x, Pose};
use crate::motion::{InstrumentMotion, MoveSequence};
use crate::recording::{Device, Payload, Sample};
use crate::rng::Rng;
use crate::scenario::{ProbeMotion, UltrasoundConfig};
use crate::sensors::sample;
use crate::world::World;

pub const SENSOR: &str = "ultrasound";
pub const DEVICE: &str = "TipInImage";

#[derive(Debug, Clone)]
pub struct Probe {
    /// Orientation of the Image frame in Reference.
    image_axes: Matrix3<f64>,
    /// Image point kept on the followed target: the centre of the image.
    image_centre: Vector3<f64>,
    fixed_target: Vector3<f64>,
    motion: ProbeMotion,
    lag_ns: i64,
    /// Sweep: elevation offset (mm), lateral slide (mm), fan tilt (rad) of the image.
    elevation: MoveSequence,
    slide: MoveSequence,
    tilt: MoveSequence,
    /// The calibration the estimator is given (header `ImageToProbe`).
    pub image_to_probe: Pose,
    /// The real one, off by the calibration error (ground truth).
    pub true_image_to_probe: Pose,
    probe_to_image: Pose,
}

impl Probe {
    pub fn new(cfg: &UltrasoundConfig, motion: &InstrumentMotion, workspace_centre: Vector3<f64>, duration_s: f64, seed: u64) -> Probe {
        let rng = &mut Rng::stream(seed, "sensors.ultrasound.calibration");
        let seq = |name: &str, half: f64| {
            MoveSequence::random(&mut Rng::stream(seed, name), -half, half, cfg.sweep_move_s, cfg.dwell_s, duration_s)
        };
        let a = motion.trocar;
        let (ax, ay, az) = (a.column(0).into_owned(), a.column(1).into_owned(), a.column(2).into_owned());
        // x along the trocar axis, y (depth) across it, z = x × y completes a right-handed frame.
        let image_axes = Matrix3::from_columns(&[az, ay, az.cross(&ay)]);
        debug_assert!((az.cross(&ay) + ax).norm() < 1e-9);
        let image_to_probe = Pose::from_translation_euler_deg(cfg.image_to_probe.translation_mm, cfg.image_to_probe.rotation_deg);
        let true_image_to_probe = Pose::translation(rng.normal3(cfg.calibration_error_mm)).compose(&image_to_probe);
        Probe {
            image_axes,
            image_centre: Vector3::new(0.5 * cfg.image_width_mm, 0.5 * cfg.image_depth_mm, 0.0),
            fixed_target: workspace_centre,
            motion: cfg.probe_motion,
            lag_ns: s_to_ns(cfg.follow_lag_s),
            elevation: seq("sensors.ultrasound.sweep.elevation", cfg.sweep_mm),
            slide: seq("sensors.ultrasound.sweep.slide", 0.2 * cfg.image_width_mm),
            tilt: seq("sensors.ultrasound.sweep.tilt", cfg.tilt_deg.to_radians()),
            probe_to_image: true_image_to_probe.inverse(),
            image_to_probe,
            true_image_to_probe,
        }
    }

    /// ImageToReference at time t.
    pub fn image_to_reference(&self, world: &World, t_ns: i64) -> Pose {
        let t = t_ns as f64 * 1e-9;
        match (self.motion, world.instrument()) {
            (ProbeMotion::Follow, Some(m)) => {
                let target = m.tip_position((t_ns - self.lag_ns).max(0));
                Pose::new(self.image_axes, target - self.image_axes * self.image_centre)
            }
            (ProbeMotion::Sweep, Some(m)) => {
                // Home pose, moved by the patient (the probe rests on them), then swept in image
                // axes: slide along x, elevation along z, fan tilt about the transducer line (x).
                let patient = m.fulcrum_at(t) - m.fulcrum;
                let home = Pose::new(self.image_axes, self.fixed_target + patient - self.image_axes * self.image_centre);
                home.compose(&Pose::new(rot_x(self.tilt.at(t)), Vector3::new(self.slide.at(t), 0.0, self.elevation.at(t))))
            }
            _ => Pose::new(self.image_axes, self.fixed_target - self.image_axes * self.image_centre),
        }
    }

    /// ProbeToReference = ImageToReference ∘ ProbeToImage (the true calibration).
    pub fn probe_to_reference(&self, image_to_reference: &Pose) -> Pose {
        image_to_reference.compose(&self.probe_to_image)
    }
}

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
        let q = probe.image_to_reference(world, t).inverse().apply(&tip);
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
