//! Force sensor at the tip (patent claim 14, [0028]): the force on the tip in the tip frame,
//! with Gaussian noise. It sees a deflection start (the preload, then the lateral push).

use crate::clock::{schedule, Tick};
use crate::frame::arr3;
use crate::recording::{Device, Payload, Sample};
use crate::rng::Rng;
use crate::sensors::{add, sample};
use crate::world::World;

pub const SENSOR: &str = "force";
pub const DEVICE: &str = "Force";

pub fn devices(world: &World) -> Vec<Device> {
    vec![Device { device: DEVICE.into(), sensor: SENSOR.into(), kind: "force".into(), rate_hz: world.scenario.sensors.force.rate_hz }]
}

pub fn ticks(world: &World, seed: u64) -> Vec<Tick> {
    let f = &world.scenario.sensors.force;
    schedule(f.rate_hz, &f.clock, &f.latency, world.duration_ns, &mut Rng::stream(seed, "sensors.force.clock"))
}

pub fn measure(world: &World, ticks: &[Tick], seed: u64) -> Vec<Sample> {
    let mut rng = Rng::stream(seed, "sensors.force.noise");
    let Some(motion) = world.instrument() else { return Vec::new() };
    let sigma = world.scenario.sensors.force.noise_n;
    ticks
        .iter()
        .map(|tick| {
            let f = motion.force_tip(tick.t_true_ns);
            sample(DEVICE, SENSOR, tick, Payload::Force { force_n: add(arr3(&f), &rng.normal3(sigma)) })
        })
        .collect()
}
