//! Local tracker: one per sensor. Turns that sensor's timestamped 3-D position measurements into
//! local tracks (the patent's Eq. 2–4): state estimate, covariance, and the gain, H and R of the
//! update, which the fusion center needs for the cross-covariances.
//!
//! Each emitted track carries a per-tracker sequence number (`seq`, 0, 1, 2, … over the tracker's
//! life, re-initialisations included): the fusion center uses it to place a sensor's tracks that
//! arrive out of order and to notice one that never arrives (fusion/center.rs).
//!
//! Gating (`GateConfig`): a measurement whose NIS ν'S⁻¹ν exceeds the χ²(3) quantile of the gate
//! probability (default 0.9999: 21.11) is refused (`TrackerError::Gated`) and changes nothing, like
//! every other refusal; no track, no sequence number. After `reinit_after` consecutive gated
//! measurements (default 3: a false run has probability 1e-12) the tracker re-initialises from the
//! measurement that completed the run (a sensor that jumped: a moved marker, a bumped field
//! generator) and emits an initialising track (`update: None`). Refusals are counted by reason
//! (`rejections()`).

use crate::error::TrackerError;
use crate::filters::{check_covariance, check_finite, joseph_update_position, symmetrize, KalmanFilter, Update};
use crate::models::MotionModel;
use crate::stats::chi2_quantile;
use crate::{Clock, Matrix, Nanos, Vector};

/// One local track: the filtered estimate at reference time `t_ns`, and the update that made it.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalTrack<const N: usize> {
    pub t_ns: Nanos,
    pub x: Vector<N>,
    pub p: Matrix<N, N>,
    /// `None` for the initialising measurement (the track is then the measurement itself).
    pub update: Option<Update<N, 3>>,
    pub r: Matrix<3, 3>,
    /// The tracker's sequence number of this track: 0 for its first, then +1 per emitted track.
    pub seq: u64,
    /// A nonlinear tracker's update as the fusion center needs it (range_tracker.rs); `None` for
    /// a position update, which the center makes from `update`'s gain.
    pub linearised: Option<Box<Linearised<N>>>,
}

/// An update of the motion state given by its effect on the error: e⁺ = A e⁻ + w with
/// Cov(w) = `noise` (K R K' for a linear update; a nonlinear tracker's also carries what its own
/// extra states add).
#[derive(Debug, Clone, PartialEq)]
pub struct Linearised<const N: usize> {
    pub a: Matrix<N, N>,
    pub noise: Matrix<N, N>,
}

/// NIS gating of a local tracker (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateConfig {
    /// Gate probability: measurements with NIS above the χ²(3) quantile of it are refused.
    /// `None`: no gating.
    pub probability: Option<f64>,
    /// Re-initialise after this many consecutive gated measurements (`None`: never).
    pub reinit_after: Option<u32>,
    /// A measurement more than this after the last update restarts the track instead of being
    /// gated (`None`: never): a track coasted past its sensor's stale timeout is no test of a
    /// measurement — its velocity, held over the gap, puts the prediction anywhere (a coil back
    /// from out of the volume after 1.6 s at 300 mm/s was gated twice against a prediction
    /// 0.5 m off, and that prediction was the output meanwhile).
    pub restart_after_ns: Option<Nanos>,
}

impl Default for GateConfig {
    fn default() -> Self {
        Self { probability: Some(0.9999), reinit_after: Some(3), restart_after_ns: None }
    }
}

impl GateConfig {
    /// No gating at all (every finite measurement is used).
    pub fn off() -> Self {
        Self { probability: None, reinit_after: None, restart_after_ns: None }
    }
}

/// Measurements a local tracker refused, per reason, and its re-initialisations.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TrackerRejections {
    /// NIS above the gate.
    pub gated: u64,
    /// Re-initialisations after a run of `reinit_after` gated measurements (the measurement that
    /// completed the run is used, so it is not counted in `gated`).
    pub reinitialised: u64,
    /// Non-finite z or R entries.
    pub non_finite: u64,
    /// R not symmetric or not positive definite.
    pub bad_covariance: u64,
    pub duplicate: u64,
    pub time_went_backwards: u64,
    /// The update itself failed (S not positive definite).
    pub numerical: u64,
}

