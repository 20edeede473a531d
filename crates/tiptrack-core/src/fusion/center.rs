//! Asynchronous track fusion center (the patent's Eq. 5; fusion-math.md §1): local tracks from N
//! trackers arrive late and in any interleaving; the center keeps their joint error covariance
//! over the arrived update times (joint.rs) in a reorder buffer (reorder.rs), and at a fusion time
//! t_k takes the latest arrived track of each sensor, applies the BLUE (weights.rs) at the joint
//! covariance's own time (the last update at or before t_k) and predicts the fused track to t_k,
//! which equals the BLUE of the tracks predicted to t_k (see `fuse_with`). An update that has not
//! arrived is not used: the result is the optimum over what has arrived.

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
}

/// The center's state after an event: joint covariance and each sensor's latest track (t, x).
#[derive(Debug, Default)]
struct State<const N: usize> {
    joint: JointCovariance<N>,
    last: Vec<Option<(Nanos, Vector<N>)>>,
}

impl<const N: usize> Clone for State<N> {
    fn clone(&self) -> Self {
        Self { joint: self.joint.clone(), last: self.last.clone() }
    }
    fn clone_from(&mut self, o: &Self) {
        self.joint.clone_from(&o.joint);
        self.last.clone_from(&o.last);
    }
}

/// The state after event `e` at `t_ns`, written into `s` from the state `before` it.
fn step<const N: usize>(model: &dyn MotionModel<N>, before: &State<N>, s: &mut State<N>, t_ns: Nanos, e: &Arrived<N>) {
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
    }
    s.last[e.sensor] = Some((t_ns, e.x));
}

/// The track fusion center.
pub struct FusionCenter<const N: usize> {
    config: FusionCenterConfig,
    model: Box<dyn MotionModel<N>>,
    buffer: ReorderBuffer<Arrived<N>, State<N>>,
    last_accepted: Vec<Option<Nanos>>,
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
        let base = State { joint: JointCovariance::new(config.sensors), last: vec![None; config.sensors] };
        Ok(Self {
            config,
            model,
            buffer: ReorderBuffer::new(config.window_ns, base),
            last_accepted: vec![None; config.sensors],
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
        match self.last_accepted[sensor] {
            Some(last) if t == last => return Err(Rejection::Duplicate { sensor, t_ns: t }),
            Some(last) if t < last => return Err(Rejection::OutOfOrderWithinSensor { sensor, t_ns: t, last_ns: last }),
            None if track.update.is_some() => return Err(Rejection::NotInitialised { sensor, t_ns: t }),
            _ => {}
        }
        self.buffer.check_age(sensor, t)?;
        let kind = match &track.update {
            None => Kind::Init(Box::new((track.p, track.r))),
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
        };
        self.last_accepted[sensor] = Some(t);
        let model = self.model.as_ref();
        // Deferred: the replay runs once at the next fusion, for every late track until then.
        let replayed = self.buffer.insert_deferred(t, sensor, Arrived { sensor, x: track.x, kind });
        self.buffer.commit_with(|before, s, t, e| step(model, before, s, t, e));
        Ok(Accepted { replayed })
    }

    /// Optimal fusion at reference time `t_ns` over the tracks arrived so far.
    pub fn fuse(&mut self, t_ns: Nanos) -> Result<FusedTrack<N>, FusionError> {
        self.fuse_with(t_ns, Method::Optimal)
    }

    /// Fusion at `t_ns` with any method, on the same arrived tracks (so the methods can be compared
    /// on one event stream). `t_ns` may be in the past, down to the oldest time still held.
    pub fn fuse_with(&mut self, t_ns: Nanos, method: Method) -> Result<FusedTrack<N>, FusionError> {
        let Self { buffer, model, solver, predicted, used, regularised_fusions, gains_dt, gains, .. } = self;
        let model = model.as_ref();
        let state = buffer.settled_state_at(t_ns, |before, s, t, e| step(model, before, s, t, e)).map_err(|oldest_ns| FusionError::TooOld { t_ns, oldest_ns })?;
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
                let g = solver.fuse(used.len(), |a, b| joint.block(used[a], used[b]), |a| x_at(used[a], tj))?;
                *regularised_fusions += u64::from(solver.regularised());
                (*gains_dt, *gains) = (t_ns - tj, OnceLock::new());
                let mut p = model.predict_covariance(&g.p, t_ns - tj);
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
        let at_tj = self.solver.gains();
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
        let m = self.model.as_ref();
        let state = self.buffer.state_at_with(t_ns, |before, s, t, e| step(m, before, s, t, e)).map_err(|oldest_ns| FusionError::TooOld { t_ns, oldest_ns })?;
        let sensors: Vec<usize> = (0..state.last.len()).filter(|&i| state.last[i].is_some()).collect();
        if sensors.is_empty() {
            return Err(FusionError::NoTracks { t_ns });
        }
        let dt = t_ns - state.joint.time().expect("a state with tracks has a time");
        let xs = sensors
            .iter()
            .map(|&i| {
                let (ti, xi) = state.last[i].expect("listed sensors have tracks");
                m.predict_state(&xi, t_ns - ti)
            })
            .collect();
        let cov = BlockCov::from_fn(sensors.len(), |a, b| m.predict_covariance(&state.joint.block(sensors[a], sensors[b]), dt));
        Ok((sensors, xs, cov))
    }

    /// The patent's M_ij, N_i, M_n at `t_ns` (last listed sensor of `joint_at` as reference).
    pub fn patent_terms(&self, t_ns: Nanos) -> Result<PatentTerms<N>, FusionError> {
        let (_, _, cov) = self.joint_at(t_ns)?;
        PatentTerms::from_cov(&cov)
    }
}
