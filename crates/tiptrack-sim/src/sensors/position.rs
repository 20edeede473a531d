//! Generic position sensors: the tip (or the point target) in Reference with isotropic
//! Gaussian noise, each at its own rate, clock and latency. Three of them make the
//! linear-Gaussian `async-linear` scenario that validates the fusion centre.

use crate::clock::{schedule, Tick};
use crate::frame::arr3;
use crate::recording::{Device, Payload, Sample};
use crate::rng::Rng;
use crate::scenario::PositionConfig;
use crate::sensors::{add, sample};
use crate::world::World;

/// Device name of a position sensor: `<name>ToReference`, the point as seen in Reference.
pub fn device_name(cfg: &PositionConfig) -> String {
    format!("{}ToReference", cfg.name)
}

pub fn devices(world: &World) -> Vec<Device> {
    world
        .scenario
        .sensors
        .position
        .iter()
        .map(|p| Device { device: device_name(p), sensor: p.name.clone(), kind: "position".into(), rate_hz: p.rate_hz })
        .collect()
}

pub fn ticks(world: &World, cfg: &PositionConfig, seed: u64) -> Vec<Tick> {
    schedule(cfg.rate_hz, &cfg.clock, &cfg.latency, world.duration_ns, &mut Rng::stream(seed, &format!("sensors.position.{}.clock", cfg.name)))
}

pub fn measure(world: &World, cfg: &PositionConfig, ticks: &[Tick], seed: u64) -> Vec<Sample> {
    let mut rng = Rng::stream(seed, &format!("sensors.position.{}.noise", cfg.name));
    let device = device_name(cfg);
    ticks
        .iter()
        .map(|tick| {
            let p = world.tip(tick.t_true_ns).position;
            sample(device.clone(), cfg.name.clone(), tick, Payload::Position { position_mm: add(arr3(&p), &rng.normal3(cfg.noise_mm)) })
        })
        .collect()
}
