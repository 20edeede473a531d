//! Live clocks for a fusion pipeline: every sensor sample placed on the reference clock by the
//! online estimate as it stands when the sample arrives, with the covariance its timing
//! uncertainty adds. The pipeline feeds samples in arrival order; nothing is calibrated first.
//!
//! Sensors are grouped by the reference stream their clock is read against (one
//! `ClockEstimator` per group): usually one group, the optical tip; a pipeline may add another
//! reference point (e.g. the optical marker mapped to a rigid EM coil) and feed it with
//! `reference` and `observe`.
//!
//! A sample is placed by the current estimate (the mixture's mean before the offset has
//! converged) and its covariance grows by v v' σ_t² (`timing_covariance`, v from the sensor's own
//! samples ≥ 100 ms apart): a still tip's sample is as good as ever, a moving one's counts for
//! little until the offset is found. The timing error is common to a sensor's samples and is
//! treated as white here (first order): before convergence, during motion, that is optimistic.
//! A sample whose time would not come after its sensor's previous one (the estimate moved back)
//! is held back and counted.

use super::estimator::{timing_covariance, ClockEstimate, ClockEstimator, ClockEstimatorConfig, MappedTime};
use super::offset_filter::OffsetFilterConfig;
use super::ClockError;
use crate::{Matrix, Nanos, Vector};

/// The tip speed for the timing covariance comes from two samples at least this far apart.
const VELOCITY_BASELINE_NS: Nanos = 100_000_000;
/// Beyond the offset hypotheses' reach: the reference fit's own window (the default prior,
/// 0 ± 100 ms searched over ±300, gives the estimator's 500 ms wait and 2 s history unchanged).
const REFERENCE_MARGIN_NS: Nanos = 200_000_000;

/// What a sensor is to the live clocks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LiveRole {
    /// On the reference clock; its samples are the reference stream of group `group`.
    Reference { group: usize },
    /// Its clock is estimated in group `group`, from its own samples if `feeds`, else from
    /// another stream of the same clock given to `observe` (e.g. a rigid coil of the same tracker).
    Online { group: usize, feeds: bool },
}

/// A sensor of the live clocks.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveSensor {
    pub name: String,
    pub role: LiveRole,
    /// Covariance of a typical sample (mm²), used when a sample brings none.
    pub r: Matrix<3, 3>,
    pub filter: OffsetFilterConfig,
}

/// The live clocks of a pipeline's sensors (index = the pipeline's sensor index).
pub struct LiveClocks {
    groups: Vec<Option<ClockEstimator>>,
    roles: Vec<LiveRole>,
    /// Per sensor: its index inside its group's estimator (online sensors).
    index: Vec<usize>,
    names: Vec<String>,
    anchor: Vec<Option<(Nanos, Vector<3>)>>,
    velocity: Vec<Vector<3>>,
    last_t: Vec<Option<Nanos>>,
    /// Samples held back (placed before their predecessor), per sensor.
    pub held: Vec<u64>,
    /// Samples an estimator refused (times not increasing, non-finite), per sensor.
    pub refused: Vec<u64>,
    /// Per sensor: other entries that estimate the same clock through another stream (`link`).
    twins: Vec<Vec<usize>>,
    /// Per sensor: entries that estimate the same clock from errors largely their own
    /// (`link_independent`), fused with it.
    independent: Vec<Vec<usize>>,
    /// Per sensor: its `converged_sd_ms`, for the fused estimate.
    converged_sd_ms: Vec<f64>,
    /// Per sensor with independent twins: seconds of (its own) motion after which the fused
    /// offset σ first came within `converged_sd_ms`.
    fused_converged_after: Vec<Option<f64>>,
}

