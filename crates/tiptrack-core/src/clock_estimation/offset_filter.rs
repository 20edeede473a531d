//! One sensor's clock against the reference sensor: an EKF on [offset, drift] that aligns the
//! sensor's tip positions with the reference track, with the offset in the state as in
//! z ≈ h(x(t)) + (∂h/∂x) ẋ t_d (Li & Mourikis, IJRR 33(7) 2014).
//!
//! State (14): θ the offset t_sensor − t_ref now (ms), d its drift rate (ms/s; 1 ppm = 1e-3),
//! b the sensor's spatial bias at the current tip position (mm), J = ∂b/∂p (3×3, row-major).
//!
//! ```text
//! predict (dt s, reference displacement Δp):  θ ← θ + d·dt,   b ← b + J·Δp
//! measure at t̂ = t_s − θ̂:  ν = z − p_ref(t̂) − b̂,   H = [−v_ref(t̂)·1e-3 | 0 | I₃ | 0]
//!                            R = R_sensor + P_ref,p(t̂) + v v'·σ_jitter² + P_ref,v·σ_θ² + ¾ a a'·σ_θ⁴
//! ```
//!
//! Why b and J (the EM field is distorted by several mm): a constant bias (registration
//! residual) is b itself; a smooth field varies with position, b(p) ≈ b + J(p − p₀). A bias
//! state alone must random-walk to follow it, and a random-walk bias high-passes the innovation:
//! the high-passed J·Δp of a move has the bell shape of the velocity and is read as an offset
//! (a 5 % gradient behind a 1 s bias time constant is ~50 ms). With J in the state the
//! position-shaped part of ν goes to J and only the velocity-shaped part to θ. Speed magnitudes
//! (frame-free, what calib/temporal correlates offline) compare derivatives, whose noise is
//! ~10× larger per sample; positions are what converges within seconds.
//!
//! Observability needs motion: H_θ = −v. While the reference is still (|v| < `still_speed`),
//! or its fitted velocity is not significantly non-zero, the update is Schmidt-style: the gain rows of θ and d are zero (Joseph form keeps P exact for
//! that gain), so the offset variance does not shrink; it grows with the random walk. Without
//! a reference state (occlusion, start-up) there is no update and the variance grows likewise.
//! NIS above `gate_nis` is an outlier (counted, not used); after `reset_after_gated` in a row,
//! b and J restart from their prior (the field changed, e.g. metal moved in) and θ, d are kept;
//! b restarts (as at the start) at the next sample's residual z − p_ref, since a distortion
//! beyond the prior sd would otherwise gate forever. The b and J walks are scaled by
//! (NIS̄/3)² (≥ 1), NIS̄ the running mean over `adaptive_nis_s`: a field that moves or bends
//! faster than the walks allow widens them instead of being gated or read as an offset.

use super::reference::ReferenceState;
use super::ClockError;
use crate::filters::symmetrize;
use crate::stats::chi2_quantile;
use crate::time::seconds;
use crate::{Clock, Matrix, Nanos, Vector};

pub(crate) const NX: usize = 14;
const TH: usize = 0;
const DR: usize = 1;
const B: usize = 2;
const J: usize = 5;