impl TrackerRejections {
    /// Adds `o`'s counts to these (a restarted tracker's, handed on).
    pub fn add(&mut self, o: &TrackerRejections) {
        self.gated += o.gated;
        self.reinitialised += o.reinitialised;
        self.non_finite += o.non_finite;
        self.bad_covariance += o.bad_covariance;
        self.duplicate += o.duplicate;
        self.time_went_backwards += o.time_went_backwards;
        self.numerical += o.numerical;
    }

    /// Every refused measurement (re-initialisations are not refusals).
    pub fn total(&self) -> u64 {
        self.gated + self.non_finite + self.bad_covariance + self.duplicate + self.time_went_backwards + self.numerical
    }
}

/// Settings of a local tracker.
#[derive(Debug, Clone)]
pub struct LocalTrackerConfig {
    /// Sensor name, used in every error.
    pub sensor: String,
    /// The sensor's clock; measurements carry sensor time and tracks carry reference time.
    pub clock: Clock,
    /// Default measurement covariance (mm²), used when a measurement brings none.
    pub r: Matrix<3, 3>,
    /// Prior variance of each derivative above position at initialisation ((mm/s)², (mm/s²)², ...).
    pub init_derivative_var: [f64; 2],
}

/// A Kalman local tracker over motion model `M` with state dimension `N`.
///
/// Time policy: reference times must increase strictly. An equal timestamp is a duplicate and a
/// smaller one is out of order; both are refused with an error (reordering late data is the fusion
/// center's job, which keeps a reorder buffer). A refused measurement leaves the tracker untouched.
pub struct LocalTracker<const N: usize> {
    pub config: LocalTrackerConfig,
    model: Box<dyn MotionModel<N>>,
    filter: Option<KalmanFilter<N>>,
    last_t: Option<Nanos>,
    gate: GateConfig,
    /// χ²(3) quantile of `gate.probability` (∞ without gating).
    gate_threshold: f64,
    /// Consecutive gated measurements so far.
    gated_run: u32,
    next_seq: u64,
    rejections: TrackerRejections,
}

impl<const N: usize> LocalTracker<N> {
    /// A tracker without a gate (as before gating existed: every caller of `new` keeps its
    /// numbers); `with_gate(config, GateConfig::default(), model)` for the default gate.
    pub fn new(config: LocalTrackerConfig, model: Box<dyn MotionModel<N>>) -> Result<Self, TrackerError> {
        Self::with_gate(config, GateConfig::off(), model)
    }

    /// A tracker with gate `gate` (`GateConfig::off()` for none).
    pub fn with_gate(config: LocalTrackerConfig, gate: GateConfig, model: Box<dyn MotionModel<N>>) -> Result<Self, TrackerError> {
        check_covariance("default measurement covariance R", &config.r)
            .map_err(|source| TrackerError::Filter { sensor: config.sensor.clone(), source })?;
        let bad = |name, value: f64, why| TrackerError::Filter { sensor: config.sensor.clone(), source: crate::FilterError::BadParameter { name, value, why } };
        let gate_threshold = match gate.probability {
            None => f64::INFINITY,
            Some(p) if p > 0.0 && p < 1.0 => chi2_quantile(p, 3.0),
            Some(p) => return Err(bad("gate probability", p, "must be in (0, 1)")),
        };
        if gate.reinit_after == Some(0) {
            return Err(bad("reinit_after", 0.0, "must be at least 1 (or None)"));
        }
        Ok(Self { config, model, filter: None, last_t: None, gate, gate_threshold, gated_run: 0, next_seq: 0, rejections: TrackerRejections::default() })
    }

    pub fn gate(&self) -> GateConfig {
        self.gate
    }

    /// The NIS above which a measurement is gated (∞ without gating).
    pub fn gate_threshold(&self) -> f64 {
        self.gate_threshold
    }

    /// Refused measurements by reason, and re-initialisations.
    pub fn rejections(&self) -> TrackerRejections {
        self.rejections
    }

