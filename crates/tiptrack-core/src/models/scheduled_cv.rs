//! Constant velocity whose white-acceleration intensity q(t) is piecewise constant in reference
//! time, one schedule shared by every filter of an estimator (Bar-Shalom, Li & Kirubarajan 2001,
//! §6.2.2, with q inside the integral).
//!
//! Why shared: the fusion center's cross-covariances P_ij ← F P_ij F' + Q are exact only if every
//! local tracker added the same Q over the same interval. A q decided online (the estimator's
//! motion_noise.rs) is therefore written once per block of reference time, before any filter
//! predicts into that block, and never changed after: each filter reads the same value.
//!
//! Q over [t0, t1] with q piecewise constant on segments [a, b]: per axis
//! Σ q_seg ∫_a^b [(t1−s)², (t1−s); (t1−s), 1] ds = Σ q_seg [(A³−B³)/3, (A²−B²)/2; ·, A−B],
//! A = t1 − a, B = t1 − b. It composes over split intervals as the constant model's does.

use std::sync::atomic::{AtomicI64, AtomicU64, Ordering::Relaxed};
use std::sync::Arc;

use super::cv::predict_block;
use super::{ConstantVelocity, MotionModel};
use crate::time::seconds;
use crate::{Matrix, Nanos, Vector};

/// Blocks kept (at 50 ms, 102 s: far longer than any reorder window or filter interval).
const RING: i64 = 2048;

/// q per block of reference time: `initial` before the first decision, the decided value of a
/// block once decided, the latest decision after the last decided block.
///
/// One writer (the estimator, in sample order), read by the filters of that estimator. Atomics
/// only so that the models stay `Sync`; nothing is shared across threads.
#[derive(Debug)]
pub struct QSchedule {
    block_ns: Nanos,
    initial: f64,
    ring: Box<[AtomicU64]>,
    /// First and last decided block (`i64::MAX` / `i64::MIN` before the first decision).
    first: AtomicI64,
    frontier: AtomicI64,
    current: AtomicU64,
}

impl QSchedule {
    /// A schedule that stays at `q`, decided per `block_ns` once `decide` is called.
    pub fn new(q: f64, block_ns: Nanos) -> Self {
        assert!(block_ns > 0, "a q schedule needs a positive block length");
        QSchedule {
            block_ns,
            initial: q,
            ring: (0..RING).map(|_| AtomicU64::new(q.to_bits())).collect(),
            first: AtomicI64::new(i64::MAX),
            frontier: AtomicI64::new(i64::MIN),
            current: AtomicU64::new(q.to_bits()),
        }
    }

    fn block(&self, t_ns: Nanos) -> i64 {
        t_ns.div_euclid(self.block_ns)
    }

    /// The latest decision (the value of every block not decided yet).
    pub fn current(&self) -> f64 {
        f64::from_bits(self.current.load(Relaxed))
    }

    /// The last decided block's end: q is fixed before it.
    pub fn decided_until_ns(&self) -> Option<Nanos> {
        let f = self.frontier.load(Relaxed);
        (f != i64::MIN).then(|| (f + 1) * self.block_ns)
    }

    /// Fix q for every undecided block up to the one holding `t_ns`; a block decided before keeps
    /// its value (returns false then).
    pub fn decide(&self, t_ns: Nanos, q: f64) -> bool {
        let b = self.block(t_ns);
        let f = self.frontier.load(Relaxed);
        if f != i64::MIN && b <= f {
            return false;
        }
        let start = if f == i64::MIN { b } else { (f + 1).max(b - RING + 1) };
        for k in start..=b {
            self.ring[k.rem_euclid(RING) as usize].store(q.to_bits(), Relaxed);
        }
        if f == i64::MIN {
            self.first.store(b, Relaxed);
        }
        self.frontier.store(b, Relaxed);
        self.current.store(q.to_bits(), Relaxed);
        true
    }