impl LiveClocks {
    /// `reference_r[g]`: the covariance of one sample of group g's reference stream (mm²).
    pub fn new(sensors: &[LiveSensor], reference_r: &[Matrix<3, 3>]) -> Result<Self, ClockError> {
        let groups = reference_r.len();
        let mut members: Vec<Vec<&LiveSensor>> = vec![Vec::new(); groups];
        let mut index = Vec::with_capacity(sensors.len());
        for s in sensors {
            let g = match s.role {
                LiveRole::Reference { group } | LiveRole::Online { group, .. } => group,
            };
            if g >= groups {
                return Err(ClockError::BadParameter { name: "clock group of a sensor", value: g as f64, why: "must be below the number of reference streams" });
            }
            if matches!(s.role, LiveRole::Online { .. }) {
                members[g].push(s);
                index.push(members[g].len() - 1);
            } else {
                index.push(0);
            }
        }
        let groups = members
            .iter()
            .zip(reference_r)
            .map(|(m, r)| {
                if m.is_empty() {
                    return Ok(None);
                }
                let names: Vec<&str> = m.iter().map(|s| s.name.as_str()).collect();
                let mut cfg = ClockEstimatorConfig::new(&names, Matrix::<3, 3>::identity(), *r);
                for (k, s) in m.iter().enumerate() {
                    cfg.r[k] = s.r;
                    cfg.sensors[k].1 = s.filter;
                }
                // Every offset hypothesis must find the reference at its time, or none learns
                // (bank.rs): a sample waits for the reference as far ahead as the earliest
                // hypothesis looks, from wherever in the prior the true offset is (the whole span
                // of hypotheses: a 700 ms offset under a 0 ± 300 ms search never learned with the
                // 500 ms wait), and the history reaches back as far as the latest does.
                let (ahead_ms, behind_ms) = m.iter().fold((0.0f64, 0.0f64), |(a, b), s| {
                    let f = &s.filter;
                    let range = f.bank_range_sd * f.prior_offset_sd_ms;
                    (a.max(range - f.prior_offset_ms), b.max(range + f.prior_offset_ms))
                });
                let ms = |v: f64| (v * 1e6).round() as Nanos;
                cfg.max_wait_ns = cfg.max_wait_ns.max(ms(ahead_ms + behind_ms) + REFERENCE_MARGIN_NS);
                cfg.reference.history_ns = cfg.reference.history_ns.max(ms(behind_ms) + cfg.max_wait_ns + REFERENCE_MARGIN_NS);
                ClockEstimator::new(cfg).map(Some)
            })
            .collect::<Result<Vec<_>, _>>()?;
        let n = sensors.len();
        Ok(LiveClocks {
            groups,
            roles: sensors.iter().map(|s| s.role).collect(),
            index,
            names: sensors.iter().map(|s| s.name.clone()).collect(),
            anchor: vec![None; n],
            velocity: vec![Vector::<3>::zeros(); n],
            last_t: vec![None; n],
            held: vec![0; n],
            refused: vec![0; n],
            twins: vec![Vec::new(); n],
            independent: vec![Vec::new(); n],
            converged_sd_ms: sensors.iter().map(|s| s.filter.converged_sd_ms).collect(),
            fused_converged_after: vec![None; n],
        })
    }

    /// Group `group`'s reference-sample covariance from now on (a group without online sensors
    /// has no estimator: nothing to set).
    pub fn set_reference_r(&mut self, group: usize, r: Matrix<3, 3>) -> Result<(), ClockError> {
        match self.groups.get_mut(group) {
            Some(Some(g)) => g.set_reference_r(r),
            _ => Ok(()),
        }
    }

    /// `twin` (an online entry, e.g. a second coil of the same tracker read against its own
    /// reference stream) estimates the same clock as `sensor`: `sensor`'s samples are placed, and
    /// its estimate reported, by the streams together (`combine`).
    pub fn link(&mut self, sensor: usize, twin: usize) {
        if sensor < self.twins.len() && twin < self.roles.len() && twin != sensor {
            self.twins[sensor].push(twin);
        }
    }

