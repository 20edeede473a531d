//! Native benchmark loops for `tiptrack bench` (the `tiptrack-native` rows): the same model as
//! the Python cases, run entirely in Rust. Timed in blocks to keep the clock's cost out.

use pyo3::prelude::*;
use std::hint::black_box;
use std::time::Instant;
use tiptrack_core::filters::{Imm, KalmanFilter, ModeTransition, SigmaPoints, UnscentedKalmanFilter};
use tiptrack_core::models::{ConstantVelocity, MotionModel, Position};
use tiptrack_core::fusion::{FusionCenter, FusionCenterConfig, FusionSchedule, Method, Pipeline, SensorEvent};
use tiptrack_core::local_tracker::{LocalTracker, LocalTrackerConfig};
use tiptrack_core::{Clock, Matrix, Vector};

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

/// Runs `case` ("kf_cv3d", "ukf_cv3d", "imm2_cv3d", "fuse3", "replay_events") natively; returns
/// per-cycle ns per block. "kf_cv3d_state" is no timing: the kf_cv3d loop run once over the first
/// `BLOCK * blocks` measurements, returning the final x (6) then P (36, row-major), for checking
/// the C yardstick (python/tiptrack/bench_c/kf6.c) against it.
#[pyfunction]
pub fn bench_native(case: &str, blocks: usize) -> PyResult<Vec<f64>> {
    let model = ConstantVelocity::new(0.5);
    let h = Position::matrix::<6>();
    let r = Matrix::<3, 3>::identity() * 0.01;
    match case {
        "kf_cv3d_state" => {
            let mut kf = KalmanFilter::new(Vector::<6>::zeros(), p0());
            for z in &measurements(BLOCK * blocks) {
                kf.predict_model(&model, DT_NS);
                kf.update_position(z, &r).map_err(|e| crate::errors::ConfigError::new_err(e.to_string()))?;
            }
            let mut out: Vec<f64> = kf.x.iter().copied().collect();
            out.extend((0..36).map(|k| kf.p[(k / 6, k % 6)]));
            Ok(out)
        }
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
                black_box(imm.predict(DT_NS).ok());
                black_box(imm.update(z, &h, &r).ok());
            }))
        }
        "fuse3" => {
            // One optimal fusion of three asynchronous tracks (exact cross-covariances) per cycle.
            let (mut pipeline, events) = fusion_pipeline(3_000);
            let mut schedule = FusionSchedule::new(FUSION_PERIOD_NS);
            schedule.feed(&mut pipeline, &events, Method::Optimal, |_| {});
            let t = events.last().map_or(0, |e| e.arrival_ns);
            Ok(timed(blocks, |_| {
                black_box(pipeline.center.fuse(black_box(t)).ok());
            }))
        }
        "replay_events" => {
            // One sensor event per cycle through its local tracker and the fusion center, with the
            // optimal fusion every 20 ms on the way (about 0.4 fusions per event).
            let n = BLOCK * (blocks.max(1) + 4);
            let (mut pipeline, events) = fusion_pipeline(n);
            let mut schedule = FusionSchedule::new(FUSION_PERIOD_NS);
            let mut k = 0;
            Ok(timed(blocks, |_| {
                black_box(schedule.feed(&mut pipeline, &events[k..k + 1], Method::Optimal, |f| {
                    black_box(f);
                }));
                k += 1;
            }))
        }
        other => Err(crate::errors::ConfigError::new_err(format!("unknown native bench case {other:?}"))),
    }
}

// --- fusion (issue 3) ---------------------------------------------------------------------------

const FUSION_PERIOD_NS: i64 = 20_000_000;

