//! Optical tracker (NDI Polaris/Vega class): the marker body on the handle
//! (`StylusToOpticalTracker`) and, with tracked ultrasound, the probe (`ProbeToOpticalTracker`).
//!
//! Both are measured in the same camera frame, so they share the timestamp and the latency.
//! A body is four markers; the tracker sees each marker with noise that is `depth_ratio` times
//! larger along the line of sight (the camera sits at the Reference origin; Table C: 3 : 1) and
//! with the volume's smooth systematic error (`smooth_field.rs`; Table A: 0.12–0.25 mm RMS), and
//! fits the body pose to them. So the pose error depends on where the body is and how it is
//! turned, and has an orientation part. The body's lateral position jitter is `noise_mm`
//! (Table A: 0.05–0.1 mm). While the marker body is fully occluded it is not reported; partial
//! occlusion drops frames (`MISSING`) and now and then yields a wrong pose (marker mismatch).

use nalgebra::{Matrix3, Vector3};

use crate::clock::{schedule, Tick};
use crate::frame::{rotation_vector, Pose};
use crate::instrument::marker_layout;
use crate::recording::{Device, OutlierEvent, Payload, Sample};
use crate::rng::Rng;
use crate::scenario::InvalidFrames;
use crate::sensors::sample;
use crate::world::World;

pub const SENSOR: &str = "optical";
pub const STYLUS: &str = "StylusToOpticalTracker";
pub const PROBE: &str = "ProbeToOpticalTracker";

pub fn devices(world: &World) -> Vec<Device> {
    let o = &world.scenario.sensors.optical;
    let mut d = vec![Device { device: STYLUS.into(), sensor: SENSOR.into(), kind: "pose".into(), rate_hz: o.rate_hz }];
    if world.probe.is_some() {
        d.push(Device { device: PROBE.into(), sensor: SENSOR.into(), kind: "pose".into(), rate_hz: o.rate_hz });
    }
    d
}

pub fn ticks(world: &World, seed: u64) -> Vec<Tick> {
    let o = &world.scenario.sensors.optical;
    schedule(o.rate_hz, &o.clock, &o.latency, world.duration_ns, &mut Rng::stream(seed, "sensors.optical.clock"))
}

/// The body pose fitted to its markers as the tracker sees them. To first order the fit is the
/// mean marker error e̅ for the centroid and, with q_i the markers about the centroid, the
/// rotation δθ solving Σ(|q|²I − qqᵀ) δθ = Σ q × (e_i − e̅).
fn measure_pose(world: &World, truth: &Pose, rng: &mut Rng) -> Pose {
    let o = &world.scenario.sensors.optical;
    let layout = marker_layout(world.scenario.instrument.marker_radius_mm);
    let centroid_body: Vector3<f64> = layout.iter().sum::<Vector3<f64>>() / 4.0;
    // Per-marker σ: twice the body's, so that the mean of four has σ = noise_mm.
    let sigma = 2.0 * o.noise_mm;
    let mut errors = [Vector3::zeros(); 4];
    let mut arms = [Vector3::zeros(); 4];
    for (k, m) in layout.iter().enumerate() {
        let p = truth.apply(m);
        let sight = p.normalize();
        let z = rng.normal3(1.0);
        let along = sight.dot(&z);
        errors[k] = world.optical_systematic.at(&p) + (z - sight * along) * sigma + sight * (along * sigma * o.depth_ratio);
        arms[k] = truth.r * (m - centroid_body);
    }
    let mean: Vector3<f64> = errors.iter().sum::<Vector3<f64>>() / 4.0;
    let mut a = Matrix3::zeros();
    let mut b = Vector3::zeros();
    for (q, e) in arms.iter().zip(&errors) {
        a += Matrix3::identity() * q.norm_squared() - q * q.transpose();
        b += q.cross(&(e - mean));
    }
    let turn = rotation_vector(&a.try_inverse().map_or(Vector3::zeros(), |inv| inv * b));
    let centroid = truth.apply(&centroid_body) + mean;
    let r = turn * truth.r;
    Pose::new(r, centroid - r * centroid_body)
}

/// A wrong pose: the body turned by an angle in `outlier_deg` about one of its markers (a
/// mismatched or phantom marker pulls the fit round the others).
fn wrong_pose(world: &World, truth: &Pose, rng: &mut Rng) -> Pose {
    let o = &world.scenario.sensors.optical;
    let layout = marker_layout(world.scenario.instrument.marker_radius_mm);
    let pivot = truth.apply(&layout[(rng.uniform() * 4.0) as usize % 4]);
    let turn = rotation_vector(&(rng.normal3(1.0).normalize() * rng.range(o.outlier_deg[0], o.outlier_deg[1]).to_radians()));
    Pose::new(turn * truth.r, pivot + turn * (truth.t - pivot))
}

pub fn measure(world: &World, ticks: &[Tick], seed: u64, outliers: &mut Vec<OutlierEvent>) -> Vec<Sample> {
    let mut rng = Rng::stream(seed, "sensors.optical.noise");
    let mut faults = Rng::stream(seed, "sensors.optical.faults");
    let Some(motion) = world.instrument() else { return Vec::new() };
    let o = &world.scenario.sensors.optical;
    let mut out = Vec::with_capacity(2 * ticks.len());
    for tick in ticks {
        let t = tick.t_true_ns;
        let missing = || Payload::Invalid { status: "MISSING".into() };
        if world.occluded(t) {
            if o.invalid_frames == InvalidFrames::All {
                out.push(sample(STYLUS, SENSOR, tick, missing()));
            }
        } else {
            let truth = motion.stylus(t);
            let u = faults.uniform();
            if u < o.dropout_probability {
                if o.invalid_frames != InvalidFrames::None {
                    out.push(sample(STYLUS, SENSOR, tick, missing()));
                }
            } else {
                let m = if u < o.dropout_probability + o.outlier_probability {
                    outliers.push(OutlierEvent { device: STYLUS.into(), t_true_ns: t });
                    wrong_pose(world, &truth, &mut faults)
                } else {
                    measure_pose(world, &truth, &mut rng)
                };
                out.push(sample(STYLUS, SENSOR, tick, Payload::Pose { matrix: m.to_mat4(), dof: 6 }));
            }
        }
        if let Some(probe) = &world.probe {
            if !crate::world::inside(&world.probe_occlusions, t) {
                let truth = probe.probe_to_reference(&probe.image_to_reference(world.instrument(), t));
                let m = measure_pose(world, &truth, &mut rng);
                out.push(sample(PROBE, SENSOR, tick, Payload::Pose { matrix: m.to_mat4(), dof: 6 }));
            } else if o.invalid_frames == InvalidFrames::All {
                out.push(sample(PROBE, SENSOR, tick, missing()));
            }
        }
    }
    out
}
