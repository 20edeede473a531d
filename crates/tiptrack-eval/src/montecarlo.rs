//! Monte Carlo: runs seeds S, S+1, …, S+N−1 of a scenario (simulation, then every method) on K
//! worker threads. Each run is a pure function of its seed and the results are combined in seed
//! order, so the numbers do not depend on K.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;

use tiptrack_core::Nanos;
use tiptrack_sim::{simulate, Recording, Scenario};

use crate::clock_scores::{self, ClockScore, ClockSummary};
use crate::error::EvalError;
use crate::methods::{self, MethodName, Options};
use tiptrack_estimator::estimator::INIT_VELOCITY_VAR;
use crate::metrics::{self, Scored, Summary};
use crate::track::TipTrack;

#[derive(Debug, Clone)]
pub struct Config {
    pub scenario: Scenario,
    pub runs: usize,
    pub seed: u64,
    pub workers: usize,
    pub options: Options,
    /// `None`: every method the scenario has the sensors for.
    pub methods: Option<Vec<MethodName>>,
    pub warmup_ns: Nanos,
    /// Keep the first run's recording and tracks (for plots).
    pub keep_first: bool,
    /// With `tiptrack` among the methods, also the yardstick `oracle` (view::oracle: `tiptrack`
    /// given the true EM distortion at every coil), reported after it.
    pub oracle: bool,
}

impl Config {
    pub fn new(scenario: Scenario, runs: usize, seed: u64) -> Config {
        Config { scenario, runs, seed, workers: 1, options: Options::default(), methods: None, warmup_ns: metrics::WARMUP_NS, keep_first: false, oracle: true }
    }
}

/// One method over all runs.
#[derive(Debug, Clone)]
pub struct MethodResult {
    /// The estimator's method (`tiptrack` for the oracle).
    pub method: MethodName,
    /// Its name in reports: the method's, or `oracle`.
    pub name: &'static str,
    pub summary: Summary,
    /// Average position NEES over runs at each output time.
    pub anees_over_time: Vec<(Nanos, f64)>,
    /// Every scored error (all runs, in seed then time order), mm.
    pub errors_mm: Vec<f64>,
    /// Refused inputs over all runs.
    pub rejected: u64,
}

#[derive(Debug)]
pub struct MonteCarlo {
    pub scenario: String,
    pub runs: usize,
    pub seed: u64,
    pub methods: Vec<MethodResult>,
    /// RMS over runs and times of √tr(position PCRLB), the linear-Gaussian scenarios only.
    pub pcrlb_rmse_mm: Option<f64>,
    /// The first run's recording and tracks, if asked for.
    pub first: Option<(Recording, Vec<TipTrack>)>,
    /// With online clocks and a fusion method: each clock found, against the truth, over runs.
    pub clocks: Vec<ClockSummary>,
}

/// What one run gives the Monte Carlo (`run_one`), to be pooled by `combine` with the others —
/// on this machine's threads (`run`) or wherever the runs were made (a Dask cluster).
#[derive(Debug, Clone)]
pub struct RunResult {
    pub clocks: Vec<ClockScore>,
    /// Per row of `rows` (the methods, then the oracle if run), in that order.
    pub scored: Vec<Scored>,
    pub rejected: Vec<u64>,
    /// Σ tr(P_pcrlb position) and the count of times, when linear.
    pub pcrlb: Option<(f64, usize)>,
    pub first: Option<(Recording, Vec<TipTrack>)>,
}

/// Whether `rec` is the linear-Gaussian case whose PCRLB is computed: a CV point seen by position
/// (and acoustic) sensors.
pub fn is_linear(rec: &Recording) -> bool {
    rec.header.scenario.motion.model == tiptrack_sim::scenario::MotionModel::Point
        && rec.header.devices.iter().all(|d| d.kind == "position" || d.kind == "acoustic")
}

