//! Interacting multiple model estimator (Bar-Shalom, Li & Kirubarajan 2001, §11.6.6), with mode
//! transition probabilities p(Δt) = expm(Λ Δt) for asynchronous sampling.
//!
//! Numerical traps: expm(ΛΔt) is computed by scaling-and-squaring, which can leave entries a few
//! ulps below 0 where the exact value is ~0 (a mode reachable only through another, a long Δt);
//! they are clamped to 0 and each row renormalised to sum 1 (`stochastic`). Mode probabilities
//! that come out non-finite (a NaN set from outside, an infinite measurement, a non-finite p(Δt))
//! are an error (`FilterError::NonFiniteModeProbabilities`) and change nothing.

use super::kf::{joseph_update, KalmanFilter};
use super::{Gaussian, Update};
use crate::error::FilterError;
use crate::models::MotionModel;
use crate::{Matrix, Nanos, Vector};
use nalgebra::DMatrix;

/// How mode-transition probabilities p_ij = P(mode i → mode j) over an interval are obtained.
#[derive(Debug, Clone, PartialEq)]
pub enum ModeTransition {
    /// Continuous-time generator Λ (rows sum to 0, off-diagonal ≥ 0, in 1/s): p(Δt) = expm(Λ Δt).
    Rates(DMatrix<f64>),
    /// The same p for every step, as in fixed-rate IMM (rows sum to 1).
    PerStep(DMatrix<f64>),
}

impl ModeTransition {
    /// Generator from mean sojourn times τ_i (s), leaving mode i for the others in equal shares.
    pub fn from_sojourn_times(tau_s: &[f64]) -> Result<Self, FilterError> {
        let r = tau_s.len();
        if r < 2 {
            return Err(FilterError::BadTransitionRates("an IMM needs at least two modes".into()));
        }
        let mut l = DMatrix::zeros(r, r);
        for (i, &tau) in tau_s.iter().enumerate() {
            if !(tau > 0.0 && tau.is_finite()) {
                return Err(FilterError::BadParameter { name: "sojourn time", value: tau, why: "must be positive and finite" });
            }
            for j in 0..r {
                l[(i, j)] = if i == j { -1.0 / tau } else { 1.0 / (tau * (r - 1) as f64) };
            }
        }
        Ok(ModeTransition::Rates(l))
    }

    fn validate(&self, r: usize) -> Result<(), FilterError> {
        let (m, row_sum) = match self {
            ModeTransition::Rates(m) => (m, 0.0),
            ModeTransition::PerStep(m) => (m, 1.0),
        };
        if m.nrows() != r || m.ncols() != r {
            return Err(FilterError::BadTransitionRates(format!("is {}×{}, the IMM has {r} modes", m.nrows(), m.ncols())));
        }
        for i in 0..r {
            let s: f64 = m.row(i).iter().sum();
            if !s.is_finite() || (s - row_sum).abs() > 1e-9 {
                return Err(FilterError::BadTransitionRates(format!("row {i} sums to {s}, must sum to {row_sum}")));
            }
            for j in 0..r {
                let v = m[(i, j)];
                let ok = if i == j { row_sum == 0.0 || (0.0..=1.0).contains(&v) } else { v >= 0.0 };
                if !ok {
                    return Err(FilterError::BadTransitionRates(format!("entry ({i},{j}) = {v} is out of range")));
                }
            }
        }
        Ok(())
    }

    /// p(Δt), a row-stochastic matrix (entries clamped to ≥ 0, rows renormalised to sum 1).
    /// Non-finite entries are passed on (and refused by `Imm::predict`).
    pub fn probabilities(&self, dt_ns: Nanos) -> DMatrix<f64> {
        match self {
            ModeTransition::PerStep(p) => p.clone(),
            ModeTransition::Rates(l) => {
                let a = l * crate::time::seconds(dt_ns);
                if a.iter().any(|v| !v.is_finite()) {
                    return a; // refused by `Imm::predict` (expm of it would not terminate usefully)
                }
                if a.nrows() == 2 {
                    return stochastic(two_state(a[(0, 1)], a[(1, 0)]));
                }
                stochastic(a.exp())
            }
        }
    }
}