    /// The sequence number the next track will carry (= tracks emitted so far).
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    pub fn sensor(&self) -> &str {
        &self.config.sensor
    }

    pub fn last_time(&self) -> Option<Nanos> {
        self.last_t
    }

    pub fn filter(&self) -> Option<&KalmanFilter<N>> {
        self.filter.as_ref()
    }

    pub fn model(&self) -> &dyn MotionModel<N> {
        self.model.as_ref()
    }

    fn invalid(&self, source: crate::FilterError) -> TrackerError {
        TrackerError::Filter { sensor: self.config.sensor.clone(), source }
    }

    /// Process one measurement taken at sensor time `t_sensor_ns`, with optional covariance.
    /// A refused measurement (any error, `Gated` included) is counted by reason and changes
    /// nothing else.
    pub fn update(&mut self, t_sensor_ns: Nanos, z: &Vector<3>, r: Option<&Matrix<3, 3>>) -> Result<LocalTrack<N>, TrackerError> {
        if let Err(e) = check_finite("measurement z", z.as_slice()) {
            return Err(self.refuse(self.invalid(e)));
        }
        let r = match r {
            Some(r) => {
                if let Err(e) = check_covariance("measurement covariance R", r) {
                    return Err(self.refuse(self.invalid(e)));
                }
                *r
            }
            None => self.config.r,
        };
        let t = self.config.clock.to_reference(t_sensor_ns);
        if let Some(last) = self.last_t {
            if t == last {
                return Err(self.refuse(TrackerError::DuplicateTimestamp { sensor: self.config.sensor.clone(), t_ns: t }));
            }
            if t < last {
                return Err(self.refuse(TrackerError::TimeWentBackwards { sensor: self.config.sensor.clone(), t_ns: t, last_ns: last, tolerance_ns: 0 }));
            }
        }
        let seq = self.next_seq;
        let stale = self.last_t.is_some_and(|last| self.gate.restart_after_ns.is_some_and(|g| t - last > g));
        if stale {
            self.rejections.reinitialised += 1;
        }
        let track = match (&mut self.filter, self.last_t) {
            (Some(f), Some(last)) if !stale => {
                let (dt, model) = (t - last, self.model.as_ref());
                let mut p = model.predict_covariance_over(&f.p, last, t);
                symmetrize(&mut p);
                let (x, p, up) = match joseph_update_position(&model.predict_state(&f.x, dt), &p, z, &r) {
                    Ok(u) => u,
                    Err(source) => return Err(self.refuse(TrackerError::Filter { sensor: self.config.sensor.clone(), source })),
                };
                // `!(≤)`: a NaN NIS is gated too.
                if up.nis <= self.gate_threshold {
                    (f.x, f.p) = (x, p);
                    self.gated_run = 0;
                    LocalTrack { t_ns: t, x, p, update: Some(up), r, seq, linearised: None }
                } else {
                    self.gated_run += 1;
                    if self.gate.reinit_after.is_none_or(|k| self.gated_run < k) {
                        let (nis, threshold) = (up.nis, self.gate_threshold);
                        return Err(self.refuse(TrackerError::Gated { sensor: self.config.sensor.clone(), t_ns: t, nis, threshold }));
                    }
                    // A run of `reinit_after`: the sensor jumped; restart from this measurement.
                    self.gated_run = 0;
                    self.rejections.reinitialised += 1;
                    self.restart(t, z, &r, seq)
                }
            }
            _ => self.restart(t, z, &r, seq),
        };
        self.last_t = Some(t);
        self.next_seq += 1;
        Ok(track)
    }

    /// The initialising track from measurement `z` (the filter restarts from it).
    fn restart(&mut self, t: Nanos, z: &Vector<3>, r: &Matrix<3, 3>, seq: u64) -> LocalTrack<N> {
        let (x, p) = self.initial_state(z, r);
        self.filter = Some(KalmanFilter::new(x, p));
        LocalTrack { t_ns: t, x, p, update: None, r: *r, seq, linearised: None }
    }

