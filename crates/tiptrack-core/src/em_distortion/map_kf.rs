//! Spatio-temporal distortion map: a Kalman filter on the field values at a bounded set of inducing
//! points (Särkkä, Solin & Hartikainen, IEEE SPM 30(4) 2013, spatio-temporal GP as state space;
//! DTC/FITC projection, Quiñonero-Candela & Rasmussen, JMLR 6 2005).
//!
//! Same prior as [`super::map`]: per axis b = b_s + b_d, Cov = σ_p² κ(x, x') (f_s + (1 − f_s) e^{−|Δt|/τ}),
//! κ the unit spatial kernel (the mean of three squared exponentials, `MapConfig::scales`). State
//! at the inducing points C: f = [b_s(C); b_d(C)] (2M), prior blkdiag(σ_s² K, σ_d² K),
//! K = κ(C, C). Between times (ρ = e^{−Δt/τ}):
//!
//! ```text
//! μ_d ← ρ μ_d,   P_sd ← ρ P_sd,   P_dd ← ρ² P_dd + (1 − ρ²) σ_d² K
//! ```
//!
//! An observation y of b at x: w = K⁻¹ κ(C, x), y = [w' w'] f + e + ε, Var ε = σ_p² (1 − κ(x, C) w)
//! (the part of b(x) the inducing points do not carry), scalar KF update; the prediction at x* is
//! w*'(μ_s + μ_d) with variance [w*' w*'] P [w*; w*] + σ_p² (1 − κ(x*, C) w*). Unlike the anchor map,
//! the anchors' shared, spatially correlated uncertainty about the present field is carried in P,
//! so forgetting a dynamic field stays consistent. An observation farther than `merge_radius` from
//! every inducing point adds one (its prior given the others, exactly); when full, the point
//! farthest from the new one is marginalised out (its row and column dropped).
//!
//! Time update by scalars: the time update only scales μ_d and P_sd by ρ and P_dd − σ_d² K by ρ²,
//! so the state is stored as μ_d = γ m_d, P_sd = α S_sd, P_dd = σ_d² K + β S_dd and a time step
//! multiplies α, β, γ; the few operations on P as a whole (a point in or out, inflate, reset)
//! make it whole first.
//!
//! Cost: O(M²) per observation and per query (one solve with the cached Cholesky of K and one
//! 2M-vector product), O(M³) when the inducing set changes. One covariance P serves the three
//! axes (the observation variance used is the largest diagonal element: conservative on the others).

use std::cell::RefCell;
use std::collections::VecDeque;

use nalgebra::{Cholesky, DMatrix, DVector, Dyn, Matrix3, Vector3};

use super::map::{MapConfig, MapPrediction};
use crate::time::seconds;
use crate::Nanos;

/// Added to K's diagonal (numerical only: K of close points is near singular).
const JITTER: f64 = 1e-8;

/// Spatio-temporal map (see module docs). Configured by [`MapConfig`] (`capacity` = M,
/// `merge_radius` = inducing-point spacing, `refresh_ns` unused).
pub struct SpatioTemporalMap {
    cfg: MapConfig,
    kernel: Kernel,
    t: Option<Nanos>,
    c: Vec<Vector3<f64>>,
    axes: Vec<Vector3<f64>>,
    kchol: Option<Cholesky<f64, Dyn>>,
    /// K = κ(C, C) (cached; rebuilt when the inducing set changes).
    k: DMatrix<f64>,
    /// Stored lazily (module docs, "Time update by scalars"): μ_d = γ · mu[.][d],
    /// P_sd = α · p_sd, P_dd = σ_d² K + β · p_dd.
    mu: [DVector<f64>; 3],
    p: DMatrix<f64>,
    alpha: f64,
    beta: f64,
    gamma: f64,
    /// Bumped by every change of the state: a [`Prepared`] of another generation is recomputed.
    generation: u64,
    /// Bumped by every change of the inducing set (what w depends on).
    set_generation: u64,
    /// The latest places' (position, axis, set generation) → (w, q): a coil's place is queried
    /// when its sample arrives and again when the optical frame after it is learned from.
    recent: RefCell<VecDeque<(Vector3<f64>, Vector3<f64>, u64, DVector<f64>, f64, DVector<f64>)>>,
}

/// Places whose weights are kept (a few samples' worth: the optical frame after a sample arrives
/// within ~2 EM samples).
const RECENT: usize = 8;

/// What an observation at one place and time needs, computed once ([`SpatioTemporalMap::prepare`])
/// for the prediction a gate or a change detector weighs and for the update that may follow:
/// w, q and P h (h = [w; w]) at the map advanced to `t`. A prediction and an update at the same
/// place otherwise each solved with K's factor and formed the quadratic forms (half of the
/// `tiptrack` method's work).
pub struct Prepared {
    t: Nanos,
    pos: Vector3<f64>,
    axis: Vector3<f64>,
    generation: u64,
    /// `None`: no inducing point near `pos` (an update adds one) or an empty map.
    near: Option<(DVector<f64>, f64, DVector<f64>, f64)>,
}

