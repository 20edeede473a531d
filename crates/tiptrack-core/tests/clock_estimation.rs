//! Online clock estimation on a synthetic operating-room stream like the simulator's: a tip
//! moving in minimum-jerk segments at 1–5 cm/s with pauses, a 60 Hz optical reference, a 40 Hz
//! EM sensor whose clock is offset (and drifts), with time-stamp jitter, noise and a smooth
//! spatial distortion of several mm, messages processed in arrival order.

use nalgebra::{Matrix3, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use tiptrack_core::clock_estimation::{ClockEstimator, ClockEstimatorConfig, Outcome};
use tiptrack_core::stats::average_chi2_band;
use tiptrack_core::time::{from_seconds, seconds, Nanos};
use tiptrack_core::{Clock, Vector};

const OPTICAL_SD: f64 = 0.07;
const EM_SD: f64 = 0.15;
const JITTER_MS: f64 = 0.5;

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample::<f64, _>(StandardNormal)
}

/// One axis: hold, minimum-jerk move to a random target, hold, ... from `start_s` on.
struct Axis {
    start: f64,
    moves: Vec<(f64, f64, f64, f64)>, // t0, t1, x0, x1
}

impl Axis {
    fn new(rng: &mut ChaCha8Rng, half_range: f64, start_s: f64, duration_s: f64) -> Self {
        let x0 = rng.random_range(-half_range..half_range);
        let (mut t, mut x, mut moves) = (start_s, x0, Vec::new());
        while t < duration_s {
            let t0 = t + rng.random_range(0.0..1.5);
            let t1 = t0 + rng.random_range(1.0..3.0);
            let x1 = rng.random_range(-half_range..half_range);
            moves.push((t0, t1, x, x1));
            (t, x) = (t1, x1);
        }
        Axis { start: x0, moves }
    }
    fn at(&self, t: f64) -> f64 {
        let k = self.moves.partition_point(|m| m.0 <= t);
        if k == 0 {
            return self.start;
        }
        let (t0, t1, x0, x1) = self.moves[k - 1];
        let s = ((t - t0) / (t1 - t0)).clamp(0.0, 1.0);
        x0 + (x1 - x0) * s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
    }
}

/// A smooth field of size `mm`: a constant of 0.8·mm (registration residual) plus linear and
/// quadratic parts in u = p/50 mm of 0.3·mm and 0.2·mm at |u| = 1.
struct Distortion {
    c: Vector3<f64>,
    a: Matrix3<f64>,
    q: [Matrix3<f64>; 3],
}

impl Distortion {
    fn new(rng: &mut ChaCha8Rng, mm: f64) -> Self {
        let dir = Vector3::from_fn(|_, _| gauss(rng)).normalize();
        let a = Matrix3::from_fn(|_, _| gauss(rng)) * (0.3 * mm / 3.0);
        let mut m = || Matrix3::from_fn(|_, _| gauss(rng)) * (0.2 * mm / 3.0);
        let q = [m(), m(), m()];
        Distortion { c: dir * 0.8 * mm, a, q }
    }
    fn at(&self, p: &Vector3<f64>) -> Vector3<f64> {
        let u = p / 50.0;
        self.c + self.a * u + Vector3::from_fn(|i, _| u.dot(&(self.q[i] * u)))
    }
}

#[derive(Clone, Copy)]
struct Setup {
    offset_ms: f64,
    drift_ppm: f64,
    duration_s: f64,
    /// The tip is still until then.
    motion_from_s: f64,
    distortion_mm: f64,
    /// Optical samples dropped in [start, end) s.
    occlusion: Option<(f64, f64)>,
    /// The EM noise is this many times the σ the estimator is told (EM_SD).
    em_noise_factor: f64,
    /// Probability of a wrong optical pose (a marker swap, a reflection): 10–20 mm off.
    optical_outliers: f64,
}

impl Default for Setup {
    fn default() -> Self {
        Setup { offset_ms: 80.0, drift_ppm: 20.0, duration_s: 20.0, motion_from_s: 0.0, distortion_mm: 5.0, occlusion: None, em_noise_factor: 1.0, optical_outliers: 0.0 }
    }
}

