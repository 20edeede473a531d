//! A tool's orientation as state: an error-state Kalman filter on SO(3) with angular velocity
//! (Solà 2017, "Quaternion kinematics for the error-state Kalman filter", §7, global error).
//!
//! Nominal state R (ToolToReference's rotation) and ω (rad/s, Reference axes); the error state
//! δx = [δθ; δω] with R_true = Exp(δθ) R and ω_true = ω + δω, covariance P (6×6). Motion: the
//! angular velocity is constant with white angular acceleration (PSD q, rad²/s³):
//! R⁺ = Exp(ω Δt) R, δθ⁺ = Exp(ω Δt) δθ + J_l(ω Δt) Δt δω, δω⁺ = δω,
//! Q = q [Δt³/3 I, Δt²/2 I; Δt²/2 I, Δt I]; or, with a time constant τ, an Ornstein–Uhlenbeck
//! rate: Δt → g = τ(1 − e^{−Δt/τ}) in the angle, ω⁺ = e^{−Δt/τ} ω, Q of the integrated process.
//!
//! Measurements:
//! - a rotation (6-DoF: an optical marker, a 6-DoF coil) R_m = Exp(v) R_true, v ~ N(0, Σ):
//!   y = Log(R_m R') ≈ δθ + v, H = [I 0];
//! - an axis (a 5-DoF coil: its z only, the roll unobserved): the body axis e is seen as
//!   a_m = R_true e + v across it. With â = R e and b₁, b₂ a basis of the plane across â,
//!   y = [b₁'a_m; b₂'a_m] ≈ −[b₁'; b₂'] [â]× δθ + v, v ~ N(0, σ² I₂). H has nothing along â: the
//!   roll about the axis is never updated and its variance grows with the motion noise
//!   (held at an unknown angle, ±π, its rate's at most the start's), never claims a value.
//!
//! After an update, δx̂ is put into the nominal state (R ← Exp(δθ̂) R, ω ← ω + δω̂) and reset
//! (the reset's Jacobian I − ½[δθ̂]× is applied to P's rotation rows; Solà §7.2).
//! A rotation that is not one (|R'R − I| > ORTHONORMAL_TOLERANCE, 1e-3, or det R < 0) is refused and
//! counted, never re-orthonormalised; so are non-finite inputs, time going backwards, an
//! innovation beyond the gate (a run of `reinit_after` gated ones restarts the track at the last).

use nalgebra::{Matrix2, Matrix3, Matrix6, Rotation3, SMatrix, Vector2, Vector3, Vector6};

use crate::em_distortion::{exp_so3, log_so3, skew};
use crate::error::TrackerError;
use crate::stats::chi2_quantile;
use crate::Nanos;

/// Largest |R'R − I| entry of a rotation taken as one. Not 1e-6: NDI trackers report quaternions
/// to 4 decimals, and PLUS's matrices of them are off by 2–5e-4 (../shared/data/plus: every pose
/// of EightLandmarkPointsTrackedForPhantomRegistration and Prostate10_tracker, median 2–3e-4, max
/// 5.1e-4); a scale, a reflection or a matrix that is no rotation at all is far beyond it.
pub const ORTHONORMAL_TOLERANCE: f64 = 1e-3;
/// An unknown roll: σ of the angle about an axis no measurement sees, rad (its rate's σ is at
/// most the start's, `init_rate_sd`: a hand does not spin a tool faster).
pub const UNKNOWN_ROLL_RAD: f64 = std::f64::consts::PI;
/// The roll's σ once taken from a rotation measurement (before that measurement weighs in).
const ALIGNED_ROLL_RAD: f64 = 0.1;

#[derive(Debug, Clone)]
pub struct OrientationTrackerConfig {
    /// Sensor name, used in every error.
    pub sensor: String,
    /// White angular acceleration PSD, rad²/s³.
    pub angular_q: f64,
    /// The angular velocity's time constant, s (an Ornstein–Uhlenbeck rate: a hand's turn does
    /// not go on for ever; over a gap the track turns by at most ω τ); `None`: constant.
    pub rate_tau_s: Option<f64>,
    /// σ of the angular velocity at a start, rad/s (and the most a 5-DoF track's unseen roll
    /// rate may have).
    pub init_rate_sd: f64,
    /// Gate probability of the innovation (χ² of its dof); `None`: no gate.
    pub gate_probability: Option<f64>,
    /// Restart at the measurement that completes this many gated ones in a row.
    pub reinit_after: u32,
    /// A measurement this long after the last update restarts the track (`None`: never).
    pub restart_after_ns: Option<Nanos>,
}

impl OrientationTrackerConfig {
    pub fn new(sensor: &str, angular_q: f64) -> Self {
        OrientationTrackerConfig { sensor: sensor.into(), angular_q, rate_tau_s: None, init_rate_sd: 1.0, gate_probability: Some(0.9999), reinit_after: 5, restart_after_ns: Some(500_000_000) }
    }
}

