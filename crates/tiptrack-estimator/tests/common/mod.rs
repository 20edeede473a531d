//! Helpers shared by the estimator's integration tests.

use tiptrack_estimator::Sample;

/// A pose with identity rotation at `p` (mm).
pub fn pose(p: [f64; 3]) -> Sample {
    Sample::Pose { matrix: [[1.0, 0.0, 0.0, p[0]], [0.0, 1.0, 0.0, p[1]], [0.0, 0.0, 1.0, p[2]], [0.0, 0.0, 0.0, 1.0]] }
}

/// Uniform in [-1, 1), deterministic in (k, axis) (noise without a random-number crate).
pub fn uniform(k: u64, axis: u64) -> f64 {
    let mut x = (k * 3 + axis + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    x ^= x >> 31;
    x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x ^= x >> 27;
    (x >> 11) as f64 / (1u64 << 52) as f64 - 1.0
}