/// Settings of one sensor's offset filter. Standard deviations (sd) are 1σ; random walks (rw)
/// are per √s (or per √mm of path for the gradient).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OffsetFilterConfig {
    /// Prior offset t_sensor − t_ref (ms) and its sd. PLUS: offsets up to a few hundred ms.
    pub prior_offset_ms: f64,
    pub prior_offset_sd_ms: f64,
    /// Prior drift sd (ppm).
    pub prior_drift_sd_ppm: f64,
    /// Prior sd of the bias b (mm: registration residual + distortion) and of each J entry.
    pub prior_bias_sd_mm: f64,
    pub prior_gradient_sd: f64,
    /// Random walk of the offset (ms/√s) and of the drift (ppm/√s).
    pub offset_rw_ms: f64,
    pub drift_rw_ppm: f64,
    /// Random walk of b in time (mm/√s): time-varying distortion (moving metal).
    pub bias_rw_mm: f64,
    /// Random walk of each J entry per √mm of tip path: curvature of the field.
    pub gradient_rw_per_sqrt_mm: f64,
    /// Time constant (s) of the running mean NIS that scales the b and J walks up while the
    /// field outruns the model (moving metal, strong curvature); 0: fixed walks.
    pub adaptive_nis_s: f64,
    /// Largest factor on the b and J walk variances.
    pub adaptive_max_scale: f64,
    /// Timestamp jitter of the sensor, 1σ (ms).
    pub jitter_ms: f64,
    /// Below this reference speed (mm/s) the sample carries no timing information.
    pub still_speed_mm_s: f64,
    /// The fitted reference velocity counts as motion only if v'P_v⁻¹v exceeds this (3 dof).
    pub motion_nis: f64,
    /// NIS (3 dof) above which a sample is an outlier.
    pub gate_nis: f64,
    /// Consecutive outliers after which b and J restart from their prior (b at the residual).
    pub reset_after_gated: u32,
    /// Residuals in a row that must agree (χ²₃ at `gate_nis`) before the bias starts at their
    /// mean; 1: at the first residual; 0: never, the bias starts at its prior N(0, sd²) (a
    /// sensor whose bias is a calibration error of known size, not a field of unknown size).
    pub anchor_run: usize,
    /// `converged` once the offset sd is at most this (ms).
    pub converged_sd_ms: f64,
    /// The prior is split into hypotheses this far apart (ms) over ± `bank_range_sd` prior sd
    /// (`OffsetBank`); 0, or a prior sd below the spacing: one filter.
    pub bank_spacing_ms: f64,
    pub bank_range_sd: f64,
}

/// Why these random walks: the distortion varies with position (J), hardly with time, so b
/// and J walk slowly; 10× larger (0.1 mm/√s, 0.005/√mm) forgot offset information that the
/// data held and made σ conservative (offset ANEES 0.62 at 20 s in the synthetic test).
/// The offset walk (0.05 ms/√s) stands for oscillator wander and keeps the drift σ honest
/// against slowly correlated residuals (drift ANEES 1.5 with 0.02 over 120 s).
impl Default for OffsetFilterConfig {
    fn default() -> Self {
        Self {
            prior_offset_ms: 0.0,
            prior_offset_sd_ms: 100.0,
            prior_drift_sd_ppm: 100.0,
            prior_bias_sd_mm: 10.0,
            prior_gradient_sd: 0.05,
            offset_rw_ms: 0.05,
            drift_rw_ppm: 0.1,
            bias_rw_mm: 0.01,
            gradient_rw_per_sqrt_mm: 0.0005,
            adaptive_nis_s: 0.5,
            adaptive_max_scale: 1e4,
            jitter_ms: 0.5,
            still_speed_mm_s: 2.0,
            motion_nis: chi2_quantile(1.0 - 1e-6, 3.0),
            gate_nis: chi2_quantile(0.999, 3.0),
            reset_after_gated: 20,
            anchor_run: 3,
            converged_sd_ms: 2.0,
            bank_spacing_ms: 20.0,
            bank_range_sd: 3.0,
        }
    }
}

impl OffsetFilterConfig {
    pub fn validate(&self) -> Result<(), ClockError> {
        let positive = [
            ("prior_offset_sd_ms", self.prior_offset_sd_ms),
            ("prior_drift_sd_ppm", self.prior_drift_sd_ppm),
            ("prior_bias_sd_mm", self.prior_bias_sd_mm),
            ("prior_gradient_sd", self.prior_gradient_sd),
            ("gate_nis", self.gate_nis),
            ("motion_nis", self.motion_nis),
            ("converged_sd_ms", self.converged_sd_ms),
        ];
        if !(self.adaptive_max_scale >= 1.0 && self.adaptive_max_scale.is_finite()) {
            return Err(ClockError::BadParameter { name: "adaptive_max_scale", value: self.adaptive_max_scale, why: "must be at least 1 and finite" });
        }
        for (name, value) in positive {
            if !(value > 0.0 && value.is_finite()) {
                return Err(ClockError::BadParameter { name, value, why: "must be positive and finite" });
            }
        }
        let non_negative = [
            ("prior_offset_ms", self.prior_offset_ms.abs()),
            ("offset_rw_ms", self.offset_rw_ms),
            ("drift_rw_ppm", self.drift_rw_ppm),
            ("bias_rw_mm", self.bias_rw_mm),
            ("gradient_rw_per_sqrt_mm", self.gradient_rw_per_sqrt_mm),
            ("adaptive_nis_s", self.adaptive_nis_s),
            ("jitter_ms", self.jitter_ms),
            ("still_speed_mm_s", self.still_speed_mm_s),
            ("bank_spacing_ms", self.bank_spacing_ms),
            ("bank_range_sd", self.bank_range_sd),
        ];
        for (name, value) in non_negative {
            if !(value >= 0.0 && value.is_finite()) {
                return Err(ClockError::BadParameter { name, value, why: "must be non-negative and finite" });
            }
        }
        Ok(())
    }
}

