//! Native benchmark loops for `tiptrack bench` (the `tiptrack-native` rows): the same model as
//! the Python cases, run entirely in Rust. Timed in blocks to keep the clock's cost out.

use pyo3::prelude::*;
use std::hint::black_box;
use std::time::Instant;
use tiptrack_core::filters::{Imm, KalmanFilter, ModeTransition, SigmaPoints, UnscentedKalmanFilter};
use tiptrack_core::models::{ConstantVelocity, MotionModel, Position};
use tiptrack_core::{Matrix, Vector};

const DT_NS: i64 = 16_666_667;
const BLOCK: usize = 64;

/// A deterministic wobbly path with ±0.1 mm measurement jitter (no randomness crate needed).
fn measurements(n: usize) -> Vec<Vector<3>> {
    let mut s: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut jitter = || {
        s = s.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.2
    };
    (0..n)
        .map(|k| {
            let t = k as f64 / 60.0;
            Vector::<3>::new(50.0 * t.sin() + jitter(), 30.0 * (0.7 * t).cos() + jitter(), 10.0 * t + jitter())
        })
        .collect()
}

fn p0() -> Matrix<6, 6> {
    Matrix::<6, 6>::from_diagonal(&Vector::<6>::new(1.0, 1.0, 1.0, 100.0, 100.0, 100.0))
}

/// Per-cycle times (ns) of `blocks` blocks of `BLOCK` predict+update cycles.
fn timed(blocks: usize, mut cycle: impl FnMut(&Vector<3>)) -> Vec<f64> {
    let zs = measurements(BLOCK * blocks.max(1));
    for z in zs.iter().take(BLOCK * 4) {
        cycle(z); // warm-up
    }
    zs.chunks(BLOCK)
        .map(|chunk| {
            let t0 = Instant::now();
            for z in chunk {
                cycle(z);
            }
            t0.elapsed().as_nanos() as f64 / chunk.len() as f64
        })
        .collect()
}

/// Runs `case` ("kf_cv3d", "ukf_cv3d", "imm2_cv3d") natively; returns per-cycle ns per block.
#[pyfunction]
pub fn bench_native(case: &str, blocks: usize) -> PyResult<Vec<f64>> {
    let model = ConstantVelocity::new(0.5);
    let h = Position::matrix::<6>();
    let r = Matrix::<3, 3>::identity() * 0.01;
    match case {
        "kf_cv3d" => {
            let mut kf = KalmanFilter::new(Vector::<6>::zeros(), p0());
            Ok(timed(blocks, |z| {
                kf.predict_model(&model, DT_NS);
                black_box(kf.update_position(z, &r).ok());
            }))
        }
        "ukf_cv3d" => {
            let mut ukf = UnscentedKalmanFilter::new(Vector::<6>::zeros(), p0(), SigmaPoints::default()).expect("valid points");
            Ok(timed(blocks, |z| {
                black_box(ukf.predict_model(&model, DT_NS).ok());
                black_box(ukf.update(z, &Position, &r).ok());
            }))
        }
        "imm2_cv3d" => {
            let models: Vec<Box<dyn MotionModel<6>>> = vec![Box::new(ConstantVelocity::new(0.5)), Box::new(ConstantVelocity::new(500.0))];
            let t = ModeTransition::from_sojourn_times(&[2.0, 0.5]).expect("valid");
            let mut imm = Imm::new(Vector::<6>::zeros(), p0(), models, vec![0.9, 0.1], t).expect("valid");
            Ok(timed(blocks, |z| {
                imm.predict(DT_NS);
                black_box(imm.update(z, &h, &r).ok());
            }))
        }
        other => Err(crate::errors::ConfigError::new_err(format!("unknown native bench case {other:?}"))),
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(bench_native, m)?)?;
    Ok(())
}
