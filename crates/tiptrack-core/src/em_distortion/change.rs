//! Change detection on bias innovations (fusion-math.md §4 "maneuver detection": the sum of the last
//! W NIS values is χ²(W·m) under consistency; Bar-Shalom, Li & Kirubarajan 2001 §11.2).
//!
//! ```text
//! ε_W = Σ_{i = k−W+1..k} ν_i' S_i⁻¹ ν_i ~ χ²(W m)  (consistent)     alarm ⇔ ε_W > χ²_{1−α}(W m)
//! ```
//!
//! α is the false-alarm probability of each decision (a decision is made once the window is full).
//! Robustness: each NIS enters ε_W clipped at `clip` (default the 99.9 % single-sample gate), so one
//! outlier cannot raise an alarm alone while a sustained shift (every sample at the clip) does within
//! a few samples; clipping only lowers the false-alarm rate below α. Feed the detector the NIS of
//! samples the NIS gate rejected too: persistent rejections are a change, not outliers.
//! On alarm the covariance-matching factor λ = ε_W / (W m), from the unclipped NIS, is returned:
//! the caller inflates the bias
//! covariance (and the map) by λ, or resets the bias when λ > `reset_ratio` (a distorter appeared:
//! the old bias is wrong, not just uncertain). The window is cleared after an alarm so that one change
//! is reported once, and the inflated state is judged on fresh innovations.

use std::collections::VecDeque;

use crate::stats::chi2_quantile;

/// Detector settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ChangeConfig {
    /// Window W (innovations).
    pub window: usize,
    /// False-alarm probability α per decision.
    pub false_alarm: f64,
    /// Innovation dimension m.
    pub dof: usize,
    /// λ above which the decision is `Reset` rather than `Inflate`.
    pub reset_ratio: f64,
    /// Each NIS is clipped at this value in the test statistic (`f64::INFINITY`: no clipping).
    pub clip: f64,
}

impl Default for ChangeConfig {
    fn default() -> Self {
        ChangeConfig { window: 10, false_alarm: 1e-3, dof: 3, reset_ratio: 4.0, clip: 16.27 }
    }
}

/// What the caller should do after one innovation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ChangeDecision {
    /// Window not full yet: no test made.
    Filling,
    /// Test made, no change.
    Consistent,
    /// Inconsistent: inflate the bias covariance by `factor` (λ).
    Inflate {
        /// λ = ε_W / (W m) > 1.
        factor: f64,
    },
    /// Strongly inconsistent (λ > reset_ratio): reset the bias to its prior; λ given for reporting.
    Reset {
        /// λ = ε_W / (W m).
        factor: f64,
    },
    /// Non-finite NIS: ignored (the gate should have rejected the sample).
    Ignored,
}

/// Windowed χ² change detector for one coil's bias innovations.
#[derive(Clone, Debug)]
pub struct ChangeDetector {
    cfg: ChangeConfig,
    threshold: f64,
    window: VecDeque<f64>,
    alarms: u64,
    decisions: u64,
}

impl ChangeDetector {
    /// A detector; threshold χ²_{1−α}(W m).
    pub fn new(cfg: ChangeConfig) -> Self {
        assert!(cfg.window >= 1 && cfg.dof >= 1, "window and dof must be ≥ 1");
        let threshold = chi2_quantile(1.0 - cfg.false_alarm, (cfg.window * cfg.dof) as f64);
        ChangeDetector { cfg, threshold, window: VecDeque::with_capacity(cfg.window), alarms: 0, decisions: 0 }
    }

    /// The threshold on ε_W.
    pub fn threshold(&self) -> f64 {
        self.threshold
    }

    /// (alarms, decisions) so far.
    pub fn stats(&self) -> (u64, u64) {
        (self.alarms, self.decisions)
    }

    /// Forget the window (after the caller reset or re-initialised the bias for another reason).
    pub fn clear(&mut self) {
        self.window.clear();
    }

