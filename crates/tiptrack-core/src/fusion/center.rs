//! Asynchronous track fusion center (the patent's Eq. 5; fusion-math.md §1): local tracks from N
//! trackers arrive late and in any interleaving; the center keeps their joint error covariance
//! over the arrived update times (joint.rs) in a reorder buffer (reorder.rs), and at a fusion time
//! t_k takes the latest arrived track of each sensor, applies the BLUE (weights.rs) at the joint
//! covariance's own time (the last update at or before t_k) and predicts the fused track to t_k,
//! which equals the BLUE of the tracks predicted to t_k (see `fuse_with`). An update that has not
//! arrived is not used: the result is the optimum over what has arrived.
//!
//! Exactness per sensor (issue 10, item 4). The joint covariance describes a sensor's track only
//! if every earlier update of that sensor went into it, in order: the sensor's later tracks
//! contain them. So each sensor's tracks are applied in the order of their sequence number
//! (`LocalTrack::seq`), one chain per sensor:
//! - a track that arrives ahead of a missing one is held (`Accepted::held`) and placed, exactly,
//!   once the missing one arrives (in-window reordering, counted in `SensorStatus::reordered`);
//! - a real gap — a missing track that can no longer arrive in time (a held track of the sensor
//!   has become older than the window, so the missing, older one would be too late), or a track
//!   refused for any reason (bad input, too late, from the future) while newer tracks of the sensor
//!   will carry its update — is counted (`SensorStatus::gaps`) and the sensor falls back: its next
//!   applied track re-initialises the sensor in the joint covariance from the track's own P with
//!   zero cross-covariances (`JointCovariance::reset_sensor`; `SensorStatus::fallbacks`). P_ii is
//!   exact from there on; the cross blocks are not, until the error of that zero guess has decayed.
//!   The center keeps B = T P₀ T' (T: the sensor's closed-loop transition since the reset, P₀ its
//!   P then), which bounds it: each entry of the cross-covariance error is at most
//!   √(ρ P_ii,kk P_jj,ll) with ρ = max_k B_kk / P_ii,kk. Until ρ ≤ `resync_tolerance` (default
//!   1e-12) the sensor is inexact (`SensorStatus::exact == false`) and the optimal fusion takes the
//!   BLUE of the exact sensors and combines it with each inexact sensor's track by covariance
//!   intersection (ω on the position block): consistent whatever the cross-covariances are. Then
//!   it is exact again and fused by the BLUE with the others.
//! - An initialising track (`update: None`) newer than everything of its sensor starts a new
//!   chain at its own sequence number (a tracker that re-initialised, or a new tracker counting
//!   from 0 again): it resets the sensor exactly as at start-up.
//! A tracker's update track seen before any initialising track of its sensor (once the wait for
//! it has run out) is such a fallback re-initialisation too.

use super::blocks::{sub_gain_cols, sub_gain_rows};
use super::ci::{covariance_intersection, independent, CiCriterion};
use super::error::{FusionError, Rejection, Rejections};
use super::joint::JointCovariance;
use super::reorder::{ReorderBuffer, ReorderStats};
use super::weights::{BlockCov, BlueSolver, PatentTerms};
use crate::filters::{check_covariance, check_finite, check_finite_matrix, symmetrize, Gaussian};
use crate::local_tracker::LocalTrack;
use crate::models::{MotionModel, Position};
use crate::{Matrix, Nanos, Vector};
use std::sync::OnceLock;

/// Settings of a fusion center.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusionCenterConfig {
    /// Number of local trackers; tracks name them 0..sensors.
    pub sensors: usize,
    /// Reorder window: at least the largest expected arrival delay. Older tracks are refused.
    pub window_ns: Nanos,
    /// How far a track's time may be after its arrival time (clock mapping error) before it is
    /// refused as coming from the future.
    pub future_tolerance_ns: Nanos,
}

/// How to combine the local tracks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// BLUE with the exact cross-covariances (the patent's optimum).
    Optimal,
    /// Ignores the cross-covariances (overconfident; for comparison only).
    Independent,
    /// Covariance intersection, for cross-covariances taken as unknown.
    CovarianceIntersection(CiCriterion),
}

