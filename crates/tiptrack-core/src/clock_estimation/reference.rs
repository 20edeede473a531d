//! The reference sensor's recent raw samples, and its tip position and velocity at any past
//! reference time by a local quadratic least-squares fit centred there (Savitzky–Golay style).
//!
//! Why raw samples and not the reference local track: a causal filter's velocity error is
//! correlated with its position error (and with the prediction to t), and the offset is read
//! off exactly that pair (H = −v, ν = z − p): with a CV track the correlation biased the offset
//! by 10–80 ms in the synthetic tests. A fit centred at t on white samples gives a slope whose
//! error is uncorrelated with the intercept's (exactly so for a symmetric window). It needs the
//! samples up to t + `half_window`, so the estimator waits that long before using a sample.
//!
//! Why the window follows the reference rate: the fit needs two samples on each side of t, so
//! a fixed ±50 ms window (right at 60 Hz) held no state at all at 20 Hz (a Polaris Vicra or a
//! PLUS recording at its default rate) — the clock then saw "0 s of motion" forever (issue 13).
//! The window and the gap are at least `SPACINGS` times the median sample spacing.
//!
//! Why the fit drops a sample its neighbours disagree with: a tracker's occasional wrong pose
//! (a marker swap, a reflection: ~0.2 % of Polaris frames in the simulated OR) is 10–20 mm off.
//! Fitted, it became a velocity of ±60–80 mm/s for every offset hypothesis at once, the gradient
//! J of every one of them learned it (|J| 0.6 → 1.1), and the EM clock locked 160 ms off
//! (or-realistic seed 305). A sample whose deleted residual (its distance from the fit of the
//! others, e / (1 − h), h its leverage) is beyond χ²₃ at 1 − 1e-6 is left out, and the fit redone.

use super::ClockError;
use crate::stats::chi2_quantile;
use crate::time::seconds;
use crate::{Matrix, Nanos, Vector};
use std::collections::VecDeque;

/// The half window and the gap are at least this many median reference spacings: two samples
/// on each side of t with one frame's jitter to spare; one dropped frame is not a gap.
const SPACINGS: f64 = 2.5;
/// The velocity is fitted over this many half windows: its σ falls as the window^1.5, and at
/// the tip of a tool (the optical orientation noise over a ~300 mm lever, ~1 mm) a ±50 ms fit
/// left |v| < ~60 mm/s indistinguishable from still: the clock saw 2 s of motion in 60.
/// The slope of a symmetric window is uncorrelated with the intercept of another.
const VELOCITY_WINDOWS: Nanos = 2;
/// Recent spacings the median is taken over.
const SPACING_MEMORY: usize = 15;
/// At most this many samples of one window are left out as outliers.
const MAX_OUTLIERS: usize = 2;

/// The reference tip at one instant: position, velocity (mm, mm/s) and their covariances.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceState {
    pub p: Vector<3>,
    pub v: Vector<3>,
    /// Acceleration (mm/s²), for the filter's second-order term.
    pub a: Vector<3>,
    pub p_cov: Matrix<3, 3>,
    pub v_cov: Matrix<3, 3>,
}

/// Settings of the reference history.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceConfig {
    /// Covariance of one reference sample (mm²).
    pub r: Matrix<3, 3>,
    /// The fit uses the samples within ± this of t.
    pub half_window_ns: Nanos,
    /// Samples this much older than the newest are dropped.
    pub history_ns: Nanos,
    /// A larger spacing of samples inside the window (or from t to the nearest) is a gap: no state.
    pub max_gap_ns: Nanos,
}

/// Recent samples of the reference sensor, on the reference clock.
#[derive(Debug, Clone)]
pub struct ReferenceHistory {
    config: ReferenceConfig,
    samples: VecDeque<(Nanos, Vector<3>)>,
    /// The last `SPACING_MEMORY` sample spacings, and the window and gap they give.
    spacings: VecDeque<Nanos>,
    half_window_ns: Nanos,
    max_gap_ns: Nanos,
    /// R⁻¹ and the deleted-residual gate (χ²₃ at 1 − 1e-6).
    r_inv: Matrix<3, 3>,
    outlier_nis: f64,
}