/// The estimate after one EM sample, with the truth at that sample.
#[derive(Debug, Clone, Copy)]
struct Snap {
    t_s: f64,
    outcome: Outcome,
    offset_true_ms: f64,
    offset_ms: f64,
    offset_sd_ms: f64,
    /// NEES of (offset, drift) against the truth.
    nees2: f64,
    converged: bool,
    drift_ppm: f64,
    drift_sd_ppm: f64,
    motion_s: f64,
}

enum Msg {
    Optical(Nanos, Vector<3>),
    Em(Nanos, Vector<3>), // t_sensor, z
}

fn run(seed: u64, s: Setup) -> Vec<Snap> {
    run_with(seed, s, |_| {})
}

fn run_with(seed: u64, s: Setup, tune: impl Fn(&mut tiptrack_core::clock_estimation::OffsetFilterConfig)) -> Vec<Snap> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let axes = [Axis::new(&mut rng, 25.0, s.motion_from_s, s.duration_s), Axis::new(&mut rng, 25.0, s.motion_from_s, s.duration_s), Axis::new(&mut rng, 12.0, s.motion_from_s, s.duration_s)];
    let truth = |t: f64| Vector3::new(axes[0].at(t), axes[1].at(t) + 100.0, axes[2].at(t) - 50.0);
    let field = Distortion::new(&mut rng, s.distortion_mm);
    let clock = Clock { offset_ns: from_seconds(s.offset_ms * 1e-3), drift: s.drift_ppm * 1e-6, epoch_ns: 0 };
    let end = from_seconds(s.duration_s);

    // (arrival, message): optical 15 ms after the instant, EM 30 ms.
    let mut msgs: Vec<(Nanos, Msg)> = Vec::new();
    let period = from_seconds(1.0 / 60.0);
    let mut t = rng.random_range(0..period);
    while t < end {
        let ts = seconds(t);
        let occluded = s.occlusion.is_some_and(|(a, b)| ts >= a && ts < b);
        if !occluded {
            let mut z = truth(ts) + Vector3::from_fn(|_, _| OPTICAL_SD * gauss(&mut rng));
            // Drawn only when asked: the other tests keep their random streams.
            if s.optical_outliers > 0.0 && rng.random_range(0.0..1.0) < s.optical_outliers {
                z += Vector3::from_fn(|_, _| gauss(&mut rng)).normalize() * rng.random_range(10.0..20.0);
            }
            let stamp = t + from_seconds(JITTER_MS * 1e-3 * gauss(&mut rng));
            msgs.push((t + 15_000_000, Msg::Optical(stamp, z)));
        }
        t += period;
    }
    let period = 25_000_000;
    let mut nominal = clock.to_sensor(0) + rng.random_range(0..period);
    loop {
        let t_true = clock.to_reference(nominal);
        if t_true >= end {
            break;
        }
        let p = truth(seconds(t_true));
        let z = p + field.at(&p) + Vector3::from_fn(|_, _| s.em_noise_factor * EM_SD * gauss(&mut rng));
        let stamp = nominal + from_seconds(JITTER_MS * 1e-3 * gauss(&mut rng));
        msgs.push((t_true + 30_000_000, Msg::Em(stamp, z)));
        nominal += period;
    }
    msgs.sort_by_key(|m| m.0);

    let mut cfg = ClockEstimatorConfig::new(&["em"], Matrix3::identity() * EM_SD.powi(2), Matrix3::identity() * OPTICAL_SD.powi(2));
    cfg.sensors[0].1.jitter_ms = JITTER_MS;
    tune(&mut cfg.sensors[0].1);
    let mut clocks = ClockEstimator::new(cfg).unwrap();
    let mut out = Vec::new();
    for (_, m) in msgs {
        match m {
            // Jitter (0.5 ms) never reorders two stamps 16.7 ms apart.
            Msg::Optical(t, z) => clocks.push_reference(t, &z).unwrap(),
            Msg::Em(stamp, z) => {
                clocks.update(0, stamp, &z, None).unwrap();
                let Some(outcome) = clocks.last_outcome(0) else { continue };
                let f = clocks.filter(0).unwrap();
                // The estimate refers to the last sample processed (they wait for the reference).
                let t = f.clock().epoch_ns;
                let offset_true_ms = (clock.to_sensor(t) - t) as f64 * 1e-6;
                let err = nalgebra::Vector2::new(f.offset_ms() - offset_true_ms, (f.drift() - clock.drift) * 1e3);
                let nees2 = err.dot(&(f.clock_covariance().try_inverse().unwrap() * err));
                out.push(Snap {
                    t_s: seconds(t),
                    outcome,
                    offset_true_ms,
                    offset_ms: f.offset_ms(),
                    offset_sd_ms: f.offset_sd_ms(),
                    nees2,
                    converged: f.converged(),
                    drift_ppm: f.drift() * 1e6,
                    drift_sd_ppm: f.drift_sd() * 1e6,
                    motion_s: f.motion_s(),
                });
            }
        }
    }
    out
}