/// A fused track at reference time `t_ns`.
#[derive(Debug, Clone, PartialEq)]
pub struct FusedTrack<const N: usize> {
    pub t_ns: Nanos,
    pub x: Vector<N>,
    pub p: Matrix<N, N>,
    /// How many local tracks went in.
    pub tracks_used: usize,
    pub method: Method,
}

/// An accepted track: how many later events it was placed before (0 = in order); their states
/// are recomputed before they are next read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Accepted {
    pub replayed: usize,
    /// The track arrived ahead of an earlier track of its sensor and waits for it (it is placed
    /// when the earlier one arrives, or used as a fallback re-initialisation if it never does).
    pub held: bool,
}

/// Default `resync_tolerance`: a sensor re-initialised after a gap counts as exact again once the
/// bound on its cross-covariance error is below 1e-6 in correlation (ρ ≤ 1e-12).
pub const RESYNC_TOLERANCE: f64 = 1e-12;

/// One sensor's sequence bookkeeping and whether the center's joint covariance is exact for it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorStatus {
    /// The joint covariance describes the sensor's latest applied track exactly (no fallback in
    /// progress).
    pub exact: bool,
    /// The sequence number that continues the sensor's chain.
    pub next_seq: u64,
    /// Tracks held, waiting for an earlier one.
    pub held: usize,
    /// Tracks that arrived ahead of an earlier one and were placed once it came.
    pub reordered: u64,
    /// Sequence numbers given up (never arrived in time, or refused).
    pub gaps: u64,
    /// Fallback re-initialisations (after a gap, or an update seen before any initialising track).
    pub fallbacks: u64,
    /// While inexact: ρ, the bound on the squared correlation error of its cross-covariances.
    pub resync_residual: Option<f64>,
}

/// A track waiting for an earlier one of its sensor.
#[derive(Debug, Clone)]
struct Held<const N: usize> {
    seq: u64,
    t_ns: Nanos,
    arrived: Arrived<N>,
    p: Matrix<N, N>,
}

/// A sensor's chain of sequence numbers (see the module doc).
#[derive(Debug, Clone, Default)]
struct Chain<const N: usize> {
    next: u64,
    /// The next applied track re-initialises the sensor (a gap before it).
    reinit_next: bool,
    /// Sorted by sequence number.
    held: Vec<Held<N>>,
    /// Sequence numbers at or after `next` that were refused: they will never be applied.
    lost: Vec<u64>,
    /// An initialising or fallback track has been applied.
    started: bool,
    reordered: u64,
    gaps: u64,
    fallbacks: u64,
}

/// What the center keeps of one arrived local track.
#[derive(Debug, Clone)]
struct Arrived<const N: usize> {
    sensor: usize,
    x: Vector<N>,
    kind: Kind<N>,
}

/// The rare kinds are boxed: every event is moved in and out of the reorder buffer, at the size
/// of its largest kind.
#[derive(Debug, Clone)]
enum Kind<const N: usize> {
    /// The track's P and R.
    Init(Box<(Matrix<N, N>, Matrix<3, 3>)>),
    /// A = I − KH and K R K', computed once on arrival.
    Update(Box<(Matrix<N, N>, Matrix<N, N>)>),
    /// A position update (H = [I 0]): A = I − KH is applied from K alone, and R enters without
    /// K R K' (joint.rs).
    PositionUpdate { k: Matrix<N, 3>, r: Matrix<3, 3> },
    /// The fallback after a gap: the sensor restarts from the track's own P (joint.rs
    /// `reset_sensor`) and is inexact until resynchronised.
    Reinit(Box<Matrix<N, N>>),
}

/// The center's state after an event: joint covariance, each sensor's latest track (t, x), and
/// for each sensor being resynchronised after a fallback the bound B (module doc).
#[derive(Debug, Default)]
struct State<const N: usize> {
    joint: JointCovariance<N>,
    last: Vec<Option<(Nanos, Vector<N>)>>,
    resync: Vec<Option<Box<Matrix<N, N>>>>,
    /// How many entries of `resync` are `Some`.
    inexact: usize,
}

impl<const N: usize> Clone for State<N> {
    fn clone(&self) -> Self {
        Self { joint: self.joint.clone(), last: self.last.clone(), resync: self.resync.clone(), inexact: self.inexact }
    }
    fn clone_from(&mut self, o: &Self) {
        self.joint.clone_from(&o.joint);
        self.last.clone_from(&o.last);
        if o.inexact > 0 || self.inexact > 0 || self.resync.len() != o.resync.len() {
            self.resync.clone_from(&o.resync);
        }
        self.inexact = o.inexact;
    }
}

