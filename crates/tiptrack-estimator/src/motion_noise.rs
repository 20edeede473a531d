//! The tip's motion noise q identified online: per sensor, a bank of constant-velocity filters
//! over a grid of q, each scored by its one-step predictive likelihood; the grid's posterior
//! weights, shared by the sensors, give q = their weighted mean, decided per block of
//! reference time into the schedule every filter of the estimator shares (scheduled_cv.rs).
//! The arithmetic mean is the mixture's: the predicted covariance of a mixture of CV models is
//! F P F' + Σ w_k Q(q_k), and Q is linear in q (moment matching, as an IMM merges its modes).
//! The geometric mean it replaced gave a move's onset, where the weights spread over the grid,
//! less noise than the evidence says (docs/results.md, session 18: r5-fast 2.22 → 2.08 mm).
//! Li & Bar-Shalom 1994, "A recursive multiple model approach to noise identification",
//! IEEE TAES 30(3).
//!
//! Why: one q cannot suit a still hand and a fast move. Too small, the track lags a fast move,
//! the gate refuses true samples and the covariance claims a precision it has not; too large, a
//! slow hand's tip is noisier than it need be and its covariance too wide.
//!
//! The bank's filters are full constant-velocity Kalman filters with the sample's own R (a tip
//! seen through a marker 300 mm behind it is ~25× surer along the shaft than across it: an
//! isotropic R hides exactly the along-shaft lag that shows a move starting). A sample's score
//! is capped at the χ²₃ gate (an outlier costs every q the same and moves no decision), and
//! every filter takes every sample (a lagging one catches up instead of gating itself out). The
//! weights are a Markov-switching posterior (a hand pauses, then moves): after each sample every
//! q keeps at least `SWITCH`/K of the weight, so the first samples of a move turn the weights in
//! one or two samples, not after the pause's evidence has faded. The sample that shows it is
//! scored before its own block is decided (as the strong tracking filter sets its fading factor
//! from the current innovation: Zhou & Frank 1996).

use std::sync::Arc;

use nalgebra::{Matrix3, Vector3};
use tiptrack_core::models::QSchedule;
use tiptrack_core::time::seconds;
use tiptrack_core::{Matrix, Nanos, Vector};

use crate::config::INIT_VELOCITY_VAR;

/// q grid: the configured q × 10^(k/2), k = −1..=5. Not lower: a hand at rest is still a hand,
/// and a filter that has grown sure the tip is still gates the first samples of the next move
/// (q raised at the move's first sample adds little to a covariance that has shrunk for a second:
/// it is the velocity variance built up over time that lets the onset in). Measured on 5 rooms
/// (10 runs): the floor at q/√10 against q/31.6 gated fewer samples and was as accurate or better
/// in every one (docs/serve.md).
const GRID: usize = 7;
/// Weight every q keeps after each sample, spread evenly (the chance the hand changed regime).
pub const SWITCH: f64 = 1e-3;
/// Schedule block: q changes at most this often (a 60 Hz sample's interval spans two or three).
pub const BLOCK_NS: Nanos = 10_000_000;
/// A sample's squared innovation is capped here (χ²₃ at 0.9999).
const CAP: f64 = 21.108;
/// Samples after a filter (re)starts before its scores count (its velocity is not known yet).
const BURN_IN: u32 = 3;

/// x = [p; v], P = [[A, B], [B', C]] in 3×3 blocks (the structure H = [I 0] and F = [I tI; 0 I] use).
#[derive(Debug, Clone, Copy)]
struct Cv {
    p: Vector3<f64>,
    v: Vector3<f64>,
    a: Matrix3<f64>,
    b: Matrix3<f64>,
    c: Matrix3<f64>,
}

impl Cv {
    fn at(z: &Vector3<f64>, r: &Matrix3<f64>) -> Self {
        Cv { p: *z, v: Vector3::zeros(), a: *r, b: Matrix3::zeros(), c: Matrix3::identity() * INIT_VELOCITY_VAR }
    }

    /// Predict over `dt` s with intensity `q`, update with `z`, `r`; ln N(ν; 0, S) up to a
    /// constant, ν'S⁻¹ν capped (None: S not positive definite).
    fn step(&mut self, dt: f64, q: f64, z: &Vector3<f64>, r: &Matrix3<f64>) -> Option<f64> {
        let i = Matrix3::identity();
        let a = self.a + (self.b + self.b.transpose()) * dt + self.c * (dt * dt) + i * (q * dt * dt * dt / 3.0);
        let b = self.b + self.c * dt + i * (q * dt * dt / 2.0);
        let c = self.c + i * (q * dt);
        let p = self.p + self.v * dt;
        let chol = (a + r).cholesky()?;
        let nu = z - p;
        let w = chol.solve(&nu);
        let s_inv_a = chol.solve(&a);
        let s_inv_b = chol.solve(&b);
        // K_p = A S⁻¹, K_v = B' S⁻¹ (S, A symmetric).
        self.p = p + a * w;
        self.v += b.transpose() * w;
        self.a = a - a * s_inv_a;
        self.b = b - a * s_inv_b;
        self.c = c - b.transpose() * s_inv_b;
        self.a = (self.a + self.a.transpose()) * 0.5;
        self.c = (self.c + self.c.transpose()) * 0.5;
        let ln_det = 2.0 * chol.l_dirty().diagonal().iter().map(|d| d.ln()).sum::<f64>();
        Some(-0.5 * (nu.dot(&w).min(CAP) + ln_det))
    }
}