/// Measurements the tracker refused, per reason, and its restarts.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct OrientationRejections {
    pub gated: u64,
    pub restarted: u64,
    /// Not a rotation (not orthonormal, or a reflection).
    pub not_a_rotation: u64,
    pub non_finite: u64,
    pub bad_covariance: u64,
    pub time_went_backwards: u64,
    pub numerical: u64,
}

/// What an update saw: the innovation's NIS, ln det S and its degrees of freedom (a start: NIS 0,
/// dof 0); the predictive log-likelihood is −½(NIS + ln det S + dof ln 2π).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Innovation {
    pub nis: f64,
    pub ln_det_s: f64,
    pub dof: usize,
}

impl Innovation {
    const START: Innovation = Innovation { nis: 0.0, ln_det_s: 0.0, dof: 0 };

    pub fn log_likelihood(&self) -> f64 {
        -0.5 * (self.nis + self.ln_det_s + self.dof as f64 * (std::f64::consts::TAU).ln())
    }
}

/// The orientation at a time: rotation, angular velocity and the error state's covariance
/// ([δθ; δω], rad², Reference axes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrientationEstimate {
    pub t_ns: Nanos,
    pub rotation: Matrix3<f64>,
    pub rate: Vector3<f64>,
    pub cov: Matrix6<f64>,
}

impl OrientationEstimate {
    /// The rotation's covariance (δθ, rad²).
    pub fn rotation_cov(&self) -> Matrix3<f64> {
        self.cov.fixed_view::<3, 3>(0, 0).into_owned()
    }

    /// The direction of body axis `e` in Reference, a = R e, with its covariance
    /// [a]× Σ_θ [a]×' (rad², in the plane across a).
    pub fn axis(&self, e: &Vector3<f64>) -> (Vector3<f64>, Matrix3<f64>) {
        let a = self.rotation * e.normalize();
        let s = skew(&a);
        (a, s * self.rotation_cov() * s.transpose())
    }
}

/// J_l(φ): the left Jacobian of SO(3) (Solà 2017, eq. 181).
fn left_jacobian(phi: &Vector3<f64>) -> Matrix3<f64> {
    let th = phi.norm();
    let s = skew(phi);
    if th < 1e-6 {
        return Matrix3::identity() + s * 0.5;
    }
    Matrix3::identity() + s * ((1.0 - th.cos()) / (th * th)) + s * s * ((th - th.sin()) / (th * th * th))
}

/// Whether `r` is a rotation: finite, |R'R − I| ≤ ORTHONORMAL_TOLERANCE entrywise and det R > 0;
/// the reason when it is not.
pub fn check_rotation(r: &Matrix3<f64>) -> Result<(), String> {
    if let Some(v) = r.iter().find(|v| !v.is_finite()) {
        return Err(format!("rotation has a non-finite entry {v}"));
    }
    let off = (r.transpose() * r - Matrix3::identity()).abs().max();
    if off > ORTHONORMAL_TOLERANCE {
        return Err(format!("rotation is not orthonormal: |R'R - I| = {off:.3e} > {ORTHONORMAL_TOLERANCE:e}"));
    }
    let det = r.determinant();
    if det <= 0.0 {
        return Err(format!("rotation is a reflection: det R = {det:.6}"));
    }
    Ok(())
}

/// A basis of the plane across the unit vector `a`.
fn across(a: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let helper = if a.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
    let b1 = (helper - a * a.dot(&helper)).normalize();
    (b1, a.cross(&b1))
}

/// A rotation taking the body axis `e` onto `a` (the smallest one).
fn rotation_onto(e: &Vector3<f64>, a: &Vector3<f64>) -> Matrix3<f64> {
    Rotation3::rotation_between(e, a).map_or_else(
        // Opposite: half a turn about any axis across e.
        || exp_so3(&(across(&e.normalize()).0 * std::f64::consts::PI)),
        |r| r.into_inner(),
    )
}

#[derive(Debug, Clone)]
pub struct OrientationTracker {
    cfg: OrientationTrackerConfig,
    rotation: Matrix3<f64>,
    rate: Vector3<f64>,
    p: Matrix6<f64>,
    t: Option<Nanos>,
    /// The body axis of an axis-only track (its roll unknown) until a rotation is seen.
    roll_unknown: Option<Vector3<f64>>,
    gated_in_a_row: u32,
    rejections: OrientationRejections,
    updates: u64,
    /// The gate's χ² thresholds for an axis (2 dof) and a rotation (3 dof), found once.
    gates: Option<[f64; 2]>,
}

enum Seen<'a> {
    Rotation(&'a Matrix3<f64>, &'a Matrix3<f64>),
    Axis { body: Vector3<f64>, measured: Vector3<f64>, var: f64 },
}