impl SpatioTemporalMap {
    /// An empty map (the prior everywhere).
    pub fn new(cfg: MapConfig) -> Self {
        SpatioTemporalMap { kernel: Kernel::new(&cfg), cfg, t: None, c: Vec::new(), axes: Vec::new(), kchol: None, k: DMatrix::zeros(0, 0), mu: [DVector::zeros(0), DVector::zeros(0), DVector::zeros(0)], p: DMatrix::zeros(0, 0), alpha: 1.0, beta: 1.0, gamma: 1.0, generation: 0, set_generation: 0, recent: RefCell::new(VecDeque::with_capacity(RECENT)) }
    }

    /// Number of inducing points.
    pub fn len(&self) -> usize {
        self.c.len()
    }

    /// The prior σ_p per axis (mm): what the map says where it has learned nothing.
    pub fn prior_sigma(&self) -> f64 {
        self.cfg.prior_sigma
    }

    /// True if there are no inducing points.
    pub fn is_empty(&self) -> bool {
        self.c.is_empty()
    }

    fn kappa(&self, x: &Vector3<f64>, a: &Vector3<f64>, y: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
        let ka = if self.cfg.axis_length.is_finite() { (-(1.0 - a.dot(b)) / (self.cfg.axis_length * self.cfg.axis_length)).exp() } else { 1.0 };
        self.kernel.at((x - y).norm_squared()) * ka
    }

    fn split(&self) -> (f64, f64) {
        let s2 = self.cfg.prior_sigma.powi(2);
        let fs = self.cfg.static_fraction.clamp(0.0, 1.0);
        (fs * s2, (1.0 - fs) * s2)
    }

    #[cfg(test)]
    fn kmat(&self) -> DMatrix<f64> {
        let m = self.c.len();
        DMatrix::from_fn(m, m, |i, j| self.kappa(&self.c[i], &self.axes[i], &self.c[j], &self.axes[j]) + if i == j { JITTER } else { 0.0 })
    }

    /// Time update to `t` (module docs).
    fn advance(&mut self, t: Nanos) {
        let Some(t0) = self.t else {
            self.t = Some(t);
            return;
        };
        if t <= t0 || self.c.is_empty() {
            self.t = Some(t.max(t0));
            return;
        }
        self.generation += 1;
        let rho = (-seconds(t - t0) / self.cfg.tau_s).exp();
        // μ_d ← ρ μ_d, P_sd ← ρ P_sd, P_dd − σ_d²K ← ρ² (P_dd − σ_d²K): three scalars, not three
        // passes over P (they were a sixth of an observation's cost at 128 points).
        self.alpha *= rho;
        self.beta *= rho * rho;
        self.gamma *= rho;
        if self.beta < 1e-200 {
            self.materialize();
            self.delazify();
        }
        self.t = Some(t);
    }

    /// The stored state made the true one (α = β = γ = 1 and P_dd whole), for the operations that
    /// read or write P as a whole (a point in or out, inflate, reset); [`Self::delazify`] after.
    fn materialize(&mut self) {
        let (_, sd2) = self.split();
        make_whole(&mut self.p, &mut self.mu, &self.k, sd2, (self.alpha, self.beta, self.gamma));
        (self.alpha, self.beta, self.gamma) = (1.0, 1.0, 1.0);
    }

    /// The true state stored lazily again: p_dd = P_dd − σ_d² K.
    fn delazify(&mut self) {
        let m = self.c.len();
        let (_, sd2) = self.split();
        self.p.view_mut((m, m), (m, m)).zip_apply(&self.k, |p, k| *p -= sd2 * k);
    }

    /// The true covariance and means (tests).
    #[cfg(test)]
    fn whole(&self) -> (DMatrix<f64>, [DVector<f64>; 3]) {
        let (mut p, mut mu) = (self.p.clone(), self.mu.clone());
        make_whole(&mut p, &mut mu, &self.k, self.split().1, (self.alpha, self.beta, self.gamma));
        (p, mu)
    }

    /// w = K⁻¹ κ(C, x) and the projected fraction q = κ(x, C) w.
    fn weights(&self, x: &Vector3<f64>, a: &Vector3<f64>) -> (DVector<f64>, f64) {
        let (w, q, _) = self.weights_kx(x, a);
        (w, q)
    }

