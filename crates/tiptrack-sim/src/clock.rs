//! When each sensor samples, what its own clock says, and when the message arrives.
//!
//! A sensor samples regularly *on its own clock* (period 1/rate), starting at a random phase so
//! that sensors are not aligned. Its clock maps reference time to sensor time through
//! `tiptrack_core::Clock` (offset + drift); each timestamp also carries Gaussian jitter. The
//! message then travels for a latency drawn from a truncated normal and arrives on the
//! reference clock. Messages of one device arrive in the order they were taken (one serial
//! link / socket per device), so an unusually late message holds up the next ones.

use tiptrack_core::{Clock, Nanos};

use crate::rng::Rng;
use crate::scenario::{ClockConfig, LatencyConfig};

/// One sampling instant of a sensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// The instant the measurement describes, on the reference clock (ground truth).
    pub t_true_ns: Nanos,
    /// The timestamp the sensor puts on it (its own clock, with jitter).
    pub t_sensor_ns: Nanos,
    /// Arrival on the reference clock.
    pub t_arrival_ns: Nanos,
}

pub fn ms_to_ns(ms: f64) -> Nanos {
    (ms * 1e6).round() as Nanos
}

pub fn s_to_ns(s: f64) -> Nanos {
    (s * 1e9).round() as Nanos
}

/// The core clock of a scenario's clock settings.
pub fn clock_of(cfg: &ClockConfig) -> Clock {
    Clock { offset_ns: ms_to_ns(cfg.offset_ms), drift: cfg.drift_ppm * 1e-6, epoch_ns: 0 }
}

/// A latency draw: normal(mean, sd) redrawn until it falls in [min, max] (clamped after a few
/// tries, which only matters for a range far out in the tail).
pub fn draw_latency_ns(l: &LatencyConfig, rng: &mut Rng) -> Nanos {
    let mut v = l.mean_ms + l.sd_ms * rng.normal();
    for _ in 0..16 {
        if v >= l.min_ms && v <= l.max_ms {
            break;
        }
        v = l.mean_ms + l.sd_ms * rng.normal();
    }
    ms_to_ns(v.clamp(l.min_ms, l.max_ms))
}

/// All sampling instants of a sensor whose true time lies in `[0, duration_ns)`.
pub fn schedule(rate_hz: f64, clock_cfg: &ClockConfig, latency: &LatencyConfig, duration_ns: Nanos, rng: &mut Rng) -> Vec<Tick> {
    let clock = clock_of(clock_cfg);
    let period_ns = (1e9 / rate_hz).round().max(1.0) as Nanos;
    let phase_ns = (rng.uniform() * period_ns as f64) as Nanos;
    let first_sensor_ns = clock.to_sensor(0) + phase_ns;
    let mut ticks = Vec::with_capacity((duration_ns / period_ns + 2) as usize);
    let mut last_arrival = Nanos::MIN;
    for k in 0.. {
        let nominal_sensor_ns = first_sensor_ns + k * period_ns;
        let t_true_ns = clock.to_reference(nominal_sensor_ns);
        if t_true_ns >= duration_ns {
            break;
        }
        let t_sensor_ns = nominal_sensor_ns + ms_to_ns(clock_cfg.jitter_ms * rng.normal());
        let t_arrival_ns = (t_true_ns + draw_latency_ns(latency, rng)).max(last_arrival);
        last_arrival = t_arrival_ns;
        ticks.push(Tick { t_true_ns, t_sensor_ns, t_arrival_ns });
    }
    ticks
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_follows_rate_offset_and_latency() {
        let clock = ClockConfig { offset_ms: 80.0, drift_ppm: 0.0, jitter_ms: 0.0 };
        let lat = LatencyConfig::new(30.0, 0.0, 30.0, 30.0);
        let mut rng = Rng::stream(3, "t");
        let ticks = schedule(40.0, &clock, &lat, 10_000_000_000, &mut rng);
        assert!((399..=401).contains(&ticks.len()));
        for w in ticks.windows(2) {
            assert_eq!(w[1].t_true_ns - w[0].t_true_ns, 25_000_000);
        }
        for t in &ticks {
            assert_eq!(t.t_sensor_ns - t.t_true_ns, 80_000_000);
            assert_eq!(t.t_arrival_ns - t.t_true_ns, 30_000_000);
            assert!((0..10_000_000_000).contains(&t.t_true_ns));
        }
    }
}