/// The snapshot of the last EM sample at or before `t_s`.
fn at(snaps: &[Snap], t_s: f64) -> Snap {
    snaps[snaps.partition_point(|s| s.t_s <= t_s) - 1]
}

fn err_ms(s: &Snap) -> f64 {
    s.offset_ms - s.offset_true_ms
}

const SEEDS: u64 = 50;

/// ANEES of the offset alone over the seeds at time `t_s`, and the largest |error|/σ.
fn offset_anees(runs: &[Vec<Snap>], t_s: f64) -> (f64, f64) {
    let snaps: Vec<Snap> = runs.iter().map(|r| at(r, t_s)).collect();
    let z: Vec<f64> = snaps.iter().map(|s| err_ms(s) / s.offset_sd_ms).collect();
    (z.iter().map(|z| z * z).sum::<f64>() / z.len() as f64, z.iter().fold(0.0, |m: f64, z| m.max(z.abs())))
}

/// Offset ANEES, largest |e|/σ, worst |e| (ms), mean σ (ms) and mean motion (s) at `t_s`, printed.
fn report(runs: &[Vec<Snap>], t_s: f64) -> (f64, f64) {
    let (lo, hi) = average_chi2_band(runs.len(), 1, 0.95);
    let (anees, zmax) = offset_anees(runs, t_s);
    let n = runs.len() as f64;
    let worst = runs.iter().map(|r| err_ms(&at(r, t_s)).abs()).fold(0.0, f64::max);
    let sd = runs.iter().map(|r| at(r, t_s).offset_sd_ms).sum::<f64>() / n;
    let motion = runs.iter().map(|r| at(r, t_s).motion_s).sum::<f64>() / n;
    eprintln!("t = {t_s} s (motion {motion:.1} s): offset ANEES {anees:.3} (band [{lo:.3}, {hi:.3}]), max |e|/σ {zmax:.2}, worst |e| {worst:.2} ms, mean σ {sd:.2} ms");
    (anees, zmax)
}

/// Offset ANEES in the two-sided 95 % band and every error within 4σ at 5, 10 and 20 s, and
/// every run converged (σ ≤ 2 ms) at 20 s.
fn assert_honest_and_converged(runs: &[Vec<Snap>]) {
    let (lo, hi) = average_chi2_band(runs.len(), 1, 0.95);
    for t in [5.0, 10.0, 20.0] {
        let (anees, zmax) = report(runs, t);
        assert!((lo..=hi).contains(&anees), "offset ANEES {anees} at {t} s outside [{lo}, {hi}]");
        assert!(zmax < 4.0, "an error of {zmax} σ at {t} s");
    }
    let converged = runs.iter().filter(|r| r.last().unwrap().converged).count();
    assert_eq!(converged, runs.len(), "{converged} of {} converged after 20 s", runs.len());
}

/// 80 ms offset, 20 ppm drift, 5 mm distortion, 50 seeds, started at 0 ± 100 ms: the stated 1σ
/// is honest (offset ANEES in the two-sided 95 % band) from 5 s on, and every run has
/// converged (σ ≤ 2 ms) at 20 s with (offset, drift) honest too.
#[test]
fn finds_80_ms_with_an_honest_sigma() {
    let runs: Vec<Vec<Snap>> = (0..SEEDS).map(|seed| run(seed, Setup::default())).collect();
    assert_honest_and_converged(&runs);
    let (lo2, hi2) = average_chi2_band(SEEDS as usize, 2, 0.95);
    let anees2 = runs.iter().map(|r| r.last().unwrap().nees2).sum::<f64>() / SEEDS as f64;
    eprintln!("(offset, drift) ANEES at 20 s: {anees2:.3} (band [{lo2:.3}, {hi2:.3}])");
    assert!((lo2..=hi2).contains(&anees2), "(offset, drift) ANEES {anees2} outside [{lo2}, {hi2}]");
}

