//! Constant velocity with continuous white-noise acceleration (Bar-Shalom, Li & Kirubarajan 2001, §6.2.2).

use super::{kron_i3, MotionModel};
use crate::time::seconds;
use crate::{Matrix, Nanos, Vector};

/// CV model; `q` is the acceleration noise spectral density in mm²/s³ (per axis).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConstantVelocity {
    pub q: f64,
}

impl ConstantVelocity {
    pub fn new(q: f64) -> Self {
        Self { q }
    }
}

impl MotionModel<6> for ConstantVelocity {
    fn transition(&self, dt_ns: Nanos) -> Matrix<6, 6> {
        let t = seconds(dt_ns);
        kron_i3::<2, 6>(&[[1.0, t], [0.0, 1.0]])
    }

    fn process_noise(&self, dt_ns: Nanos) -> Matrix<6, 6> {
        let t = seconds(dt_ns);
        let (t2, t3) = (t * t, t * t * t);
        let q = self.q;
        kron_i3::<2, 6>(&[[q * t3 / 3.0, q * t2 / 2.0], [q * t2 / 2.0, q * t]])
    }

    #[inline]
    fn predict_state(&self, x: &Vector<6>, dt_ns: Nanos) -> Vector<6> {
        let t = seconds(dt_ns);
        let mut y = *x;
        for a in 0..3 {
            y[a] += t * x[3 + a];
        }
        y
    }

    /// F P F' + Q with F = [I tI; 0 I] (see `predict_block`).
    #[inline]
    fn predict_covariance(&self, p: &Matrix<6, 6>, dt_ns: Nanos) -> Matrix<6, 6> {
        let mut out = Matrix::<6, 6>::zeros();
        predict_block(&self.noise(dt_ns), p, &mut out);
        out
    }

    /// The same per block, with t and the Q terms made once for all of them.
    fn predict_covariances(&self, from: &[Matrix<6, 6>], to: &mut [Matrix<6, 6>], dt_ns: Nanos) {
        let k = self.noise(dt_ns);
        for (p, out) in from.iter().zip(to) {
            predict_block(&k, p, out);
        }
    }
}

impl ConstantVelocity {
    /// t and the per-axis Q terms q t³/3, q t²/2, q t.
    fn noise(&self, dt_ns: Nanos) -> [f64; 4] {
        let t = seconds(dt_ns);
        [t, self.q * t * t * t / 3.0, self.q * t * t / 2.0, self.q * t]
    }
}

/// F P F' + Q with F = [I tI; 0 I] as two shears: P F' adds t × columns 3–5 to columns 0–2 (one
/// contiguous run of 18 in column-major storage), then F (P F') adds t × rows 3–5 to rows 0–2 in
/// every column. Both are unit-stride loops the compiler vectorizes, unlike the per-block form
/// [A + t(B + B') + t²C, B + tC; ·, C] (the same numbers up to rounding). Q is diagonal per block,
/// so it is added on the diagonals only.
// Inlined into the batched loop: a call per block costs about as much as the Q additions.
#[inline(always)]
pub(super) fn predict_block(&[t, q11, q12, q22]: &[f64; 4], p: &Matrix<6, 6>, out: &mut Matrix<6, 6>) {
    let p: &[f64; 36] = p.as_slice().try_into().expect("6×6");
    let o: &mut [f64; 36] = out.as_mut_slice().try_into().expect("6×6");
    for k in 0..18 {
        o[k] = p[k] + t * p[18 + k];
        o[18 + k] = p[18 + k];
    }
    for c in 0..6 {
        for i in 0..3 {
            o[6 * c + i] += t * o[6 * c + 3 + i];
        }
    }
    for j in 0..3 {
        o[7 * j] += q11;
        o[7 * j + 3] += q12;
        o[7 * j + 18] += q12;
        o[7 * j + 21] += q22;
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{composition_error, transition_composes};
    use super::*;

    #[test]
    fn q_composes_over_split_intervals() {
        let m = ConstantVelocity::new(50.0);
        for (a, b) in [(16_666_667, 25_000_000), (1, 3), (0, 10_000_000), (250, 999_999_750), (7_000_000_000, 13)] {
            assert!(composition_error(&m, a, b) < 1e-12, "a={a} b={b}");
            assert!(transition_composes(&m, a, b) < 1e-15);
        }
    }

    #[test]
    fn structured_predict_equals_f_p_ft_plus_q() {
        let m = ConstantVelocity::new(3.0);
        let a = Matrix::<6, 6>::from_fn(|i, j| ((i * 7 + j * 3) % 5) as f64 + if i == j { 10.0 } else { 0.0 });
        let p = a * a.transpose();
        let f = m.transition(16_666_667);
        let want = f * p * f.transpose() + m.process_noise(16_666_667);
        let got = m.predict_covariance(&p, 16_666_667);
        assert!((want - got).abs().max() < 1e-12);
        let x = Vector::<6>::from_fn(|i, _| i as f64 - 2.5);
        assert!((m.predict_state(&x, 16_666_667) - f * x).abs().max() < 1e-15);
    }

    #[test]
    fn batched_predict_gives_the_same_numbers() {
        let m = ConstantVelocity::new(7.0);
        let from: Vec<Matrix<6, 6>> = (0..4).map(|s| Matrix::<6, 6>::from_fn(|i, j| ((i * 5 + j * 3 + s) % 7) as f64 - 3.0)).collect();
        let mut to = vec![Matrix::<6, 6>::zeros(); 4];
        m.predict_covariances(&from, &mut to, 23_456_789);
        for (p, got) in from.iter().zip(&to) {
            assert_eq!(*got, m.predict_covariance(p, 23_456_789));
        }
    }

    #[test]
    fn zero_interval_is_identity_and_no_noise() {
        let m = ConstantVelocity::new(50.0);
        assert_eq!(m.transition(0), Matrix::<6, 6>::identity());
        assert_eq!(m.process_noise(0), Matrix::<6, 6>::zeros());
    }
}