impl ReferenceHistory {
    pub fn new(config: ReferenceConfig) -> Result<Self, ClockError> {
        let c = &config;
        if c.half_window_ns <= 0 || c.history_ns < 2 * c.half_window_ns || c.max_gap_ns <= 0 {
            let value = c.half_window_ns.min(c.history_ns).min(c.max_gap_ns) as f64;
            return Err(ClockError::BadParameter { name: "half_window_ns / history_ns / max_gap_ns", value, why: "must be positive, history >= 2 half windows" });
        }
        if !super::is_covariance(&c.r) {
            return Err(ClockError::BadCovariance { sensor: "reference".into() });
        }
        let r_inv = c.r.try_inverse().ok_or_else(|| ClockError::BadCovariance { sensor: "reference".into() })?;
        Ok(Self {
            half_window_ns: c.half_window_ns,
            max_gap_ns: c.max_gap_ns,
            config,
            samples: VecDeque::new(),
            spacings: VecDeque::new(),
            r_inv,
            outlier_nis: chi2_quantile(1.0 - 1e-6, 3.0),
        })
    }

    /// The half window the fit uses now: the configured one, or more at a slow reference.
    pub fn half_window_ns(&self) -> Nanos {
        self.half_window_ns
    }

    /// The largest spacing that is not a gap now.
    pub fn max_gap_ns(&self) -> Nanos {
        self.max_gap_ns
    }

    /// Window and gap from the median recent spacing (history bounds both: the fit must fit in it).
    fn adapt(&mut self) {
        let mut s: Vec<Nanos> = self.spacings.iter().copied().collect();
        s.sort_unstable();
        let median = s[s.len() / 2] as f64;
        let c = &self.config;
        let wide = (SPACINGS * median).round() as Nanos;
        self.half_window_ns = c.half_window_ns.max(wide).min(c.history_ns / 2);
        self.max_gap_ns = c.max_gap_ns.max(wide).min(c.history_ns / 2);
    }

    pub fn config(&self) -> &ReferenceConfig {
        &self.config
    }

    /// The covariance of one reference sample from now on (e.g. the reference tracker's jitter as
    /// measured); a matrix that is not a covariance is refused and the old one kept.
    pub fn set_r(&mut self, r: Matrix<3, 3>) -> Result<(), ClockError> {
        let r_inv = super::is_covariance(&r).then(|| r.try_inverse()).flatten().ok_or_else(|| ClockError::BadCovariance { sensor: "reference".into() })?;
        self.config.r = r;
        self.r_inv = r_inv;
        Ok(())
    }

    /// A reference sample at reference time `t_ns`; times must increase.
    pub fn push(&mut self, t_ns: Nanos, z: &Vector<3>) -> Result<(), ClockError> {
        if let Some(&(last, _)) = self.samples.back() {
            if t_ns <= last {
                return Err(ClockError::TimeNotIncreasing { sensor: "reference".into(), t_ns, last_ns: last });
            }
        }
        if z.iter().any(|v| !v.is_finite()) {
            return Err(ClockError::NonFinite { sensor: "reference".into(), what: "position" });
        }
        if let Some(&(last, _)) = self.samples.back() {
            if self.spacings.len() == SPACING_MEMORY {
                self.spacings.pop_front();
            }
            self.spacings.push_back(t_ns - last);
            self.adapt();
        }
        self.samples.push_back((t_ns, *z));
        while self.samples.front().is_some_and(|&(t, _)| t < t_ns - self.config.history_ns) {
            self.samples.pop_front();
        }
        Ok(())
    }

    /// Time of the newest sample.
    pub fn last_time(&self) -> Option<Nanos> {
        self.samples.back().map(|s| s.0)
    }

    /// How far past t the samples must reach before `at(t)` has its whole velocity window.
    pub fn reach_ns(&self) -> Nanos {
        VELOCITY_WINDOWS * self.half_window_ns
    }

    /// Position at `t_ns` from p(t + τ) ≈ c₀ + c₁τ + c₂τ² fitted to the samples with |τ| ≤ half
    /// window; velocity and acceleration from the same fit over `VELOCITY_WINDOWS` half windows
    /// where the samples cover it (else from the short fit); `None` without two samples on each
    /// side or across a gap.
    pub fn at(&self, t_ns: Nanos) -> Option<ReferenceState> {
        let (c, ainv) = self.fit(t_ns, self.half_window_ns)?;
        let (cv, ainv_v) = self.fit(t_ns, self.reach_ns()).unwrap_or((c, ainv));
        Some(ReferenceState {
            p: c.row(0).transpose(),
            v: cv.row(1).transpose(),
            a: cv.row(2).transpose() * 2.0,
            p_cov: self.config.r * ainv[(0, 0)],
            v_cov: self.config.r * ainv_v[(1, 1)],
        })
    }