/// What one sample did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Outcome {
    /// Full update (the reference was moving).
    Updated { nis: f64 },
    /// Bias-only update: the reference was still, the clock learnt nothing.
    Still { nis: f64 },
    /// No reference state at t_sensor − offset (occluded or not started): predicted only.
    NoReference,
    /// Outlier (NIS above the gate): predicted only.
    Gated { nis: f64 },
    /// The outlier that restarted b and J.
    Reset { nis: f64 },
}

/// How many samples went which way.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counts {
    pub updated: u64,
    pub still: u64,
    pub no_reference: u64,
    pub gated: u64,
    pub resets: u64,
}

/// The offset filter of one sensor.
#[derive(Debug, Clone)]
pub struct OffsetFilter {
    sensor: String,
    config: OffsetFilterConfig,
    x: Vector<NX>,
    p: Matrix<NX, NX>,
    last_t_sensor: Option<Nanos>,
    last_t_ref: Nanos,
    last_p_ref: Option<Vector<3>>,
    gated_run: u32,
    /// b has been started at the residuals of `anchor_run` samples that agree (false at start and
    /// after a reset); until then the run of agreeing residuals (z − p_ref, covariance).
    anchored: bool,
    anchor_run: Vec<(Vector<3>, Matrix<3, 3>)>,
    /// Running mean of the NIS (3 dof, capped), expected 3 when the model fits.
    nis_mean: f64,
    motion_s: f64,
    counts: Counts,
    /// ln N(ν; 0, S) of the last sample, `None` without a reference state.
    last_log_likelihood: Option<f64>,
}

impl OffsetFilter {
    pub fn new(sensor: impl Into<String>, config: OffsetFilterConfig) -> Result<Self, ClockError> {
        config.validate()?;
        let c = &config;
        let mut x = Vector::<NX>::zeros();
        x[TH] = c.prior_offset_ms;
        let mut p = Matrix::<NX, NX>::zeros();
        p[(TH, TH)] = c.prior_offset_sd_ms.powi(2);
        p[(DR, DR)] = (c.prior_drift_sd_ppm * 1e-3).powi(2);
        let anchored = c.anchor_run == 0;
        let mut f = Self { sensor: sensor.into(), config, x, p, last_t_sensor: None, last_t_ref: 0, last_p_ref: None, gated_run: 0, anchored, anchor_run: Vec::new(), nis_mean: 3.0, motion_s: 0.0, counts: Counts::default(), last_log_likelihood: None };
        f.reset_nuisance();
        Ok(f)
    }

    /// b and J back to their prior, uncorrelated with θ and d.
    fn reset_nuisance(&mut self) {
        let c = &self.config;
        for i in B..NX {
            self.x[i] = 0.0;
            for k in 0..NX {
                self.p[(i, k)] = 0.0;
                self.p[(k, i)] = 0.0;
            }
            self.p[(i, i)] = if i < J { c.prior_bias_sd_mm.powi(2) } else { c.prior_gradient_sd.powi(2) };
        }
    }