/// Truth: the prior variance of the speed-of-sound scale the session drew from (its σ², about 1).
pub fn scale_var(rec: &Recording) -> f64 {
    rec.header.scenario.sensors.acoustic.first().map_or(1.0, |a| a.speed_of_sound_error.powi(2)).max(1e-12)
}

/// Whether the oracle row is run: asked for, with `tiptrack` among the methods.
fn with_oracle(cfg: &Config, methods: &[MethodName]) -> bool {
    cfg.oracle && methods.contains(&MethodName::Tiptrack)
}

/// Run `k` (seed `cfg.seed + k`) of the Monte Carlo with `methods` (from [`methods_for`]).
pub fn run_one(cfg: &Config, methods: &[MethodName], k: usize) -> Result<RunResult, EvalError> {
    let rec = simulate(&cfg.scenario, cfg.seed.wrapping_add(k as u64));
    let tracks = methods::run(&rec, methods, &cfg.options)?;
    let mut scored = tracks.iter().map(|t| Scored::new(t, &rec.truth, cfg.warmup_ns)).collect::<Vec<_>>();
    let mut rejected: Vec<u64> = tracks.iter().map(|t| t.rejected).collect();
    if with_oracle(cfg, methods) {
        let o = methods::run(&crate::view::oracle(&rec), &[MethodName::Tiptrack], &cfg.options)?.remove(0);
        scored.push(Scored::new(&o, &rec.truth, cfg.warmup_ns));
        rejected.push(o.rejected);
    }
    let pcrlb = if is_linear(&rec) {
        // The bound is the true model's (its q and noise), whatever the estimators were told.
        let truth = Options { matched: true, ..cfg.options.clone() };
        let sensors = methods::measurements(&rec, &truth)?;
        let times: Vec<Nanos> = scored.first().map(|s| s.t_ns.clone()).unwrap_or_default();
        let ranges = metrics::range_information(&rec, &sensors.sensors);
        let b = metrics::pcrlb(&sensors, &ranges, &times, truth.config_for(&rec).process_noise, INIT_VELOCITY_VAR, scale_var(&rec));
        let traces: Vec<f64> = b.iter().flatten().map(|p| p.fixed_view::<3, 3>(0, 0).trace()).collect();
        Some((traces.iter().sum(), traces.len()))
    } else {
        None
    };
    // Every fusion method sees the same clocks: score the first that reports any.
    let clocks = tracks.iter().find(|t| !t.clocks_found.is_empty()).map_or_else(Vec::new, |t| clock_scores::score(&rec, &t.clocks_found));
    let first = (cfg.keep_first && k == 0).then_some((rec, tracks));
    Ok(RunResult { clocks, scored, rejected, pcrlb, first })
}

/// The methods a Monte Carlo of `cfg` runs (the configured ones, else every one the scenario has
/// the sensors for), after checking the configuration.
pub fn methods_for(cfg: &Config) -> Result<Vec<MethodName>, EvalError> {
    if cfg.runs == 0 {
        return Err(EvalError::BadOption { name: "runs", value: "0".into(), why: "needs at least one run" });
    }
    cfg.scenario.validate()?;
    // Which devices a recording has depends only on the scenario: a short run tells.
    let mut probe = cfg.scenario.clone();
    probe.duration_s = probe.duration_s.min(0.5);
    let applicable = methods::applicable(&simulate(&probe, cfg.seed));
    match &cfg.methods {
        None => Ok(applicable),
        Some(m) if m.is_empty() => Err(EvalError::BadOption { name: "methods", value: "[]".into(), why: "name at least one method" }),
        Some(m) => match m.iter().find(|x| !applicable.contains(x)) {
            Some(x) => Err(EvalError::BadOption {
                name: "methods",
                value: format!("{} (scenario {:?} can run {})", x.name(), cfg.scenario.name, applicable.iter().map(|a| a.name()).collect::<Vec<_>>().join(", ")),
                why: "the scenario has not the sensors this method needs",
            }),
            None => Ok(m.clone()),
        },
    }
}