    /// `weights` and κ(C, x) (= K w).
    fn weights_kx(&self, x: &Vector3<f64>, a: &Vector3<f64>) -> (DVector<f64>, f64, DVector<f64>) {
        let mut recent = self.recent.borrow_mut();
        if let Some((.., w, q, kx)) = recent.iter().find(|(p, ax, g, ..)| p == x && ax == a && *g == self.set_generation) {
            return (w.clone(), *q, kx.clone());
        }
        let kx = DVector::from_fn(self.c.len(), |j, _| self.kappa(x, a, &self.c[j], &self.axes[j]));
        let w = self.kchol.as_ref().expect("inducing set non-empty").solve(&kx);
        let q = kx.dot(&w).clamp(0.0, 1.0);
        if recent.len() == RECENT {
            recent.pop_front();
        }
        recent.push_back((*x, *a, self.set_generation, w.clone(), q, kx.clone()));
        (w, q, kx)
    }

    fn add_point(&mut self, x: &Vector3<f64>, a: &Vector3<f64>) {
        self.generation += 1;
        self.set_generation += 1;
        self.materialize();
        if self.c.len() >= self.cfg.capacity {
            // Marginalise the point farthest from x.
            let (j, _) = self.c.iter().enumerate().map(|(j, c)| (j, (c - x).norm())).fold((0, -1.0), |b, v| if v.1 > b.1 { v } else { b });
            let m = self.c.len();
            let gone = [j, j + m];
            self.p = std::mem::replace(&mut self.p, DMatrix::zeros(0, 0)).remove_rows_at(&gone).remove_columns_at(&gone);
            for mu in &mut self.mu {
                *mu = std::mem::replace(mu, DVector::zeros(0)).remove_rows_at(&gone);
            }
            self.c.remove(j);
            self.axes.remove(j);
            // K and its Cholesky factor without point j: O(m²) (a rank-one update of the trailing
            // block), not the O(m³) refactorisation that cost ~1.3 ms per new point at capacity.
            self.k = std::mem::replace(&mut self.k, DMatrix::zeros(0, 0)).remove_row(j).remove_column(j);
            self.kchol = match self.kchol.take() {
                Some(ch) if !self.c.is_empty() => Some(ch.remove_column(j)),
                _ => None,
            };
        }
        let (ss2, sd2) = self.split();
        let m = self.c.len();
        // New value given the old ones under the prior: f_new = A f_C + ξ, A = κ(x, C) K⁻¹.
        let (a_row, q) = if m > 0 { self.weights(x, a) } else { (DVector::zeros(0), 0.0) };
        // Old index i (0..2m) → new index: s block 0..m, new s at m, d block m+1..2m+1, new d at 2m+1.
        let map_old = |i: usize| if i < m { i } else { i + 1 };
        // P·h for the rows of A acting on the s block (the new s) and on the d block (the new d).
        let p_hs = self.p.columns(0, m) * &a_row;
        let p_hd = self.p.columns(m, m) * &a_row;
        let (ns, nd) = (m, 2 * m + 1);
        let old = std::mem::replace(&mut self.p, DMatrix::zeros(0, 0));
        let mut p = old.insert_row(ns, 0.0).insert_column(ns, 0.0).insert_row(nd, 0.0).insert_column(nd, 0.0);
        for i in 0..2 * m {
            p[(map_old(i), ns)] = p_hs[i];
            p[(ns, map_old(i))] = p_hs[i];
            p[(map_old(i), nd)] = p_hd[i];
            p[(nd, map_old(i))] = p_hd[i];
        }
        p[(ns, ns)] = a_row.dot(&p_hs.rows(0, m)) + ss2 * (1.0 - q);
        p[(nd, nd)] = a_row.dot(&p_hd.rows(m, m)) + sd2 * (1.0 - q);
        p[(ns, nd)] = a_row.dot(&p_hd.rows(0, m));
        p[(nd, ns)] = p[(ns, nd)];
        for mu in &mut self.mu {
            let (s_new, d_new) = (a_row.dot(&mu.rows(0, m)), a_row.dot(&mu.rows(m, m)));
            *mu = std::mem::replace(mu, DVector::zeros(0)).insert_row(ns, s_new).insert_row(nd, d_new);
        }
        self.p = p;
        // K bordered by the new point's kernel column, and its factor by one more row (O(m²)).
        let col = DVector::from_fn(m + 1, |i, _| if i < m { self.kappa(x, a, &self.c[i], &self.axes[i]) } else { self.kappa(x, a, x, a) + JITTER });
        self.c.push(*x);
        self.axes.push(*a);
        let mut k = std::mem::replace(&mut self.k, DMatrix::zeros(0, 0)).insert_row(m, 0.0).insert_column(m, 0.0);
        k.set_row(m, &col.transpose());
        k.set_column(m, &col);
        self.k = k;
        let bordered = self.kchol.take().filter(|_| m > 0).map(|ch| ch.insert_column(m, col));
        // The new pivot is the part of κ(x, x) the others do not explain; rounding can leave it
        // ≤ 0 for a point that duplicates others: then refactor from K.
        self.kchol = match bordered {
            Some(ch) if ch.l_dirty()[(m, m)].is_finite() && ch.l_dirty()[(m, m)] > 0.0 => Some(ch),
            _ => Cholesky::new(self.k.clone()),
        };
        // Weights cached while the set was changing are not the new set's.
        self.set_generation += 1;
        self.delazify();
    }