    /// x ← F x, P ← F P F' + Q over `dt` s with the tip displacement `dp` (mm), where F = I + E:
    /// θ += d·dt and b_i += Σ_j J_ij dp_j.
    fn predict(&mut self, dt: f64, dp: &Vector<3>) {
        let c = &self.config;
        // θ̇ = d + w_θ, ḋ = w_d (continuous white noise, integrated exactly over dt).
        let (qt, qd) = (c.offset_rw_ms.powi(2), (c.drift_rw_ppm * 1e-3).powi(2));
        let mut q = Matrix::<NX, NX>::zeros();
        q[(TH, TH)] = qt * dt + qd * dt.powi(3) / 3.0;
        q[(TH, DR)] = qd * dt * dt / 2.0;
        q[(DR, TH)] = q[(TH, DR)];
        q[(DR, DR)] = qd * dt;
        let path = dp.norm();
        // Innovation-adaptive walk (Mehra, IEEE TAC 17(5) 1972, covariance matching in spirit):
        // a mean NIS above its expectation 3 says the field moves faster than the walks allow.
        let scale = if c.adaptive_nis_s > 0.0 { (self.nis_mean / 3.0).powi(2).clamp(1.0, c.adaptive_max_scale) } else { 1.0 };
        for i in 0..3 {
            q[(B + i, B + i)] = c.bias_rw_mm.powi(2) * dt * scale;
        }
        for i in J..NX {
            q[(i, i)] = c.gradient_rw_per_sqrt_mm.powi(2) * path * scale;
        }
        // F is the identity but for 10 entries: F P F' as row operations on P, then on its
        // transpose (a 14×14 product each way would be ~30× the work; a bank runs 31 of these).
        apply_f_rows(&mut self.x, dt, dp);
        let mut fp = self.p;
        apply_f_rows(&mut fp, dt, dp);
        let mut fpf = fp.transpose();
        apply_f_rows(&mut fpf, dt, dp);
        self.p = fpf + q;
        symmetrize(&mut self.p);
    }

    /// One sample of this sensor: time stamp `t_sensor_ns` (its own clock), position `z` (mm, in
    /// the reference sensor's frame), covariance `r` (mm²). `reference(t)` gives the reference
    /// state at reference time t, or `None`. On error nothing changes.
    pub fn step(
        &mut self,
        t_sensor_ns: Nanos,
        z: &Vector<3>,
        r: &Matrix<3, 3>,
        reference: impl Fn(Nanos) -> Option<ReferenceState>,
    ) -> Result<Outcome, ClockError> {
        if let Some(last) = self.last_t_sensor {
            if t_sensor_ns <= last {
                return Err(ClockError::TimeNotIncreasing { sensor: self.sensor.clone(), t_ns: t_sensor_ns, last_ns: last });
            }
        }
        if z.iter().any(|v| !v.is_finite()) {
            return Err(ClockError::NonFinite { sensor: self.sensor.clone(), what: "measurement z" });
        }
        if !super::is_covariance(r) {
            return Err(ClockError::BadCovariance { sensor: self.sensor.clone() });
        }
        let dt = self.last_t_sensor.map_or(0.0, |last| seconds(t_sensor_ns - last));
        self.last_t_sensor = Some(t_sensor_ns);
        // Where the sample lies on the reference clock, by the predicted offset.
        let theta = self.x[TH] + self.x[DR] * dt;
        let t_ref = t_sensor_ns - (theta * 1e6).round() as Nanos;
        self.last_t_ref = t_ref;
        self.last_log_likelihood = None;
        let Some(rs) = reference(t_ref) else {
            self.predict(dt, &Vector::<3>::zeros());
            self.counts.no_reference += 1;
            return Ok(Outcome::NoReference);
        };
        // The tip moved by Δp since the last sample with a reference (across a gap too).
        let dp = self.last_p_ref.map_or(Vector::<3>::zeros(), |p0| rs.p - p0);
        self.last_p_ref = Some(rs.p);
        self.predict(dt, &dp);
        // The bias starts at the first residual it sees, not at 0: the distortion can be far
        // larger than its prior sd (tens of mm away from the field's sweet spot), and a b stuck
        // at 0 would gate every sample, reset, and gate again.
        // It starts where `anchor_run` residuals in a row agree: one outlier (an ultrasound clutter
        // detection 40–80 mm off) must not become the bias, after which every true sample gates.
        if !self.anchored {
            let c = r + rs.p_cov + rs.v * rs.v.transpose() * (self.p[(TH, TH)] * 1e-6);
            match self.anchor(z - rs.p, c) {
                Some(b0) => {
                    self.x.fixed_rows_mut::<3>(B).copy_from(&b0);
                    self.anchored = true;
                }
                None => {
                    self.counts.gated += 1;
                    return Ok(Outcome::Gated { nis: f64::NAN });
                }
            }
        }

        // Still: slower than `still_speed`, or a velocity not significantly non-zero (χ²₃ at 1 − 1e-6)
        // — the fitted velocity's noise alone must not pass for motion.
        let v_nis = rs.v_cov.cholesky().map_or(f64::INFINITY, |c| rs.v.dot(&c.solve(&rs.v)));
        let still = rs.v.norm() < self.config.still_speed_mm_s || v_nis < self.config.motion_nis;
        let mut h = Matrix::<3, NX>::zeros();
        for i in 0..3 {
            h[(i, TH)] = -rs.v[i] * 1e-3;
            h[(i, B + i)] = 1.0;
        }
        let b = self.x.fixed_rows::<3>(B).into_owned();
        let nu = z - rs.p - b;
        let sj = self.config.jitter_ms * 1e-3;
        // Second order in the offset error δ ~ N(0, σ²): the reference velocity error times δ,
        // and the curvature ½aδ² (variance ¾|a|²σ⁴), which keeps a far-off start from locking in.
        let var_s2 = self.p[(TH, TH)] * 1e-6;
        let r_tot = r + rs.p_cov + rs.v * rs.v.transpose() * (sj * sj) + rs.v_cov * var_s2 + rs.a * rs.a.transpose() * (0.75 * var_s2 * var_s2);
        let pht = self.p * h.transpose();
        let s = h * pht + r_tot;
        let Some(chol) = s.cholesky() else {
            self.counts.gated += 1;
            return Ok(Outcome::Gated { nis: f64::NAN });
        };
        let nis = nu.dot(&chol.solve(&nu));
        if self.config.adaptive_nis_s > 0.0 {
            // Capped so one wild sample cannot open the walks by itself.
            let a = (dt / self.config.adaptive_nis_s).min(1.0);
            self.nis_mean += a * (nis.min(10.0 * self.config.gate_nis) - self.nis_mean);
        }
        let ln_det = 2.0 * chol.l().diagonal().iter().map(|d| d.ln()).sum::<f64>();
        // NIS capped at the gate (a bounded-influence likelihood): an outlier burst (distortion
        // the model cannot follow) must not decide between offset hypotheses.
        self.last_log_likelihood = Some(-0.5 * (nis.min(self.config.gate_nis) + ln_det + 3.0 * (2.0 * std::f64::consts::PI).ln()));
        if nis > self.config.gate_nis {
            self.gated_run += 1;
            if self.gated_run >= self.config.reset_after_gated {
                self.reset_nuisance();
                self.anchored = self.config.anchor_run == 0;
                self.anchor_run.clear();
                self.gated_run = 0;
                self.counts.resets += 1;
                return Ok(Outcome::Reset { nis });
            }
            self.counts.gated += 1;
            return Ok(Outcome::Gated { nis });
        }
        self.gated_run = 0;
        // K = P H' S⁻¹; Schmidt: while still, θ and d are "considered", never updated.
        let mut k = chol.solve(&pht.transpose()).transpose();
        if still {
            k.row_mut(TH).fill(0.0);
            k.row_mut(DR).fill(0.0);
        }
        self.x += k * nu;
        // Joseph, (I − KH) P (I − KH)' + K R K', expanded: P − K (PH')' − (PH') K' + K S K'
        // (exact for any K, so also for the Schmidt gain; 14×3 products instead of 14×14).
        let kpht = k * pht.transpose();
        self.p = self.p - kpht - kpht.transpose() + k * s * k.transpose();
        symmetrize(&mut self.p);
        if still {
            self.counts.still += 1;
            Ok(Outcome::Still { nis })
        } else {
            self.motion_s += dt;
            self.counts.updated += 1;
            Ok(Outcome::Updated { nis })
        }
    }