/// ρ = max_k B_kk / P_kk (module doc).
fn residual<const N: usize>(b: &Matrix<N, N>, p: &Matrix<N, N>) -> f64 {
    (0..N).map(|k| b[(k, k)] / p[(k, k)]).fold(0.0, f64::max)
}

/// The state after event `e` at `t_ns`, written into `s` from the state `before` it.
fn step<const N: usize>(model: &dyn MotionModel<N>, tol: f64, before: &State<N>, s: &mut State<N>, t_ns: Nanos, e: &Arrived<N>) {
    s.joint.predict_from(&before.joint, model, t_ns);
    if s.last.len() == before.last.len() {
        s.last.copy_from_slice(&before.last); // no per-element clone: recycled states have the length
    } else {
        s.last.clone_from(&before.last);
    }
    match &e.kind {
        Kind::Init(pr) => s.joint.init_sensor(e.sensor, &pr.1, &pr.0),
        Kind::Update(ak) => s.joint.update_sensor(e.sensor, &ak.0, &ak.1),
        Kind::PositionUpdate { k, r } => s.joint.update_sensor_position_r(e.sensor, k, r),
        Kind::Reinit(p) => s.joint.reset_sensor(e.sensor, p),
    }
    s.last[e.sensor] = Some((t_ns, e.x));
    // All `None` in both (the usual case): nothing to copy or update.
    if before.inexact > 0 || s.inexact > 0 || s.resync.len() != before.resync.len() || matches!(e.kind, Kind::Reinit(_)) {
        step_resync(model, tol, before, s, t_ns, e);
    }
}

/// `step` for the resynchronisation bounds B (module doc): B ← Φ B Φ' between events,
/// B ← A B A' at the sensor's updates, B = P at a fallback, gone at an initialisation or once
/// ρ ≤ `tol`.
#[cold]
#[inline(never)]
fn step_resync<const N: usize>(model: &dyn MotionModel<N>, tol: f64, before: &State<N>, s: &mut State<N>, t_ns: Nanos, e: &Arrived<N>) {
    s.resync.clone_from(&before.resync);
    s.inexact = before.inexact;
    if before.inexact > 0 {
        let dt = before.joint.time().map_or(0, |t0| t_ns - t0);
        if dt != 0 {
            let f = model.transition(dt);
            for b in s.resync.iter_mut().flatten() {
                **b = f * **b * f.transpose();
            }
        }
    }
    let i = e.sensor;
    let slot = &mut s.resync[i];
    match (&e.kind, slot.as_mut()) {
        (Kind::Reinit(p), Some(b)) => **b = **p,
        (Kind::Reinit(p), None) => {
            *slot = Some(p.clone());
            s.inexact += 1;
        }
        (Kind::Init(_), Some(_)) => {
            *slot = None;
            s.inexact -= 1;
        }
        (Kind::Update(ak), Some(b)) => **b = ak.0 * **b * ak.0.transpose(),
        (Kind::PositionUpdate { k, .. }, Some(b)) => {
            sub_gain_rows(b, k);
            sub_gain_cols(b, k);
        }
        _ => {}
    }
    if !matches!(e.kind, Kind::Reinit(_)) {
        if let Some(b) = &s.resync[i] {
            if residual(b, &s.joint.block(i, i)) <= tol {
                s.resync[i] = None;
                s.inexact -= 1;
            }
        }
    }
}

/// The track fusion center.
pub struct FusionCenter<const N: usize> {
    config: FusionCenterConfig,
    model: Box<dyn MotionModel<N>>,
    buffer: ReorderBuffer<Arrived<N>, State<N>>,
    /// Per sensor: the newest applied track's time.
    last_accepted: Vec<Option<Nanos>>,
    chains: Vec<Chain<N>>,
    /// Tracks held over all chains.
    held: usize,
    resync_tolerance: f64,
    /// The last optimal fusion's gains at the joint covariance's time when it fell back to CI
    /// for an inexact sensor (else the solver's are used).
    fallback_gains: Option<Vec<Matrix<N, N>>>,
    rejections: Rejections,
    solver: BlueSolver<N>,
    /// Work space: the joint covariance predicted to the fusion time (independent / CI fusion).
    predicted: JointCovariance<N>,
    used: Vec<usize>,
    regularised_fusions: u64,
    /// Interval from the joint covariance's time to the last optimal fusion's time, and the
    /// gains for tracks at the fusion time, made from the solver's when first asked for.
    gains_dt: Nanos,
    gains: OnceLock<Vec<Matrix<N, N>>>,
}

