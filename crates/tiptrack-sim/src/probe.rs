//! The tracked ultrasound probe: where its image plane is at each instant (sensors/ultrasound.rs
//! measures what the image shows). It moves on its own (`probe_motion = "sweep"`): minimum-jerk
//! sweeps across the beam, slides and fan tilts between random targets, with dwells, riding on
//! the breathing patient; `"follow"` (an oracle kept for old scenarios) centres the image on where
//! the true tip was `follow_lag_s` ago; `"fixed"` keeps it still.

use nalgebra::{Matrix3, Vector3};

use crate::clock::s_to_ns;
use crate::frame::{rot_x, Pose};
use crate::motion::{InstrumentMotion, MoveSequence};
use crate::rng::Rng;
use crate::scenario::{ProbeMotion, UltrasoundConfig};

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
    pub fn image_to_reference(&self, instrument: Option<&InstrumentMotion>, t_ns: i64) -> Pose {
        let t = t_ns as f64 * 1e-9;
        match (self.motion, instrument) {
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

