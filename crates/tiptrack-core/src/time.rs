//! Time: integer nanoseconds, and one clock per sensor.
//!
//! Bookkeeping (ordering, intervals, buffers) is integer throughout; seconds as `f64` appear only
//! where a model matrix is built from an interval (`seconds`).

/// Timestamp or interval in integer nanoseconds.
pub type Nanos = i64;

pub const NS_PER_S: Nanos = 1_000_000_000;
pub const NS_PER_MS: Nanos = 1_000_000;

/// Interval `dt_ns` in seconds, for building model matrices.
#[inline]
pub fn seconds(dt_ns: Nanos) -> f64 {
    dt_ns as f64 * 1e-9
}

/// Seconds to the nearest nanosecond.
#[inline]
pub fn from_seconds(s: f64) -> Nanos {
    (s * 1e9).round() as Nanos
}

/// A sensor's clock relative to the reference clock:
/// `t_sensor = t_ref + offset_ns + drift · (t_ref − epoch_ns)`.
///
/// `drift` is dimensionless (1e-6 = 1 ppm). With zero drift the mapping is exact integer arithmetic.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clock {
    pub offset_ns: Nanos,
    pub drift: f64,
    pub epoch_ns: Nanos,
}

impl Default for Clock {
    fn default() -> Self {
        Self::REFERENCE
    }
}

impl Clock {
    /// The reference clock itself.
    pub const REFERENCE: Clock = Clock { offset_ns: 0, drift: 0.0, epoch_ns: 0 };

    pub fn with_offset(offset_ns: Nanos) -> Self {
        Clock { offset_ns, ..Self::REFERENCE }
    }

    /// Sensor time of reference time `t_ref`.
    pub fn to_sensor(&self, t_ref: Nanos) -> Nanos {
        t_ref + self.offset_ns + self.drift_term(t_ref - self.epoch_ns)
    }

    /// Reference time of sensor time `t_sensor` (inverse of `to_sensor`, to the nanosecond).
    pub fn to_reference(&self, t_sensor: Nanos) -> Nanos {
        // t_s − off = (t_ref − e)(1 + d) + e  ⇒  t_ref − e = (t_s − off − e)/(1 + d)
        let rel = t_sensor - self.offset_ns - self.epoch_ns;
        if self.drift == 0.0 {
            return rel + self.epoch_ns;
        }
        let corr = (rel as f64 * (self.drift / (1.0 + self.drift))).round() as Nanos;
        rel - corr + self.epoch_ns
    }

    fn drift_term(&self, rel: Nanos) -> Nanos {
        if self.drift == 0.0 {
            0
        } else {
            (rel as f64 * self.drift).round() as Nanos
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offset_only_is_exact() {
        let c = Clock::with_offset(-80 * NS_PER_MS);
        for t in [0, 1, 16_666_667, 123_456_789_012_345] {
            assert_eq!(c.to_reference(c.to_sensor(t)), t);
        }
    }

    #[test]
    fn drift_round_trip_within_a_nanosecond() {
        let c = Clock { offset_ns: 12_345, drift: 50e-6, epoch_ns: 1_000 };
        for t in [0, 1_000_000_000, 3_600 * NS_PER_S] {
            assert!((c.to_reference(c.to_sensor(t)) - t).abs() <= 1);
        }
        // One hour at 50 ppm is 180 ms.
        assert_eq!(c.to_sensor(3_600 * NS_PER_S + 1_000) - (3_600 * NS_PER_S + 1_000), 12_345 + 180_000_000);
    }
}
