//! Optical tracker (NDI Polaris/Vega class): the marker body on the handle
//! (`StylusToOpticalTracker`) and, with tracked ultrasound, the probe (`ProbeToOpticalTracker`).
//!
//! Both are measured in the same camera frame, so they share the timestamp and the latency.
//! Position jitter is Table A's 0.05–0.1 mm; the orientation jitter of a marker body follows
//! from it as jitter / body radius. A smooth systematic error (Table A: 0.12–0.25 mm RMS) is
//! added to every position. While the marker body is occluded it is simply not reported.

use crate::clock::{schedule, Tick};
use crate::frame::Pose;
use crate::recording::{Device, Payload, Sample};
use crate::rng::Rng;
use crate::sensors::{perturb_pose, sample};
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

fn measure_pose(world: &World, truth: &Pose, rng: &mut Rng) -> Pose {
    let o = &world.scenario.sensors.optical;
    let sigma_rad = o.noise_mm / world.scenario.instrument.marker_radius_mm;
    let mut p = perturb_pose(truth, o.noise_mm, sigma_rad, rng);
    p.t += world.optical_systematic.at(&truth.t);
    p
}

pub fn measure(world: &World, ticks: &[Tick], seed: u64) -> Vec<Sample> {
    let mut rng = Rng::stream(seed, "sensors.optical.noise");
    let Some(motion) = world.instrument() else { return Vec::new() };
    let mut out = Vec::with_capacity(2 * ticks.len());
    for tick in ticks {
        let t = tick.t_true_ns;
        if !world.occluded(t) {
            let truth = motion.stylus(t);
            let m = measure_pose(world, &truth, &mut rng);
            out.push(sample(STYLUS, SENSOR, tick, Payload::Pose { matrix: m.to_mat4(), dof: 6 }));
        }
        if let Some(probe) = &world.probe {
            let truth = probe.probe_to_reference(&probe.image_to_reference(world, t));
            let m = measure_pose(world, &truth, &mut rng);
            out.push(sample(PROBE, SENSOR, tick, Payload::Pose { matrix: m.to_mat4(), dof: 6 }));
        }
    }
    out
}