    /// The residual `d` (covariance `c`) into the run of agreeing residuals; their mean once the
    /// run is `anchor_run` long. A residual that disagrees with the run's mean (χ²₃ at the gate)
    /// starts a new run: clutter rarely agrees with anything, a true bias with itself.
    fn anchor(&mut self, d: Vector<3>, c: Matrix<3, 3>) -> Option<Vector<3>> {
        let n = self.anchor_run.len() as f64;
        if n > 0.0 {
            let mean = self.anchor_run.iter().map(|(d, _)| d).sum::<Vector<3>>() / n;
            let c_mean = self.anchor_run.iter().map(|(_, c)| c).sum::<Matrix<3, 3>>() / (n * n);
            let e = d - mean;
            let agrees = (c + c_mean).cholesky().is_some_and(|l| e.dot(&l.solve(&e)) <= self.config.gate_nis);
            if !agrees {
                self.anchor_run.clear();
            }
        }
        self.anchor_run.push((d, c));
        if self.anchor_run.len() < self.config.anchor_run.max(1) {
            return None;
        }
        let b0 = self.anchor_run.iter().map(|(d, _)| d).sum::<Vector<3>>() / self.anchor_run.len() as f64;
        self.anchor_run.clear();
        Some(b0)
    }

    pub fn sensor(&self) -> &str {
        &self.sensor
    }

