//! Range-only local tracker (acoustic times of flight to fixed beacons): the tip's motion state
//! and the speed-of-sound scale k, from r_i = k‖p − b_i‖ + v_i. The ranges are nonlinear in the
//! state, so the update is the UKF's (default; Wan & van der Merwe 2000) or the EKF's; the motion
//! is the other trackers' linear model, predicted exactly as theirs (one shared Q).
//!
//! k is the nominal over the true speed of sound (a range is the nominal speed × the time of
//! flight): a state with prior N(1, σ_k²) and a slow random walk (the tissues on the path change).
//!
//! For the fusion center each update is given by its kinematic block (`LocalTrack::linearised`):
//! A = I − K H with H the linearisation used (the Jacobian for the EKF, Pxz'P⁻¹ for the UKF),
//! and the covariance it adds, N = P⁺ − A P⁻ A', so that the center's covariance of this track is
//! the tracker's own. The scale's cross-covariance with the other sensors' tracks (through their
//! common process noise) has no place in a 6-state center and is taken as 0: exact while k is
//! at its prior, small once it is learned.
//!
//! Ranges are checked one by one: NaN is a beacon that did not answer; not finite, ≤ 0 or beyond
//! `max_range_mm` is absurd; beyond the χ²₁ gate of the prediction an outlier (multipath arrives
//! late: a longer range). An epoch with fewer than 3 ranges updates what they observe and the
//! covariance grows along the rest. The track starts (and restarts after `reinit_after` epochs
//! whose ranges were all gated, or a gap beyond `restart_after_ns`) from a multilateration of at
//! least 4 ranges with k's prior (Gauss–Newton from the linear solution).

use nalgebra::{DMatrix, DVector, Matrix4, Vector3, Vector4};

use crate::error::TrackerError;
use crate::filters::{symmetrize, SigmaPoints, Update};
use crate::local_tracker::{LocalTrack, Linearised};
use crate::models::MotionModel;
use crate::stats::{chi2_cdf, chi2_quantile};
use crate::{Matrix, Nanos, Vector};

/// How the ranges update the state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RangeUpdate {
    #[default]
    Unscented,
    Extended,
}

#[derive(Debug, Clone)]
pub struct RangeTrackerConfig {
    /// Sensor name, used in every error.
    pub sensor: String,
    /// Beacon positions in Reference, mm, in the order of the ranges.
    pub beacons: Vec<Vector3<f64>>,
    /// σ of one range, mm.
    pub range_sd_mm: f64,
    /// Prior σ of the scale k (e.g. 0.02: tissue speeds within ±2 % of the nominal).
    pub scale_sd: f64,
    /// Random walk of k, 1/√s.
    pub scale_walk: f64,
    /// A range beyond this is absurd (refused, counted), mm.
    pub max_range_mm: f64,
    /// Per-range gate probability (χ²₁), `None`: no gate.
    pub gate_probability: Option<f64>,
    /// Restart after this many consecutive epochs whose ranges were all gated.
    pub reinit_after: u32,
    /// An epoch this long after the last update restarts the track (`None`: never).
    pub restart_after_ns: Option<Nanos>,
    /// Prior velocity variance at a start, (mm/s)².
    pub init_velocity_var: f64,
    pub update: RangeUpdate,
}

/// Ranges and epochs the tracker did not use, by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RangeRejections {
    /// NaN: the beacon did not answer.
    pub missing: u64,
    /// Not finite, ≤ 0 or beyond `max_range_mm`.
    pub absurd: u64,
    /// Beyond the gate of the prediction (multipath, a blocked path's echo).
    pub outliers: u64,
    /// Epochs used with fewer than 3 ranges (the position not observed in every direction).
    pub underdetermined: u64,
    /// Epochs that could not start the track (fewer than 4 usable ranges, or a fit that failed).
    pub not_started: u64,
    pub reinitialised: u64,
    pub duplicate: u64,
    pub time_went_backwards: u64,
    /// The update failed numerically (S or P not positive definite).
    pub numerical: u64,
}

/// The gate's verdict on an epoch (`RangeTracker::gated`).
enum Gate {
    /// Update with these ranges.
    Use(Vec<usize>),
    /// The ranges agree among themselves, not with the prediction: start again from them.
    Restart,
    /// Nothing usable against the prediction.
    Refused,
}

/// Consecutive epochs of fewer than 3 ranges the tracker updates from (0.25 s at 20 Hz).
const UNDERDETERMINED_EPOCHS: u32 = 5;

/// State index of the scale.
const K: usize = 6;

pub struct RangeTracker {
    pub config: RangeTrackerConfig,
    model: Box<dyn MotionModel<6>>,
    x: Vector<7>,
    p: Matrix<7, 7>,
    started: bool,
    last_t: Option<Nanos>,
    gated_run: u32,
    next_seq: u64,
    gate_threshold: f64,
    rejections: RangeRejections,
    nis_sum: f64,
    nis_dof: u64,
    /// The beacons whose ranges the last update used, and the scale (k, var) it started from.
    last_used: Vec<usize>,
    prior_scale: (f64, f64),
    /// The times of the last 3 restarts (oldest first).
    restarts: [Option<Nanos>; 3],
    /// The current epoch's timing covariance in position (update_timed).
    timing: Option<Matrix<3, 3>>,
    /// An epoch consistent by itself but not with the prediction, waiting for the next to confirm
    /// a restart: its time, position and covariance.
    pending: Option<(Nanos, Vector3<f64>, Matrix<3, 3>)>,
    /// Consecutive epochs used with fewer than 3 ranges.
    underdetermined_run: u32,
}

