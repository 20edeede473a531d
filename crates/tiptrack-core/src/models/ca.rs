//! Constant acceleration with continuous white-noise jerk (Bar-Shalom, Li & Kirubarajan 2001, §6.2.3).

use super::{kron_i3, MotionModel};
use crate::time::seconds;
use crate::{Matrix, Nanos};

/// CA model; `q` is the jerk noise spectral density in mm²/s⁵ (per axis).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConstantAcceleration {
    pub q: f64,
}

impl ConstantAcceleration {
    pub fn new(q: f64) -> Self {
        Self { q }
    }
}

impl MotionModel<9> for ConstantAcceleration {
    fn transition(&self, dt_ns: Nanos) -> Matrix<9, 9> {
        let t = seconds(dt_ns);
        kron_i3::<3, 9>(&[[1.0, t, t * t / 2.0], [0.0, 1.0, t], [0.0, 0.0, 1.0]])
    }

    fn process_noise(&self, dt_ns: Nanos) -> Matrix<9, 9> {
        let t = seconds(dt_ns);
        let p = |k: i32| t.powi(k);
        let q = self.q;
        kron_i3::<3, 9>(&[
            [q * p(5) / 20.0, q * p(4) / 8.0, q * p(3) / 6.0],
            [q * p(4) / 8.0, q * p(3) / 3.0, q * p(2) / 2.0],
            [q * p(3) / 6.0, q * p(2) / 2.0, q * t],
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{composition_error, transition_composes};
    use super::*;

    #[test]
    fn q_composes_over_split_intervals() {
        let m = ConstantAcceleration::new(1e4);
        for (a, b) in [(16_666_667, 25_000_000), (1, 3), (0, 10_000_000), (3_000_000_000, 500)] {
            assert!(composition_error(&m, a, b) < 1e-12, "a={a} b={b}");
            assert!(transition_composes(&m, a, b) < 1e-15);
        }
    }

    #[test]
    fn batched_predict_gives_the_same_numbers() {
        let m = ConstantAcceleration::new(1e4);
        let from: Vec<Matrix<9, 9>> = (0..3).map(|s| Matrix::<9, 9>::from_fn(|i, j| ((i * 5 + j * 3 + s) % 7) as f64 - 3.0)).collect();
        let mut to = vec![Matrix::<9, 9>::zeros(); 3];
        m.predict_covariances(&from, &mut to, 23_456_789);
        for (p, got) in from.iter().zip(&to) {
            assert_eq!(*got, m.predict_covariance(p, 23_456_789));
        }
    }
}