impl<const N: usize> FusionCenter<N> {
    /// `model` must be the local trackers' motion model (their errors share its process noise).
    pub fn new(config: FusionCenterConfig, model: Box<dyn MotionModel<N>>) -> Result<Self, FusionError> {
        if config.sensors == 0 {
            return Err(FusionError::BadParameter { name: "sensors", value: 0.0, why: "a fusion center needs at least one sensor" });
        }
        if config.window_ns < 0 || config.future_tolerance_ns < 0 {
            let value = config.window_ns.min(config.future_tolerance_ns) as f64;
            return Err(FusionError::BadParameter { name: "window_ns / future_tolerance_ns", value, why: "must be non-negative" });
        }
        let base = State { joint: JointCovariance::new(config.sensors), last: vec![None; config.sensors], resync: vec![None; config.sensors], inexact: 0 };
        Ok(Self {
            config,
            model,
            buffer: ReorderBuffer::new(config.window_ns, base),
            last_accepted: vec![None; config.sensors],
            chains: vec![Chain::default(); config.sensors],
            held: 0,
            resync_tolerance: RESYNC_TOLERANCE,
            fallback_gains: None,
            rejections: Rejections::default(),
            solver: BlueSolver::new(),
            predicted: JointCovariance::new(config.sensors),
            used: Vec::with_capacity(config.sensors),
            regularised_fusions: 0,
            gains_dt: 0,
            gains: OnceLock::new(),
        })
    }

    pub fn config(&self) -> &FusionCenterConfig {
        &self.config
    }

    pub fn rejections(&self) -> Rejections {
        self.rejections
    }

    /// The bound ρ below which a sensor re-initialised after a gap counts as exact again
    /// (module doc; default `RESYNC_TOLERANCE`).
    pub fn resync_tolerance(&self) -> f64 {
        self.resync_tolerance
    }

    /// Sets `resync_tolerance` (in (0, 1)); for tracks already held it applies from their next update.
    pub fn set_resync_tolerance(&mut self, tol: f64) -> Result<(), FusionError> {
        if !(tol > 0.0 && tol < 1.0) {
            return Err(FusionError::BadParameter { name: "resync_tolerance", value: tol, why: "must be in (0, 1)" });
        }
        self.resync_tolerance = tol;
        Ok(())
    }

    /// Each sensor's sequence bookkeeping and exactness, after every track accepted so far.
    pub fn sensor_status(&self) -> Vec<SensorStatus> {
        let (m, tol) = (self.model.as_ref(), self.resync_tolerance);
        let latest = self.buffer.state_at_with(Nanos::MAX, |before, s, t, e| step(m, tol, before, s, t, e)).ok();
        self.chains
            .iter()
            .enumerate()
            .map(|(i, c)| {
                let b = latest.as_ref().and_then(|st| st.resync[i].as_ref().map(|b| residual(b, &st.joint.block(i, i))));
                SensorStatus {
                    exact: b.is_none(),
                    next_seq: c.next,
                    held: c.held.len(),
                    reordered: c.reordered,
                    gaps: c.gaps,
                    fallbacks: c.fallbacks,
                    resync_residual: b,
                }
            })
            .collect()
    }

    /// Sequence numbers given up over all sensors (`SensorStatus::gaps`).
    pub fn sequence_gaps(&self) -> u64 {
        self.chains.iter().map(|c| c.gaps).sum()
    }

    pub fn reorder_stats(&self) -> ReorderStats {
        self.buffer.stats()
    }

    /// Optimal fusions whose joint covariance was singular (tracks sharing their start-up prior)
    /// and needed the diagonal loading of `BlueSolver`.
    pub fn regularised_fusions(&self) -> u64 {
        self.regularised_fusions
    }

    /// The latest arrival time seen.
    pub fn now_ns(&self) -> Option<Nanos> {
        self.buffer.now_ns()
    }