    /// q over the block holding `t_ns` and the time that value lasts until (exclusive, capped at `until`).
    fn segment(&self, t_ns: Nanos, until: Nanos) -> (f64, Nanos) {
        let (b, first, frontier) = (self.block(t_ns), self.first.load(Relaxed), self.frontier.load(Relaxed));
        if frontier == i64::MIN || b < first {
            let end = if frontier == i64::MIN { until } else { until.min(first * self.block_ns) };
            return (self.initial, end);
        }
        if b > frontier {
            return (self.current(), until);
        }
        // Older than the ring keeps: the oldest kept value, up to the oldest kept block.
        let oldest = frontier - RING + 1;
        let (b, end) = if b < oldest { (oldest, oldest * self.block_ns) } else { (b, (b + 1) * self.block_ns) };
        (f64::from_bits(self.ring[b.rem_euclid(RING) as usize].load(Relaxed)), until.min(end))
    }

    /// Per-axis [t, Q11, Q12, Q22] over [t0, t1] (t0 ≤ t1), with `extra` added to q throughout.
    fn terms(&self, t0_ns: Nanos, t1_ns: Nanos, extra: f64) -> [f64; 4] {
        let t = seconds(t1_ns - t0_ns);
        let (q, end) = self.segment(t0_ns, t1_ns);
        if end >= t1_ns {
            // One segment: the constant model's own formula (the same numbers as ConstantVelocity).
            let q = q + extra;
            return [t, q * t * t * t / 3.0, q * t * t / 2.0, q * t];
        }
        let (mut q11, mut q12, mut q22) = (0.0, 0.0, 0.0);
        let mut add = |q: f64, a_ns: Nanos, b_ns: Nanos| {
            let (a, b) = (seconds(t1_ns - a_ns), seconds(t1_ns - b_ns));
            q11 += q * (a * a * a - b * b * b) / 3.0;
            q12 += q * (a * a - b * b) / 2.0;
            q22 += q * (a - b);
        };
        let (mut from, mut seg) = (t0_ns, (q, end));
        loop {
            add(seg.0, from, seg.1);
            if seg.1 >= t1_ns {
                break;
            }
            from = seg.1;
            seg = self.segment(from, t1_ns);
        }
        [t, q11 + extra * t * t * t / 3.0, q12 + extra * t * t / 2.0, q22 + extra * t]
    }
}

/// CV with q(t) from a shared `QSchedule` plus `extra_q` (mm²/s³ per axis), constant or weighted
/// by a second shared schedule w(t) ∈ [0, 1] (a mode's probability: the mixture's noise, Q linear
/// in q, so E[Q] = Q(q) + Q(w extra_q)).
///
/// `process_noise(dt)` / `predict_covariance(p, dt)` know no absolute time and use the latest
/// decision; the `_over` methods, which the trackers, the fusion center and the centralized filter
/// call, use the schedule.
#[derive(Debug, Clone)]
pub struct ScheduledVelocity {
    schedule: Arc<QSchedule>,
    extra_q: f64,
    weight: Option<Arc<QSchedule>>,
}

impl ScheduledVelocity {
    pub fn new(schedule: Arc<QSchedule>, extra_q: f64) -> Self {
        Self { schedule, extra_q, weight: None }
    }

    /// `extra_q` weighted by the schedule `weight` (its values in [0, 1]).
    pub fn with_weight(schedule: Arc<QSchedule>, extra_q: f64, weight: Arc<QSchedule>) -> Self {
        Self { schedule, extra_q, weight: Some(weight) }
    }

    fn now(&self) -> ConstantVelocity {
        let w = self.weight.as_ref().map_or(1.0, |w| w.current());
        ConstantVelocity::new(self.schedule.current() + w * self.extra_q)
    }

    fn forwards(&self, t0_ns: Nanos, t1_ns: Nanos) -> [f64; 4] {
        match &self.weight {
            None => self.schedule.terms(t0_ns, t1_ns, self.extra_q),
            Some(w) => {
                let [t, a, b, c] = self.schedule.terms(t0_ns, t1_ns, 0.0);
                let [_, wa, wb, wc] = w.terms(t0_ns, t1_ns, 0.0);
                [t, a + self.extra_q * wa, b + self.extra_q * wb, c + self.extra_q * wc]
            }
        }
    }