/// The issue-3 stream: optical 60 Hz, EM 40 Hz, ultrasound 20 Hz on their own clocks, arrival
/// delays 5–120 ms (FIFO per sensor), in arrival order; and the trackers + center for it.
fn fusion_pipeline(n_events: usize) -> (Pipeline<6>, Vec<SensorEvent>) {
    let q = 200.0;
    let sensors: [(i64, i64, f64); 3] = [(16_666_667, 3_000_000, 0.25), (25_000_000, -47_000_123, 0.6), (50_000_000, 1_234_567_891, 0.8)];
    let mut s: u64 = 0x2545_F491_4F6C_DD1D;
    let mut uniform = || {
        s = s.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let duration_ns = (n_events as f64 / 120.0 * 1e9) as i64 + 200_000_000;
    let mut events = Vec::with_capacity(n_events + 64);
    for (i, &(period, offset, sigma)) in sensors.iter().enumerate() {
        let mut fifo = i64::MIN;
        let mut t = 1 + (uniform() * period as f64) as i64;
        while t < duration_ns {
            let ts = t as f64 * 1e-9;
            let z = Vector::<3>::new(50.0 * ts.sin(), 30.0 * (0.7 * ts).cos(), 10.0 * ts).add_scalar(sigma * (uniform() - 0.5));
            let arrival = (t + (5.0e6 + 115.0e6 * uniform()) as i64).max(fifo);
            fifo = arrival;
            events.push(SensorEvent { sensor: i, t_sensor_ns: t + offset, z, r: None, arrival_ns: arrival });
            t += period;
        }
    }
    events.sort_by_key(|e| (e.arrival_ns, e.sensor));
    events.truncate(n_events);
    let trackers = sensors
        .iter()
        .enumerate()
        .map(|(i, &(_, offset, sigma))| {
            let cfg = LocalTrackerConfig {
                sensor: format!("s{i}"),
                clock: Clock::with_offset(offset),
                r: Matrix::<3, 3>::identity() * (sigma * sigma),
                init_derivative_var: [2500.0, 2500.0],
            };
            LocalTracker::new(cfg, Box::new(ConstantVelocity::new(q))).expect("valid tracker")
        })
        .collect();
    let cfg = FusionCenterConfig { sensors: 3, window_ns: 150_000_000, future_tolerance_ns: 1_000_000 };
    let center = FusionCenter::new(cfg, Box::new(ConstantVelocity::new(q))).expect("valid center");
    (Pipeline::new(trackers, center, None), events)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(bench_native, m)?)?;
    m.add_function(wrap_pyfunction!(estimator_replay_bench, m)?)?;
    Ok(())
}

/// The one estimator over a simulated session, as `serve --replay` runs it without the transport:
/// every input of `scenario` (seed 1, `seconds` long) in arrival order through
/// tiptrack_estimator::Estimator with method `method`, an output every 1/60 s on the way.
/// Returns (µs per input, the median over `repeats` passes; the p99 of one input's own time,
/// the outputs due before it included, in one more pass) and a note with inputs/s. Two minutes
/// by default: the distortion map reaches its capacity after about one, and what a point costs
/// then is what a live session pays (30 s showed a quarter of it).
#[pyfunction]
#[pyo3(signature = (method, scenario="or-hard", seconds=120.0, repeats=5))]
pub fn estimator_replay_bench(method: &str, scenario: &str, seconds: f64, repeats: usize) -> PyResult<(f64, f64, String)> {
    let bad = |e: String| crate::errors::ConfigError::new_err(e);
    let mut sc = tiptrack_sim::Scenario::builtin(scenario).map_err(|e| bad(e.to_string()))?;
    sc.duration_s = seconds;
    let rec = tiptrack_sim::simulate(&sc, 1);
    let mut config = tiptrack_eval::view::config_for(&rec);
    config.method = tiptrack_estimator::Method::parse(method).map_err(|e| bad(e.to_string()))?;
    let inputs = tiptrack_eval::view::inputs(&rec, &config);
    let period = 1_000_000_000 / 60;
    let mut per_input = Vec::new();
    for _ in 0..repeats.max(1) {
        let mut est = tiptrack_estimator::Estimator::new(&config).map_err(|e| bad(e.to_string()))?;
        let t0 = Instant::now();
        tiptrack_eval::view::drive(&mut est, &inputs, period, None);
        per_input.push(t0.elapsed().as_nanos() as f64 * 1e-3 / inputs.len().max(1) as f64);
    }
    // One more pass times every input on its own (for the tail).
    let mut each = Vec::with_capacity(inputs.len());
    let mut est = tiptrack_estimator::Estimator::new(&config).map_err(|e| bad(e.to_string()))?;
    tiptrack_eval::view::drive(&mut est, &inputs, period, Some(&mut each));
    per_input.sort_by(f64::total_cmp);
    each.sort_by(f64::total_cmp);
    let med = per_input[per_input.len() / 2];
    let p99 = each.get((each.len().max(1) - 1) * 99 / 100).copied().unwrap_or(f64::NAN);
    let note = format!(
        "the one estimator, method {method}, over {scenario} ({seconds:.0} s, {} inputs, outputs at 60 Hz), no transport; {:.0} inputs/s (median of {repeats}); p99 = one input's own time",
        inputs.len(),
        1e6 / med
    );
    Ok((med, p99, note))
}