    /// A local track of `sensor` arrives at reference time `arrival_ns`. Refused tracks are
    /// counted by reason and change nothing else.
    pub fn on_track(&mut self, sensor: usize, track: &LocalTrack<N>, arrival_ns: Nanos) -> Result<Accepted, Rejection> {
        self.counted(sensor, track, arrival_ns, false)
    }

    /// `on_track` for a track just made by this crate's `LocalTracker` (the pipeline's): the
    /// tracker has checked its R and P is the tracker's symmetrized Joseph update with it, so the
    /// symmetric / positive-definite checks (a third of an in-order arrival's cost) are skipped
    /// and H is its position measurement; every entry is still checked to be finite.
    pub(crate) fn on_tracker_output(&mut self, sensor: usize, track: &LocalTrack<N>, arrival_ns: Nanos) -> Result<Accepted, Rejection> {
        self.counted(sensor, track, arrival_ns, true)
    }

    fn counted(&mut self, sensor: usize, track: &LocalTrack<N>, arrival_ns: Nanos, from_tracker: bool) -> Result<Accepted, Rejection> {
        let r = self.admit(sensor, track, arrival_ns, from_tracker);
        if let Err(e) = &r {
            self.rejections.count(e);
        }
        r
    }

    fn admit(&mut self, sensor: usize, track: &LocalTrack<N>, arrival_ns: Nanos, from_tracker: bool) -> Result<Accepted, Rejection> {
        let sensors = self.config.sensors;
        if sensor >= sensors {
            return Err(Rejection::UnknownSensor { sensor, sensors });
        }
        self.buffer.advance(arrival_ns);
        let (t, seq) = (track.t_ns, track.seq);
        let chain = &mut self.chains[sensor];
        let last = self.last_accepted[sensor];
        // An initialising track newer than the sensor's applied ones needs none of the earlier
        // tracks: it starts a new chain at its sequence number (a re-initialised tracker, or a new
        // one counting from 0 again).
        let restart = track.update.is_none() && last.is_none_or(|l| t > l) && seq != chain.next && !chain.held.iter().any(|h| h.seq == seq);
        let stale = !restart && (seq < chain.next || chain.held.iter().any(|h| h.seq == seq));
        let kind = match self.check(sensor, track, arrival_ns, from_tracker, last, stale) {
            Ok(k) => k,
            Err(e) => {
                if !restart && !stale {
                    // Its update is in the sensor's later tracks: a gap, resolved in order.
                    let c = &mut self.chains[sensor];
                    let at = c.lost.partition_point(|&l| l < seq);
                    c.lost.insert(at, seq);
                    self.drain(sensor);
                    self.resolve_overdue();
                    self.commit();
                }
                return Err(e);
            }
        };
        if restart {
            let c = &mut self.chains[sensor];
            // Given up: the numbers skipped, or (a new tracker) the old chain's held tracks.
            c.gaps += if seq > c.next { seq - c.next } else { c.held.len() as u64 };
            let before = c.held.len();
            c.held.retain(|h| h.seq > seq && h.t_ns > t);
            let dropped = before - c.held.len();
            c.lost.retain(|&l| l > seq);
            (c.next, c.reinit_next) = (seq, false);
            self.held -= dropped;
        }
        let c = &mut self.chains[sensor];
        let arrived = Arrived { sensor, x: track.x, kind };
        let accepted = if seq == c.next {
            let reinit = std::mem::take(&mut c.reinit_next);
            c.next += 1;
            let replayed = self.apply(sensor, t, arrived, &track.p, reinit);
            if !self.chains[sensor].held.is_empty() || !self.chains[sensor].lost.is_empty() {
                self.drain(sensor);
            }
            Accepted { replayed, held: false }
        } else {
            let at = c.held.partition_point(|h| h.seq < seq);
            c.held.insert(at, Held { seq, t_ns: t, arrived, p: track.p });
            self.held += 1;
            Accepted { replayed: 0, held: true }
        };
        self.resolve_overdue();
        self.commit();
        Ok(accepted)
    }