/// R-scale hypotheses of each sensor's bank: the stated R, and noise 10× and 100× it (cautery,
/// a coil at the volume's edge). Without them a burst of noise the stated R does not explain
/// reads as motion, q rises, and every filter follows the noise.
const SCALES: [f64; 3] = [1.0, 10.0, 100.0];
const NS: usize = SCALES.len();

/// ln Σ exp.
fn log_sum_exp(v: impl Iterator<Item = f64> + Clone) -> f64 {
    let top = v.clone().fold(f64::NEG_INFINITY, f64::max);
    top + v.map(|x| (x - top).exp()).sum::<f64>().ln()
}

/// ln w ← ln w + ll, normalised, then every hypothesis kept at SWITCH / n at least.
fn bayes_with_floor<const N: usize>(log_w: &mut [f64; N], ll: &[f64; N]) {
    let n = N as f64;
    let post: [f64; N] = std::array::from_fn(|k| log_w[k] + ll[k]);
    let norm = log_sum_exp(post.iter().copied());
    for (w, p) in log_w.iter_mut().zip(post) {
        *w = ((1.0 - SWITCH) * (p - norm).exp() + SWITCH / n).ln();
    }
}

#[derive(Debug, Clone)]
struct Bank {
    /// filters[s][k]: R × SCALES[s], q = grid[k].
    filters: [[Cv; GRID]; NS],
    /// ln of this sensor's R-scale posterior.
    log_ws: [f64; NS],
    last_t: Option<Nanos>,
    updates: u32,
    restart_after_ns: Nanos,
}

/// The online q: a bank per sensor, the grid's posterior, and the schedule it writes.
#[derive(Debug)]
pub struct MotionNoise {
    grid: [f64; GRID],
    banks: Vec<Option<Bank>>,
    /// ln of the grid's posterior weights (normalised).
    log_w: [f64; GRID],
    schedule: Arc<QSchedule>,
    adaptive: bool,
}

impl MotionNoise {
    /// `q0`: the configured q (the grid's centre and the value before any evidence);
    /// `restart_after_ns[i]`: a gap after which sensor i's bank restarts (`None`: not scored).
    pub fn new(q0: f64, adaptive: bool, restart_after_ns: &[Option<Nanos>]) -> Self {
        let grid = std::array::from_fn(|k| q0 * 10f64.powf((k as f64 - 1.0) / 2.0));
        let empty = Cv::at(&Vector3::zeros(), &Matrix3::identity());
        let banks = restart_after_ns
            .iter()
            .map(|r| r.map(|restart_after_ns| Bank { filters: [[empty; GRID]; NS], log_ws: [-(NS as f64).ln(); NS], last_t: None, updates: 0, restart_after_ns }))
            .collect();
        MotionNoise { grid, banks, log_w: [-(GRID as f64).ln(); GRID], schedule: Arc::new(QSchedule::new(q0, BLOCK_NS)), adaptive }
    }

    pub fn schedule(&self) -> &Arc<QSchedule> {
        &self.schedule
    }

    /// The q in force for blocks not decided yet (mm²/s³).
    pub fn q(&self) -> f64 {
        self.schedule.current()
    }

    /// Before a sample at reference time `t_ns` reaches any filter (and after the bank scored it):
    /// its block's q, if not decided yet.
    pub fn decide(&self, t_ns: Nanos) {
        if !self.adaptive || self.schedule.decided_until_ns().is_some_and(|end| t_ns < end) {
            return;
        }
        let q = self.log_w.iter().zip(self.grid).map(|(lw, q)| lw.exp() * q).sum::<f64>();
        self.schedule.decide(t_ns, q);
    }