    /// `twin` (an online entry) estimates the same clock as `sensor` from errors largely of its
    /// own (e.g. the coil's axis against the reference tool's, where `link`'s streams are all
    /// positions sharing the reference tip's noise): the two offsets are fused (`fuse`).
    pub fn link_independent(&mut self, sensor: usize, twin: usize) {
        if sensor < self.independent.len() && twin < self.roles.len() && twin != sensor {
            self.independent[sensor].push(twin);
        }
    }

    /// Whether group `group` estimates any clock (and so wants its reference stream).
    pub fn wants(&self, group: usize) -> bool {
        self.groups.get(group).is_some_and(Option::is_some)
    }

    /// A sample of group `group`'s reference stream beyond the reference sensors' own
    /// (reference clock, mm). Counted against `sensor` if refused.
    pub fn reference(&mut self, group: usize, sensor: usize, t_ns: Nanos, z: &Vector<3>) {
        if let Some(Some(e)) = self.groups.get_mut(group) {
            self.refused[sensor] += u64::from(e.push_reference(t_ns, z).is_err());
        }
    }

    /// A sample of the clock of online sensor `sensor` from another stream (its own clock).
    pub fn observe(&mut self, sensor: usize, t_sensor_ns: Nanos, z: &Vector<3>, r: &Matrix<3, 3>) {
        if let LiveRole::Online { group, .. } = self.roles[sensor] {
            let e = self.groups[group].as_mut().expect("built for its members");
            self.refused[sensor] += u64::from(e.update(self.index[sensor], t_sensor_ns, z, Some(r)).is_err());
        }
    }

    /// A sample of `sensor` (its own clock, position in Reference): `learn` from it, then `place`
    /// it.
    pub fn sample(&mut self, sensor: usize, t_sensor_ns: Nanos, z: &Vector<3>, r: &Matrix<3, 3>) -> Option<(Nanos, Matrix<3, 3>)> {
        self.learn(sensor, t_sensor_ns, z, r);
        self.place(sensor, t_sensor_ns, z)
    }

    /// Feeds a sample of `sensor` to its group: as the reference stream, or as its clock's data
    /// if it feeds. (The costly part, before a bank has collapsed; a service may do it after the
    /// output that the sample's `place` allowed has gone out.)
    pub fn learn(&mut self, sensor: usize, t_sensor_ns: Nanos, z: &Vector<3>, r: &Matrix<3, 3>) {
        match self.roles[sensor] {
            LiveRole::Reference { group } => self.reference(group, sensor, t_sensor_ns, z),
            LiveRole::Online { group, feeds: true } => {
                let e = self.groups[group].as_mut().expect("built for its members");
                self.refused[sensor] += u64::from(e.update(self.index[sensor], t_sensor_ns, z, Some(r)).is_err());
            }
            LiveRole::Online { feeds: false, .. } => {}
        }
    }