    /// Add one bias observation `y` (covariance `cov`; its largest diagonal element is used) at
    /// `pos`, coil axis `axis`, time `t`. Non-finite input is ignored (returns false).
    pub fn observe(&mut self, t: Nanos, pos: &Vector3<f64>, axis: &Vector3<f64>, y: &Vector3<f64>, cov: &Matrix3<f64>) -> bool {
        let r = cov.diagonal().max();
        if !(pos.iter().chain(axis.iter()).chain(y.iter()).all(|v| v.is_finite()) && r > 0.0 && r.is_finite()) {
            return false;
        }
        self.advance(t);
        if !self.near(pos, axis) {
            self.add_point(pos, axis);
        }
        let (w, q, kx) = self.weights_kx(pos, axis);
        let ph = self.p_h(&w, &kx);
        let hph = Self::h_dot(&w, &ph);
        self.kalman_update(&w, q, &ph, hph, y, r);
        true
    }

    fn near(&self, pos: &Vector3<f64>, axis: &Vector3<f64>) -> bool {
        self.c.iter().zip(&self.axes).any(|(c, a)| (c - pos).norm() < self.cfg.merge_radius && self.kappa(pos, axis, c, a) > 0.5)
    }

    /// P h for h = [w; w] (kx = K w): [P_ss w + α p_sd w; α p_ds w + β p_dd w + σ_d² kx].
    fn p_h(&self, w: &DVector<f64>, kx: &DVector<f64>) -> DVector<f64> {
        let m = w.len();
        let (_, sd2) = self.split();
        let mut ph = DVector::zeros(2 * m);
        let (p, a, b) = (&self.p, self.alpha, self.beta);
        let mut top = ph.rows_mut(0, m);
        top.gemv(1.0, &p.view((0, 0), (m, m)), w, 0.0);
        top.gemv(a, &p.view((0, m), (m, m)), w, 1.0);
        let mut bottom = ph.rows_mut(m, m);
        bottom.gemv(a, &p.view((m, 0), (m, m)), w, 0.0);
        bottom.gemv(b, &p.view((m, m), (m, m)), w, 1.0);
        bottom.axpy(sd2, kx, 1.0);
        ph
    }

    /// h'v for h = [w; w] (v a true vector, not a stored mean).
    fn h_dot(w: &DVector<f64>, v: &DVector<f64>) -> f64 {
        let m = w.len();
        w.dot(&v.rows(0, m)) + w.dot(&v.rows(m, m))
    }

    /// h'μ of a stored mean at time t's ρ (ρ = 1: the map's own time).
    fn h_mu(&self, w: &DVector<f64>, mu: &DVector<f64>, rho: f64) -> f64 {
        let m = w.len();
        w.dot(&mu.rows(0, m)) + rho * self.gamma * w.dot(&mu.rows(m, m))
    }

    /// The scalar update of the three axes' means and the shared P by y (variance r) at a place of
    /// weights w, projected fraction q, with P h and h'P h.
    fn kalman_update(&mut self, w: &DVector<f64>, q: f64, ph: &DVector<f64>, hph: f64, y: &Vector3<f64>, r: f64) {
        self.generation += 1;
        let s = hph + r + self.cfg.prior_sigma.powi(2) * (1.0 - q);
        let k = ph / s;
        let m = w.len();
        let nu: [f64; 3] = std::array::from_fn(|ax| y[ax] - self.h_mu(w, &self.mu[ax], 1.0));
        let g = self.gamma;
        for (mu, nu) in self.mu.iter_mut().zip(nu) {
            mu.rows_mut(0, m).axpy(nu, &k.rows(0, m), 1.0);
            mu.rows_mut(m, m).axpy(nu / g, &k.rows(m, m), 1.0);
        }
        // P ← P − k (Ph)' (rank one, in place; P stays symmetric since k ∝ Ph), block by block
        // in the stored scales.
        let (ks, kd, hs, hd) = (k.rows(0, m), k.rows(m, m), ph.rows(0, m), ph.rows(m, m));
        let (a, b) = (self.alpha, self.beta);
        self.p.view_mut((0, 0), (m, m)).ger(-1.0, &ks, &hs, 1.0);
        self.p.view_mut((0, m), (m, m)).ger(-1.0 / a, &ks, &hd, 1.0);
        self.p.view_mut((m, 0), (m, m)).ger(-1.0 / a, &kd, &hs, 1.0);
        self.p.view_mut((m, m), (m, m)).ger(-1.0 / b, &kd, &hd, 1.0);
    }

