//! The clocks found online against the scenario's true clocks: the offset error at the
//! estimate's epoch and the drift error, each normalised by the σ stated (NEES, 1 dof), per run
//! and pooled over runs with the 95 % χ² band of the average.

use tiptrack_core::stats::average_chi2_band;
use tiptrack_sim::Recording;

use crate::metrics::CONFIDENCE;
use crate::track::FoundClock;

/// Seconds of motion within which a clock should have converged (issue 13: 10 s).
pub const QUICK_MOTION_S: f64 = 10.0;

/// One found clock against the truth.
#[derive(Debug, Clone, PartialEq)]
pub struct ClockScore {
    pub sensor: String,
    pub offset_err_ms: f64,
    pub offset_sd_ms: f64,
    pub drift_err_ppm: f64,
    pub drift_sd_ppm: f64,
    pub converged: bool,
    /// Seconds of motion the offset σ took to reach 2 ms (`None`: never).
    pub converged_after_motion_s: Option<f64>,
}

/// Scores `found` (from a track of `rec`) against the clocks in `rec`'s scenario.
pub fn score(rec: &Recording, found: &[FoundClock]) -> Vec<ClockScore> {
    found
        .iter()
        .map(|f| {
            let (truth, reference) = (crate::view::true_clock_of(rec, &f.sensor), crate::view::true_clock_of(rec, &f.reference));
            let t = f.epoch_ns;
            let truth_ms = (truth.to_sensor(t) - reference.to_sensor(t)) as f64 * 1e-6;
            ClockScore {
                sensor: f.sensor.clone(),
                offset_err_ms: f.offset_ms - truth_ms,
                offset_sd_ms: f.offset_sd_ms,
                drift_err_ppm: f.drift_ppm - (truth.drift - reference.drift) * 1e6,
                drift_sd_ppm: f.drift_sd_ppm,
                converged: f.converged,
                converged_after_motion_s: f.converged_after_motion_s,
            }
        })
        .collect()
}

/// One sensor's clock over runs.
#[derive(Debug, Clone, PartialEq)]
pub struct ClockSummary {
    pub sensor: String,
    pub runs: usize,
    pub converged_runs: usize,
    /// Runs whose offset σ reached 2 ms within `QUICK_MOTION_S` of motion (issue 13's goal).
    pub converged_quickly_runs: usize,
    /// RMS over runs of the offset error and of the σ stated, ms.
    pub offset_rmse_ms: f64,
    pub offset_sd_ms: f64,
    pub drift_rmse_ppm: f64,
    pub drift_sd_ppm: f64,
    /// Mean normalised squared errors, and the band of such a mean over `runs` runs.
    pub offset_nees: f64,
    pub drift_nees: f64,
    pub band: (f64, f64),
}

/// Pools the runs' scores by sensor, in the order the sensors first appear.
pub fn summarize(runs: &[Vec<ClockScore>]) -> Vec<ClockSummary> {
    let mut names: Vec<&str> = Vec::new();
    for s in runs.iter().flatten() {
        if !names.contains(&s.sensor.as_str()) {
            names.push(&s.sensor);
        }
    }
    names
        .into_iter()
        .map(|name| {
            let s: Vec<&ClockScore> = runs.iter().flatten().filter(|s| s.sensor == name).collect();
            let m = s.len() as f64;
            let rms = |f: &dyn Fn(&ClockScore) -> f64| (s.iter().map(|x| f(x).powi(2)).sum::<f64>() / m).sqrt();
            let mean = |f: &dyn Fn(&ClockScore) -> f64| s.iter().map(|x| f(x)).sum::<f64>() / m;
            ClockSummary {
                sensor: name.into(),
                runs: s.len(),
                converged_runs: s.iter().filter(|x| x.converged).count(),
                converged_quickly_runs: s.iter().filter(|x| x.converged_after_motion_s.is_some_and(|m| m <= QUICK_MOTION_S)).count(),
                offset_rmse_ms: rms(&|x| x.offset_err_ms),
                offset_sd_ms: rms(&|x| x.offset_sd_ms),
                drift_rmse_ppm: rms(&|x| x.drift_err_ppm),
                drift_sd_ppm: rms(&|x| x.drift_sd_ppm),
                offset_nees: mean(&|x| (x.offset_err_ms / x.offset_sd_ms).powi(2)),
                drift_nees: mean(&|x| (x.drift_err_ppm / x.drift_sd_ppm).powi(2)),
                band: average_chi2_band(s.len(), 1, CONFIDENCE),
            }
        })
        .collect()
}