/// expm of the two-state generator [[−α, α], [β, −β]] (α, β: rates × Δt) in closed form:
/// p = (1/(α+β)) [[β + α e, α(1 − e)], [β(1 − e), α + β e]], e = e^{−(α+β)}, 1 − e by expm1 (a
/// Padé expm per call was a tenth of the tiptrack method's work: every coil sample predicts the
/// bend's two modes several times).
fn two_state(alpha: f64, beta: f64) -> DMatrix<f64> {
    let s = alpha + beta;
    if s <= 0.0 {
        return DMatrix::identity(2, 2);
    }
    let one_minus_e = -(-s).exp_m1();
    let e = 1.0 - one_minus_e;
    DMatrix::from_row_slice(2, 2, &[(beta + alpha * e) / s, alpha * one_minus_e / s, beta * one_minus_e / s, (alpha + beta * e) / s])
}

/// Clamps entries to ≥ 0 and renormalises each row to sum 1 (a row whose sum is not positive
/// and finite is left as it is).
pub fn stochastic(mut p: DMatrix<f64>) -> DMatrix<f64> {
    for i in 0..p.nrows() {
        let mut row = p.row_mut(i);
        row.iter_mut().for_each(|v| *v = v.max(0.0));
        let s: f64 = row.iter().sum();
        if s > 0.0 && s.is_finite() {
            row /= s;
        }
    }
    p
}

fn check_mu(what: &'static str, mu: &[f64]) -> Result<(), FilterError> {
    let sum: f64 = mu.iter().sum();
    if mu.iter().all(|m| m.is_finite() && *m >= 0.0) && sum > 0.0 && sum.is_finite() {
        Ok(())
    } else {
        Err(FilterError::NonFiniteModeProbabilities { what, values: mu.to_vec() })
    }
}

/// What an IMM update did: one [`Update`] per mode, the posterior mode probabilities and the
/// log-likelihood of the measurement under the mixture.
#[derive(Debug, Clone, PartialEq)]
pub struct ImmUpdate<const N: usize, const M: usize> {
    pub modes: Vec<Update<N, M>>,
    pub mu: Vec<f64>,
    pub log_likelihood: f64,
}

/// IMM over linear mode-matched Kalman filters that share one state space.
pub struct Imm<const N: usize> {
    pub filters: Vec<KalmanFilter<N>>,
    pub models: Vec<Box<dyn MotionModel<N>>>,
    /// Mode probabilities μ_j (posterior after an update, predicted c̄_j after a predict).
    pub mu: Vec<f64>,
    pub transition: ModeTransition,
    cached: Option<(Nanos, DMatrix<f64>)>,
}

impl<const N: usize> Imm<N> {
    pub fn new(
        x: Vector<N>,
        p: Matrix<N, N>,
        models: Vec<Box<dyn MotionModel<N>>>,
        mu: Vec<f64>,
        transition: ModeTransition,
    ) -> Result<Self, FilterError> {
        let r = models.len();
        if r < 2 || mu.len() != r {
            return Err(FilterError::BadTransitionRates(format!("{} models and {} mode probabilities", r, mu.len())));
        }
        let sum: f64 = mu.iter().sum();
        if mu.iter().any(|m| !m.is_finite() || *m < 0.0) || (sum - 1.0).abs() > 1e-9 {
            return Err(FilterError::BadModeProbabilities { sum });
        }
        transition.validate(r)?;
        Ok(Self { filters: vec![KalmanFilter::new(x, p); r], models, mu, transition, cached: None })
    }

    fn transition_probabilities(&mut self, dt_ns: Nanos) -> DMatrix<f64> {
        if let Some((dt, p)) = &self.cached {
            if *dt == dt_ns {
                return p.clone();
            }
        }
        let p = self.transition.probabilities(dt_ns);
        self.cached = Some((dt_ns, p.clone()));
        p
    }

