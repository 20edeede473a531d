//! One sensor's clock as a Gaussian sum of offset filters (Alspach & Sorenson, IEEE TAC 17(4)
//! 1972): the wide offset prior is split into hypotheses θ_k spaced Δ apart, each an
//! `OffsetFilter` with sd Δ/2, weighted by the prior and then by the likelihood of every sample.
//!
//! ```text
//! prior:    w_k ∝ N(θ_k; θ₀, σ₀² − σ_c²),  θ_k = θ₀ + kΔ, |kΔ| ≤ range,  σ_c = Δ/2
//! sample:   ln w_k += ln N(ν_k; 0, S_k), NIS capped at the gate  (only while moving, and only if every k saw the reference)
//! estimate: x̄ = Σ w_k x_k,  P̄ = Σ w_k (P_k + (x_k − x̄)(x_k − x̄)')
//! collapse: to (x̄, P̄) once the spread of the θ_k is below a tenth of their own variance
//! ```
//!
//! Why: one EKF started 80 ms off reads the curvature of the track and the distortion into b and
//! J while θ is still wrong, and stays overconfident for ~10 s. Within ±σ_c = 10 ms of the truth
//! the same EKF is nearly linear; the hypotheses far off lose their weight within the first
//! moves. While the reference is still, the weights stay (the samples carry no timing), so the
//! mixture's σ cannot shrink without motion either.

use super::offset_filter::{Counts, OffsetFilter, OffsetFilterConfig, Outcome, NX};
use super::reference::ReferenceState;
use super::ClockError;
use crate::{Clock, Matrix, Nanos, Vector};

/// Hypotheses below this weight relative to the best are dropped (ln 1e-9).
const PRUNE_LN: f64 = -20.7;
/// Collapse once the between-hypothesis variance of θ is below this fraction of the within.
const COLLAPSE_RATIO: f64 = 0.1;

/// A Gaussian sum of offset filters; one filter once collapsed (or if the prior is narrow).
#[derive(Debug, Clone)]
pub struct OffsetBank {
    /// (ln weight, filter), weights normalised so that the largest is 1 (ln 0).
    components: Vec<(f64, OffsetFilter)>,
    config: OffsetFilterConfig,
    /// Seconds of motion it took the offset σ to first reach `converged_sd_ms`.
    converged_after_motion_s: Option<f64>,
    /// The mixture's moments of (θ, d), kept from the last change of the components: placing
    /// one sample reads them a dozen times (offset, σ, drift, clock, convergence).
    head: (Vector<2>, Matrix<2, 2>),
}