impl RangeTracker {
    pub fn new(config: RangeTrackerConfig, model: Box<dyn MotionModel<6>>) -> Result<Self, TrackerError> {
        let bad = |what: String| TrackerError::Invalid { sensor: config.sensor.clone(), what };
        if config.beacons.is_empty() {
            return Err(bad("needs at least one beacon".into()));
        }
        if config.beacons.iter().any(|b| !b.iter().all(|v| v.is_finite())) {
            return Err(bad("a beacon position is not finite".into()));
        }
        for (name, v) in [("range σ", config.range_sd_mm), ("scale σ", config.scale_sd), ("max range", config.max_range_mm), ("velocity variance", config.init_velocity_var)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(format!("{name} must be finite and > 0 (got {v})")));
            }
        }
        if !(config.scale_walk.is_finite() && config.scale_walk >= 0.0) {
            return Err(bad(format!("scale walk must be finite and ≥ 0 (got {})", config.scale_walk)));
        }
        let gate_threshold = match config.gate_probability {
            None => f64::INFINITY,
            Some(p) if p > 0.0 && p < 1.0 => chi2_quantile(p, 1.0),
            Some(p) => return Err(bad(format!("gate probability must be in (0, 1) (got {p})"))),
        };
        Ok(Self {
            config,
            model,
            x: Vector::<7>::zeros(),
            p: Matrix::<7, 7>::identity(),
            started: false,
            last_t: None,
            gated_run: 0,
            next_seq: 0,
            gate_threshold,
            rejections: RangeRejections::default(),
            nis_sum: 0.0,
            nis_dof: 0,
            last_used: Vec::new(),
            prior_scale: (1.0, 0.0),
            restarts: [None; 3],
            timing: None,
            pending: None,
            underdetermined_run: 0,
        })
    }

    pub fn rejections(&self) -> RangeRejections {
        self.rejections
    }

    pub fn last_time(&self) -> Option<Nanos> {
        self.started.then_some(self.last_t).flatten()
    }

    pub fn model(&self) -> &dyn MotionModel<6> {
        self.model.as_ref()
    }

    /// The scale k and its σ (`None` before the start).
    pub fn scale(&self) -> Option<(f64, f64)> {
        self.started.then(|| (self.x[K], self.p[(K, K)].sqrt()))
    }

    /// The beacons whose ranges the last update used (empty after a start), and the scale k and
    /// its variance before it (the centralized filter's consider term).
    pub fn last_update(&self) -> (&[usize], (f64, f64)) {
        (&self.last_used, self.prior_scale)
    }

    /// ΣNIS and its degrees of freedom (one per range used) over the updates so far.
    pub fn nis(&self) -> (f64, u64) {
        (self.nis_sum, self.nis_dof)
    }

    /// The motion state (p, v) and its covariance at the last update.
    pub fn state(&self) -> Option<(Vector<6>, Matrix<6, 6>)> {
        self.started.then(|| (self.x.fixed_rows::<6>(0).into_owned(), self.p.fixed_view::<6, 6>(0, 0).into_owned()))
    }

    /// The motion state predicted to `t_ns` (not before the last update).
    pub fn predict_to(&self, t_ns: Nanos) -> Option<(Vector<6>, Matrix<6, 6>)> {
        let (x, p) = self.state()?;
        let last = self.last_t?;
        if t_ns < last {
            return None;
        }
        Some((self.model.predict_state(&x, t_ns - last), self.model.predict_covariance_over(&p, last, t_ns)))
    }

    /// The position's covariance from beacon positions each off by σ_b per axis (a registration
    /// error: a bias of the session, which no averaging removes): σ_b²(U'U)⁻¹ with U the unit
    /// vectors to the beacons; `None` before the start or when U'U is singular.
    pub fn beacon_bias_cov(&self, sd_mm: f64) -> Option<Matrix<3, 3>> {
        if !self.started {
            return None;
        }
        let p: Vector3<f64> = self.x.fixed_rows::<3>(0).into_owned();
        let mut utu = Matrix::<3, 3>::zeros();
        for b in &self.config.beacons {
            let d = p - b;
            let n = d.norm();
            if n > 0.0 {
                utu += d * d.transpose() / (n * n);
            }
        }
        utu.try_inverse().map(|i| i * sd_mm * sd_mm)
    }

    /// One epoch: `ranges[i]` to beacon i (NaN: no answer), mm, taken at reference time `t_ns`.
    pub fn update(&mut self, t_ns: Nanos, ranges: &[f64]) -> Result<LocalTrack<6>, TrackerError> {
        self.update_with_hint(t_ns, ranges, None)
    }

    /// `update`, with where another sensor puts the tip now (`hint`): a start from only 3 ranges
    /// then takes the one of its two mirror solutions (about the beacons' plane) nearer to it. Only
    /// that choice depends on the hint, never the numbers.
    pub fn update_with_hint(&mut self, t_ns: Nanos, ranges: &[f64], hint: Option<Vector3<f64>>) -> Result<LocalTrack<6>, TrackerError> {
        self.update_timed(t_ns, ranges, hint, None)
    }

    /// The tip from this epoch alone (a multilateration of its ≥ 4 usable ranges, k as known
    /// now) and its covariance: what an online clock reads the epoch's time from.
    pub fn fix(&self, ranges: &[f64]) -> Option<(Vector3<f64>, Matrix<3, 3>)> {
        if ranges.len() != self.config.beacons.len() {
            return None;
        }
        let valid: Vec<usize> = (0..ranges.len()).filter(|&i| ranges[i].is_finite() && ranges[i] > 0.0 && ranges[i] <= self.config.max_range_mm).collect();
        let (theta, cov) = (valid.len() >= 4).then(|| self.multilaterate(&valid, ranges)).flatten()?;
        Some((Vector3::new(theta[0], theta[1], theta[2]), cov.fixed_view::<3, 3>(0, 0).into_owned()))
    }

    /// `update_with_hint` for an epoch whose time is uncertain: `timing` is the covariance that
    /// uncertainty gives the tip (v v' σ_t², from its online clock), added to the ranges through
    /// their directions (k²U C U').
    pub fn update_timed(&mut self, t_ns: Nanos, ranges: &[f64], hint: Option<Vector3<f64>>, timing: Option<Matrix<3, 3>>) -> Result<LocalTrack<6>, TrackerError> {
        self.timing = timing;
        let sensor = || self.config.sensor.clone();
        if ranges.len() != self.config.beacons.len() {
            return Err(TrackerError::Invalid { sensor: sensor(), what: format!("{} ranges for {} beacons", ranges.len(), self.config.beacons.len()) });
        }
        if let Some(last) = self.last_t {
            if t_ns == last {
                self.rejections.duplicate += 1;
                return Err(TrackerError::DuplicateTimestamp { sensor: sensor(), t_ns });
            }
            if t_ns < last {
                self.rejections.time_went_backwards += 1;
                return Err(TrackerError::TimeWentBackwards { sensor: sensor(), t_ns, last_ns: last, tolerance_ns: 0 });
            }
        }
        let mut valid = Vec::with_capacity(ranges.len());
        for (i, &r) in ranges.iter().enumerate() {
            if r.is_nan() {
                self.rejections.missing += 1;
            } else if !(r.is_finite() && r > 0.0 && r <= self.config.max_range_mm) {
                self.rejections.absurd += 1;
            } else {
                valid.push(i);
            }
        }
        let stale = self.last_t.is_some_and(|l| self.config.restart_after_ns.is_some_and(|g| t_ns - l > g));
        if !self.started || stale {
            if stale {
                self.rejections.reinitialised += 1;
            }
            return self.start(t_ns, &valid, ranges, hint);
        }
        let last = self.last_t.unwrap_or(t_ns);
        let (x, p) = self.predicted(last, t_ns);
        if valid.is_empty() {
            return Err(TrackerError::Invalid { sensor: sensor(), what: "no usable range in the epoch".into() });
        }
        let used = match self.gated(&x, &p, &valid, ranges) {
            Gate::Use(used) => used,
            // The epoch's ranges agree among themselves but not with the prediction: the tip moved
            // faster than the motion model allows. They say where it is now: start again there, k kept.
            // Confirmed by the next epoch: a multipath range that four ranges absorb (one degree of
            // freedom) makes one epoch look consistent by itself, rarely two in a row that agree
            // (10 % multipath: acoustic_only 8 mm off, NEES 17, with restarts on one epoch).
            Gate::Restart if self.confirms_pending(t_ns, &valid, ranges) => {
                self.pending = None;
                self.rejections.reinitialised += 1;
                return self.start(t_ns, &valid, ranges, hint);
            }
            Gate::Restart => {
                self.pending = self.fit(&valid, ranges).map(|(theta, cov, _)| (t_ns, Vector3::new(theta[0], theta[1], theta[2]), cov.fixed_view::<3, 3>(0, 0).into_owned()));
                self.rejections.outliers += valid.len() as u64;
                return Err(TrackerError::Gated { sensor: sensor(), t_ns, nis: f64::INFINITY, threshold: self.gate_threshold });
            }
            Gate::Refused => {
                self.rejections.outliers += valid.len() as u64;
                self.gated_run += 1;
                if valid.len() >= 4 && self.gated_run >= self.config.reinit_after {
                    self.rejections.reinitialised += 1;
                    return self.start(t_ns, &valid, ranges, hint);
                }
                return Err(TrackerError::Gated { sensor: sensor(), t_ns, nis: f64::INFINITY, threshold: self.gate_threshold });
            }
        };
        self.rejections.outliers += (valid.len() - used.len()) as u64;
        self.gated_run = 0;
        if used.len() < 3 {
            self.rejections.underdetermined += 1;
            self.underdetermined_run += 1;
            // A few such epochs keep what they see; longer, the motion model alone holds the
            // direction they do not see, and a hand that changes course there (a bend in a
            // blackout) leaves the track 77 mm off at a stated 12: the track coasts instead, its
            // covariance growing in every direction, until 3 ranges return.
            if self.underdetermined_run > UNDERDETERMINED_EPOCHS {
                return Err(TrackerError::Invalid { sensor: sensor(), what: format!("{} ranges for {} epochs in a row", used.len(), self.underdetermined_run) });
            }
        } else {
            self.underdetermined_run = 0;
        }
        let z = DVector::from_iterator(used.len(), used.iter().map(|&i| ranges[i]));
        // Fewer than 3 ranges leave a direction to the motion's spread: the UKF's mean of a
        // Gaussian wrapped round the range spheres sinks inside them (80 mm in 2 s of two ranges
        // and a hand's q); the EKF keeps the estimate on them.
        let (xn, pn, a, nis, ll) = match self.config.update {
            RangeUpdate::Unscented if used.len() >= 3 => self.ukf_update(&x, &p, &used, &z),
            _ => self.ekf_update(&x, &p, &used, &z),
        }
        .ok_or_else(|| {
            self.rejections.numerical += 1;
            TrackerError::Invalid { sensor: self.config.sensor.clone(), what: "range update not positive definite".into() }
        })?;
        let (p_kin_prior, p_kin): (Matrix<6, 6>, Matrix<6, 6>) = (p.fixed_view::<6, 6>(0, 0).into_owned(), pn.fixed_view::<6, 6>(0, 0).into_owned());
        let a_kin: Matrix<6, 6> = a.fixed_view::<6, 6>(0, 0).into_owned();
        let mut noise = p_kin - a_kin * p_kin_prior * a_kin.transpose();
        symmetrize(&mut noise);
        self.prior_scale = (x[K], p[(K, K)]);
        self.nis_dof += used.len() as u64;
        self.last_used = used;
        (self.x, self.p) = (xn, pn);
        self.last_t = Some(t_ns);
        self.nis_sum += nis;
        let seq = self.next_seq;
        self.next_seq += 1;
        let stats = Update { innovation: Vector::<3>::zeros(), innovation_cov: Matrix::<3, 3>::identity(), nis, log_likelihood: ll, gain: Matrix::<6, 3>::zeros(), h: Matrix::<3, 6>::zeros() };
        Ok(LocalTrack {
            t_ns,
            x: xn.fixed_rows::<6>(0).into_owned(),
            p: p_kin,
            update: Some(stats),
            r: pn.fixed_view::<3, 3>(0, 0).into_owned(),
            seq,
            linearised: Some(Box::new(Linearised { a: a_kin, noise })),
        })
    }

    /// x, P predicted from `t0` to `t1`: the motion by the shared model, k by its walk.
    fn predicted(&self, t0: Nanos, t1: Nanos) -> (Vector<7>, Matrix<7, 7>) {
        let dt = t1 - t0;
        let (xk, pk) = (self.x.fixed_rows::<6>(0).into_owned(), self.p.fixed_view::<6, 6>(0, 0).into_owned());
        let f = self.model.transition(dt);
        let mut x = self.x;
        x.fixed_rows_mut::<6>(0).copy_from(&self.model.predict_state(&xk, dt));
        let mut p = self.p;
        p.fixed_view_mut::<6, 6>(0, 0).copy_from(&self.model.predict_covariance_over(&pk, t0, t1));
        let cross: Vector<6> = f * self.p.fixed_view::<6, 1>(0, K);
        p.fixed_view_mut::<6, 1>(0, K).copy_from(&cross);
        p.fixed_view_mut::<1, 6>(K, 0).copy_from(&cross.transpose());
        p[(K, K)] += self.config.scale_walk.powi(2) * dt as f64 * 1e-9;
        (x, p)
    }

    /// What the gate makes of the ranges of `valid`: all of them if their joint NIS is within χ²_m
    /// of the gate probability. Else, if the epoch alone fits (a multilateration of its ≥ 4 ranges
    /// within its own χ²): the prediction is off, not a range — a restart (dropping a true range
    /// there instead locks the track onto the branch the other three allow: 240 mm off in a fast
    /// bend, its σ 2 mm). Else all but one longer than predicted (multipath arrives late) whose
    /// removal leaves the rest within χ²_{m−1} (the smallest such NIS); else none. The predicted
    /// ranges and their covariance come through the sigma points for the UKF (a position known to
    /// tens of mm curves the ranges: the Jacobian's S is then too small and true ranges would be
    /// gated), from the Jacobian for the EKF.
    fn gated(&self, x: &Vector<7>, p: &Matrix<7, 7>, valid: &[usize], ranges: &[f64]) -> Gate {
        let Some(prob) = self.config.gate_probability else { return Gate::Use(valid.to_vec()) };
        let (zhat, s) = self.predicted_ranges(x, p, valid);
        let nu = DVector::from_iterator(valid.len(), valid.iter().enumerate().map(|(j, &i)| ranges[i] - zhat[j]));
        let nis = |keep: &[usize]| -> f64 {
            let sub = DMatrix::from_fn(keep.len(), keep.len(), |a, b| s[(keep[a], keep[b])]);
            let v = DVector::from_iterator(keep.len(), keep.iter().map(|&a| nu[a]));
            nalgebra::Cholesky::new(sub).map_or(f64::INFINITY, |c| v.dot(&c.solve(&v)))
        };
        let m = valid.len();
        let all: Vec<usize> = (0..m).collect();
        if nis(&all) <= chi2_quantile(prob, m as f64) {
            return Gate::Use(valid.to_vec());
        }
        // Two explanations, each weighed by how well its own test passes (its χ² tail
        // probability): one range late (multipath), the others as predicted; or the prediction
        // off and the epoch consistent by itself (a move faster than the model).
        let tail = |x: f64, k: usize| 1.0 - chi2_cdf(x, k as f64);
        let late = (0..m)
            .filter(|&out| m >= 2 && nu[out] > 0.0)
            .map(|out| {
                let rest: Vec<usize> = all.iter().copied().filter(|&a| a != out).collect();
                (nis(&rest), rest)
            })
            .filter(|(n, _)| *n <= chi2_quantile(prob, (m - 1) as f64))
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(n, rest)| (tail(n, m - 1), rest));
        let own = (m >= 4)
            .then(|| self.fit(valid, ranges))
            .flatten()
            .map(|(_, _, e)| e.iter().map(|v| v * v).sum::<f64>())
            .filter(|&c| c <= chi2_quantile(prob, (m - 3) as f64))
            .map(|c| tail(c, m - 3));
        match (late, own) {
            (Some((pl, rest)), own) if own.is_none_or(|po| pl >= po) => Gate::Use(rest.into_iter().map(|a| valid[a]).collect()),
            (_, Some(_)) => Gate::Restart,
            _ => Gate::Refused,
        }
    }

    /// The ranges `idx` as predicted from (x, P): their mean and covariance, noise included.
    fn predicted_ranges(&self, x: &Vector<7>, p: &Matrix<7, 7>, idx: &[usize]) -> (DVector<f64>, DMatrix<f64>) {
        let m = idx.len();
        let noise = self.range_noise(x, idx);
        let linear = || {
            let (h, zhat) = self.jacobian(x, idx);
            let pd = DMatrix::from_column_slice(7, 7, p.as_slice());
            let s = &h * pd * h.transpose() + &noise;
            (zhat, s)
        };
        if self.config.update == RangeUpdate::Extended {
            return linear();
        }
        let Some((sigmas, (wm0, wc0, w))) = sigma_points(x, p) else { return linear() };
        let zs: Vec<DVector<f64>> = sigmas.iter().map(|sg| DVector::from_iterator(m, idx.iter().map(|&i| self.range(sg, i)))).collect();
        let mut zhat = &zs[0] * wm0;
        for z in &zs[1..] {
            zhat += z * w;
        }
        let mut s = noise;
        for (j, z) in zs.iter().enumerate() {
            let d = z - &zhat;
            s += &d * d.transpose() * if j == 0 { wc0 } else { w };
        }
        (zhat, s)
    }

    /// The covariance of ranges `idx`: σ² each, and the epoch's timing uncertainty through their
    /// directions at x (one time for all of them: fully correlated).
    fn range_noise(&self, x: &Vector<7>, idx: &[usize]) -> DMatrix<f64> {
        let m = idx.len();
        let mut r = DMatrix::<f64>::identity(m, m) * self.config.range_sd_mm.powi(2);
        if let Some(c) = &self.timing {
            let u = DMatrix::from_fn(m, 3, |row, j| self.jacobian_row(x, idx[row]).0[j]);
            let cd = DMatrix::from_column_slice(3, 3, c.as_slice());
            r += &u * cd * u.transpose();
        }
        r
    }

    /// Whether this epoch's own fit agrees with the one held from the epoch before (`pending`):
    /// within their covariances and what a hand moves in between (1 m/s).
    fn confirms_pending(&self, t_ns: Nanos, valid: &[usize], ranges: &[f64]) -> bool {
        let Some((t0, p0, c0)) = self.pending else { return false };
        let Some((theta, cov, _)) = self.fit(valid, ranges) else { return false };
        let dt = (t_ns - t0) as f64 * 1e-9;
        if !(0.0..=0.2).contains(&dt) {
            return false;
        }
        let d = Vector3::new(theta[0], theta[1], theta[2]) - p0;
        let reach = 1000.0 * dt;
        let spread = (c0 + cov.fixed_view::<3, 3>(0, 0)).trace().sqrt();
        d.norm() <= reach + 3.0 * spread
    }

    /// H (a row per range of `idx`) and the predicted ranges at x.
    fn jacobian(&self, x: &Vector<7>, idx: &[usize]) -> (DMatrix<f64>, DVector<f64>) {
        let mut h = DMatrix::<f64>::zeros(idx.len(), 7);
        let mut zhat = DVector::<f64>::zeros(idx.len());
        for (row, &i) in idx.iter().enumerate() {
            let (hi, r) = self.jacobian_row(x, i);
            h.row_mut(row).copy_from(&hi.transpose());
            zhat[row] = r;
        }
        (h, zhat)
    }

    /// ∂r_i/∂x at x (as a column) and the predicted range k‖p − b_i‖.
    fn jacobian_row(&self, x: &Vector<7>, i: usize) -> (Vector<7>, f64) {
        let d: Vector3<f64> = x.fixed_rows::<3>(0) - self.config.beacons[i];
        let n = d.norm().max(1e-9);
        let mut h = Vector::<7>::zeros();
        h.fixed_rows_mut::<3>(0).copy_from(&(d * (x[K] / n)));
        h[K] = n;
        (h, x[K] * n)
    }

    fn range(&self, x: &Vector<7>, i: usize) -> f64 {
        x[K] * (x.fixed_rows::<3>(0) - self.config.beacons[i]).norm()
    }

    /// EKF: H the Jacobian at the prediction, Joseph form.
    fn ekf_update(&self, x: &Vector<7>, p: &Matrix<7, 7>, used: &[usize], z: &DVector<f64>) -> Option<(Vector<7>, Matrix<7, 7>, Matrix<7, 7>, f64, f64)> {
        let (h, zhat) = self.jacobian(x, used);
        let pd = DMatrix::from_column_slice(7, 7, p.as_slice());
        let r = self.range_noise(x, used);
        let s = &h * &pd * h.transpose() + &r;
        let pxz = &pd * h.transpose();
        self.finish(x, p, &pxz, &s, &(z - zhat), Some(&h), &r)
    }

    /// UKF: sigma points of the prediction through the ranges; H = Pxz'P⁻¹.
    fn ukf_update(&self, x: &Vector<7>, p: &Matrix<7, 7>, used: &[usize], z: &DVector<f64>) -> Option<(Vector<7>, Matrix<7, 7>, Matrix<7, 7>, f64, f64)> {
        let (sigmas, (wm0, wc0, w)) = sigma_points(x, p)?;
        let m = used.len();
        let zs: Vec<DVector<f64>> = sigmas.iter().map(|s| DVector::from_iterator(m, used.iter().map(|&i| self.range(s, i)))).collect();
        let mut zhat = &zs[0] * wm0;
        for zi in &zs[1..] {
            zhat += zi * w;
        }
        let r = self.range_noise(x, used);
        let mut s = r.clone();
        let mut pxz = DMatrix::<f64>::zeros(7, m);
        for (j, (zi, xi)) in zs.iter().zip(&sigmas).enumerate() {
            let wc = if j == 0 { wc0 } else { w };
            let dz = zi - &zhat;
            let dx = DVector::from_column_slice((xi - x).as_slice());
            s += &dz * dz.transpose() * wc;
            pxz += dx * dz.transpose() * wc;
        }
        self.finish(x, p, &pxz, &s, &(z - zhat), None, &r)
    }

    /// K = Pxz S⁻¹, x⁺ = x + Kν; P⁺ in Joseph form with the EKF's H, else P − K S K'; A = I − K H
    /// (H = Pxz'P⁻¹ when not given). Returns x⁺, P⁺, A, NIS, ln N(ν; 0, S).
    #[allow(clippy::too_many_arguments)]
    fn finish(&self, x: &Vector<7>, p: &Matrix<7, 7>, pxz: &DMatrix<f64>, s: &DMatrix<f64>, nu: &DVector<f64>, h: Option<&DMatrix<f64>>, r: &DMatrix<f64>) -> Option<(Vector<7>, Matrix<7, 7>, Matrix<7, 7>, f64, f64)> {
        let m = nu.len();
        let chol = nalgebra::Cholesky::new(s.clone())?;
        let k = chol.solve(&pxz.transpose()).transpose(); // 7 × m
        let sinv_nu = chol.solve(nu);
        let nis = nu.dot(&sinv_nu);
        let ln_det: f64 = 2.0 * chol.l().diagonal().iter().map(|d| d.ln()).sum::<f64>();
        let ll = -0.5 * (nis + ln_det + m as f64 * (2.0 * std::f64::consts::PI).ln());
        let h_eff = match h {
            Some(h) => h.clone(),
            None => {
                let pd = DMatrix::from_column_slice(7, 7, p.as_slice());
                nalgebra::Cholesky::new(pd)?.solve(pxz).transpose()
            }
        };
        let kh = &k * &h_eff;
        let a = Matrix::<7, 7>::identity() - Matrix::<7, 7>::from_column_slice(kh.as_slice());
        let dx = &k * nu;
        let xn = x + Vector::<7>::from_column_slice(dx.as_slice());
        let mut pn = match h {
            Some(_) => a * p * a.transpose() + Matrix::<7, 7>::from_column_slice((&k * r * k.transpose()).as_slice()),
            None => p - Matrix::<7, 7>::from_column_slice((&k * s * k.transpose()).as_slice()),
        };
        symmetrize(&mut pn);
        nalgebra::Cholesky::new(pn)?;
        Some((xn, pn, a, nis, ll))
    }

    /// Starts the track from the epoch's usable ranges (at least 4), or refuses the epoch.
    fn start(&mut self, t_ns: Nanos, valid: &[usize], ranges: &[f64], hint: Option<Vector3<f64>>) -> Result<LocalTrack<6>, TrackerError> {
        if self.started {
            self.restarts.rotate_left(1);
            self.restarts[2] = Some(t_ns);
        }
        // Three ranges, or beacons in one plane (the linear solution then fails): two mirror
        // solutions, and another sensor's tip says which.
        let from_hint = |h: Vector3<f64>| self.fit_from(valid, ranges, Vector4::new(h[0], h[1], h[2], 1.0)).map(|(theta, cov, _)| (theta, cov));
        let found = match (valid.len(), hint) {
            (3, Some(h)) => from_hint(h),
            (n, h) if n >= 4 => self.multilaterate(valid, ranges).or_else(|| h.and_then(from_hint)),
            _ => None,
        };
        let Some((theta, cov)) = found else {
            self.rejections.not_started += 1;
            return Err(TrackerError::Invalid {
                sensor: self.config.sensor.clone(),
                what: format!("cannot start from {} usable ranges (needs 4 that fit, or 3 and another sensor's tip)", valid.len()),
            });
        };
        let v = self.config.init_velocity_var;
        let mut x = Vector::<7>::zeros();
        let mut p = Matrix::<7, 7>::zeros();
        for i in 0..3 {
            x[i] = theta[i];
            p[(i + 3, i + 3)] = v;
            for j in 0..3 {
                p[(i, j)] = cov[(i, j)];
            }
            p[(i, K)] = cov[(i, 3)];
            p[(K, i)] = cov[(3, i)];
        }
        x[K] = theta[3];
        p[(K, K)] = cov[(3, 3)];
        (self.x, self.p, self.started, self.gated_run) = (x, p, true, 0);
        self.last_used.clear();
        self.last_t = Some(t_ns);
        let seq = self.next_seq;
        self.next_seq += 1;
        let pos: Matrix<3, 3> = p.fixed_view::<3, 3>(0, 0).into_owned();
        let mut p6 = Matrix::<6, 6>::zeros();
        p6.fixed_view_mut::<3, 3>(0, 0).copy_from(&pos);
        for i in 3..6 {
            p6[(i, i)] = v;
        }
        Ok(LocalTrack { t_ns, x: x.fixed_rows::<6>(0).into_owned(), p: p6, update: None, r: pos, seq, linearised: None })
    }

    /// (p, k) and their covariance from ranges `idx`: the linear multilateration (k = 1), then
    /// Gauss–Newton with k's prior. A fit whose χ² is beyond its gate drops its worst range and
    /// tries again while 4 remain (a multipath range in the start would bias the whole track).
    fn multilaterate(&self, idx: &[usize], ranges: &[f64]) -> Option<(Vector4<f64>, Matrix4<f64>)> {
        let mut idx = idx.to_vec();
        while idx.len() >= 4 {
            let (theta, cov, residuals) = self.fit(&idx, ranges)?;
            let dof = (idx.len() - 3) as f64;
            let chi2: f64 = residuals.iter().map(|e| e * e).sum();
            if chi2 <= chi2_quantile(1.0 - 1e-4, dof) {
                return Some((theta, cov));
            }
            let worst = (0..idx.len()).max_by(|&a, &b| residuals[a].abs().total_cmp(&residuals[b].abs()))?;
            idx.remove(worst);
        }
        None
    }

    /// One fit: θ = (p, k), its covariance, and the normalised residuals (ranges, then k's prior).
    fn fit(&self, idx: &[usize], ranges: &[f64]) -> Option<(Vector4<f64>, Matrix4<f64>, Vec<f64>)> {
        let b = &self.config.beacons;
        let (b0, r0) = (b[idx[0]], ranges[idx[0]]);
        // ‖p − b_i‖² − ‖p − b_0‖² = r_i² − r_0²: linear in p.
        let mut ata = Matrix::<3, 3>::zeros();
        let mut atb = Vector3::<f64>::zeros();
        for &i in &idx[1..] {
            let a: Vector3<f64> = (b[i] - b0) * 2.0;
            let rhs = b[i].norm_squared() - b0.norm_squared() - (ranges[i] * ranges[i] - r0 * r0);
            ata += a * a.transpose();
            atb += a * rhs;
        }
        let p0 = ata.try_inverse()? * atb;
        self.fit_from(idx, ranges, Vector4::new(p0[0], p0[1], p0[2], 1.0))
    }

    /// Gauss–Newton on θ = (p, k) from `theta` with k's prior; as [`Self::fit`].
    fn fit_from(&self, idx: &[usize], ranges: &[f64], mut theta: Vector4<f64>) -> Option<(Vector4<f64>, Matrix4<f64>, Vec<f64>)> {
        let b = &self.config.beacons;
        // k's prior: what the track had learned when it restarts (k does not change with the
        // tip's speed) — unless restarts keep coming (3 within a second): then k itself is
        // suspect (a multipath range in the first fit, absorbed by k, made every later epoch
        // disagree: a restart per epoch for 20 s, k 1 % off at 7σ) and it is learned again from
        // the configured prior.
        let suspect = self.restarts.iter().flatten().count() == self.restarts.len() && self.restarts[0].is_some_and(|t0| self.restarts[self.restarts.len() - 1].is_some_and(|t1| t1 - t0 <= 1_000_000_000));
        let (k0, ksd) = if self.started && !suspect { (self.x[K], self.p[(K, K)].sqrt().max(1e-4)) } else { (1.0, self.config.scale_sd) };
        let sd = self.config.range_sd_mm;
        theta[3] = k0;
        let mut info = Matrix4::<f64>::zeros();
        for _ in 0..30 {
            info = Matrix4::zeros();
            let mut g = Vector4::<f64>::zeros();
            for &i in idx {
                let d: Vector3<f64> = theta.fixed_rows::<3>(0) - b[i];
                let n = d.norm().max(1e-9);
                let j = Vector4::new(theta[3] * d[0] / n, theta[3] * d[1] / n, theta[3] * d[2] / n, n) / sd;
                let e = (ranges[i] - theta[3] * n) / sd;
                info += j * j.transpose();
                g += j * e;
            }
            info[(3, 3)] += 1.0 / (ksd * ksd);
            g[3] += (k0 - theta[3]) / (ksd * ksd);
            let step = info.try_inverse()? * g;
            theta += step;
            if step.norm() < 1e-10 {
                break;
            }
        }
        let residuals: Vec<f64> = idx.iter().map(|&i| (ranges[i] - theta[3] * (theta.fixed_rows::<3>(0) - b[i]).norm()) / sd).chain(std::iter::once((theta[3] - k0) / ksd)).collect();
        let cov = info.try_inverse()?;
        theta.iter().all(|v| v.is_finite()).then_some((theta, (cov + cov.transpose()) * 0.5, residuals))
    }
}

