//! EM tracker (NDI Aurora class) with the three coils of the patent: EM0 on the shaft, EM1 at
//! the end of the rigid shaft, EM2 at the flexible tip; reported as `EMnToEmTracker`.
//!
//! Every coil of one frame is measured at the same instant. The reported pose is the true pose
//! moved by the distortion field (`distortion.rs`) and by noise whose σ grows with the distance r
//! from the field generator, σ(r) = σ₀·(1 + (r/r_n)²) (Table A: 0.14–0.3 mm, Hummel 2005). A
//! 5-DoF coil does not measure its roll: it is reported as the smallest rotation from z onto the
//! measured coil axis.
//!
//! Its failure modes (issue 11; rates and sizes not found in the literature are documented
//! choices, see SCHEMA.md): a coil outside the measurement volume is reported `OUT_OF_VOLUME`,
//! and within `edge_mm` of the boundary its noise grows; noise bursts (cautery) multiply σ; a
//! sample is `MISSING` (dropout) or a wrong pose (outlier) with given probabilities; a cable jerk
//! slips a coil along the shaft (in `World::coil_poses`, so the truth sees it too).

use nalgebra::Vector3;

use crate::clock::{schedule, Tick};
use crate::frame::{rotation_vector, z_onto, Pose};
use crate::recording::{Device, OutlierEvent, Payload, Sample};
use crate::scenario::EmVolume;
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

/// Distance (mm) of an EmTracker point inside the volume's boundary; negative outside. The
/// volume lies in front of the FG, at z ∈ [−depth_mm[1], −depth_mm[0]].
pub fn inside_by_mm(v: &EmVolume, p_em: &Vector3<f64>) -> f64 {
    let depth = -p_em.z;
    (v.half_width_mm[0] - p_em.x.abs()).min(v.half_width_mm[1] - p_em.y.abs()).min(depth - v.depth_mm[0]).min(v.depth_mm[1] - depth)
}

/// Noise factor near the edge: 1 deep inside, rising linearly to 1 + gain at the boundary.
pub fn edge_factor(v: &EmVolume, inside_mm: f64) -> f64 {
    if v.edge_mm <= 0.0 {
        return 1.0;
    }
    1.0 + v.edge_noise_gain * (1.0 - inside_mm / v.edge_mm).clamp(0.0, 1.0)
}

pub fn measure(world: &World, ticks: &[Tick], seed: u64, outliers: &mut Vec<OutlierEvent>) -> Vec<Sample> {
    let mut rng = Rng::stream(seed, "sensors.em.noise");
    let mut faults = Rng::stream(seed, "sensors.em.faults");
    let Some(motion) = world.instrument() else { return Vec::new() };
    let e = &world.scenario.sensors.em;
    let dofs = dofs(world);
    let ref_to_em = &world.reference_to_em_tracker;
    let mut out = Vec::with_capacity(3 * ticks.len());
    for tick in ticks {
        let t = tick.t_true_ns;
        let coils = world.coil_poses(&motion.state(t).frames, t);
        let burst = if world.em_burst(t) { e.burst_noise_factor } else { 1.0 };
        for (k, coil) in coils.iter().enumerate() {
            let true_em: Pose = ref_to_em.compose(coil);
            // Every draw happens for every sample, so that one fault does not shift the others.
            let (u, jump, turn) = (faults.uniform(), faults.normal3(1.0), faults.normal3(1.0));
            let jump_mm = faults.range(e.outlier_mm[0], e.outlier_mm[1]);
            let inside = inside_by_mm(&e.volume, &true_em.t);
            if inside < 0.0 {
                out.push(sample(DEVICES[k], SENSOR, tick, Payload::Invalid { status: "OUT_OF_VOLUME".into() }));
                continue;
            }
            if u < e.dropout_probability {
                out.push(sample(DEVICES[k], SENSOR, tick, Payload::Invalid { status: "MISSING".into() }));
                continue;
            }
            let (shift_em, rotation_error) = world.em_error(coil, t);
            let sigma = noise_sigma_mm(world, true_em.t.norm()) * edge_factor(&e.volume, inside) * burst;
            let mut position = true_em.t + shift_em + rng.normal3(sigma);
            let (sigma_deg, dof) = if dofs[k] == 5 { (e.orientation_noise_5dof_deg, 5) } else { (e.orientation_noise_6dof_deg, 6) };
            let noise = rotation_vector(&rng.normal3(sigma_deg.to_radians() * burst));
            let mut rotation = noise * rotation_error * true_em.r;
            if u < e.dropout_probability + e.outlier_probability {
                // A wrong pose: off by outlier_mm in a random direction, turned by ~10°.
                position += jump.normalize() * jump_mm;
                rotation = rotation_vector(&(turn * 10f64.to_radians())) * rotation;
                outliers.push(OutlierEvent { device: DEVICES[k].into(), t_true_ns: t });
            }
            if dof == 5 {
                rotation = z_onto(&(rotation * Vector3::z()));
            }
            let m = Pose::new(rotation, position);
            out.push(sample(DEVICES[k], SENSOR, tick, Payload::Pose { matrix: m.to_mat4(), dof }));
        }
    }
    out
}
