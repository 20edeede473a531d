//! Runs N constant-velocity KF cycles (predict + 3-D position update), for instruction counting:
//! `valgrind --tool=callgrind target/release/examples/kf_cycles 100000`.

use tiptrack_core::filters::KalmanFilter;
use tiptrack_core::models::ConstantVelocity;
use tiptrack_core::{Matrix, Vector};

fn main() {
    let n: usize = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(1_000_000);
    let model = ConstantVelocity::new(0.5);
    let r = Matrix::<3, 3>::identity() * 0.01;
    let mut kf = KalmanFilter::new(Vector::<6>::zeros(), Matrix::<6, 6>::identity());
    let t0 = std::time::Instant::now();
    for k in 0..n {
        let t = k as f64 / 60.0;
        kf.predict_model(&model, 16_666_667);
        let z = Vector::<3>::new(50.0 * t.sin(), 30.0 * t.cos(), 10.0 * t);
        std::hint::black_box(kf.update_position(&z, &r).ok());
    }
    println!("{:.1} ns/cycle, x = {:.3}", t0.elapsed().as_nanos() as f64 / n as f64, kf.x[0]);
}