    /// A tip measurement `z` (covariance `r`) of `sensor` at reference time `t_ns`.
    pub fn observe(&mut self, sensor: usize, t_ns: Nanos, z: &Vector<3>, r: &Matrix<3, 3>) {
        if !self.adaptive {
            return;
        }
        let Some(Some(b)) = self.banks.get_mut(sensor) else { return };
        if !(r.iter().all(|v| v.is_finite()) && z.iter().all(|v| v.is_finite())) {
            return;
        }
        let (z, r): (Vector3<f64>, Matrix3<f64>) = (z.fixed_rows::<3>(0).into(), r.fixed_view::<3, 3>(0, 0).into());
        let restart = match b.last_t {
            None => true,
            Some(last) if t_ns <= last => return, // out of order: the trackers refuse it too
            Some(last) => t_ns - last > b.restart_after_ns,
        };
        if restart {
            b.filters = std::array::from_fn(|s| [Cv::at(&z, &(r * SCALES[s])); GRID]);
            b.log_ws = [-(NS as f64).ln(); NS];
            b.updates = 0;
            b.last_t = Some(t_ns);
            return;
        }
        let dt = seconds(t_ns - b.last_t.expect("not a restart"));
        b.last_t = Some(t_ns);
        b.updates += 1;
        let mut ll = [[0.0; GRID]; NS];
        for (s, filters) in b.filters.iter_mut().enumerate() {
            let rs = r * SCALES[s];
            for (k, f) in filters.iter_mut().enumerate() {
                match f.step(dt, self.grid[k], &z, &rs) {
                    Some(l) => ll[s][k] = l,
                    None => {
                        // R not positive definite: this sample says nothing (and restarts the bank).
                        b.last_t = None;
                        return;
                    }
                }
            }
        }
        if b.updates <= BURN_IN {
            return;
        }
        // Each posterior updated by the other's marginal likelihood: q (shared) over this
        // sensor's R scales, the R scale over q.
        // Arrays, not Vecs: this runs at every sample.
        let lq: [f64; GRID] = std::array::from_fn(|k| log_sum_exp((0..NS).map(|s| b.log_ws[s] + ll[s][k])));
        let ls: [f64; NS] = std::array::from_fn(|s| log_sum_exp((0..GRID).map(|k| self.log_w[k] + ll[s][k])));
        bayes_with_floor(&mut self.log_w, &lq);
        bayes_with_floor(&mut b.log_ws, &ls);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// splitmix64 + Box–Muller: a fixed stream of N(0, 1) draws.
    struct Normal(u64);
    impl Normal {
        fn uniform(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        }
        fn normal(&mut self) -> f64 {
            let (u, v) = (self.uniform().max(1e-300), self.uniform());
            (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
        }
    }

    /// A tip moving as white-noise acceleration of intensity `q`, sampled at 60 Hz with σ 0.2 mm.
    fn run(q_true: f64, seconds_: f64, seed: u64) -> f64 {
        let mut m = MotionNoise::new(3e3, true, &[Some(500_000_000)]);
        let mut rng = Normal(seed);
        let (dt, sd) = (1.0 / 60.0, 0.2);
        let (mut p, mut v) = ([0.0f64; 3], [0.0f64; 3]);
        let r = Matrix::<3, 3>::identity() * sd * sd;
        let n = (seconds_ * 60.0) as i64;
        for i in 0..n {
            for a in 0..3 {
                // Exact discretisation of white acceleration over dt.
                let (w1, w2) = (rng.normal(), rng.normal());
                let dv = (q_true * dt).sqrt() * w1;
                let dp = v[a] * dt + (q_true * dt * dt * dt).sqrt() * (w1 * 0.5 + w2 * (1.0f64 / 12.0).sqrt());
                p[a] += dp;
                v[a] += dv;
            }
            let t = i * 16_666_667;
            m.decide(t);
            let z = Vector::<3>::from_fn(|a, _| p[a] + sd * rng.normal());
            m.observe(0, t, &z, &r);
        }
        m.q()
    }

    #[test]
    fn the_q_found_is_the_motions_within_a_factor_of_two() {
        // Two decades and a half of motion, each on its own seeds: q found within ×2 of the truth.
        for (q, seed) in [(1.5e3, 11), (3e3, 12), (3e4, 13), (3e5, 14), (2e3, 21), (1e5, 22)] {
            let found = run(q, 20.0, seed);
            assert!(found > q / 2.0 && found < q * 2.0, "q {q}: found {found}");
        }
        // Slower than the grid's floor (3e3/√10): the floor, with what the switching keeps on
        // every other q (SWITCH/GRID each) in the mixture's mean.
        let found = run(30.0, 20.0, 15);
        let grid: Vec<f64> = (0..GRID).map(|k| 3e3 * 10f64.powf((k as f64 - 1.0) / 2.0)).collect();
        let floor = grid[0] * (1.0 - SWITCH) + grid.iter().sum::<f64>() * SWITCH / GRID as f64;
        assert!(found > floor / 1.1 && found < floor * 1.1, "q 30: found {found}, floor {floor}");
    }

    #[test]
    fn without_adaptation_the_schedule_stays_at_the_configured_q() {
        let mut m = MotionNoise::new(3e3, false, &[Some(500_000_000)]);
        for i in 0..100 {
            m.decide(i * 10_000_000);
            m.observe(0, i * 10_000_000, &Vector::<3>::new(i as f64 * 10.0, 0.0, 0.0), &Matrix::<3, 3>::identity());
        }
        assert_eq!(m.q(), 3e3);
        assert_eq!(m.schedule().decided_until_ns(), None);
    }
}