    /// The map advanced to `t` (as an observation there would) and what a prediction and an
    /// update at `pos`, `axis` need: [`Self::predicted`], then [`Self::update`] if it is taken.
    /// Non-finite input gives a `Prepared` whose update is refused.
    pub fn prepare(&mut self, t: Nanos, pos: &Vector3<f64>, axis: &Vector3<f64>) -> Prepared {
        let finite = pos.iter().chain(axis.iter()).all(|v| v.is_finite());
        if finite {
            self.advance(t);
        }
        let near = (finite && !self.c.is_empty() && self.near(pos, axis)).then(|| {
            let (w, q, kx) = self.weights_kx(pos, axis);
            let ph = self.p_h(&w, &kx);
            let hph = Self::h_dot(&w, &ph);
            (w, q, ph, hph)
        });
        Prepared { t, pos: *pos, axis: *axis, generation: self.generation, near }
    }

    /// The prediction at the prepared place and time (what [`Self::predict`] gives there).
    pub fn predicted(&self, p: &Prepared) -> MapPrediction {
        match &p.near {
            Some((w, q, _, hph)) if p.generation == self.generation => {
                let sigma2 = self.cfg.prior_sigma.powi(2);
                let var = (hph + sigma2 * (1.0 - q)).clamp(1e-12 * sigma2, sigma2);
                let mean = |mu: &DVector<f64>| self.h_mu(w, mu, 1.0);
                MapPrediction { b: Vector3::new(mean(&self.mu[0]), mean(&self.mu[1]), mean(&self.mu[2])), cov: Matrix3::identity() * var, support: self.c.len() }
            }
            _ => self.predict(p.t, &p.pos, &p.axis),
        }
    }

    /// [`Self::observe`] at the prepared place and time, reusing what was prepared unless the map
    /// changed since.
    pub fn update(&mut self, p: Prepared, y: &Vector3<f64>, cov: &Matrix3<f64>) -> bool {
        match p.near {
            Some((w, q, ph, hph)) if p.generation == self.generation => {
                let r = cov.diagonal().max();
                if !(y.iter().all(|v| v.is_finite()) && r > 0.0 && r.is_finite()) {
                    return false;
                }
                self.kalman_update(&w, q, &ph, hph, y, r);
                true
            }
            _ => self.observe(p.t, &p.pos, &p.axis, y, cov),
        }
    }

    /// NIS of a new observation against the map at a prepared place and time,
    /// (y − μ)' (Σ_map + C)⁻¹ (y − μ) ~ χ²(3), with the prediction (for change detection on the map).
    pub fn nis_at(&self, at: &Prepared, y: &Vector3<f64>, cov: &Matrix3<f64>) -> Option<(f64, MapPrediction)> {
        let pred = self.predicted(at);
        super::mahalanobis3(&(y - pred.b), &(pred.cov + cov)).map(|e| (e, pred))
    }

    /// A change detector's "reset": the dynamic part has changed completely (a distorter appeared or
    /// moved): μ_d = 0, P_dd = σ_d² K, P_sd = 0; the static part is kept.
    pub fn reset_dynamic(&mut self) {
        self.generation += 1;
        self.materialize();
        let m = self.c.len();
        let (_, sd2) = self.split();
        for mu in &mut self.mu {
            for i in m..2 * m {
                mu[i] = 0.0;
            }
        }
        for i in 0..2 * m {
            for j in 0..2 * m {
                if i >= m || j >= m {
                    self.p[(i, j)] = if i >= m && j >= m { sd2 * self.k[(i - m, j - m)] } else { 0.0 };
                }
            }
        }
        self.delazify();
    }

    /// A change detector's "inflate": keep 1/factor of what was learned, μ ← μ/f and
    /// P ← P₀ − (P₀ − P)/f with P₀ = blkdiag(σ_s² K, σ_d² K) the prior (factor ≥ 1). A convex
    /// combination of the posterior and the prior, so P stays between them: repeated alarms walk
    /// the map back to the prior, never past it (P ← f·P did, and the mean's weights far from the
    /// inducing points then multiplied a state that was no longer the field's).
    pub fn inflate(&mut self, factor: f64) {
        self.generation += 1;
        self.materialize();
        let f = factor.max(1.0);
        let m = self.c.len();
        let (ss2, sd2) = self.split();
        for mu in &mut self.mu {
            *mu /= f;
        }
        self.p /= f;
        for i in 0..m {
            for j in 0..m {
                self.p[(i, j)] += (1.0 - 1.0 / f) * ss2 * self.k[(i, j)];
                self.p[(m + i, m + j)] += (1.0 - 1.0 / f) * sd2 * self.k[(i, j)];
            }
        }
        self.delazify();
    }