    /// The checks of an arriving track, and what the joint covariance needs of it.
    /// `stale`: its sequence number is already applied, given up, or held (a copy).
    fn check(&self, sensor: usize, track: &LocalTrack<N>, arrival_ns: Nanos, from_tracker: bool, last: Option<Nanos>, stale: bool) -> Result<Kind<N>, Rejection> {
        let bad = |source| Rejection::BadInput { sensor, source };
        check_finite("track state x", track.x.as_slice()).map_err(bad)?;
        if from_tracker {
            check_finite_matrix("track covariance P", &track.p).map_err(bad)?;
            check_finite_matrix("track measurement covariance R", &track.r).map_err(bad)?;
        } else {
            check_covariance("track covariance P", &track.p).map_err(bad)?;
            check_covariance("track measurement covariance R", &track.r).map_err(bad)?;
        }
        let t = track.t_ns;
        if t - arrival_ns > self.config.future_tolerance_ns {
            return Err(Rejection::FromTheFuture { sensor, t_ns: t, arrival_ns, tolerance_ns: self.config.future_tolerance_ns });
        }
        if stale {
            let held = &self.chains[sensor].held;
            let dup = last == Some(t) || held.iter().any(|h| h.t_ns == t);
            return Err(if dup {
                Rejection::Duplicate { sensor, t_ns: t }
            } else {
                Rejection::OutOfOrderWithinSensor { sensor, t_ns: t, last_ns: last.unwrap_or(t) }
            });
        }
        match last {
            Some(l) if t == l => return Err(Rejection::Duplicate { sensor, t_ns: t }),
            // A newer sequence number at an older time: not this sensor's order.
            Some(l) if t < l => return Err(Rejection::OutOfOrderWithinSensor { sensor, t_ns: t, last_ns: l }),
            _ => {}
        }
        self.buffer.check_age(sensor, t)?;
        Ok(match &track.update {
            None => Kind::Init(Box::new((track.p, track.r))),
            Some(_) if track.linearised.is_some() => {
                let l = track.linearised.as_deref().expect("checked");
                check_finite("track update A", l.a.as_slice()).map_err(bad)?;
                check_finite("track update noise", l.noise.as_slice()).map_err(bad)?;
                Kind::Update(Box::new((l.a, l.noise)))
            }
            Some(u) => {
                check_finite("track gain K", u.gain.as_slice()).map_err(bad)?;
                check_finite("track measurement matrix H", u.h.as_slice()).map_err(bad)?;
                // The pipeline's trackers measure the position (LocalTracker::update).
                if from_tracker || u.h == Position::matrix::<N>() {
                    Kind::PositionUpdate { k: u.gain, r: track.r }
                } else {
                    let krk = u.gain * track.r * u.gain.transpose();
                    Kind::Update(Box::new((Matrix::<N, N>::identity() - u.gain * u.h, krk)))
                }
            }
        })
    }

    /// Puts an accepted track of `sensor` into the reorder buffer (deferred replay); `reinit`:
    /// as a fallback re-initialisation (also for an update of a sensor never started).
    fn apply(&mut self, sensor: usize, t: Nanos, mut arrived: Arrived<N>, p: &Matrix<N, N>, reinit: bool) -> usize {
        let c = &mut self.chains[sensor];
        if (reinit || !c.started) && !matches!(arrived.kind, Kind::Init(_)) {
            arrived.kind = Kind::Reinit(Box::new(*p));
            c.fallbacks += 1;
        }
        c.started = true;
        self.last_accepted[sensor] = Some(self.last_accepted[sensor].map_or(t, |l| l.max(t)));
        // Deferred: the replay runs once at the next fusion, for every late track until then.
        self.buffer.insert_deferred(t, sensor, arrived)
    }

    /// Applies what continues `sensor`'s chain: held tracks next in sequence, and skips refused
    /// sequence numbers (a gap: the next applied track is a fallback).
    fn drain(&mut self, sensor: usize) {
        loop {
            let c = &mut self.chains[sensor];
            let next = c.next;
            c.lost.retain(|&l| l >= next);
            if c.lost.first() == Some(&next) {
                c.lost.remove(0);
                (c.gaps, c.next, c.reinit_next) = (c.gaps + 1, next + 1, true);
                continue;
            }
            if c.held.first().is_some_and(|h| h.seq == next) {
                let h = c.held.remove(0);
                self.held -= 1;
                let c = &mut self.chains[sensor];
                c.reordered += 1;
                let reinit = std::mem::take(&mut c.reinit_next);
                c.next += 1;
                self.apply(sensor, h.t_ns, h.arrived, &h.p, reinit);
                continue;
            }
            break;
        }
    }