    /// Counts a refusal by reason (the tracker is otherwise untouched).
    #[cold]
    fn refuse(&mut self, e: TrackerError) -> TrackerError {
        let c = &mut self.rejections;
        *match &e {
            TrackerError::Gated { .. } => &mut c.gated,
            TrackerError::DuplicateTimestamp { .. } => &mut c.duplicate,
            TrackerError::TimeWentBackwards { .. } => &mut c.time_went_backwards,
            TrackerError::Filter { source: crate::FilterError::NonFinite { .. } | crate::FilterError::NonFiniteEntry { .. }, .. } => &mut c.non_finite,
            TrackerError::Filter { source: crate::FilterError::NotSymmetric { .. } | crate::FilterError::NotPositiveDefinite { .. }, .. } => &mut c.bad_covariance,
            TrackerError::Filter { .. } | TrackerError::Invalid { .. } => &mut c.numerical,
        } += 1;
        e
    }

    fn initial_state(&self, z: &Vector<3>, r: &Matrix<3, 3>) -> (Vector<N>, Matrix<N, N>) {
        let mut x = Vector::<N>::zeros();
        let mut p = Matrix::<N, N>::zeros();
        for i in 0..3 {
            x[i] = z[i];
            for j in 0..3 {
                p[(i, j)] = r[(i, j)];
            }
        }
        for k in 3..N {
            p[(k, k)] = self.config.init_derivative_var[(k / 3 - 1).min(1)];
        }
        (x, p)
    }

