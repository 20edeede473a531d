//! Runs a stream of raw sensor events through local trackers, the fusion center and (optionally)
//! the centralized reference, with fused output at a fixed rate: the native path that benchmarks
//! and `tiptrack montecarlo` call.

use super::center::{FusedTrack, FusionCenter, Method};
use super::centralized::CentralizedFilter;
use crate::local_tracker::LocalTracker;
use crate::{Matrix, Nanos, Vector};

/// One raw measurement as it reaches the fusion computer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorEvent {
    pub sensor: usize,
    /// When it was taken, on the sensor's clock.
    pub t_sensor_ns: Nanos,
    pub z: Vector<3>,
    /// `None`: the tracker's default R.
    pub r: Option<Matrix<3, 3>>,
    /// When it (and the local track made from it) arrives, on the reference clock.
    pub arrival_ns: Nanos,
}

/// Local trackers (one per sensor, index = sensor), fusion center and centralized reference.
pub struct Pipeline<const N: usize> {
    pub trackers: Vec<LocalTracker<N>>,
    pub center: FusionCenter<N>,
    pub centralized: Option<CentralizedFilter<N>>,
    /// Measurements a local tracker refused (the tracker's error is not kept; see the tracker).
    pub tracker_errors: u64,
    /// Events for which no tracker exists.
    pub unknown_sensor: u64,
}

impl<const N: usize> Pipeline<N> {
    pub fn new(trackers: Vec<LocalTracker<N>>, center: FusionCenter<N>, centralized: Option<CentralizedFilter<N>>) -> Self {
        Self { trackers, center, centralized, tracker_errors: 0, unknown_sensor: 0 }
    }

    /// One event: its local tracker updates (at the sensor), and the track reaches the center at
    /// `arrival_ns`; the raw measurement reaches the centralized filter at the same time.
    /// Returns whether the center accepted the track.
    pub fn push(&mut self, e: &SensorEvent) -> bool {
        let Some(tracker) = self.trackers.get_mut(e.sensor) else {
            self.unknown_sensor += 1;
            return false;
        };
        // Read in place: the track (~0.9 kB) is not moved out of the result.
        let result = tracker.update(e.t_sensor_ns, &e.z, e.r.as_ref());
        let track = match &result {
            Ok(t) => t,
            Err(_) => {
                self.tracker_errors += 1;
                return false;
            }
        };
        if let Some(c) = &mut self.centralized {
            // Counted inside the centralized filter when refused.
            let _ = c.on_measurement(e.sensor, track.t_ns, &e.z, &track.r, e.arrival_ns);
        }
        self.center.on_tracker_output(e.sensor, track, e.arrival_ns).is_ok()
    }
}

/// Fused output every `period_ns` on the reference clock, for a stream fed in pieces: each
/// fusion time is fused after the events that arrived by then, before the first one after it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FusionSchedule {
    period_ns: Nanos,
    next_ns: Option<Nanos>,
}

impl FusionSchedule {
    /// Fusion times are the multiples of `period_ns` (at least 1 ns) after the first arrival.
    pub fn new(period_ns: Nanos) -> Self {
        Self { period_ns: period_ns.max(1), next_ns: None }
    }

    /// Feeds `events` (in arrival order) through the pipeline, fusing with `method` when due;
    /// `on_fused` sees each fused track. Returns the number of events the center accepted.
    pub fn feed<const N: usize>(
        &mut self,
        pipeline: &mut Pipeline<N>,
        events: &[SensorEvent],
        method: Method,
        mut on_fused: impl FnMut(&FusedTrack<N>),
    ) -> usize {
        let period = self.period_ns;
        let mut accepted = 0;
        for e in events {
            let next = self.next_ns.get_or_insert(e.arrival_ns.div_euclid(period) * period + period);
            while *next < e.arrival_ns {
                if let Ok(f) = pipeline.center.fuse_with(*next, method) {
                    on_fused(&f);
                }
                *next += period;
            }
            accepted += usize::from(pipeline.push(e));
        }
        accepted
    }
}

/// Runs `events` (in arrival order) through the pipeline, fusing with `method` every
/// `fusion_period_ns` on the reference clock (each fusion time after the events that arrived by
/// then). `on_fused` sees each fused track. Returns the number of events the center accepted.
pub fn run_events<const N: usize>(
    pipeline: &mut Pipeline<N>,
    events: &[SensorEvent],
    fusion_period_ns: Nanos,
    method: Method,
    on_fused: impl FnMut(&FusedTrack<N>),
) -> usize {
    FusionSchedule::new(fusion_period_ns).feed(pipeline, events, method, on_fused)
}