/// The 15 scaled sigma points of (x, P) (filters/ukf.rs's defaults) and their weights
/// (Wm₀, Wc₀, the others'); `None` if P is not positive definite.
fn sigma_points(x: &Vector<7>, p: &Matrix<7, 7>) -> Option<(Vec<Vector<7>>, (f64, f64, f64))> {
    let points = SigmaPoints::default();
    let l = nalgebra::Cholesky::new(p * (7.0 + points.lambda(7)))?.l();
    let sigmas = std::iter::once(*x).chain((0..7).map(|c| x + l.column(c))).chain((0..7).map(|c| x - l.column(c))).collect();
    Some((sigmas, points.weights(7)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::ConstantVelocity;

    fn beacons() -> Vec<Vector3<f64>> {
        vec![Vector3::new(-150.0, -150.0, -100.0), Vector3::new(150.0, -150.0, -120.0), Vector3::new(0.0, 170.0, -90.0), Vector3::new(20.0, 10.0, 150.0)]
    }

    fn config(update: RangeUpdate) -> RangeTrackerConfig {
        RangeTrackerConfig {
            sensor: "acoustic".into(),
            beacons: beacons(),
            range_sd_mm: 0.5,
            scale_sd: 0.02,
            scale_walk: 1e-4,
            max_range_mm: 1000.0,
            gate_probability: Some(0.9999),
            reinit_after: 3,
            restart_after_ns: None,
            init_velocity_var: 9e4,
            update,
        }
    }

    fn ranges(p: &Vector3<f64>, k: f64) -> Vec<f64> {
        beacons().iter().map(|b| k * (p - b).norm()).collect()
    }

    #[test]
    fn a_start_from_four_exact_ranges_is_the_point_and_the_scale() {
        let mut t = RangeTracker::new(config(RangeUpdate::Unscented), Box::new(ConstantVelocity::new(100.0))).unwrap();
        let p = Vector3::new(12.0, -30.0, 20.0);
        let track = t.update(0, &ranges(&p, 1.0)).unwrap();
        assert!(track.update.is_none());
        assert!((track.x.fixed_rows::<3>(0) - p).norm() < 1e-6);
        assert!((t.scale().unwrap().0 - 1.0).abs() < 1e-9);
        // Four ranges and four unknowns: k's prior decides between the point and the scale, and
        // the covariance says how little four ranges know of either.
        let mut t = RangeTracker::new(config(RangeUpdate::Unscented), Box::new(ConstantVelocity::new(100.0))).unwrap();
        let track = t.update(0, &ranges(&p, 1.01)).unwrap();
        let (k, k_sd) = t.scale().unwrap();
        assert!((k - 1.01).abs() < 3.0 * k_sd && k_sd < 0.02, "k {k} ± {k_sd}");
        let e = track.x.fixed_rows::<3>(0) - p;
        let nees = (e.transpose() * track.r.try_inverse().unwrap() * e)[(0, 0)];
        assert!(nees < 16.27, "position NEES {nees}"); // χ²₃ at 0.999
    }

    #[test]
    fn the_ukf_and_the_ekf_agree_on_a_nearly_linear_problem_and_gate_a_long_range() {
        let mut finals = Vec::new();
        for update in [RangeUpdate::Unscented, RangeUpdate::Extended] {
            let mut t = RangeTracker::new(config(update), Box::new(ConstantVelocity::new(100.0))).unwrap();
            let p = Vector3::new(12.0, -30.0, 20.0);
            t.update(0, &ranges(&p, 1.0)).unwrap();
            let mut r = ranges(&p, 1.0);
            let track = t.update(50_000_000, &r).unwrap();
            let a = track.linearised.as_ref().unwrap();
            // The center's covariance of the track is the tracker's: A P⁻ A' + N = P⁺.
            assert!(a.noise.iter().all(|v| v.is_finite()));
            r[1] += 20.0; // a late echo
            t.update(100_000_000, &r).unwrap();
            assert_eq!(t.rejections().outliers, 1, "{update:?}");
            r[0] = -3.0;
            r[2] = f64::NAN;
            assert!(t.update(150_000_000, &r).is_ok());
            assert_eq!((t.rejections().absurd, t.rejections().missing, t.rejections().underdetermined), (1, 1, 1));
            let exact = ranges(&p, 1.0);
            for k in 4..60 {
                t.update(k * 50_000_000, &exact).unwrap();
            }
            finals.push(t.state().unwrap());
        }
        // Once the spread is the noise's (the first predictions, 300 mm/s unknown, spread ~15 mm
        // and the UKF's mean range rightly lies longer), 200 mm ranges curve far less than 0.5 mm.
        let ((xu, pu), (xe, pe)) = (finals[0], finals[1]);
        assert!((xu - xe).fixed_rows::<3>(0).norm() < 0.5 / 50.0, "{xu} vs {xe}");
        assert!((pu - pe).fixed_view::<3, 3>(0, 0).abs().max() < 1e-2 * pu[(0, 0)]);
    }

    #[test]
    fn ranges_that_agree_among_themselves_but_not_with_the_prediction_restart_the_track_keeping_k() {
        let mut t = RangeTracker::new(config(RangeUpdate::Unscented), Box::new(ConstantVelocity::new(100.0))).unwrap();
        let p = Vector3::new(12.0, -30.0, 20.0);
        for k in 0..40 {
            t.update(k * 50_000_000, &ranges(&p, 1.012)).unwrap();
        }
        let (k_before, _) = t.scale().unwrap();
        // 60 mm in 50 ms: far outside what q = 100 lets the prediction reach. One such epoch waits
        // for the next to confirm it (a multipath range absorbed by four looks the same once).
        let q = p + Vector3::new(60.0, 0.0, 0.0);
        assert!(t.update(40 * 50_000_000, &ranges(&q, 1.012)).is_err());
        let track = t.update(41 * 50_000_000, &ranges(&q, 1.012)).unwrap();
        assert!(track.update.is_none(), "a start");
        // The confirming epoch's ranges are used (the start); the held one's were counted.
        assert_eq!((t.rejections().reinitialised, t.rejections().outliers), (1, 4));
        assert!((track.x.fixed_rows::<3>(0) - q).norm() < 0.05);
        assert!((t.scale().unwrap().0 - k_before).abs() < 1e-3, "k kept: {} vs {k_before}", t.scale().unwrap().0);
    }

    #[test]
    fn two_ranges_leave_the_third_direction_unobserved() {
        let mut t = RangeTracker::new(config(RangeUpdate::Unscented), Box::new(ConstantVelocity::new(100.0))).unwrap();
        let p = Vector3::new(0.0, 0.0, 0.0);
        t.update(0, &ranges(&p, 1.0)).unwrap();
        let full = t.state().unwrap().1;
        for k in 1..40 {
            t.update(k * 50_000_000, &ranges(&p, 1.0)).unwrap();
        }
        let mut r = ranges(&p, 1.0);
        r[2] = f64::NAN;
        r[3] = f64::NAN;
        for k in 40..40 + UNDERDETERMINED_EPOCHS as i64 {
            t.update(k * 50_000_000, &r).unwrap();
        }
        // Longer, the track coasts (the motion model alone would hold the unseen direction).
        assert!(t.update((40 + UNDERDETERMINED_EPOCHS as i64) * 50_000_000, &r).is_err());
        assert_eq!(t.rejections().underdetermined, UNDERDETERMINED_EPOCHS as u64 + 1);
        let p1 = t.state().unwrap().1.fixed_view::<3, 3>(0, 0).into_owned();
        // The direction the two beacons do not see is the one across both their lines of sight.
        let u0 = (p - beacons()[0]).normalize();
        let u1 = (p - beacons()[1]).normalize();
        let across = u0.cross(&u1).normalize();
        let along = (across.transpose() * p1 * across)[(0, 0)];
        let seen = (u0.transpose() * p1 * u0)[(0, 0)];
        assert!(along > 5.0 * seen, "across {along} vs seen {seen}, start {}", full[(0, 0)]);
    }
}