    /// The current estimate predicted to reference time `t_ns` (no measurement). `None` before
    /// the first measurement or if `t_ns` is before the last update.
    pub fn predict_to(&self, t_ns: Nanos) -> Option<(Vector<N>, Matrix<N, N>)> {
        let (f, last) = (self.filter.as_ref()?, self.last_t?);
        if t_ns < last {
            return None;
        }
        let mut f = f.clone();
        f.predict_model(self.model.as_ref(), t_ns - last);
        Some((f.x, f.p))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::ConstantVelocity;
    use crate::FilterError;

    fn tracker() -> LocalTracker<6> {
        let cfg = LocalTrackerConfig {
            sensor: "optical".into(),
            clock: Clock::with_offset(5_000_000),
            r: Matrix::<3, 3>::identity() * 0.04,
            init_derivative_var: [1e4, 1e6],
        };
        LocalTracker::with_gate(cfg, GateConfig::default(), Box::new(ConstantVelocity::new(100.0))).unwrap()
    }

    #[test]
    fn refused_inputs_name_the_sensor_and_leave_the_tracker_untouched() {
        let mut t = tracker();
        t.update(1_000_000_000, &Vector::<3>::new(1.0, 2.0, 3.0), None).unwrap();
        t.update(1_016_666_667, &Vector::<3>::new(1.1, 2.0, 3.0), None).unwrap();
        let before = (t.filter().cloned(), t.last_time());

        let e = t.update(1_033_333_333, &Vector::<3>::new(f64::NAN, 0.0, 0.0), None).unwrap_err();
        assert!(matches!(&e, TrackerError::Filter { sensor, source: FilterError::NonFinite { index: 0, .. } } if sensor == "optical"));
        assert!(e.to_string().contains("optical") && e.to_string().contains("NaN"));

        let asym = Matrix::<3, 3>::new(1.0, 0.5, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        let e = t.update(1_033_333_333, &Vector::<3>::zeros(), Some(&asym)).unwrap_err();
        assert!(matches!(e, TrackerError::Filter { source: FilterError::NotSymmetric { .. }, .. }));

        let npd = Matrix::<3, 3>::from_diagonal(&Vector::<3>::new(1.0, -1.0, 1.0));
        let e = t.update(1_033_333_333, &Vector::<3>::zeros(), Some(&npd)).unwrap_err();
        assert!(matches!(e, TrackerError::Filter { source: FilterError::NotPositiveDefinite { .. }, .. }));

        let e = t.update(1_016_666_667, &Vector::<3>::zeros(), None).unwrap_err();
        assert!(matches!(e, TrackerError::DuplicateTimestamp { .. }));
        let e = t.update(1_000_000_000, &Vector::<3>::zeros(), None).unwrap_err();
        assert!(matches!(e, TrackerError::TimeWentBackwards { last_ns: 1_011_666_667, .. }), "{e}");

        assert_eq!((t.filter().cloned(), t.last_time()), before);
    }

    #[test]
    fn tracks_carry_reference_time_and_the_update() {
        let mut t = tracker();
        let a = t.update(1_000_000_000, &Vector::<3>::new(1.0, 2.0, 3.0), None).unwrap();
        assert_eq!(a.t_ns, 995_000_000);
        assert!(a.update.is_none());
        let b = t.update(1_016_666_667, &Vector::<3>::new(1.1, 2.0, 3.0), None).unwrap();
        let up = b.update.unwrap();
        assert_eq!(up.h, crate::models::Position::matrix::<6>());
        assert!(up.nis.is_finite());
    }

    #[test]
    fn sequence_numbers_count_emitted_tracks_only() {
        let mut t = tracker();
        let a = t.update(1_000_000_000, &Vector::<3>::new(1.0, 2.0, 3.0), None).unwrap();
        assert!(t.update(1_000_000_000, &Vector::<3>::zeros(), None).is_err());
        let b = t.update(1_016_666_667, &Vector::<3>::new(1.1, 2.0, 3.0), None).unwrap();
        assert_eq!((a.seq, b.seq, t.next_seq()), (0, 1, 2));
        assert_eq!(t.rejections().duplicate, 1);
    }

    /// A tracker fed a still tip at 60 Hz (σ = 0.2 mm) for 1 s, from `seed`.
    fn settled(gate: GateConfig) -> (LocalTracker<6>, Nanos) {
        let cfg = LocalTrackerConfig { sensor: "em".into(), clock: Clock::with_offset(0), r: Matrix::<3, 3>::identity() * 0.04, init_derivative_var: [1e4, 1e6] };
        let mut t = LocalTracker::with_gate(cfg, gate, Box::new(ConstantVelocity::new(100.0))).unwrap();
        let mut s = 12345u64;
        let mut noise = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.2 * 12f64.sqrt()
        };
        let mut ts = 0;
        for k in 0..60 {
            ts = k * 16_666_667;
            t.update(ts, &Vector::<3>::new(noise(), noise(), noise()), None).unwrap();
        }
        (t, ts)
    }

    #[test]
    fn a_gated_measurement_changes_nothing_and_a_jump_reinitialises() {
        let (mut t, mut ts) = settled(GateConfig::default());
        assert!((t.gate_threshold() - 21.107).abs() < 1e-3, "χ²(3) at 0.9999: {}", t.gate_threshold());
        let before = (t.filter().cloned(), t.last_time(), t.next_seq());
        // The sensor jumps by 20 mm (a bumped field generator) and stays there.
        let jumped = Vector::<3>::new(20.0, 0.0, 0.0);
        for k in 1..=2 {
            ts += 16_666_667;
            let e = t.update(ts, &jumped, None).unwrap_err();
            assert!(matches!(&e, TrackerError::Gated { nis, threshold, .. } if nis > threshold), "{e}");
            assert!(e.to_string().contains("em") && e.to_string().contains("gated"));
            assert_eq!((t.filter().cloned(), t.last_time(), t.next_seq()), before, "gated #{k} changed the tracker");
        }
        // The third in a row re-initialises from it.
        ts += 16_666_667;
        let r = t.update(ts, &jumped, None).unwrap();
        assert!(r.update.is_none() && r.x.fixed_rows::<3>(0) == jumped && r.seq == before.2);
        assert_eq!(t.rejections(), TrackerRejections { gated: 2, reinitialised: 1, ..Default::default() });
        // And tracks from there.
        ts += 16_666_667;
        assert!(t.update(ts, &jumped, None).unwrap().update.is_some());
    }

    #[test]
    fn a_measurement_after_a_stale_gap_restarts_the_track_instead_of_being_gated() {
        // A sensor back after 1.6 s (a coil out of the volume) while the tool moved: the coasted
        // prediction is no test of it. With `restart_after_ns` its first measurement starts the
        // track afresh; without, it is gated against a prediction far from anything.
        let cfg = |restart| GateConfig { probability: Some(0.9999), reinit_after: Some(3), restart_after_ns: restart };
        for (restart, expect_restart) in [(Some(100_000_000), true), (None, false)] {
            let c = LocalTrackerConfig { sensor: "em".into(), clock: Clock::with_offset(0), r: Matrix::<3, 3>::identity() * 0.04, init_derivative_var: [1e4, 1e6] };
            let mut t = LocalTracker::with_gate(c, cfg(restart), Box::new(ConstantVelocity::new(1000.0))).unwrap();
            // Moving at 300 mm/s along x for 1 s, then nothing for 1.6 s; back 300 mm short of
            // where the held velocity puts it (the tool stopped during the gap).
            for k in 0..=40 {
                let s = k as f64 * 0.025;
                t.update(k * 25_000_000, &Vector::<3>::new(300.0 * s, 0.0, 0.0), None).unwrap();
            }
            let back = t.update(2_600_000_000, &Vector::<3>::new(310.0, 0.0, 0.0), None);
            match back {
                Ok(track) if expect_restart => {
                    assert!(track.update.is_none(), "a restart, not an update");
                    assert!((track.x[0] - 310.0).abs() < 1e-9);
                    assert_eq!(t.rejections().reinitialised, 1);
                }
                Err(TrackerError::Gated { .. }) if !expect_restart => assert_eq!(t.rejections().gated, 1),
                other => panic!("restart_after_ns {restart:?}: {other:?}"),
            }
        }
    }

    #[test]
    fn an_outlier_between_good_measurements_is_gated_alone() {
        let (mut t, mut ts) = settled(GateConfig::default());
        ts += 16_666_667;
        assert!(t.update(ts, &Vector::<3>::new(20.0, 0.0, 0.0), None).is_err());
        for _ in 0..5 {
            ts += 16_666_667;
            assert!(t.update(ts, &Vector::<3>::zeros(), None).unwrap().update.is_some());
        }
        assert_eq!((t.rejections().gated, t.rejections().reinitialised), (1, 0));
    }

    #[test]
    fn gating_is_configurable_and_can_be_off() {
        let (mut off, mut ts) = settled(GateConfig::off());
        ts += 16_666_667;
        let tr = off.update(ts, &Vector::<3>::new(20.0, 0.0, 0.0), None).unwrap();
        assert!(tr.update.unwrap().nis > 1000.0);
        // A wider gate (1 − 1e-12) takes a 2 mm step that the default refuses.
        let (mut wide, ts) = settled(GateConfig { probability: Some(1.0 - 1e-12), reinit_after: None, restart_after_ns: None });
        let (mut default, _) = settled(GateConfig::default());
        let step = Vector::<3>::new(1.4, 0.0, 0.0);
        let nis = wide.update(ts + 16_666_667, &step, None).unwrap().update.unwrap().nis;
        assert!(nis > default.gate_threshold() && nis < wide.gate_threshold(), "NIS {nis}");
        assert!(matches!(default.update(ts + 16_666_667, &step, None), Err(TrackerError::Gated { .. })));
        // Never re-initialised without reinit_after.
        let (mut never, mut ts) = settled(GateConfig { probability: Some(0.9999), reinit_after: None, restart_after_ns: None });
        for _ in 0..10 {
            ts += 16_666_667;
            assert!(never.update(ts, &Vector::<3>::new(20.0, 0.0, 0.0), None).is_err());
        }
        assert_eq!(never.rejections().gated, 10);
        let cfg = tracker().config.clone();
        for bad in [GateConfig { probability: Some(1.0), reinit_after: None, restart_after_ns: None }, GateConfig { probability: Some(0.99), reinit_after: Some(0), restart_after_ns: None }] {
            assert!(LocalTracker::<6>::with_gate(cfg.clone(), bad, Box::new(ConstantVelocity::new(1.0))).is_err());
        }
    }
}
