//! Spatial distortion map: GP regression (fusion-math.md §6, Rasmussen & Williams 2006 Eq. 2.25–2.26)
//! over a bounded set of forgetting support points ("anchors") learned from where EM0/EM1 met the optical.
//!
//! Prior, per axis independently: b(x, a) ~ GP(0, σ_p² k), k = exp(−|x − x'|²/2ℓ²) · exp(−(1 − a·a')/ℓ_a²)
//! (x coil position, a coil axis; ℓ_a = ∞ ignores the axis). Data: per-frame bias observations
//! y = b(x, a) + e, e ~ N(0, C) (the patent's per-frame WLS with its corrected covariance, or a raw
//! EM − optical residual; not a filtered bias, whose successive values are correlated).
//!
//! Forgetting: the field is a static part plus a part that varies in time as an Ornstein–Uhlenbeck
//! process of correlation time τ (a metal object that moves), with the same spatial kernel:
//! b = b_s + b_d, Cov = k(x, a) (σ_s² + σ_d² e^{−|Δt|/τ}), σ_s² + σ_d² = σ_p², σ_s² = f_s σ_p²
//! (`static_fraction`). Old data lose their *correlation* with the present dynamic part, not only
//! weight, so a moved distorter is unlearned while the static OR distortion is kept. Bounded memory:
//! at most `capacity` anchors. Each anchor j keeps, per axis, the posterior of [b_s; b_d] at its
//! centroid from its own observations only (prior diag(σ_s², σ_d²)), by a 2-state KF in time:
//!
//! ```text
//! ρ = e^{−Δt/τ}:   m_d ← ρ m_d,   P ← diag(1, ρ) P diag(1, ρ) + diag(0, σ_d² (1 − ρ²))   (OU prediction)
//! observation y = b_s + b_d + e (variance r):   H = [1 1], standard KF update
//! marginal of b now: m = m_s + m_d,   v = H P H'
//! pseudo-observation:   D_j = v σ_p²/(σ_p² − v) + σ_p² s_j²/ℓ² + 2σ_p²(1 − k_a),   ȳ_j = m σ_p²/(σ_p² − v)
//! ```
//!
//! (D, ȳ: the likelihood that, with the prior N(0, σ_p²), gives N(m, v)); exact for one anchor under
//! the separable kernel. An observation within `merge_radius`
//! of an anchor's centroid c̄ (and with a close axis) is merged into it; s_j² is the
//! (exponentially weighted) spread of its positions about c̄, and σ_p² s_j²/ℓ² the variance of
//! b(x_i) − b(c̄) to first order, counted as if fully shared (conservative, never averaged away).
//! When full, the anchor with the least information (largest v) is replaced; anchors forgotten to
//! nothing are dropped. The GP over the anchors (Eq. 2.25–2.26):
//!
//! ```text
//! μ(x*) = k*' (K + D)⁻¹ ȳ,    σ²(x*) = σ_p² − k*' (K + D)⁻¹ k*
//! ```
//!
//! so far from data (k* → 0) the prediction is the prior N(0, σ_p² I): honest uncertainty.
//!
//! Cost: an observation is O(capacity) (nearest anchor, sums). The GP factorisation (one Cholesky per
//! axis, O(capacity³/3)) is rebuilt by a query only when it is older than `refresh_ns` of sensor time
//! (or at once after [`DistortionMap::inflate`] /
//! [`DistortionMap::forget_near`]); a query is O(capacity²) (one triangular solve per axis). Between
//! rebuilds a query uses the map as it was at the last rebuild: it ignores at most `refresh_ns` of the
//! newest data (never overconfident for that) and under-forgets by at most exp(refresh_ns/τ) − 1
//! (0.3 % for 100 ms and τ = 30 s).

use nalgebra::{Cholesky, DMatrix, DVector, Dyn, Matrix3, Vector3};

use crate::time::seconds;
use crate::Nanos;