/// EM noise 4× what the datasheet says (a coil at the edge of the volume, cautery): the samples
/// say less than the stated R claims, and the bank of offset hypotheses weighs them at the
/// dispersion it sees (NIS̄/3, quasi-likelihood), so its σ stays honest through the first moves.
/// Weighed at face value, 50 seeds at 2 s: offset ANEES 15.4, a run 197 ms (13 σ) off.
#[test]
fn noise_beyond_the_datasheet_does_not_make_the_offset_overconfident() {
    let setup = Setup { em_noise_factor: 4.0, ..Setup::default() };
    let runs: Vec<Vec<Snap>> = (0..SEEDS).map(|seed| run(seed, setup)).collect();
    let (_, hi) = average_chi2_band(SEEDS as usize, 1, 0.95);
    for t in [2.0, 5.0, 10.0] {
        let (anees, _) = report(&runs, t);
        assert!(anees <= hi, "offset ANEES {anees} at {t} s above {hi}");
    }
}

/// One optical frame in 100 a wrong pose 10–20 mm off (a marker swap, a reflection; the
/// simulated OR has 1 in 500): the reference fit leaves each out, and the offset stays honest.
/// Fitted, each became a ±60–80 mm/s velocity that every offset hypothesis read at once.
#[test]
fn wrong_optical_poses_do_not_move_the_clock() {
    let setup = Setup { optical_outliers: 0.01, ..Setup::default() };
    let runs: Vec<Vec<Snap>> = (0..SEEDS).map(|seed| run(seed, setup)).collect();
    assert_honest_and_converged(&runs);
}

/// A 50 ppm drift over 120 s (over 30 s its σ is still ~50 ppm: 1.5 ms against a σ of 1 ms): the drift is found with an honest σ (drift ANEES in band, every
/// error within 4σ, and σ small enough to tell 50 ppm from none).
#[test]
fn recovers_a_50_ppm_drift() {
    let setup = Setup { drift_ppm: 50.0, duration_s: 120.0, ..Setup::default() };
    let runs: Vec<Vec<Snap>> = (0..SEEDS).map(|seed| run(seed, setup)).collect();
    let (lo, hi) = average_chi2_band(SEEDS as usize, 1, 0.95);
    let ends: Vec<Snap> = runs.iter().map(|r| *r.last().unwrap()).collect();
    let z: Vec<f64> = ends.iter().map(|s| (s.drift_ppm - 50.0) / s.drift_sd_ppm).collect();
    let anees = z.iter().map(|z| z * z).sum::<f64>() / SEEDS as f64;
    let zmax = z.iter().fold(0.0, |m: f64, z| m.max(z.abs()));
    let sd = ends.iter().map(|s| s.drift_sd_ppm).sum::<f64>() / SEEDS as f64;
    let worst = ends.iter().map(|s| (s.drift_ppm - 50.0).abs()).fold(0.0, f64::max);
    eprintln!("50 ppm at 120 s: drift ANEES {anees:.3} (band [{lo:.3}, {hi:.3}]), max |e|/σ {zmax:.2}, worst |e| {worst:.1} ppm, mean σ {sd:.1} ppm");
    assert!((lo..=hi).contains(&anees), "drift ANEES {anees} outside [{lo}, {hi}]");
    assert!(zmax < 4.0, "a drift error of {zmax} σ");
    assert!(sd < 50.0 / 4.0, "drift σ {sd} ppm cannot tell 50 ppm from 0");
    let (anees_offset, zmax_offset) = report(&runs, 120.0);
    assert!((lo..=hi).contains(&anees_offset) && zmax_offset < 4.0, "offset with 50 ppm: ANEES {anees_offset}, max {zmax_offset} σ");
}

