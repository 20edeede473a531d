//! Motion models of the tip, 3-D, for any interval taken from timestamps.
//!
//! State layout is per derivative, then per axis: CV is `[px py pz vx vy vz]`, CA and Singer are
//! `[p(3) v(3) a(3)]`. Positions in mm, time in s inside the matrices (built from integer ns).

mod ca;
mod cv;
mod measurement;
mod scheduled_cv;
mod singer;

pub use ca::ConstantAcceleration;
pub use cv::ConstantVelocity;
pub use measurement::{wrap_angle, MeasurementModel, Pinhole, Position, RangeBearing};
pub use scheduled_cv::{QSchedule, ScheduledVelocity};
pub use singer::Singer;

use crate::{Matrix, Nanos, Vector};

/// A linear-Gaussian transition x(t+dt) = F(dt) x(t) + w, w ~ N(0, Q(dt)).
///
/// Every model here discretises *continuous* white noise, so Q composes over split intervals:
/// Q(t1→t3) = F(t2→t3) Q(t1→t2) F(t2→t3)' + Q(t2→t3).
pub trait MotionModel<const N: usize>: Send + Sync {
    fn transition(&self, dt_ns: Nanos) -> Matrix<N, N>;
    fn process_noise(&self, dt_ns: Nanos) -> Matrix<N, N>;

    /// x ← F x. Models override this when F has structure worth using.
    fn predict_state(&self, x: &Vector<N>, dt_ns: Nanos) -> Vector<N> {
        self.transition(dt_ns) * x
    }

    /// P ← F P F' + Q. Models override this when F has structure worth using.
    fn predict_covariance(&self, p: &Matrix<N, N>, dt_ns: Nanos) -> Matrix<N, N> {
        let f = self.transition(dt_ns);
        f * p * f.transpose() + self.process_noise(dt_ns)
    }

    /// `to[k] ← F from[k] F' + Q` for several covariances over one interval (the blocks of a joint
    /// covariance): F and Q are made once for all of them. Same numbers as `predict_covariance`.
    fn predict_covariances(&self, from: &[Matrix<N, N>], to: &mut [Matrix<N, N>], dt_ns: Nanos) {
        let (f, q) = (self.transition(dt_ns), self.process_noise(dt_ns));
        for (p, out) in from.iter().zip(to) {
            *out = f * p * f.transpose() + q;
        }
    }

    /// Q over [t0, t1] of absolute time: a model whose noise intensity changes in time (a shared
    /// schedule, `ScheduledVelocity`) overrides the three `_over` methods; for the others it is
    /// Q(t1 − t0). Filters that share cross-covariances call these, so that every one of them
    /// adds the same Q over the same interval.
    fn process_noise_over(&self, t0_ns: Nanos, t1_ns: Nanos) -> Matrix<N, N> {
        self.process_noise(t1_ns - t0_ns)
    }

    fn predict_covariance_over(&self, p: &Matrix<N, N>, t0_ns: Nanos, t1_ns: Nanos) -> Matrix<N, N> {
        self.predict_covariance(p, t1_ns - t0_ns)
    }

    fn predict_covariances_over(&self, from: &[Matrix<N, N>], to: &mut [Matrix<N, N>], t0_ns: Nanos, t1_ns: Nanos) {
        self.predict_covariances(from, to, t1_ns - t0_ns)
    }
}

/// Kronecker product of a per-axis K×K block with I₃, laid out per derivative then per axis.
pub(crate) fn kron_i3<const K: usize, const N: usize>(a: &[[f64; K]; K]) -> Matrix<N, N> {
    debug_assert_eq!(N, 3 * K);
    let mut m = Matrix::<N, N>::zeros();
    for (i, row) in a.iter().enumerate() {
        for (j, &v) in row.iter().enumerate() {
            for ax in 0..3 {
                m[(3 * i + ax, 3 * j + ax)] = v;
            }
        }
    }
    m
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Q(t1→t3) = F(t2→t3) Q(t1→t2) F(t2→t3)' + Q(t2→t3), relative to |Q(t1→t3)|.
    pub fn composition_error<const N: usize>(m: &dyn MotionModel<N>, a_ns: Nanos, b_ns: Nanos) -> f64 {
        let whole = m.process_noise(a_ns + b_ns);
        let f_b = m.transition(b_ns);
        let split = f_b * m.process_noise(a_ns) * f_b.transpose() + m.process_noise(b_ns);
        (whole - split).abs().max() / whole.abs().max()
    }

    pub fn transition_composes<const N: usize>(m: &dyn MotionModel<N>, a_ns: Nanos, b_ns: Nanos) -> f64 {
        let whole = m.transition(a_ns + b_ns);
        let split = m.transition(b_ns) * m.transition(a_ns);
        (whole - split).abs().max() / whole.abs().max()
    }
}