    /// Running mean NIS (3 dof, capped; 3 when the model fits; stays 3 with `adaptive_nis_s` 0).
    pub fn nis_mean(&self) -> f64 {
        self.nis_mean
    }

    /// ln N(ν; 0, S) of the last sample, NIS capped at `gate_nis` (also when gated); `None`
    /// without a reference state.
    pub fn last_log_likelihood(&self) -> Option<f64> {
        self.last_log_likelihood
    }

    /// The full state (θ ms, d ms/s, b mm, J) and its covariance, for mixing filters of a bank.
    pub(crate) fn state(&self) -> (&Vector<NX>, &Matrix<NX, NX>) {
        (&self.x, &self.p)
    }

    pub(crate) fn set_state(&mut self, x: Vector<NX>, p: Matrix<NX, NX>) {
        self.x = x;
        self.p = p;
    }

    pub fn config(&self) -> &OffsetFilterConfig {
        &self.config
    }

    /// Offset t_sensor − t_ref at the last sample, and its 1σ, in ms.
    pub fn offset_ms(&self) -> f64 {
        self.x[TH]
    }

    pub fn offset_sd_ms(&self) -> f64 {
        self.p[(TH, TH)].sqrt()
    }

    /// Drift (dimensionless, 1e-6 = 1 ppm) and its 1σ.
    pub fn drift(&self) -> f64 {
        self.x[DR] * 1e-3
    }

    pub fn drift_sd(&self) -> f64 {
        self.p[(DR, DR)].sqrt() * 1e-3
    }

    /// Covariance of (offset ms, drift ms/s).
    pub fn clock_covariance(&self) -> Matrix<2, 2> {
        self.p.fixed_view::<2, 2>(0, 0).into_owned()
    }

    /// The estimated bias of the sensor at the current tip position (mm).
    pub fn bias_mm(&self) -> Vector<3> {
        self.x.fixed_rows::<3>(B).into_owned()
    }

    /// Offset sd at most `converged_sd_ms`: possible only after motion.
    pub fn converged(&self) -> bool {
        self.offset_sd_ms() <= self.config.converged_sd_ms
    }

    /// Seconds of sensor time spent in full (moving) updates.
    pub fn motion_s(&self) -> f64 {
        self.motion_s
    }

    pub fn counts(&self) -> Counts {
        self.counts
    }

    /// The estimate as a `Clock` with its epoch at the last sample's reference time, so that
    /// `clock().to_reference(t_sensor)` maps this sensor's next samples.
    pub fn clock(&self) -> Clock {
        Clock { offset_ns: (self.x[TH] * 1e6).round() as Nanos, drift: self.drift(), epoch_ns: self.last_t_ref }
    }

    /// Whether any sample reached it (before that, `clock().epoch_ns` is no time at all).
    pub fn has_samples(&self) -> bool {
        self.last_t_sensor.is_some()
    }
}