    fn terms_over(&self, t0_ns: Nanos, t1_ns: Nanos) -> [f64; 4] {
        if t1_ns >= t0_ns {
            self.forwards(t0_ns, t1_ns)
        } else {
            // Backwards (an inspection moving a track back): the noise of the same interval forwards.
            let [t, a, b, c] = self.forwards(t1_ns, t0_ns);
            [-t, a, b, c]
        }
    }
}

impl MotionModel<6> for ScheduledVelocity {
    fn transition(&self, dt_ns: Nanos) -> Matrix<6, 6> {
        self.now().transition(dt_ns)
    }

    fn process_noise(&self, dt_ns: Nanos) -> Matrix<6, 6> {
        self.now().process_noise(dt_ns)
    }

    #[inline]
    fn predict_state(&self, x: &Vector<6>, dt_ns: Nanos) -> Vector<6> {
        self.now().predict_state(x, dt_ns)
    }

    fn predict_covariance(&self, p: &Matrix<6, 6>, dt_ns: Nanos) -> Matrix<6, 6> {
        self.now().predict_covariance(p, dt_ns)
    }

    fn predict_covariances(&self, from: &[Matrix<6, 6>], to: &mut [Matrix<6, 6>], dt_ns: Nanos) {
        self.now().predict_covariances(from, to, dt_ns)
    }

    fn process_noise_over(&self, t0_ns: Nanos, t1_ns: Nanos) -> Matrix<6, 6> {
        let [_, q11, q12, q22] = self.terms_over(t0_ns, t1_ns);
        super::kron_i3::<2, 6>(&[[q11, q12], [q12, q22]])
    }

    fn predict_covariance_over(&self, p: &Matrix<6, 6>, t0_ns: Nanos, t1_ns: Nanos) -> Matrix<6, 6> {
        let mut out = Matrix::<6, 6>::zeros();
        predict_block(&self.terms_over(t0_ns, t1_ns), p, &mut out);
        out
    }

