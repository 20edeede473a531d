//! Runs N constant-velocity KF cycles (predict + 3-D position update), for instruction counting:
//! `valgrind --tool=callgrind target/release/examples/kf_cycles 100000`.
//!
//! The loop of the native `kf_cv3d` bench case (crates/tiptrack-py/src/bench.rs: q = 0.5, 1/60 s,
//! R = 0.01 I, P0 = diag(1, 1, 1, 100, 100, 100), the update record kept). The measurements are a
//! circle made by rotating a vector by a fixed angle each cycle (eight flops, no sin/cos calls),
//! so nearly every instruction counted is the filter's: divide the total by N.

use std::hint::black_box;
use tiptrack_core::filters::KalmanFilter;
use tiptrack_core::models::ConstantVelocity;
use tiptrack_core::{Matrix, Vector};

fn main() {
    let n: usize = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(1_000_000);
    let model = ConstantVelocity::new(0.5);
    let r = Matrix::<3, 3>::identity() * 0.01;
    let p0 = Matrix::<6, 6>::from_diagonal(&Vector::<6>::new(1.0, 1.0, 1.0, 100.0, 100.0, 100.0));
    let mut kf = KalmanFilter::new(Vector::<6>::zeros(), p0);
    let (ca, sa) = ((1.0f64 / 60.0).cos(), (1.0f64 / 60.0).sin());
    let (mut c, mut s) = (1.0f64, 0.0f64);
    let t0 = std::time::Instant::now();
    for k in 0..n {
        (c, s) = (c * ca - s * sa, s * ca + c * sa);
        let z = Vector::<3>::new(50.0 * s, 30.0 * c, k as f64 / 6.0);
        kf.predict_model(&model, 16_666_667);
        black_box(kf.update_position(&z, &r).ok());
    }
    println!("{:.1} ns/cycle, x = {:.3}", t0.elapsed().as_nanos() as f64 / n as f64, kf.x[0]);
}