    /// The reference time of a sample of `sensor` by the estimate as it stands, and the
    /// covariance its timing uncertainty adds; `None` (held back, counted) if that time is not
    /// after the sensor's previous one.
    pub fn place(&mut self, sensor: usize, t_sensor_ns: Nanos, z: &Vector<3>) -> Option<(Nanos, Matrix<3, 3>)> {
        let mapped = match self.roles[sensor] {
            LiveRole::Reference { .. } => MappedTime { t_ns: t_sensor_ns, sd_ns: 0.0, converged: true },
            LiveRole::Online { .. } if self.twins[sensor].is_empty() && self.independent[sensor].is_empty() => self.own_time(sensor, t_sensor_ns).expect("its own index"),
            LiveRole::Online { .. } => {
                // Relative to the sensor's stamp (f64 keeps the nanoseconds): t_ref − t_sensor
                // is minus the offset.
                let relative = |s: usize| {
                    let m = self.own_time(s, t_sensor_ns)?;
                    Some(((m.t_ns - t_sensor_ns) as f64, m.sd_ns, self.own(s)?.motion_s > 0.0))
                };
                let streams: Vec<(f64, f64, bool)> = self.streams(sensor).filter_map(relative).collect();
                let (dt, sd_ns, _) = combine(&streams);
                let others: Vec<(f64, f64, bool)> = self.independent[sensor].iter().filter_map(|&s| relative(s)).collect();
                let converged_sd_ms = self.converged_sd_ms[sensor];
                let (dt, sd_ns, agree) = fuse((dt, sd_ns), &others);
                if !others.is_empty() && agree && sd_ns <= converged_sd_ms * 1e6 && self.fused_converged_after[sensor].is_none() {
                    let motion_s = self.own(sensor).map_or(0.0, |e| e.motion_s);
                    if motion_s > 0.0 {
                        self.fused_converged_after[sensor] = Some(motion_s);
                    }
                }
                MappedTime { t_ns: t_sensor_ns + dt.round() as Nanos, sd_ns, converged: false }
            }
        };
        if self.last_t[sensor].is_some_and(|last| mapped.t_ns <= last) {
            self.held[sensor] += 1;
            return None;
        }
        self.last_t[sensor] = Some(mapped.t_ns);
        let v = self.speed(sensor, mapped.t_ns, z);
        Some((mapped.t_ns, timing_covariance(&v, mapped.sd_ns)))
    }

    /// The best guess of `t_sensor_ns` on the reference clock, converged or not (to look up a
    /// pose another sensor took at about that time).
    pub fn guess(&self, sensor: usize, t_sensor_ns: Nanos) -> Nanos {
        self.estimate(sensor).map_or(t_sensor_ns, |c| c.clock.to_reference(t_sensor_ns))
    }

    /// The clock estimate of an online sensor (its streams together, `combine`); `None` for a
    /// reference sensor.
    pub fn estimate(&self, sensor: usize) -> Option<ClockEstimate> {
        let own = self.own(sensor)?;
        if self.twins[sensor].is_empty() && self.independent[sensor].is_empty() {
            return Some(own);
        }
        let all: Vec<ClockEstimate> = self.streams(sensor).filter_map(|s| self.own(s)).collect();
        let (offset_ns, sd_ns, primary) = combine(&all.iter().map(|e| (e.clock.offset_ns as f64, e.offset_sd_ns, e.motion_s > 0.0)).collect::<Vec<_>>());
        // The primary stream reports the rest (drift, counts, motion); not converged while the
        // streams disagree.
        let mut e = all[primary].clone();
        e.clock.offset_ns = offset_ns.round() as Nanos;
        e.offset_sd_ns = sd_ns;
        e.converged = all[primary].converged && sd_ns <= all[primary].offset_sd_ns * (1.0 + 1e-9);
        let others: Vec<(f64, f64, bool)> = self.independent[sensor].iter().filter_map(|&s| self.own(s)).map(|o| (o.clock.offset_ns as f64, o.offset_sd_ns, o.motion_s > 0.0)).collect();
        if !others.is_empty() {
            let converged_sd_ms = self.converged_sd_ms[sensor];
            let (offset_ns, sd_ns, agree) = fuse((offset_ns, sd_ns), &others);
            e.clock.offset_ns = offset_ns.round() as Nanos;
            e.offset_sd_ns = sd_ns;
            e.converged = if agree { sd_ns <= converged_sd_ms * 1e6 } else { e.converged };
            e.converged_after_motion_s = match (e.converged_after_motion_s, self.fused_converged_after[sensor]) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            };
        }
        Some(e)
    }

    /// Each stream `sensor`'s clock is read from, by name, with its own estimate: the sensor's
    /// own first, then those linked to it (`link`, `link_independent`). Empty for a reference
    /// sensor; one entry for a clock read from one stream.
    pub fn streams_of(&self, sensor: usize) -> Vec<(String, ClockEstimate)> {
        if sensor >= self.roles.len() {
            return Vec::new();
        }
        self.streams(sensor).chain(self.independent[sensor].iter().copied()).filter_map(|s| Some((self.names[s].clone(), self.own(s)?))).collect()
    }

    /// The entry's own estimate (its own stream only).
    fn own(&self, sensor: usize) -> Option<ClockEstimate> {
        match self.roles.get(sensor)? {
            LiveRole::Reference { .. } => None,
            LiveRole::Online { group, .. } => self.groups[*group].as_ref()?.estimate(self.index[sensor]),
        }
    }

    fn own_time(&self, sensor: usize, t_sensor_ns: Nanos) -> Option<MappedTime> {
        match self.roles.get(sensor)? {
            LiveRole::Reference { .. } => None,
            LiveRole::Online { group, .. } => self.groups[*group].as_ref()?.to_reference(self.index[sensor], t_sensor_ns),
        }
    }

    /// The sensor's own stream, then its twins'.
    fn streams(&self, sensor: usize) -> impl Iterator<Item = usize> + '_ {
        std::iter::once(sensor).chain(self.twins[sensor].iter().copied())
    }

    /// Every online sensor's estimate, by name, in sensor order.
    pub fn estimates(&self) -> Vec<(String, ClockEstimate)> {
        (0..self.roles.len()).filter_map(|s| self.estimate(s).map(|e| (self.names[s].clone(), e))).collect()
    }

    /// The tip velocity of `sensor` from its own samples ≥ 100 ms apart (zero until two).
    fn speed(&mut self, sensor: usize, t_ns: Nanos, z: &Vector<3>) -> Vector<3> {
        match self.anchor[sensor] {
            None => self.anchor[sensor] = Some((t_ns, *z)),
            Some((t0, z0)) if t_ns - t0 >= VELOCITY_BASELINE_NS => {
                self.velocity[sensor] = (z - z0) / ((t_ns - t0) as f64 * 1e-9);
                self.anchor[sensor] = Some((t_ns, *z));
            }
            Some(_) => {}
        }
        self.velocity[sensor]
    }
}