/// Map settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MapConfig {
    /// Maximum number of anchors (memory and cost bound).
    pub capacity: usize,
    /// Prior σ_p of the distortion per axis (mm): the datasheet-level distortion RMS.
    pub prior_sigma: f64,
    /// Length scale ℓ of the field (mm).
    pub length: f64,
    /// Axis length scale ℓ_a (dimensionless); `f64::INFINITY` ignores the coil axis.
    pub axis_length: f64,
    /// Correlation time τ (s) of the dynamic part of the field.
    pub tau_s: f64,
    /// σ_s²/σ_p²: the fraction of the prior variance that is static (never forgotten).
    pub static_fraction: f64,
    /// Observations nearer than this to an anchor's centroid are merged into it (mm).
    pub merge_radius: f64,
    /// A query rebuilds the factorisation if it is older than this (sensor time, ns) and stale.
    pub refresh_ns: Nanos,
    /// [`super::map_kf::SpatioTemporalMap`] only: the spatial kernel is the mean of three squared
    /// exponentials of lengths `length` × these (`[1, 1, 1]`: the one of length `length`). A
    /// sum of kernels is a kernel (Rasmussen & Williams 2006 §4.2.4); it spares choosing one
    /// roughness for a field whose roughness is not known ahead. This anchor map uses `length`.
    pub scales: [f64; 3],
}

impl Default for MapConfig {
    fn default() -> Self {
        MapConfig {
            capacity: 32,
            prior_sigma: 2.0,
            length: 40.0,
            axis_length: f64::INFINITY,
            tau_s: 30.0,
            static_fraction: 0.5,
            merge_radius: 8.0,
            refresh_ns: 100_000_000,
            scales: [1.0; 3],
        }
    }
}

/// Predicted bias at a query point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MapPrediction {
    /// Posterior mean of the bias (mm).
    pub b: Vector3<f64>,
    /// Posterior covariance (diagonal: independent axes), ≤ σ_p² I.
    pub cov: Matrix3<f64>,
    /// Number of anchors in the map.
    pub support: usize,
}

#[derive(Clone, Copy, Debug)]
struct Anchor {
    axis: Vector3<f64>,
    t: Nanos,
    /// Σ w (scalar weight for the centroid), Σ w x, Σ w |x|².
    w: f64,
    wx: Vector3<f64>,
    wxx: f64,
    /// Per-axis posterior of [b_s; b_d] at the centroid from this anchor's data.
    tm: [Temporal; 3],
    /// Σ w · (axis jitter variance) (for the weighted mean jitter).
    w_jit: f64,
}

impl Anchor {
    fn decay(&mut self, t: Nanos, tau: f64, sd2: f64) {
        if t > self.t {
            let rho = (-seconds(t - self.t) / tau).exp();
            self.w *= rho;
            self.wx *= rho;
            self.wxx *= rho;
            self.w_jit *= rho;
            for tm in &mut self.tm {
                tm.decay(rho, sd2);
            }
            self.t = t;
        }
    }
    /// Per-axis pseudo-observation (ȳ, D without the jitter terms).
    fn pseudo(&self, ax: usize, sigma2: f64) -> (f64, f64) {
        let (m, v) = self.tm[ax].marginal();
        let gap = sigma2 - v;
        (m * sigma2 / gap, v * sigma2 / gap)
    }
    fn centroid(&self) -> Vector3<f64> {
        self.wx / self.w
    }
    fn spread2(&self) -> f64 {
        (self.wxx / self.w - self.centroid().norm_squared()).max(0.0)
    }
    fn v_sum(&self) -> f64 {
        self.tm.iter().map(|t| t.marginal().1).sum()
    }
    fn v_max(&self) -> f64 {
        self.tm.iter().map(|t| t.marginal().1).fold(0.0, f64::max)
    }
}

/// Posterior of [b_s; b_d] for one axis of one anchor: means and the 2×2 covariance [[a, c], [c, e]].
#[derive(Clone, Copy, Debug)]
struct Temporal {
    ms: f64,
    md: f64,
    a: f64,
    c: f64,
    e: f64,
}