    /// Interaction (mixing) with p(Δt), then each mode-matched filter predicts with its model.
    /// Non-finite (or all-zero) mode probabilities, before or after mixing, are an error
    /// (`NonFiniteModeProbabilities`) and change nothing.
    pub fn predict(&mut self, dt_ns: Nanos) -> Result<(), FilterError> {
        check_mu("mode probabilities before prediction", &self.mu)?;
        let p = self.transition_probabilities(dt_ns);
        if p.iter().any(|v| !v.is_finite()) {
            return Err(FilterError::NonFiniteModeProbabilities { what: "transition matrix p(dt)", values: p.iter().copied().collect() });
        }
        let r = self.filters.len();
        let cbar: Vec<f64> = (0..r).map(|j| (0..r).map(|i| p[(i, j)] * self.mu[i]).sum()).collect();
        check_mu("predicted mode probabilities", &cbar)?;
        let mut mixed = Vec::with_capacity(r);
        for j in 0..r {
            if cbar[j] <= f64::MIN_POSITIVE {
                // Mode j has no predicted probability (it underflowed): nothing to mix into it,
                // and μ_{i|j} would be 0/0. Keep its own estimate.
                mixed.push(Gaussian { x: self.filters[j].x, p: self.filters[j].p });
                continue;
            }
            let w: Vec<f64> = (0..r).map(|i| p[(i, j)] * self.mu[i] / cbar[j]).collect();
            mixed.push(moment_match(self.filters.iter().map(|f| (&f.x, &f.p)), &w));
        }
        for ((f, g), m) in self.filters.iter_mut().zip(mixed).zip(&self.models) {
            f.x = g.x;
            f.p = g.p;
            f.predict_model(m.as_ref(), dt_ns);
        }
        self.mu = cbar;
        Ok(())
    }

    /// Each mode-matched filter updates; μ_j ∝ Λ_j c̄_j. On error nothing changes.
    pub fn update<const M: usize>(
        &mut self,
        z: &Vector<M>,
        h: &Matrix<M, N>,
        r: &Matrix<M, M>,
    ) -> Result<ImmUpdate<N, M>, FilterError> {
        check_mu("mode probabilities before the update", &self.mu)?;
        let mut results = Vec::with_capacity(self.filters.len());
        for f in &self.filters {
            results.push(joseph_update(&f.x, &f.p, &(z - h * f.x), h, r)?);
        }
        // μ_j ∝ c̄_j Λ_j, normalised in the log domain (ln c̄_j + ln Λ_j) so that a far-off
        // measurement or a mode with c̄_j ≈ 0 cannot underflow every weight to 0/0.
        let logw: Vec<f64> = results.iter().zip(&self.mu).map(|((_, _, u), c)| c.ln() + u.log_likelihood).collect();
        let lmax = logw.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if !lmax.is_finite() {
            return Err(FilterError::ModeLikelihoodsVanished);
        }
        let weights: Vec<f64> = logw.iter().map(|l| (l - lmax).exp()).collect();
        let total: f64 = weights.iter().sum();
        let mu: Vec<f64> = weights.iter().map(|w| w / total).collect();
        // A NaN log-likelihood (an infinite measurement) is skipped by `max` above but not here.
        check_mu("posterior mode probabilities", &mu)?;
        let mut modes = Vec::with_capacity(results.len());
        for (f, (x, p, u)) in self.filters.iter_mut().zip(results) {
            f.x = x;
            f.p = p;
            modes.push(u);
        }
        self.mu = mu.clone();
        Ok(ImmUpdate { modes, mu, log_likelihood: lmax + total.ln() })
    }

    /// Combined estimate x = Σ μ_j x_j, P = Σ μ_j [P_j + (x_j − x)(x_j − x)'].
    pub fn estimate(&self) -> Gaussian<N> {
        moment_match(self.filters.iter().map(|f| (&f.x, &f.p)), &self.mu)
    }
}

