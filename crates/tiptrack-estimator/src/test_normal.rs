//! Deterministic N(0, 1) for the tests (xorshift64* and Box–Muller): they need no random crate.

use nalgebra::Vector3;

pub(crate) struct Normal(pub(crate) u64);

impl Normal {
    pub(crate) fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        ((self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    pub(crate) fn next(&mut self) -> f64 {
        (-2.0 * self.uniform().ln()).sqrt() * (std::f64::consts::TAU * self.uniform()).cos()
    }

    pub(crate) fn vec3(&mut self, sd: f64) -> Vector3<f64> {
        Vector3::new(self.next(), self.next(), self.next()) * sd
    }
}