impl Temporal {
    fn prior(ss2: f64, sd2: f64) -> Self {
        Temporal { ms: 0.0, md: 0.0, a: ss2, c: 0.0, e: sd2 }
    }
    fn decay(&mut self, rho: f64, sd2: f64) {
        self.md *= rho;
        self.c *= rho;
        self.e = rho * rho * self.e + sd2 * (1.0 - rho * rho);
    }
    fn update(&mut self, y: f64, r: f64) {
        let s = self.a + 2.0 * self.c + self.e + r;
        let (ks, kd) = ((self.a + self.c) / s, (self.c + self.e) / s);
        let nu = y - self.ms - self.md;
        self.ms += ks * nu;
        self.md += kd * nu;
        self.a -= ks * ks * s;
        self.c -= ks * kd * s;
        self.e -= kd * kd * s;
    }
    fn marginal(&self) -> (f64, f64) {
        (self.ms + self.md, self.a + 2.0 * self.c + self.e)
    }
    /// Keep 1/f of what was learned (conservative form of tempering the likelihood by 1/f).
    fn inflate(&mut self, f: f64, ss2: f64, sd2: f64) {
        self.ms /= f;
        self.md /= f;
        self.a = ss2 - (ss2 - self.a) / f;
        self.c /= f;
        self.e = sd2 - (sd2 - self.e) / f;
    }
}

struct Factor {
    t: Nanos,
    centroids: Vec<Vector3<f64>>,
    axes: Vec<Vector3<f64>>,
    chol: [Cholesky<f64, Dyn>; 3],
    alpha: [DVector<f64>; 3],
}

/// Online distortion map of one EM field (all coils' observations in the EM frame).
pub struct DistortionMap {
    cfg: MapConfig,
    anchors: Vec<Anchor>,
    factor: Option<Factor>,
    kstar: DVector<f64>,
    v: DVector<f64>,
}

impl DistortionMap {
    /// An empty map (predicts the prior everywhere).
    pub fn new(cfg: MapConfig) -> Self {
        DistortionMap {
            cfg,
            anchors: Vec::with_capacity(cfg.capacity),
            factor: None,
            kstar: DVector::zeros(0),
            v: DVector::zeros(0),
        }
    }

    /// Settings.
    pub fn config(&self) -> &MapConfig {
        &self.cfg
    }

    /// Number of anchors.
    pub fn len(&self) -> usize {
        self.anchors.len()
    }

    /// True if the map holds no data.
    pub fn is_empty(&self) -> bool {
        self.anchors.is_empty()
    }

    fn k_axis(&self, a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
        if self.cfg.axis_length.is_finite() {
            (-(1.0 - a.dot(b)) / (self.cfg.axis_length * self.cfg.axis_length)).exp()
        } else {
            1.0
        }
    }

    fn kernel(&self, x: &Vector3<f64>, a: &Vector3<f64>, y: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
        let l2 = self.cfg.length * self.cfg.length;
        self.cfg.prior_sigma.powi(2) * (-(x - y).norm_squared() / (2.0 * l2)).exp() * self.k_axis(a, b)
    }