    /// The quadratic fit over |τ| ≤ `w`: coefficients (rows c₀', c₁', c₂') and (Σ φφ')⁻¹, without
    /// the samples the others disagree with (at most `MAX_OUTLIERS`, two left on each side).
    fn fit(&self, t_ns: Nanos, w: Nanos) -> Option<(Matrix<3, 3>, Matrix<3, 3>)> {
        let lo = self.samples.partition_point(|&(t, _)| t < t_ns - w);
        let hi = self.samples.partition_point(|&(t, _)| t <= t_ns + w);
        let window = self.samples.range(lo..hi);
        // Largest spacing inside the window (no allocation: every hypothesis of a bank asks).
        let mut prev: Option<Nanos> = None;
        for &(t, _) in window.clone() {
            if prev.is_some_and(|p| t - p > self.max_gap_ns) {
                return None;
            }
            prev = Some(t);
        }
        // Normal equations A c = Σ φ z' with φ = [1, τ, τ²] (τ in s), one A for the three axes.
        let phi = |t: Nanos| {
            let tau = seconds(t - t_ns);
            Vector::<3>::new(1.0, tau, tau * tau)
        };
        let mut out = [usize::MAX; MAX_OUTLIERS];
        for n_out in 0..=MAX_OUTLIERS {
            let kept = || window.clone().enumerate().filter(|(i, _)| !out.contains(i));
            let (before, after) = kept().fold((0, 0), |(b, a), (_, &(t, _))| if t <= t_ns { (b + 1, a) } else { (b, a + 1) });
            if before < 2 || after < 2 {
                return None;
            }
            let mut a = Matrix::<3, 3>::zeros();
            let mut bz = Matrix::<3, 3>::zeros();
            for (_, &(t, z)) in kept() {
                let f = phi(t);
                a += f * f.transpose();
                bz += f * z.transpose();
            }
            let ainv = a.try_inverse()?;
            let c = ainv * bz;
            if n_out == MAX_OUTLIERS {
                return Some((c, ainv));
            }
            // The sample farthest from the fit of the others: e'R⁻¹e / (1 − h).
            let worst = kept()
                .filter_map(|(i, &(t, z))| {
                    let f = phi(t);
                    let free = 1.0 - f.dot(&(ainv * f));
                    let e = z - c.transpose() * f;
                    (free > 1e-9).then(|| (i, e.dot(&(self.r_inv * e)) / free))
                })
                .max_by(|x, y| x.1.total_cmp(&y.1));
            match worst {
                Some((i, d)) if d > self.outlier_nis => out[n_out] = i,
                _ => return Some((c, ainv)),
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_new_sample_covariance_scales_the_fit_and_a_bad_one_is_refused() {
        let config = ReferenceConfig { r: Matrix::<3, 3>::identity() * 0.04, half_window_ns: 50_000_000, history_ns: 2_000_000_000, max_gap_ns: 50_000_000 };
        let mut h = ReferenceHistory::new(config).unwrap();
        for k in 0..60i64 {
            let s = k as f64 / 60.0;
            h.push(k * 16_666_667, &Vector::<3>::new(30.0 * s, 5.0 * s * s, -200.0)).unwrap();
        }
        let t = 30 * 16_666_667;
        let before = h.at(t).unwrap();
        // The jitter found online a quarter of the configured σ: the fit's covariances 1/16.
        h.set_r(Matrix::<3, 3>::identity() * 0.0025).unwrap();
        let after = h.at(t).unwrap();
        assert_eq!(after.p, before.p, "the estimate does not move");
        assert!((after.p_cov - before.p_cov / 16.0).abs().max() < 1e-12 && (after.v_cov - before.v_cov / 16.0).abs().max() < 1e-9);
        for bad in [Matrix::<3, 3>::zeros(), Matrix::<3, 3>::identity() * f64::NAN, Matrix::<3, 3>::identity() * -1.0] {
            assert!(matches!(h.set_r(bad), Err(ClockError::BadCovariance { .. })));
        }
        assert_eq!(h.config().r, Matrix::<3, 3>::identity() * 0.0025, "a refused matrix changes nothing");
    }
}