/// m ← F m for F = I + E (θ row += dt · d row; b_i rows += Σ_j dp_j · J_ij rows). The rows
/// read (d, J) are not the rows written (θ, b), so in place is exact.
fn apply_f_rows<const C: usize>(m: &mut Matrix<NX, C>, dt: f64, dp: &Vector<3>) {
    for col in 0..C {
        m[(TH, col)] += dt * m[(DR, col)];
        for i in 0..3 {
            let j0 = J + 3 * i;
            m[(B + i, col)] += dp[0] * m[(j0, col)] + dp[1] * m[(j0 + 1, col)] + dp[2] * m[(j0 + 2, col)];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Back and forth along x, 40 mm in 1.5 s (minimum jerk), 0.5 s pauses: at one position the
    /// velocity is +v, −v or 0, so no affine field can mimic an offset (on a circle one can:
    /// there v is a rotation of p).
    fn back_and_forth(t: f64) -> (Vector<3>, Vector<3>) {
        let (k, u) = ((t / 2.0).floor(), (t % 2.0 / 1.5).min(1.0));
        let (s, ds) = (u * u * u * (10.0 - 15.0 * u + 6.0 * u * u), 30.0 * u * u * (1.0 - u) * (1.0 - u) / 1.5);
        let dir = if k as i64 % 2 == 0 { 1.0 } else { -1.0 };
        let x = if dir > 0.0 { 40.0 * s } else { 40.0 * (1.0 - s) };
        (Vector::<3>::new(x, 5.0, 0.0), Vector::<3>::new(dir * 40.0 * ds, 0.0, 0.0))
    }

    fn reference(t_ns: Nanos) -> Option<ReferenceState> {
        let (p, v) = back_and_forth(seconds(t_ns));
        Some(ReferenceState { p, v, a: Vector::<3>::zeros(), p_cov: Matrix::<3, 3>::identity() * 1e-6, v_cov: Matrix::<3, 3>::identity() * 1e-6 })
    }

    /// Noise-free, with a constant bias and an affine field: the offset comes out to 0.1 ms.
    #[test]
    fn exact_reference_gives_the_offset_despite_an_affine_field() {
        let mut f = OffsetFilter::new("em", OffsetFilterConfig { jitter_ms: 0.0, ..Default::default() }).unwrap();
        let r = Matrix::<3, 3>::identity() * 1e-4;
        let field = Matrix::<3, 3>::new(0.04, 0.0, 0.01, -0.03, 0.0, 0.0, 0.02, 0.0, 0.0);
        for k in 0..400 {
            let t_true = 1_000_000_000 + k * 25_000_000;
            let p = back_and_forth(seconds(t_true)).0;
            let z = p + Vector::<3>::new(1.0, -2.0, 0.5) + field * p;
            f.step(t_true + 50_000_000, &z, &r, reference).unwrap();
        }
        assert!((f.offset_ms() - 50.0).abs() < 0.1, "{} ± {}", f.offset_ms(), f.offset_sd_ms());
    }

    /// A wild first sample (an ultrasound clutter detection 60 mm off) is not taken as the bias:
    /// the bias starts where three samples agree, and the true samples after it are used, not
    /// gated as outliers of a bias anchored at the clutter.
    #[test]
    fn one_wild_first_sample_does_not_become_the_bias() {
        let mut f = OffsetFilter::new("us", OffsetFilterConfig { jitter_ms: 0.0, ..Default::default() }).unwrap();
        let r = Matrix::<3, 3>::identity() * 0.25;
        let bias = Vector::<3>::new(1.0, -0.5, 0.3);
        for k in 0..80 {
            let t = 1_000_000_000 + k * 40_000_000;
            let clutter = if k == 0 { Vector::<3>::new(60.0, 0.0, -20.0) } else { Vector::<3>::zeros() };
            f.step(t, &(back_and_forth(seconds(t)).0 + bias + clutter), &r, reference).unwrap();
        }
        let c = f.counts();
        assert_eq!(c.resets, 0, "{c:?}");
        assert!(c.gated <= 3, "only the wild sample and the run before the bias starts: {c:?}");
        assert!((f.bias_mm() - bias).norm() < 0.5, "bias {:?}", f.bias_mm());
        assert!(f.offset_ms().abs() < 3.0 * f.offset_sd_ms().max(1.0), "{} ± {}", f.offset_ms(), f.offset_sd_ms());
    }

    /// `anchor_run = 0`: the bias starts at its prior N(0, sd²) (a calibration error of known
    /// size), so wild samples, first or later, are gated against it and never become it.
    #[test]
    fn a_bias_with_a_calibration_prior_starts_at_zero_and_gates_clutter() {
        let cfg = OffsetFilterConfig { jitter_ms: 0.0, anchor_run: 0, prior_bias_sd_mm: 2.0, adaptive_nis_s: 0.0, ..Default::default() };
        let mut f = OffsetFilter::new("us", cfg).unwrap();
        let r = Matrix::<3, 3>::identity() * 0.25;
        let bias = Vector::<3>::new(1.0, -0.5, 0.3);
        for k in 0..80 {
            let t = 1_000_000_000 + k * 40_000_000;
            let clutter = if k % 10 == 0 { Vector::<3>::new(30.0, 0.0, -20.0) } else { Vector::<3>::zeros() };
            f.step(t, &(back_and_forth(seconds(t)).0 + bias + clutter), &r, reference).unwrap();
        }
        let c = f.counts();
        assert_eq!((c.gated, c.resets), (8, 0), "every clutter sample gated, nothing else: {c:?}");
        assert!((f.bias_mm() - bias).norm() < 0.5, "bias {:?}", f.bias_mm());
    }
}