/// The rows of the table for `methods`: each method, then the oracle if it is run.
pub fn rows(cfg: &Config, methods: &[MethodName]) -> Vec<(MethodName, &'static str)> {
    let mut rows: Vec<(MethodName, &'static str)> = methods.iter().map(|m| (*m, m.name())).collect();
    if with_oracle(cfg, methods) {
        rows.push((MethodName::Tiptrack, "oracle"));
    }
    rows
}

/// Runs the Monte Carlo. `progress(done, total)` is called from the workers after each run.
pub fn run(cfg: &Config, progress: &(dyn Fn(usize, usize) + Sync)) -> Result<MonteCarlo, EvalError> {
    if cfg.workers == 0 {
        return Err(EvalError::BadOption { name: "workers", value: "0".into(), why: "needs at least one worker" });
    }
    let methods = methods_for(cfg)?;
    let slots: Vec<Mutex<Option<Result<RunResult, EvalError>>>> = (0..cfg.runs).map(|_| Mutex::new(None)).collect();
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    std::thread::scope(|s| {
        for _ in 0..cfg.workers.min(cfg.runs) {
            s.spawn(|| loop {
                let k = next.fetch_add(1, Ordering::Relaxed);
                if k >= cfg.runs || failed.load(Ordering::Relaxed) {
                    break;
                }
                let r = run_one(cfg, &methods, k);
                failed.fetch_or(r.is_err(), Ordering::Relaxed);
                *slots[k].lock().expect("no worker panics holding a slot") = Some(r);
                progress(done.fetch_add(1, Ordering::Relaxed) + 1, cfg.runs);
            });
        }
    });
    let mut results = Vec::with_capacity(cfg.runs);
    for slot in slots {
        match slot.into_inner().expect("no worker panics holding a slot") {
            Some(Ok(r)) => results.push(r),
            Some(Err(e)) => return Err(e),
            None => {} // not run because another run failed; that error is returned above
        }
    }
    combine(cfg, &methods, results)
}

/// Pools the runs `results` (run k at index k, k = 0 … cfg.runs − 1) into the Monte Carlo's
/// summary: the same numbers whichever machine made each run, and in whatever order they came.
pub fn combine(cfg: &Config, methods: &[MethodName], mut results: Vec<RunResult>) -> Result<MonteCarlo, EvalError> {
    let rows = rows(cfg, methods);
    if results.len() != cfg.runs || results.iter().any(|r| r.scored.len() != rows.len() || r.rejected.len() != rows.len()) {
        return Err(EvalError::BadOption {
            name: "runs",
            value: results.len().to_string(),
            why: "the runs to combine must be the configured number, each with a track per row",
        });
    }
    let out_methods = rows
        .iter()
        .enumerate()
        .map(|(m, &(method, name))| {
            let scored: Vec<Scored> = results.iter().map(|r| r.scored[m].clone()).collect();
            MethodResult {
                method,
                name,
                summary: metrics::summarize(&scored),
                anees_over_time: metrics::nees_over_time(&scored),
                errors_mm: scored.iter().flat_map(|s| s.err_mm.iter().copied()).collect(),
                rejected: results.iter().map(|r| r.rejected[m]).sum(),
            }
        })
        .collect();
    let pcrlb_rmse_mm = results.iter().map(|r| r.pcrlb).collect::<Option<Vec<_>>>().map(|v| {
        let (s, n) = v.iter().fold((0.0, 0), |(a, b), (s, n)| (a + s, b + n));
        (s / n as f64).sqrt()
    });
    let first = results.first_mut().and_then(|r| r.first.take());
    let clocks = clock_scores::summarize(&results.iter().map(|r| r.clocks.clone()).collect::<Vec<_>>());
    Ok(MonteCarlo { scenario: cfg.scenario.name.clone(), runs: cfg.runs, seed: cfg.seed, methods: out_methods, pcrlb_rmse_mm, first, clocks })
}