    /// Predicted bias and covariance at `pos`, `axis`, time `t` ≥ the last observation (the map is
    /// not modified: the time update is applied inside the quadratic form,
    /// h'P(t)h = w'P_ss w + 2ρ w'P_sd w + ρ² w'P_dd w + (1 − ρ²) σ_d² w'Kw).
    pub fn predict(&self, t: Nanos, pos: &Vector3<f64>, axis: &Vector3<f64>) -> MapPrediction {
        let sigma2 = self.cfg.prior_sigma.powi(2);
        if self.c.is_empty() {
            return MapPrediction { b: Vector3::zeros(), cov: Matrix3::identity() * sigma2, support: 0 };
        }
        let m = self.c.len();
        let rho = self.t.map_or(1.0, |t0| if t > t0 { (-seconds(t - t0) / self.cfg.tau_s).exp() } else { 1.0 });
        let (_, sd2) = self.split();
        let (w, q) = self.weights(pos, axis);
        let quad = |r0: usize, c0: usize| w.dot(&(self.p.view((r0, c0), (m, m)) * &w));
        // w'Kw = w'κ(C, x) = q, since K w = κ(C, x) (an m² product saved per query); in the
        // stored scales w'P_sd w = α w'p_sd w, w'P_dd w = σ_d² q + β w'p_dd w.
        let wkw = q;
        let dd = sd2 * wkw + self.beta * quad(m, m);
        let hph = quad(0, 0) + 2.0 * rho * self.alpha * quad(0, m) + rho * rho * dd + (1.0 - rho * rho) * sd2 * wkw;
        let var = (hph + sigma2 * (1.0 - q)).clamp(1e-12 * sigma2, sigma2);
        let mean = |mu: &DVector<f64>| self.h_mu(&w, mu, rho);
        MapPrediction { b: Vector3::new(mean(&self.mu[0]), mean(&self.mu[1]), mean(&self.mu[2])), cov: Matrix3::identity() * var, support: m }
    }
}

/// The stored state (module docs) made whole in place: μ_d ← γ μ_d, P_sd ← α P_sd,
/// P_dd ← σ_d² K + β P_dd; `k` is K (m × m).
fn make_whole(p: &mut DMatrix<f64>, mu: &mut [DVector<f64>; 3], k: &DMatrix<f64>, sd2: f64, (a, b, g): (f64, f64, f64)) {
    let m = k.nrows();
    for mu in mu.iter_mut() {
        mu.rows_mut(m, m).scale_mut(g);
    }
    p.view_mut((0, m), (m, m)).scale_mut(a);
    p.view_mut((m, 0), (m, m)).scale_mut(a);
    p.view_mut((m, m), (m, m)).zip_apply(k, |v, k| *v = b * *v + sd2 * k);
}

/// The spatial kernel, the mean of e^{−d²/(2ℓ²s²)} over the scales s. When every exponent is a
/// quarter-integer multiple of the smallest (scales [0.4, 1, 3]: 225/4, 9, 1), one exp gives
/// them all: e^{−cᵢd²} = (e^{−c₀d²/4})^{nᵢ} by repeated squaring (~1e-13 relative; the kernel's
/// three exps per inducing point were a sixth of the tiptrack method's work).
#[derive(Debug, Clone)]
struct Kernel {
    /// cᵢ = 1/(2ℓ²sᵢ²), 1/mm².
    c: [f64; 3],
    /// (c₀ = min cᵢ, nᵢ = 4cᵢ/c₀) when they are integers.
    quarters: Option<(f64, [i32; 3])>,
}


impl Kernel {
    fn new(cfg: &MapConfig) -> Self {
        let c = cfg.scales.map(|s| 1.0 / (2.0 * cfg.length * cfg.length * s * s));
        let c0 = c.iter().copied().fold(f64::INFINITY, f64::min);
        let n = c.map(|ci| 4.0 * ci / c0);
        let integral = c0 > 0.0 && c0.is_finite() && n.iter().all(|v| (v - v.round()).abs() < 1e-9 && *v <= 4096.0);
        Kernel { c, quarters: integral.then(|| (c0, n.map(|v| v.round() as i32))) }
    }