/// One clock seen through several streams, each `(value, σ, informed)` (informed: it has seen
/// motion), the sensor's own first; returns (value, σ, the primary stream). The primary is the
/// sensor's own (or, if it has seen no motion, the first that has); its value if every other
/// informed stream agrees with it (χ²₁ at 99.9 %), else the equal-weight mixture of it and those
/// that disagree, so that the σ covers the disagreement. Neither fused as independent (the streams share the reference tool's noise
/// and the sensor's timing) nor the least σ taken: that picks whichever stream is most
/// overconfident (measured: r3-blackout's drift NEES 7.2 → 15.7, r4-geometry's offset NEES
/// 0.72 → 2.99). The other streams are a check that makes a lost clock say so.
fn combine(streams: &[(f64, f64, bool)]) -> (f64, f64, usize) {
    const AGREE_CHI2: f64 = 10.83;
    // The primary: the sensor's own, unless it has seen no motion and another has.
    let first = streams.iter().position(|s| s.2).unwrap_or(0);
    let (m, sd, _) = streams[first];
    let apart: Vec<(f64, f64)> = streams
        .iter()
        .enumerate()
        .filter(|&(k, s)| k != first && s.2 && (s.0 - m).powi(2) > AGREE_CHI2 * (s.1 * s.1 + sd * sd))
        .map(|(_, s)| (s.0, s.1))
        .chain(std::iter::once((m, sd)))
        .collect();
    if apart.len() == 1 {
        return (m, sd, first);
    }
    let n = apart.len() as f64;
    let mean = apart.iter().map(|s| s.0).sum::<f64>() / n;
    let var = apart.iter().map(|s| s.1 * s.1 + (s.0 - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt(), first)
}

/// How much of the smaller of two streams' error variances the axis and position streams of one
/// coil share (their cross-covariance, `fuse`). Both are read against one marker at one time, and
/// a distorted field bends the coil's axis where it shifts its position. EM clock offset NEES over
/// 50 runs, seeds 201+ (band [0.65, 1.43]), fused as independent → sharing 0.5 → 0.7:
/// `docs/rooms/r2-metal` (moving metal) – → 1.53 → 1.38, or-hard 1.99 → 1.39 → 1.24, or-ndi-rates
/// 1.12 → 0.82 → 0.77 (30 runs: `distortion` 1.73, r14-edge 1.75 as independent).
const SHARED_ERROR: f64 = 0.7;

/// One clock's estimate `(value, σ)` fused with others of it from streams of their own
/// `(value, σ, informed)` (an uninformed one, no motion seen, is its prior and is left out):
/// pairwise as two correlated estimates (Bar-Shalom & Campo 1986), their cross-covariance
/// `SHARED_ERROR` × the smaller variance, so that the weights stay in [0, 1] and a stream never
/// makes the clock surer than an independent one could. Returns (value, σ, whether they agree);
/// where a stream disagrees (χ²₁ at 99.9 %) the first is returned as it is: the others are aids
/// to it, not judges of it (`combine`'s streams are). With the mixture instead, a wrong
/// `clock_axis` (the coil's x for its z) lost the clock: or-ndi-rates, 30 runs, 3 converged, 68 ms
/// off; the first alone, 28 converged, 1.9 ms off.
fn fuse(first: (f64, f64), others: &[(f64, f64, bool)]) -> (f64, f64, bool) {
    const AGREE_CHI2: f64 = 10.83;
    let informed: Vec<(f64, f64)> = others.iter().filter(|s| s.2 && s.1 > 0.0 && s.1.is_finite()).map(|s| (s.0, s.1)).collect();
    if informed.is_empty() || !(first.1 > 0.0 && first.1.is_finite()) {
        return (first.0, first.1, true);
    }
    let cross = |v1: f64, v2: f64| SHARED_ERROR * v1.min(v2);
    let v = first.1 * first.1;
    // The check as `combine`'s, on the sum of the variances (their shared part is a guess: the
    // difference's own variance, smaller by 2c, flagged agreeing streams as apart, and the
    // mixture then made the clock underconfident: or-ndi-rates seeds 1001+, offset NEES 0.57).
    if informed.iter().any(|s| (s.0 - first.0).powi(2) > AGREE_CHI2 * (v + s.1 * s.1)) {
        return (first.0, first.1, false);
    }
    let (mut m, mut v) = (first.0, v);
    for (m2, sd2) in informed {
        let (v2, c) = (sd2 * sd2, cross(v, sd2 * sd2));
        // x = w x₁ + (1 − w) x₂, w = (v₂ − c)/(v₁ + v₂ − 2c); var = (v₁v₂ − c²)/(v₁ + v₂ − 2c).
        let den = v + v2 - 2.0 * c;
        let w = (v2 - c) / den;
        m = w * m + (1.0 - w) * m2;
        v = (v * v2 - c * c) / den;
    }
    (m, v.sqrt(), true)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sensors() -> Vec<LiveSensor> {
        let r = Matrix::<3, 3>::identity() * 0.01;
        vec![
            LiveSensor { name: "optical".into(), role: LiveRole::Reference { group: 0 }, r, filter: OffsetFilterConfig::default() },
            LiveSensor { name: "em".into(), role: LiveRole::Online { group: 0, feeds: true }, r, filter: OffsetFilterConfig::default() },
        ]
    }

    #[test]
    fn a_moving_tip_finds_the_offset_and_its_samples_get_reference_times() {
        let mut live = LiveClocks::new(&sensors(), &[Matrix::<3, 3>::identity() * 0.01]).unwrap();
        let path = |t: f64| Vector::<3>::new(40.0 * (1.3 * t).sin(), 30.0 * (0.7 * t).cos(), 10.0 * t.sin());
        let offset_ns = 60_000_000; // EM 60 ms ahead
        let (mut early, mut late) = (None, None);
        for k in 0..1200 {
            let t = k as i64 * 25_000_000;
            assert_eq!(live.sample(0, t, &path(t as f64 * 1e-9), &(Matrix::<3, 3>::identity() * 0.01)).unwrap().0, t);
            let em = live.sample(1, t + offset_ns, &path(t as f64 * 1e-9), &(Matrix::<3, 3>::identity() * 0.01));
            if k == 5 {
                early = em;
            }
            if k == 1199 {
                late = em.map(|(t_ref, c)| (t_ref - t, c));
            }
        }
        // Before any motion was seen the time is the prior's (offset 0) with σ ~100 ms on a
        // moving tip: a large timing covariance.
        let (t_early, c_early) = early.unwrap();
        assert_eq!(t_early, 5 * 25_000_000 + offset_ns);
        assert!(c_early.trace() > 1.0, "{c_early}");
        // After 30 s: within a millisecond, and the timing covariance is small.
        let (err, c) = late.unwrap();
        let e = live.estimate(1).unwrap();
        assert!(e.converged && (err as f64).abs() < 1e6, "error {err} ns, {e:?}");
        assert!(c.trace() < 0.01 * c_early.trace());
        assert_eq!(live.estimates().len(), 1);
        assert!(live.estimate(0).is_none());
        // Held back: only where the estimate jumped back by more than a sample spacing (when
        // the hypotheses collapse), a few of 1200.
        assert!(live.held[1] <= 12 && live.refused[1] == 0, "held {} refused {}", live.held[1], live.refused[1]);
        // A sample not after its predecessor is held back and counted.
        assert!(live.sample(0, 0, &path(0.0), &(Matrix::<3, 3>::identity() * 0.01)).is_none());
        assert_eq!(live.held[0], 1);
    }

    #[test]
    fn a_group_without_a_reference_stream_is_refused() {
        let r = [Matrix::<3, 3>::identity()];
        let mut s = sensors();
        s[1].role = LiveRole::Online { group: 1, feeds: true };
        assert!(matches!(LiveClocks::new(&s, &r), Err(ClockError::BadParameter { .. })));
    }

    /// Streams of one clock: the sensor's own when the others agree; the mixture of those that
    /// disagree (its σ covering them) when not; an informed stream before an uninformed own.
    #[test]
    fn streams_of_one_clock_combine_to_the_own_or_to_a_mixture_that_covers_them() {
        // Agreeing (2 ms apart at σ 1 and 3 ms): the own stream as it is.
        assert_eq!(combine(&[(10.0, 1.0, true), (12.0, 3.0, true)]), (10.0, 1.0, 0));
        // An uninformed stream never disagrees.
        assert_eq!(combine(&[(10.0, 1.0, true), (90.0, 1.0, false)]), (10.0, 1.0, 0));
        // 100 ms apart at σ 2 and 3: the mixture, mean between, σ ≥ half the gap.
        let (m, sd, _) = combine(&[(-80.0, 2.0, true), (20.0, 3.0, true)]);
        assert!((m + 30.0).abs() < 1e-9 && sd >= 50.0 && sd < 51.0, "{m} ± {sd}");
        // The own stream has seen no motion (its prior), the other has: the other.
        assert_eq!(combine(&[(0.0, 99.0, false), (60.0, 2.0, true)]), (60.0, 2.0, 1));
    }

    /// Streams of one clock from errors largely their own: fused as correlated estimates; the
    /// first alone while the other is uninformed, and when they disagree.
    #[test]
    fn streams_with_errors_of_their_own_fuse_and_a_disagreeing_one_is_left_out() {
        // Two of σ 3 ms sharing 0.7 of their variance: σ² = 9 (1 + 0.7)/2, the mean between.
        let (m, sd, agree) = fuse((10.0, 3.0), &[(12.0, 3.0, true)]);
        assert!(agree && (sd * sd - 7.65).abs() < 1e-12 && (m - 11.0).abs() < 1e-12, "{m} ± {sd}");
        // A wide stream (σ 100, e.g. not yet past its prior) adds next to nothing, never takes a
        // negative weight, never makes the other surer.
        let (m, sd, _) = fuse((10.0, 3.0), &[(0.0, 100.0, true)]);
        assert!((m - 10.0).abs() < 0.01 && sd <= 3.0 && sd > 2.99, "{m} ± {sd}");
        let (m, sd, _) = fuse((0.0, 100.0), &[(10.0, 3.0, true)]);
        assert!((m - 10.0).abs() < 0.01 && sd <= 3.0 && sd > 2.99, "{m} ± {sd}");
        assert_eq!(fuse((10.0, 3.0), &[(50.0, 1.0, false)]), (10.0, 3.0, true));
        // 40 ms apart at σ 3: not fused, the first as it is.
        assert_eq!(fuse((10.0, 3.0), &[(50.0, 3.0, true)]), (10.0, 3.0, false));
    }

    /// A clock with an independent twin: its estimate is the fusion, converged (and when, in
    /// motion) by the fused σ.
    #[test]
    fn an_independent_twin_makes_the_clock_surer_than_either_stream() {
        let r = Matrix::<3, 3>::identity() * 0.25;
        let mut s = sensors();
        s[1].r = r;
        s.push(LiveSensor { name: "em axis".into(), role: LiveRole::Online { group: 1, feeds: false }, r, filter: OffsetFilterConfig::default() });
        let mut live = LiveClocks::new(&s, &[r, r]).unwrap();
        live.link_independent(1, 2);
        let path = |t: f64| Vector::<3>::new(40.0 * (1.3 * t).sin(), 30.0 * (0.7 * t).cos(), 10.0 * t.sin());
        let axis = |t: f64| Vector::<3>::new(100.0 * (0.9 * t).sin(), 100.0 * (0.9 * t).cos(), 0.0);
        let offset_ns = 40_000_000;
        let mut rng = 1u64;
        let mut noise = || {
            // A small LCG: uniform ±0.5 mm, σ 0.29 (within r's 0.5).
            rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (rng >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        for k in 0..800 {
            let t = k as i64 * 25_000_000;
            let ts = t as f64 * 1e-9;
            live.sample(0, t, &path(ts), &r);
            live.reference(1, 0, t, &axis(ts));
            let n = Vector::<3>::new(noise(), noise(), noise());
            live.sample(1, t + offset_ns, &(path(ts) + n), &r);
            let n = Vector::<3>::new(noise(), noise(), noise());
            live.observe(2, t + offset_ns, &(axis(ts) + n), &r);
        }
        let fused = live.estimate(1).unwrap();
        let (own, twin) = (live.own(1).unwrap(), live.own(2).unwrap());
        assert!(fused.offset_sd_ns < own.offset_sd_ns.min(twin.offset_sd_ns), "{} vs {} and {}", fused.offset_sd_ns, own.offset_sd_ns, twin.offset_sd_ns);
        let err_ms = (fused.clock.offset_ns - offset_ns) as f64 * 1e-6;
        assert!(err_ms.abs() < 3.0 * fused.offset_sd_ns * 1e-6 + 0.05, "{err_ms} ms at σ {}", fused.offset_sd_ns * 1e-6);
        assert!(fused.converged && fused.converged_after_motion_s.is_some());
        let streams = live.streams_of(1);
        assert_eq!(streams.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>(), ["em", "em axis"]);
        assert_eq!(streams[1].1.offset_sd_ns, twin.offset_sd_ns);
        assert!(live.streams_of(0).is_empty());
    }
}