    /// Gives up the missing tracks before a held track older than the window (they would be
    /// too late now): a gap, then the held track re-initialises its sensor.
    #[inline]
    fn resolve_overdue(&mut self) {
        if self.held == 0 {
            return;
        }
        let Some(now) = self.buffer.now_ns() else { return };
        let window = self.config.window_ns;
        for sensor in 0..self.chains.len() {
            while let Some(&Held { seq, t_ns, .. }) = self.chains[sensor].held.first() {
                if now - t_ns <= window {
                    break;
                }
                let c = &mut self.chains[sensor];
                // Every sequence number in [next, seq) is given up (refused ones included).
                c.gaps += seq - c.next;
                c.next = seq;
                c.lost.retain(|&l| l > seq);
                c.reinit_next = true;
                self.drain(sensor);
            }
        }
    }

    /// Moves the events older than the window into the base state (after every insert of an
    /// arrival: held tracks are always newer than the base, see `resolve_overdue`).
    fn commit(&mut self) {
        let (model, tol) = (self.model.as_ref(), self.resync_tolerance);
        self.buffer.commit_with(|before, s, t, e| step(model, tol, before, s, t, e));
    }

    /// Optimal fusion at reference time `t_ns` over the tracks arrived so far.
    pub fn fuse(&mut self, t_ns: Nanos) -> Result<FusedTrack<N>, FusionError> {
        self.fuse_with(t_ns, Method::Optimal)
    }

    /// Fusion at `t_ns` with any method, on the same arrived tracks (so the methods can be compared
    /// on one event stream). `t_ns` may be in the past, down to the oldest time still held.
    pub fn fuse_with(&mut self, t_ns: Nanos, method: Method) -> Result<FusedTrack<N>, FusionError> {
        let Self { buffer, model, solver, predicted, used, regularised_fusions, gains_dt, gains, fallback_gains, resync_tolerance, .. } = self;
        let (model, tol) = (model.as_ref(), *resync_tolerance);
        let state = buffer.settled_state_at(t_ns, |before, s, t, e| step(model, tol, before, s, t, e)).map_err(|oldest_ns| FusionError::TooOld { t_ns, oldest_ns })?;
        used.clear();
        used.extend((0..state.last.len()).filter(|&i| state.last[i].is_some()));
        if used.is_empty() {
            return Err(FusionError::NoTracks { t_ns });
        }
        let x_at = |i: usize, t: Nanos| {
            let (ti, xi) = state.last[i].expect("used sensors have tracks");
            model.predict_state(&xi, t - ti)
        };
        let g = match method {
            Method::Optimal => {
                // Fused at the joint covariance's own time t_j (no block predicted), then predicted
                // to t_ns. Exact: from t_j every track's error gains the same process noise w, so
                // a fused error Σ L_i (Φ e_i + w) with Σ L_i = I is Φ Σ G_i e_i + w for G_i =
                // Φ⁻¹ L_i Φ, minimal for the BLUE G at t_j (`gains` returns L = Φ G Φ⁻¹).
                let tj = state.joint.time().expect("a state with tracks has a time");
                let joint = &state.joint;
                let g = if state.inexact == 0 || used.iter().all(|&i| state.resync[i].is_none()) {
                    let g = solver.fuse(used.len(), |a, b| joint.block(used[a], used[b]), |a| x_at(used[a], tj))?;
                    *regularised_fusions += u64::from(solver.regularised());
                    *fallback_gains = None;
                    g
                } else {
                    // Sensors resynchronising after a gap: the BLUE of the exact ones, then
                    // covariance intersection with each inexact track (module doc).
                    let exact: Vec<usize> = used.iter().copied().filter(|&i| state.resync[i].is_none()).collect();
                    let mut parts = Vec::with_capacity(used.len());
                    if !exact.is_empty() {
                        let g = solver.fuse(exact.len(), |a, b| joint.block(exact[a], exact[b]), |a| x_at(exact[a], tj))?;
                        *regularised_fusions += u64::from(solver.regularised());
                        parts.push(g);
                    }
                    let inexact: Vec<usize> = used.iter().copied().filter(|&i| state.resync[i].is_some()).collect();
                    parts.extend(inexact.iter().map(|&i| Gaussian { x: x_at(i, tj), p: joint.block(i, i) }));
                    let ci = covariance_intersection(&parts, CiCriterion::Trace)?;
                    // Gains at t_j in `used` order: ω_k P P_k⁻¹ for each part, times the BLUE's
                    // gains within the exact group.
                    let w = |k: usize| -> Result<Matrix<N, N>, FusionError> {
                        let inv = parts[k].p.try_inverse().ok_or(FusionError::NotPositiveDefinite { what: "track covariance" })?;
                        Ok(ci.fused.p * inv * ci.omega[k])
                    };
                    let mut out = vec![Matrix::<N, N>::zeros(); used.len()];
                    let off = usize::from(!exact.is_empty());
                    if off == 1 {
                        let w0 = w(0)?;
                        for (a, &i) in exact.iter().enumerate() {
                            out[used.iter().position(|&u| u == i).expect("exact sensors are used")] = w0 * solver.gains()[a];
                        }
                    }
                    for (k, &i) in inexact.iter().enumerate() {
                        out[used.iter().position(|&u| u == i).expect("inexact sensors are used")] = w(off + k)?;
                    }
                    *fallback_gains = Some(out);
                    ci.fused
                };
                (*gains_dt, *gains) = (t_ns - tj, OnceLock::new());
                let mut p = model.predict_covariance_over(&g.p, tj, t_ns);
                symmetrize(&mut p);
                Gaussian { x: model.predict_state(&g.x, t_ns - tj), p }
            }
            Method::Independent | Method::CovarianceIntersection(_) => {
                predicted.predict_from(&state.joint, model, t_ns);
                let predicted = &*predicted;
                let x_at = |i: usize| x_at(i, t_ns);
                let tracks: Vec<Gaussian<N>> =
                    used.iter().map(|&i| Gaussian { x: x_at(i), p: predicted.block(i, i) }).collect();
                match method {
                    Method::CovarianceIntersection(c) => covariance_intersection(&tracks, c)?.fused,
                    _ => independent(&tracks)?,
                }
            }
        };
        Ok(FusedTrack { t_ns, x: g.x, p: g.p, tracks_used: used.len(), method })
    }

