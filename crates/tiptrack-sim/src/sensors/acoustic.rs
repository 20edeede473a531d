//! Acoustic range sensors (the patent's "sonar/acoustic" tracker): a small ultrasound transducer
//! at the instrument's tip and receivers ("beacons") fixed in Reference. Each tick, on the
//! sensor's own rate, clock and latency, gives one time of flight per beacon, reported as a range
//! at the speed of sound the system assumes.
//!
//! What a session draws once (`Session`): each beacon's registration error (the header holds the
//! beacons as registered), the true path-averaged speed of sound (nominal·(1 + e), e from
//! N(0, σ²) truncated to ±3σ; a range is then the true distance × nominal / true), and per beacon
//! the intervals its path is blocked. Per range: Gaussian noise and, now and then, a late arrival
//! (multipath) longer by a log-uniform amount. A blocked beacon gives `None`.
//!
//! Streams, all `sensors.acoustic.<name>.…`: `clock` (the schedule), `registration`, `speed`,
//! `blocked.<beacon>`, `noise`, `multipath`. Noise and multipath are drawn for every beacon at
//! every tick, so the numbers do not depend on which beacons happened to be blocked.

use nalgebra::Vector3;
use tiptrack_core::Nanos;

use crate::clock::{schedule, Tick};
use crate::recording::{AcousticSetup, AcousticTruth, Device, MultipathEvent, Payload, Sample};
use crate::rng::Rng;
use crate::scenario::{AcousticConfig, RandomOcclusions};
use crate::sensors::sample;
use crate::world::{inside, intervals, World};

pub const KIND: &str = "acoustic";

pub fn devices(world: &World) -> Vec<Device> {
    world
        .scenario
        .sensors
        .acoustic
        .iter()
        .map(|a| Device { device: a.device_name(), sensor: a.name.clone(), kind: KIND.into(), rate_hz: a.rate_hz })
        .collect()
}

/// What one session of one acoustic sensor is, drawn once from the seed.
#[derive(Debug, Clone, PartialEq)]
pub struct Session {
    /// The beacons as the system knows them: true + N(0, σ²) per axis.
    pub registered_mm: Vec<[f64; 3]>,
    /// The true path-averaged speed of sound, m/s.
    pub true_speed_m_s: f64,
    /// Reported range / true distance = nominal / true speed.
    pub scale: f64,
    /// Per beacon, sorted disjoint [start, end) ns during which it hears nothing.
    pub blocked_ns: Vec<Vec<[Nanos; 2]>>,
}

fn stream(seed: u64, cfg: &AcousticConfig, what: &str) -> Rng {
    Rng::stream(seed, &format!("sensors.acoustic.{}.{what}", cfg.name))
}

/// A standard normal truncated to ±3 (redrawn; clamped after many tries, which never matters).
fn truncated_normal(rng: &mut Rng) -> f64 {
    for _ in 0..64 {
        let z = rng.normal();
        if z.abs() <= 3.0 {
            return z;
        }
    }
    0.0
}

pub fn session(world: &World, cfg: &AcousticConfig, seed: u64) -> Session {
    let mut reg = stream(seed, cfg, "registration");
    let sd = cfg.beacon_registration_sd_mm;
    let registered_mm = cfg.beacons_mm.iter().map(|b| [b[0] + sd * reg.normal(), b[1] + sd * reg.normal(), b[2] + sd * reg.normal()]).collect();
    let e = cfg.speed_of_sound_error * truncated_normal(&mut stream(seed, cfg, "speed"));
    let true_speed_m_s = cfg.speed_of_sound_m_s * (1.0 + e);
    let blocked = RandomOcclusions { per_minute: cfg.blocked_per_minute, min_s: cfg.blocked_min_s, max_s: cfg.blocked_max_s };
    let blocked_ns = (0..cfg.beacons_mm.len())
        .map(|b| intervals(&[], &blocked, seed, &format!("sensors.acoustic.{}.blocked.{b}", cfg.name), world.duration_ns))
        .collect();
    Session { registered_mm, true_speed_m_s, scale: 1.0 / (1.0 + e), blocked_ns }
}

pub fn ticks(world: &World, cfg: &AcousticConfig, seed: u64) -> Vec<Tick> {
    schedule(cfg.rate_hz, &cfg.clock, &cfg.latency, world.duration_ns, &mut stream(seed, cfg, "clock"))
}

/// One `Ranges` sample per tick; every late arrival is pushed to `multipath`.
pub fn measure(world: &World, cfg: &AcousticConfig, session: &Session, ticks: &[Tick], seed: u64, multipath: &mut Vec<MultipathEvent>) -> Vec<Sample> {
    let mut noise = stream(seed, cfg, "noise");
    let mut late = stream(seed, cfg, "multipath");
    let device = cfg.device_name();
    let beacons: Vec<Vector3<f64>> = cfg.beacons_mm.iter().map(|b| Vector3::new(b[0], b[1], b[2])).collect();
    ticks
        .iter()
        .map(|tick| {
            let t = tick.t_true_ns;
            let tip = world.tip(t).position;
            let ranges_mm = beacons
                .iter()
                .enumerate()
                .map(|(b, beacon)| {
                    let n = cfg.range_noise_mm * noise.normal();
                    let (u, extra) = (late.uniform(), late.log_range(cfg.multipath_extra_mm[0], cfg.multipath_extra_mm[1]));
                    if inside(&session.blocked_ns[b], t) {
                        return None;
                    }
                    let mut r = session.scale * (tip - beacon).norm() + n;
                    if u < cfg.multipath_probability {
                        r += extra;
                        multipath.push(MultipathEvent { t_true_ns: t, beacon: b, extra_mm: extra });
                    }
                    Some(r)
                })
                .collect();
            sample(device.clone(), cfg.name.clone(), tick, Payload::Ranges { ranges_mm })
        })
        .collect()
}

/// What the header states of the device.
pub fn setup(cfg: &AcousticConfig, session: &Session) -> AcousticSetup {
    AcousticSetup {
        beacons_mm: session.registered_mm.clone(),
        beacon_sd_mm: cfg.beacon_registration_sd_mm,
        range_sd_mm: cfg.range_noise_mm,
        speed_of_sound_m_s: cfg.speed_of_sound_m_s,
        speed_of_sound_rel_sd: cfg.speed_of_sound_error,
    }
}

/// What `events.acoustic` records of the device's session.
pub fn truth(cfg: &AcousticConfig, session: &Session, multipath: Vec<MultipathEvent>) -> AcousticTruth {
    AcousticTruth {
        beacons_mm: cfg.beacons_mm.clone(),
        range_scale: session.scale,
        speed_of_sound_m_s: session.true_speed_m_s,
        blocked_ns: session.blocked_ns.clone(),
        multipath,
    }
}