impl OrientationTracker {
    pub fn new(cfg: OrientationTrackerConfig) -> Self {
        let gates = cfg.gate_probability.map(|p| [chi2_quantile(p, 2.0), chi2_quantile(p, 3.0)]);
        OrientationTracker { cfg, rotation: Matrix3::identity(), rate: Vector3::zeros(), p: Matrix6::zeros(), t: None, roll_unknown: None, gated_in_a_row: 0, rejections: OrientationRejections::default(), updates: 0, gates }
    }

    pub fn rejections(&self) -> OrientationRejections {
        self.rejections
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Its white angular acceleration PSD, rad²/s³.
    pub fn angular_q(&self) -> f64 {
        self.cfg.angular_q
    }

    pub fn last_time(&self) -> Option<Nanos> {
        self.t
    }

    pub fn is_initialised(&self) -> bool {
        self.t.is_some()
    }

    /// The estimate at the last update.
    pub fn estimate(&self) -> Option<OrientationEstimate> {
        Some(OrientationEstimate { t_ns: self.t?, rotation: self.rotation, rate: self.rate, cov: self.with_roll(&self.rotation, self.p) })
    }

    /// A 5-DoF track's P (kept without the roll) with the unknown roll about its axis.
    fn with_roll(&self, rotation: &Matrix3<f64>, mut p: Matrix6<f64>) -> Matrix6<f64> {
        if let Some(e) = self.roll_unknown {
            let a = rotation * e;
            let theta = p.fixed_view::<3, 3>(0, 0) + a * a.transpose() * UNKNOWN_ROLL_RAD.powi(2);
            p.fixed_view_mut::<3, 3>(0, 0).copy_from(&theta);
        }
        p
    }

    /// The estimate predicted to `t_ns` (not stored); at the last update's time if `t_ns` is
    /// before it (never predicted backwards).
    pub fn predict_to(&self, t_ns: Nanos) -> Option<OrientationEstimate> {
        let t0 = self.t?;
        if t_ns <= t0 {
            return self.estimate();
        }
        let (rotation, rate, p) = self.predicted(t_ns - t0);
        Some(OrientationEstimate { t_ns, rotation, rate, cov: self.with_roll(&rotation, p) })
    }

    fn predicted(&self, dt_ns: Nanos) -> (Matrix3<f64>, Vector3<f64>, Matrix6<f64>) {
        let dt = dt_ns as f64 * 1e-9;
        let q = self.cfg.angular_q;
        // The angle's gain on the rate (g), the rate's decay (a) and the discrete Q's blocks:
        // constant velocity, or the integrated Ornstein–Uhlenbeck rate of time constant τ.
        let (g, a, q_tt, q_tw, q_ww) = match self.cfg.rate_tau_s {
            None => (dt, 1.0, q * dt.powi(3) / 3.0, q * dt.powi(2) / 2.0, q * dt),
            Some(tau) => {
                let (e1, e2) = ((-dt / tau).exp(), (-2.0 * dt / tau).exp());
                let g = tau * (1.0 - e1);
                (g, e1, q * tau * tau * (dt - 2.0 * g + 0.5 * tau * (1.0 - e2)), 0.5 * q * g * g, 0.5 * q * tau * (1.0 - e2))
            }
        };
        let phi = self.rate * g;
        let turn = exp_so3(&phi);
        let mut f = Matrix6::identity();
        f.fixed_view_mut::<3, 3>(0, 0).copy_from(&turn);
        f.fixed_view_mut::<3, 3>(0, 3).copy_from(&(left_jacobian(&phi) * g));
        f.fixed_view_mut::<3, 3>(3, 3).copy_from(&(Matrix3::identity() * a));
        let mut qd = Matrix6::zeros();
        for i in 0..3 {
            qd[(i, i)] = q_tt;
            qd[(i, i + 3)] = q_tw;
            qd[(i + 3, i)] = q_tw;
            qd[(i + 3, i + 3)] = q_ww;
        }
        let mut p = f * self.p * f.transpose() + qd;
        let rotation = turn * self.rotation;
        if let Some(e) = self.roll_unknown {
            forget_roll(&mut p, &(rotation * e), self.cfg.init_rate_sd);
        }
        (rotation, self.rate * a, 0.5 * (p + p.transpose()))
    }

    /// A rotation measurement (ToolToReference's rotation) at `t_ns` with covariance `cov` (rad²,
    /// Reference axes). Returns the NIS (3 dof), or why it was refused (the track untouched).
    pub fn update_rotation(&mut self, t_ns: Nanos, rotation: &Matrix3<f64>, cov: &Matrix3<f64>) -> Result<Innovation, TrackerError> {
        if let Err(what) = check_rotation(rotation) {
            if rotation.iter().all(|v| v.is_finite()) {
                self.rejections.not_a_rotation += 1;
            } else {
                self.rejections.non_finite += 1;
            }
            return Err(self.invalid(what));
        }
        self.check_cov(cov)?;
        self.update(t_ns, Seen::Rotation(rotation, cov))
    }

    /// An axis measurement at `t_ns`: body axis `body` (the coil's z in the tool frame) seen along
    /// `measured` (Reference), σ² `var` per component across it (rad²). Returns the NIS (2 dof).
    pub fn update_axis(&mut self, t_ns: Nanos, body: &Vector3<f64>, measured: &Vector3<f64>, var: f64) -> Result<Innovation, TrackerError> {
        let finite = body.iter().chain(measured.iter()).all(|v| v.is_finite()) && var.is_finite();
        if !finite {
            self.rejections.non_finite += 1;
            return Err(self.invalid("axis measurement has a non-finite value".into()));
        }
        let (nb, nm) = (body.norm(), measured.norm());
        if (nb - 1.0).abs() > 1e-3 || (nm - 1.0).abs() > 1e-3 {
            self.rejections.not_a_rotation += 1;
            return Err(self.invalid(format!("axis is not a unit vector (|body| = {nb:.6}, |measured| = {nm:.6})")));
        }
        if !(var > 0.0) {
            self.rejections.bad_covariance += 1;
            return Err(self.invalid(format!("axis variance {var:e} is not positive")));
        }
        self.update(t_ns, Seen::Axis { body: body / nb, measured: measured / nm, var })
    }

    fn invalid(&self, what: String) -> TrackerError {
        TrackerError::Invalid { sensor: self.cfg.sensor.clone(), what }
    }

    fn check_cov(&mut self, cov: &Matrix3<f64>) -> Result<(), TrackerError> {
        if cov.iter().any(|v| !v.is_finite()) {
            self.rejections.non_finite += 1;
            return Err(self.invalid("rotation covariance has a non-finite entry".into()));
        }
        if (cov - cov.transpose()).abs().max() > 1e-9 * cov.abs().max().max(1e-300) || nalgebra::Cholesky::new(*cov).is_none() {
            self.rejections.bad_covariance += 1;
            return Err(self.invalid("rotation covariance is not symmetric positive definite".into()));
        }
        Ok(())
    }

    #[inline(never)]
    fn start(&mut self, t_ns: Nanos, seen: &Seen) {
        let rate_var = self.cfg.init_rate_sd.powi(2);
        let mut p = Matrix6::zeros();
        p.fixed_view_mut::<3, 3>(3, 3).copy_from(&(Matrix3::identity() * rate_var));
        match seen {
            Seen::Rotation(r, cov) => {
                self.rotation = **r;
                p.fixed_view_mut::<3, 3>(0, 0).copy_from(*cov);
                self.roll_unknown = None;
            }
            Seen::Axis { body, measured, var } => {
                self.rotation = rotation_onto(body, measured);
                // σ² across the axis; the roll about it is kept out of P (added in the outputs).
                let body_cov = (Matrix3::identity() - body * body.transpose()) * *var;
                p.fixed_view_mut::<3, 3>(0, 0).copy_from(&(self.rotation * body_cov * self.rotation.transpose()));
                self.roll_unknown = Some(*body);
            }
        }
        self.rate = Vector3::zeros();
        self.p = p;
        self.t = Some(t_ns);
        self.gated_in_a_row = 0;
        self.updates += 1;
    }

    fn update(&mut self, t_ns: Nanos, seen: Seen) -> Result<Innovation, TrackerError> {
        let Some(t0) = self.t else {
            self.start(t_ns, &seen);
            return Ok(Innovation::START);
        };
        if t_ns < t0 {
            self.rejections.time_went_backwards += 1;
            return Err(TrackerError::TimeWentBackwards { sensor: self.cfg.sensor.clone(), t_ns, last_ns: t0, tolerance_ns: 0 });
        }
        if self.cfg.restart_after_ns.is_some_and(|gap| t_ns - t0 > gap) {
            self.rejections.restarted += 1;
            self.start(t_ns, &seen);
            return Ok(Innovation::START);
        }
        let (mut rotation, rate, mut p) = if t_ns > t0 { self.predicted(t_ns - t0) } else { (self.rotation, self.rate, self.p) };
        if let (Seen::Rotation(r, _), Some(e)) = (&seen, self.roll_unknown) {
            // A full rotation after axes only: the roll is taken from it (the nominal turned about
            // its axis onto the measurement's roll), then the update weighs the rest.
            let a = rotation * e;
            for _ in 0..2 {
                let psi = a.dot(&log_so3(&(**r * rotation.transpose())));
                rotation = exp_so3(&(a * psi)) * rotation;
            }
            let theta = p.fixed_view::<3, 3>(0, 0) + a * a.transpose() * ALIGNED_ROLL_RAD.powi(2);
            p.fixed_view_mut::<3, 3>(0, 0).copy_from(&theta);
        }
        let (dx, p_new, (nis, ln_det_s), dof) = match &seen {
            Seen::Rotation(r, cov) => {
                let y = log_so3(&(**r * rotation.transpose()));
                let mut h = SMatrix::<f64, 3, 6>::zeros();
                h.fixed_view_mut::<3, 3>(0, 0).copy_from(&Matrix3::identity());
                let (dx, p_new, nis) = self.kalman::<3>(&p, &h, &y, cov).ok_or_else(|| self.numerical())?;
                (dx, p_new, nis, 3)
            }
            Seen::Axis { body, measured, var } => {
                let a = rotation * body;
                let (b1, b2) = across(&a);
                let y = Vector2::new(b1.dot(measured), b2.dot(measured));
                let s = skew(&a);
                let mut h = SMatrix::<f64, 2, 6>::zeros();
                h.fixed_view_mut::<1, 3>(0, 0).copy_from(&(-(b1.transpose() * s)));
                h.fixed_view_mut::<1, 3>(1, 0).copy_from(&(-(b2.transpose() * s)));
                let (dx, p_new, nis) = self.kalman::<2>(&p, &h, &y, &(Matrix2::identity() * *var)).ok_or_else(|| self.numerical())?;
                (dx, p_new, nis, 2)
            }
        };
        if let Some(gates) = self.gates {
            let threshold = gates[dof - 2];
            if nis > threshold {
                self.gated_in_a_row += 1;
                if self.gated_in_a_row >= self.cfg.reinit_after {
                    self.rejections.restarted += 1;
                    self.start(t_ns, &seen);
                    return Ok(Innovation::START);
                }
                self.rejections.gated += 1;
                return Err(TrackerError::Gated { sensor: self.cfg.sensor.clone(), t_ns, nis, threshold });
            }
        }
        self.gated_in_a_row = 0;
        let dth = dx.fixed_rows::<3>(0).into_owned();
        self.rotation = exp_so3(&dth) * rotation;
        self.rate = rate + dx.fixed_rows::<3>(3);
        // The reset: δθ measured about the corrected nominal (Solà §7.2, G = I − ½[δθ̂]×).
        let mut g = Matrix6::identity();
        g.fixed_view_mut::<3, 3>(0, 0).copy_from(&(Matrix3::identity() - skew(&dth) * 0.5));
        let mut p = g * p_new * g.transpose();
        if matches!(seen, Seen::Rotation(..)) {
            self.roll_unknown = None;
        } else if let Some(e) = self.roll_unknown {
            forget_roll(&mut p, &(self.rotation * e), self.cfg.init_rate_sd);
        }
        self.p = 0.5 * (p + p.transpose());
        self.t = Some(t_ns);
        self.updates += 1;
        Ok(Innovation { nis, ln_det_s, dof })
    }

    fn numerical(&self) -> TrackerError {
        TrackerError::Filter { sensor: self.cfg.sensor.clone(), source: crate::error::FilterError::InnovationNotPositiveDefinite { min_diag: f64::NAN } }
    }

    /// One Kalman step on the error state (Joseph form): δx̂, P⁺ and (NIS, ln det S); `None` if S
    /// is not positive definite.
    fn kalman<const M: usize>(&self, p: &Matrix6<f64>, h: &SMatrix<f64, M, 6>, y: &SMatrix<f64, M, 1>, r: &SMatrix<f64, M, M>) -> Option<(Vector6<f64>, Matrix6<f64>, (f64, f64))> {
        let s = h * p * h.transpose() + r;
        let chol = nalgebra::Cholesky::new(0.5 * (s + s.transpose()))?;
        let s_inv = chol.inverse();
        let k = p * h.transpose() * s_inv;
        let nis = (y.transpose() * s_inv * y)[0];
        let ln_det_s = 2.0 * chol.l_dirty().diagonal().iter().map(|d| d.ln()).sum::<f64>();
        let a = Matrix6::identity() - k * h;
        let p_new = a * p * a.transpose() + k * r * k.transpose();
        Some((k * y, p_new, (nis, ln_det_s)))
    }
}

/// A 5-DoF track's roll about `a` kept out of P: the roll is unknown (±π, added to the outputs)
/// and nothing may be learned of it, whatever the linearisation would make of a huge variance
/// (the reset and the turning axis leak it across; cf. Huang et al. 2010 on EKF observability);
/// its rate's variance at most `max_rate`². Projections and a rescaling along `a`: P stays
/// positive semi-definite.
fn forget_roll(p: &mut Matrix6<f64>, a: &Vector3<f64>, max_rate: f64) {
    let a = a.normalize();
    let aa = a * a.transpose();
    let mut t = Matrix6::identity();
    t.fixed_view_mut::<3, 3>(0, 0).copy_from(&(Matrix3::identity() - aa));
    let mut out = t * *p * t.transpose();
    let v = (a.transpose() * out.fixed_view::<3, 3>(3, 3) * a)[0];
    if v > max_rate.powi(2) {
        let s = (max_rate.powi(2) / v).sqrt();
        let mut t = Matrix6::identity();
        t.fixed_view_mut::<3, 3>(3, 3).copy_from(&(Matrix3::identity() + aa * (s - 1.0)));
        out = t * out * t.transpose();
    }
    *p = out;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stats::average_chi2_band;
    use crate::test_gauss::gauss;

    const MS: Nanos = 1_000_000;

    fn noisy(r: &Matrix3<f64>, sd: f64, g: &mut impl FnMut() -> f64) -> Matrix3<f64> {
        exp_so3(&(Vector3::new(g(), g(), g()) * sd)) * r
    }

    /// A tool turning with a wandering angular velocity (white angular acceleration of PSD q,
    /// simulated finely), seen every 20 ms.
    fn truth(seed: u64, q: f64, steps: usize) -> Vec<(Nanos, Matrix3<f64>)> {
        truth_tau(seed, q, None, steps)
    }

    /// The same with the angular velocity an Ornstein–Uhlenbeck process of time constant τ.
    fn truth_tau(seed: u64, q: f64, tau: Option<f64>, steps: usize) -> Vec<(Nanos, Matrix3<f64>)> {
        let mut g = gauss(seed);
        let (mut r, mut w) = (exp_so3(&Vector3::new(0.3, -0.2, 0.5)), Vector3::new(0.2, 0.1, -0.3));
        let fine = 10;
        let dt = 0.02 / fine as f64;
        let mut out = Vec::new();
        for k in 0..steps {
            for _ in 0..fine {
                r = exp_so3(&(w * dt)) * r;
                w += Vector3::new(g(), g(), g()) * (q * dt).sqrt() - tau.map_or(Vector3::zeros(), |t| w * (dt / t));
            }
            out.push((k as Nanos * 20 * MS, r));
        }
        out
    }

    #[test]
    fn rotations_are_tracked_with_nees_in_band() {
        let (q, sd) = (0.5, 0.4f64.to_radians());
        let runs = 40;
        let mut nees_sum = 0.0;
        let mut n = 0;
        let mut err2 = 0.0;
        let mut gated = 0;
        for run in 0..runs {
            let tr = truth(100 + run, q, 300);
            let mut g = gauss(900 + run);
            let mut f = OrientationTracker::new(OrientationTrackerConfig::new("optical", q));
            let cov = Matrix3::identity() * sd * sd;
            for (t, r) in &tr {
                // The gate (χ²₃ at 0.9999) refuses about one sample in 10⁴.
                let _ = f.update_rotation(*t, &noisy(r, sd, &mut g), &cov);
            }
            gated += f.rejections().gated;
            // The last estimate against the truth: one sample per run (independent across runs).
            let e = f.estimate().unwrap();
            let d = log_so3(&(tr.last().unwrap().1 * e.rotation.transpose()));
            nees_sum += (d.transpose() * e.rotation_cov().try_inverse().unwrap() * d)[0];
            n += 1;
            err2 += d.norm_squared();
        }
        let (lo, hi) = average_chi2_band(n, 3, 0.99);
        let anees = nees_sum / n as f64;
        assert!(anees > lo && anees < hi, "ANEES {anees:.2} outside [{lo:.2}, {hi:.2}]");
        assert!(gated <= 5, "{gated} of {} gated", runs * 300);
        // The error is as small as the model says: per axis the steady state of the 1-D constant
        // velocity filter (q, σ², 20 ms), below one sample's σ².
        let dt: f64 = 0.02;
        let (fm, qm) = (Matrix2::new(1.0, dt, 0.0, 1.0), Matrix2::new(q * dt.powi(3) / 3.0, q * dt * dt / 2.0, q * dt * dt / 2.0, q * dt));
        let mut pm = Matrix2::identity();
        for _ in 0..2000 {
            pm = fm * pm * fm.transpose() + qm;
            let k = pm.column(0) / (pm[(0, 0)] + sd * sd);
            pm -= k * pm.row(0);
        }
        assert!(pm[(0, 0)] < sd * sd);
        let ratio = err2 / n as f64 / (3.0 * pm[(0, 0)]);
        assert!(ratio > lo / 3.0 && ratio < hi / 3.0, "error² over the steady state's {ratio:.2} outside [{:.2}, {:.2}]", lo / 3.0, hi / 3.0);
    }

    #[test]
    fn a_decaying_rate_is_tracked_with_nees_in_band_and_stops_turning_over_a_gap() {
        let (q, sd, tau) = (2.0, 0.3f64.to_radians(), 0.5);
        let (mut nees, mut n) = (0.0, 0);
        for run in 0..40 {
            let tr = truth_tau(300 + run, q, Some(tau), 300);
            let mut g = gauss(700 + run);
            let mut f = OrientationTracker::new(OrientationTrackerConfig { rate_tau_s: Some(tau), ..OrientationTrackerConfig::new("t", q) });
            for (t, r) in &tr {
                let _ = f.update_rotation(*t, &noisy(r, sd, &mut g), &(Matrix3::identity() * sd * sd));
            }
            let e = f.estimate().unwrap();
            let d = log_so3(&(tr.last().unwrap().1 * e.rotation.transpose()));
            nees += (d.transpose() * e.rotation_cov().try_inverse().unwrap() * d)[0];
            n += 1;
        }
        let (lo, hi) = average_chi2_band(n, 3, 0.99);
        let anees = nees / n as f64;
        assert!(anees > lo && anees < hi, "ANEES {anees:.2} outside [{lo:.2}, {hi:.2}]");
        // Turning at 1 rad/s, then nothing seen for 5 s: the track turns by ω τ = 0.5 rad at most,
        // and its rate has decayed.
        let mut f = OrientationTracker::new(OrientationTrackerConfig { rate_tau_s: Some(tau), gate_probability: None, ..OrientationTrackerConfig::new("t", q) });
        for k in 0..50 {
            let t = k as Nanos * 20 * MS;
            f.update_rotation(t, &exp_so3(&Vector3::new(0.0, 0.0, t as f64 * 1e-9)), &(Matrix3::identity() * sd * sd)).unwrap();
        }
        let last = f.estimate().unwrap();
        let later = f.predict_to(last.t_ns + 5_000 * MS).unwrap();
        let turned = log_so3(&(later.rotation * last.rotation.transpose())).norm();
        assert!(turned < 1.05 * last.rate.norm() * tau && later.rate.norm() < 0.01, "turned {turned:.3} rad, rate {}", later.rate.norm());
    }

    #[test]
    fn about_a_fixed_axis_it_is_the_constant_velocity_kalman_filter_on_the_angle() {
        // Rotation about z only: the error state's z row is a 1-D CV filter on the angle.
        let (q, sd) = (0.3, 0.01);
        let mut f = OrientationTracker::new(OrientationTrackerConfig { gate_probability: None, ..OrientationTrackerConfig::new("t", q) });
        let cov = Matrix3::identity() * sd * sd;
        let (mut x, mut p) = (nalgebra::Vector2::new(0.0, 0.0), Matrix2::zeros());
        let mut g = gauss(7);
        for k in 0..100 {
            let t = k as Nanos * 25 * MS;
            let z = 0.7 * k as f64 * 0.025 + g() * sd;
            let rz = exp_so3(&Vector3::new(0.0, 0.0, z));
            f.update_rotation(t, &rz, &cov).unwrap();
            if k == 0 {
                x = nalgebra::Vector2::new(z, 0.0);
                p = Matrix2::new(sd * sd, 0.0, 0.0, 1.0);
            } else {
                let dt: f64 = 0.025;
                let fm = Matrix2::new(1.0, dt, 0.0, 1.0);
                let qm = Matrix2::new(q * dt.powi(3) / 3.0, q * dt * dt / 2.0, q * dt * dt / 2.0, q * dt);
                x = fm * x;
                p = fm * p * fm.transpose() + qm;
                let s = p[(0, 0)] + sd * sd;
                let kk = p.column(0) / s;
                x += kk * (z - x[0]);
                p -= kk * p.row(0);
            }
        }
        let e = f.estimate().unwrap();
        let angle = log_so3(&e.rotation).z;
        assert!((angle - x[0]).abs() < 1e-9, "angle {angle} against the 1-D filter's {}", x[0]);
        assert!((e.rate.z - x[1]).abs() < 1e-7, "rate {} against {}", e.rate.z, x[1]);
        assert!((e.cov[(2, 2)] - p[(0, 0)]).abs() < 1e-12 && (e.cov[(5, 5)] - p[(1, 1)]).abs() < 1e-9);
    }

    #[test]
    fn an_axis_alone_leaves_the_roll_unknown_and_finds_the_axis() {
        let (q, sd) = (0.5, 0.3f64.to_radians());
        let tr = truth(3, q, 500);
        let mut g = gauss(4);
        let mut f = OrientationTracker::new(OrientationTrackerConfig::new("coil", q));
        let e = Vector3::z();
        for (t, r) in &tr {
            let a = noisy(r, sd, &mut g) * e;
            if let Err(err) = f.update_axis(*t, &e, &a, sd * sd) {
                panic!("{err} at {t}: {:?}", f.estimate());
            }
        }
        let est = f.estimate().unwrap();
        let (a, cov) = est.axis(&e);
        let truth_a = tr.last().unwrap().1 * e;
        let err = a.dot(&truth_a).clamp(-1.0, 1.0).acos();
        assert!(err < 4.0 * sd, "axis off by {:.3}°", err.to_degrees());
        assert!(cov.trace().sqrt() < 2.0 * sd, "axis σ {:.3}°", cov.trace().sqrt().to_degrees());
        // The roll about the axis: never claimed.
        let roll_var = (a.transpose() * est.rotation_cov() * a)[0];
        assert!((roll_var - UNKNOWN_ROLL_RAD.powi(2)).abs() < 1e-6, "roll σ {:.1}° claims a value", roll_var.sqrt().to_degrees());
        // A 6-DoF sample then pins it.
        let (t, r) = tr.last().unwrap();
        f.update_rotation(*t, r, &(Matrix3::identity() * sd * sd)).unwrap();
        let est = f.estimate().unwrap();
        assert!((a.transpose() * est.rotation_cov() * a)[0] < 4.0 * sd * sd);
    }

    #[test]
    fn log_inverts_exp_and_stays_finite_a_little_off_orthonormal() {
        for w in [Vector3::new(1e-9, 0.0, 0.0), Vector3::new(0.3, -0.2, 0.5), Vector3::new(0.0, 0.0, 3.1), Vector3::new(2.0, 1.0, -1.5), Vector3::new(-1.0, 2.0, 1.2)] {
            assert!((log_so3(&exp_so3(&w)) - w).norm() < 1e-9, "{w}");
            let rounded = log_so3(&(exp_so3(&w) * (1.0 + 5e-4)));
            assert!(rounded.iter().all(|v| v.is_finite()) && (rounded - w).norm() < 2e-3, "{w}: {rounded}");
        }
    }

    #[test]
    fn what_is_not_a_rotation_is_refused_and_counted() {
        let mut f = OrientationTracker::new(OrientationTrackerConfig::new("optical", 0.5));
        let cov = Matrix3::identity() * 1e-5;
        f.update_rotation(0, &Matrix3::identity(), &cov).unwrap();
        let scaled = Matrix3::identity() * 1.01;
        let err = f.update_rotation(10 * MS, &scaled, &cov).unwrap_err().to_string();
        assert!(err.contains("optical") && err.contains("not orthonormal"), "{err}");
        let reflection = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        assert!(f.update_rotation(20 * MS, &reflection, &cov).unwrap_err().to_string().contains("reflection"));
        let mut nan = Matrix3::identity();
        nan[(0, 1)] = f64::NAN;
        assert!(f.update_rotation(30 * MS, &nan, &cov).is_err());
        assert!(f.update_rotation(40 * MS, &Matrix3::identity(), &(Matrix3::identity() * -1.0)).is_err());
        // float32 rounding of a rotation is still one, and so is an NDI pose's (quaternion to 4
        // decimals: 5e-4 off).
        let ndi = exp_so3(&Vector3::new(1e-3, 0.0, 0.0)) * (1.0 + 2.5e-4);
        f.update_rotation(48 * MS, &ndi, &cov).unwrap();
        let r32 = exp_so3(&Vector3::new(1e-3, -2e-3, 1e-3)).map(|v| v as f32 as f64);
        f.update_rotation(50 * MS, &r32, &cov).unwrap();
        assert!(f.update_rotation(45 * MS, &r32, &cov).is_err());
        let r = f.rejections();
        assert_eq!((r.not_a_rotation, r.non_finite, r.bad_covariance, r.time_went_backwards), (2, 1, 1, 1));
        assert_eq!(f.updates(), 3, "the refused ones left the track as it was");
    }

    #[test]
    fn a_wrong_pose_is_gated_and_a_real_change_restarts() {
        let mut f = OrientationTracker::new(OrientationTrackerConfig::new("optical", 0.5));
        let sd = 0.2f64.to_radians();
        let cov = Matrix3::identity() * sd * sd;
        for k in 0..20 {
            f.update_rotation(k * 20 * MS, &Matrix3::identity(), &cov).unwrap();
        }
        let turned = exp_so3(&Vector3::new(0.2, 0.0, 0.0));
        assert!(matches!(f.update_rotation(400 * MS, &turned, &cov), Err(TrackerError::Gated { .. })));
        assert!(log_so3(&f.estimate().unwrap().rotation).norm() < 1e-3);
        for k in 1..5 {
            f.update_rotation(400 * MS + k * 20 * MS, &turned, &cov).ok();
        }
        assert_eq!(f.rejections().restarted, 1);
        assert!(log_so3(&(f.estimate().unwrap().rotation * turned.transpose())).norm() < 1e-9);
    }
}
