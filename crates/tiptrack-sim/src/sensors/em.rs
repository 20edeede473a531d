//! EM tracker (NDI Aurora class) with the three coils of the patent: EM0 on the shaft, EM1 at
//! the end of the rigid shaft, EM2 at the flexible tip; reported as `EMnToEmTracker`.
//!
//! Every coil of one frame is measured at the same instant. The reported pose is the true pose
//! moved by the distortion field (`distortion.rs`) and by noise whose σ grows with the distance r
//! from the field generator, σ(r) = σ₀·(1 + (r/r_n)²) (Table A: 0.14–0.3 mm, Hummel 2005). A
//! 5-DoF coil does not measure its roll: it is reported as the smallest rotation from z onto the
//! measured coil axis.

use nalgebra::Vector3;

use crate::clock::{schedule, Tick};
use crate::frame::{rotation_vector, z_onto, Pose};
use crate::recording::{Device, Payload, Sample};
use crate::rng::Rng;
use crate::sensors::sample;
use crate::world::World;

pub const SENSOR: &str = "em";
pub const DEVICES: [&str; 3] = ["EM0ToEmTracker", "EM1ToEmTracker", "EM2ToEmTracker"];

pub fn dofs(world: &World) -> [u8; 3] {
    let e = &world.scenario.sensors.em;
    [e.em0_dof, e.em1_dof, e.em2_dof]
}

pub fn devices(world: &World) -> Vec<Device> {
    let rate = world.scenario.sensors.em.rate_hz;
    DEVICES.iter().map(|d| Device { device: (*d).into(), sensor: SENSOR.into(), kind: "pose".into(), rate_hz: rate }).collect()
}

pub fn ticks(world: &World, seed: u64) -> Vec<Tick> {
    let e = &world.scenario.sensors.em;
    schedule(e.rate_hz, &e.clock, &e.latency, world.duration_ns, &mut Rng::stream(seed, "sensors.em.clock"))
}

/// Position noise σ at distance `r_mm` from the field generator.
pub fn noise_sigma_mm(world: &World, r_mm: f64) -> f64 {
    let e = &world.scenario.sensors.em;
    e.noise_mm * (1.0 + (r_mm / e.noise_doubling_mm).powi(2))
}

pub fn measure(world: &World, ticks: &[Tick], seed: u64) -> Vec<Sample> {
    let mut rng = Rng::stream(seed, "sensors.em.noise");
    let Some(motion) = world.instrument() else { return Vec::new() };
    let e = &world.scenario.sensors.em;
    let dofs = dofs(world);
    let ref_to_em = &world.reference_to_em_tracker;
    let mut out = Vec::with_capacity(3 * ticks.len());
    for tick in ticks {
        let t = tick.t_true_ns;
        let f = motion.state(t).frames;
        for (k, coil) in [f.em0, f.em1, f.em2].iter().enumerate() {
            let true_em: Pose = ref_to_em.compose(coil);
            let shift_em = ref_to_em.r * world.em_displacement(&coil.t, t);
            let sigma = noise_sigma_mm(world, true_em.t.norm());
            let position = true_em.t + shift_em + rng.normal3(sigma);
            let (sigma_deg, dof) = if dofs[k] == 5 { (e.orientation_noise_5dof_deg, 5) } else { (e.orientation_noise_6dof_deg, 6) };
            let noise = rotation_vector(&rng.normal3(sigma_deg.to_radians()));
            let mut rotation = noise * world.distortion.rotation_error(&shift_em) * true_em.r;
            if dof == 5 {
                rotation = z_onto(&(rotation * Vector3::z()));
            }
            let m = Pose::new(rotation, position);
            out.push(sample(DEVICES[k], SENSOR, tick, Payload::Pose { matrix: m.to_mat4(), dof }));
        }
    }
    out
}