/// Moment-matched Gaussian of a weighted mixture.
fn moment_match<'a, const N: usize>(
    parts: impl Iterator<Item = (&'a Vector<N>, &'a Matrix<N, N>)> + Clone,
    w: &[f64],
) -> Gaussian<N> {
    let mut x = Vector::<N>::zeros();
    for ((xi, _), wi) in parts.clone().zip(w) {
        x += xi * *wi;
    }
    let mut p = Matrix::<N, N>::zeros();
    for ((xi, pi), wi) in parts.zip(w) {
        let d = xi - x;
        p += (pi + d * d.transpose()) * *wi;
    }
    Gaussian { x, p }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::{ConstantVelocity, Position};

    fn imm() -> Imm<6> {
        let models: Vec<Box<dyn MotionModel<6>>> = vec![Box::new(ConstantVelocity::new(1.0)), Box::new(ConstantVelocity::new(1e4))];
        Imm::new(
            Vector::<6>::zeros(),
            Matrix::<6, 6>::identity() * 10.0,
            models,
            vec![0.9, 0.1],
            ModeTransition::from_sojourn_times(&[2.0, 0.5]).unwrap(),
        )
        .unwrap()
    }

    #[test]
    fn transition_rates_give_stochastic_matrices_that_compose() {
        let t = ModeTransition::from_sojourn_times(&[2.0, 0.5, 1.0]).unwrap();
        let (a, b) = (t.probabilities(10_000_000), t.probabilities(30_000_000));
        for i in 0..3 {
            assert!((a.row(i).sum() - 1.0).abs() < 1e-12);
        }
        assert!((a.clone() * b - t.probabilities(40_000_000)).abs().max() < 1e-12);
        // Two modes leaving at rates a = 1/2, b = 2 per s: p00(t) = b/(a+b) + a/(a+b) e^{−(a+b)t}.
        let two = ModeTransition::from_sojourn_times(&[2.0, 0.5]).unwrap();
        assert!((two.probabilities(1_000_000_000)[(0, 0)] - (0.8 + 0.2 * (-2.5f64).exp())).abs() < 1e-12);
    }

    #[test]
    fn two_modes_in_closed_form_match_the_matrix_exponential() {
        for (a, b) in [(0.05, 0.2), (0.5, 2.0), (1e-6, 3.0), (40.0, 1e-3), (0.0, 0.7), (0.0, 0.0)] {
            let t = ModeTransition::Rates(DMatrix::from_row_slice(2, 2, &[-a, a, b, -b]));
            for dt_ns in [0, 1, 1_000, 16_666_667, 25_000_000, 1_000_000_000, 100_000_000_000] {
                let l = DMatrix::from_row_slice(2, 2, &[-a, a, b, -b]) * crate::time::seconds(dt_ns);
                let err = (t.probabilities(dt_ns) - stochastic(l.exp())).abs().max();
                assert!(err < 1e-14, "rates {a}, {b}, dt {dt_ns} ns: {err:e}");
            }
        }
    }

    #[test]
    fn a_jump_moves_probability_to_the_maneuvering_mode() {
        let mut f = imm();
        let (h, r) = (Position::matrix::<6>(), Matrix::<3, 3>::identity() * 0.25);
        for _ in 0..30 {
            f.predict(16_666_667).unwrap();
            f.update(&Vector::<3>::zeros(), &h, &r).unwrap();
        }
        assert!(f.mu[0] > 0.8, "{:?}", f.mu);
        f.predict(16_666_667).unwrap();
        let up = f.update(&Vector::<3>::new(8.0, 0.0, 0.0), &h, &r).unwrap();
        assert!(up.mu[1] > 0.9, "{:?}", up.mu);
        assert!((up.mu.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn a_mode_with_zero_probability_stays_finite() {
        let mut f = imm();
        let (h, r) = (Position::matrix::<6>(), Matrix::<3, 3>::identity() * 0.25);
        f.mu = vec![1.0, 0.0];
        for _ in 0..5 {
            f.predict(0).unwrap();
            f.update(&Vector::<3>::new(1.0, 0.0, 0.0), &h, &r).unwrap();
        }
        assert!(f.estimate().p.iter().all(|v| v.is_finite()));
        assert!(f.mu.iter().all(|m| m.is_finite()));
    }

    #[test]
    fn transition_matrices_are_stochastic_for_a_stiff_generator() {
        // A chain 0 → 1 → 2 → 0 with rates from 1e-3 to 1e4 per s: p_02 is ~0 for short Δt.
        let l = DMatrix::from_row_slice(3, 3, &[-1e4, 1e4, 0.0, 0.0, -1e-3, 1e-3, 5.0, 0.0, -5.0]);
        let t = ModeTransition::Rates(l);
        for dt_ns in [1, 1_000, 1_000_000, 16_666_667, 1_000_000_000, 1_000_000_000_000] {
            let p = t.probabilities(dt_ns);
            for i in 0..3 {
                assert!(p.row(i).iter().all(|v| *v >= 0.0), "dt {dt_ns}: {p}");
                assert!((p.row(i).sum() - 1.0).abs() < 1e-14, "dt {dt_ns}: {p}");
            }
        }
        // The clamp itself: a −1e-17 entry becomes 0 and the row sums to 1.
        let m = stochastic(DMatrix::from_row_slice(2, 2, &[1.0 + 1e-17, -1e-17, 0.3, 0.7]));
        assert_eq!(m[(0, 1)], 0.0);
        assert_eq!(m.row(0).sum(), 1.0);
    }

    #[test]
    fn non_finite_mode_probabilities_are_an_error_and_change_nothing() {
        let (h, r) = (Position::matrix::<6>(), Matrix::<3, 3>::identity() * 0.25);
        let mut f = imm();
        f.predict(16_666_667).unwrap();
        f.update(&Vector::<3>::zeros(), &h, &r).unwrap();
        let before = (f.estimate(), f.mu.clone());
        let before_filters = f.filters.clone();
        // An infinite measurement: NaN likelihoods.
        let e = f.update(&Vector::<3>::new(f64::INFINITY, 0.0, 0.0), &h, &r).unwrap_err();
        assert!(matches!(e, FilterError::NonFiniteModeProbabilities { .. } | FilterError::ModeLikelihoodsVanished), "{e}");
        assert_eq!((f.estimate(), f.mu.clone()), before);
        // A NaN mode probability set from outside is refused by predict and update.
        f.mu = vec![f64::NAN, 0.5];
        assert!(matches!(f.predict(16_666_667), Err(FilterError::NonFiniteModeProbabilities { .. })));
        assert!(matches!(f.update(&Vector::<3>::zeros(), &h, &r), Err(FilterError::NonFiniteModeProbabilities { .. })));
        assert_eq!(f.filters[0].x, before_filters[0].x);
        // A non-finite p(Δt) (set from outside, past the constructor's checks).
        for t in [
            ModeTransition::PerStep(DMatrix::from_row_slice(2, 2, &[f64::NAN, 1.0, 0.0, 1.0])),
            ModeTransition::Rates(DMatrix::from_row_slice(2, 2, &[-f64::INFINITY, f64::INFINITY, 1.0, -1.0])),
        ] {
            let mut g = imm();
            g.transition = t;
            let x0 = g.estimate();
            assert!(matches!(g.predict(16_666_667), Err(FilterError::NonFiniteModeProbabilities { what: "transition matrix p(dt)", .. })));
            assert_eq!(g.estimate(), x0);
        }
    }

    #[test]
    fn bad_configuration_is_refused() {
        let models: Vec<Box<dyn MotionModel<6>>> = vec![Box::new(ConstantVelocity::new(1.0)), Box::new(ConstantVelocity::new(1e4))];
        let bad = ModeTransition::PerStep(DMatrix::from_row_slice(2, 2, &[0.9, 0.2, 0.1, 0.9]));
        assert!(matches!(
            Imm::new(Vector::<6>::zeros(), Matrix::<6, 6>::identity(), models, vec![0.5, 0.5], bad),
            Err(FilterError::BadTransitionRates(_))
        ));
    }
}