    /// The gains L_i of the last optimal fusion, in the order of `used_sensors`.
    pub fn gains(&self) -> &[Matrix<N, N>] {
        let at_tj = self.fallback_gains.as_deref().unwrap_or(self.solver.gains());
        if self.gains_dt == 0 {
            return at_tj;
        }
        self.gains.get_or_init(|| {
            let f = self.model.transition(self.gains_dt);
            let f_inv = f.try_inverse().expect("a motion model's transition is invertible");
            at_tj.iter().map(|g| f * g * f_inv).collect()
        })
    }

    /// The sensors that went into the last fusion.
    pub fn used_sensors(&self) -> &[usize] {
        &self.used
    }

    /// For inspection: the sensors with a track by `t_ns`, their tracks and their joint error
    /// covariance, all predicted to `t_ns`.
    pub fn joint_at(&self, t_ns: Nanos) -> Result<(Vec<usize>, Vec<Vector<N>>, BlockCov<N>), FusionError> {
        let (m, tol) = (self.model.as_ref(), self.resync_tolerance);
        let state = self.buffer.state_at_with(t_ns, |before, s, t, e| step(m, tol, before, s, t, e)).map_err(|oldest_ns| FusionError::TooOld { t_ns, oldest_ns })?;
        let sensors: Vec<usize> = (0..state.last.len()).filter(|&i| state.last[i].is_some()).collect();
        if sensors.is_empty() {
            return Err(FusionError::NoTracks { t_ns });
        }
        let tj = state.joint.time().expect("a state with tracks has a time");
        let xs = sensors
            .iter()
            .map(|&i| {
                let (ti, xi) = state.last[i].expect("listed sensors have tracks");
                m.predict_state(&xi, t_ns - ti)
            })
            .collect();
        let cov = BlockCov::from_fn(sensors.len(), |a, b| m.predict_covariance_over(&state.joint.block(sensors[a], sensors[b]), tj, t_ns));
        Ok((sensors, xs, cov))
    }

    /// The patent's M_ij, N_i, M_n at `t_ns` (last listed sensor of `joint_at` as reference).
    pub fn patent_terms(&self, t_ns: Nanos) -> Result<PatentTerms<N>, FusionError> {
        let (_, _, cov) = self.joint_at(t_ns)?;
        PatentTerms::from_cov(&cov)
    }
}
