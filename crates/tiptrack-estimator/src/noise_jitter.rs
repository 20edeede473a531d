//! A sensor's white noise found from its own poses as they arrive, in place of the datasheet's.
//!
//! The datasheet's figure is a volume's accuracy: jitter and the systematic error together. A
//! filter's R is for what differs from one sample to the next: the jitter, which a tracker's
//! stream shows (calib/jitter.rs `OnlineJitter`: each pose against the cubic through its
//! neighbours, a robust σ over the last ~400 windows). A bench Polaris jitters 0.015 mm against
//! the datasheet's 0.14; an Aurora coil ~0.2 against 0.28: with the datasheet's R the tracks
//! lag and state twice the error they make (docs/results.md session 21). What a systematic error
//! adds is a bias, which the EM's map learns against the optical, or a calibration states.
//!
//! Only the figures the configuration leaves to the datasheet are measured (a configured
//! `noise_mm`, e.g. from `tiptrack calibrate jitter`, is the user's and stays); a measured one
//! below a quarter of the datasheet's is not taken (a tracker that smooths its output shows less
//! jitter than its noise: its errors are correlated in time, the same floor as `tiptrack
//! dropout-test`'s).

use nalgebra::Matrix4;
use serde::Serialize;
use tiptrack_core::calib::OnlineJitter;
use tiptrack_core::Nanos;

use crate::config::{Mat4, SensorConfig, SensorKind};
use crate::datasheet;

/// A measured figure below this share of the datasheet's is raised to it.
pub const FLOOR: f64 = 0.25;

/// The white noise figures in use: position σ per axis (mm), orientation σ per axis (degrees).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct WhiteNoise {
    pub noise_mm: f64,
    pub orientation_noise_deg: f64,
}

/// A sensor's white noise in its status: the figures in use, and whether they were measured
/// (false: the datasheet's, until ~60 windows of its poses have come).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct NoiseStatus {
    pub noise_mm: f64,
    pub orientation_noise_deg: f64,
    pub measured: bool,
}

pub(crate) struct SensorJitter {
    online: OnlineJitter,
    /// The datasheet's figures, for the measured ones not configured (`None`: configured, kept).
    noise_mm: Option<f64>,
    orientation_noise_deg: Option<f64>,
    /// The configured figures (or the datasheet's) while nothing is measured.
    current: WhiteNoise,
    /// A 5-DoF coil's roll is arbitrary: its axis is left out of the orientation figure.
    five_dof: bool,
    /// Whether a figure was measured yet.
    measured: bool,
}

impl SensorJitter {
    /// For a pose sensor with a figure left to the datasheet (`None` otherwise).
    pub(crate) fn new(s: &SensorConfig) -> Option<Self> {
        if !matches!(s.kind, SensorKind::Optical | SensorKind::Em) {
            return None;
        }
        let dof = s.dof.unwrap_or(6);
        let noise_mm = s.noise_mm.is_none().then(|| datasheet::noise_mm(s.kind, dof));
        let orientation_noise_deg = s.orientation_noise_deg.is_none().then(|| s.orientation_noise());
        if noise_mm.is_none() && orientation_noise_deg.is_none() {
            return None;
        }
        Some(SensorJitter {
            online: OnlineJitter::new(),
            noise_mm,
            orientation_noise_deg,
            current: WhiteNoise { noise_mm: s.noise(), orientation_noise_deg: s.orientation_noise() },
            five_dof: s.kind == SensorKind::Em && dof == 5,
            measured: false,
        })
    }

    /// For a shaft coil (an EM coil of `dof` degrees of freedom with no configuration of its own).
    pub(crate) fn for_coil(dof: u8) -> Self {
        let (noise_mm, orientation_noise_deg) = (datasheet::noise_mm(SensorKind::Em, dof), datasheet::orientation_noise_deg(SensorKind::Em, dof));
        SensorJitter {
            online: OnlineJitter::new(),
            noise_mm: Some(noise_mm),
            orientation_noise_deg: Some(orientation_noise_deg),
            current: WhiteNoise { noise_mm, orientation_noise_deg },
            five_dof: dof == 5,
            measured: false,
        }
    }

    /// One pose (ToolToTracker, on the sensor's clock); the new figures when they changed.
    pub(crate) fn push(&mut self, t_sensor_ns: Nanos, matrix: &Mat4) -> Option<WhiteNoise> {
        let m = Matrix4::from_fn(|i, j| matrix[i][j]);
        if !self.online.push(t_sensor_ns, &m) {
            return None;
        }
        let j = self.online.estimate()?;
        let rot = if self.five_dof {
            ((j.orientation_sd_deg[0].powi(2) + j.orientation_sd_deg[1].powi(2)) / 2.0).sqrt()
        } else {
            j.orientation_rms_sd_deg
        };
        if let Some(ds) = self.noise_mm {
            self.current.noise_mm = j.position_rms_sd_mm.max(FLOOR * ds);
        }
        if let Some(ds) = self.orientation_noise_deg {
            self.current.orientation_noise_deg = rot.max(FLOOR * ds);
        }
        self.measured = true;
        Some(self.current)
    }

    /// The figures in use and whether they were measured.
    pub(crate) fn status(&self) -> NoiseStatus {
        NoiseStatus { noise_mm: self.current.noise_mm, orientation_noise_deg: self.current.orientation_noise_deg, measured: self.measured }
    }
}
