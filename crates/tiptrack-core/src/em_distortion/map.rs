//! Spatial distortion map: GP regression (fusion-math.md §6, Rasmussen & Williams 2006 Eq. 2.25–2.26)
//! over a bounded set of forgetting support points ("anchors") learned from where EM0/EM1 met the optical.
//!
//! Prior, per axis independently: b(x, a) ~ GP(0, σ_p² k), k = exp(−|x − x'|²/2ℓ²) · exp(−(1 − a·a')/ℓ_a²)
//! (x coil position, a coil axis; ℓ_a = ∞ ignores the axis). Data: per-frame bias observations
//! y = b(x, a) + e, e ~ N(0, C) (the patent's per-frame WLS with its corrected covariance, or a raw
//! EM − optical residual; not a filtered bias, whose successive values are correlated).
//!
//! Bounded memory: at most `capacity` anchors. An observation within `merge_radius` of an anchor (and
//! with a close axis) is merged into it by information-weighted sums, all decayed by
//! exp(−Δt/τ) (exponential forgetting: a metal object that moved is unlearned in a few τ). The anchor
//! sits at the weighted centroid c̄ of its observations and reports the pseudo-observation
//!
//! ```text
//! ȳ_j = (Σ w_i y_i)/(Σ w_i),   D_j = 1/(Σ w_i) + σ_p² s_j²/ℓ² + 2σ_p²(1 − k_a)      (per axis)
//! ```
//!
//! where s_j² is the weighted spread of the merged positions about c̄: the second term is the
//! variance of b(x_i) − b(c̄) to first order, counted as if fully shared (conservative, never averaged
//! away). When full, the anchor with the least remaining information is replaced. The GP over the
//! anchors (Eq. 2.25–2.26):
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
    /// Forgetting time constant τ (s).
    pub tau_s: f64,
    /// Observations nearer than this to an anchor's centroid are merged into it (mm).
    pub merge_radius: f64,
    /// A query rebuilds the factorisation if it is older than this (sensor time, ns) and stale.
    pub refresh_ns: Nanos,
}

impl Default for MapConfig {
    fn default() -> Self {
        MapConfig {
            capacity: 32,
            prior_sigma: 2.0,
            length: 40.0,
            axis_length: f64::INFINITY,
            tau_s: 30.0,
            merge_radius: 8.0,
            refresh_ns: 100_000_000,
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
    /// Per-axis information Σ 1/C_ii and Σ y_i/C_ii.
    info: Vector3<f64>,
    info_y: Vector3<f64>,
    /// Σ w · (axis jitter variance) (for the weighted mean jitter).
    w_jit: f64,
}

impl Anchor {
    fn decay(&mut self, t: Nanos, tau: f64) {
        if t > self.t {
            let f = (-seconds(t - self.t) / tau).exp();
            self.w *= f;
            self.wx *= f;
            self.wxx *= f;
            self.info *= f;
            self.info_y *= f;
            self.w_jit *= f;
            self.t = t;
        }
    }
    fn centroid(&self) -> Vector3<f64> {
        self.wx / self.w
    }
    fn spread2(&self) -> f64 {
        (self.wxx / self.w - self.centroid().norm_squared()).max(0.0)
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
        for a in &mut self.anchors {
            a.decay(t, tau);
        }
        let info = d.map(|v| 1.0 / v);
        let w = info.mean();
        // Nearest anchor with a close axis.
        let mut best: Option<(usize, f64)> = None;
        for (j, a) in self.anchors.iter().enumerate() {
            let dist = (a.centroid() - pos).norm();
            if dist < self.cfg.merge_radius && self.k_axis(&a.axis, axis) > 0.95 && best.is_none_or(|(_, bd)| dist < bd) {
                best = Some((j, dist));
            }
        }
        let sigma2 = self.cfg.prior_sigma.powi(2);
        if let Some((j, _)) = best {
            let ka = self.k_axis(&self.anchors[j].axis, axis);
            let a = &mut self.anchors[j];
            a.w += w;
            a.wx += pos * w;
            a.wxx += pos.norm_squared() * w;
            a.info += info;
            a.info_y += y.component_mul(&info);
            a.w_jit += w * 2.0 * sigma2 * (1.0 - ka);
        } else {
            let new = Anchor {
                axis: *axis,
                t,
                w,
                wx: pos * w,
                wxx: pos.norm_squared() * w,
                info,
                info_y: y.component_mul(&info),
                w_jit: 0.0,
            };
            if self.anchors.len() < self.cfg.capacity {
                self.anchors.push(new);
            } else if let Some(j) = (0..self.anchors.len()).min_by(|&i, &k| self.anchors[i].info.sum().total_cmp(&self.anchors[k].info.sum())) {
                self.anchors[j] = new;
            }
        }
        true
    }

    /// Scale all information by 1/`factor` (≥ 1): what a change detector's "inflate" asks for.
    pub fn inflate(&mut self, factor: f64) {
        let f = 1.0 / factor.max(1.0);
        for a in &mut self.anchors {
            a.info *= f;
            a.info_y *= f;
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
        for a in &mut self.anchors {
            a.decay(t, tau);
        }
        // Anchors forgotten to nothing (D > 10⁶ σ_p²: no information left) are dropped, so that
        // 1/info never overflows.
        let floor = 1e-6 / self.cfg.prior_sigma.powi(2);
        self.anchors.retain(|a| a.info.min() > floor && a.w > 0.0);
        let n = self.anchors.len();
        let sigma2 = self.cfg.prior_sigma.powi(2);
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
                m[(j, j)] += 1.0 / a.info[ax] + jitter;
                ybar[j] = a.info_y[ax] / a.info[ax];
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
        let cfg = MapConfig { tau_s: 1.0, capacity: 8, ..MapConfig::default() };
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
    fn axis_kernel_separates_orientations() {
        let cfg = MapConfig { axis_length: 0.3, ..MapConfig::default() };
        let mut m = DistortionMap::new(cfg);
        m.observe(0, &Vector3::zeros(), &Z, &Vector3::new(2.0, 0.0, 0.0), &(Matrix3::identity() * 0.01));
        let same = m.predict(0, &Vector3::zeros(), &Z);
        let perp = m.predict(0, &Vector3::zeros(), &Vector3::new(1.0, 0.0, 0.0));
        assert!(same.b.x > 1.9 && perp.b.x < 0.1 && perp.cov[(0, 0)] > 3.9, "{same:?} {perp:?}");
    }
}
