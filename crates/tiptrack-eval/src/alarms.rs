//! The disagreement alarm on a recording (tiptrack_estimator::disagreement): does it stay quiet
//! with the registration as measured, and how soon does it speak when the EM registration goes
//! wrong mid-session (the field generator bumped: every EM pose from then on moved)?

use tiptrack_estimator::{Estimator, Sample, SensorKind};
use tiptrack_sim::Recording;

use crate::view;

/// What the alarm did over one run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlarmTrial {
    /// Seconds from the bump to the first raised alarm (None: never raised after it).
    pub after_bump_s: Option<f64>,
    /// Alarms raised before the bump (false alarms: the registration was right then).
    pub before_bump: u64,
    /// The largest χ² seen before the bump.
    pub chi2_before_max: f64,
}

/// Runs the estimator (its configuration as `view::config_for` gives it) over `rec` with every
/// EM pose moved by `offset_mm` along x from `bump_s` seconds after the first arrival on.
pub fn bump_trial(rec: &Recording, offset_mm: f64, bump_s: f64) -> AlarmTrial {
    let c = view::config_for(rec);
    let em: Vec<usize> = (0..c.sensors.len()).filter(|&i| c.sensors[i].kind == SensorKind::Em).collect();
    let mut inputs = view::inputs(rec, &c);
    let t_bump = inputs.first().map_or(0, |i| i.t_arrival_ns) + (bump_s * 1e9) as i64;
    for x in inputs.iter_mut().filter(|x| em.contains(&x.sensor) && x.t_arrival_ns >= t_bump) {
        match &mut x.sample {
            Sample::Pose { matrix } | Sample::ShaftCoil { matrix, .. } | Sample::ClockVia { matrix } => matrix[0][3] += offset_mm,
            _ => {}
        }
    }
    let mut e = Estimator::new(&c).expect("config_for gives a valid configuration");
    let mut trial = AlarmTrial { after_bump_s: None, before_bump: 0, chi2_before_max: 0.0 };
    for x in &inputs {
        e.on_sample(x.sensor, x.t_sensor_ns, x.t_arrival_ns, &x.sample);
        let status = e.status();
        let worst = status.iter().filter_map(|s| s.disagreement.as_ref());
        if x.t_arrival_ns < t_bump {
            for d in worst {
                trial.chi2_before_max = trial.chi2_before_max.max(d.chi2);
                trial.before_bump = trial.before_bump.max(d.alarms);
            }
        } else if trial.after_bump_s.is_none() && worst.clone().any(|d| d.alarm) {
            trial.after_bump_s = Some((x.t_arrival_ns - t_bump) as f64 * 1e-9);
        }
    }
    trial
}
