//! `ClockSource::Online`: every sensor's clock found live from the recording, sample by sample
//! in arrival order (tiptrack_core::clock_estimation), with no calibration step and nothing from
//! the scenario's true clocks.
//!
//! The optical tracker's clock is the reference (without one, the first position sensor's).
//! - EM: the EM0 coil, rigid with the marker, against the optical marker mapped to EM0's origin
//!   (the flexible tip's deflection cannot pass for a time shift); without EM0 in the recording,
//!   the EM2 tip against the optical tip. EM2 then uses the clock found: one tracker, one clock.
//! - ultrasound and the other position sensors: their tip against the reference tip.
//!
//! A sample is placed on the reference clock by the current estimate (the mixture's mean before
//! the offset has converged) and its covariance grows by v v' σ_t², the timing uncertainty at the
//! tip's speed (`timing_covariance`): a still tip's sample is as good as ever, a moving one's
//! counts for little until the offset is found. A sample whose time would not come after its
//! sensor's previous one (the estimate moved back) is held back and counted.

use tiptrack_core::clock_estimation::{timing_covariance, ClockEstimate, ClockEstimator, ClockEstimatorConfig, MappedTime};
use tiptrack_core::{Matrix, Nanos, Vector};

/// The tip speed for the timing covariance comes from two samples at least this far apart.
const VELOCITY_BASELINE_NS: Nanos = 100_000_000;

/// Which estimator a sensor's clock lives in, and whether its own samples feed it.
#[derive(Debug, Clone, Copy)]
enum Role {
    Reference,
    /// Estimator 0 (the EM0 point) or 1 (the tip), its sensor index there.
    Online { estimator: usize, index: usize, feeds: bool },
}

/// The live clocks of one recording's tip sensors.
pub struct LiveClocks {
    /// [EM0 point, tip]; `None` where no sensor needs it.
    estimators: [Option<ClockEstimator>; 2],
    roles: Vec<Role>,
    names: Vec<String>,
    /// Per sensor: the sample the speed is measured from, and the latest speed.
    anchor: Vec<Option<(Nanos, Vector<3>)>>,
    velocity: Vec<Vector<3>>,
    last_t: Vec<Option<Nanos>>,
    /// Samples an estimator refused (times not increasing, non-finite).
    pub refused: u64,
}

/// What a tip sensor contributes to the clock estimation.
pub struct SensorSpec {
    pub name: String,
    pub is_reference: bool,
    /// EM2 with EM0 in the recording: its clock comes from the EM0 estimator.
    pub em_via_em0: bool,
    /// Covariance of a typical sample (mm²), for the estimator's defaults.
    pub r: Matrix<3, 3>,
    /// EM: the field distortion moves with the metal and bends with position.
    pub em: bool,
}

impl LiveClocks {
    /// `reference_r`: the reference tip's sample covariance; `em0_reference_r`: the reference
    /// marker mapped to EM0's origin (larger: the orientation error on the lever arm).
    pub fn new(sensors: &[SensorSpec], reference_r: Matrix<3, 3>, em0_reference_r: Matrix<3, 3>) -> Self {
        let mut members: [Vec<(String, Matrix<3, 3>, bool)>; 2] = [Vec::new(), Vec::new()];
        let roles = sensors
            .iter()
            .map(|s| {
                if s.is_reference {
                    return Role::Reference;
                }
                let estimator = usize::from(!s.em_via_em0);
                members[estimator].push((s.name.clone(), s.r, s.em));
                Role::Online { estimator, index: members[estimator].len() - 1, feeds: !s.em_via_em0 }
            })
            .collect();
        let build = |m: &Vec<(String, Matrix<3, 3>, bool)>, reference_r: Matrix<3, 3>| {
            if m.is_empty() {
                return None;
            }
            let names: Vec<&str> = m.iter().map(|(n, _, _)| n.as_str()).collect();
            let mut cfg = ClockEstimatorConfig::new(&names, Matrix::<3, 3>::identity(), reference_r);
            for (k, (_, r, em)) in m.iter().enumerate() {
                cfg.r[k] = *r;
                if *em {
                    // Moving metal walks the bias in time; the field bends over the instrument's
                    // reach (as tuned on or-hard, crates/tiptrack-eval/tests/clock_or_hard.rs).
                    cfg.sensors[k].1.bias_rw_mm = 0.1;
                    cfg.sensors[k].1.prior_gradient_sd = 0.3;
                    cfg.sensors[k].1.gradient_rw_per_sqrt_mm = 0.005;
                }
            }
            Some(ClockEstimator::new(cfg).expect("valid settings and covariances"))
        };
        let estimators = [build(&members[0], em0_reference_r), build(&members[1], reference_r)];
        let n = sensors.len();
        LiveClocks {
            estimators,
            roles,
            names: sensors.iter().map(|s| s.name.clone()).collect(),
            anchor: vec![None; n],
            velocity: vec![Vector::<3>::zeros(); n],
            last_t: vec![None; n],
            refused: 0,
        }
    }