    fn predict_covariances_over(&self, from: &[Matrix<6, 6>], to: &mut [Matrix<6, 6>], t0_ns: Nanos, t1_ns: Nanos) {
        let k = self.terms_over(t0_ns, t1_ns);
        for (p, out) in from.iter().zip(to) {
            predict_block(&k, p, out);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Nanos = 1_000_000;

    fn changing() -> Arc<QSchedule> {
        let s = Arc::new(QSchedule::new(100.0, 50 * MS));
        assert!(s.decide(120 * MS, 3e3)); // blocks 0..=2
        assert!(s.decide(260 * MS, 5e4)); // 3..=5
        assert!(!s.decide(10 * MS, 1.0), "a decided block keeps its value");
        s
    }

    #[test]
    fn a_schedule_that_never_changes_is_the_constant_model_to_the_bit() {
        let m = ScheduledVelocity::new(Arc::new(QSchedule::new(3e3, 50 * MS)), 7.0);
        let c = ConstantVelocity::new(3e3 + 7.0);
        let p = Matrix::<6, 6>::from_fn(|i, j| if i == j { 2.0 + i as f64 } else { 0.1 });
        for (t0, t1) in [(0, 16_666_667), (-5 * MS, 123 * MS), (1_000 * MS, 1_000 * MS + 1)] {
            assert_eq!(m.predict_covariance_over(&p, t0, t1), c.predict_covariance(&p, t1 - t0));
            let (a, b) = (m.process_noise_over(t0, t1), c.process_noise(t1 - t0));
            assert!((a - b).abs().max() <= 1e-15 * b.abs().max());
        }
    }

    #[test]
    fn q_over_split_intervals_composes_with_a_changing_schedule() {
        let m = ScheduledVelocity::new(changing(), 0.0);
        for (a, b, c) in [(-30 * MS, 40 * MS, 400 * MS), (10 * MS, 149 * MS, 151 * MS), (0, 1, 300 * MS), (140 * MS, 160 * MS, 170 * MS)] {
            let whole = m.process_noise_over(a, c);
            let f = m.transition(c - b);
            let split = f * m.process_noise_over(a, b) * f.transpose() + m.process_noise_over(b, c);
            assert!((whole - split).abs().max() <= 1e-12 * whole.abs().max(), "{a} {b} {c}");
        }
    }

    #[test]
    fn each_block_adds_its_own_q() {
        // Over [150, 250] ms: q = 5e4 on block 3 (150–200) and block 4 (200–250), so Q22 = 5e4·0.1;
        // over [100, 200]: 3e3 on block 2, 5e4 on block 3.
        let m = ScheduledVelocity::new(changing(), 0.0);
        let q = m.process_noise_over(150 * MS, 250 * MS);
        assert!((q[(3, 3)] - 5e4 * 0.1).abs() < 1e-9);
        let q = m.process_noise_over(100 * MS, 200 * MS);
        assert!((q[(3, 3)] - (3e3 * 0.05 + 5e4 * 0.05)).abs() < 1e-9);
        // Before the first decision: the initial q; after the last: the latest.
        assert!((m.process_noise_over(-100 * MS, -50 * MS)[(3, 3)] - 100.0 * 0.05).abs() < 1e-12);
        assert!((m.process_noise_over(1_000 * MS, 1_100 * MS)[(3, 3)] - 5e4 * 0.1).abs() < 1e-9);
    }

    #[test]
    fn a_weighted_extra_adds_its_weight_of_the_extra_per_block() {
        // q 3e3 then 5e4 (changing()); the extra 1e4 weighted 0 on blocks 0..=2, 0.5 on 3..=5.
        let w = Arc::new(QSchedule::new(1.0, 50 * MS));
        assert!(w.decide(120 * MS, 0.0));
        assert!(w.decide(260 * MS, 0.5));
        let m = ScheduledVelocity::with_weight(changing(), 1e4, w);
        let q = m.process_noise_over(100 * MS, 200 * MS);
        assert!((q[(3, 3)] - (3e3 * 0.05 + (5e4 + 0.5e4) * 0.05)).abs() < 1e-9);
        // Weighted 1 throughout it is the unweighted model.
        let full = ScheduledVelocity::with_weight(changing(), 1e4, Arc::new(QSchedule::new(1.0, 50 * MS)));
        let plain = ScheduledVelocity::new(changing(), 1e4);
        let p = Matrix::<6, 6>::from_fn(|i, j| if i == j { 2.0 + i as f64 } else { 0.1 });
        for (t0, t1) in [(0, 16_666_667), (-5 * MS, 123 * MS), (140 * MS, 290 * MS)] {
            let (a, b) = (full.predict_covariance_over(&p, t0, t1), plain.predict_covariance_over(&p, t0, t1));
            assert!((a - b).abs().max() <= 1e-12 * b.abs().max(), "{t0} {t1}");
        }
        // And composes over split intervals.
        let m2 = ScheduledVelocity::with_weight(changing(), 1e4, Arc::new(QSchedule::new(0.25, 50 * MS)));
        let (a, b, c) = (10 * MS, 149 * MS, 301 * MS);
        let f = m2.transition(c - b);
        let whole = m2.process_noise_over(a, c);
        let split = f * m2.process_noise_over(a, b) * f.transpose() + m2.process_noise_over(b, c);
        assert!((whole - split).abs().max() <= 1e-12 * whole.abs().max());
    }

    #[test]
    fn blocks_older_than_the_ring_read_the_oldest_kept() {
        let s = Arc::new(QSchedule::new(1.0, MS));
        s.decide(0, 2.0);
        s.decide((RING + 10) * MS, 3.0);
        let m = ScheduledVelocity::new(s, 0.0);
        let q = m.process_noise_over(0, MS)[(3, 3)];
        assert!(q.is_finite() && q > 0.0);
    }
}