    /// Add one bias observation `y` (covariance `cov`, only its diagonal is used) of a coil at
    /// position `pos` with unit axis `axis` at time `t`. Non-finite input is ignored (returns false).
    pub fn observe(&mut self, t: Nanos, pos: &Vector3<f64>, axis: &Vector3<f64>, y: &Vector3<f64>, cov: &Matrix3<f64>) -> bool {
        let d = cov.diagonal();
        if !pos.iter().chain(axis.iter()).chain(y.iter()).chain(d.iter()).all(|v| v.is_finite()) || d.min() <= 0.0 {
            return false;
        }
        let tau = self.cfg.tau_s;
        let sigma2 = self.cfg.prior_sigma.powi(2);
        let (ss2, sd2) = self.split();
        for a in &mut self.anchors {
            a.decay(t, tau, sd2);
        }
        let w = d.map(|v| 1.0 / v).mean();
        // Nearest anchor with a close axis.
        let mut best: Option<(usize, f64)> = None;
        for (j, a) in self.anchors.iter().enumerate() {
            let dist = (a.centroid() - pos).norm();
            if dist < self.cfg.merge_radius && self.k_axis(&a.axis, axis) > 0.95 && best.is_none_or(|(_, bd)| dist < bd) {
                best = Some((j, dist));
            }
        }
        let kf = |tm: &mut [Temporal; 3]| {
            for ax in 0..3 {
                tm[ax].update(y[ax], d[ax]);
            }
        };
        if let Some((j, _)) = best {
            let ka = self.k_axis(&self.anchors[j].axis, axis);
            let a = &mut self.anchors[j];
            a.w += w;
            a.wx += pos * w;
            a.wxx += pos.norm_squared() * w;
            kf(&mut a.tm);
            a.w_jit += w * 2.0 * sigma2 * (1.0 - ka);
        } else {
            let new = Anchor {
                axis: *axis,
                t,
                w,
                wx: pos * w,
                wxx: pos.norm_squared() * w,
                tm: [Temporal::prior(ss2, sd2); 3],
                w_jit: 0.0,
            };
            let mut new = new;
            kf(&mut new.tm);
            if self.anchors.len() < self.cfg.capacity {
                self.anchors.push(new);
            } else if let Some(j) = (0..self.anchors.len()).max_by(|&i, &k| self.anchors[i].v_sum().total_cmp(&self.anchors[k].v_sum())) {
                self.anchors[j] = new;
            }
        }
        true
    }

    /// (σ_s², σ_d²) of the prior.
    fn split(&self) -> (f64, f64) {
        let s2 = self.cfg.prior_sigma.powi(2);
        let fs = self.cfg.static_fraction.clamp(0.0, 1.0);
        (fs * s2, (1.0 - fs) * s2)
    }

    /// Keep 1/`factor` (≥ 1) of what every anchor learned (means and variance reductions): what a
    /// change detector's "inflate" asks for.
    pub fn inflate(&mut self, factor: f64) {
        let f = factor.max(1.0);
        let (ss2, sd2) = self.split();
        for a in &mut self.anchors {
            for tm in &mut a.tm {
                tm.inflate(f, ss2, sd2);
            }
        }
        self.factor = None;
    }

    /// Forget the anchors within `radius` of `pos` (a distorter appeared there), or all with `f64::INFINITY`.
    pub fn forget_near(&mut self, pos: &Vector3<f64>, radius: f64) {
        self.anchors.retain(|a| (a.centroid() - pos).norm() > radius);
        self.factor = None;
    }

    fn build(&mut self, t: Nanos) {
        let tau = self.cfg.tau_s;
        let sigma2 = self.cfg.prior_sigma.powi(2);
        let (_, sd2) = self.split();
        for a in &mut self.anchors {
            a.decay(t, tau, sd2);
        }
        // Anchors forgotten to nothing (σ_p² − v < 10⁻⁶ σ_p², i.e. D > 10⁶ σ_p²) are dropped, so
        // that D never overflows.
        self.anchors.retain(|a| a.v_max() < sigma2 * (1.0 - 1e-6) && a.w > 0.0);
        let n = self.anchors.len();
        let l2 = self.cfg.length * self.cfg.length;
        let centroids: Vec<Vector3<f64>> = self.anchors.iter().map(Anchor::centroid).collect();
        let axes: Vec<Vector3<f64>> = self.anchors.iter().map(|a| a.axis).collect();
        let mut k = DMatrix::zeros(n, n);
        for i in 0..n {
            for j in 0..=i {
                let v = self.kernel(&centroids[i], &axes[i], &centroids[j], &axes[j]);
                k[(i, j)] = v;
                k[(j, i)] = v;
            }
        }
        let mk = |ax: usize| {
            let mut m = k.clone();
            let mut ybar = DVector::zeros(n);
            for (j, a) in self.anchors.iter().enumerate() {
                let jitter = sigma2 * a.spread2() / l2 + a.w_jit / a.w;
                let (yb, d) = a.pseudo(ax, sigma2);
                m[(j, j)] += d + jitter;
                ybar[j] = yb;
            }
            // K + D is positive definite for D > 0; against round-off when two anchors' centroids
            // have drifted together with very small D, add a growing nugget (never needed in tests).
            let mut nugget = 0.0;
            loop {
                let mut mm = m.clone();
                for j in 0..n {
                    mm[(j, j)] += nugget;
                }
                if let Some(c) = Cholesky::new(mm) {
                    let alpha = c.solve(&ybar);
                    return (c, alpha);
                }
                nugget = if nugget == 0.0 { 1e-9 * sigma2 } else { nugget * 10.0 };
            }
        };
        let (c0, a0) = mk(0);
        let (c1, a1) = mk(1);
        let (c2, a2) = mk(2);
        self.factor = Some(Factor { t, centroids, axes, chol: [c0, c1, c2], alpha: [a0, a1, a2] });
    }