    /// Whether an EM0 point estimator exists (it wants the marker mapped to EM0 and EM0's samples).
    pub fn wants_em0(&self) -> bool {
        self.estimators[0].is_some()
    }

    /// The reference marker mapped to EM0's origin (reference clock), for the EM0 estimator.
    pub fn reference_at_em0(&mut self, t_ns: Nanos, point: &Vector<3>) {
        if let Some(e) = &mut self.estimators[0] {
            self.refused += u64::from(e.push_reference(t_ns, point).is_err());
        }
    }

    /// An EM0 sample (EM tracker clock, position in Reference).
    pub fn em0(&mut self, t_sensor_ns: Nanos, z: &Vector<3>, r: &Matrix<3, 3>) {
        if let Some(e) = &mut self.estimators[0] {
            self.refused += u64::from(e.update(0, t_sensor_ns, z, Some(r)).is_err());
        }
    }

    /// A sample of tip sensor `sensor` (its own clock): feeds its estimator when it should (the
    /// reference sensor's feeds the tip estimator's reference), and
    /// returns its reference time and the covariance its timing uncertainty adds, or `None`
    /// (held back) if that time is not after the sensor's previous one.
    pub fn sample(&mut self, sensor: usize, t_sensor_ns: Nanos, z: &Vector<3>, r: &Matrix<3, 3>) -> Option<(Nanos, Matrix<3, 3>)> {
        let mapped = match self.roles[sensor] {
            Role::Reference => {
                if let Some(e) = &mut self.estimators[1] {
                    self.refused += u64::from(e.push_reference(t_sensor_ns, z).is_err());
                }
                MappedTime { t_ns: t_sensor_ns, sd_ns: 0.0, converged: true }
            }
            Role::Online { estimator, index, feeds } => {
                let e = self.estimators[estimator].as_mut().expect("built for its members");
                if feeds {
                    self.refused += u64::from(e.update(index, t_sensor_ns, z, Some(r)).is_err());
                }
                e.to_reference(index, t_sensor_ns).expect("its own index")
            }
        };
        if self.last_t[sensor].is_some_and(|last| mapped.t_ns <= last) {
            return None;
        }
        let v = self.speed(sensor, mapped.t_ns, z);
        // Before the offset has converged σ_t spans its prior, so a moving tip's sample counts
        // for little. The timing error is common to the sensor's samples, and is treated here
        // as white (first order): before convergence, during motion, that is optimistic.
        let timing = timing_covariance(&v, mapped.sd_ns);
        self.last_t[sensor] = Some(mapped.t_ns);
        Some((mapped.t_ns, timing))
    }

    /// The best guess of `t_sensor_ns` on the reference clock, converged or not (to look up a
    /// pose taken by another sensor at about that time).
    pub fn guess(&self, sensor: usize, t_sensor_ns: Nanos) -> Nanos {
        match self.roles[sensor] {
            Role::Reference => t_sensor_ns,
            Role::Online { estimator, index, .. } => {
                let e = self.estimators[estimator].as_ref().expect("built for its members");
                e.estimate(index).map_or(t_sensor_ns, |c| c.clock.to_reference(t_sensor_ns))
            }
        }
    }

    /// The tip velocity of `sensor` from its own samples ≥ 100 ms apart (zero until two).
    fn speed(&mut self, sensor: usize, t_ns: Nanos, z: &Vector<3>) -> Vector<3> {
        match self.anchor[sensor] {
            None => self.anchor[sensor] = Some((t_ns, *z)),
            Some((t0, z0)) if t_ns - t0 >= VELOCITY_BASELINE_NS => {
                self.velocity[sensor] = (z - z0) / ((t_ns - t0) as f64 * 1e-9);
                self.anchor[sensor] = Some((t_ns, *z));
            }
            Some(_) => {}
        }
        self.velocity[sensor]
    }

    /// Every non-reference sensor's estimate, by name.
    pub fn estimates(&self) -> Vec<(String, ClockEstimate)> {
        self.roles
            .iter()
            .zip(&self.names)
            .filter_map(|(role, name)| match *role {
                Role::Reference => None,
                Role::Online { estimator, index, .. } => {
                    self.estimators[estimator].as_ref().and_then(|e| e.estimate(index)).map(|c| (name.clone(), c))
                }
            })
            .collect()
    }
}