    /// Push one NIS value ν'S⁻¹ν and decide. O(W).
    pub fn push(&mut self, nis: f64) -> ChangeDecision {
        if !nis.is_finite() || nis < 0.0 {
            return ChangeDecision::Ignored;
        }
        if self.window.len() == self.cfg.window {
            self.window.pop_front();
        }
        self.window.push_back(nis);
        if self.window.len() < self.cfg.window {
            return ChangeDecision::Filling;
        }
        self.decisions += 1;
        let eps: f64 = self.window.iter().map(|e| e.min(self.cfg.clip)).sum();
        if eps <= self.threshold {
            return ChangeDecision::Consistent;
        }
        self.alarms += 1;
        let raw: f64 = self.window.iter().sum();
        self.window.clear();
        let factor = raw / (self.cfg.window * self.cfg.dof) as f64;
        if factor > self.cfg.reset_ratio {
            ChangeDecision::Reset { factor }
        } else {
            ChangeDecision::Inflate { factor }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::em_distortion::bias_state::BiasState;
    use nalgebra::{Matrix3, Vector3};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    fn chi2_3(rng: &mut ChaCha8Rng) -> f64 {
        (0..3).map(|_| StandardNormal.sample(rng)).map(|x: f64| x * x).sum()
    }

    #[test]
    fn false_alarm_rate_on_consistent_data_matches_alpha() {
        // M independent windows, one decision each: alarms ~ Binomial(M, α); 99.9 % normal band.
        let cfg = ChangeConfig { window: 10, false_alarm: 0.01, ..ChangeConfig::default() };
        let m = 20_000u64;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut alarms = 0;
        for _ in 0..m {
            let mut d = ChangeDetector::new(cfg);
            for _ in 0..cfg.window - 1 {
                assert_eq!(d.push(chi2_3(&mut rng)), ChangeDecision::Filling);
            }
            if !matches!(d.push(chi2_3(&mut rng)), ChangeDecision::Consistent) {
                alarms += 1;
            }
        }
        let mean = m as f64 * cfg.false_alarm;
        eprintln!("change FAR: {alarms} alarms in {m} decisions (alpha = {})", cfg.false_alarm);
        let half = 3.29 * (mean * (1.0 - cfg.false_alarm)).sqrt();
        assert!((alarms as f64 - mean).abs() < half, "{alarms} alarms, expected {mean} ± {half}");
    }

    #[test]
    fn one_outlier_does_not_alarm_but_a_sustained_shift_resets() {
        let mut d = ChangeDetector::new(ChangeConfig::default());
        for _ in 0..9 {
            d.push(3.0);
        }
        assert_eq!(d.push(1e6), ChangeDecision::Consistent);
        let mut decision = ChangeDecision::Consistent;
        for k in 0..10 {
            decision = d.push(64.0);
            if decision != ChangeDecision::Consistent {
                assert!(k <= 3, "sustained shift took {} samples", k + 1);
                break;
            }
        }
        assert!(matches!(decision, ChangeDecision::Reset { .. }), "{decision:?}");
    }

    /// A 3 mm distorter step under a random-walk bias filter: detected within a window, by a reset.
    #[test]
    fn step_in_the_bias_is_detected_within_a_window() {
        let cfg = ChangeConfig::default();
        let (r_em, r_op) = (Matrix3::identity() * 0.16, Matrix3::identity() * 0.04);
        let mut worst = 0;
        let mut pre_alarms = 0;
        for seed in 0..50 {
            let mut rng = ChaCha8Rng::seed_from_u64(100 + seed);
            let mut st = BiasState::new(0, Vector3::zeros(), 2.0, 0.05);
            let mut d = ChangeDetector::new(cfg);
            let mut b = Vector3::new(1.0, -1.0, 0.5);
            let mut delay = None;
            for k in 1..=400i64 {
                if k == 300 {
                    b += Vector3::new(3.0, 0.0, 0.0);
                }
                st.predict(k * 16_666_667);
                let g = |rng: &mut ChaCha8Rng, s: f64| Vector3::<f64>::from_fn(|_, _| StandardNormal.sample(rng)) * s;
                let p_opt = Vector3::new(0.0, 0.0, -200.0) + g(&mut rng, 0.2);
                let z = Vector3::new(0.0, 0.0, -200.0) + b + g(&mut rng, 0.4);
                let u = st.update(&z, &r_em, &p_opt, &r_op, &Matrix3::zeros()).unwrap();
                match d.push(u.nis) {
                    ChangeDecision::Inflate { factor } | ChangeDecision::Reset { factor } if k >= 300 && delay.is_none() => {
                        assert!(factor > 1.0);
                        delay = Some(k - 300 + 1);
                    }
                    ChangeDecision::Inflate { .. } | ChangeDecision::Reset { .. } if k < 300 => pre_alarms += 1,
                    _ => {}
                }
            }
            let delay = delay.expect("step not detected");
            worst = worst.max(delay);
        }
        eprintln!("change step: worst delay {worst} samples over 50 runs, {pre_alarms} alarms before the step");
        assert!(worst <= cfg.window as i64, "worst detection delay {worst} samples");
        // 50 runs × ~290 decisions × α = 1e-3 ≈ 14.5 expected (overlapping windows); far fewer than
        // one per run.
        assert!(pre_alarms < 50, "{pre_alarms} false alarms before the step");
    }
}