    fn at(&self, d2: f64) -> f64 {
        match self.quarters {
            Some((c0, n)) => {
                let q = (-0.25 * c0 * d2).exp();
                (q.powi(n[0]) + q.powi(n[1]) + q.powi(n[2])) / 3.0
            }
            None => self.c.iter().map(|ci| (-ci * d2).exp()).sum::<f64>() / 3.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_kernel_by_powers_is_the_kernel_by_exps() {
        for scales in [[0.4, 1.0, 3.0], [1.0, 1.0, 1.0], [0.5, 1.0, 2.0], [0.37, 1.0, 2.9]] {
            let cfg = MapConfig { scales, ..MapConfig::default() };
            let k = Kernel::new(&cfg);
            assert_eq!(k.quarters.is_some(), scales != [0.37, 1.0, 2.9], "{scales:?}");
            for d in [0.0, 1.0, 5.0, 16.0, 40.0, 77.0, 120.0, 300.0, 900.0, 5000.0] {
                let d2: f64 = d * d;
                let exact = scales.iter().map(|s| (-d2 / (2.0 * cfg.length * cfg.length * s * s)).exp()).sum::<f64>() / 3.0;
                let got = k.at(d2);
                assert!((got - exact).abs() <= 1e-13 * exact.max(1e-300) || (got - exact).abs() < 1e-300, "{scales:?} d {d}: {got:e} vs {exact:e}");
            }
        }
    }

    const Z: Vector3<f64> = Vector3::new(0.0, 0.0, 1.0);

    #[test]
    fn prior_far_away_and_learns_near_data() {
        let mut m = SpatioTemporalMap::new(MapConfig::default());
        assert_eq!(m.predict(0, &Vector3::zeros(), &Z).cov, Matrix3::identity() * 4.0);
        for k in 0..50 {
            m.observe(k * 10_000_000, &Vector3::new(k as f64 * 0.1, 0.0, 0.0), &Z, &Vector3::new(1.0, 2.0, 3.0), &(Matrix3::identity() * 0.01));
        }
        let near = m.predict(500_000_000, &Vector3::zeros(), &Z);
        assert!((near.b - Vector3::new(1.0, 2.0, 3.0)).norm() < 0.05 && near.cov[(0, 0)] < 0.01, "{near:?}");
        let far = m.predict(500_000_000, &Vector3::new(500.0, 0.0, 0.0), &Z);
        assert!(far.b.norm() < 1e-6 && (far.cov[(0, 0)] - 4.0).abs() < 1e-6, "{far:?}");
    }

    #[test]
    fn a_prepared_prediction_and_update_are_predict_and_observe() {
        // Two maps fed the same wandering coil, one by predict + observe, one by prepare +
        // predicted + update (an alarm's inflate between, every fifth a refused update): the same
        // predictions and the same state, to rounding.
        let cfg = MapConfig { capacity: 24, scales: [0.4, 1.0, 3.0], ..MapConfig::default() };
        let (mut a, mut b) = (SpatioTemporalMap::new(cfg), SpatioTemporalMap::new(cfg));
        for k in 0..400i64 {
            let s = k as f64 * 0.07;
            let (t, pos) = (k * 16_666_667, Vector3::new(90.0 * (0.5 * s).sin(), 60.0 * (0.23 * s).cos(), 20.0 * s.sin()));
            let (y, cov) = (Vector3::new(1.0 + 0.1 * s.cos(), -0.4, 0.2 * s.sin()), Matrix3::identity() * 0.05);
            let want = a.predict(t, &pos, &Z);
            let at = b.prepare(t, &pos, &Z);
            let got = b.predicted(&at);
            assert!((want.b - got.b).amax() < 1e-9 && (want.cov - got.cov).amax() < 1e-9, "{k}: {want:?} vs {got:?}");
            if k % 37 == 0 {
                a.inflate(2.0);
                b.inflate(2.0);
            }
            if k % 5 != 0 {
                assert!(a.observe(t, &pos, &Z, &y, &cov));
                assert!(b.update(at, &y, &cov));
            }
        }
        assert_eq!(a.len(), b.len());
        let ((pa, mua), (pb, mub)) = (a.whole(), b.whole());
        assert!((pa - pb).amax() < 1e-9 && (0..3).all(|i| (&mua[i] - &mub[i]).amax() < 1e-9));
        // A prepared update of non-finite data is refused, as observe refuses it.
        let at = b.prepare(400 * 16_666_667, &Vector3::zeros(), &Z);
        assert!(!b.update(at, &Vector3::new(f64::NAN, 0.0, 0.0), &Matrix3::identity()));
    }

    #[test]
    fn reset_dynamic_keeps_the_static_part() {
        let cfg = MapConfig { static_fraction: 0.5, tau_s: 1e6, ..MapConfig::default() };
        let mut m = SpatioTemporalMap::new(cfg);
        for k in 0..50 {
            m.observe(k * 10_000_000, &Vector3::zeros(), &Z, &Vector3::new(1.0, 0.0, 0.0), &(Matrix3::identity() * 0.01));
        }
        let before = m.predict(500_000_000, &Vector3::zeros(), &Z);
        m.reset_dynamic();
        let after = m.predict(500_000_000, &Vector3::zeros(), &Z);
        // Known sum, unknown split (equal priors): b_s | data ≈ N(0.5, 1); plus the fresh σ_d² = 2.
        assert!(before.cov[(0, 0)] < 0.01, "{before:?}");
        assert!((after.b.x - 0.5).abs() < 0.01 && (after.cov[(0, 0)] - 3.0).abs() < 0.01, "{after:?}");
    }

    #[test]
    fn repeated_change_alarms_walk_the_map_back_to_the_prior_and_never_past_it() {
        // A change detector may inflate many times in a row (a distorter moving through). Each
        // keeps 1/f of what was learned: the map tends to the prior — mean 0, variance σ_p² — at
        // the data and away from it. (P ← f·P left the mean where it was, grew the variance past
        // the prior, and far from the inducing points the mean's weights then multiplied that:
        // a confident 15–90 mm "bias" at a coil whose field was 1 mm off.)
        let cfg = MapConfig { prior_sigma: 1.0, ..MapConfig::default() };
        let mut m = SpatioTemporalMap::new(cfg);
        for k in 0..200 {
            let x = Vector3::new((k % 40) as f64 * 2.0, (k % 7) as f64 * 3.0, 0.0);
            m.observe(k * 10_000_000, &x, &Z, &Vector3::new(0.8, -0.5, 0.3), &(Matrix3::identity() * 0.01));
        }
        let t = 2_000_000_000;
        let learned = m.predict(t, &Vector3::new(40.0, 9.0, 0.0), &Z);
        assert!((learned.b.x - 0.8).abs() < 0.1 && learned.cov[(0, 0)] < 0.1, "{learned:?}");
        let mut last = learned.cov[(0, 0)];
        for _ in 0..60 {
            m.inflate(4.0);
            for x in [Vector3::new(40.0, 9.0, 0.0), Vector3::new(150.0, 40.0, 0.0)] {
                let p = m.predict(t, &x, &Z);
                assert!(p.b.norm() <= learned.b.norm() + 1e-9, "the mean grew: {p:?}");
            }
            let p = m.predict(t, &Vector3::new(40.0, 9.0, 0.0), &Z);
            assert!(p.cov[(0, 0)] >= last - 1e-12 && p.cov[(0, 0)] <= 1.0, "{p:?}");
            last = p.cov[(0, 0)];
        }
        let back = m.predict(t, &Vector3::new(40.0, 9.0, 0.0), &Z);
        assert!(back.b.norm() < 1e-6 && (back.cov[(0, 0)] - 1.0).abs() < 1e-6, "{back:?}");
        // The state itself is the prior again, blkdiag(σ_s² K, σ_d² K), not a variance clamped to it.
        let (n, (ss2, sd2)) = (m.len(), m.split());
        let prior = DMatrix::from_fn(2 * n, 2 * n, |i, j| match (i < n, j < n) {
            (true, true) => ss2 * m.k[(i, j)],
            (false, false) => sd2 * m.k[(i - n, j - n)],
            _ => 0.0,
        });
        assert!((m.whole().0 - prior).amax() < 1e-6);
    }

    #[test]
    fn bounded_and_forgets_the_dynamic_part() {
        let cfg = MapConfig { capacity: 6, tau_s: 1.0, static_fraction: 0.0, ..MapConfig::default() };
        let mut m = SpatioTemporalMap::new(cfg);
        for k in 0..300 {
            m.observe(k * 16_666_667, &Vector3::new((k % 100) as f64 * 3.0, 0.0, 0.0), &Z, &Vector3::new(2.0, 0.0, 0.0), &(Matrix3::identity() * 0.04));
        }
        assert!(m.len() <= 6);
        let later = m.predict(300 * 16_666_667 + 30_000_000_000, &Vector3::new(297.0, 0.0, 0.0), &Z);
        assert!(later.cov[(0, 0)] > 0.999 * 4.0 && later.b.norm() < 1e-3, "{later:?}");
    }

    #[test]
    fn the_factor_kept_point_by_point_is_the_factor_of_k() {
        // A wandering tip over a 32-point map: hundreds of points added and marginalised.
        let cfg = MapConfig { capacity: 32, merge_radius: 8.0, scales: [0.4, 1.0, 3.0], ..MapConfig::default() };
        let mut m = SpatioTemporalMap::new(cfg);
        let mut worst: f64 = 0.0;
        for k in 0..2000i64 {
            let s = k as f64 * 0.05;
            let pos = Vector3::new(120.0 * (0.7 * s).sin(), 90.0 * (0.31 * s).cos(), 40.0 * (1.3 * s).sin() + 0.02 * k as f64);
            // Queried before its observation (weights cached), then after (the set may have changed).
            let _ = m.predict(k * 16_666_667, &pos, &Z);
            m.observe(k * 16_666_667, &pos, &Z, &Vector3::new(1.0, -0.5, 0.2), &(Matrix3::identity() * 0.04));
            let (w, q) = m.weights(&pos, &Z);
            let kx = DVector::from_fn(m.len(), |j, _| m.kappa(&pos, &Z, &m.c[j], &m.axes[j]));
            let fresh = m.kmat().cholesky().unwrap().solve(&kx);
            assert!((&w - &fresh).amax() < 1e-6 * fresh.amax().max(1.0) && (q - kx.dot(&fresh).clamp(0.0, 1.0)).abs() < 1e-9, "{k}: cached weights of another set");
            if k % 50 == 49 {
                let k_now = m.kmat();
                assert_eq!(m.k, k_now, "K kept entry by entry");
                let l = m.kchol.as_ref().unwrap().l();
                worst = worst.max((&l * l.transpose() - &k_now).abs().max());
            }
        }
        assert_eq!(m.len(), 32);
        assert!(worst < 1e-12, "L L' − K up to {worst:e}");
    }
}