/// Still for 8 s: the offset sd never shrinks and nothing converges; then motion brings it down.
/// "Still" ends where the reference's velocity fit (±100 ms at 60 Hz, reference.rs) first
/// reaches the motion: from there on the reference is seen moving.
#[test]
fn no_false_convergence_while_still() {
    for seed in 0..5 {
        let r = run(seed, Setup { motion_from_s: 8.0, duration_s: 20.0, ..Setup::default() });
        let still: Vec<&Snap> = r.iter().filter(|s| s.t_s < 8.0 - 0.1).collect();
        assert!(still.len() > 200);
        for w in still.windows(2) {
            assert!(w[1].offset_sd_ms >= w[0].offset_sd_ms, "sd shrank while still at {:.3} s: {} -> {}", w[1].t_s, w[0].offset_sd_ms, w[1].offset_sd_ms);
            assert!(!w[1].converged);
        }
        assert!(still.iter().all(|s| matches!(s.outcome, Outcome::Still { .. } | Outcome::Gated { .. })));
        let end = r.last().unwrap();
        assert!(end.offset_sd_ms < 0.2 * still.last().unwrap().offset_sd_ms, "motion did not inform: sd {}", end.offset_sd_ms);
    }
}

/// A 2 s optical occlusion in mid-run: no updates then, the sd grows, and the estimate stays honest.
#[test]
fn reference_occlusion_of_2_s() {
    for seed in 0..5 {
        let r = run(seed, Setup { occlusion: Some((12.0, 14.0)), ..Setup::default() });
        let inside: Vec<&Snap> = r.iter().filter(|s| s.t_s > 12.1 && s.t_s < 13.9).collect();
        assert!(inside.len() > 50 && inside.iter().all(|s| s.outcome == Outcome::NoReference));
        for w in inside.windows(2) {
            assert!(w[1].offset_sd_ms >= w[0].offset_sd_ms);
        }
        let end = r.last().unwrap();
        assert!((err_ms(end) / end.offset_sd_ms).abs() < 4.0, "seed {seed}: error {} ms, sd {}", err_ms(end), end.offset_sd_ms);
    }
}

#[test]
fn bad_input_is_refused_and_changes_nothing() {
    let r = Matrix3::identity() * 0.02;
    let mut c = ClockEstimator::new(ClockEstimatorConfig::new(&["em"], r, r)).unwrap();
    c.update(0, 1_000, &Vector::<3>::zeros(), None).unwrap();
    assert!(matches!(c.update(1, 2_000, &Vector::<3>::zeros(), None), Err(tiptrack_core::clock_estimation::ClockError::UnknownSensor { index: 1, count: 1 })));
    assert!(matches!(c.update(0, 1_000, &Vector::<3>::zeros(), None), Err(tiptrack_core::clock_estimation::ClockError::TimeNotIncreasing { .. })));
    assert!(matches!(c.update(0, 3_000, &Vector::<3>::new(f64::NAN, 0.0, 0.0), None), Err(tiptrack_core::clock_estimation::ClockError::NonFinite { .. })));
    let npd = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, 1.0));
    assert!(matches!(c.update(0, 3_000, &Vector::<3>::zeros(), Some(&npd)), Err(tiptrack_core::clock_estimation::ClockError::BadCovariance { .. })));
    c.push_reference(10, &Vector::<3>::zeros()).unwrap();
    assert!(c.push_reference(10, &Vector::<3>::zeros()).is_err());
    assert_eq!(c.estimate(0).unwrap().pending, 1);
    c.update(0, 3_000, &Vector::<3>::zeros(), None).unwrap();
}


/// Before any sample a sensor's time is mapped with the prior's σ, whatever the stamps' epoch:
/// PLUS stamps in UTC (~1.8e18 ns) must not become 57 years of 100 ppm drift (σ of days).
#[test]
fn before_any_sample_the_timing_sigma_is_the_priors_whatever_the_epoch() {
    let cfg = ClockEstimatorConfig::new(&["em"], Matrix3::identity() * 0.1, Matrix3::identity() * 0.1);
    let e = ClockEstimator::new(cfg).unwrap();
    let near_zero = e.to_reference(0, 1_000_000_000).unwrap();
    let utc = e.to_reference(0, 1_798_000_000_000_000_000).unwrap();
    assert!(utc.sd_ns < 1e9, "σ {} s at a UTC stamp", utc.sd_ns * 1e-9);
    assert!((utc.sd_ns - near_zero.sd_ns).abs() < 1e6, "{} vs {} ns: no epoch to drift from", utc.sd_ns, near_zero.sd_ns);
}
