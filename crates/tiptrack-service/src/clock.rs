//! The reference clock: UTC nanoseconds, read once at start and advanced by the monotonic clock,
//! so it never jumps when NTP steps the system clock, and stays comparable with PLUS timestamps
//! (UTC) from the same machine.

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

#[derive(Debug, Clone, Copy)]
pub struct RefClock {
    base_ns: i64,
    base: Instant,
}

impl RefClock {
    pub fn start() -> Self {
        let base = Instant::now();
        let base_ns = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as i64).unwrap_or(0);
        RefClock { base_ns, base }
    }

    pub fn now_ns(&self) -> i64 {
        self.ns_at(Instant::now())
    }

    pub fn ns_at(&self, i: Instant) -> i64 {
        self.base_ns + i.saturating_duration_since(self.base).as_nanos() as i64
    }

    /// The monotonic instant of reference time `t_ns` (clamped to the start).
    pub fn instant_of(&self, t_ns: i64) -> Instant {
        self.base + Duration::from_nanos((t_ns - self.base_ns).max(0) as u64)
    }
}