impl OffsetBank {
    pub fn new(sensor: impl Into<String>, config: OffsetFilterConfig) -> Result<Self, ClockError> {
        config.validate()?;
        let sensor = sensor.into();
        let c = &config;
        let spacing = c.bank_spacing_ms;
        let sd_c = 0.5 * spacing;
        if spacing == 0.0 || c.prior_offset_sd_ms <= spacing {
            return Ok(Self::with(vec![(0.0, OffsetFilter::new(sensor, config)?)], config));
        }
        // Weights from the prior less the hypotheses' own spread, so the sum has the prior's variance.
        let var_w = c.prior_offset_sd_ms.powi(2) - sd_c * sd_c;
        let n = (c.bank_range_sd * c.prior_offset_sd_ms / spacing).floor() as i64;
        let components = (-n..=n)
            .map(|k| {
                let theta = c.prior_offset_ms + k as f64 * spacing;
                let cfg = OffsetFilterConfig { prior_offset_ms: theta, prior_offset_sd_ms: sd_c, ..config };
                OffsetFilter::new(sensor.clone(), cfg).map(|f| (-0.5 * (k as f64 * spacing).powi(2) / var_w, f))
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self::with(components, config))
    }

    fn with(components: Vec<(f64, OffsetFilter)>, config: OffsetFilterConfig) -> Self {
        let mut b = Self { components, config, converged_after_motion_s: None, head: (Vector::<2>::zeros(), Matrix::<2, 2>::zeros()) };
        b.head = b.mixture_head();
        b
    }

    /// One sample through every hypothesis (see `OffsetFilter::step`); the outcome is the most
    /// likely hypothesis'. On error nothing changes.
    pub fn step(&mut self, t_sensor_ns: Nanos, z: &Vector<3>, r: &Matrix<3, 3>, reference: impl Fn(Nanos) -> Option<ReferenceState>) -> Result<Outcome, ClockError> {
        // Validated by the first filter; the others see the same input.
        let first = self.components[0].1.step(t_sensor_ns, z, r, &reference)?;
        let mut outcomes = vec![first];
        for (_, f) in &mut self.components[1..] {
            outcomes.push(f.step(t_sensor_ns, z, r, &reference).expect("same input as the first filter"));
        }
        let moving = outcomes.iter().all(|o| !matches!(o, Outcome::Still { .. } | Outcome::NoReference));
        let ll: Option<Vec<f64>> = self.components.iter().map(|(_, f)| f.last_log_likelihood()).collect();
        if let (true, Some(ll), true) = (moving, ll, self.components.len() > 1) {
            // Evidence at its dispersion: residuals φ× larger than stated (NIS̄/3, the mixture's
            // running mean: a field that outruns the model, noise beyond the datasheet's) weigh
            // 1/φ (quasi-likelihood), or 11 samples in 0.3 s of motion at the edge of the EM volume
            // picked a hypothesis 200 ms off and kept it (docs/rooms/r4-geometry seed 217).
            let w = self.weights();
            let phi = (self.components.iter().zip(&w).map(|((_, f), w)| w * f.nis_mean()).sum::<f64>() / 3.0).max(1.0);
            for ((w, _), l) in self.components.iter_mut().zip(ll) {
                *w += l / phi;
            }
        }
        let best = self.best_index();
        let outcome = outcomes[best];
        self.normalise_and_prune();
        self.collapse_if_unimodal();
        self.head = self.mixture_head();
        if self.converged_after_motion_s.is_none() && self.converged() {
            self.converged_after_motion_s = Some(self.motion_s());
        }
        Ok(outcome)
    }

    fn best_index(&self) -> usize {
        (0..self.components.len()).max_by(|&a, &b| self.components[a].0.total_cmp(&self.components[b].0)).expect("at least one")
    }

    fn normalise_and_prune(&mut self) {
        let max = self.components.iter().map(|c| c.0).fold(f64::NEG_INFINITY, f64::max);
        for c in &mut self.components {
            c.0 -= max;
        }
        self.components.retain(|c| c.0 >= PRUNE_LN);
    }

    fn weights(&self) -> Vec<f64> {
        let w: Vec<f64> = self.components.iter().map(|c| c.0.exp()).collect();
        let sum: f64 = w.iter().sum();
        w.into_iter().map(|w| w / sum).collect()
    }

    /// The moment-matched mean and covariance of the mixture.
    fn moments(&self) -> (Vector<NX>, Matrix<NX, NX>) {
        let w = self.weights();
        let mean = self.components.iter().zip(&w).fold(Vector::<NX>::zeros(), |m, ((_, f), w)| m + f.state().0 * *w);
        let cov = self.components.iter().zip(&w).fold(Matrix::<NX, NX>::zeros(), |c, ((_, f), w)| {
            let (x, p) = f.state();
            let d = x - mean;
            c + (p + d * d.transpose()) * *w
        });
        (mean, cov)
    }

    /// The mixture's moments of (θ, d) as of the last step.
    fn clock_moments(&self) -> (Vector<2>, Matrix<2, 2>) {
        self.head
    }

    /// The mixture's moments of (θ, d) only: what the clock readers need, without the 14×14
    /// covariance of every hypothesis.
    fn mixture_head(&self) -> (Vector<2>, Matrix<2, 2>) {
        let w = self.weights();
        let head = |f: &OffsetFilter| {
            let (x, p) = f.state();
            (Vector::<2>::new(x[0], x[1]), p.fixed_view::<2, 2>(0, 0).into_owned())
        };
        let mean = self.components.iter().zip(&w).fold(Vector::<2>::zeros(), |m, ((_, f), w)| m + head(f).0 * *w);
        let cov = self.components.iter().zip(&w).fold(Matrix::<2, 2>::zeros(), |c, ((_, f), w)| {
            let (x, p) = head(f);
            let d = x - mean;
            c + (p + d * d.transpose()) * *w
        });
        (mean, cov)
    }

    fn collapse_if_unimodal(&mut self) {
        if self.components.len() == 1 {
            return;
        }
        let w = self.weights();
        let (mean, _) = self.mixture_head();
        let between: f64 = self.components.iter().zip(&w).map(|((_, f), w)| w * (f.state().0[0] - mean[0]).powi(2)).sum();
        let within: f64 = self.components.iter().zip(&w).map(|((_, f), w)| w * f.state().1[(0, 0)]).sum();
        if between <= COLLAPSE_RATIO * within {
            let (x, p) = self.moments();
            let best = self.best_index();
            let mut f = self.components.swap_remove(best).1;
            f.set_state(x, p);
            self.components = vec![(0.0, f)];
        }
    }

    /// The most likely hypothesis (the filter itself once collapsed): its bookkeeping.
    fn best(&self) -> &OffsetFilter {
        &self.components[self.best_index()].1
    }

    /// Live hypotheses (1 once collapsed).
    pub fn hypotheses(&self) -> usize {
        self.components.len()
    }

    pub fn sensor(&self) -> &str {
        self.best().sensor()
    }

    pub fn config(&self) -> &OffsetFilterConfig {
        &self.config
    }

    /// Offset t_sensor − t_ref at the last sample and its 1σ (ms), of the whole mixture.
    pub fn offset_ms(&self) -> f64 {
        self.clock_moments().0[0]
    }

    pub fn offset_sd_ms(&self) -> f64 {
        self.clock_moments().1[(0, 0)].sqrt()
    }

    /// Drift (dimensionless) and its 1σ.
    pub fn drift(&self) -> f64 {
        self.clock_moments().0[1] * 1e-3
    }

    pub fn drift_sd(&self) -> f64 {
        self.clock_moments().1[(1, 1)].sqrt() * 1e-3
    }

    /// Covariance of (offset ms, drift ms/s).
    pub fn clock_covariance(&self) -> Matrix<2, 2> {
        self.clock_moments().1
    }

    /// Offset sd at most `converged_sd_ms` (the mixture's: one hypothesis left in practice).
    pub fn converged(&self) -> bool {
        self.offset_sd_ms() <= self.config.converged_sd_ms
    }

    /// The most likely hypothesis' spatial bias at the current tip position (mm).
    pub fn bias_mm(&self) -> Vector<3> {
        self.best().bias_mm()
    }

    pub fn motion_s(&self) -> f64 {
        self.best().motion_s()
    }

    /// Seconds of motion after which the offset σ first reached `converged_sd_ms` (`None`: not yet).
    pub fn converged_after_motion_s(&self) -> Option<f64> {
        self.converged_after_motion_s
    }

    pub fn counts(&self) -> Counts {
        self.best().counts()
    }

    /// The mixture's clock, epoch at the most likely hypothesis' last reference time.
    /// Whether any sample reached it.
    pub fn has_samples(&self) -> bool {
        self.best().has_samples()
    }

    pub fn clock(&self) -> Clock {
        let (x, _) = self.clock_moments();
        Clock { offset_ns: (x[0] * 1e6).round() as Nanos, drift: x[1] * 1e-3, epoch_ns: self.best().clock().epoch_ns }
    }

    /// The latest reference time any hypothesis puts `t_sensor_ns` at: when the reference
    /// covers it, every hypothesis can be evaluated.
    pub fn latest_reference_time(&self, t_sensor_ns: Nanos) -> Nanos {
        self.components.iter().map(|(_, f)| f.clock().to_reference(t_sensor_ns)).max().expect("at least one")
    }
}
