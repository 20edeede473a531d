//! The synthetic hand-eye set-up shared by calib_handeye.rs and calib_handeye_uncertainty.rs:
//! the true EMToOptical (X) and SensorToMarker (Y), and Gaussian draws.

use nalgebra::{Matrix4, Vector3};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use tiptrack_core::calib::{rigid, rotation_exp};

pub fn gauss3(rng: &mut ChaCha8Rng, sigma: f64) -> Vector3<f64> {
    Vector3::from_fn(|_, _| rng.sample::<f64, _>(StandardNormal) * sigma)
}

/// X = EMToOptical: the Aurora field generator ~½ m from the Polaris, turned.
pub fn em_to_optical() -> Matrix4<f64> {
    rigid(&rotation_exp(&Vector3::new(1.2, -0.4, 2.1)), &Vector3::new(150.0, -220.0, -1450.0))
}

/// Y = SensorToMarker: the EM sensor 4 cm from the marker origin, tilted.
pub fn sensor_to_marker() -> Matrix4<f64> {
    rigid(&rotation_exp(&Vector3::new(-0.3, 0.5, 0.2)), &Vector3::new(12.0, -35.0, 22.0))
}