    /// NIS of a new observation against the map, (y − μ)' (Σ_map + C)⁻¹ (y − μ) ~ χ²(3), with the
    /// prediction: for change detection on the map (a distorter appeared where the map has data).
    pub fn nis(&mut self, t: Nanos, pos: &Vector3<f64>, axis: &Vector3<f64>, y: &Vector3<f64>, cov: &Matrix3<f64>) -> Option<(f64, MapPrediction)> {
        let pred = self.predict(t, pos, axis);
        super::mahalanobis3(&(y - pred.b), &(pred.cov + cov)).map(|e| (e, pred))
    }

    /// Predicted bias and covariance at position `pos`, axis `axis`, time `t` (Eq. 2.25–2.26).
    pub fn predict(&mut self, t: Nanos, pos: &Vector3<f64>, axis: &Vector3<f64>) -> MapPrediction {
        let sigma2 = self.cfg.prior_sigma.powi(2);
        if self.anchors.is_empty() {
            return MapPrediction { b: Vector3::zeros(), cov: Matrix3::identity() * sigma2, support: 0 };
        }
        let rebuild = match &self.factor {
            None => true,
            Some(f) => t - f.t >= self.cfg.refresh_ns,
        };
        if rebuild {
            self.build(t);
        }
        let f = self.factor.as_ref().expect("built above");
        let n = f.centroids.len();
        if n == 0 {
            return MapPrediction { b: Vector3::zeros(), cov: Matrix3::identity() * sigma2, support: 0 };
        }
        if self.kstar.len() != n {
            self.kstar = DVector::zeros(n);
            self.v = DVector::zeros(n);
        }
        let l2 = self.cfg.length * self.cfg.length;
        for j in 0..n {
            let ka = if self.cfg.axis_length.is_finite() {
                (-(1.0 - axis.dot(&f.axes[j])) / (self.cfg.axis_length * self.cfg.axis_length)).exp()
            } else {
                1.0
            };
            self.kstar[j] = sigma2 * (-(pos - f.centroids[j]).norm_squared() / (2.0 * l2)).exp() * ka;
        }
        let mut b = Vector3::zeros();
        let mut cov = Matrix3::zeros();
        for ax in 0..3 {
            b[ax] = self.kstar.dot(&f.alpha[ax]);
            self.v.copy_from(&self.kstar);
            // l_dirty: the factor's storage, lower triangle = L (no copy).
            let solved = f.chol[ax].l_dirty().solve_lower_triangular_mut(&mut self.v);
            debug_assert!(solved, "L is non-singular");
            cov[(ax, ax)] = (sigma2 - self.v.norm_squared()).max(1e-12 * sigma2);
        }
        MapPrediction { b, cov, support: n }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const Z: Vector3<f64> = Vector3::new(0.0, 0.0, 1.0);

    #[test]
    fn empty_and_far_from_data_return_the_prior() {
        let mut m = DistortionMap::new(MapConfig::default());
        let p = m.predict(0, &Vector3::zeros(), &Z);
        assert_eq!(p.b, Vector3::zeros());
        assert!((p.cov[(0, 0)] - 4.0).abs() < 1e-12);
        m.observe(0, &Vector3::zeros(), &Z, &Vector3::new(1.0, 2.0, 3.0), &(Matrix3::identity() * 0.01));
        let far = m.predict(0, &Vector3::new(400.0, 0.0, 0.0), &Z);
        assert!(far.b.norm() < 1e-6 && (far.cov[(1, 1)] - 4.0).abs() < 1e-6, "{far:?}");
        let near = m.predict(0, &Vector3::zeros(), &Z);
        assert!((near.b - Vector3::new(1.0, 2.0, 3.0)).norm() < 0.01 && near.cov[(0, 0)] < 0.011, "{near:?}");
    }

    #[test]
    fn forgetting_unlearns_a_moved_distorter_and_memory_is_bounded() {
        // All of the field dynamic (static_fraction 0): everything is forgotten.
        let cfg = MapConfig { tau_s: 1.0, capacity: 8, static_fraction: 0.0, ..MapConfig::default() };
        let mut m = DistortionMap::new(cfg);
        let r = Matrix3::identity() * 0.04;
        let s = 16_666_667;
        for k in 0..300 {
            m.observe(k * s, &Vector3::new((k % 50) as f64 * 4.0, 0.0, 0.0), &Z, &Vector3::new(3.0, 0.0, 0.0), &r);
        }
        assert!(m.len() <= 8);
        // The distorter moves away: the field is now zero at x = 0; 5 s (5τ) of new data.
        for k in 300..600 {
            m.observe(k * s, &Vector3::zeros(), &Z, &Vector3::zeros(), &r);
        }
        let p = m.predict(600 * s, &Vector3::zeros(), &Z);
        assert!(p.b.x.abs() < 0.1, "{p:?}");
        // No data for 20τ: back to the prior.
        let later = m.predict(600 * s + 20_000_000_000, &Vector3::zeros(), &Z);
        assert!(later.cov[(0, 0)] > 0.99 * 4.0, "{later:?}");
        // Forgotten to nothing (1000τ): anchors dropped, the prior, no overflow.
        let gone = m.predict(600 * s + 1_000_000_000_000, &Vector3::zeros(), &Z);
        assert!(m.is_empty() && gone.b == Vector3::zeros() && gone.cov == Matrix3::identity() * 4.0, "{gone:?}");
        assert!(!m.observe(0, &Vector3::new(f64::NAN, 0.0, 0.0), &Z, &Vector3::zeros(), &r));
    }

    #[test]
    fn the_static_part_is_kept_and_the_dynamic_part_forgotten() {
        let r = Matrix3::identity() * 0.01;
        let mut var = Vec::new();
        for fs in [1.0, 0.5, 0.0] {
            let mut m = DistortionMap::new(MapConfig { tau_s: 1.0, static_fraction: fs, ..MapConfig::default() });
            for k in 0..100 {
                m.observe(k * 10_000_000, &Vector3::zeros(), &Z, &Vector3::new(1.0, 0.0, 0.0), &r);
            }
            var.push(m.predict(100_000_000_000, &Vector3::zeros(), &Z).cov[(0, 0)]);
        }
        // 100τ later: all static → the data's variance; half static → σ_d² + Var(b_s | data): the
        // data (1 s = τ at one place) give the sum b_s + b_d, not the split, so Var(b_s | data) is
        // between 0 and σ_s²/2 = 1 (the split of a known sum of two equal priors); all dynamic → the prior.
        assert!(var[0] < 1e-3, "{var:?}");
        assert!(var[1] > 2.0 && var[1] < 3.0, "{var:?}");
        assert!((var[2] - 4.0).abs() < 1e-9, "{var:?}");
    }

    #[test]
    fn axis_kernel_separates_orientations() {
        let cfg = MapConfig { axis_length: 0.3, ..MapConfig::default() };
        let mut m = DistortionMap::new(cfg);
        m.observe(0, &Vector3::zeros(), &Z, &Vector3::new(2.0, 0.0, 0.0), &(Matrix3::identity() * 0.01));
        let same = m.predict(0, &Vector3::zeros(), &Z);
        let perp = m.predict(0, &Vector3::zeros(), &Vector3::new(1.0, 0.0, 0.0));
        assert!(same.b.x > 1.9 && perp.b.x < 0.1 && perp.cov[(0, 0)] > 3.9, "{same:?} {perp:?}");
    }
}
